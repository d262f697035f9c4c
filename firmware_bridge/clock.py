"""The two clocks of the bridge loop: fixed-rate real time, or the vehicle's lockstep time.

Both offer ``now()`` (bridge time, s), ``stamp(msg)`` (the bridge time a message counts as
received at) and ``wait(pump)``, which receives messages through ``pump(timeout) -> list``
until the next step is due.

- :class:`RealTimeClock`: absolute deadlines on ``time.monotonic`` (``next += period``, never
  re-based on the time a step ended, so there is no drift). A deadline that has passed when
  ``wait`` is called is an overrun; the missed deadlines are skipped and counted.
- :class:`LockstepClock`: the vehicle advances by one period per setpoint (the mock's lockstep
  mode, PX4 SITL's lockstep); time is the vehicle's ``time_boot_ms``. After a setpoint the
  step ends when the LOCAL_POSITION_NED of the new vehicle time has arrived (the bridge asks
  for it at exactly one per step in lockstep), or when other messages newer than the last step
  have arrived and the link has then been quiet for ``grace`` s (the position stream may be
  what failed), or after ``timeout`` wall-clock seconds.
"""

from __future__ import annotations

import math
import time
from typing import Callable

__all__ = ["RealTimeClock", "LockstepClock"]

Pump = Callable[[float], list]


class RealTimeClock:
    """Fixed-rate loop on the monotonic clock.

    Parameters
    ----------
    period : float
        Step period [s] (the design's t_s).
    """

    lockstep = False

    def __init__(self, period: float):
        self.period = float(period)
        self._t0 = time.monotonic()
        self._next: float | None = None
        self.overruns = 0

    def now(self) -> float:
        """Seconds since the clock was made."""
        return time.monotonic() - self._t0

    def stamp(self, msg) -> float:
        """Receive time of a message: now."""
        return self.now()

    def sent_setpoint(self) -> None:
        """Nothing to do: real time does not wait for the vehicle."""

    def wait(self, pump: Pump) -> None:
        """Receive until the next absolute deadline."""
        now = self.now()
        if self._next is None:
            self._next = now + self.period
        elif now > self._next:
            missed = math.floor((now - self._next) / self.period) + 1
            self.overruns += missed
            self._next += missed * self.period
        while True:
            remaining = self._next - self.now()
            if remaining <= 0:
                break
            pump(remaining)
        self._next += self.period


class LockstepClock:
    """Follows the vehicle's simulated time (``time_boot_ms`` of its messages).

    Parameters
    ----------
    period : float
        Vehicle time per setpoint [s].
    grace : float
        Quiet time [s] after the new vehicle time was seen without a position message.
    timeout : float
        Longest wall-clock wait per step [s].
    """

    lockstep = True

    def __init__(self, period: float, grace: float = 0.005, timeout: float = 0.3):
        self.period, self.grace, self.timeout = float(period), float(grace), float(timeout)
        self._t = 0.0
        self._sent = False
        self.overruns = 0

    def now(self) -> float:
        """The vehicle time the bridge is at [s]."""
        return self._t

    def stamp(self, msg) -> float:
        """A message's own ``time_boot_ms`` if it has one, else the current vehicle time."""
        boot_ms = getattr(msg, "time_boot_ms", None)
        return self._t if boot_ms is None else boot_ms * 1e-3

    def sent_setpoint(self) -> None:
        """A setpoint went out: the vehicle will advance by one period."""
        self._sent = True

    def wait(self, pump: Pump) -> None:
        """Receive until the vehicle has reached the next step (or the wall timeout)."""
        target = self._t + self.period - 1.5e-3
        end = time.monotonic() + self.timeout
        newest, moved, done = self._t, False, False
        while not done and (remaining := end - time.monotonic()) > 0:
            msgs = pump(min(remaining, self.grace) if moved else remaining)
            if not msgs:
                done = moved
                continue
            for msg in msgs:
                t = self.stamp(msg)
                newest = max(newest, t)
                moved |= t > self._t + 1e-4
                done |= t >= target and msg.get_type() == "LOCAL_POSITION_NED"
            done |= not self._sent
        self._t = max(newest, self._t + self.period) if self._sent else newest
        self._sent = False
