"""Position and velocity for the controller: a kinematic Kalman filter over the autopilot's
estimate.

Why: the disturbance observer (DOB, eq. 4) and the control law read the *one-step* change of
the state, ``x(k+1) - A x(k) - B u(k)``. PX4 SIH's EKF reports a velocity whose step-to-step
error is 0.019 m/s at 30 Hz (0.57 m/s² as an acceleration, against the 0.5 m/s² that D_1
allows laterally) and that disagrees with its own position (measured against SIH's ground
truth in the ULog: lateral velocity error 0.25 m/s rms). Fed raw, it makes the DOB's estimate
jump by ±0.5 m/s² from step to step and the roll command chatter by ±0.2 rad.

:class:`KinematicFilter` runs, per NED axis, the states (p, v, b) with
``p' = v``, ``v' = a + b``, ``b' = w`` (b: an acceleration bias), where ``a`` is the
specific force of the attitude the vehicle reports and the thrust the bridge commanded,
``a = g e_3 - g (T / m g) R e_3``. It is updated with every LOCAL_POSITION_NED at the
autopilot's own sample time (``time_boot_ms``), so the jitter of sampling a 50 Hz stream at
30 Hz does not enter, and :meth:`KinematicFilter.at` predicts it to the time of the control
step (the bridge uses the time since the newest sample arrived: PX4 SITL's clock runs about
2 % slower than the wall clock, so the two have no common time axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FilterConfig", "KinematicFilter", "MOCAP_FILTER"]

_E3 = np.array([0.0, 0.0, 1.0])
_H_PV = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])      # position and velocity measured
_H_P = np.array([[1.0, 0.0, 0.0]])                       # position alone


@dataclass(frozen=True)
class FilterConfig:
    """Noise levels of :class:`KinematicFilter` (standard deviations).

    Parameters
    ----------
    accel_noise : float
        White acceleration the model misses [m/s²/√Hz].
    bias_walk : float
        Random walk of the acceleration bias [m/s³/√Hz].
    position_noise, velocity_noise : float or tuple of 3 floats
        Of the measured position [m] and velocity [m/s]; per NED axis when a tuple.
    max_lead_s : float
        Longest prediction from the newest sample to the control step [s].
    drag : float
        Linear drag [1/s] of the vehicle (``v' = a + b - drag v``), 0 for none.
    """

    accel_noise: float = 0.1
    bias_walk: float = 0.3
    position_noise: float | tuple = 0.01
    velocity_noise: float | tuple = 2.0
    max_lead_s: float = 0.1
    drag: float = 0.0

    def __post_init__(self):
        values = (self.accel_noise, self.bias_walk, *self.axes("position_noise"),
                  *self.axes("velocity_noise"), self.max_lead_s)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError("filter noise levels and max_lead_s must be positive and finite")
        if not (math.isfinite(self.drag) and self.drag >= 0):
            raise ValueError(f"the filter's drag must be finite and >= 0 (got {self.drag!r})")

    def axes(self, name: str) -> tuple[float, float, float]:
        """A noise level per NED axis (a scalar applies to all three)."""
        v = getattr(self, name)
        v = (v, v, v) if isinstance(v, (int, float)) else tuple(v)
        if len(v) != 3:
            raise ValueError(f"{name} needs one value or one per axis (got {v!r})")
        return tuple(float(x) for x in v)


#: The filter over a motion-capture system's poses (position alone; the bridge sets the
#: position noise of its source, :meth:`firmware_bridge.mocap.MocapSpec.position_noise`). Its
#: acceleration input is the mocap's true attitude with the commanded thrust, so little is left
#: to the noise terms: small ones keep the one-step residual, which D_1 must contain, small
#: (on the rig's wind test, |a_y| within 0.18 m/s² on 99 % of the steps against 0.4 with 0.01
#: and 0.03) at 2 mm rms from the ground truth.
MOCAP_FILTER = FilterConfig(accel_noise=0.003, bias_walk=0.01, position_noise=0.003)


def _kinematics(dt: float, drag: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition ``F`` of (p, v, b) over ``dt`` and input vector ``G`` of a held
    acceleration, for ``p' = v``, ``v' = a + b - drag v``, ``b' = 0``."""
    if drag * dt < 1e-9:
        return (np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]),
                np.array([dt * dt / 2, dt, 0.0]))
    e = math.exp(-drag * dt)
    i1 = (1.0 - e) / drag                     # ∫ e^{-c s} ds over [0, dt]
    i2 = (dt - i1) / drag                     # ∫∫
    return np.array([[1.0, i1, i2], [0.0, e, i1], [0.0, 0.0, 1.0]]), np.array([i2, i1, 0.0])


def _specific_force(att, thrust_ratio: float, g: float) -> np.ndarray:
    """``g e_3 - g (T/mg) R e_3`` in NED for attitude (roll, pitch, yaw)."""
    r, p, y = att
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    body_z = np.array([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])
    return g * _E3 - g * thrust_ratio * body_z


class KinematicFilter:
    """Per-axis Kalman filter of (p, v, b) in NED; see the module doc.

    Parameters
    ----------
    config : FilterConfig
        Noise levels.
    g : float
        Gravitational acceleration [m/s²].
    """

    def __init__(self, config: FilterConfig | None = None, g: float = 9.8):
        self.config, self.g = config or FilterConfig(), float(g)
        self.t: float | None = None            # autopilot time of the estimate [s]
        self.x = np.zeros((3, 3))              # rows: axes; columns: p, v, b
        self.P = np.zeros((3, 3, 3))
        self._a = np.zeros(3)                  # specific force acting since the last sample

    @property
    def ready(self) -> bool:
        """At least one sample has been taken."""
        return self.t is not None

    def reset(self) -> None:
        """Forget everything (the next sample starts the filter again)."""
        self.t = None

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        F, G = _kinematics(dt, self.config.drag)
        c = self.config
        Q = np.diag([0.0, c.accel_noise ** 2 * dt, c.bias_walk ** 2 * dt])
        return F, G, Q

    def update(self, t: float, p, v, att, thrust_ratio: float) -> None:
        """Take a position ``p`` and velocity ``v`` (NED; ``v`` None for a position alone, as
        a motion-capture system gives) sampled at the source's time ``t`` [s]; ``att`` and
        ``thrust_ratio`` (T/(m g)) give the specific force from now on."""
        p = np.asarray(p, float)
        v = None if v is None else np.asarray(v, float)
        if not (math.isfinite(t) and np.all(np.isfinite(p))
                and (v is None or np.all(np.isfinite(v)))):
            return
        c = self.config
        if self.t is None or not 0.0 < t - self.t <= 1.0:
            if self.t is not None and t <= self.t:
                return                         # a repeated or older sample
            self.t = t
            self.x = np.column_stack([p, np.zeros(3) if v is None else v, np.zeros(3)])
            self.P = np.stack([np.diag([sp ** 2, sv ** 2, 1.0]) for sp, sv in
                               zip(c.axes("position_noise"), c.axes("velocity_noise"))])
        else:
            F, G, Q = self._transition(t - self.t)
            H = _H_PV if v is not None else _H_P
            for i, (sp, sv) in enumerate(zip(c.axes("position_noise"),
                                             c.axes("velocity_noise"))):
                R = np.diag([sp ** 2, sv ** 2]) if v is not None else np.array([[sp ** 2]])
                x = F @ self.x[i] + G * self._a[i]
                P = F @ self.P[i] @ F.T + Q
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                z = np.array([p[i]] if v is None else [p[i], v[i]])
                self.x[i] = x + K @ (z - H @ x)
                self.P[i] = (np.eye(3) - K @ H) @ P
            self.t = t
        if np.all(np.isfinite(att)) and math.isfinite(thrust_ratio):
            self._a = _specific_force(att, thrust_ratio, self.g)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(p, v) predicted to the autopilot time ``t`` and the lead used [s] (clipped to
        [0, max_lead_s])."""
        lead = min(max(0.0, t - self.t), self.config.max_lead_s)
        F, G = _kinematics(lead, self.config.drag)
        x = self.x @ F.T + np.outer(self._a, G)
        return x[:, 0], x[:, 1], lead
