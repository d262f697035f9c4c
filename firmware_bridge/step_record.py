"""One step of the bridge as it happened, and its row of the step log.

:class:`StepFacts` is what a step found and did, as typed values set by the part of the loop
that knows them (the state built, the ground truth and the pose seen, the hand-over, the
controller's step, the setpoint sent). :meth:`StepFacts.row` is the one place where they
become the columns of :func:`.records.columns`; a value the step did not have stays out of the
row (NaN in the log).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_bridge.controllers import StepResult
from firmware_bridge.guidance import Setpoint
from firmware_bridge.state import VehicleState

__all__ = ["StepFacts", "ControlStep", "SentSetpoint"]


@dataclass(frozen=True)
class ControlStep:
    """One step of the controller: the reference, its result (checked against U), whether the
    bridge had to clip it."""

    r: np.ndarray
    step: StepResult
    clipped: bool


@dataclass(frozen=True)
class SentSetpoint:
    """The setpoint the loop computed (``asked``), the one sent (``sent``: in the autopilot's
    frame) and its time_boot_ms."""

    asked: Setpoint
    sent: Setpoint
    stamp_ms: int


@dataclass
class StepFacts:
    """What step ``k`` found and did (None or False: the step had no such thing)."""

    k: int
    t: float
    wall: float
    state_age: float
    phase: int = 0
    hold: int = -1
    state: VehicleState | None = None       # built this step (also when stale)
    truth: object | None = None             # the newest ground truth (.mocap.TruthSample)
    truth_age: float | None = None
    pose: object | None = None              # the newest mocap pose forwarded (.mocap.Pose)
    mocap_age: float | None = None
    ground_set: bool = False
    d_hat0: np.ndarray | None = None        # APC restarted with this d̂(0)
    control: ControlStep | None = None
    apc: bool = False                       # APC's input flown
    setpoint: SentSetpoint | None = None

    def row(self) -> dict:
        """The step-log row (the keys of :func:`.records.columns` this step has)."""
        row = {"k": self.k, "t": self.t, "wall": self.wall, "hold": self.hold,
               "state_age": self.state_age}
        st = self.state
        if self.truth is not None:
            row.update(truth_p=self.truth.p, truth_v=self.truth.v, truth_age=self.truth_age)
        if self.pose is not None:
            row.update(mocap_p=self.pose.p, mocap_age=self.mocap_age)
        if st is not None:
            row.update(stamp_ms=st.stamp_ms, p_ned=st.p_ned, v_ned=st.v_ned, att=st.att,
                       x_raw=st.x_raw, x=st.x, model_gap=st.model_gap, lead_s=st.lead_s)
        if self.ground_set:
            row["ground_set"] = 1
        if self.d_hat0 is not None:
            row.update(reset=1, d_hat0=self.d_hat0)
        if self.control is not None:
            row.update(_control_columns(self.control))
        if self.apc:
            row["apc"] = 1
        if self.setpoint is not None:
            asked, sent = self.setpoint.asked, self.setpoint.sent
            row.update(sent=1, sp_roll=sent.roll, sp_pitch=sent.pitch, sp_yaw=sent.yaw,
                       sp_throttle=sent.throttle, sp_time_boot_ms=self.setpoint.stamp_ms,
                       tilt_offset=(sent.roll - asked.roll, sent.pitch - asked.pitch))
        row["phase"] = self.phase
        return row


def _control_columns(c: ControlStep) -> dict:
    step, t = c.step, c.step.modules_us
    return dict(r=c.r, stepped=1, ok=int(step.ok), fallback=int(step.fallback),
                fallback_count=step.fallback_count, iterations=step.iterations,
                u=step.u, u_cmd=step.u_unsat, saturated=int(step.saturated),
                input_excess=step.input_excess, clipped=int(c.clipped),
                d_hat=step.d_hat, d_f=step.d_f, r_f=step.r_f, x_s=step.x_s,
                u_s=step.u_s, t_observer_us=t["observer"],
                t_reference_us=t["reference"], t_controller_us=t["controller"],
                t_step_us=t["step"])
