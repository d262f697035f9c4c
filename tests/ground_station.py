"""A pymavlink ground station on a UDP port of 127.0.0.1 for the tests: what it received, by
type, with the monotonic time of each (read in a thread that stops by itself)."""

from __future__ import annotations

import collections
import threading
import time

from pymavlink import mavutil

from firmware_bridge.conventions import OFFBOARD_MAIN_MODE, px4_main_mode


class Station:
    """A pymavlink ground station on a UDP port of 127.0.0.1, read in a thread (bounded): what
    it received, by type, with the monotonic time of each."""

    def __init__(self, port: int = 0, limit_s: float = 400.0):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250,
                                               source_component=190, dialect="development")
        self.port = self.conn.port.getsockname()[1]
        self.times = collections.defaultdict(list)
        self.heartbeats: list[tuple[float, object]] = []
        self.modes: list[tuple[float, object]] = []       # HEARTBEAT and CURRENT_MODE of PX4
        self.sources = collections.defaultdict(set)       # type -> {(system, component)}
        self.received: list = []                          # COMMAND_ACK and NAMED_VALUE_FLOAT
        self._stop, self._end = threading.Event(), time.monotonic() + limit_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set() and time.monotonic() < self._end:
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            now, kind = time.monotonic(), msg.get_type()
            key = f"{kind}:{msg.name}" if kind == "NAMED_VALUE_FLOAT" else kind
            self.times[key].append(now)
            self.sources[kind].add((msg.get_srcSystem(), msg.get_srcComponent()))
            if kind in ("COMMAND_ACK", "NAMED_VALUE_FLOAT"):
                self.received.append(msg)
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                self.heartbeats.append((now, msg))
            if kind in ("HEARTBEAT", "CURRENT_MODE") and msg.get_srcComponent() == 1:
                self.modes.append((now, msg))

    def rate(self, key: str, t0: float, t1: float) -> float:
        n = sum(t0 <= t <= t1 for t in self.times.get(key, []))
        return n / max(t1 - t0, 1e-9)

    def mode_change(self, after: float, offboard: bool) -> float | None:
        """The first mode report (HEARTBEAT, or CURRENT_MODE, which PX4 sends at once on a
        change) after ``after`` whose OFFBOARD flag is ``offboard``: its time."""
        for t, hb in list(self.modes):
            if t > after and (px4_main_mode(hb.custom_mode) == OFFBOARD_MAIN_MODE) == offboard:
                return t
        return None

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()
