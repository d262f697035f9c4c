"""Timing evidence: the generated C on this machine (and its peers) or on an MCU under QEMU."""
