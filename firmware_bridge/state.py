"""From LOCAL_POSITION_NED, ATTITUDE and the commands sent to the design's state x.

The design names its states (``[vehicle] states`` of the design file, e.g. ``designs/drone.toml``):

- ``p_y``, ``p_z``: position in a NED-like frame (z down) *relative to the hover point*
  (p_y, altitude) = (0, h), the altitude measured from the ground the vehicle stood on when it
  was armed (PX4's local origin need not be on the ground: SIH's is 0.5 m below it);
- ``v_y``, ``v_z``: velocity rotated into the body frame by the yaw of ATTITUDE (``v_v`` and
  ``v_w`` are the older names of the same);
- ``roll``, ``roll_rate``: ATTITUDE's roll and roll rate;
- ``roll_cmd_prev``: the roll command sent one step earlier.

States listed in ``[vehicle] predicted`` are not measured but *predicted*: the bridge runs
their rows of the design model, ``x_p(k+1) = A_pp x_p(k) + B_p u(k)``, on the inputs it sent.
The drone predicts its attitude loop this way (roll, roll rate, delayed command): then those
states follow the model exactly, and what the identified loop misses acts where it physically
does, as a lateral acceleration that D_1 bounds and the disturbance observer estimates, instead
of as noise on the states (the measured roll rate is ±0.35 rad/s off the model from one step
to the next on PX4 SIH). The measured values are kept beside them (``x_raw``), and their gap
(``model_gap``) is watched by the bridge.

Positions and velocities come from :class:`~firmware_bridge.estimator.KinematicFilter` over
every LOCAL_POSITION_NED (:meth:`StateMap.observe`), predicted to the control step; the raw
values stay in ``x_raw``.

A design without names is the paper's drone: (p_y, p_z, v_y, v_z), nothing predicted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from firmware_bridge.estimator import FilterConfig, KinematicFilter

__all__ = ["StateConfig", "VehicleState", "StateMap", "MEASURED", "DEFAULT_STATES"]

#: The quantities the bridge can measure, by state name.
MEASURED = ("p_y", "p_z", "v_y", "v_z", "v_v", "v_w", "roll", "roll_rate", "roll_cmd_prev")
#: The states that come from the position/velocity filter.
_KINEMATIC = ("p_y", "p_z", "v_y", "v_z", "v_v", "v_w")
#: The states of a vehicle design that does not name them (the paper's drone).
DEFAULT_STATES = ("p_y", "p_z", "v_y", "v_z")


@dataclass(frozen=True, eq=False)
class StateConfig:
    """How measurements and commands become the design's state.

    Parameters
    ----------
    hover_altitude : float
        Altitude [m] of the design's origin above the ground.
    names : tuple of str
        The design's states, in order (:data:`MEASURED` names).
    predicted : tuple of str
        The states run on the model instead of measured.
    A, B : numpy.ndarray
        The design model; only the rows of the predicted states are used, and they may
        depend on predicted states and inputs only.
    g : float
        Gravitational acceleration [m/s²] of the design.
    filter : FilterConfig or None
        The position/velocity filter; None hands the autopilot's values on unfiltered.
    """

    hover_altitude: float = 1.6
    names: tuple = DEFAULT_STATES
    predicted: tuple = ()
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    g: float = 9.8
    filter: FilterConfig | None = FilterConfig()

    def __post_init__(self):
        unknown = [s for s in self.names if s not in MEASURED]
        if unknown:
            raise ValueError(f"state names {unknown} are not among {list(MEASURED)}")
        if len(set(self.names)) != len(self.names) or not set(self.predicted) <= set(self.names):
            raise ValueError("state names must be unique and include every predicted state")
        if self.predicted:
            if self.A is None or self.B is None or self.A.shape[0] != len(self.names):
                raise ValueError("predicted states need the design's A and B")
            p = self.predicted_index
            others = np.setdiff1d(np.arange(len(self.names)), p)
            if np.any(np.abs(self.A[np.ix_(p, others)]) > 0):
                raise ValueError(f"the model rows of the predicted states {list(self.predicted)} "
                                 "depend on measured states: they cannot be run on commands")

    @property
    def predicted_index(self) -> list[int]:
        """Positions of the predicted states in x."""
        return [self.names.index(s) for s in self.predicted]

    @classmethod
    def from_artifact(cls, art, filter: FilterConfig | None = FilterConfig()) -> "StateConfig":
        """The configuration a design artifact asks for (its ``[vehicle]`` table; the
        filter takes the vehicle's linear ``drag``)."""
        vehicle = art.extra.get("vehicle", {})
        names = tuple(vehicle.get("states") or DEFAULT_STATES)
        if len(names) != art.n:
            raise ValueError(f"design {art.name!r} has {art.n} states but [vehicle] names "
                             f"{len(names)}: {list(names)}")
        if filter is not None:
            filter = dataclasses.replace(filter, drag=float(vehicle.get("drag", 0.0)))
        return cls(float(vehicle.get("hover_altitude", 0.0)), names,
                   tuple(vehicle.get("predicted") or ()), art.A, art.B,
                   float(vehicle.get("g", 9.8)), filter)


@dataclass(frozen=True)
class VehicleState:
    """One sample of the vehicle as the controller sees it.

    Attributes
    ----------
    stamp_ms : int
        ``time_boot_ms`` of the LOCAL_POSITION_NED it was built from.
    p_ned, v_ned, att, rates : numpy.ndarray
        Position, velocity (NED), (roll, pitch, yaw) and body rates as received.
    v_body : numpy.ndarray
        Velocity rotated by -yaw (x forward, y right, z down).
    altitude : float
        Height [m] above the ground the vehicle was armed on.
    x_raw : numpy.ndarray
        Every state as measured (the predicted ones too, where measurable).
    x : numpy.ndarray
        The state handed to the controller: filtered position and velocity, the predicted
        states from the model.
    model_gap : float
        Measured minus predicted roll [rad] (0 when the roll is not predicted).
    lead_s : float
        How far the filter predicted from its newest sample to this step [s].
    """

    stamp_ms: int
    p_ned: np.ndarray
    v_ned: np.ndarray
    att: np.ndarray
    rates: np.ndarray
    v_body: np.ndarray
    altitude: float
    x_raw: np.ndarray
    x: np.ndarray
    model_gap: float
    lead_s: float = 0.0

    @property
    def finite(self) -> bool:
        """All received numbers are finite."""
        return bool(np.all(np.isfinite(self.p_ned)) and np.all(np.isfinite(self.v_ned))
                    and np.all(np.isfinite(self.att)) and np.all(np.isfinite(self.rates)))


def _rates(attitude) -> np.ndarray:
    return np.array([attitude.rollspeed, attitude.pitchspeed, attitude.yawspeed], float)


class StateMap:
    """Builds :class:`VehicleState` from the newest messages and runs the predicted states.

    Parameters
    ----------
    config : StateConfig
        Frame, names and the model of the predicted states.
    """

    def __init__(self, config: StateConfig):
        self.config = config
        self.ground_z = 0.0
        self._p = config.predicted_index
        self._x_pred: np.ndarray | None = None
        self._last_u: np.ndarray | None = None
        self.filter = (KinematicFilter(config.filter, config.g) if config.filter is not None
                       else None)
        # The states the filter gives (positions, velocities), and the model rows of the
        # predicted ones (fixed: taken once, not at 30 Hz).
        self._kinematic = [i for i, s in enumerate(config.names) if s in _KINEMATIC]
        if self._p:
            self._A_pp = config.A[np.ix_(self._p, self._p)]
            self._B_p = config.B[self._p]

    def set_ground(self, z_ned: float) -> None:
        """The NED z of the ground (taken while the vehicle stands on it, before take-off);
        the filter starts again from here (on the ground it saw no thrust's effect)."""
        if math.isfinite(z_ned):
            self.ground_z = float(z_ned)
        if self.filter is not None:
            self.filter.reset()

    def observe(self, position, attitude) -> None:
        """Take one LOCAL_POSITION_NED (with the newest ATTITUDE, or None) into the filter."""
        if self.filter is None or attitude is None:
            return
        ratio = 1.0 - self._last_u[1] if self._last_u is not None else 0.0
        self.filter.update(position.time_boot_ms * 1e-3,
                           (position.x, position.y, position.z),
                           (position.vx, position.vy, position.vz),
                           (attitude.roll, attitude.pitch, attitude.yaw), ratio)

    def _values(self, p: np.ndarray, v: np.ndarray, att: np.ndarray, rates: np.ndarray) -> dict:
        cy, sy = math.cos(att[2]), math.sin(att[2])
        vb = np.array([cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1], v[2]])
        return {"v_body": vb,
                "p_y": p[1], "p_z": p[2] - self.ground_z + self.config.hover_altitude,
                "v_y": vb[1], "v_z": vb[2], "v_v": vb[1], "v_w": vb[2],
                "roll": att[0], "roll_rate": rates[0],
                "roll_cmd_prev": 0.0 if self._last_u is None else self._last_u[0]}

    def observe_pose(self, pose) -> None:
        """Take one motion-capture pose (:class:`~firmware_bridge.mocap.Pose`) into the
        filter: a position alone at its capture time, with its attitude for the specific
        force."""
        if self.filter is None:
            return
        ratio = 1.0 - self._last_u[1] if self._last_u is not None else 0.0
        self.filter.update(pose.t, pose.p, None, pose.euler, ratio)

    def build(self, position, attitude, lead: float = 0.0) -> VehicleState:
        """The state from the newest LOCAL_POSITION_NED and ATTITUDE; position and velocity
        from the filter, predicted ``lead`` seconds past its newest sample (the time since
        that sample arrived)."""
        p = np.array([position.x, position.y, position.z], float)
        v = np.array([position.vx, position.vy, position.vz], float)
        att = np.array([attitude.roll, attitude.pitch, attitude.yaw], float)
        return self._compose(int(position.time_boot_ms), p, v, att, _rates(attitude), lead)

    def build_mocap(self, pose, attitude, lead: float = 0.0) -> VehicleState:
        """The state from the newest motion-capture pose: its position (and yaw), the
        filter's velocity (a mocap measures none), the autopilot's roll and rates (what its
        attitude loop tracks, and what the predicted roll is compared with); position and
        velocity handed on from the filter, predicted ``lead`` seconds past the pose's
        capture."""
        v = self.filter.x[:, 1].copy() if self.filter is not None and self.filter.ready \
            else np.full(3, np.nan)
        att = np.array([attitude.roll, attitude.pitch, pose.euler[2]], float)
        return self._compose(int(attitude.time_boot_ms), np.asarray(pose.p, float), v, att,
                             _rates(attitude), lead)

    def _compose(self, stamp_ms: int, p: np.ndarray, v: np.ndarray, att: np.ndarray,
                 rates: np.ndarray, lead: float) -> VehicleState:
        measured = self._values(p, v, att, rates)
        x_raw = np.array([measured[s] for s in self.config.names])
        x = x_raw.copy()
        if self.filter is not None and self.filter.ready:
            pf, vf, lead = self.filter.at(self.filter.t + lead)
            filtered = self._values(pf, vf, att, rates)
            x[self._kinematic] = [filtered[self.config.names[i]] for i in self._kinematic]
        gap = 0.0
        if self._p:
            if self._x_pred is None and np.all(np.isfinite(x_raw[self._p])):
                self._x_pred = x_raw[self._p].copy()        # start from the measurement
            if self._x_pred is not None:
                x[self._p] = self._x_pred
            if "roll" in self.config.predicted:
                i = self.config.names.index("roll")
                gap = float(x_raw[i] - x[i])
        return VehicleState(stamp_ms, p, v, att, rates, measured["v_body"],
                            -(p[2] - self.ground_z), x_raw, x, gap, lead)

    def advance(self, u) -> None:
        """The inputs ``u`` (design units) sent this step: run the predicted states one step."""
        u = np.asarray(u, float)
        if not np.all(np.isfinite(u)):
            return
        self._last_u = u.copy()
        if self._p and self._x_pred is not None:
            self._x_pred = self._A_pp @ self._x_pred + self._B_p @ u
