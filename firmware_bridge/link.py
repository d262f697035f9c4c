"""The bridge's MAVLink port: UDP on loopback, whole packets per datagram, signing, a tap.

:class:`UdpPort` is the one transport the bridge ships with; anything with ``send``,
``receive``, ``stats`` and ``close`` (:class:`MavlinkPort`) can replace it, as in
mavlink/c_uart_interface_example. What it guarantees:

- it talks only to the address it is given (``udpout``) or, with ``udpin``, only to the address
  the configured autopilot (system/component id, and a valid signature when signing is on)
  first spoke from: that endpoint is *pinned* for the life of the port, and a packet that
  claims the autopilot's ids from any other address or port is dropped (``unpinned``), so a
  spoofed datagram can neither redirect the setpoint stream nor change what the bridge
  believes about the vehicle (with ``udpout``, only the given address counts);
- every datagram is parsed on its own (pymavlink's parser is restarted), so a truncated packet
  cannot swallow the next one, and nothing a datagram holds can raise out of :meth:`receive`;
- with a signing key it signs what it sends and drops (and counts) unsigned or badly signed
  packets;
- every valid packet received and every packet sent goes to the ``tap`` (the tlog).
"""

from __future__ import annotations

import ipaddress
import select
import socket
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

from pymavlink.dialects.v20 import common as mavlink

from .mavlink_io import parse_datagram

__all__ = ["Endpoint", "MavlinkPort", "UdpPort", "LinkStats", "SIGNING_EPOCH"]

SIGNING_EPOCH = 1420070400
"""MAVLink 2 signing timestamps count 10 µs from 2015-01-01 00:00 UTC."""

_MAX_DATAGRAMS = 1024            # per receive() call, so a flood cannot starve the loop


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
        host = "127.0.0.1" if host == "localhost" else host
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            raise ValueError(f"--connect {text!r}: {host!r} is not an IP address") from None
        if not loopback and not allow_remote:
            raise ValueError(f"--connect {text!r}: {host} is not a loopback address; pass "
                             "--allow-remote to fly a vehicle on another host")
        if not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"--connect {text!r}: port {port!r} is not in 0..65535")
        if mode == "udpout" and int(port) == 0:
            raise ValueError(f"--connect {text!r}: udpout needs a port")
        return cls(mode, host, int(port))

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


@dataclass
class LinkStats:
    """Counters of a port (all monotonically increasing)."""

    datagrams: int = 0
    messages: int = 0
    garbage: int = 0
    rejected_signature: int = 0
    foreign: int = 0
    unpinned: int = 0
    sent: int = 0
    unsent: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict:
        """The counters as a plain dict."""
        return dict(self.__dict__)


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
    """

    def __init__(self, endpoint: Endpoint | str, system_id: int = 255, component_id: int = 191,
                 autopilot: tuple[int, int] = (1, 1), signing_key: bytes | None = None,
                 link_id: int = 0, tap: Callable[[bytes], None] | None = None):
        self.endpoint = Endpoint.parse(endpoint) if isinstance(endpoint, str) else endpoint
        self._id = _Identity(system_id, component_id, tuple(autopilot), signing_key, link_id, tap)
        self.stats = LinkStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self.endpoint.mode == "udpin":
            self.sock.bind((self.endpoint.host, self.endpoint.port))
            self.peer: tuple[str, int] | None = None
        else:
            self.sock.bind((self.endpoint.host, 0))
            self.peer = (self.endpoint.host, self.endpoint.port)
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.allow_unsigned_callback = None
            self.mav.signing.timestamp = int((time.time() - SIGNING_EPOCH) * 1e5)

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port)."""
        return self.sock.getsockname()

    @property
    def autopilot(self) -> tuple[int, int]:
        """The (system, component) id whose messages are accepted."""
        return self._id.autopilot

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

        Datagrams are read until the socket is empty, ``_MAX_DATAGRAMS`` were read, or the
        ``timeout`` (at least 2 ms) is used up (checked after each datagram, so at least one is
        read): a flood delays the loop by about that much at most, and what it leaves in the
        socket waits for the next call.
        """
        deadline = time.monotonic() + max(0.0, timeout, 0.002)
        try:
            readable, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return []
        if not readable:
            return []
        out: list = []
        for _ in range(_MAX_DATAGRAMS):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            out += self._datagram(data, addr)
            if time.monotonic() > deadline:
                break
        return out

    def _datagram(self, data: bytes, addr) -> list:
        self.stats.datagrams += 1
        msgs, garbage = parse_datagram(self.mav, data)
        self.stats.garbage += garbage
        return [m for m in msgs if self._accept(m, addr)]

    def _accept(self, msg, addr) -> bool:
        if isinstance(msg, mavlink.MAVLink_bad_data):
            if "signature" in str(msg.reason).lower():
                self.stats.rejected_signature += 1
            else:
                self.stats.garbage += 1
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):
            # An unknown message id: pymavlink cannot check its CRC (no CRC_EXTRA) or its
            # signature, so it is garbage to the bridge and does not go to the tlog.
            self.stats.garbage += 1
            return False
        self.stats.messages += 1
        if self._id.tap is not None:
            self._id.tap(bytes(msg.get_msgbuf()))
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self._id.autopilot:
            self.stats.foreign += 1
            return False
        source = (addr[0], addr[1])
        if self.peer is None and self.endpoint.mode == "udpin":
            self.peer = source                      # pinned: the first valid autopilot packet
        if source != self.peer:
            self.stats.unpinned += 1
            return False
        return True

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self.sock.close()
