"""Engagement: who flies the vehicle, the position hold or APC, and the hand-over between them.

The position hold (:class:`.guidance.PositionHold`) flies take-off, landing and every gap; APC
is handed over to at the first step inside X (by a margin of 0.05) where P_N is solved, with
d̂(0) from the hold's integrators (or the estimate APC had before a gap). The steady roll and
thrust the last certified step used are remembered in U_s, for a level hover and for the hold's
integrators when it takes over again. Every input APC returns is checked against U once more
before it is flown (:meth:`Engagement.step`). Where the hold flies to (the ground at arming,
the hover point of a failsafe phase) is the phase's (:mod:`.phases`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from apc_codegen.design.saturation import InputSaturation
from apc_codegen.sim.scenarios import acceleration_disturbance
from firmware_bridge.controllers import StepResult
from firmware_bridge.guidance import PositionHold, Setpoint, ThrustCurve
from firmware_bridge.state import VehicleState
from firmware_bridge.step_record import ControlStep, StepFacts

__all__ = ["Engagement", "Handover", "box"]

log = logging.getLogger(__name__)

INSIDE_X_MARGIN = 0.05
"""How far inside X (on every row of X's inequalities) a state must be for a hand-over."""


@dataclass
class Handover:
    """APC's hand-over: engaged or not, the d̂(0) to restart with, the mission clock."""

    engaged: bool = False
    d_hat0: np.ndarray | None = None         # d̂(0) of the next hand-over (None: the hold's)
    since: float = 0.0                       # when APC was last disengaged
    mission_t0: float = 0.0
    gap_steps: int = 0                       # consecutive steps off the attitude model


def box(P, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of the bounding box of polytope ``P``."""
    h = P.support(np.vstack([np.eye(dim), -np.eye(dim)]))
    return -h[dim:], h[:dim]


class Engagement:
    """The position hold, APC and the hand-over between them, for one flight.

    Parameters
    ----------
    controller : FlownController
        APC (:mod:`.controllers`).
    curve : ThrustCurve
        Throttle of a thrust ratio T/(m g).
    g, period : float
        Gravity [m/s²] and the design's sampling time [s].
    heartbeat_lost : callable
        True while the autopilot's HEARTBEAT is lost (the steady values are then frozen).
    """

    def __init__(self, controller, curve: ThrustCurve, g: float, period: float,
                 heartbeat_lost):
        self.controller, self.art = controller, controller.art
        self.curve, self.g, self.period = curve, g, period
        self.guide = PositionHold(curve, g)
        self.handover = Handover()
        self.steady_roll, self.steady_ratio = 0.0, 1.0
        self.last_d_f = np.zeros(self.art.nd)
        self.u_s_box = box(self.art.sets.U_s, self.art.m)
        self.u_box = box(self.art.U, self.art.m)
        self._saturation = InputSaturation(self.art.U)
        self._heartbeat_lost = heartbeat_lost
        self._clips = 0

    # -- the position hold ------------------------------------------------------------------
    def hold_setpoint(self, ref, st: VehicleState) -> Setpoint:
        """Position hold towards ``ref`` = (p_y, altitude), p_x held at 0."""
        roll, ratio = self.guide.command(ref, (st.p_ned[1], st.altitude),
                                         (st.v_body[1], -st.v_ned[2]), self.period)
        self.note_steady(self.guide.y.integral / self.g, 1.0 + self.guide.z.integral / self.g)
        return Setpoint(roll, self.pitch(st), 0.0, self.curve.throttle(ratio))

    def level(self) -> Setpoint:
        """Level, at the remembered steady thrust."""
        return Setpoint(0.0, 0.0, 0.0, self.curve.throttle(self.steady_ratio))

    def pitch(self, st: VehicleState) -> float:
        """The hold's pitch keeping p_x at 0 (APC flies the lateral plane only)."""
        return self.guide.pitch(0.0, st.p_ned[0], st.v_body[0], self.period)

    def note_steady(self, roll: float, ratio: float, d_f=None) -> None:
        """Remember the steady roll and thrust (for a level hover and the landing), kept in
        U_s; frozen while the HEARTBEAT is lost (the vehicle may not be following us)."""
        if self._heartbeat_lost():
            return
        lo, hi = self.u_s_box
        self.steady_roll = float(np.clip(roll, lo[0], hi[0]))
        self.steady_ratio = 1.0 - float(np.clip(1.0 - ratio, lo[1], hi[1]))
        if d_f is not None:
            self.last_d_f = np.asarray(d_f, float)

    def seed_guide(self) -> None:
        """Start the position hold's integrators at the remembered steady roll and thrust."""
        self.guide.z.integral = self.g * (self.steady_ratio - 1.0)
        self.guide.y.integral = self.g * self.steady_roll

    def u_s_thrust_max(self) -> dict:
        """The largest steady thrust U_s allows, as T/(m g) and as throttle."""
        ratio = 1.0 - float(self.u_s_box[0][1])
        return {"thrust_ratio": ratio, "throttle": self.curve.throttle(ratio)}

    # -- APC ----------------------------------------------------------------------------------
    def apc_setpoint(self, step: StepResult, st: VehicleState, facts: StepFacts) -> Setpoint:
        """The setpoint of APC's input u = (roll, thrust input 1 - T/(m g))."""
        facts.apc = True
        return Setpoint(float(step.u[0]), self.pitch(st), 0.0,
                        self.curve.throttle_of_input(step.u[1]))

    def step(self, st: VehicleState, r: np.ndarray, facts: StepFacts) -> StepResult:
        """One step of APC at ``st`` towards ``r``, its input checked against U."""
        step, clipped = self._clip_to_u(self.controller.step(st.x, r))
        facts.control = ControlStep(r, step, clipped)
        if not step.no_solution:
            self.note_steady(step.u_s[0], 1.0 - step.u_s[1], step.d_f)
        return step

    def _clip_to_u(self, step: StepResult) -> tuple[StepResult, bool]:
        """The controller's input checked against U once more, and clipped into it (U's box
        for the drone: the roll and the thrust input 1 - T/(m g), before the throttle). A clip
        here means the controller returned an input outside U; the step then counts as
        saturated with the larger of the two excesses (logged once per flight)."""
        u, clipped, excess = self._saturation.apply(step.u)
        u_cmd = np.asarray(step.u if step.u_unsat is None else step.u_unsat, float)
        if not clipped:
            return (step if step.u_unsat is not None
                    else dataclasses.replace(step, u_unsat=u_cmd)), False
        self._clips += 1
        if self._clips == 1:
            log.warning("the %s controller returned u = %s outside U (by %.3g): clipped",
                        self.controller.kind, np.array2string(np.asarray(step.u)), excess)
        return dataclasses.replace(step, u=u, u_unsat=u_cmd, saturated=True,
                                   input_excess=max(float(step.input_excess), excess)), True

    # -- the hand-over ------------------------------------------------------------------------
    def guide_estimate(self) -> np.ndarray:
        """d̂(0) for a hand-over from the position hold's integrators (accelerations), which
        enter the design's disturbance (B_d = I) as (t_s²/2 a, t_s a) on (p, v)."""
        return acceleration_disturbance(self.art, -self.guide.y.integral,
                                        -self.guide.z.integral)

    def inside_x(self, st: VehicleState) -> bool:
        """Both the state APC sees and the measured one lie inside X by the margin."""
        X, b = self.art.X, self.art.X.b - INSIDE_X_MARGIN
        return bool(np.all(X.A @ st.x <= b) and np.all(X.A @ st.x_raw <= b))

    def try_engage(self, st: VehicleState, r: np.ndarray,
                   facts: StepFacts) -> StepResult | None:
        """Hand over to APC: restart it here and keep it if P_N is solved at once."""
        if not self.inside_x(st):
            return None
        h = self.handover
        d0 = self.guide_estimate() if h.d_hat0 is None else h.d_hat0
        h.d_hat0 = None
        self.controller.reset(st.x, d0)
        facts.d_hat0 = d0
        step = self.step(st, r, facts)
        h.engaged, h.gap_steps = step.ok, 0
        return step if step.ok else None

    def disengage(self, now: float, d_hat0=None) -> None:
        """APC must be handed over to again (after a gap); the position hold flies meanwhile."""
        self.handover.engaged, self.handover.d_hat0 = False, d_hat0
        self.handover.since = now
        self.seed_guide()

    def count_model_gap(self, off_model: bool) -> int:
        """Consecutive steps of APC off the design's attitude model, this one included."""
        h = self.handover
        h.gap_steps = h.gap_steps + 1 if off_model else 0
        return h.gap_steps
