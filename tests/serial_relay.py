"""A serial line between two programs for the tests: two pseudo-terminal pairs and a relay.

PX4 opens one end (``px4_device``), the bridge the other (``bridge_device``); a process of its
own (as a UART is hardware: it never waits for the test's interpreter) copies the bytes
between the two masters, each way at most the line's capacity (baud / 10 bytes per second, a
UART's 8N1) with a bounded buffer, as a UART and its driver would: what does not fit waits,
and beyond ``buffer_s`` of the line's capacity it is dropped and counted. A pseudo-terminal
alone carries any rate, so without the pacing a 57600-baud test would prove nothing.
``cut()`` pulls the cable (nothing passes any more); the relay stops by itself after
``limit_s``.
"""

from __future__ import annotations

import multiprocessing
import os
import pty
import select
import termios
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
        ctx = multiprocessing.get_context("fork")          # the masters are inherited
        self._counts = ctx.Array("q", 4)     # moved PX4 -> bridge, bridge -> PX4; dropped
        self._cut, self._stop = ctx.Event(), ctx.Event()
        self._end = time.monotonic() + limit_s
        self._process = ctx.Process(target=self._run, daemon=True)
        self._process.start()

    @property
    def moved(self) -> list[int]:
        """Bytes carried PX4 -> bridge, bridge -> PX4."""
        return list(self._counts[:2])

    @property
    def dropped(self) -> list[int]:
        """Bytes dropped (the buffer full) PX4 -> bridge, bridge -> PX4."""
        return list(self._counts[2:])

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
                    self._counts[2 + i] += max(0, len(data) - max(room, 0))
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
                self._counts[i] += sent

    def close(self) -> None:
        """Stop the relay and close every end (bounded)."""
        self._stop.set()
        self._process.join(timeout=2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(timeout=2.0)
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
