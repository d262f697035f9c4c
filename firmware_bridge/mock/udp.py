"""The mock's UDP side: the socket MAVLink writes into, and its periodic message streams."""

from __future__ import annotations

import socket
from dataclasses import dataclass

from firmware_bridge.conventions import bind_udp

__all__ = ["UdpLink", "Stream", "interval"]


# -- message streams ----------------------------------------------------------------------------

@dataclass
class Stream:
    """One periodic message: its default and current interval (None = off) and next due time."""

    msg_id: int
    default: float | None
    interval: float | None = None
    next_due: float = 0.0

    def __post_init__(self):
        self.interval = self.default


def interval(rate_hz: float) -> float | None:
    return 1.0 / rate_hz if rate_hz > 0 else None


class UdpLink:
    """A UDP socket that MAVLink writes into: sends to the target and to known senders."""

    def __init__(self, listen, target, reply_to_sender: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_udp(self.sock, listen, "--listen")
        self.sock.setblocking(False)
        self.target = target
        self.reply_to_sender = reply_to_sender
        self.peers: list[tuple[str, int]] = []
        self.sent = 0
        self.send_errors = 0

    def add_peer(self, addr) -> None:
        if self.reply_to_sender and addr != self.target and addr not in self.peers:
            self.peers = (self.peers + [addr])[-8:]

    def write(self, buf: bytes) -> None:
        for addr in [self.target] + self.peers:
            try:
                self.sock.sendto(buf, addr)
                self.sent += 1
            except OSError:
                self.send_errors += 1

    def close(self) -> None:
        self.sock.close()
