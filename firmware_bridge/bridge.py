"""The 30 Hz MAVLink bridge: PX4's offboard sequence around Algorithm 1, with failsafes.

One step of the loop (``Bridge._tick``): wait for the next step (:mod:`.clock`), take what
arrived, build the state x from the newest LOCAL_POSITION_NED and ATTITUDE (:mod:`.state`),
run the handler of the current phase, send exactly one SET_ATTITUDE_TARGET (from STREAMING on;
the stream never stops until DONE) and record the step (:mod:`.records`).

Phases (a small explicit state machine)::

    CONNECTING  wait for the autopilot's HEARTBEAT
    STREAMING   idle setpoints (level, thrust 0); MAV_CMD_SET_MESSAGE_INTERVAL for
                LOCAL_POSITION_NED and ATTITUDE, each ACK checked; wait for the pre-arm bit of
                SYS_STATUS and >= stream_before_offboard_s of setpoints (PX4 needs > 2 Hz first)
    OFFBOARD    MAV_CMD_DO_SET_MODE (1, 6): ACK, then a fresh HEARTBEAT showing OFFBOARD
    ARMING      MAV_CMD_COMPONENT_ARM_DISARM (1): ACK, then a fresh HEARTBEAT showing armed
    TAKEOFF     position hold (:class:`.guidance.PositionHold`) climbing towards the first
                reference; hand-over to APC at the first step inside X where P_N is solved
    MISSION     APC on the mission's references; after a gap (HOLD, REENGAGE) APC is handed
                over to again like at take-off, the position hold flying until P_N is solved
    LANDING     position hold descending, then the thrust ramped down (PX4 detects a landing
                only on low thrust)
    DISARMING   disarm (retried while the autopilot says "not landed"), fresh HEARTBEAT
    DONE
  failsafe states:
    HOLD        no fresh state for > stale_periods periods, or a non-finite one: level hover
                setpoint; resume when the state is back, AUTOPILOT_LAND if it persists
                state_loss_land_s (0.5 s, shorter than PX4's COM_OF_LOSS_T = 1 s)
    AUTOPILOT_LAND  the autopilot lands (AUTO.LAND via DO_SET_MODE); wait for its disarm
    REENGAGE    the HEARTBEAT came back after a loss and the vehicle is no longer in OFFBOARD:
                keep streaming, request OFFBOARD again, then resume
    YIELDED     someone else switched the vehicle out of OFFBOARD while the link was fine:
                the bridge does not fight it, streams on and waits for the disarm
    FAILED      the sequence could not be completed before take-off (nothing is armed)

The controller's fallback (P_N unsolved or not certified: the shifted solution of A.1) is
flown; after ``max_fallback_steps`` consecutive fallbacks the next one starts LANDING. Every
input flown lies in U: the controllers saturate it, and the bridge checks it against U again
before it becomes a setpoint (roll clipped directly, the thrust input 1 - T/(m g) before it is
converted to a throttle).
Ctrl-C / SIGTERM (or :meth:`Bridge.request_stop`) land first; a second request ends the loop
at once.

The HEARTBEAT comes at 1 Hz (PX4's rate is fixed), so its loss cannot be detected in less than
PX4's COM_OF_LOSS_T: ``heartbeat_timeout_s`` is 2.5 s. Its loss changes nothing the bridge sends
(the setpoint stream, which is what COM_OF_LOSS_T watches, never stops); it only makes the
bridge re-check the mode when the HEARTBEAT returns.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from apc_codegen.errors import ApcError
from apc_codegen.saturation import InputSaturation
from apc_codegen.sim import acceleration_disturbance

from .clock import LockstepClock, RealTimeClock
from .commands import Commander, Status
from .controllers import CONTROLLER_KINDS, ControlStep, make_controller
from .guidance import PositionHold, Setpoint, ThrustCurve, attitude_setpoint
from .link import Endpoint, UdpPort
from .missions import load_mission
from .mock_vehicle import parse_signing_key
from .records import StepLog, TlogWriter, companion_paths, summarize
from .state import StateConfig, StateMap, VehicleState
from .telemetry import OFFBOARD_MAIN_MODE, Telemetry

__all__ = ["Phase", "BridgeConfig", "Bridge", "EXIT_CODES", "add_parsers", "cmd_bridge",
           "main"]

log = logging.getLogger(__name__)

_CMD_MODE = mavlink.MAV_CMD_DO_SET_MODE
_CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
_CMD_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_OFFBOARD = (_CUSTOM, OFFBOARD_MAIN_MODE, 0)
_AUTO_LAND = (_CUSTOM, 4, 6)


class Phase(enum.IntEnum):
    """Bridge phases; the step log stores the integer."""

    CONNECTING = 0
    STREAMING = 1
    OFFBOARD = 2
    ARMING = 3
    TAKEOFF = 4
    MISSION = 5
    LANDING = 6
    DISARMING = 7
    DONE = 8
    HOLD = 9
    AUTOPILOT_LAND = 10
    REENGAGE = 11
    YIELDED = 12
    FAILED = 13


_FLYING = {Phase.TAKEOFF, Phase.MISSION, Phase.LANDING, Phase.HOLD}
_NEEDS_STATE = {Phase.TAKEOFF, Phase.MISSION, Phase.LANDING}

#: Process exit status per result.
EXIT_CODES = {"completed": 0, "stopped": 0, "landed-after-failsafe": 5, "autopilot-landed": 5,
              "yielded": 5, "failed": 6, "aborted": 6}


@dataclass(frozen=True)
class BridgeConfig:
    """Everything a flight is configured by (frozen; the CLI fills it from its arguments).

    Parameters
    ----------
    connect : str
        ``udpin:HOST:PORT`` (PX4 SITL's offboard port 14540, the mock's default target) or
        ``udpout:HOST:PORT``; loopback only unless ``allow_remote``.
    allow_remote : bool
        Accept a non-loopback ``connect`` host (a real vehicle or a remote SITL).
    design : str
        Generated controller folder (``generated/drone``).
    mission : str
        ``hover``, ``wind-test``, ``bungee-test`` or a mission file.
    duration_scale : float
        Factor on every hold duration.
    controller : str
        ``c``, ``python`` or ``zero-estimate``.
    log : str, optional
        tlog path; the step log, summary and figures go next to it.
    hover_thrust, thrust_model_factor : float
        Thrust curve (:class:`.guidance.ThrustCurve`).
    lockstep : bool
        Follow the vehicle's simulated time instead of the wall clock.
    autopilot : tuple of int
        The autopilot's (system, component) id: state is accepted from it only.
    system_id, component_id : int
        The bridge's own ids.
    signing_key : bytes, optional
        MAVLink 2 signing key.
    position_rate_hz, attitude_rate_hz : float
        Rates requested for LOCAL_POSITION_NED and ATTITUDE (>= 30 Hz); in lockstep the
        position is asked for at exactly one message per step.
    stream_before_offboard_s : float
        Setpoints streamed before OFFBOARD is requested (>= 1 s).
    stale_periods : float
        State older than this many periods is stale.
    state_loss_land_s, heartbeat_timeout_s : float
        Failsafe timeouts (see the module docstring).
    max_fallback_steps : int
        Consecutive controller fallbacks flown before a landing starts.
    max_model_gap, model_gap_steps : float, int
        The measured roll may differ from the design model's predicted roll by at most
        ``max_model_gap`` [rad] for ``model_gap_steps`` consecutive steps of APC; beyond that
        the vehicle is not flying the identified attitude loop (a wrong design, a failing
        actuator) and the bridge lands. PX4 SIH's largest gap in a wind test is 0.036 rad;
        0.1 rad is a lateral acceleration error of about 1 m/s², twice D_1's bound.
    connect_timeout_s, takeoff_timeout_s, landing_timeout_s : float
        Phase time limits.
    climb_rate, descent_rate, landing_ramp_s : float
        Take-off climb and landing descent [m/s]; thrust ramp-down after touchdown [s].
    max_wall_s : float, optional
        Wall-clock guard: stop (land) after this long, abort at 1.5 times it.
    """

    connect: str = "udpin:127.0.0.1:14540"
    allow_remote: bool = False
    design: str = "generated/drone"
    mission: str = "hover"
    duration_scale: float = 1.0
    controller: str = "c"
    log: str | None = None
    hover_thrust: float = 0.49
    thrust_model_factor: float = 0.0
    lockstep: bool = False
    autopilot: tuple[int, int] = (1, 1)
    system_id: int = 255
    component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    signing_key: bytes | None = None
    position_rate_hz: float = 50.0
    attitude_rate_hz: float = 100.0
    stream_before_offboard_s: float = 1.2
    stale_periods: float = 3.0
    state_loss_land_s: float = 0.5
    heartbeat_timeout_s: float = 2.5
    max_fallback_steps: int = 15
    max_model_gap: float = 0.1
    model_gap_steps: int = 15
    connect_timeout_s: float = 30.0
    takeoff_timeout_s: float = 30.0
    landing_timeout_s: float = 60.0
    climb_rate: float = 0.6
    descent_rate: float = 0.4
    landing_ramp_s: float = 1.0
    max_wall_s: float | None = None

    def __post_init__(self):
        object.__setattr__(self, "signing_key", parse_signing_key(self.signing_key))
        object.__setattr__(self, "autopilot", tuple(int(v) for v in self.autopilot))
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {CONTROLLER_KINDS}")
        if min(self.position_rate_hz, self.attitude_rate_hz) < 30.0:
            raise ValueError("position and attitude rates must be at least 30 Hz")
        if self.stream_before_offboard_s < 1.0:
            raise ValueError("stream_before_offboard_s must be at least 1 s (PX4)")
        if not 1 <= self.max_fallback_steps:
            raise ValueError("max_fallback_steps must be at least 1")
        if not (self.max_model_gap > 0 and self.model_gap_steps >= 1):
            raise ValueError("max_model_gap must be positive and model_gap_steps at least 1")
        if not (0 < self.state_loss_land_s < 1.0 and self.stale_periods > 0):
            raise ValueError("state_loss_land_s must lie in (0, 1) s (PX4's COM_OF_LOSS_T)")

    def describe(self) -> dict:
        """JSON-friendly view (the signing key is reduced to whether there is one)."""
        d = dataclasses.asdict(self)
        d["signing_key"] = self.signing_key is not None
        return d


class Bridge:
    """One flight: port, telemetry, clock, controller, state machine and records.

    Parameters
    ----------
    config : BridgeConfig
        The flight's configuration.
    on_step : callable, optional
        ``on_step(bridge)`` after every step, in the loop's thread (tests inject faults).
    """

    def __init__(self, config: BridgeConfig, on_step=None):
        self.config, self.on_step = config, on_step
        self.mission = load_mission(config.mission, config.duration_scale)
        self.controller = make_controller(config.controller, config.design)
        self.art = self.controller.art
        vehicle = self.art.extra.get("vehicle", {})
        self.hover_altitude = float(vehicle.get("hover_altitude", 0.0))
        self.g = float(vehicle.get("g", 9.8))
        self.period = float(self.art.ts)
        self.tlog = TlogWriter(config.log) if config.log else None
        self.port = UdpPort(Endpoint.parse(config.connect, config.allow_remote),
                            config.system_id, config.component_id,
                            config.autopilot, config.signing_key, tap=self.tlog)
        self.telemetry = Telemetry(config.system_id)
        self.clock = LockstepClock(self.period) if config.lockstep else RealTimeClock(self.period)
        self.commander = Commander(self.port, self.telemetry, config.autopilot)
        self.curve = ThrustCurve(config.hover_thrust, config.thrust_model_factor)
        self.state_map = StateMap(StateConfig.from_artifact(self.art))
        self.guide = PositionHold(self.curve, self.g)
        self.steps = StepLog(self.art.n, self.art.nd)
        self.failsafes: list[dict] = []
        self.phase, self.phase_t0, self.k = Phase.CONNECTING, 0.0, 0
        self.result: str | None = None
        self.steady_ratio, self.last_d_f = 1.0, np.zeros(self.art.nd)
        self._resume, self._await_hb, self._intervals_done = Phase.MISSION, None, 0
        self._hb_lost, self._hb_lost_n, self._mode_mark = False, 0, 0
        self._stop, self._stop_handled, self._abort = 0, False, False
        self._mission_t0, self._land, self._takeoff0 = 0.0, None, None
        self._last_own_hb, self._landing_reason = -math.inf, "completed"
        self._entered_n, self._ap_landing, self.state_problem = 0, False, None
        self.steady_roll, self._engaged, self._resume_d, self._disengaged_t0 = 0.0, False, None, 0.0
        self._reengage_at, self.row, self._gap_n = None, {}, 0
        self._u_s_box = _box(self.art.sets["U_s"], self.art.m)
        self._u_saturation, self._clip_warned = InputSaturation(self.art.U), False
        self._wall0 = time.monotonic()

    # -- public -------------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """The bridge's bound UDP address."""
        return self.port.address

    def request_stop(self) -> None:
        """Land and exit (first call); end the loop at once (second call). Thread-safe."""
        self._stop += 1

    def run(self) -> dict:
        """Fly until DONE or FAILED; returns the summary (records are written if ``log``)."""
        try:
            while self.phase not in (Phase.DONE, Phase.FAILED) and not self._abort:
                self.clock.wait(self._pump)
                self._tick()
                self._guard_wall()
                if self.on_step is not None:
                    self.on_step(self)
        finally:
            self.port.close()
            if self.tlog is not None:
                self.tlog.close()
                if self.tlog.error:
                    log.error("the tlog stopped: %s (%d packets not logged; control went on)",
                              self.tlog.error, self.tlog.dropped)
        return self.finish()

    def finish(self) -> dict:
        """Summary of the flight; with a log, the step log and the summary are written."""
        if self.result is None:
            self.result = "aborted" if self._abort else "failed"
        summary = summarize(self.steps.arrays(), self.art, self.mission, self.curve,
                            self._run_facts())
        if self.config.log:
            summary["tlog"] = self.tlog.facts()
            paths = companion_paths(self.config.log)
            try:
                self.steps.save(paths["steps"], [p.name for p in Phase], self._meta())
                paths["summary"].write_text(json.dumps(summary, indent=1) + "\n")
            except OSError as exc:              # the flight is over; report, do not raise
                summary["records_error"] = f"{exc.filename or self.config.log}: {exc.strerror}"
                log.error("the flight records could not be written: %s",
                          summary["records_error"])
        return summary

    # -- loop ---------------------------------------------------------------------------------
    def _pump(self, timeout: float) -> list:
        msgs = self.port.receive(timeout)
        tel = self.telemetry
        for msg in msgs:
            t = self.clock.stamp(msg)
            tel.update(msg, t)
            if tel.position is not None and tel.position.msg is msg:   # the autopilot's
                self.state_map.observe(msg, tel.attitude.msg if tel.attitude else None)
        return msgs

    def _guard_wall(self) -> None:
        limit = self.config.max_wall_s
        if limit is None:
            return
        elapsed = time.monotonic() - self._wall0
        if elapsed > limit and not self._stop:
            log.warning("wall-clock guard of %.0f s reached: landing", limit)
            self.request_stop()
        if elapsed > 1.5 * limit:
            self._abort = True

    def _tick(self) -> None:
        now = self.clock.now()
        self.row = {"k": self.k, "t": now, "wall": time.monotonic(), "hold": -1,
                    "state_age": self.telemetry.state_age(now)}
        phase = self.phase
        state = self._state(now) if phase is not Phase.CONNECTING else None
        self._watch_link(now)
        self._watch_stop(now)
        if self._abort:
            return
        sp = _HANDLERS[self.phase](self, now, state)
        if sp is not None:
            self._send_setpoint(sp, state, now)
        self._own_heartbeat(now)
        self.row["phase"] = int(phase)
        self.steps.append(**self.row)
        self.k += 1

    def _state(self, now: float) -> VehicleState | None:
        """The state of this step, or None (``self.state_problem`` says why)."""
        tel = self.telemetry
        if tel.position is None or tel.attitude is None:
            self.state_problem = "no-state"
            return None
        # The filter predicts its newest sample to this step by the time since it arrived
        # (PX4 SITL's clock runs about 2 % slower than the wall clock: no common time axis).
        st = self.state_map.build(tel.position.msg, tel.attitude.msg, now - tel.position.t)
        self.row.update(stamp_ms=st.stamp_ms, p_ned=st.p_ned, v_ned=st.v_ned, att=st.att,
                        x_raw=st.x_raw, x=st.x, model_gap=st.model_gap, lead_s=st.lead_s)
        limit = self.config.stale_periods * self.period + 1e-6
        if now - tel.position.t > limit or now - tel.attitude.t > limit:
            self.state_problem = "stale-state"
            return None
        if not (st.finite and np.all(np.isfinite(st.x))):
            self.state_problem = "non-finite-state"
            return None
        self.state_problem = None
        return st

    def _send_setpoint(self, sp: Setpoint, st: VehicleState | None, now: float) -> None:
        stamp = st.stamp_ms if st is not None else int(round(now * 1000.0))
        self.port.send(attitude_setpoint(self.port.mav, self.config.autopilot, sp, stamp))
        self.clock.sent_setpoint()
        self.state_map.advance((sp.roll, 1.0 - self.curve.ratio(sp.throttle)))
        self.row.update(sent=1, sp_roll=sp.roll, sp_pitch=sp.pitch, sp_yaw=sp.yaw,
                        sp_throttle=sp.throttle, sp_time_boot_ms=stamp)

    def _own_heartbeat(self, now: float) -> None:
        if now - self._last_own_hb >= 1.0:
            self._last_own_hb = now
            self.port.send(self.port.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE))

    # -- transitions --------------------------------------------------------------------------
    def _enter(self, phase: Phase, now: float) -> None:
        if phase is not self.phase:
            log.info("t=%.2f %s -> %s", now, self.phase.name, phase.name)
        self.phase, self.phase_t0, self._await_hb = phase, now, None
        self._entered_n = self.telemetry.received
        self.commander.cancel()

    def _event(self, now: float, kind: str, action: str) -> None:
        log.warning("t=%.2f failsafe %s in %s: %s", now, kind, self.phase.name, action)
        self.failsafes.append({"t": round(now, 3), "phase": self.phase.name, "kind": kind,
                               "action": action})

    def _fail(self, now: float, why: str) -> None:
        log.error("t=%.2f %s", now, why)
        self.result = f"failed: {why}"
        self._enter(Phase.FAILED, now)

    def _done(self, now: float, result: str) -> None:
        self.result = result
        self._enter(Phase.DONE, now)

    def _confirm(self, now: float, command: int, params: tuple, confirmed) -> str:
        """Send ``command`` until accepted, then wait for a fresh HEARTBEAT where
        ``confirmed()`` holds; returns "pending", "confirmed" or "refused"."""
        if self._await_hb is None:
            status = self.commander.run(command, params, now)
            if status is Status.FAILED:
                return "refused"
            if status is Status.ACCEPTED:
                self._await_hb = self.commander.acked_at
            return "pending"
        if self.telemetry.heartbeat_after(self._await_hb) is None:
            return "pending"
        self._await_hb = None
        return "confirmed" if confirmed() else "pending"

    # -- watchers -----------------------------------------------------------------------------
    def _watch_link(self, now: float) -> None:
        tel, hb = self.telemetry, self.telemetry.heartbeat
        if self.phase in (Phase.CONNECTING, Phase.DONE, Phase.FAILED) or hb is None:
            return
        if not self._hb_lost and now - hb.t > self.config.heartbeat_timeout_s:
            self._hb_lost, self._hb_lost_n = True, tel.received
            self._event(now, "heartbeat-lost", "keep streaming")
        elif self._hb_lost and tel.heartbeat_after(self._hb_lost_n) is not None:
            self._hb_lost = False
            self._mode_mark = tel.heartbeat.n
            lost_offboard = self.phase in _FLYING and tel.armed and not tel.offboard
            self._event(now, "heartbeat-returned",
                        "re-engage OFFBOARD" if lost_offboard else "continue")
            if lost_offboard:
                self._resume = self._resume if self.phase is Phase.HOLD else self.phase
                self._reengage_at = None
                self._enter(Phase.REENGAGE, now)
        elif (not self._hb_lost and self.phase in _FLYING
              and tel.heartbeat_after(self._mode_mark) is not None
              and not (tel.offboard and tel.armed)):
            self._mode_changed(now)

    def _mode_changed(self, now: float) -> None:
        """OFFBOARD or armed lost while the link is fine: a landing that ended, or a take-over."""
        if self.phase is Phase.LANDING and self._land and self._land["t_touch"] is not None \
                and not self.telemetry.armed:
            self._done(now, self._landing_reason)          # PX4 disarmed after touchdown
            return
        self._event(now, "mode-changed", "yield to the autopilot")
        self._enter(Phase.YIELDED, now)

    def _watch_stop(self, now: float) -> None:
        if self._stop > 1:
            self._abort, self.result = True, "aborted"
            return
        if not self._stop or self._stop_handled:
            return
        self._stop_handled = True
        phase = self.phase
        if phase in (Phase.CONNECTING, Phase.STREAMING, Phase.OFFBOARD):
            self._event(now, "stop-requested", "exit (not armed)")
            self._done(now, "stopped")
        elif phase is Phase.ARMING:
            self._event(now, "stop-requested", "disarm")
            self._landing_reason = "stopped"
            self._enter(Phase.DISARMING, now)
        elif phase in (Phase.TAKEOFF, Phase.MISSION, Phase.REENGAGE):
            self._event(now, "stop-requested", "land")
            self._begin_landing(now, "stopped")
        elif phase is Phase.HOLD:
            self._event(now, "stop-requested", "land when the state is back")
            self._landing_reason, self._resume, self._land = "stopped", Phase.LANDING, None

    # -- phases before take-off ----------------------------------------------------------------
    def _idle(self) -> Setpoint:
        return Setpoint(0.0, 0.0, 0.0, 0.0)

    def _level(self) -> Setpoint:
        return Setpoint(0.0, 0.0, 0.0, self.curve.throttle(self.steady_ratio))

    def _connecting(self, now: float, st) -> Setpoint | None:
        if self.telemetry.heartbeat is not None:
            self._enter(Phase.STREAMING, now)
            return self._idle()
        if time.monotonic() - self._wall0 > self.config.connect_timeout_s:
            self._fail(now, f"no HEARTBEAT from system {self.config.autopilot[0]} component "
                            f"{self.config.autopilot[1]} on {self.config.connect} within "
                            f"{self.config.connect_timeout_s:.0f} s")
        return None

    def _streaming(self, now: float, st) -> Setpoint:
        position_rate = 1.0 / self.period if self.config.lockstep else self.config.position_rate_hz
        rates = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, position_rate),
                 (mavlink.MAVLINK_MSG_ID_ATTITUDE, self.config.attitude_rate_hz))
        if self._intervals_done < len(rates):
            msg_id, rate = rates[self._intervals_done]
            status = self.commander.run(_CMD_INTERVAL, (msg_id, 1e6 / rate), now)
            if status is Status.FAILED:
                self._fail(now, self.commander.last_error)
            self._intervals_done += status is Status.ACCEPTED
        elif (self.telemetry.prearm_ok
              and now - self.phase_t0 >= self.config.stream_before_offboard_s):
            self._enter(Phase.OFFBOARD, now)
        if now - self.phase_t0 > self.config.connect_timeout_s:
            self._fail(now, "the pre-arm checks did not pass (SYS_STATUS PREARM_CHECK)")
        return self._idle()

    def _offboard(self, now: float, st) -> Setpoint:
        res = self._confirm(now, _CMD_MODE, _OFFBOARD, lambda: self.telemetry.offboard)
        if res == "confirmed":
            self._enter(Phase.ARMING, now)
        elif res == "refused" or now - self.phase_t0 > 10.0:
            self._fail(now, f"OFFBOARD not entered: {self.commander.last_error or 'timeout'}")
        return self._idle()

    def _arming(self, now: float, st) -> Setpoint:
        res = self._confirm(now, _CMD_ARM, (1.0,), lambda: self.telemetry.armed)
        if res == "confirmed":
            self._mode_mark = self.telemetry.heartbeat.n
            if self.telemetry.position is not None:        # still on the ground: altitude 0
                self.state_map.set_ground(self.telemetry.position.msg.z)
                self.row["ground_set"] = 1
            self._enter(Phase.TAKEOFF, now)
        elif res == "refused" or now - self.phase_t0 > 10.0:
            self._fail(now, f"not armed: {self.commander.last_error or 'timeout'}")
        return self._idle()

    # -- flight -------------------------------------------------------------------------------
    def _lost_state(self, now: float) -> Setpoint:
        self._event(now, self.state_problem, "level hover")
        self._resume = self.phase
        self._enter(Phase.HOLD, now)
        return self._level()

    def _hold_setpoint(self, ref, st: VehicleState) -> Setpoint:
        """Position hold towards ``ref`` = (p_y, altitude), p_x held at 0."""
        roll, ratio = self.guide.command(ref, (st.p_ned[1], st.altitude),
                                         (st.v_body[1], -st.v_ned[2]), self.period)
        self._note_steady(self.guide.y.integral / self.g, 1.0 + self.guide.z.integral / self.g)
        return Setpoint(roll, self._pitch(st), 0.0, self.curve.throttle(ratio))

    def _note_steady(self, roll: float, ratio: float, d_f=None) -> None:
        """Remember the steady roll and thrust (for a level hover and the landing), kept in
        U_s; frozen while the HEARTBEAT is lost (the vehicle may not be following us)."""
        if self._hb_lost:
            return
        lo, hi = self._u_s_box
        self.steady_roll = float(np.clip(roll, lo[0], hi[0]))
        self.steady_ratio = 1.0 - float(np.clip(1.0 - ratio, lo[1], hi[1]))
        if d_f is not None:
            self.last_d_f = np.asarray(d_f, float)

    def _seed_guide(self) -> None:
        """Start the position hold's integrators at the remembered steady roll and thrust."""
        self.guide.z.integral = self.g * (self.steady_ratio - 1.0)
        self.guide.y.integral = self.g * self.steady_roll

    def _pitch(self, st: VehicleState) -> float:
        return self.guide.pitch(0.0, st.p_ned[0], st.v_body[0], self.period)

    def _apc_setpoint(self, step: ControlStep, st: VehicleState) -> Setpoint:
        self.row["apc"] = 1
        return Setpoint(float(step.u[0]), self._pitch(st), 0.0,
                        self.curve.throttle_of_input(step.u[1]))

    def _step_controller(self, st: VehicleState, r: np.ndarray) -> ControlStep:
        step, clipped = self._clip_to_u(self.controller.step(st.x, r))
        t = step.modules_us
        self.row.update(r=r, stepped=1, ok=int(step.ok), fallback=int(step.fallback),
                        fallback_count=step.fallback_count, iterations=step.iterations,
                        u=step.u, u_cmd=step.u_unsat, saturated=int(step.saturated),
                        input_excess=step.input_excess, clipped=int(clipped),
                        d_hat=step.d_hat, d_f=step.d_f, r_f=step.r_f, x_s=step.x_s,
                        u_s=step.u_s, t_observer_us=t["observer"],
                        t_reference_us=t["reference"], t_controller_us=t["controller"],
                        t_step_us=t["step"])
        if not step.no_solution:
            self._note_steady(step.u_s[0], 1.0 - step.u_s[1], step.d_f)
        return step

    def _clip_to_u(self, step: ControlStep) -> tuple[ControlStep, bool]:
        """The controller's input checked against U once more, and clipped into it (U's box
        for the drone: the roll and the thrust input 1 - T/(m g), before the throttle). A clip
        here means the controller returned an input outside U; the step then counts as
        saturated with the larger of the two excesses."""
        u, clipped, excess = self._u_saturation.apply(step.u)
        u_cmd = np.asarray(step.u if step.u_unsat is None else step.u_unsat, float)
        if not clipped:
            return (step if step.u_unsat is not None
                    else dataclasses.replace(step, u_unsat=u_cmd)), False
        if not self._clip_warned:
            log.warning("the %s controller returned u = %s outside U (by %.3g): clipped",
                        self.controller.kind, np.array2string(np.asarray(step.u)), excess)
            self._clip_warned = True
        return dataclasses.replace(step, u=u, u_unsat=u_cmd, saturated=True,
                                   input_excess=max(float(step.input_excess), excess)), True

    def _guide_estimate(self) -> np.ndarray:
        """d̂(0) for a hand-over from the position hold's integrators (accelerations), which
        enter the design's disturbance (B_d = I) as (t_s²/2 a, t_s a) on (p, v)."""
        return acceleration_disturbance(self.art, -self.guide.y.integral,
                                        -self.guide.z.integral)

    def _inside_x(self, st: VehicleState) -> bool:
        X = self.art.X
        return bool(np.all(X.A @ st.x <= X.b - 0.05) and np.all(X.A @ st.x_raw <= X.b - 0.05))

    def _try_engage(self, st: VehicleState, r: np.ndarray) -> ControlStep | None:
        """Hand over to APC: restart it here and keep it if P_N is solved at once."""
        if not self._inside_x(st):
            return None
        d0 = self._guide_estimate() if self._resume_d is None else self._resume_d
        self._resume_d = None
        self.controller.reset(st.x, d0)
        self.row.update(reset=1, d_hat0=d0)
        step = self._step_controller(st, r)
        self._engaged = step.ok
        return step if step.ok else None

    def _disengage(self, now: float, d_hat0=None) -> None:
        """APC must be handed over to again (after a gap); the position hold flies meanwhile."""
        self._engaged, self._resume_d, self._disengaged_t0 = False, d_hat0, now
        self._seed_guide()

    def _takeoff(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is None:
            return self._lost_state(now)
        first = self.mission.holds[0]
        step = self._try_engage(st, first.reference(self.hover_altitude))
        if step is not None:
            self._mission_t0 = now
            self._enter(Phase.MISSION, now)
            self.row["hold"] = 0
            return self._apc_setpoint(step, st)
        if now - self.phase_t0 > self.config.takeoff_timeout_s:
            self._event(now, "takeoff-timeout", "land")
            return self._begin_landing(now, "landed-after-failsafe", st)
        if self._takeoff0 is None:
            self._takeoff0 = (now, st.p_ned[1], st.altitude)
        t0, y0, alt0 = self._takeoff0
        dt = now - t0
        y_ref = y0 + float(np.clip(first.p_y - y0, -0.5 * dt, 0.5 * dt))
        alt_ref = min(first.altitude, alt0 + self.config.climb_rate * dt)
        return self._hold_setpoint((y_ref, alt_ref), st)

    def _mission_phase(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is None:
            return self._lost_state(now)
        i = self.mission.hold_at(now - self._mission_t0)
        if i is None:
            return self._begin_landing(now, "completed", st)
        hold = self.mission.holds[i]
        r = hold.reference(self.hover_altitude)
        self.row["hold"] = i
        if not self._engaged:
            step = self._try_engage(st, r)
            if step is None:
                return self._not_engaged(now, (hold.p_y, hold.altitude), st)
        else:
            step = self._step_controller(st, r)
        if step.fallback_count > self.config.max_fallback_steps:
            self._event(now, "controller-fallback",
                        f"land after {step.fallback_count - 1} consecutive fallback steps")
            return self._begin_landing(now, "landed-after-failsafe", st)
        self._gap_n = self._gap_n + 1 if abs(st.model_gap) > self.config.max_model_gap else 0
        if self._gap_n >= self.config.model_gap_steps:
            self._event(now, "attitude-model-mismatch",
                        f"land: the roll left the design's attitude model by more than "
                        f"{self.config.max_model_gap:g} rad for {self._gap_n} steps")
            return self._begin_landing(now, "landed-after-failsafe", st)
        return self._apc_setpoint(step, st)

    def _not_engaged(self, now: float, ref, st: VehicleState) -> Setpoint:
        """P_N not solvable at a re-hand-over: the position hold flies towards the reference;
        land if APC cannot take over within the take-off time limit."""
        if now - self._disengaged_t0 > self.config.takeoff_timeout_s:
            self._event(now, "controller-unavailable", "land")
            return self._begin_landing(now, "landed-after-failsafe", st)
        return self._hold_setpoint(ref, st)

    def _resume_phase(self, now: float) -> None:
        self._enter(self._resume, now)
        if self._resume is Phase.MISSION:
            self._disengage(now, self.last_d_f)

    def _hold_phase(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is not None:
            self._event(now, "state-recovered", f"resume {self._resume.name}")
            self._resume_phase(now)
            return _HANDLERS[self.phase](self, now, st)
        if now - self.phase_t0 >= self.config.state_loss_land_s:
            self._event(now, "state-lost", "the autopilot lands (AUTO.LAND)")
            self._enter(Phase.AUTOPILOT_LAND, now)
        return self._level()

    # -- landing ------------------------------------------------------------------------------
    def _begin_landing(self, now: float, reason: str, st: VehicleState | None = None):
        self._landing_reason = reason
        self._enter(Phase.LANDING, now)
        self._land = None
        self._seed_guide()
        return self._landing(now, st) if st is not None else self._level()

    def _landing(self, now: float, st: VehicleState | None) -> Setpoint:
        land = self._land
        if land is not None and land["t_touch"] is not None:
            return self._ramp_down(now, land)                  # on the ground: no state needed
        if st is None:
            return self._lost_state(now)
        if land is None:
            land = self._land = {"t0": now, "y": st.p_ned[1], "alt0": st.altitude,
                                 "t_touch": None}
        if now - land["t0"] > self.config.landing_timeout_s:
            self._event(now, "landing-timeout", "the autopilot lands (AUTO.LAND)")
            self._enter(Phase.AUTOPILOT_LAND, now)
            return self._level()
        if st.altitude > 0.05 and not self.telemetry.on_ground:
            alt_ref = max(-0.5, land["alt0"] - self.config.descent_rate * (now - land["t0"]))
            return self._hold_setpoint((land["y"], alt_ref), st)
        land["t_touch"], land["ratio"] = now, min(self.steady_ratio, 1.0)
        return self._ramp_down(now, land)

    def _ramp_down(self, now: float, land: dict) -> Setpoint:
        """After touchdown: level, thrust ramped to zero (PX4's land detector), then disarm."""
        frac = 1.0 - (now - land["t_touch"]) / self.config.landing_ramp_s
        if frac <= 0.0:
            self._enter(Phase.DISARMING, now)
            return self._idle()
        return Setpoint(0.0, 0.0, 0.0, self.curve.throttle(land["ratio"] * frac))

    def _disarmed_since_entry(self) -> bool:
        tel = self.telemetry
        return tel.heartbeat_after(self._entered_n) is not None and not tel.armed

    def _disarming(self, now: float, st) -> Setpoint:
        if self._disarmed_since_entry():
            self._done(now, self._landing_reason)          # (also when PX4 disarmed itself)
            return self._idle()
        res = self._confirm(now, _CMD_ARM, (0.0,), lambda: not self.telemetry.armed)
        if res == "confirmed":
            self._done(now, self._landing_reason)
        elif res == "refused":
            self.commander.cancel()                        # "not landed yet": ask again
        if now - self.phase_t0 > 20.0:
            self._fail(now, "the autopilot did not disarm after landing")
        return self._idle()

    # -- failsafe phases ----------------------------------------------------------------------
    def _autopilot_land(self, now: float, st) -> Setpoint:
        tel = self.telemetry
        if self._disarmed_since_entry():
            self._done(now, "autopilot-landed")
            return self._level()
        if self._ap_landing:
            return self._level()
        res = self._confirm(now, _CMD_MODE, _AUTO_LAND, lambda: tel.main_mode == 4)
        if res == "confirmed":
            self._ap_landing = True
        elif res == "refused":
            self.commander.cancel()
        return self._level()

    def _reengage(self, now: float, st: VehicleState | None) -> Setpoint:
        res = self._confirm(now, _CMD_MODE, _OFFBOARD, lambda: self.telemetry.offboard)
        if res == "confirmed":
            self._event(now, "offboard-reengaged", f"resume {self._resume.name}")
            self._mode_mark = self.telemetry.heartbeat.n
            self._resume_phase(now)
        elif res == "refused" or now - self.phase_t0 > 10.0:
            self._event(now, "reengage-refused", "yield to the autopilot")
            self._enter(Phase.YIELDED, now)
        if st is None:
            return self._level()
        if self._reengage_at is None:
            self._reengage_at = (st.p_ned[1], st.altitude)
            self._seed_guide()
        return self._hold_setpoint(self._reengage_at, st)      # the switch-over setpoint

    def _yielded(self, now: float, st) -> Setpoint:
        if self._disarmed_since_entry():
            self._done(now, "yielded")
        return self._level()

    # -- records ------------------------------------------------------------------------------
    def _run_facts(self) -> dict:
        return {"result": self.result, "overruns": self.clock.overruns,
                "failsafes": self.failsafes, "controller": self.controller.kind,
                "design": self.art.name, "design_hash": self.art.hash[:16],
                "lockstep": self.config.lockstep, "period_design_ms": self.period * 1e3,
                "link": self.port.stats.as_dict(), "received": self.telemetry.counts,
                "commands": self.commander.log, "u_s_thrust_max": self._u_s_thrust_max()}

    def _u_s_thrust_max(self) -> dict:
        """The largest steady thrust U_s allows, as T/(m g) and as throttle."""
        ratio = 1.0 - float(self._u_s_box[0][1])
        return {"thrust_ratio": ratio, "throttle": self.curve.throttle(ratio)}

    def _meta(self) -> dict:
        return {"config": self.config.describe(), "design_hash": self.art.hash,
                "mission": {"name": self.mission.name,
                            "holds": [dataclasses.asdict(h) for h in self.mission.holds]},
                "period": self.period, "hover_altitude": self.hover_altitude, "g": self.g,
                "ground_z": self.state_map.ground_z}


def _box(P, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of the bounding box of polytope ``P``."""
    h = P.support(np.vstack([np.eye(dim), -np.eye(dim)]))
    return -h[dim:], h[:dim]


_HANDLERS = {
    Phase.CONNECTING: Bridge._connecting, Phase.STREAMING: Bridge._streaming,
    Phase.OFFBOARD: Bridge._offboard, Phase.ARMING: Bridge._arming,
    Phase.TAKEOFF: Bridge._takeoff, Phase.MISSION: Bridge._mission_phase,
    Phase.LANDING: Bridge._landing, Phase.DISARMING: Bridge._disarming,
    Phase.HOLD: Bridge._hold_phase, Phase.AUTOPILOT_LAND: Bridge._autopilot_land,
    Phase.REENGAGE: Bridge._reengage, Phase.YIELDED: Bridge._yielded,
    Phase.DONE: lambda self, now, st: self._idle(), Phase.FAILED: lambda self, now, st: None,
}


# -- command line -------------------------------------------------------------------------------

def _add_arguments(p: argparse.ArgumentParser) -> None:
    d = BridgeConfig
    p.add_argument("--connect", default=d.connect,
                   help="udpin:HOST:PORT (PX4 SITL's offboard port) or udpout:HOST:PORT; "
                        "loopback only unless --allow-remote (default %(default)s)")
    p.add_argument("--allow-remote", action="store_true",
                   help="accept a --connect host that is not loopback (a real vehicle)")
    p.add_argument("--design", default=d.design, help="generated controller folder")
    p.add_argument("--mission", default=d.mission,
                   help="hover, wind-test, bungee-test or a mission file (TOML/JSON)")
    p.add_argument("--duration-scale", type=float, default=d.duration_scale,
                   help="factor on every hold duration")
    p.add_argument("--controller", choices=CONTROLLER_KINDS, default=d.controller)
    p.add_argument("--log", default=None, help="tlog path; steps, summary, figures beside it")
    p.add_argument("--hover-thrust", type=float, default=d.hover_thrust,
                   help="throttle that holds the vehicle (thrust curve)")
    p.add_argument("--thrust-model-factor", type=float, default=d.thrust_model_factor,
                   help="PX4 THR_MDL_FAC of the thrust curve (0 = linear)")
    p.add_argument("--lockstep", action="store_true",
                   help="follow the vehicle's simulated time (the mock's --lockstep)")
    p.add_argument("--target-system", type=int, default=1, help="autopilot system id")
    p.add_argument("--target-component", type=int, default=1, help="autopilot component id")
    p.add_argument("--signing-key", default=None,
                   help="MAVLink 2 signing key: 64 hex digits or a passphrase (sha256)")
    p.add_argument("--max-fallback-steps", type=int, default=d.max_fallback_steps,
                   help="consecutive controller fallbacks that start a landing")
    p.add_argument("--no-plots", action="store_true", help="do not draw the figures")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log phase changes")


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``bridge`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("bridge", help="fly a mission over MAVLink (PX4 SITL or the mock)",
                              description=__doc__.splitlines()[0])
    _add_arguments(p)
    p.set_defaults(func=cmd_bridge)
    return p


def _config(args) -> BridgeConfig:
    return BridgeConfig(connect=args.connect, allow_remote=args.allow_remote,
                        design=args.design, mission=args.mission,
                        duration_scale=args.duration_scale, controller=args.controller,
                        log=args.log, hover_thrust=args.hover_thrust,
                        thrust_model_factor=args.thrust_model_factor,
                        lockstep=args.lockstep,
                        autopilot=(args.target_system, args.target_component),
                        signing_key=args.signing_key,
                        max_fallback_steps=args.max_fallback_steps)


def _print_summary(s: dict, out=sys.stdout) -> None:
    p = s["period_ms"]
    out.write(f"apc bridge {s['mission']}: {s['result']}, {s['steps']} steps "
              f"({s['controller_steps']} APC), period p50 {p['p50']:.2f} / p99 {p['p99']:.2f} / "
              f"max {p['max']:.2f} ms, {s['overruns']} overruns, "
              f"{s['fallback_steps']} fallback steps, {s['saturated_steps']} saturated "
              f"(max excess {s['max_input_excess']:.3g})\n" if p["p50"] is not None else
              f"apc bridge {s['mission']}: {s['result']}\n")
    for h in s["tracking_error_end_of_each_hold"]:
        if h.get("reached"):
            out.write(f"  hold {h['reference']}: |y - r| = {100 * h['error_m']:.1f} cm, "
                      f"throttle {h['throttle']:.3f}\n")
    for f in s["failsafes"]:
        out.write(f"  failsafe t={f['t']:.2f} {f['kind']}: {f['action']}\n")


def cmd_bridge(args) -> int:
    """``apc bridge``: fly, write the records, print the summary; returns the exit status."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s bridge %(message)s")
    try:
        bridge = Bridge(_config(args))
    except (ValueError, OSError) as exc:
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return 2
    except ApcError as exc:
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return exc.exit_code
    handlers = {sig: signal.signal(sig, lambda *_: bridge.request_stop())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = bridge.run()
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    if args.log and not args.no_plots:
        from .plots import write_flight_plots
        summary["figures"] = [str(p) for p in write_flight_plots(args.log)]
    print(json.dumps(summary, indent=1) if args.json else "", end="\n" if args.json else "")
    if not args.json:
        _print_summary(summary)
    return EXIT_CODES.get(summary["result"].split(":")[0], 6)


def main(argv=None) -> int:
    """``python -m firmware_bridge.bridge``: the ``apc bridge`` command on its own."""
    p = argparse.ArgumentParser(prog="python -m firmware_bridge.bridge",
                                description=__doc__.splitlines()[0])
    _add_arguments(p)
    return cmd_bridge(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
