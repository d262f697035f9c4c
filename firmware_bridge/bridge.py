"""The 30 Hz MAVLink bridge: PX4's offboard sequence around Algorithm 1, under a supervisor.

One step of the loop (``Bridge._tick``): wait for the next step (:mod:`.clock`), take what
arrived, build the state x from the newest LOCAL_POSITION_NED and ATTITUDE (:mod:`.loop`,
:mod:`.state`), hand the step's events to the supervisor, run the handler of the current phase
(:mod:`.phases`; who flies, the position hold or APC: :mod:`.engagement`), send at most one
SET_ATTITUDE_TARGET and record the step (:mod:`.step_record`, :mod:`.records`). The
configuration is :mod:`.bridge_config`, the command line :mod:`.bridge_cli`.

Where the flight goes next is decided in one place, the transition table of
:mod:`.supervisor` ((phase, event) -> next phase, result, action; docs/supervisor.md). The
events come from the operator (SIGINT/SIGTERM: the first lands, the second aborts; every
wait of the loop lasts at most one period, or 0.3 s in lockstep, so a signal is acted on at
the next step, within 0.5 s, in every phase, CONNECTING included), from :mod:`.watch`
(HEARTBEAT loss, vehicle loss, mode and arming changes believed only when consistent), from
each phase's time limit, and from the phase handlers below (a command
confirmed or refused, APC engaged, the mission over, a state lost, a controller failsafe).
The handlers compute setpoints; the entry actions (:data:`.phases.ON_ENTRY`) prepare a phase.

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

import dataclasses
import gc
import json
import logging
import time

from firmware_bridge.bridge_config import STATE_SOURCES, BridgeConfig
from firmware_bridge.commands import Commander
from firmware_bridge.controllers import Controller, make_controller
from firmware_bridge.engagement import Engagement
from firmware_bridge.gcs import apc_values
from firmware_bridge.guidance import Setpoint, ThrustCurve
from firmware_bridge.loop import VehicleIO
from firmware_bridge.missions import Mission, load_mission
from firmware_bridge.phases import HANDLERS, ON_ENTRY, SAME, PhaseData, idle
from firmware_bridge.records import StepLog, companion_paths, summarize
from firmware_bridge.state import VehicleState
from firmware_bridge.step_record import StepFacts
from firmware_bridge.supervisor import TERMINAL, Event, Phase, Supervisor, phase_timeouts
from firmware_bridge.watch import LinkWatch

__all__ = ["Phase", "BridgeConfig", "Bridge", "STATE_SOURCES"]

log = logging.getLogger(__name__)


class Bridge:
    """One flight: the vehicle's side (:class:`.loop.VehicleIO`), the supervisor, the phase
    handlers, the engagement of APC and the records.

    Parameters
    ----------
    config : BridgeConfig
        The flight's configuration.
    on_step : callable, optional
        ``on_step(bridge)`` after every step, in the loop's thread (tests inject faults).
    mission : Mission, optional
        Flown instead of ``config.mission``.
    controller : Controller, optional
        Flown instead of APC (``config.controller``) after the hand-over (an identification
        flight's excitation); its ``art`` is the design.
    """

    def __init__(self, config: BridgeConfig, on_step=None, mission: Mission | None = None,
                 controller: Controller | None = None):
        self.config, self.on_step = config, on_step
        self.mission = mission or load_mission(config.mission, config.duration_scale)
        self.controller = controller or make_controller(config.controller, config.controller_folder)
        self.art = self.controller.art
        vehicle = self.art.extra.get("vehicle", {})
        self.hover_altitude = float(vehicle.get("hover_altitude", 0.0))
        self.g = float(vehicle.get("g", 9.8))
        self.period = self.art.require_ts("apc bridge")
        self.curve = ThrustCurve(config.hover_thrust, config.thrust_model_factor)
        self.io = io = VehicleIO(config, self.art, self.period, self.curve)
        self.port, self.telemetry, self.clock = io.port, io.telemetry, io.clock
        self.tlog, self.state_map = io.tlog, io.state_map
        self.watch = LinkWatch(self.telemetry, config.heartbeat_timeout_s,
                               config.vehicle_lost_s, config.mode_confirm_s,
                               ask=io.ask_current_mode)
        self.commander = Commander(self.port, self.telemetry, config.autopilot)
        self.engagement = Engagement(self.controller, self.curve, self.g, self.period,
                                     lambda: self.watch.heartbeat_lost)
        self.guide = self.engagement.guide
        self.steps = StepLog(self.art.n, self.art.nd)
        self.sup = Supervisor(phase_timeouts(config, self.mission.duration))
        self.scratch = PhaseData()
        self.failsafes: list[dict] = []
        self.k = 0
        self.facts = StepFacts(0, 0.0, 0.0, 0.0)
        self._wall0 = time.monotonic()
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
    def result(self):
        """The flight's result so far (:class:`apc_codegen.errors.BridgeResult`, or None)."""
        return self.sup.result

    def request_stop(self) -> None:
        """Land and exit (first call); end the loop at once (second call). Thread-safe: it
        only counts, the loop reacts at its next step."""
        self.sup.request_stop()

    def wall_elapsed(self) -> float:
        """Wall-clock seconds since the bridge was made."""
        return time.monotonic() - self._wall0

    def run(self) -> dict:
        """Fly until DONE or FAILED; returns the summary (records are written if ``log``)."""
        log.info("waiting for the HEARTBEAT of system %d/%d on %s (bound to %s:%d)",
                 *self.config.autopilot, self.config.connect, *self.address)
        # What exists before the flight (modules, the design, the controller) is moved out of
        # the collector's reach: a full collection over it took 55-100 ms, three periods, in
        # the middle of a flight. What the flight allocates is young and quick to collect.
        gc.collect()
        gc.freeze()
        try:
            while self.phase not in TERMINAL:
                self.clock.wait(self.io.pump)
                self._tick()
                if self.on_step is not None:
                    self.on_step(self)
        finally:
            gc.unfreeze()
            self.io.close()
        return self.finish()

    def finish(self) -> dict:
        """Summary of the flight; with a log, the step log and the summary are written."""
        self.sup.finish()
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

    # -- one step -----------------------------------------------------------------------------
    def _tick(self) -> None:
        """One step: the state, the supervisor's events, the phase's setpoint, the record."""
        now = self.clock.now()
        self.facts = facts = StepFacts(self.k, now, time.monotonic(),
                                       self.telemetry.state_age(now))
        phase = self.phase
        state = self.io.state(now, facts) if phase is not Phase.CONNECTING else None
        for event, detail in self._events(now, state):
            self.dispatch(event, now, detail)
        sp = self.handle(now, state) if self.phase not in TERMINAL else None
        if sp is not None:
            self.io.send_setpoint(sp, state, now, self.engagement.u_box, facts)
        self.io.own_heartbeat(now)
        facts.phase = int(phase)
        row = facts.row()
        gcs = self.io.gcs
        if gcs is not None and gcs.values_due(now):
            gcs.send_values(apc_values(row, self.period, self.hover_altitude), now)
        self.steps.append(**row)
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
        elapsed = self.wall_elapsed()
        if elapsed > limit and not self.sup.stop_requested:
            log.warning("wall-clock guard of %.0f s reached: landing", limit)
            self.request_stop()
        if elapsed > 1.5 * limit:
            self.sup.request_abort()

    # -- the supervisor's table ---------------------------------------------------------------
    def handle(self, now: float, st: VehicleState | None) -> Setpoint | None:
        """The current phase's setpoint (:data:`.phases.HANDLERS`)."""
        return HANDLERS[self.phase](self, now, st)

    def dispatch(self, event: Event, now: float, detail: str = "") -> bool:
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
        self.scratch = PhaseData(entered_n=self.telemetry.received)
        self.commander.cancel()
        entry = ON_ENTRY.get(entered)
        if entry is not None:
            entry(self, now, before)
        return True

    def next_phase(self, event: Event, now: float, st, detail: str = "", setpoint=SAME):
        """A handler's event: the new phase's setpoint (``setpoint`` if given, else its
        handler's) when the phase changed, else :data:`.phases.SAME`."""
        if not self.dispatch(event, now, detail):
            return SAME
        if self.phase in TERMINAL:
            return idle() if self.phase is Phase.DONE else None
        return self.handle(now, st) if setpoint is SAME else setpoint

    # -- records ------------------------------------------------------------------------------
    def _run_facts(self) -> dict:
        io = self.io
        return {"result": self.sup.result, "overruns": self.clock.overruns,
                "failsafes": self.failsafes, "controller": self.controller.kind,
                "design": self.art.name, "design_hash": self.art.hash[:16],
                "lockstep": self.config.lockstep, "period_design_ms": self.period * 1e3,
                "link": self.port.stats.as_dict(),
                "link_load": self.port.load() if hasattr(self.port, "load") else None,
                "gcs": None if io.gcs is None else dict(io.gcs.counts),
                "streams_turned_off": io.turned_off,
                "rejected_datagrams": self.port.stats.rejected(),
                "log_errors": 0 if self.tlog is None else self.tlog.errors,
                "received": self.telemetry.counts, "commands": self.commander.log,
                "u_s_thrust_max": self.engagement.u_s_thrust_max()}

    def _meta(self) -> dict:
        return {"config": self.config.describe(), "design_hash": self.art.hash,
                "mission": {"name": self.mission.name,
                            "holds": [dataclasses.asdict(h) for h in self.mission.holds]},
                "period": self.period, "hover_altitude": self.hover_altitude, "g": self.g,
                "ground_z": self.state_map.ground_z}
