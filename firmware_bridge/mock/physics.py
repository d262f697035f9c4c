"""A plain, deterministic quadrotor simulator for the mocked vehicle (paper Section 4, eq. 25).

State (all in the world NED frame: x north, y east, z *down*; the ground is z = 0, so the
altitude is ``-p[2]``):

- position ``p`` [m] and velocity ``v`` [m/s];
- attitude ``att = (roll, pitch, yaw)`` [rad], ZYX Euler angles, and the roll and pitch rates.
  The inner attitude loop is PX4's as identified on its SIH quadrotor
  (``designs/px4_sih.identified.toml``): roll and pitch follow
  ``φ'' = ω_n² (φ_c(t - τ) - φ) - 2 ζ ω_n φ'`` with ω_n = 8.667 rad/s, ζ = 0.882 and a dead time
  τ = 1/30 s (10/50/90 % of a step at 94/215/417 ms; PX4 SIH: 100/222/418 ms); yaw follows a
  first-order lag of 0.27 s.

Translational dynamics, eq. (25) written in the world frame (``R`` rotates body to world)::

    p' = v
    v' = g e3 - (T / m) R e3 + a_dist - c_drag v

The thrust ``T`` follows from the normalised throttle through PX4's thrust model
(``THR_MDL_FAC`` = f): ``t(u) = (1 - f) u + f u^2``, scaled so that the hover throttle gives
``m g``. With f = 0 (default) the curve is linear: ``T = u / u_hover * m g``.

A positive roll tilts the thrust vector towards +y: ``-(T/m) R e3 = (T/m)(0, sin(roll), ...)``
at zero pitch and yaw, which is the paper's ``v_v' = g phi`` after linearisation.

Disturbances (accelerations, m/s^2) are the paper's two tests:

- :class:`Wind` -- a desk fan at (p_y, altitude) = (2.5 m, 1 m) blowing towards -y, whose push
  decays with the distance to the fan, with a small downward component and a slow
  deterministic gust. Sized so that the paper's wind-test references get at most 0.3 m/s^2
  laterally (large wind) and the field stays inside the controller's certified envelope
  (|a_y| <= 0.5 m/s^2, with 0.1 m/s^2 left for what the identified attitude loop misses).
- :class:`Bungee` -- a resistance band from the anchor at the origin: ``k_c (|p| - l_c)``
  towards the anchor when taut, nothing when slack, plus the band's weight.

Integration is classical RK4 with a fixed internal step (2 ms by default); ground contact is a
projection after each internal step. Everything is deterministic; sensor noise (optional) comes
from a seeded generator and never touches the ground truth.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from firmware_bridge.conventions import MISSION_HOLDS

__all__ = [
    "G",
    "MASS",
    "ATTITUDE_OMEGA_N",
    "ATTITUDE_ZETA",
    "ATTITUDE_DELAY",
    "YAW_TAU",
    "DRAG",
    "WIND_LEVELS",
    "WIND_TEST_REFERENCES",
    "BUNGEE_TEST_REFERENCES",
    "VehicleParams",
    "Wind",
    "Bungee",
    "Disturbance",
    "Measurement",
    "Sensor",
    "Quadrotor",
    "rotation_matrix",
    "wrap_angle",
]

G = 9.8
"""Gravitational acceleration of the paper [m/s^2]."""
MASS = 1.87
"""The paper's drone mass [kg]."""
ATTITUDE_OMEGA_N = 8.666838267327233
"""Natural frequency [rad/s] of PX4 SIH's roll and pitch loop (``apc identify``)."""
ATTITUDE_ZETA = 0.8819828180518227
"""Damping ratio of that loop."""
ATTITUDE_DELAY = 1.0 / 30.0
"""Its dead time [s]."""
YAW_TAU = 0.27
#: Linear drag [1/s] of PX4 SIH's vehicle (SIH_KDV / SIH_MASS = 1.0 / 1.0), which the mocap
#: rig's flights show (designs/px4_sih.identified.toml).
DRAG = 1.0
"""Time constant of the first-order yaw response [s]."""

WIND_LEVELS = {"none": 0.0, "small": 1.0 / 3.0, "middle": 2.0 / 3.0, "large": 1.0}
"""Fan settings as a fraction of the large wind."""

WIND_TEST_REFERENCES = tuple((y, alt) for y, alt, _ in MISSION_HOLDS["wind-test"])
"""The paper's wind-test references A, B, C as (p_y, altitude) [m]."""
BUNGEE_TEST_REFERENCES = tuple((y, alt) for y, alt, _ in MISSION_HOLDS["bungee-test"])
"""The paper's bungee-test references D, E, F as (p_y, altitude) [m]."""



def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rotation_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body-to-world rotation matrix of ZYX Euler angles (the paper's ``R`` of eq. 25).

    Parameters
    ----------
    roll, pitch, yaw : float
        Euler angles [rad].

    Returns
    -------
    numpy.ndarray
        The 3x3 rotation matrix.
    """
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, cp * sr, cp * cr],
    ])


def _thrust_axis(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """``R e3``: the body z axis (down through the rotors) in the world frame."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cp * cr)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the quadrotor.

    Parameters
    ----------
    mass : float
        Mass [kg] (paper: 1.87).
    g : float
        Gravitational acceleration [m/s^2] (paper: 9.8).
    hover_throttle : float
        Normalised throttle in (0, 1) that gives ``T = m g``.
    thrust_model_factor : float
        PX4's ``THR_MDL_FAC`` in [0, 1]: 0 is a linear thrust curve, 1 a quadratic one.
    attitude_omega_n, attitude_zeta, attitude_delay : float
        Natural frequency [rad/s], damping ratio and dead time [s] of the second-order roll
        and pitch response.
    yaw_tau : float
        Time constant of the first-order yaw response [s].
    drag : float
        Linear drag coefficient [1/s] (acceleration ``-drag * v``); 0 disables drag.
    """

    mass: float = MASS
    g: float = G
    hover_throttle: float = 0.49
    thrust_model_factor: float = 0.0
    attitude_omega_n: float = ATTITUDE_OMEGA_N
    attitude_zeta: float = ATTITUDE_ZETA
    attitude_delay: float = ATTITUDE_DELAY
    yaw_tau: float = YAW_TAU
    drag: float = DRAG

    def __post_init__(self):
        positive = (self.mass, self.g, self.attitude_omega_n, self.attitude_zeta, self.yaw_tau)
        if not (all(v > 0 for v in positive) and self.attitude_delay >= 0 and self.drag >= 0):
            raise ValueError("mass, g, the attitude loop's ω_n, ζ and yaw_tau must be positive, "
                             "its dead time and the drag non-negative")
        if not 0.0 < self.hover_throttle < 1.0:
            raise ValueError(f"hover_throttle must lie in (0, 1), got {self.hover_throttle}")
        if not 0.0 <= self.thrust_model_factor <= 1.0:
            raise ValueError("thrust_model_factor must lie in [0, 1], got "
                             f"{self.thrust_model_factor}")

    def _curve(self, u: float) -> float:
        f = self.thrust_model_factor
        return (1.0 - f) * u + f * u * u

    def thrust(self, throttle: float) -> float:
        """Total thrust [N] of a normalised throttle (clipped to [0, 1])."""
        u = min(1.0, max(0.0, float(throttle)))
        return self._curve(u) / self._curve(self.hover_throttle) * self.mass * self.g

    def throttle_for(self, thrust: float) -> float:
        """Normalised throttle in [0, 1] that produces ``thrust`` [N] (inverse thrust curve)."""
        t = max(0.0, float(thrust)) / (self.mass * self.g) * self._curve(self.hover_throttle)
        f = self.thrust_model_factor
        u = t if f == 0.0 else (-(1.0 - f) + math.sqrt((1.0 - f) ** 2 + 4.0 * f * t)) / (2.0 * f)
        return min(1.0, max(0.0, u))


@dataclass(frozen=True)
class Wind:
    """The desk fan of the paper's wind test, as an acceleration field.

    The fan sits at ``(fan_x, fan_y, altitude fan_altitude)`` and blows towards -y. At the
    distance ``d`` from the fan the lateral push is ``-level * peak_accel / (1 + (d / decay)^2)``
    (along -y), with a downward part ``down_ratio`` times as large, both scaled by a slow gust
    ``1 + gust_fraction * sin(2 pi t / gust_period)``.

    With the defaults (large wind: peak 0.38 m/s^2 at the fan, decay length 2.6 m) the wind
    at the paper's references (p_y, altitude) = (1, 1), (-1, 1), (-1, 2) is 0.285, 0.135, 0.13
    m/s^2 laterally (0.30 at the gust peak at the closest one), middle and small wind are 2/3
    and 1/3 of that. Anywhere in space the large wind stays below 0.40 m/s^2 laterally and
    0.10 m/s^2 downwards, and it changes by at most about 0.0005 m/s^2 per 1/30 s from the
    gust and 0.0032 m/s^2 per 1/30 s per (m/s) of flight speed from its spatial gradient --
    inside the certified envelope |a_y| <= 0.5, a_down in [-0.3, 1.5], 0.015 per step, with
    0.1 m/s^2 of the lateral bound left for what the attitude model misses. Behind the fan
    (p_y > 2.5 m, outside the flight volume |p_y| <= 2.5 m of the design) the model is not
    meaningful.

    Parameters
    ----------
    level : str
        ``"none"``, ``"small"``, ``"middle"`` or ``"large"``.
    """

    level: str = "none"
    fan_x: float = 0.0
    fan_y: float = 2.5
    fan_altitude: float = 1.0
    peak_accel: float = 0.38
    decay: float = 2.6
    down_ratio: float = 0.25
    gust_fraction: float = 0.05
    gust_period: float = 8.0

    def __post_init__(self):
        if self.level not in WIND_LEVELS:
            raise ValueError(f"wind level must be one of {sorted(WIND_LEVELS)}, got {self.level!r}")
        if not (self.peak_accel >= 0 and self.decay > 0 and self.gust_period > 0
                and 0 <= self.gust_fraction < 1 and self.down_ratio >= 0):
            raise ValueError("wind parameters out of range")

    @property
    def scale(self) -> float:
        """Fraction of the large wind for this level."""
        return WIND_LEVELS[self.level]

    def gust(self, t: float) -> float:
        """Multiplicative gust factor at time ``t`` [s]."""
        return 1.0 + self.gust_fraction * math.sin(2.0 * math.pi * t / self.gust_period)

    def acceleration(self, p, t: float) -> np.ndarray:
        """Wind acceleration [m/s^2] (NED) at position ``p`` (NED, m) and time ``t`` [s]."""
        return np.array(self.components(p, t))

    def components(self, p, t: float) -> tuple[float, float, float]:
        """:meth:`acceleration` as three floats (the integrator's)."""
        s = self.scale
        if s == 0.0:
            return (0.0, 0.0, 0.0)
        dx = p[0] - self.fan_x
        dy = p[1] - self.fan_y
        dz = p[2] + self.fan_altitude
        d2 = dx * dx + dy * dy + dz * dz
        lateral = s * self.peak_accel / (1.0 + d2 / (self.decay * self.decay)) * self.gust(t)
        return (0.0, -lateral, self.down_ratio * lateral)


@dataclass(frozen=True)
class Bungee:
    """The resistance band of the paper's bungee test.

    When attached, the band pulls with ``F = k_c (|p - anchor| - l_c)`` [N] towards the anchor
    while taut (``|p - anchor| > l_c``) and not at all while slack, and its own weight adds a
    constant downward acceleration ``weight_accel`` [m/s^2].

    The default ``k_c = 17.45 N/m`` makes the downward pull plus the band's weight reach the
    certified bound of 1.5 m/s^2 at ``|p| = 1.85 m`` directly above the anchor
    (``k_c = (1.5 - 0.1) * 1.87 / 0.15``): the references (p_y, altitude) = (0, 2) and
    (-0.5, 2) (|p| = 2.0 and 2.06 m) are then unreachable and (-0.5, 1.5) (|p| = 1.58 m,
    slack) is reachable.

    Parameters
    ----------
    k_c : float
        Elastic coefficient [N/m].
    l_c : float
        Nominal (slack) length [m].
    anchor : tuple of float
        Anchor point (NED) [m].
    weight_accel : float
        Downward acceleration of the band's weight [m/s^2].
    """

    k_c: float = 17.45
    l_c: float = 1.7
    anchor: tuple[float, float, float] = (0.0, 0.0, 0.0)
    weight_accel: float = 0.1

    def __post_init__(self):
        if not (self.k_c >= 0 and self.l_c > 0 and self.weight_accel >= 0):
            raise ValueError("bungee needs k_c >= 0, l_c > 0, weight_accel >= 0")

    def force(self, p) -> np.ndarray:
        """Elastic force [N] (NED) on the drone at position ``p``; zero when slack."""
        return np.array(self._pull(p))

    def _pull(self, p) -> tuple[float, ...]:
        """:meth:`force` as three floats."""
        r = [float(p[i]) - float(self.anchor[i]) for i in range(3)]
        dist = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        if dist <= self.l_c:
            return (0.0, 0.0, 0.0)
        pull = -self.k_c * (dist - self.l_c)
        return tuple(pull * ri / dist for ri in r)

    def acceleration(self, p, mass: float) -> np.ndarray:
        """Acceleration [m/s^2] (NED) from the band: elastic pull plus the band's weight."""
        return np.array(self.components(p, mass))

    def components(self, p, mass: float) -> tuple[float, float, float]:
        """:meth:`acceleration` as three floats (the integrator's)."""
        f = self._pull(p)
        return (f[0] / mass, f[1] / mass, f[2] / mass + self.weight_accel)


@dataclass(frozen=True)
class Disturbance:
    """All external accelerations: an optional wind and an optional bungee."""

    wind: Wind = field(default_factory=Wind)
    bungee: Bungee | None = None

    def acceleration(self, p, t: float, mass: float) -> np.ndarray:
        """Total disturbance acceleration [m/s^2] (NED) at position ``p`` and time ``t``."""
        return np.array(self.components(p, t, mass))

    def components(self, p, t: float, mass: float) -> tuple[float, ...]:
        """:meth:`acceleration` as three floats (the integrator's)."""
        a = self.wind.components(p, t)
        if self.bungee is None:
            return a
        b = self.bungee.components(p, mass)
        return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@dataclass(frozen=True)
class Measurement:
    """What the vehicle reports: position, velocity, attitude and attitude rate (NED)."""

    t: float
    p: np.ndarray
    v: np.ndarray
    att: np.ndarray
    rates: np.ndarray


class Sensor:
    """Additive Gaussian measurement noise from a seeded generator.

    Parameters
    ----------
    pos_std, vel_std, att_std : float
        Standard deviations of position [m], velocity [m/s] and attitude [rad] noise.
    seed : int
        Seed of the generator; the same seed gives the same noise sequence.
    """

    def __init__(self, pos_std: float = 0.0, vel_std: float = 0.0, att_std: float = 0.0,
                 seed: int = 0):
        if min(pos_std, vel_std, att_std) < 0:
            raise ValueError("noise standard deviations must be non-negative")
        self.std = (float(pos_std), float(vel_std), float(att_std))
        self._rng = np.random.default_rng(seed)

    def _noisy(self, x: np.ndarray, std: float) -> np.ndarray:
        return x + self._rng.normal(0.0, std, 3) if std > 0 else x.copy()

    def measure(self, quad: "Quadrotor") -> Measurement:
        """Noisy copy of the quadrotor's current state."""
        ps, vs, as_ = self.std
        return Measurement(quad.t, self._noisy(quad.p, ps), self._noisy(quad.v, vs),
                           self._noisy(quad.att, as_), quad.attitude_rates())


class Quadrotor:
    """The quadrotor of eq. (25) with PX4's attitude loop (see the module doc) and ground
    contact.

    Parameters
    ----------
    params : VehicleParams
        Physical parameters.
    disturbance : Disturbance
        External accelerations (wind, bungee).
    position : sequence of float
        Initial position (NED) [m]; the default (0, 0, 0) is on the ground.
    internal_dt : float
        Fixed internal integration step [s]; :meth:`step` splits any interval into equal
        sub-steps no longer than this.
    """

    def __init__(self, params: VehicleParams | None = None, disturbance: Disturbance | None = None,
                 position=(0.0, 0.0, 0.0), internal_dt: float = 0.002):
        if not internal_dt > 0:
            raise ValueError("internal_dt must be positive")
        self.params = params or VehicleParams()
        self.disturbance = disturbance or Disturbance()
        self.internal_dt = float(internal_dt)
        self.t = 0.0
        self.p = np.array(position, dtype=float).reshape(3)
        if self.p[2] > 0:
            raise ValueError("the initial position is below the ground (z > 0 in NED)")
        self.v = np.zeros(3)
        self.att = np.zeros(3)
        self.att_rate = np.zeros(2)               # roll and pitch rates
        self.att_cmd = np.zeros(3)                # the command acting now (after the dead time)
        self._pending: deque = deque()            # (time it acts, command)
        self.throttle = 0.0
        self.contact = self.p[2] >= 0.0 and self._resting()

    # -- commands and outputs ------------------------------------------------------------------
    def set_command(self, roll: float, pitch: float, yaw: float, throttle: float) -> None:
        """Hold an attitude command [rad] and a normalised throttle (clipped to [0, 1])."""
        cmd = np.array([roll, pitch, yaw], dtype=float)
        if not (np.all(np.isfinite(cmd)) and math.isfinite(throttle)):
            raise ValueError("attitude and throttle commands must be finite")
        self._pending.append((self.t + self.params.attitude_delay, cmd))
        self._apply_due_commands()
        self.throttle = min(1.0, max(0.0, float(throttle)))

    def _apply_due_commands(self) -> None:
        while self._pending and self._pending[0][0] <= self.t + 1e-12:
            self.att_cmd = self._pending.popleft()[1]

    @property
    def thrust(self) -> float:
        """Current total thrust [N]."""
        return self.params.thrust(self.throttle)

    @property
    def altitude(self) -> float:
        """Height above the ground [m] (``-p_z``)."""
        return -float(self.p[2])

    def disturbance_acceleration(self) -> np.ndarray:
        """The disturbance acceleration a_dist [m/s^2] acting now."""
        return self.disturbance.acceleration(self.p, self.t, self.params.mass)

    def attitude_rates(self) -> np.ndarray:
        """Euler-angle rates [rad/s] of the attitude response."""
        return np.array(self._att_dot(self.att, self.att_rate)[:3])

    def measure(self, sensor: Sensor | None = None) -> Measurement:
        """The current state, through ``sensor`` if given (noise-free otherwise)."""
        if sensor is not None:
            return sensor.measure(self)
        return Measurement(self.t, self.p.copy(), self.v.copy(), self.att.copy(),
                           self.attitude_rates())

    # -- dynamics --------------------------------------------------------------------------------
    # The state x = (p, v, att, roll and pitch rates) is integrated as 11 plain floats: at the
    # physics' 500 Hz, numpy's per-call cost on 3-vectors was most of a lockstep flight's time.
    # The arithmetic is numpy's elementwise, in the same order.

    def _att_dot(self, att, rate) -> list[float]:
        """(roll', pitch', yaw', roll'', pitch'')."""
        prm, cmd = self.params, self.att_cmd
        w, z = prm.attitude_omega_n, prm.attitude_zeta
        ww, zw = w * w, 2.0 * z * w
        return [rate[0], rate[1], wrap_angle(cmd[2] - att[2]) / prm.yaw_tau,
                ww * (cmd[0] - att[0]) - zw * rate[0], ww * (cmd[1] - att[1]) - zw * rate[1]]

    def _accel(self, p, v, att, t: float) -> list[float]:
        """g e3 - (T / m) R e3 + a_dist - drag v: the acceleration [m/s^2] (NED), eq. (25)."""
        prm = self.params
        c = self.thrust / prm.mass
        axis = _thrust_axis(*att)
        dist = self.disturbance.components(p, t, prm.mass)
        a = [0.0 - c * axis[0] + dist[0], 0.0 - c * axis[1] + dist[1],
             prm.g - c * axis[2] + dist[2]]
        if prm.drag:
            a = [a[i] - prm.drag * v[i] for i in range(3)]
        return a

    def _resting(self) -> bool:
        """On the ground with a net downward (or zero) force at zero velocity."""
        return self._accel(self.p, (0.0, 0.0, 0.0), self.att, self.t)[2] >= -1e-9

    def _deriv(self, t: float, x: list[float], frozen: bool) -> list[float]:
        p, v, att = x[0:3], x[3:6], x[6:9]
        moving = [0.0] * 6 if frozen else v + self._accel(p, v, att, t)
        return moving + self._att_dot(att, x[9:11])

    def _substep(self, h: float) -> None:
        self._apply_due_commands()
        frozen = self.contact and self._resting()
        x = [*self.p.tolist(), *self.v.tolist(), *self.att.tolist(), *self.att_rate.tolist()]
        t, h2 = self.t, h / 2
        k1 = self._deriv(t, x, frozen)
        k2 = self._deriv(t + h2, [a + h2 * b for a, b in zip(x, k1)], frozen)
        k3 = self._deriv(t + h2, [a + h2 * b for a, b in zip(x, k2)], frozen)
        k4 = self._deriv(t + h, [a + h * b for a, b in zip(x, k3)], frozen)
        h6 = h / 6.0
        x = [xi + h6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
        x[8] = wrap_angle(x[8])
        self.p, self.v = np.array(x[0:3]), np.array(x[3:6])
        self.att, self.att_rate = np.array(x[6:9]), np.array(x[9:11])
        self.t = t + h
        self._ground_contact()

    def _ground_contact(self) -> None:
        """Project onto the ground: no penetration, inelastic touchdown, friction at rest."""
        if self.p[2] < 0.0:
            self.contact = False
            return
        self.p[2] = 0.0
        if self.v[2] > 0.0:
            self.v[:] = 0.0
        self.contact = self._resting()
        if self.contact:
            self.v[:] = 0.0

    def step(self, dt: float) -> None:
        """Advance the state by ``dt`` [s] with the current commands held (zero-order hold).

        The interval is split into ``ceil(dt / internal_dt)`` equal RK4 sub-steps, so the
        result depends only on the state, the commands and ``dt``.
        """
        if not dt >= 0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and non-negative, got {dt}")
        if dt == 0:
            return
        n = max(1, math.ceil(dt / self.internal_dt - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h)
