"""From LOCAL_POSITION_NED and ATTITUDE to the design's state x = (p_y, p_z, v_v, v_w).

The design (``designs/drone.toml``) uses a NED-like frame (z down) *relative to the hover
point* (p_y, altitude) = (0, h): ``p_z = p_z_ned + h``. Velocities are rotated into the body
frame by the yaw of ATTITUDE (``v_v``: body y, ``v_w``: down).

Attitude-lag compensation (a stated deviation of the bridge, ``attitude_tau`` > 0): the model of
Section 4.1 assumes that the roll command acts at once, while the vehicle's attitude loop lags
behind it (PX4's SIH, and the mock, reach 63 % of a roll step in about 0.27 s). Against such a
lag the APC loop of the paper's gains limit-cycles (roll bang-bang at ±0.34 rad in the mock).
For a first-order lag ``φ' = (φ_c - φ)/τ`` the coordinates

    s = p_y + τ v_y,        w = v_y + τ (g φ + a_y)

obey exactly ``s' = w, w' = g φ_c + a_y`` for a constant external acceleration a_y, i.e. the
model's double integrator with an instantaneous roll. a_y is estimated from the measurements
alone (never from the controller's d̂, which would close an algebraic loop of gain L τ / t_s
> 1): ``a_y ≈ Δv_y/Δt - g (φ_k + φ_{k-1})/2``, low-passed with time constant
``accel_filter_s``. At rest s = p_y and w = 0, so offset-free tracking of s is offset-free
tracking of p_y. The vertical channel (thrust acts at once) is not transformed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["StateConfig", "VehicleState", "StateMap"]


@dataclass(frozen=True)
class StateConfig:
    """How measurements become the design's state.

    Parameters
    ----------
    hover_altitude : float
        Altitude [m] of the design's origin.
    g : float
        Gravitational acceleration [m/s^2] of the design.
    attitude_tau : float
        Time constant [s] of the vehicle's roll response; 0 disables the lag compensation.
    accel_filter_s : float
        Time constant [s] of the low-pass on the measured external lateral acceleration.
    """

    hover_altitude: float = 1.6
    g: float = 9.8
    attitude_tau: float = 0.27
    accel_filter_s: float = 0.3

    def __post_init__(self):
        if not (self.attitude_tau >= 0 and self.accel_filter_s >= 0 and self.g > 0):
            raise ValueError("attitude_tau and accel_filter_s must be >= 0 and g > 0")


@dataclass(frozen=True)
class VehicleState:
    """One sample of the vehicle as the controller sees it.

    Attributes
    ----------
    stamp_ms : int
        ``time_boot_ms`` of the LOCAL_POSITION_NED it was built from.
    p_ned, v_ned, att : numpy.ndarray
        Position, velocity (NED) and (roll, pitch, yaw) as received.
    v_body : numpy.ndarray
        Velocity rotated by -yaw (x forward, y right, z down).
    x_raw : numpy.ndarray
        (p_y, p_z, v_v, v_w) relative to the hover point, without lag compensation.
    x : numpy.ndarray
        The state handed to the controller (lag-compensated if configured).
    a_y : float
        The low-passed external lateral acceleration estimate [m/s^2].
    """

    stamp_ms: int
    p_ned: np.ndarray
    v_ned: np.ndarray
    att: np.ndarray
    v_body: np.ndarray
    x_raw: np.ndarray
    x: np.ndarray
    a_y: float

    @property
    def finite(self) -> bool:
        """All received numbers are finite."""
        return bool(np.all(np.isfinite(self.p_ned)) and np.all(np.isfinite(self.v_ned))
                    and np.all(np.isfinite(self.att)))

    @property
    def altitude(self) -> float:
        """Height [m] above the local origin (``-p_z_ned``)."""
        return -float(self.p_ned[2])


class StateMap:
    """Builds :class:`VehicleState` from the newest position and attitude messages.

    Parameters
    ----------
    config : StateConfig
        Frame and lag-compensation settings.
    """

    def __init__(self, config: StateConfig):
        self.config = config
        self._prev: tuple[int, float, float] | None = None   # (stamp_ms, v_y body, roll)
        self._a_y = 0.0

    def build(self, position, attitude) -> VehicleState:
        """The state from one LOCAL_POSITION_NED and one ATTITUDE message."""
        p = np.array([position.x, position.y, position.z], float)
        v = np.array([position.vx, position.vy, position.vz], float)
        att = np.array([attitude.roll, attitude.pitch, attitude.yaw], float)
        cy, sy = math.cos(att[2]), math.sin(att[2])
        vb = np.array([cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1], v[2]])
        x_raw = np.array([p[1], p[2] + self.config.hover_altitude, vb[1], vb[2]])
        stamp = int(position.time_boot_ms)
        a_y = self._accel(stamp, vb[1], att[0]) if np.all(np.isfinite(x_raw)) else self._a_y
        x = x_raw.copy()
        tau, g = self.config.attitude_tau, self.config.g
        if tau > 0:
            x[0] += tau * x_raw[2]
            x[2] += tau * (g * att[0] + a_y)
        return VehicleState(stamp, p, v, att, vb, x_raw, x, a_y)

    def _accel(self, stamp: int, v_y: float, roll: float) -> float:
        """Update the low-passed external acceleration with a new sample (once per stamp)."""
        prev = self._prev
        if prev is not None and stamp > prev[0] and math.isfinite(roll):
            dt = (stamp - prev[0]) * 1e-3
            a = (v_y - prev[1]) / dt - self.config.g * 0.5 * (roll + prev[2])
            k = dt / (self.config.accel_filter_s + dt)
            self._a_y += k * (a - self._a_y)
        if prev is None or stamp > prev[0]:
            self._prev = (stamp, v_y, roll)
        return self._a_y
