"""A serial line between two programs for the tests: two pseudo-terminal pairs and a relay.

PX4 opens one end (``px4_device``), the bridge the other (``bridge_device``); a thread copies
the bytes between the two masters, each way at most the line's capacity (baud / 10 bytes per
second, a UART's 8N1) with a bounded buffer, as a UART and its driver would: what does not fit
waits, and beyond ``buffer_s`` of the line's capacity it is dropped and counted. A
pseudo-terminal alone carries any rate, so without the pacing a 57600-baud test would prove
nothing. ``cut()`` pulls the cable (nothing passes any more); the relay stops by itself after
``limit_s``.
"""

from __future__ import annotations

import os
import pty
import select
import termios
import threading
import time
import tty

__all__ = ["PtyRelay"]


class PtyRelay:
    """Two pseudo-terminal pairs joined by a paced relay (see the module doc)."""

    def __init__(self, baud: int, buffer_s: float = 0.25, limit_s: float = 600.0):
        self.baud, self.capacity = int(baud), baud / 10.0
        self._pairs = [pty.openpty(), pty.openpty()]
        for master, slave in self._pairs:
            tty.setraw(slave)
            attr = termios.tcgetattr(slave)
            attr[3] &= ~termios.ECHO
            termios.tcsetattr(slave, termios.TCSANOW, attr)
            os.set_blocking(master, False)
        self.px4_device = os.ttyname(self._pairs[0][1])
        self.bridge_device = os.ttyname(self._pairs[1][1])
        self.limit = int(self.capacity * buffer_s)
        self.moved = [0, 0]                  # bytes PX4 -> bridge, bridge -> PX4
        self.dropped = [0, 0]
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._end = time.monotonic() + limit_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def cut(self) -> None:
        """Pull the cable: from now on nothing passes either way."""
        self._cut.set()

    def _run(self) -> None:
        a, b = self._pairs[0][0], self._pairs[1][0]
        queues = [bytearray(), bytearray()]         # waiting to go to b, to go to a
        budget, last = [0.0, 0.0], time.monotonic()
        while not self._stop.is_set() and time.monotonic() < self._end:
            readable, _, _ = select.select([a, b], [], [], 0.002)
            now = time.monotonic()
            for i in (0, 1):
                budget[i] = min(budget[i] + (now - last) * self.capacity, self.capacity * 0.01)
            last = now
            for i, src in ((0, a), (1, b)):
                if src in readable:
                    try:
                        data = os.read(src, 65536)
                    except OSError:
                        data = b""
                    if self._cut.is_set():
                        continue
                    room = self.limit - len(queues[i])
                    queues[i] += data[:max(room, 0)]
                    self.dropped[i] += max(0, len(data) - max(room, 0))
            for i, dst in ((0, b), (1, a)):
                n = int(budget[i])
                if n <= 0 or not queues[i] or self._cut.is_set():
                    continue
                try:
                    sent = os.write(dst, bytes(queues[i][:n]))
                except (BlockingIOError, OSError):
                    continue
                del queues[i][:sent]
                budget[i] -= sent
                self.moved[i] += sent

    def close(self) -> None:
        """Stop the relay and close every end (bounded)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for master, slave in self._pairs:
            for fd in (master, slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    def __enter__(self) -> "PtyRelay":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
