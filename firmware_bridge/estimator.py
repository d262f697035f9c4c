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

__all__ = ["FilterConfig", "KinematicFilter"]

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class FilterConfig:
    """Noise levels of :class:`KinematicFilter` (standard deviations).

    Parameters
    ----------
    accel_noise : float
        White acceleration the model misses [m/s²/√Hz].
    bias_walk : float
        Random walk of the acceleration bias [m/s³/√Hz].
    position_noise, velocity_noise : float
        Of the autopilot's position [m] and velocity [m/s].
    max_lead_s : float
        Longest prediction from the newest sample to the control step [s].
    """

    accel_noise: float = 0.1
    bias_walk: float = 0.3
    position_noise: float = 0.01
    velocity_noise: float = 2.0
    max_lead_s: float = 0.1

    def __post_init__(self):
        values = (self.accel_noise, self.bias_walk, self.position_noise, self.velocity_noise,
                  self.max_lead_s)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError("filter noise levels and max_lead_s must be positive and finite")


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
        F = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        G = np.array([dt * dt / 2, dt, 0.0])
        c = self.config
        Q = np.diag([0.0, c.accel_noise ** 2 * dt, c.bias_walk ** 2 * dt])
        return F, G, Q

    def update(self, t: float, p, v, att, thrust_ratio: float) -> None:
        """Take the autopilot's position ``p`` and velocity ``v`` (NED) sampled at its time
        ``t`` [s]; ``att`` and ``thrust_ratio`` (T/(m g)) give the specific force from now on."""
        p, v = np.asarray(p, float), np.asarray(v, float)
        if not (math.isfinite(t) and np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            return
        c = self.config
        if self.t is None or not 0.0 < t - self.t <= 1.0:
            if self.t is not None and t <= self.t:
                return                         # a repeated or older sample
            self.t = t
            self.x = np.column_stack([p, v, np.zeros(3)])
            self.P = np.tile(np.diag([c.position_noise ** 2, c.velocity_noise ** 2, 1.0]),
                             (3, 1, 1))
        else:
            F, G, Q = self._transition(t - self.t)
            H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
            R = np.diag([c.position_noise ** 2, c.velocity_noise ** 2])
            for i in range(3):
                x = F @ self.x[i] + G * self._a[i]
                P = F @ self.P[i] @ F.T + Q
                S = H @ P @ H.T + R
                K = P @ H.T @ np.linalg.inv(S)
                self.x[i] = x + K @ (np.array([p[i], v[i]]) - H @ x)
                self.P[i] = (np.eye(3) - K @ H) @ P
            self.t = t
        if np.all(np.isfinite(att)) and math.isfinite(thrust_ratio):
            self._a = _specific_force(att, thrust_ratio, self.g)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(p, v) predicted to the autopilot time ``t`` and the lead used [s] (clipped to
        [0, max_lead_s])."""
        lead = min(max(0.0, t - self.t), self.config.max_lead_s)
        a = self._a + self.x[:, 2]
        p = self.x[:, 0] + self.x[:, 1] * lead + a * lead * lead / 2
        return p, self.x[:, 1] + a * lead, lead
