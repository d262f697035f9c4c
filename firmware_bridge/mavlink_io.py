"""Datagram parsing shared by the bridge and the mocked vehicle (pymavlink 2.4.50)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["parse_datagram"]


def parse_datagram(mav, data: bytes) -> tuple[list, int]:
    """Parse one UDP datagram; returns ``(messages, garbage)``, never raises on bad bytes.

    A datagram holds whole packets, so pymavlink's parser is restarted on each one: a
    truncated packet cannot swallow the start of the next datagram. ``garbage`` counts an
    unparsable datagram or a truncated packet at its end (bad-CRC and bad-signature packets
    come back as ``MAVLink_bad_data`` messages for the caller to sort).
    """
    mav.buf, mav.buf_index = bytearray(), 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:                                 # noqa: BLE001 - garbage must not crash
        return [], 1
    return msgs, int(mav.buf_len() > 0)
