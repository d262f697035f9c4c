"""The bridge's supervisor: its phases, the events that move it, and one transition table.

Every decision about where a flight goes next is a row of :data:`TABLE`,
``(phase, event) -> Transition(next phase, result, note)``, and the table is complete: every
phase has a reaction to every event, operator signals, telemetry timeouts and the phase's own
time limit included (rows not written below are "stay", and say so). The bridge
(:mod:`.bridge`) raises the events, runs the phase handlers and the entry actions; this module
holds no I/O, so a test can drive every pair. ``python -m firmware_bridge.supervisor`` prints
the table as Markdown (it is in docs/supervisor.md).

Signals: the first SIGINT/SIGTERM (:attr:`Event.STOP`) lands if a landing is possible (the
bridge's own landing while it flies with a state, AUTO.LAND when it has none or does not
control the vehicle, a disarm on the ground); the second (:attr:`Event.ABORT`) ends the bridge
at once. No wait is unbounded: :func:`phase_timeouts` gives every phase a time limit, and
:attr:`Event.VEHICLE_LOST` (nothing from the autopilot for ``vehicle_lost_s``) ends any phase.

Repeated state losses: a state that keeps failing (stale, or non-finite from a vehicle that
keeps sending NaN) is not a healthy vehicle even when each loss is short. The loss that makes
more than :data:`STATE_LOSS_LIMIT` within :data:`STATE_LOSS_WINDOW_S` is
:attr:`Event.STATE_UNRELIABLE` instead of STATE_LOST (:meth:`Supervisor.state_loss`): the
autopilot lands (AUTO.LAND), which needs none of the bridge's state.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from apc_codegen.errors import BridgeResult
from apc_codegen.tables import markdown_table

__all__ = ["Phase", "Event", "Transition", "TABLE", "RESUME", "phase_timeouts", "Supervisor",
           "table_markdown", "TERMINAL", "ARMED_PHASES", "STATE_LOSS_LIMIT", "STATE_LOSS_WINDOW_S"]

STATE_LOSS_LIMIT = 3
"""State losses within :data:`STATE_LOSS_WINDOW_S` that are still answered by HOLD; the next
one lands (a loss a second at 30 Hz, the worst that still flies a mission, makes 10 in 10 s)."""
STATE_LOSS_WINDOW_S = 10.0
"""The window [s] of :data:`STATE_LOSS_LIMIT` (bridge time)."""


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


class Event(enum.Enum):
    """What moves the supervisor (the value is the table's description)."""

    CONNECTED = "the autopilot's first HEARTBEAT"
    READY = "stream rates acknowledged, pre-arm checks passed, setpoints streamed long enough"
    CONFIRMED = "the phase's command acknowledged and confirmed by a fresh HEARTBEAT"
    REFUSED = "the autopilot refused the phase's command"
    NO_ACK = "no COMMAND_ACK to the phase's command after every attempt (not a refusal)"
    TWO_ENDPOINTS = ("a second UDP endpoint sent packets with the autopilot's ids (a spoofer, "
                     "or another vehicle): refused before arming, dropped once armed")
    ENGAGED = "APC took over: inside X with P_N solved"
    MISSION_END = "the last hold of the mission is over"
    TOUCHED_DOWN = "on the ground and the thrust ramped down"
    STATE_LOST = "no fresh LOCAL_POSITION_NED/ATTITUDE, or a non-finite state"
    STATE_BACK = "a fresh, finite state again"
    STATE_UNRELIABLE = ("a state loss that makes more than STATE_LOSS_LIMIT within "
                        "STATE_LOSS_WINDOW_S: the state keeps failing")
    FALLBACK_LIMIT = "more than max_fallback_steps consecutive controller fallbacks"
    MODEL_MISMATCH = "the roll left the design's attitude model for model_gap_steps steps"
    NOT_ENGAGED = "APC could not take over again within takeoff_timeout_s"
    HEARTBEAT_LOST = "no HEARTBEAT for heartbeat_timeout_s (the rest of the link may be fine)"
    HEARTBEAT_BACK = "the HEARTBEAT returned, the vehicle still in OFFBOARD"
    HEARTBEAT_BACK_ELSEWHERE = "the HEARTBEAT returned, armed but no longer in OFFBOARD"
    TAKEOVER = ("someone else switched the armed vehicle out of OFFBOARD: the pilot's "
                "takeover (consecutive reports say it, or one and the fresh HEARTBEAT "
                "the bridge asked for)")
    OFFBOARD_AGAIN = "consistent reports: armed and in OFFBOARD again"
    DISARMED = "two consecutive HEARTBEATs disarmed, consistent with being on the ground"
    CONTRADICTION = "HEARTBEATs say disarmed while EXTENDED_SYS_STATE or the altitude say flying"
    VEHICLE_LOST = "nothing at all from the autopilot for vehicle_lost_s"
    TIMEOUT = "the phase's time limit expired"
    STOP = "the first SIGINT/SIGTERM (or request_stop)"
    ABORT = "the second SIGINT/SIGTERM, or the wall-clock guard's hard limit"


RESUME = "resume"
"""``Transition.next`` of a return to the phase a HOLD or REENGAGE interrupted."""


@dataclass(frozen=True)
class Transition:
    """One row of the table.

    Parameters
    ----------
    next : Phase, "resume" or None
        The next phase (None: stay; :data:`RESUME`: the interrupted phase).
    result : BridgeResult, optional
        The flight's result this transition decides; a later transition may still override
        it until DONE (not an ABORTED one).
    note : str
        What the bridge does, for the failsafe log and the documentation.
    failsafe : bool
        Record the event in the summary's ``failsafes``.
    """

    next: Phase | str | None
    result: BridgeResult | None = None
    note: str = "stay"
    failsafe: bool = True


TERMINAL = frozenset({Phase.DONE, Phase.FAILED})
ARMED_PHASES = frozenset({Phase.TAKEOFF, Phase.MISSION, Phase.LANDING, Phase.DISARMING,
                          Phase.HOLD, Phase.AUTOPILOT_LAND, Phase.REENGAGE, Phase.YIELDED})
_GROUND = (Phase.CONNECTING, Phase.STREAMING, Phase.OFFBOARD)
_FLOWN = (Phase.TAKEOFF, Phase.MISSION, Phase.LANDING)      # the bridge flies it with a state
_OURS = _FLOWN + (Phase.HOLD,)                               # ... or holds it level
_FAILSAFE = BridgeResult.LANDED_AFTER_FAILSAFE
_R = BridgeResult
_STAY = Transition(None, note="stay (not possible or nothing to do here)", failsafe=False)


def _t(next_, result=None, note="", failsafe=True) -> Transition:
    return Transition(next_, result, note or (next_.name if isinstance(next_, Phase) else next_),
                      failsafe)


def _rows() -> dict:
    P, E = Phase, Event
    land = {p: _t(P.LANDING, _FAILSAFE, "land") for p in (P.TAKEOFF, P.MISSION)}
    rows = {
        (P.CONNECTING, E.CONNECTED): _t(P.STREAMING, failsafe=False),
        (P.STREAMING, E.READY): _t(P.OFFBOARD, failsafe=False),
        (P.STREAMING, E.REFUSED): _t(P.FAILED, _R.FAILED, "exit (a stream rate was refused)"),
        (P.OFFBOARD, E.CONFIRMED): _t(P.ARMING, failsafe=False),
        (P.OFFBOARD, E.REFUSED): _t(P.FAILED, _R.FAILED, "exit (OFFBOARD refused)"),
        (P.ARMING, E.CONFIRMED): _t(P.TAKEOFF, failsafe=False),
        (P.ARMING, E.REFUSED): _t(P.DISARMING, _R.FAILED, "disarm and exit (arming refused)"),
        (P.TAKEOFF, E.ENGAGED): _t(P.MISSION, failsafe=False),
        (P.MISSION, E.MISSION_END): _t(P.LANDING, _R.COMPLETED, "land", failsafe=False),
        (P.LANDING, E.TOUCHED_DOWN): _t(P.DISARMING, failsafe=False),
        (P.DISARMING, E.CONFIRMED): _t(P.DONE, note="exit", failsafe=False),
        (P.DISARMING, E.REFUSED): _t(None, note="ask again (not landed yet)", failsafe=False),
        (P.AUTOPILOT_LAND, E.CONFIRMED): _t(None, note="wait for the disarm", failsafe=False),
        (P.AUTOPILOT_LAND, E.REFUSED): _t(None, note="ask again", failsafe=False),
        (P.REENGAGE, E.CONFIRMED): _t(RESUME, note="resume"),
        (P.REENGAGE, E.REFUSED): _t(P.YIELDED, _R.YIELDED, "yield to the autopilot"),
        **_unanswered_rows(),
        **_two_endpoint_rows(),
        (P.HOLD, E.STATE_BACK): _t(RESUME, note="resume"),
        **{(p, E.STATE_LOST): _t(P.HOLD, note="level hover") for p in
           (P.TAKEOFF, P.MISSION, P.LANDING)},
        **{(p, E.STATE_UNRELIABLE): _t(P.AUTOPILOT_LAND, _FAILSAFE, "the autopilot lands "
                                       "(AUTO.LAND): the state keeps failing") for p in _FLOWN},
        **{(P.MISSION, e): land[P.MISSION] for e in
           (E.FALLBACK_LIMIT, E.MODEL_MISMATCH, E.NOT_ENGAGED)},
    }
    for p in _OURS + (P.REENGAGE,):
        rows[p, E.HEARTBEAT_LOST] = _t(None, note="keep streaming")
        rows[p, E.HEARTBEAT_BACK] = _t(None, note="continue")
    for p in _OURS:
        rows[p, E.HEARTBEAT_BACK_ELSEWHERE] = _t(P.REENGAGE, note="re-engage OFFBOARD")
        rows[p, E.TAKEOVER] = _t(P.YIELDED, _R.YIELDED,
                                 "yield to the pilot: never resume; wait for the disarm")
        rows[p, E.CONTRADICTION] = _t(P.LANDING, _FAILSAFE, "land (link integrity)")
    rows[P.LANDING, E.CONTRADICTION] = _t(None, note="go on landing")
    for p in (P.TAKEOFF, P.MISSION, P.HOLD, P.REENGAGE):
        rows[p, E.DISARMED] = _t(P.DONE, _R.AUTOPILOT_LANDED, "exit (disarmed on the ground)")
    rows[P.LANDING, E.DISARMED] = _t(P.DONE, note="exit (PX4 disarmed after touchdown)",
                                     failsafe=False)
    rows[P.DISARMING, E.DISARMED] = _t(P.DONE, note="exit", failsafe=False)
    rows[P.AUTOPILOT_LAND, E.DISARMED] = _t(P.DONE, _R.AUTOPILOT_LANDED, "exit")
    rows[P.YIELDED, E.DISARMED] = _t(P.DONE, _R.YIELDED, "exit")
    rows[P.YIELDED, E.OFFBOARD_AGAIN] = _t(P.LANDING, _FAILSAFE,
                                           "land under closed-loop control")
    rows[P.REENGAGE, E.OFFBOARD_AGAIN] = _t(RESUME, note="resume")
    for p in (P.AUTOPILOT_LAND, P.YIELDED):
        rows[p, E.CONTRADICTION] = _t(P.AUTOPILOT_LAND, _FAILSAFE, "the autopilot lands")
    # time limits
    rows.update({
        (P.CONNECTING, E.TIMEOUT): _t(P.FAILED, _R.NO_VEHICLE, "exit (no HEARTBEAT)"),
        (P.STREAMING, E.TIMEOUT): _t(P.FAILED, _R.FAILED, "exit (pre-arm checks not passed)"),
        (P.OFFBOARD, E.TIMEOUT): _t(P.FAILED, _R.FAILED, "exit (OFFBOARD not confirmed)"),
        (P.ARMING, E.TIMEOUT): _t(P.DISARMING, _R.FAILED, "disarm and exit (not armed)"),
        (P.TAKEOFF, E.TIMEOUT): _t(P.LANDING, _FAILSAFE, "land (APC did not take over)"),
        (P.MISSION, E.TIMEOUT): _t(P.LANDING, _FAILSAFE, "land"),
        (P.LANDING, E.TIMEOUT): _t(P.AUTOPILOT_LAND, _FAILSAFE, "the autopilot lands"),
        (P.DISARMING, E.TIMEOUT): _t(P.FAILED, _R.FAILED, "exit (not disarmed)"),
        (P.HOLD, E.TIMEOUT): _t(P.AUTOPILOT_LAND, _FAILSAFE, "the autopilot lands (AUTO.LAND)"),
        (P.AUTOPILOT_LAND, E.TIMEOUT): _t(P.FAILED, _R.GAVE_UP,
                                          "exit (no disarm after AUTO.LAND)"),
        (P.REENGAGE, E.TIMEOUT): _t(P.YIELDED, _R.YIELDED, "yield to the autopilot"),
        (P.YIELDED, E.TIMEOUT): _t(P.FAILED, _R.YIELDED, "exit (still not disarmed)"),
    })
    # operator signals
    for p in _GROUND:
        rows[p, E.STOP] = _t(P.DONE, _R.STOPPED, "exit (not armed)")
    rows[P.ARMING, E.STOP] = _t(P.DISARMING, _R.STOPPED, "disarm")
    for p in (P.TAKEOFF, P.MISSION, P.REENGAGE):
        rows[p, E.STOP] = _t(P.LANDING, _R.STOPPED, "land")
    for p in (P.HOLD, P.YIELDED):
        rows[p, E.STOP] = _t(P.AUTOPILOT_LAND, _R.STOPPED, "the autopilot lands (AUTO.LAND)")
    for p in (P.LANDING, P.DISARMING, P.AUTOPILOT_LAND):
        rows[p, E.STOP] = _t(None, note="already landing: go on (a second signal aborts)")
    for p in Phase:
        if p not in TERMINAL:
            rows[p, E.ABORT] = _t(P.FAILED, _R.ABORTED, "exit at once")
            if p is not P.CONNECTING:
                rows[p, E.VEHICLE_LOST] = _t(P.FAILED, _R.VEHICLE_LOST,
                                             "exit (its own failsafe acts)")
    return rows


def _unanswered_rows() -> dict:
    """NO_ACK: before arming the bridge gives up (exit 7, the autopilot does not answer);
    later it asks again where REFUSED does, and yields where REFUSED yields."""
    P, E = Phase, Event
    gave_up = "exit (the autopilot does not answer)"
    return {
        (P.STREAMING, E.NO_ACK): _t(P.FAILED, _R.GAVE_UP, gave_up),
        (P.OFFBOARD, E.NO_ACK): _t(P.FAILED, _R.GAVE_UP, gave_up),
        (P.ARMING, E.NO_ACK): _t(P.DISARMING, _R.GAVE_UP, "disarm and exit (no answer to arming)"),
        (P.DISARMING, E.NO_ACK): _t(None, note="ask again"),
        (P.AUTOPILOT_LAND, E.NO_ACK): _t(None, note="ask again"),
        (P.REENGAGE, E.NO_ACK): _t(P.YIELDED, _R.YIELDED, "yield to the autopilot"),
    }


def _two_endpoint_rows() -> dict:
    """TWO_ENDPOINTS: nothing is armed while two endpoints claim the vehicle; once armed, the
    pinned endpoint (which answered the whole pre-arm sequence) keeps flying it."""
    P, E = Phase, Event
    rows = {(p, E.TWO_ENDPOINTS): _t(P.FAILED, _R.FAILED, "exit (nothing armed)")
            for p in _GROUND}
    rows[P.ARMING, E.TWO_ENDPOINTS] = _t(P.DISARMING, _R.FAILED, "disarm and exit")
    for p in ARMED_PHASES:
        rows[p, E.TWO_ENDPOINTS] = _t(None, note="go on with the pinned endpoint (the other "
                                      "is dropped: unpinned)")
    return rows


def _complete(rows: dict) -> dict:
    return {(p, e): rows.get((p, e), _STAY) for p in Phase for e in Event}


TABLE: dict[tuple[Phase, Event], Transition] = _complete(_rows())
"""(phase, event) -> Transition, for every phase and every event."""


def phase_timeouts(cfg, mission_s: float) -> dict[Phase, float]:
    """Every phase's time limit [s] from a ``BridgeConfig`` (terminal phases: inf).

    MISSION's is the mission's own length plus the take-off time limit (a mission whose holds
    are over raises MISSION_END long before); YIELDED waits ``yield_timeout_s`` for the
    autopilot's disarm.
    """
    return {
        Phase.CONNECTING: cfg.connect_timeout_s, Phase.STREAMING: cfg.connect_timeout_s,
        Phase.OFFBOARD: cfg.command_timeout_s, Phase.ARMING: cfg.command_timeout_s,
        Phase.TAKEOFF: cfg.takeoff_timeout_s,
        Phase.MISSION: mission_s + cfg.takeoff_timeout_s,
        Phase.LANDING: cfg.landing_timeout_s, Phase.DISARMING: cfg.disarm_timeout_s,
        Phase.HOLD: cfg.state_loss_land_s, Phase.AUTOPILOT_LAND: cfg.autopilot_land_timeout_s,
        Phase.REENGAGE: cfg.command_timeout_s, Phase.YIELDED: cfg.yield_timeout_s,
        Phase.DONE: math.inf, Phase.FAILED: math.inf,
    }


class Supervisor:
    """The current phase, when it was entered, the phase to resume, the result and signals.

    Only its own methods change its state: :meth:`apply` (the table), :meth:`request_stop` and
    :meth:`request_abort` (the operator, the wall-clock guard), :meth:`finish`, and
    :meth:`start_in` (the table's tests).

    Parameters
    ----------
    timeouts : dict
        Every phase's time limit [s] (:func:`phase_timeouts`).
    """

    def __init__(self, timeouts: dict[Phase, float]):
        self.timeouts = dict(timeouts)
        self.phase, self.t0 = Phase.CONNECTING, 0.0
        self.resume: Phase = Phase.MISSION
        self.result: BridgeResult | None = None
        self._signals = 0                # requests counted (from a signal handler's thread)
        self._signals_taken = 0
        self._losses: list[float] = []   # times of the state losses within the window

    def start_in(self, phase: Phase, now: float) -> None:
        """Start over in ``phase`` at ``now`` (resuming MISSION, no result yet): how the
        table's tests put a supervisor in each phase without flying there."""
        self.phase, self.t0, self.resume, self.result = phase, now, Phase.MISSION, None

    def request_stop(self) -> None:
        """One operator request: the first lands, the second aborts (:meth:`take_signal`).
        Thread-safe: it only counts."""
        self._signals += 1

    def request_abort(self) -> None:
        """Abort at the next step, whatever was requested before."""
        self._signals = max(self._signals, 2)

    @property
    def stop_requested(self) -> bool:
        """Any request was made."""
        return self._signals > 0

    def finish(self) -> BridgeResult:
        """The flight's result; FAILED when no transition decided one."""
        if self.result is None:
            self.result = BridgeResult.FAILED
        return self.result

    def state_loss(self, now: float) -> Event:
        """The event of a state loss at ``now``: STATE_LOST, or STATE_UNRELIABLE once more
        than :data:`STATE_LOSS_LIMIT` came within :data:`STATE_LOSS_WINDOW_S`."""
        self._losses = [t for t in self._losses if now - t < STATE_LOSS_WINDOW_S] + [now]
        return Event.STATE_UNRELIABLE if len(self._losses) > STATE_LOSS_LIMIT else Event.STATE_LOST

    def take_signal(self) -> Event | None:
        """STOP for the first request, ABORT once there were two; each delivered once."""
        pending = min(self._signals, 2)
        if pending <= self._signals_taken:
            return None
        self._signals_taken = pending
        return Event.STOP if pending == 1 else Event.ABORT

    def expired(self, now: float) -> bool:
        """The current phase's time limit is over."""
        return now - self.t0 > self.timeouts[self.phase]

    def apply(self, event: Event, now: float) -> tuple[Transition, Phase | None]:
        """Look ``event`` up in the current phase; returns the row and the phase entered (None
        when the phase stays). HOLD and REENGAGE remember the phase to resume."""
        row = TABLE[self.phase, event]
        if row.result is not None and self.result is not BridgeResult.ABORTED:
            self.result = row.result
        if row.next is None:
            return row, None
        nxt = self.resume if row.next == RESUME else row.next
        if nxt in (Phase.HOLD, Phase.REENGAGE) and self.phase in _FLOWN:
            self.resume = self.phase            # (HOLD -> REENGAGE keeps HOLD's)
        self.phase, self.t0 = nxt, now
        return row, nxt


def _next_name(nxt) -> str:
    """A transition's next phase as the table shows it (RESUME and the like as they are)."""
    return "—" if nxt is None else nxt if isinstance(nxt, str) else nxt.name


def table_markdown() -> str:
    """The table as Markdown, one section per phase (docs/supervisor.md)."""
    lines = ["# The bridge's supervisor", "",
             "Generated by `python -m firmware_bridge.supervisor` from "
             "`firmware_bridge/supervisor.py`; every (phase, event) pair, rows marked *stay* "
             "change nothing.", "", "## Events", ""]
    lines += [f"- **{e.name}**: {e.value}" for e in Event]
    lines += ["", "## Repeated state losses", "",
              f"A state lost more than STATE_LOSS_LIMIT = {STATE_LOSS_LIMIT} times within "
              f"STATE_LOSS_WINDOW_S = {STATE_LOSS_WINDOW_S:g} s (stale, or non-finite from a "
              "vehicle that keeps sending NaN) is not a healthy vehicle, however short each "
              f"loss: loss number {STATE_LOSS_LIMIT + 1} within the window is STATE_UNRELIABLE "
              "instead of STATE_LOST, and the autopilot lands (AUTO.LAND needs none of the "
              "bridge's state). Fewer losses are each answered by HOLD, and the flight resumes "
              "when the state is back."]
    for p in Phase:
        listed = [(e, TABLE[p, e]) for e in Event if TABLE[p, e] is not _STAY]
        rows = [[e.name, _next_name(t.next), t.result or "", t.note] for e, t in listed]
        rows.append(["*every other event*", "—", "", "stay"])
        lines += ["", f"## {p.name}", "", *markdown_table(["event", "next", "result", "action"],
                                                          rows)]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(table_markdown(), end="")
