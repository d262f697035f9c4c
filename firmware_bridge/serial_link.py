"""The bridge's MAVLink port on a serial line: a flight controller's TELEM port (921600 baud
from a companion computer), a telemetry radio (57600), or a pseudo-terminal in tests.

``--connect serial:///dev/ttyACM0:921600`` (MAVSDK's form) or ``--connect /dev/ttyUSB0 --baud
57600`` (pymavlink's). :class:`SerialPort` offers what :class:`.link.UdpPort` does (``send``,
``receive``, ``stats``, ``mav``, ``close``, the ``tap``), over a byte stream instead of
datagrams:

- the line is put in raw mode (8N1, no flow control, no echo) at the given baud (a
  pseudo-terminal takes any); reads and writes never block;
- bytes are parsed by pymavlink's stream parser (a packet may arrive in pieces), and, as on
  UDP, only the configured autopilot's CRC-valid (and, with signing, signature-valid) packets
  are returned and go to the tap;
- what is written waits in a bounded queue while the line is busy: at most a quarter of a
  second of the line's capacity, beyond which the oldest packets are dropped and counted
  (``unsent``) rather than sent late (a setpoint is worth nothing a second later);
- the bytes in and out are counted (:meth:`load`), for the summary's link load against the
  line's capacity (baud / 10 bytes per second);
- a line that fails (a cable pulled, a closed pseudo-terminal: EIO, EOF) is closed and its
  reason kept in ``error``; nothing more arrives, so the bridge's watch declares the vehicle
  lost after its bounded wait (exit 7) and the autopilot's offboard-loss failsafe acts.
"""

from __future__ import annotations

import errno
import os
import select
import termios
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from apc_codegen.errors import UsageError
from firmware_bridge.conventions import enable_signing
from firmware_bridge.link import LinkStats

__all__ = ["SerialEndpoint", "SerialPort", "is_serial"]

_BAUDS = {r: getattr(termios, f"B{r}") for r in (9600, 19200, 38400, 57600, 115200, 230400,
                                                  460800, 500000, 576000, 921600, 1000000,
                                                  1500000, 2000000, 3000000)
          if hasattr(termios, f"B{r}")}


def is_serial(text: str) -> bool:
    """``--connect`` names a serial device (``serial://...`` or a ``/dev/...`` path)."""
    return str(text).startswith(("serial://", "/dev/"))


@dataclass(frozen=True)
class SerialEndpoint:
    """A serial device and its baud rate."""

    device: str
    baud: int

    @classmethod
    def parse(cls, text: str, baud: int | None = None) -> "SerialEndpoint":
        """``serial:///dev/ttyACM0:921600`` or ``/dev/ttyUSB0`` with ``baud``; ValueError
        naming what is wrong (an unknown rate, no rate at all, a missing device)."""
        text = str(text)
        device, rate = text, baud
        if text.startswith("serial://"):
            rest = text[len("serial://"):]
            device, sep, tail = rest.rpartition(":")
            if not sep or not tail.isdigit():
                device, tail = rest, ""
            if tail:
                if baud is not None and int(tail) != baud:
                    raise ValueError(f"--connect {text!r}: its rate {tail} and --baud {baud} "
                                     "disagree")
                rate = int(tail)
        if rate is None:
            raise ValueError(f"--connect {text!r}: no baud rate (write serial://DEVICE:BAUD "
                             "or give --baud)")
        if rate not in _BAUDS:
            raise ValueError(f"--connect {text!r}: {rate} baud is not a rate this system "
                             f"sets (want one of {', '.join(map(str, _BAUDS))})")
        if not device.startswith("/dev/"):
            raise ValueError(f"--connect {text!r}: {device!r} is not a device under /dev")
        return cls(device, int(rate))

    @property
    def capacity(self) -> float:
        """Bytes per second the line carries (8N1: ten bits a byte)."""
        return self.baud / 10.0

    def __str__(self) -> str:
        return f"serial://{self.device}:{self.baud}"


class SerialPort:
    """MAVLink 2 over a serial device (see the module doc).

    Parameters
    ----------
    endpoint : SerialEndpoint
        Device and baud.
    system_id, component_id, autopilot, signing_key, tap
        As for :class:`.link.UdpPort`.
    """

    def __init__(self, endpoint: SerialEndpoint, system_id: int = 255,
                 component_id: int = 191, autopilot: tuple[int, int] = (1, 1),
                 signing_key: bytes | None = None, tap=None, link_id: int = 0):
        self.endpoint = endpoint
        self.autopilot = tuple(autopilot)
        self.tap = tap
        self.stats = LinkStats()
        self.error: str | None = None
        self.bytes_in = self.bytes_out = 0
        self._t0 = time.monotonic()
        self._queue: list[bytes] = []
        self._limit = max(512, int(endpoint.capacity / 4))       # a quarter second of line
        try:
            self.fd = os.open(endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise UsageError(f"--connect {endpoint}: cannot open {endpoint.device}: "
                             f"{exc.strerror}") from None
        self._raw(endpoint.baud)
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            enable_signing(self.mav, signing_key, link_id)

    def _raw(self, baud: int) -> None:
        """8N1 raw at ``baud`` (what a pseudo-terminal ignores it keeps)."""
        try:
            attr = termios.tcgetattr(self.fd)
        except termios.error:
            return                                   # not a terminal (a FIFO in a test)
        iflag, oflag, cflag, lflag, _, _, cc = attr
        iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
                   | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON
                   | termios.IXOFF | termios.IXANY)
        oflag &= ~termios.OPOST
        lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG
                   | termios.IEXTEN)
        cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios,
                                                                           "CRTSCTS", 0))
        cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
        cc[termios.VMIN], cc[termios.VTIME] = 0, 0
        speed = _BAUDS[baud]
        termios.tcsetattr(self.fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed,
                                                     cc])

    @property
    def address(self) -> tuple[str, int]:
        """(device, baud), for the logs."""
        return self.endpoint.device, self.endpoint.baud

    # -- sending ------------------------------------------------------------------------------
    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: queue one packet and write what the line takes."""
        if self.error is not None:
            self.stats.unsent += 1
            return
        self._queue.append(bytes(buf))
        while sum(len(b) for b in self._queue) > self._limit and len(self._queue) > 1:
            self._queue.pop(0)
            self.stats.unsent += 1
        if self.tap is not None:
            self.tap(bytes(buf))
        self._flush()

    def send(self, msg) -> None:
        """Pack ``msg`` (signed if signing is on) and send it."""
        self.mav.send(msg)

    def _flush(self) -> None:
        while self._queue and self.error is None:
            head = self._queue[0]
            try:
                n = os.write(self.fd, head)
            except BlockingIOError:
                return
            except OSError as exc:
                self._fail(exc)
                return
            self.bytes_out += n
            if n < len(head):
                self._queue[0] = head[n:]
                return
            self._queue.pop(0)
            self.stats.sent += 1

    # -- receiving ----------------------------------------------------------------------------
    def receive(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for bytes, then return the autopilot's messages parsed."""
        if self.error is not None:
            time.sleep(max(0.0, min(timeout, 0.05)))
            return []
        wants_write = [self.fd] if self._queue else []
        try:
            readable, writable, _ = select.select([self.fd], wants_write, [], max(0.0, timeout))
        except (OSError, ValueError) as exc:
            self._fail(exc)
            return []
        if writable:
            self._flush()
        if not readable:
            return []
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return []
        except OSError as exc:
            self._fail(exc)
            return []
        if not data:
            self._fail(OSError(errno.EIO, "end of file (the other end closed the line)"))
            return []
        self.bytes_in += len(data)
        self.stats.datagrams += 1
        return [m for m in (self.mav.parse_buffer(data) or []) if self._accept(m)]

    def _accept(self, msg) -> bool:
        if isinstance(msg, mavlink.MAVLink_bad_data):
            signature = "signature" in str(msg.reason).lower()
            self.stats.reject("rejected_signature" if signature else "bad_crc")
            return False
        if isinstance(msg, mavlink.MAVLink_unknown):
            self.stats.reject("unknown_id")
            return False
        self.stats.messages += 1
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.autopilot:
            self.stats.reject("foreign")
            return False
        if self.tap is not None:
            self.tap(bytes(msg.get_msgbuf()))
        return True

    def _fail(self, exc: OSError) -> None:
        if self.error is None:
            self.error = (f"{self.endpoint}: {exc.strerror or exc} (the line failed; nothing "
                          "more arrives)")
        self.close()

    # -- the line's load ----------------------------------------------------------------------
    def load(self) -> dict:
        """Bytes per second each way since the port opened, and their fraction of the line's
        capacity."""
        dt = max(time.monotonic() - self._t0, 1e-3)
        cap = self.endpoint.capacity
        return {"capacity_bytes_per_s": cap, "in_bytes_per_s": self.bytes_in / dt,
                "out_bytes_per_s": self.bytes_out / dt, "in_fraction": self.bytes_in / dt / cap,
                "out_fraction": self.bytes_out / dt / cap, "error": self.error}

    def close(self) -> None:
        """Close the device (idempotent)."""
        fd, self.fd = getattr(self, "fd", -1), -1
        if fd >= 0:
            try:
                os.close(fd)
            except OSError:
                pass
