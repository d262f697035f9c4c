"""The 30 Hz MAVLink bridge: PX4's offboard sequence around Algorithm 1, under a supervisor.

One step of the loop (``Bridge._tick``): wait for the next step (:mod:`.clock`), take what
arrived, build the state x from the newest LOCAL_POSITION_NED and ATTITUDE (:mod:`.state`),
hand the step's events to the supervisor, run the handler of the current phase, send at most
one SET_ATTITUDE_TARGET and record the step (:mod:`.records`).

Where the flight goes next is decided in one place, the transition table of
:mod:`.supervisor` ((phase, event) -> next phase, result, action; docs/supervisor.md). The
events come from the operator (SIGINT/SIGTERM: the first lands, the second aborts; every
wait of the loop lasts at most one period, or 0.3 s in lockstep, so a signal is acted on at
the next step, within 0.5 s, in every phase, CONNECTING included), from :mod:`.watch`
(HEARTBEAT loss, vehicle loss, mode and arming changes believed only when consistent), from
each phase's time limit, and from the phase handlers below (a command
confirmed or refused, APC engaged, the mission over, a state lost, a controller failsafe).
The handlers compute setpoints; the entry actions (``_ON_ENTRY``) prepare a phase.

Phases::

    CONNECTING  wait for the autopilot's HEARTBEAT from a pinned endpoint (:mod:`.link`: 1.5 s
                of HEARTBEATs from one endpoint; a second endpoint claiming its ids before
                arming ends the flight, nothing armed)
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
    DONE, FAILED  the end (FAILED: the result says why; nothing is armed by the bridge)
  failsafe phases:
    HOLD        no fresh state for > stale_periods periods, or a non-finite one: level hover
                setpoint; resume when the state is back, AUTO.LAND if it persists
                state_loss_land_s (0.5 s, shorter than PX4's COM_OF_LOSS_T = 1 s), or if it
                is the fourth loss within 10 s (:data:`.supervisor.STATE_LOSS_LIMIT`)
    AUTOPILOT_LAND  the autopilot lands (AUTO.LAND via DO_SET_MODE); wait for its disarm
    REENGAGE    the HEARTBEAT came back after a loss and the vehicle is no longer in OFFBOARD:
                request OFFBOARD again, then resume
    YIELDED     the vehicle left OFFBOARD (confirmed by consecutive HEARTBEATs) while the link
                was fine: the bridge does not fight it and waits for the disarm. It streams a
                closed-loop position hold where it yielded (nothing without a state), never
                open-loop setpoints; seen in OFFBOARD again, it lands under closed-loop
                control rather than resume the mission, since it did not ask for OFFBOARD.

The controller's fallback (P_N unsolved or not certified: the shifted solution of A.1) is
flown; after ``max_fallback_steps`` consecutive fallbacks the next one starts LANDING. Every
input flown lies in U: the controllers saturate it, and the bridge checks it against U again
before it becomes a setpoint (roll clipped directly, the thrust input 1 - T/(m g) before it is
converted to a throttle).

The HEARTBEAT comes at 1 Hz (PX4's rate is fixed), so its loss cannot be detected in less than
PX4's COM_OF_LOSS_T: ``heartbeat_timeout_s`` is 2.5 s. Its loss changes nothing the bridge sends
(the setpoint stream, which is what COM_OF_LOSS_T watches, never stops); it only makes the
bridge re-check the mode when the HEARTBEAT returns. Nothing at all for ``vehicle_lost_s``
(5 s) ends the flight with exit code 7.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from apc_codegen.design.saturation import InputSaturation
from apc_codegen.errors import ApcError, result_exit_code
from apc_codegen.sim.scenarios import acceleration_disturbance
from firmware_bridge.clock import LockstepClock, RealTimeClock
from firmware_bridge.commands import Commander, Status
from firmware_bridge.controllers import CONTROLLER_KINDS, StepResult, make_controller
from firmware_bridge.estimator import MOCAP_FILTER, FilterConfig
from firmware_bridge.gcs import GcsLink, apc_values
from firmware_bridge.guidance import PositionHold, Setpoint, ThrustCurve, attitude_setpoint
from firmware_bridge.link import PIN_S, Endpoint, UdpPort
from firmware_bridge.missions import load_mission
from firmware_bridge.mocap import (
    GroundTruth,
    MocapSpec,
    TiltCorrection,
    make_mocap,
    odometry_message,
)
from firmware_bridge.records import StepLog, TlogWriter, companion_paths, summarize
from firmware_bridge.serial_link import SerialEndpoint, SerialPort, is_serial
from firmware_bridge.shared import parse_signing_key
from firmware_bridge.state import StateConfig, StateMap, VehicleState
from firmware_bridge.streams import CURRENT_MODE_ID, plan_streams
from firmware_bridge.supervisor import TERMINAL, Event, Phase, Supervisor, phase_timeouts
from firmware_bridge.telemetry import OFFBOARD_MAIN_MODE, Telemetry, VehicleReport
from firmware_bridge.watch import LinkWatch

__all__ = ["Phase", "BridgeConfig", "Bridge", "add_parsers", "cmd_bridge"]

log = logging.getLogger(__name__)

_CMD_MODE = mavlink.MAV_CMD_DO_SET_MODE
_CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
_CMD_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_OFFBOARD = (_CUSTOM, OFFBOARD_MAIN_MODE, 0)
_AUTO_LAND = (_CUSTOM, 4, 6)
_FLYING_OFFBOARD = VehicleReport(armed=True, offboard=True)   # what ARMING/REENGAGE confirmed
#: LANDING's touchdown by thrust (:meth:`Bridge._held_up`): the hold commanded less than 0.7 m g
#: for 2 s. Airborne, 0.3 g of deficit sinks a vehicle from X's highest altitude (3 m above
#: the ground) to the ground in 1.4 s.
GROUND_THRUST_RATIO, GROUND_THRUST_S = 0.7, 2.0


#: Where the state's position and velocity can come from (BridgeConfig.state_source).
STATE_SOURCES = ("auto", "mocap", "autopilot")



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
    vehicle_lost_s : float
        Nothing at all from the autopilot for this long (wall clock) ends the flight with
        ``vehicle-lost`` (exit 7): the vehicle's own failsafes (COM_OF_LOSS_T) act by then.
    mode_confirm_s : float
        A mode or arming change is believed when consecutive HEARTBEATs say it over at least
        this long (:mod:`.watch`).
    pin_confirm_s : float
        With ``udpin``, the autopilot's endpoint is pinned after its HEARTBEATs span this long
        with no other endpoint claiming its ids (:class:`.link.EndpointPin`).
    connect_timeout_s, command_timeout_s, takeoff_timeout_s, landing_timeout_s, \
disarm_timeout_s, autopilot_land_timeout_s, yield_timeout_s : float
        Phase time limits (:func:`.supervisor.phase_timeouts`): CONNECTING and STREAMING;
        OFFBOARD, ARMING and REENGAGE; TAKEOFF; LANDING; DISARMING; AUTOPILOT_LAND; YIELDED.
    climb_rate, descent_rate, landing_ramp_s : float
        Take-off climb and landing descent [m/s]; thrust ramp-down after touchdown [s].
    max_wall_s : float, optional
        Wall-clock guard: stop (land) after this long, abort at 1.5 times it.
    baud : int, optional
        The baud rate of a serial ``connect`` given as a device path (``/dev/ttyUSB0``); a
        ``serial://DEVICE:BAUD`` string carries its own.
    gcs : str, optional
        A ground station beside the bridge (``udpout:HOST:PORT`` or ``udpin:HOST:PORT``): the
        vehicle's traffic is forwarded to it and its traffic to the vehicle, and APC's values
        go to it (:mod:`.gcs`).
    mocap : str, optional
        A motion-capture source (:class:`.mocap.MocapSpec`: ``sih`` or a lab system): its
        poses are forwarded to the autopilot as ODOMETRY (external vision for EKF2).
    state_source : str
        Where the state's position and velocity come from: ``mocap`` (the poses, filtered),
        ``autopilot`` (LOCAL_POSITION_NED, filtered) or ``auto`` (mocap when there is one).
    truth : bool
        Ask the autopilot for SIH's ground truth (HIL_STATE_QUATERNION; PX4 SITL only) and
        report the flight on it (implied by ``mocap="sih"``).
    mocap_wait_s : float
        Longest wait in STREAMING for the first pose (and, with ``sih``, the first truth).
    tilt_correction : bool
        With the state from the mocap: add the autopilot's attitude-estimation error, as the
        mocap measures it, to the roll and pitch sent (:class:`.mocap.TiltCorrection`), so
        that the vehicle's true attitude follows the input.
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
    vehicle_lost_s: float = 5.0
    mode_confirm_s: float = 0.5
    pin_confirm_s: float = PIN_S
    connect_timeout_s: float = 30.0
    command_timeout_s: float = 10.0
    takeoff_timeout_s: float = 30.0
    landing_timeout_s: float = 60.0
    disarm_timeout_s: float = 20.0
    autopilot_land_timeout_s: float = 60.0
    yield_timeout_s: float = 120.0
    climb_rate: float = 0.6
    descent_rate: float = 0.4
    landing_ramp_s: float = 1.0
    max_wall_s: float | None = None
    baud: int | None = None
    gcs: str | None = None
    mocap: str | None = None
    state_source: str = "auto"
    truth: bool = False
    mocap_wait_s: float = 10.0
    tilt_correction: bool = True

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
        limits = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name.endswith(("_timeout_s", "_lost_s", "_confirm_s"))}
        for name, value in limits.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number of seconds "
                                 f"(got {value!r})")
        if self.max_wall_s is not None and not (math.isfinite(self.max_wall_s)
                                                and self.max_wall_s > 0):
            raise ValueError(f"max_wall_s must be finite and positive (got {self.max_wall_s!r})")
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"--state {self.state_source!r}: want one of "
                             f"{', '.join(STATE_SOURCES)}")
        if is_serial(self.connect):
            SerialEndpoint.parse(self.connect, self.baud)    # a ValueError names what is wrong
            if self.lockstep:
                raise ValueError("--lockstep needs a simulator's datagram link, not a serial line")
        elif self.baud is not None:
            raise ValueError(f"--baud {self.baud}: --connect {self.connect!r} is not a serial "
                             "device")
        if self.gcs is not None:
            Endpoint.parse(self.gcs, self.allow_remote)
        if self.mocap is not None:
            MocapSpec.parse(self.mocap)                  # a ValueError names what is wrong
            if self.lockstep:
                raise ValueError("--mocap runs on the wall clock; it cannot be combined with "
                                 "--lockstep")
        elif self.state_source == "mocap":
            raise ValueError("--state mocap needs a --mocap source")
        if not (math.isfinite(self.mocap_wait_s) and self.mocap_wait_s > 0):
            raise ValueError(f"mocap_wait_s must be finite and positive (got "
                             f"{self.mocap_wait_s!r})")

    def describe(self) -> dict:
        """JSON-friendly view (the signing key is reduced to whether there is one)."""
        d = dataclasses.asdict(self)
        d["signing_key"] = self.signing_key is not None
        return d


@dataclass
class _PhaseData:
    """Scratch of the current phase, new at every entry (nothing carries over by accident)."""

    entered_n: int = 0                       # telemetry.received when the phase was entered
    await_hb: int | None = None              # _confirm: ACKed at message n, wait for a HEARTBEAT
    intervals_done: int = 0                  # STREAMING: stream rates acknowledged
    takeoff0: tuple | None = None            # TAKEOFF: (t, p_y, altitude) at its first state
    land: dict | None = None                 # LANDING: start, touchdown, thrust ratio
    hold_at: tuple | None = None             # REENGAGE, YIELDED, AUTOPILOT_LAND: (p_y, altitude)
    mode_asked: bool = False                 # AUTOPILOT_LAND: AUTO.LAND confirmed
    optional_done: int = 0                   # STREAMING: optional rates and turned-off streams
    quiet: list | None = None                # ... the streams to turn off (narrow line)
    origin_sent: int = 0                     # STREAMING: SET_GPS_GLOBAL_ORIGIN sent so often
    origin_t: float = -math.inf              # ... last at


@dataclass
class _Handover:
    """APC's hand-over: engaged or not, the d̂(0) to restart with, the mission clock."""

    engaged: bool = False
    d_hat0: np.ndarray | None = None         # d̂(0) of the next hand-over (None: the hold's)
    since: float = 0.0                       # when APC was last disengaged
    mission_t0: float = 0.0
    gap_steps: int = 0                       # consecutive steps off the attitude model


_SAME = object()
"""What :meth:`Bridge._next` returns when the event left the phase unchanged."""

_COMMAND_EVENTS = {Status.FAILED: Event.REFUSED, Status.UNANSWERED: Event.NO_ACK}
"""The supervisor's event of a command that ended without being accepted."""


class Bridge:
    """One flight: port, telemetry, clock, controller, supervisor and records.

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
        self.period = self.art.require_ts("apc bridge")
        self.tlog = TlogWriter(config.log) if config.log else None
        self.port = self._open_port(config)
        self.gcs = (GcsLink(config.gcs, config.allow_remote, config.system_id,
                            config.component_id) if config.gcs else None)
        self.telemetry = Telemetry(config.system_id)
        self.watch = LinkWatch(self.telemetry, config.heartbeat_timeout_s,
                               config.vehicle_lost_s, config.mode_confirm_s,
                               ask=self._ask_current_mode)
        self.clock = LockstepClock(self.period) if config.lockstep else RealTimeClock(self.period)
        self.commander = Commander(self.port, self.telemetry, config.autopilot)
        self.curve = ThrustCurve(config.hover_thrust, config.thrust_model_factor)
        self._open_mocap(config)
        self.state_map = StateMap(StateConfig.from_artifact(
            self.art, dataclasses.replace(MOCAP_FILTER,
                                          position_noise=self.mocap.spec.position_noise())
            if self.use_mocap else FilterConfig()))
        self.turned_off: list[int] = []                  # streams off on a narrow line
        self.streams = plan_streams(getattr(getattr(self.port, "endpoint", None), "capacity",
                                            None), config.position_rate_hz,
                                    config.attitude_rate_hz, self.truth is not None,
                                    config.lockstep, self.period)
        self.guide = PositionHold(self.curve, self.g)
        self.steps = StepLog(self.art.n, self.art.nd)
        self.sup = Supervisor({})
        self.scratch, self.handover = _PhaseData(), _Handover()
        self.failsafes: list[dict] = []
        self.k, self.row, self.state_problem = 0, {}, None
        self.steady_roll, self.steady_ratio = 0.0, 1.0
        self.last_d_f = np.zeros(self.art.nd)
        self._u_s_box = _box(self.art.sets.U_s, self.art.m)
        self._u_box = _box(self.art.U, self.art.m)
        self._u_saturation = InputSaturation(self.art.U)
        self._last_own_hb, self._wall0, self._clips = -math.inf, time.monotonic(), 0
        self._contest_told = False

    # -- public -------------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """The bridge's bound UDP address."""
        return self.port.address

    @property
    def phase(self) -> Phase:
        """The supervisor's current phase."""
        return self.sup.phase

    @property
    def result(self) -> str | None:
        """The flight's result so far (a key of ``apc_codegen.errors.BRIDGE_RESULTS``, possibly
        with ": why")."""
        return self.sup.result

    def request_stop(self) -> None:
        """Land and exit (first call); end the loop at once (second call). Thread-safe: it
        only counts, the loop reacts at its next step."""
        self.sup.signals += 1

    def run(self) -> dict:
        """Fly until DONE or FAILED; returns the summary (records are written if ``log``)."""
        self.sup.timeouts = phase_timeouts(self.config, self.mission.duration)
        log.info("waiting for the HEARTBEAT of system %d/%d on %s (bound to %s:%d)",
                 *self.config.autopilot, self.config.connect, *self.address)
        try:
            while self.phase not in TERMINAL:
                self.clock.wait(self._pump)
                self._tick()
                if self.on_step is not None:
                    self.on_step(self)
        finally:
            self.port.close()
            if self.mocap is not None:
                self.mocap.close()
            if self.gcs is not None:
                self.gcs.close()
            if self.tlog is not None:
                self.tlog.close()
                if self.tlog.error:
                    log.error("the tlog stopped: %s (%d packets not logged; control went on)",
                              self.tlog.error, self.tlog.dropped)
        return self.finish()

    def finish(self) -> dict:
        """Summary of the flight; with a log, the step log and the summary are written."""
        if self.sup.result is None:
            self.sup.result = "failed"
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
                summary["log_errors"] += 1
                log.error("the flight records could not be written: %s",
                          summary["records_error"])
        return summary

    def _open_port(self, config: BridgeConfig):
        """The link to the autopilot: a serial line or UDP (pinned, loopback unless allowed)."""
        if is_serial(config.connect):
            return SerialPort(SerialEndpoint.parse(config.connect, config.baud),
                              config.system_id, config.component_id, config.autopilot,
                              config.signing_key, tap=self.tlog)
        endpoint = Endpoint.parse(config.connect, config.allow_remote)
        if config.signing_key is None and not endpoint.loopback:
            log.warning("the link to %s is not signed: anyone on that network can send the "
                        "bridge telemetry (pass --signing-key)", endpoint)
        return UdpPort(endpoint, config.system_id, config.component_id, config.autopilot,
                       config.signing_key, tap=self.tlog, pin_s=config.pin_confirm_s)

    def _open_mocap(self, config: BridgeConfig) -> None:
        """The mocap source and the ground truth the configuration asks for."""
        spec = MocapSpec.parse(config.mocap) if config.mocap else None
        sih = spec is not None and spec.kind == "sih"
        self.truth = GroundTruth(spec.origin if sih else None) if (config.truth or sih) \
            else None
        self.mocap = make_mocap(spec, self.truth) if spec is not None else None
        self.use_mocap = self.mocap is not None and config.state_source != "autopilot"
        self.pose = None                                  # the newest pose forwarded
        self.tilt = TiltCorrection() if self.use_mocap and config.tilt_correction else None

    # -- loop ---------------------------------------------------------------------------------
    def _pump(self, timeout: float) -> list:
        msgs = self.port.receive(timeout)
        tel = self.telemetry
        if self.gcs is not None:
            self._route(msgs)
        for msg in msgs:
            t = self.clock.stamp(msg)
            tel.update(msg, t)
            if tel.position is not None and tel.position.msg is msg:   # the autopilot's
                if not self.use_mocap:
                    self.state_map.observe(msg, tel.attitude.msg if tel.attitude else None)
            elif self.truth is not None or self.mocap is not None:
                self._mocap_message(msg, t)
        if self.mocap is not None:
            self._forward_poses()
        return msgs

    def _route(self, msgs: list) -> None:
        """The ground station beside the bridge: the vehicle's packets to it, its packets to
        the vehicle (:mod:`.gcs`)."""
        for msg in msgs:
            self.gcs.from_vehicle(msg.get_msgbuf())
        for packet in self.gcs.to_vehicle():
            self.port.write(packet)

    def _mocap_message(self, msg, t: float) -> None:
        """SIH's ground truth (and the mocap frames made from it); without a mocap, the EKF's
        origin (GPS_GLOBAL_ORIGIN) as the truth's reference, so that the truth is in the frame
        the references are given in, PX4's local one; PX4's TIMESYNC requests answered, so
        that it can convert the poses' capture times to its own clock."""
        kind = msg.get_type()
        if kind == "HIL_STATE_QUATERNION" and self.truth is not None:
            sample = self.truth.feed(msg, t)
            if sample is not None and self.mocap is not None:
                self.mocap.frame(sample, time.monotonic())
        elif kind == "GPS_GLOBAL_ORIGIN" and self.truth is not None and self.mocap is None:
            self.truth.reference = (msg.latitude * 1e-7, msg.longitude * 1e-7,
                                    msg.altitude * 1e-3)
        elif kind == "TIMESYNC" and msg.tc1 == 0 and self.mocap is not None:
            self.port.send(self.port.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    def _forward_poses(self) -> None:
        """Every pose the source has released goes to the autopilot as ODOMETRY; the newest
        is the state's (with ``use_mocap``)."""
        for pose in self.mocap.poll(time.monotonic()):
            self.port.send(odometry_message(self.port.mav, pose))
            self.pose = pose
            if self.use_mocap:
                self.state_map.observe_pose(pose)

    def _tick(self) -> None:
        """One step: the state, the supervisor's events, the phase's setpoint, the record."""
        now = self.clock.now()
        self.row = {"k": self.k, "t": now, "wall": time.monotonic(), "hold": -1,
                    "state_age": self.telemetry.state_age(now)}
        phase = self.phase
        state = self._state(now) if phase is not Phase.CONNECTING else None
        for event, detail in self._events(now, state):
            self._dispatch(event, now, detail)
        sp = self._handle(now, state) if self.phase not in TERMINAL else None
        if sp is not None:
            self._send_setpoint(sp, state, now)
        self._own_heartbeat(now)
        self.row["phase"] = int(phase)
        if self.gcs is not None:
            self.gcs.send_values(apc_values(self.row, self.period, self.hover_altitude), now)
        self.steps.append(**self.row)
        self.k += 1

    def _events(self, now: float, st: VehicleState | None):
        """(event, detail) of this step that no phase handler raises, most urgent first."""
        self._guard_wall()
        signal_event = self.sup.take_signal()
        if signal_event is not None:
            yield signal_event, ""
        if self.phase in TERMINAL:
            return
        for event in self.watch.events(now, None if st is None else st.altitude):
            yield event, self._detail(event)
            if self.phase in TERMINAL:
                return
        yield from self._link_events()
        if self.phase in TERMINAL:
            return
        if self.sup.expired(now):
            yield Event.TIMEOUT, f"{self.sup.timeouts[self.phase]:g} s"

    def _link_events(self):
        """TWO_ENDPOINTS, once, when a second endpoint claimed the autopilot's ids (a port
        without endpoints has no ``contender``)."""
        pair = getattr(self.port, "contender", None)
        if pair is None or self._contest_told:
            return
        self._contest_told = True
        (h1, p1), (h2, p2) = pair
        system, component = self.config.autopilot
        yield Event.TWO_ENDPOINTS, (f"system {system}/{component} speaks from {h1}:{p1} and from "
                                    f"{h2}:{p2} on {self.config.connect}: one is not the "
                                    "vehicle (sign the link: --signing-key)")

    def _detail(self, event: Event) -> str:
        if event is Event.VEHICLE_LOST:
            system, component = self.config.autopilot
            line = getattr(self.port, "error", None)
            return (f"nothing from system {system}/{component} on {self.config.connect} for "
                    f"{self.config.vehicle_lost_s:g} s" + (f": {line}" if line else ""))
        return ""

    def _guard_wall(self) -> None:
        limit = self.config.max_wall_s
        if limit is None:
            return
        elapsed = time.monotonic() - self._wall0
        if elapsed > limit and self.sup.signals == 0:
            log.warning("wall-clock guard of %.0f s reached: landing", limit)
            self.request_stop()
        if elapsed > 1.5 * limit:
            self.sup.signals = max(self.sup.signals, 2)

    def _handle(self, now: float, st: VehicleState | None) -> Setpoint | None:
        return _HANDLERS[self.phase](self, now, st)

    def _dispatch(self, event: Event, now: float, detail: str = "") -> bool:
        """Apply ``event``'s row of the table; True if the phase changed."""
        before = self.phase
        row, entered = self.sup.apply(event, now)
        if row.failsafe:
            kind = event.name.lower().replace("_", "-")
            log.warning("t=%.2f %s in %s%s: %s", now, kind, before.name,
                        f" ({detail})" if detail else "", row.note)
            self.failsafes.append({"t": round(now, 3), "phase": before.name, "kind": kind,
                                   "detail": detail, "action": row.note})
        if entered is None:
            return False
        log.info("t=%.2f %s -> %s on %s", now, before.name, entered.name, event.name)
        self.scratch = _PhaseData(entered_n=self.telemetry.received)
        self.commander.cancel()
        entry = _ON_ENTRY.get(entered)
        if entry is not None:
            entry(self, now, before)
        return True

    def _next(self, event: Event, now: float, st, detail: str = "", setpoint=_SAME):
        """A handler's event: the new phase's setpoint (``setpoint`` if given, else its
        handler's) when the phase changed, else :data:`_SAME`."""
        if not self._dispatch(event, now, detail):
            return _SAME
        if self.phase in TERMINAL:
            return self._idle() if self.phase is Phase.DONE else None
        return self._handle(now, st) if setpoint is _SAME else setpoint

    def _state(self, now: float) -> VehicleState | None:
        """The state of this step, or None (``self.state_problem`` says why)."""
        tel = self.telemetry
        self._record_truth()
        source = self.pose if self.use_mocap else tel.position
        if source is None or tel.attitude is None:
            self.state_problem = "no-state"
            return None
        # The filter predicts its newest sample to this step by the time since it arrived
        # (PX4 SITL's clock runs about 2 % slower than the wall clock: no common time axis);
        # a pose carries its capture time on the monotonic clock.
        if self.use_mocap:
            age = time.monotonic() - self.pose.t
            st = self.state_map.build_mocap(self.pose, tel.attitude.msg, age)
            if self.tilt is not None:
                self.tilt.update(tel.attitude.msg.roll, tel.attitude.msg.pitch, self.pose,
                                 time.monotonic())
        else:
            age = now - tel.position.t
            st = self.state_map.build(tel.position.msg, tel.attitude.msg, age)
        self.row.update(stamp_ms=st.stamp_ms, p_ned=st.p_ned, v_ned=st.v_ned, att=st.att,
                        x_raw=st.x_raw, x=st.x, model_gap=st.model_gap, lead_s=st.lead_s)
        limit = self.config.stale_periods * self.period + 1e-6
        if age > limit or now - tel.attitude.t > limit:
            self.state_problem = "stale-state"
            return None
        if not (st.finite and np.all(np.isfinite(st.x))):
            self.state_problem = "non-finite-state"
            return None
        self.state_problem = None
        return st

    def _record_truth(self) -> None:
        """The ground truth and the mocap pose of this step, as received (for the records)."""
        if self.truth is not None and self.truth.latest is not None:
            tr = self.truth.latest
            self.row.update(truth_p=tr.p, truth_v=tr.v, truth_age=self.clock.now() - tr.t)
        if self.pose is not None:
            self.row.update(mocap_p=self.pose.p, mocap_age=time.monotonic() - self.pose.t)

    def _send_setpoint(self, sp: Setpoint, st: VehicleState | None, now: float) -> None:
        stamp = st.stamp_ms if st is not None else int(round(now * 1000.0))
        sent = self._in_autopilot_frame(sp)
        self.port.send(attitude_setpoint(self.port.mav, self.config.autopilot, sent, stamp))
        self.clock.sent_setpoint()
        self.state_map.advance((sp.roll, 1.0 - self.curve.ratio(sp.throttle)))
        self.row.update(sent=1, sp_roll=sent.roll, sp_pitch=sent.pitch, sp_yaw=sent.yaw,
                        sp_throttle=sent.throttle, sp_time_boot_ms=stamp,
                        tilt_offset=(sent.roll - sp.roll, sent.pitch - sp.pitch))

    def _in_autopilot_frame(self, sp: Setpoint) -> Setpoint:
        """The setpoint as the autopilot must fly it: with the tilt correction, the attitude
        in its estimated frame (the roll kept inside U's bounds); else ``sp`` itself."""
        if self.tilt is None:
            return sp
        d_roll, d_pitch = self.tilt.offset
        lo, hi = self._u_box
        return dataclasses.replace(sp, roll=float(np.clip(sp.roll + d_roll, lo[0], hi[0])),
                                   pitch=sp.pitch + d_pitch)

    def _own_heartbeat(self, now: float) -> None:
        if now - self._last_own_hb >= 1.0:
            self._last_own_hb = now
            self.port.send(self.port.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE))

    def _confirm(self, now: float, command: int, params: tuple, confirmed) -> Event | None:
        """Send ``command`` until accepted, then wait for a fresh HEARTBEAT where
        ``confirmed()`` holds; CONFIRMED, REFUSED, NO_ACK or None (pending)."""
        s = self.scratch
        if s.await_hb is None:
            status = self.commander.run(command, params, now)
            if status in _COMMAND_EVENTS:
                return _COMMAND_EVENTS[status]
            if status is Status.ACCEPTED:
                s.await_hb = self.commander.acked_at
            return None
        if self.telemetry.heartbeat_after(s.await_hb) is None:
            return None
        s.await_hb = None
        return Event.CONFIRMED if confirmed() else None

    # -- entry actions --------------------------------------------------------------------------
    def _on_takeoff(self, now: float, before: Phase) -> None:
        if before is Phase.ARMING:
            self.watch.believe(_FLYING_OFFBOARD)
            ground = self.pose.p[2] if self.use_mocap and self.pose is not None else (
                self.telemetry.position.msg.z if self.telemetry.position is not None else None)
            if ground is not None:                         # still on the ground: altitude 0
                self.state_map.set_ground(ground)
                self.row["ground_set"] = 1
        self._back_from(before)

    def _on_mission(self, now: float, before: Phase) -> None:
        if before is Phase.TAKEOFF:
            self.handover.mission_t0 = now
        else:                                              # back after a HOLD or REENGAGE
            self._disengage(now, self.last_d_f)
        self._back_from(before)

    def _on_landing(self, now: float, before: Phase) -> None:
        self._seed_guide()
        self._back_from(before)

    def _back_from(self, before: Phase) -> None:
        """OFFBOARD confirmed again by REENGAGE: the mode watch starts from it."""
        if before is Phase.REENGAGE:
            self.watch.believe(_FLYING_OFFBOARD)

    # -- phases before take-off ----------------------------------------------------------------
    def _idle(self) -> Setpoint:
        return Setpoint(0.0, 0.0, 0.0, 0.0)

    def _level(self) -> Setpoint:
        return Setpoint(0.0, 0.0, 0.0, self.curve.throttle(self.steady_ratio))

    def _connecting(self, now: float, st) -> Setpoint | None:
        if self.telemetry.heartbeat is not None:
            sp = self._next(Event.CONNECTED, now, st)
            return None if sp is _SAME else sp
        if time.monotonic() - self._wall0 > self.config.connect_timeout_s:  # (lockstep: no time)
            self._dispatch(Event.TIMEOUT, now,
                           f"no HEARTBEAT from system {self.config.autopilot[0]} component "
                           f"{self.config.autopilot[1]} on {self.config.connect} within "
                           f"{self.config.connect_timeout_s:.0f} s")
        return None

    def _streaming(self, now: float, st) -> Setpoint:
        s = self.scratch
        if s.intervals_done < len(self.streams.required):
            msg_id, rate = self.streams.required[s.intervals_done]
            status = self.commander.run(_CMD_INTERVAL, (msg_id, 1e6 / rate), now)
            if status in _COMMAND_EVENTS:
                self._dispatch(_COMMAND_EVENTS[status], now, self.commander.last_error)
            s.intervals_done += status is Status.ACCEPTED
        elif not self._optional_streams(now):
            pass
        elif self.mocap is not None and not self._mocap_ready(now):
            pass
        elif self.truth is not None and self.mocap is None and not self._truth_origin(now):
            pass
        elif (self.telemetry.prearm_ok
              and now - self.sup.t0 >= self.config.stream_before_offboard_s):
            self._dispatch(Event.READY, now)
        return self._idle()

    def _optional_streams(self, now: float) -> bool:
        """The optional rates, then (on a narrow line) every other stream turned off, one
        command at a time; a refusal or no answer is logged and the next one goes. True when
        all are done."""
        s = self.scratch
        if s.quiet is None:
            s.quiet = [(i, -1.0) for i in self.streams.turn_off(self.telemetry.counts)]
            self.turned_off = [int(i) for i, _ in s.quiet]
        todo = list(self.streams.optional) + s.quiet
        if s.optional_done >= len(todo):
            return True
        msg_id, rate = todo[s.optional_done]
        status = self.commander.run(_CMD_INTERVAL, (msg_id, 1e6 / rate if rate > 0 else -1),
                                    now)
        if status is Status.PENDING:
            return False
        if status is not Status.ACCEPTED:
            log.info("stream %d: %s (going on without it)", msg_id, self.commander.last_error)
        self.commander.cancel()
        s.optional_done += 1
        return False

    def _mocap_ready(self, now: float) -> bool:
        """STREAMING with a mocap source: poses flow (else, after ``mocap_wait_s``, the flight
        fails with what is missing) and the autopilot was given the mocap frame's global
        origin (SET_GPS_GLOBAL_ORIGIN, three times a second apart: EKF2 needs an origin to
        give PX4 a global position without GPS)."""
        s, origin = self.scratch, self.mocap.origin
        if self.pose is None or origin is None:
            if now - self.sup.t0 > self.config.mocap_wait_s:
                self._dispatch(Event.REFUSED, now, self._mocap_missing())
            return False
        if s.origin_sent < 3 and now - s.origin_t >= 1.0:
            lat, lon, alt = origin
            self.port.send(self.port.mav.set_gps_global_origin_encode(
                self.config.autopilot[0], int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round(alt * 1e3)), int(time.time() * 1e6)))
            s.origin_sent, s.origin_t = s.origin_sent + 1, now
        return s.origin_sent >= 1

    def _truth_origin(self, now: float) -> bool:
        """STREAMING with a ground truth and no mocap: the EKF's origin asked for (once a
        second) until it came, so the truth is expressed about it; after ``mocap_wait_s`` the
        flight goes on about the truth's first sample (stated in the log)."""
        s = self.scratch
        if self.telemetry.counts.get("GPS_GLOBAL_ORIGIN"):
            return True
        if now - self.sup.t0 > self.config.mocap_wait_s:
            if s.origin_sent >= 0:
                log.warning("no GPS_GLOBAL_ORIGIN from the autopilot: the ground truth is "
                            "reported about its own first sample")
                s.origin_sent = -1
            return True
        if now - s.origin_t >= 1.0:
            self.port.send(self.port.mav.command_long_encode(
                *self.config.autopilot, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
            s.origin_t = now
        return False

    def _ask_current_mode(self) -> None:
        """One CURRENT_MODE now (MAV_CMD_REQUEST_MESSAGE): the fresh report that confirms or
        outvotes the first report of a mode change (:class:`.watch.LinkWatch`)."""
        self.port.send(self.port.mav.command_long_encode(
            *self.config.autopilot, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            CURRENT_MODE_ID, 0, 0, 0, 0, 0, 0))

    def _mocap_missing(self) -> str:
        """Why no pose came within ``mocap_wait_s``."""
        if self.mocap.error:
            return f"motion capture: {self.mocap.error}"
        if self.truth is not None and self.truth.count == 0:
            return (f"no ground truth (HIL_STATE_QUATERNION) from the autopilot within "
                    f"{self.config.mocap_wait_s:g} s: --mocap sih needs PX4 SITL with SIH")
        if self.pose is None:
            return (f"no pose from {self.mocap.spec.describe()} within "
                    f"{self.config.mocap_wait_s:g} s")
        return ("no origin for the mocap frame: give --mocap ...,origin=LAT/LON/ALT (PX4 "
                "needs a global position to arm without GPS)")

    def _offboard(self, now: float, st) -> Setpoint:
        event = self._confirm(now, _CMD_MODE, _OFFBOARD, lambda: self.telemetry.offboard)
        if event is not None:
            self._dispatch(event, now, self.commander.last_error or "")
        return self._idle()

    def _arming(self, now: float, st) -> Setpoint:
        # TAKEOFF's first setpoint waits for the next step: its entry sets the ground, and
        # this step's state was built before that (PX4 SIH's origin is 0.5 m below ground).
        event = self._confirm(now, _CMD_ARM, (1.0,), lambda: self.telemetry.armed)
        if event is not None:
            self._dispatch(event, now, self.commander.last_error or "")
        return self._idle()

    # -- flight -------------------------------------------------------------------------------
    def _state_lost(self, now: float, st) -> Setpoint:
        return self._next(self.sup.state_loss(now), now, st, self.state_problem)

    def _hold_setpoint(self, ref, st: VehicleState) -> Setpoint:
        """Position hold towards ``ref`` = (p_y, altitude), p_x held at 0."""
        roll, ratio = self.guide.command(ref, (st.p_ned[1], st.altitude),
                                         (st.v_body[1], -st.v_ned[2]), self.period)
        self._note_steady(self.guide.y.integral / self.g, 1.0 + self.guide.z.integral / self.g)
        return Setpoint(roll, self._pitch(st), 0.0, self.curve.throttle(ratio))

    def _hold_here(self, st: VehicleState | None) -> Setpoint | None:
        """Closed-loop position hold where the phase found the vehicle; None without a state
        (nothing is streamed that an OFFBOARD vehicle would fly open-loop)."""
        if st is None:
            return None
        if self.scratch.hold_at is None:
            self.scratch.hold_at = (st.p_ned[1], st.altitude)
            self._seed_guide()
        return self._hold_setpoint(self.scratch.hold_at, st)

    def _note_steady(self, roll: float, ratio: float, d_f=None) -> None:
        """Remember the steady roll and thrust (for a level hover and the landing), kept in
        U_s; frozen while the HEARTBEAT is lost (the vehicle may not be following us)."""
        if self.watch.heartbeat_lost:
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

    def _apc_setpoint(self, step: StepResult, st: VehicleState) -> Setpoint:
        self.row["apc"] = 1
        return Setpoint(float(step.u[0]), self._pitch(st), 0.0,
                        self.curve.throttle_of_input(step.u[1]))

    def _step_controller(self, st: VehicleState, r: np.ndarray) -> StepResult:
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

    def _clip_to_u(self, step: StepResult) -> tuple[StepResult, bool]:
        """The controller's input checked against U once more, and clipped into it (U's box
        for the drone: the roll and the thrust input 1 - T/(m g), before the throttle). A clip
        here means the controller returned an input outside U; the step then counts as
        saturated with the larger of the two excesses (logged once per flight)."""
        u, clipped, excess = self._u_saturation.apply(step.u)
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

    def _guide_estimate(self) -> np.ndarray:
        """d̂(0) for a hand-over from the position hold's integrators (accelerations), which
        enter the design's disturbance (B_d = I) as (t_s²/2 a, t_s a) on (p, v)."""
        return acceleration_disturbance(self.art, -self.guide.y.integral,
                                        -self.guide.z.integral)

    def _inside_x(self, st: VehicleState) -> bool:
        X = self.art.X
        return bool(np.all(X.A @ st.x <= X.b - 0.05) and np.all(X.A @ st.x_raw <= X.b - 0.05))

    def _try_engage(self, st: VehicleState, r: np.ndarray) -> StepResult | None:
        """Hand over to APC: restart it here and keep it if P_N is solved at once."""
        if not self._inside_x(st):
            return None
        h = self.handover
        d0 = self._guide_estimate() if h.d_hat0 is None else h.d_hat0
        h.d_hat0 = None
        self.controller.reset(st.x, d0)
        self.row.update(reset=1, d_hat0=d0)
        step = self._step_controller(st, r)
        h.engaged, h.gap_steps = step.ok, 0
        return step if step.ok else None

    def _disengage(self, now: float, d_hat0=None) -> None:
        """APC must be handed over to again (after a gap); the position hold flies meanwhile."""
        self.handover.engaged, self.handover.d_hat0 = False, d_hat0
        self.handover.since = now
        self._seed_guide()

    def _takeoff(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is None:
            return self._state_lost(now, st)
        first = self.mission.holds[0]
        step = self._try_engage(st, first.reference(self.hover_altitude))
        if step is not None:
            self.row["hold"] = 0
            return self._next(Event.ENGAGED, now, st, setpoint=self._apc_setpoint(step, st))
        s = self.scratch
        if s.takeoff0 is None:
            s.takeoff0 = (now, st.p_ned[1], st.altitude)
        t0, y0, alt0 = s.takeoff0
        dt = now - t0
        y_ref = y0 + float(np.clip(first.p_y - y0, -0.5 * dt, 0.5 * dt))
        alt_ref = min(first.altitude, alt0 + self.config.climb_rate * dt)
        return self._hold_setpoint((y_ref, alt_ref), st)

    def _mission_phase(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is None:
            return self._state_lost(now, st)
        h = self.handover
        i = self.mission.hold_at(now - h.mission_t0)
        if i is None:
            return self._next(Event.MISSION_END, now, st)
        hold = self.mission.holds[i]
        r = hold.reference(self.hover_altitude)
        self.row["hold"] = i
        if not h.engaged:
            step = self._try_engage(st, r)
            if step is None:
                if now - h.since > self.config.takeoff_timeout_s:
                    return self._next(Event.NOT_ENGAGED, now, st)
                return self._hold_setpoint((hold.p_y, hold.altitude), st)
        else:
            step = self._step_controller(st, r)
        if step.fallback_count > self.config.max_fallback_steps:
            return self._next(Event.FALLBACK_LIMIT, now, st,
                              f"{step.fallback_count - 1} consecutive fallback steps")
        # A roll off the model while the newest mode report already says "not OFFBOARD" is
        # the pilot's (a takeover being confirmed), not the model's.
        off_model = abs(st.model_gap) > self.config.max_model_gap
        h.gap_steps = h.gap_steps + 1 if off_model and self.telemetry.newest_mode_offboard() \
            is not False else 0
        if h.gap_steps >= self.config.model_gap_steps:
            return self._next(Event.MODEL_MISMATCH, now, st,
                              f"the roll left the design's attitude model by more than "
                              f"{self.config.max_model_gap:g} rad for {h.gap_steps} steps")
        return self._apc_setpoint(step, st)

    def _hold_phase(self, now: float, st: VehicleState | None) -> Setpoint:
        if st is not None:
            sp = self._next(Event.STATE_BACK, now, st, f"resume {self.sup.resume.name}")
            if sp is not _SAME:
                return sp
        return self._level()

    # -- landing ------------------------------------------------------------------------------
    def _landing(self, now: float, st: VehicleState | None) -> Setpoint:
        land = self.scratch.land
        if land is not None and land["t_touch"] is not None:
            return self._ramp_down(now, land, st)              # on the ground: no state needed
        if st is None:
            return self._state_lost(now, st)
        if land is None:
            land = self.scratch.land = {"t0": now, "y": st.p_ned[1], "alt0": st.altitude,
                                        "t_touch": None, "low_since": None}
        if st.altitude > 0.05 and not self.telemetry.on_ground and not self._held_up(now, land):
            alt_ref = max(-0.5, land["alt0"] - self.config.descent_rate * (now - land["t0"]))
            sp = self._hold_setpoint((land["y"], alt_ref), st)
            if self.curve.ratio(sp.throttle) >= GROUND_THRUST_RATIO:
                land["low_since"] = None
            elif land["low_since"] is None:
                land["low_since"] = now
            return sp
        land["t_touch"], land["ratio"] = now, min(self.steady_ratio, 1.0)
        return self._ramp_down(now, land, st)

    def _held_up(self, now: float, land: dict) -> bool:
        """Touchdown told by the thrust: below GROUND_THRUST_RATIO for GROUND_THRUST_S, which
        no airborne vehicle keeps up (it would sink ever faster), so the ground holds it. The
        other two signs can both fail: PX4's altitude can drift by a few tenths of a metre
        over a flight, and after a touchdown at an estimated 0.13 m on PX4 SIH (2026-12-22)
        EKF2's altitude wandered up to 1.2 m while the vehicle stood on the ground with 0.45
        m g of thrust, so its land detector never said ON_GROUND either (the landing timed
        out after 60 s)."""
        return land["low_since"] is not None and now - land["low_since"] >= GROUND_THRUST_S

    def _ramp_down(self, now: float, land: dict, st) -> Setpoint:
        """After touchdown: level, thrust ramped to zero (PX4's land detector), then disarm."""
        frac = 1.0 - (now - land["t_touch"]) / self.config.landing_ramp_s
        if frac <= 0.0:
            sp = self._next(Event.TOUCHED_DOWN, now, st)
            return self._idle() if sp is _SAME else sp
        return Setpoint(0.0, 0.0, 0.0, self.curve.throttle(land["ratio"] * frac))

    def _disarming(self, now: float, st) -> Setpoint:
        tel = self.telemetry
        if tel.heartbeat_after(self.scratch.entered_n) is not None and not tel.armed:
            event = Event.CONFIRMED                        # (also when PX4 disarmed itself)
        else:
            event = self._confirm(now, _CMD_ARM, (0.0,), lambda: not tel.armed)
        if event is not None:
            self._dispatch(event, now)
            if event is Event.REFUSED:
                self.commander.cancel()                    # "not landed yet": ask again
        return self._idle()

    # -- failsafe phases ----------------------------------------------------------------------
    def _autopilot_land(self, now: float, st) -> Setpoint | None:
        """AUTO.LAND asked for until confirmed; meanwhile a closed-loop hold with a state,
        level without one (the autopilot takes over from either)."""
        s = self.scratch
        if not s.mode_asked:
            event = self._confirm(now, _CMD_MODE, _AUTO_LAND,
                                  lambda: self.telemetry.main_mode == 4)
            if event is not None:
                self._dispatch(event, now, self.commander.last_error or "")
                s.mode_asked = event is Event.CONFIRMED
                if event is Event.REFUSED:
                    self.commander.cancel()
        return self._level() if st is None else self._hold_here(st)

    def _reengage(self, now: float, st: VehicleState | None) -> Setpoint | None:
        event = self._confirm(now, _CMD_MODE, _OFFBOARD, lambda: self.telemetry.offboard)
        if event is not None:
            sp = self._next(event, now, st, self.commander.last_error or "")
            if sp is not _SAME:
                return sp
        return self._level() if st is None else self._hold_here(st)   # the switch-over setpoint

    def _yielded(self, now: float, st) -> Setpoint | None:
        return self._hold_here(st)

    # -- records ------------------------------------------------------------------------------
    def _run_facts(self) -> dict:
        return {"result": self.sup.result, "overruns": self.clock.overruns,
                "failsafes": self.failsafes, "controller": self.controller.kind,
                "design": self.art.name, "design_hash": self.art.hash[:16],
                "lockstep": self.config.lockstep, "period_design_ms": self.period * 1e3,
                "link": self.port.stats.as_dict(),
                "link_load": self.port.load() if hasattr(self.port, "load") else None,
                "gcs": None if self.gcs is None else dict(self.gcs.counts),
                "streams_turned_off": self.turned_off,
                "rejected_datagrams": self.port.stats.rejected(),
                "log_errors": 0 if self.tlog is None else self.tlog.errors,
                "received": self.telemetry.counts,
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
"""The setpoint of each phase (and the events it raises itself)."""

_ON_ENTRY = {
    Phase.TAKEOFF: Bridge._on_takeoff, Phase.MISSION: Bridge._on_mission,
    Phase.LANDING: Bridge._on_landing,
}
"""What entering a phase does, given the phase it was entered from."""


# -- command line -------------------------------------------------------------------------------

def _add_arguments(p: argparse.ArgumentParser) -> None:
    d = BridgeConfig
    p.add_argument("--connect", default=d.connect,
                   help="udpin:HOST:PORT (PX4 SITL's offboard port) or udpout:HOST:PORT, "
                        "loopback only unless --allow-remote (default %(default)s); or a "
                        "serial line: serial:///dev/ttyACM0:921600, or /dev/ttyUSB0 with --baud")
    p.add_argument("--baud", type=int, default=None,
                   help="baud rate of a serial --connect given as a device path")
    p.add_argument("--gcs", default=None, metavar="ENDPOINT",
                   help="a ground station beside the bridge (udpout:127.0.0.1:14550): the "
                        "vehicle's traffic forwarded to it, its traffic to the vehicle, APC's "
                        "values (NAMED_VALUE_FLOAT, DEBUG_FLOAT_ARRAY) to it")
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
    p.add_argument("--mocap", default=None, metavar="SOURCE",
                   help="motion capture forwarded to the autopilot as ODOMETRY: sih (PX4 SIH's "
                        "ground truth, e.g. sih:noise=0.0005,latency=0.005,rate=100,seed=1) or "
                        "vicon|optitrack|qualisys|vrpn|nokov|fzmotion:host=H,body=NAME"
                        "[,frame=nwu|enu|ned][,origin=LAT/LON/ALT] (docs/sitl.md)")
    p.add_argument("--state", dest="state_source", choices=STATE_SOURCES, default="auto",
                   help="position/velocity from the mocap or the autopilot's estimate "
                        "(default: the mocap when there is one)")
    p.add_argument("--truth", action="store_true",
                   help="also ask PX4 SITL for SIH's ground truth and report the flight on it "
                        "(implied by --mocap sih)")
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
                        max_fallback_steps=args.max_fallback_steps, mocap=args.mocap,
                        baud=args.baud, gcs=args.gcs,
                        state_source=args.state_source, truth=args.truth)


def _print_summary(s: dict, out=None) -> None:
    out = out or sys.stdout            # (looked up now: a default would keep the import's)
    p = s["period_ms"]
    out.write(f"apc bridge {s['mission']}: {s['result']}, {s['steps']} steps "
              f"({s['controller_steps']} APC), period p50 {p['p50']:.2f} / p99 {p['p99']:.2f} / "
              f"max {p['max']:.2f} ms, {s['overruns']} overruns, "
              f"{s['fallback_steps']} fallback steps, {s['saturated_steps']} saturated "
              f"(max excess {s['max_input_excess']:.3g})\n" if p["p50"] is not None else
              f"apc bridge {s['mission']}: {s['result']}\n")
    for h in s["tracking_error_end_of_each_hold"]:
        if h.get("reached"):
            last = (f" (last second: offset {100 * h['offset_m']:.1f} cm, rms "
                    f"{100 * h['rms_m']:.1f} cm)" if h["offset_m"] is not None else "")
            out.write(f"  hold {h['reference']}: |y - r| = {100 * h['error_m']:.1f} cm{last}, "
                      f"throttle {h['throttle']:.3f}\n")
    env = s.get("disturbance_outside_d1", {})
    if env.get("outside"):
        out.write(f"  disturbance outside D_1 (the certificate's premise) on {env['outside']} of "
                  f"{env['steps']} steps, up to {env['scale']['max']:.3g} times its bound; "
                  f"most often {env['rows'][0]['row']}\n")
    for f in s["failsafes"]:
        out.write(f"  failsafe t={f['t']:.2f} {f['kind']}: {f['action']}\n")


def cmd_bridge(args) -> int:
    """``apc bridge``: fly, write the records, print the summary; returns the exit status."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s bridge %(message)s")
    try:
        bridge = Bridge(_config(args))
    except ApcError as exc:                 # before ValueError/OSError: some subclass them
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (ValueError, OSError) as exc:
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return 2
    handlers = {sig: signal.signal(sig, lambda *_: bridge.request_stop())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = bridge.run()
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    if args.log and not args.no_plots:
        from firmware_bridge.plots import write_flight_plots
        summary["figures"] = [str(p) for p in write_flight_plots(args.log)]
    print(json.dumps(summary, indent=1) if args.json else "", end="\n" if args.json else "")
    if not args.json:
        _print_summary(summary)
    code = result_exit_code(summary["result"])
    if code:
        print(f"apc bridge: {_why(summary)} (exit {code})", file=sys.stderr)
    return code


def _why(summary: dict) -> str:
    """One line: the result and the failsafe that decided it."""
    result, fs = summary["result"], summary["failsafes"]
    if not fs:
        return result
    last = fs[-1]
    detail = f" ({last['detail']})" if last.get("detail") else ""
    return f"{result}: {last['kind']} in {last['phase']}{detail}, {last['action']}"
