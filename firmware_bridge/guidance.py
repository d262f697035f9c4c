"""Setpoints: the thrust curve, small PIDs, and the position hold of take-off and landing.

- :class:`ThrustCurve` maps the design's thrust input ``1 - T/(m g)`` to PX4's normalised
  throttle. PX4's thrust model (``THR_MDL_FAC`` = f) is ``t(u) = (1 - f) u + f u²``, scaled so
  that the hover throttle gives ``m g``; the default f = 0 is linear through the hover throttle.
- :class:`Pid` is one axis of position control on acceleration; :class:`PositionHold` flies
  the take-off, the landing and the p_x axis (held by a PID on pitch, as in the paper) through
  attitude setpoints.
- :func:`attitude_setpoint` is the one SET_ATTITUDE_TARGET per step: level-yaw quaternion from
  (roll, pitch, yaw), body rates ignored, throttle in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.conventions import quaternion_from_euler

__all__ = ["ThrustCurve", "Pid", "PositionHold", "Setpoint", "attitude_setpoint",
           "RATES_IGNORED"]

RATES_IGNORED = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
"""SET_ATTITUDE_TARGET.type_mask: attitude and thrust used, body rates ignored."""


@dataclass(frozen=True)
class ThrustCurve:
    """Normalised throttle of a relative thrust ``T/(m g)``.

    Parameters
    ----------
    hover : float
        Throttle in (0, 1) that holds the vehicle (``--hover-thrust``).
    factor : float
        PX4's ``THR_MDL_FAC`` in [0, 1] (0: linear, 1: quadratic).
    """

    hover: float = 0.5
    factor: float = 0.0

    def __post_init__(self):
        if not 0.0 < self.hover < 1.0:
            raise ValueError(f"hover thrust must lie in (0, 1), got {self.hover}")
        if not 0.0 <= self.factor <= 1.0:
            raise ValueError(f"thrust model factor must lie in [0, 1], got {self.factor}")

    def _t(self, u: float) -> float:
        return (1.0 - self.factor) * u + self.factor * u * u

    def throttle(self, ratio: float) -> float:
        """Throttle in [0, 1] that gives ``ratio`` = T/(m g)."""
        t = max(0.0, float(ratio)) * self._t(self.hover)
        f = self.factor
        u = t if f == 0.0 else (-(1.0 - f) + math.sqrt((1.0 - f) ** 2 + 4.0 * f * t)) / (2.0 * f)
        return min(1.0, max(0.0, u))

    def ratio(self, throttle: float) -> float:
        """T/(m g) of a throttle (the inverse of :meth:`throttle` on [0, 1])."""
        return self._t(min(1.0, max(0.0, float(throttle)))) / self._t(self.hover)

    def throttle_of_input(self, u_thrust: float) -> float:
        """Throttle of the design's input ``1 - T/(m g)``."""
        return self.throttle(1.0 - float(u_thrust))


@dataclass
class Pid:
    """Acceleration command ``kp e - kd v + ki ∫e`` with a clamped integrator.

    Parameters
    ----------
    kp, kd, ki : float
        Gains [1/s², 1/s, 1/s³].
    i_limit : float
        Bound of the integral term [m/s²].
    """

    kp: float
    kd: float
    ki: float = 0.0
    i_limit: float = 2.0
    integral: float = 0.0

    def __call__(self, error: float, velocity: float, dt: float) -> float:
        """The acceleration command for position error ``error`` and velocity ``velocity``."""
        if self.ki:
            self.integral = float(np.clip(self.integral + self.ki * error * dt,
                                          -self.i_limit, self.i_limit))
        return self.kp * error - self.kd * velocity + self.integral


@dataclass(frozen=True)
class Setpoint:
    """One attitude setpoint: angles [rad] and throttle in [0, 1]."""

    roll: float
    pitch: float
    yaw: float
    throttle: float


class PositionHold:
    """A position hold through attitude setpoints (take-off, landing, the p_x axis).

    Parameters
    ----------
    curve : ThrustCurve
        Throttle of a relative thrust.
    g : float
        Gravitational acceleration [m/s²].
    max_tilt : float
        Bound of roll and pitch [rad].
    thrust_range : tuple of float
        Bounds of T/(m g).
    """

    def __init__(self, curve: ThrustCurve, g: float = 9.8, max_tilt: float = 0.3,
                 thrust_range: tuple[float, float] = (0.3, 1.4)):
        self.curve, self.g, self.max_tilt, self.thrust_range = curve, g, max_tilt, thrust_range
        self.x = Pid(1.2, 1.8, 0.1, 0.5)
        self.y = Pid(1.2, 1.8, 0.1, 0.8)
        self.z = Pid(2.0, 2.4, 0.8, 3.0)

    def pitch(self, x_ref: float, x: float, v_x: float, dt: float) -> float:
        """Pitch that holds p_x (positive pitch accelerates towards -x)."""
        return float(np.clip(-self.x(x_ref - x, v_x, dt) / self.g, -self.max_tilt, self.max_tilt))

    def command(self, ref, p, v, dt: float) -> tuple[float, float]:
        """(roll, T/(m g)) towards ``ref`` = (p_y, altitude) from p = (p_y, altitude) and
        v = (v_y, climb rate)."""
        roll = float(np.clip(self.y(ref[0] - p[0], v[0], dt) / self.g, -self.max_tilt,
                             self.max_tilt))
        a_up = self.z(ref[1] - p[1], v[1], dt)
        ratio = (1.0 + a_up / self.g) / max(math.cos(roll), 0.5)
        return roll, float(np.clip(ratio, *self.thrust_range))


def attitude_setpoint(mav, target: tuple[int, int], sp: Setpoint, time_boot_ms: int):
    """SET_ATTITUDE_TARGET for ``sp`` (body rates ignored), addressed to ``target``."""
    q = quaternion_from_euler(sp.roll, sp.pitch, sp.yaw)
    return mav.set_attitude_target_encode(int(time_boot_ms) & 0xFFFFFFFF, target[0], target[1],
                                          RATES_IGNORED, list(q), 0.0, 0.0, 0.0,
                                          float(sp.throttle))
