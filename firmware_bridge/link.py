"""The bridge's MAVLink port: UDP on loopback, whole packets per datagram, signing, a tap.

:class:`UdpPort` is the one transport the bridge ships with; anything with ``send``,
``receive``, ``stats`` and ``close`` (:class:`MavlinkPort`) can replace it, as in
mavlink/c_uart_interface_example. What it guarantees:

- it talks only to the address it is given (``udpout``) or, with ``udpin``, only to the one
  address the configured autopilot (system/component id, and a valid signature when signing
  is on) speaks from: that endpoint is *pinned* for the life of the port once it has sent
  HEARTBEATs for :data:`PIN_S` (three at PX4's 1 Hz) while no other endpoint claimed those
  ids (:class:`EndpointPin`; nothing is sent and nothing is returned before). A packet that
  claims the autopilot's ids from any other address or port is dropped (``unpinned``), so a
  spoofed datagram can neither redirect the setpoint stream nor change what the bridge
  believes about the vehicle (with ``udpout``, only the given address counts). A second
  endpoint claiming the ids, before or after the pin, is remembered (:attr:`UdpPort.contender`)
  so that the bridge can refuse to arm: without signing, the pin cannot tell the vehicle from
  an attacker who spoke first, only that two endpoints claim one vehicle;
- every datagram is parsed on its own (pymavlink's parser is restarted), so a truncated packet
  cannot swallow the next one, and nothing a datagram holds can raise out of :meth:`receive`;
- with a signing key it signs what it sends and drops (and counts) unsigned or badly signed
  packets;
- a cheap framing check (:func:`frame_problem`: start bytes, lengths, known message ids) runs
  before pymavlink's parser, and each call of :meth:`receive` ends when its time is up;
- only the autopilot's CRC-valid (and, with signing, signature-valid) packets from the pinned
  endpoint, and every packet sent, go to the ``tap`` (the tlog); every rejection is counted by
  reason (:class:`LinkStats`).
"""

from __future__ import annotations

import ipaddress
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import bind_udp, enable_signing, parse_host_port
from firmware_bridge.mavlink_io import parse_datagram

__all__ = ["Endpoint", "MavlinkPort", "UdpPort", "LinkStats", "frame_problem",
           "EndpointPin", "PIN_S"]

PIN_S = 1.5
"""Seconds of HEARTBEATs (at most :data:`PIN_GAP_S` apart) from one endpoint before a ``udpin``
port pins it: three of PX4's 1 Hz HEARTBEATs, more than one packet an attacker must send first
and a window in which a second endpoint claiming the same ids is seen."""
PIN_GAP_S = 2.5
"""A longer pause between the candidate's HEARTBEATs starts its stream anew (the bridge's
HEARTBEAT time-out)."""


@dataclass(frozen=True)
class Endpoint:
    """A ``udpin:HOST:PORT`` (bind and answer) or ``udpout:HOST:PORT`` (send to) address.

    Parameters
    ----------
    mode : {"udpin", "udpout"}
        Bind to the address and reply to the autopilot, or send to the address.
    host : str
        An IPv4 address: loopback unless the caller allowed a remote one.
    port : int
        UDP port; 0 with ``udpin`` picks a free one.
    """

    mode: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str, allow_remote: bool = False) -> "Endpoint":
        """Parse ``udpin:127.0.0.1:14540`` or ``udpout:127.0.0.1:14580``.

        Parameters
        ----------
        text : str
            The address.
        allow_remote : bool
            Accept a non-loopback host (a real vehicle's radio or a SITL on another machine);
            off by default, so a typo cannot send attitude setpoints across a network.

        Raises
        ------
        ValueError
            If the scheme is not udpin/udpout, the port is not a number in 0..65535 or the
            host is not an IP address (or not a loopback one without ``allow_remote``).
        """
        mode, _, rest = str(text).partition(":")
        host, sep, port = rest.rpartition(":")
        if mode not in ("udpin", "udpout") or not sep or not host:
            raise ValueError(f"--connect {text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
        host, port_n = parse_host_port(host, port, f"--connect {text!r}", allow_remote)
        if mode == "udpout" and port_n == 0:
            raise ValueError(f"--connect {text!r}: udpout needs a port")
        return cls(mode, host, port_n)

    @property
    def loopback(self) -> bool:
        """The host is a loopback address."""
        return ipaddress.ip_address(self.host).is_loopback

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


@dataclass
class LinkStats:
    """Counters of a port (all monotonically increasing).

    ``garbage`` is the sum of the datagrams rejected for what they hold: ``framing`` (no
    MAVLink start byte where a packet must begin), ``truncated`` (a packet longer than the
    rest of the datagram), ``unknown_id`` (a message id the dialect does not have, whose CRC
    cannot be checked), ``bad_crc`` (and other parser refusals); ``over_budget`` counts the
    datagrams dropped unread because the step's receive time was used up; ``pinning`` the
    autopilot's packets dropped while its endpoint was not pinned yet (:class:`EndpointPin`).
    """

    datagrams: int = 0
    messages: int = 0
    garbage: int = 0
    framing: int = 0
    truncated: int = 0
    unknown_id: int = 0
    bad_crc: int = 0
    rejected_signature: int = 0
    foreign: int = 0
    pinning: int = 0
    unpinned: int = 0
    over_budget: int = 0
    sent: int = 0
    unsent: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict:
        """The counters as a plain dict."""
        return dict(self.__dict__)

    def rejected(self) -> dict:
        """Datagrams and packets rejected, by reason (the summary's ``rejected_datagrams``)."""
        return {k: getattr(self, k) for k in _REJECTIONS}

    def reject(self, reason: str) -> None:
        """Count one rejection; the content reasons also count as ``garbage``."""
        setattr(self, reason, getattr(self, reason) + 1)
        if reason in _CONTENT:
            self.garbage += 1


_CONTENT = ("framing", "truncated", "unknown_id", "bad_crc")
_REJECTIONS = _CONTENT + ("rejected_signature", "foreign", "pinning", "unpinned", "over_budget")
_V2, _V1 = 0xFD, 0xFE
_KNOWN_IDS = frozenset(mavlink.mavlink_map)
_SHED_S = 0.001                  # longest time spent dropping a backlog unread
_FLOOD = 256                     # datagrams in one receive() call that make a backlog a flood


def frame_problem(data: bytes) -> str | None:
    """The cheap check before pymavlink's parser: every packet of the datagram starts with a
    MAVLink start byte, fits in it and has a message id of the dialect. Returns the rejection
    reason, or None when the datagram is worth a full parse (CRC and signature)."""
    i, n = 0, len(data)
    while i < n:
        if data[i] == _V2:
            if n - i < 12:
                return "truncated"
            size = 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        elif data[i] == _V1:
            if n - i < 8:
                return "truncated"
            size, msg_id = 8 + data[i + 1], data[i + 5]
        else:
            return "framing"
        if i + size > n:
            return "truncated"
        if msg_id not in _KNOWN_IDS:
            return "unknown_id"
        i += size
    return None


class EndpointPin:
    """Which UDP endpoint speaks for the autopilot, and whether another one claims to.

    Parameters
    ----------
    peer : tuple, optional
        An endpoint pinned from the start (``udpout``: the configured address).
    pin_s, gap_s : float
        Pin an endpoint once its HEARTBEATs span ``pin_s`` s with no pause over ``gap_s``
        (:data:`PIN_S`, :data:`PIN_GAP_S`), and no other endpoint claimed the ids before.

    Attributes
    ----------
    peer : tuple or None
        The pinned (host, port).
    contender : tuple or None
        ``(first, second)``: the first two endpoints that claimed the autopilot's ids (the
        first is the pinned one once there is one). Set once, never cleared.
    """

    def __init__(self, peer: tuple[str, int] | None = None, pin_s: float = PIN_S,
                 gap_s: float = PIN_GAP_S):
        self.peer, self.pin_s, self.gap_s = peer, float(pin_s), float(gap_s)
        self.contender: tuple | None = None
        self._first: tuple[str, int] | None = peer       # the first endpoint that claimed the ids
        self._stream: tuple[float, float] | None = None  # its HEARTBEATs: (first, newest) time

    def check(self, msg, source: tuple[str, int], now: float) -> str | None:
        """None to accept a valid packet carrying the autopilot's ids from ``source`` at
        monotonic time ``now``, else the rejection reason (``pinning`` or ``unpinned``)."""
        if self._first is None:
            self._first = source
        if source != self._first:
            if self.contender is None:
                self.contender = (self._first, source)
            return "unpinned"
        if self.peer is not None:
            return None
        if msg.get_type() != "HEARTBEAT":
            return "pinning"
        first, last = self._stream or (now, now)
        if now - last > self.gap_s:
            first = now
        self._stream = (first, now)
        if now - first < self.pin_s or self.contender is not None:
            return "pinning"
        self.peer = source
        return None


class MavlinkPort(Protocol):
    """What the bridge needs from a link."""

    stats: LinkStats
    mav: mavlink.MAVLink

    def send(self, msg) -> None:
        """Pack and send one message."""

    def receive(self, timeout: float) -> list:
        """Messages of the autopilot that arrive within ``timeout`` s (at least one wait)."""

    def close(self) -> None:
        """Release the transport."""


@dataclass
class _Identity:
    system_id: int
    component_id: int
    autopilot: tuple[int, int]
    signing_key: bytes | None
    link_id: int = 0
    tap: Callable[[bytes], None] | None = field(default=None, repr=False)


class UdpPort:
    """MAVLink 2 over a loopback UDP socket.

    Parameters
    ----------
    endpoint : Endpoint or str
        Where to bind (``udpin``) or send (``udpout``).
    system_id, component_id : int
        The bridge's own ids (default 255/191: a companion computer, like MAVSDK).
    autopilot : tuple of int
        (system id, component id) whose messages :meth:`receive` returns; everything else that
        parses is counted as ``foreign`` (and still reaches the tap).
    signing_key : bytes, optional
        32-byte MAVLink 2 key: sign everything, drop unsigned and badly signed packets.
    link_id : int
        Signing link id of this port.
    tap : callable, optional
        Called with the raw bytes of every valid packet received and every packet sent.
    pin_s : float
        HEARTBEATs needed before a ``udpin`` port pins the autopilot's endpoint (:data:`PIN_S`).
    """

    def __init__(self, endpoint: Endpoint | str, system_id: int = 255, component_id: int = 191,
                 autopilot: tuple[int, int] = (1, 1), signing_key: bytes | None = None,
                 link_id: int = 0, tap: Callable[[bytes], None] | None = None,
                 pin_s: float = PIN_S):
        self.endpoint = Endpoint.parse(endpoint) if isinstance(endpoint, str) else endpoint
        self._id = _Identity(system_id, component_id, tuple(autopilot), signing_key, link_id, tap)
        self.stats = LinkStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        where = f"--connect {self.endpoint}"
        if self.endpoint.mode == "udpin":
            bind_udp(self.sock, (self.endpoint.host, self.endpoint.port), where)
            self.peer: tuple[str, int] | None = None
        else:
            bind_udp(self.sock, (self.endpoint.host, 0), where)
            self.peer = (self.endpoint.host, self.endpoint.port)
        self.sock.setblocking(False)
        self._pin = EndpointPin(self.peer, pin_s)
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            enable_signing(self.mav, signing_key, link_id)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    @property
    def autopilot(self) -> tuple[int, int]:
        """The (system, component) id whose messages are accepted."""
        return self._id.autopilot

    @property
    def contender(self) -> tuple | None:
        """``(first, second)`` endpoint that claimed the autopilot's ids, or None while only
        one did (:class:`EndpointPin`)."""
        return self._pin.contender

    # -- sending ------------------------------------------------------------------------------
    def write(self, buf: bytes) -> None:
        """File interface of pymavlink: send one packed packet to the peer."""
        if self.peer is None:
            self.stats.unsent += 1
            return
        try:
            self.sock.sendto(buf, self.peer)
            self.stats.sent += 1
        except OSError:
            self.stats.send_errors += 1
            return
        if self._id.tap is not None:
            self._id.tap(bytes(buf))

    def send(self, msg) -> None:
        """Pack ``msg`` (signed if signing is on) and send it."""
        self.mav.send(msg)

    # -- receiving ----------------------------------------------------------------------------
    def receive(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for data, then return the autopilot's messages pending.

        Datagrams are read until the socket is empty or the ``timeout`` is used up, checked
        after each datagram (so at least one is read): a flood delays the caller by one
        datagram at most. When the time is up after a flood (>= 256 datagrams in this call;
        telemetry is about 7 per step), what is still pending is dropped unread for at most 1 ms
        (``over_budget``), so a backlog cannot grow from step to step and delay the state.
        """
        deadline = time.monotonic() + max(0.0, timeout)
        try:
            readable, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return []
        out: list = []
        read = 0
        while readable:
            try:
                data, addr = self.sock.recvfrom(65535)
            except OSError:                              # empty (BlockingIOError) or closed
                return out
            out += self._datagram(data, addr)
            read += 1
            if time.monotonic() > deadline:
                if read >= _FLOOD:
                    self._shed()
                return out
        return out

    def _shed(self) -> None:
        end = time.monotonic() + _SHED_S
        while time.monotonic() < end:
            try:
                self.sock.recvfrom(65535)
            except OSError:
                return
            self.stats.reject("over_budget")

    def _datagram(self, data: bytes, addr) -> list:
        self.stats.datagrams += 1
        problem = frame_problem(data)
        if problem is not None:
            self.stats.reject(problem)
            return []
        msgs, garbage = parse_datagram(self.mav, data)
        if garbage:
            self.stats.reject("truncated")
        return [m for m in msgs if self._accept(m, addr)]

    def _accept(self, msg, addr) -> bool:
        """Autopilot messages from the pinned endpoint with a valid CRC (and signature) only;
        only those go to the tlog."""
        if isinstance(msg, mavlink.MAVLink_bad_data):
            signature = "signature" in str(msg.reason).lower()
            self.stats.reject("rejected_signature" if signature else "bad_crc")
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):   # (frame_problem lets none through)
            self.stats.reject("unknown_id")
            return False
        self.stats.messages += 1
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._id.autopilot:
            self.stats.reject("foreign")
            return False
        reason = self._pin.check(msg, (addr[0], addr[1]), time.monotonic())
        if reason is not None:
            self.stats.reject(reason)
            return False
        self.peer = self._pin.peer
        if self._id.tap is not None:
            self._id.tap(bytes(msg.get_msgbuf()))
        return True

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self.sock.close()
