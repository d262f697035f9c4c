"""The phase handlers the supervisor's phases run, and what entering a phase does.

Each handler ``handler(bridge, now, st)`` computes the step's setpoint of its phase (None: send
nothing) and raises the events only it can see: a command confirmed or refused, APC engaged,
the mission over, a state lost, a controller failsafe (:meth:`.bridge.Bridge.next_phase`,
:meth:`.bridge.Bridge.dispatch`). :data:`HANDLERS` maps every phase to its handler,
:data:`ON_ENTRY` the phases that prepare something when entered. The phases themselves are
described in :mod:`.bridge` and their transitions in :mod:`.supervisor`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.commands import Status
from firmware_bridge.conventions import Mode
from firmware_bridge.guidance import Setpoint
from firmware_bridge.state import VehicleState
from firmware_bridge.supervisor import Event, Phase
from firmware_bridge.telemetry import VehicleReport

__all__ = ["PhaseData", "HANDLERS", "ON_ENTRY", "SAME", "idle", "GROUND_THRUST_RATIO",
           "GROUND_THRUST_S"]

log = logging.getLogger(__name__)

_CMD_MODE = mavlink.MAV_CMD_DO_SET_MODE
_CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
_CMD_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
_OFFBOARD = Mode.OFFBOARD.set_mode_params
_AUTO_LAND = Mode.AUTO_LAND.set_mode_params
_FLYING_OFFBOARD = VehicleReport(armed=True, offboard=True)   # what ARMING/REENGAGE confirmed
#: LANDING's touchdown by thrust (:func:`_held_up`): the hold commanded less than 0.7 m g
#: for 2 s. Airborne, 0.3 g of deficit sinks a vehicle from X's highest altitude (3 m above
#: the ground) to the ground in 1.4 s.
GROUND_THRUST_RATIO, GROUND_THRUST_S = 0.7, 2.0

SAME = object()
"""What :meth:`.bridge.Bridge.next_phase` returns when the event left the phase unchanged."""

_COMMAND_EVENTS = {Status.FAILED: Event.REFUSED, Status.UNANSWERED: Event.NO_ACK}
"""The supervisor's event of a command that ended without being accepted."""


@dataclass
class PhaseData:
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


def idle() -> Setpoint:
    return Setpoint(0.0, 0.0, 0.0, 0.0)


def _confirm(b, now: float, command: int, params: tuple, confirmed) -> Event | None:
    """Send ``command`` until accepted, then wait for a fresh HEARTBEAT where ``confirmed()``
    holds; CONFIRMED, REFUSED, NO_ACK or None (pending)."""
    s = b.scratch
    if s.await_hb is None:
        status = b.commander.run(command, params, now)
        if status in _COMMAND_EVENTS:
            return _COMMAND_EVENTS[status]
        if status is Status.ACCEPTED:
            s.await_hb = b.commander.acked_at
        return None
    if b.telemetry.heartbeat_after(s.await_hb) is None:
        return None
    s.await_hb = None
    return Event.CONFIRMED if confirmed() else None


# -- entry actions ------------------------------------------------------------------------------

def _on_takeoff(b, now: float, before: Phase) -> None:
    """Armed: the mode watch starts from "armed, OFFBOARD" and the ground is where the vehicle
    stands (altitude 0)."""
    if before is Phase.ARMING:
        b.watch.believe(_FLYING_OFFBOARD)
        io = b.io
        ground = io.pose.p[2] if io.use_mocap and io.pose is not None else (
            io.telemetry.position.msg.z if io.telemetry.position is not None else None)
        if ground is not None:                         # still on the ground: altitude 0
            io.state_map.set_ground(ground)
            b.facts.ground_set = True
    _back_from(b, before)


def _on_mission(b, now: float, before: Phase) -> None:
    if before is Phase.TAKEOFF:
        b.engagement.handover.mission_t0 = now
    else:                                              # back after a HOLD or REENGAGE
        b.engagement.disengage(now, b.engagement.last_d_f)
    _back_from(b, before)


def _on_landing(b, now: float, before: Phase) -> None:
    b.engagement.seed_guide()
    _back_from(b, before)


def _back_from(b, before: Phase) -> None:
    """OFFBOARD confirmed again by REENGAGE: the mode watch starts from it."""
    if before is Phase.REENGAGE:
        b.watch.believe(_FLYING_OFFBOARD)


# -- phases before take-off ---------------------------------------------------------------------

def _connecting(b, now: float, st) -> Setpoint | None:
    if b.telemetry.heartbeat is not None:
        sp = b.next_phase(Event.CONNECTED, now, st)
        return None if sp is SAME else sp
    if b.wall_elapsed() > b.config.connect_timeout_s:      # (lockstep: no time)
        b.dispatch(Event.TIMEOUT, now,
                   f"no HEARTBEAT from system {b.config.autopilot[0]} component "
                   f"{b.config.autopilot[1]} on {b.config.connect} within "
                   f"{b.config.connect_timeout_s:.0f} s")
    return None


def _streaming(b, now: float, st) -> Setpoint:
    s, io = b.scratch, b.io
    if s.intervals_done < len(io.streams.required):
        msg_id, rate = io.streams.required[s.intervals_done]
        status = b.commander.run(_CMD_INTERVAL, (msg_id, 1e6 / rate), now)
        if status in _COMMAND_EVENTS:
            b.dispatch(_COMMAND_EVENTS[status], now, b.commander.last_error)
        s.intervals_done += status is Status.ACCEPTED
    elif (_optional_streams(b, now)                  # each gate works until it is done
          and (io.mocap is None or _mocap_ready(b, now))
          and (io.truth is None or io.mocap is not None or _truth_origin(b, now))
          and b.telemetry.prearm_ok
          and now - b.sup.t0 >= b.config.stream_before_offboard_s):
        b.dispatch(Event.READY, now)
    return idle()


def _optional_streams(b, now: float) -> bool:
    """The optional rates, then (on a narrow line) every other stream turned off, one command
    at a time; a refusal or no answer is logged and the next one goes. True when all are
    done."""
    s, io = b.scratch, b.io
    if s.quiet is None:
        s.quiet = [(i, -1.0) for i in io.streams.turn_off(b.telemetry.counts)]
        io.turned_off = [int(i) for i, _ in s.quiet]
    todo = list(io.streams.optional) + s.quiet
    if s.optional_done >= len(todo):
        return True
    msg_id, rate = todo[s.optional_done]
    status = b.commander.run(_CMD_INTERVAL, (msg_id, 1e6 / rate if rate > 0 else -1), now)
    if status is Status.PENDING:
        return False
    if status is not Status.ACCEPTED:
        log.info("stream %d: %s (going on without it)", msg_id, b.commander.last_error)
    b.commander.cancel()
    s.optional_done += 1
    return False


def _mocap_ready(b, now: float) -> bool:
    """STREAMING with a mocap source: poses flow (else, after ``mocap_wait_s``, the flight
    fails with what is missing) and the autopilot was given the mocap frame's global origin
    (SET_GPS_GLOBAL_ORIGIN, three times a second apart: EKF2 needs an origin to give PX4 a
    global position without GPS)."""
    s, io = b.scratch, b.io
    if io.pose is None or io.mocap.origin is None:
        if now - b.sup.t0 > b.config.mocap_wait_s:
            b.dispatch(Event.REFUSED, now, _mocap_missing(b))
        return False
    if s.origin_sent < 3 and now - s.origin_t >= 1.0:
        io.send_origin(io.mocap.origin)
        s.origin_sent, s.origin_t = s.origin_sent + 1, now
    return s.origin_sent >= 1


def _truth_origin(b, now: float) -> bool:
    """STREAMING with a ground truth and no mocap: the EKF's origin asked for (once a second)
    until it came, so the truth is expressed about it; after ``mocap_wait_s`` the flight goes
    on about the truth's first sample (stated in the log)."""
    s = b.scratch
    if b.telemetry.counts.get("GPS_GLOBAL_ORIGIN"):
        return True
    if now - b.sup.t0 > b.config.mocap_wait_s:
        if s.origin_sent >= 0:
            log.warning("no GPS_GLOBAL_ORIGIN from the autopilot: the ground truth is "
                        "reported about its own first sample")
            s.origin_sent = -1
        return True
    if now - s.origin_t >= 1.0:
        b.io.request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        s.origin_t = now
    return False


def _mocap_missing(b) -> str:
    """Why no pose came within ``mocap_wait_s``."""
    io, wait = b.io, b.config.mocap_wait_s
    if io.mocap.error:
        return f"motion capture: {io.mocap.error}"
    if io.truth is not None and io.truth.count == 0:
        return (f"no ground truth (HIL_STATE_QUATERNION) from the autopilot within "
                f"{wait:g} s: --mocap sih needs PX4 SITL with SIH")
    if io.pose is None:
        return f"no pose from {io.mocap.spec.describe()} within {wait:g} s"
    return ("no origin for the mocap frame: give --mocap ...,origin=LAT/LON/ALT (PX4 "
            "needs a global position to arm without GPS)")


def _offboard(b, now: float, st) -> Setpoint:
    event = _confirm(b, now, _CMD_MODE, _OFFBOARD, lambda: b.telemetry.offboard)
    if event is not None:
        b.dispatch(event, now, b.commander.last_error or "")
    return idle()


def _arming(b, now: float, st) -> Setpoint:
    # TAKEOFF's first setpoint waits for the next step: its entry sets the ground, and
    # this step's state was built before that (PX4 SIH's origin is 0.5 m below ground).
    event = _confirm(b, now, _CMD_ARM, (1.0,), lambda: b.telemetry.armed)
    if event is not None:
        b.dispatch(event, now, b.commander.last_error or "")
    return idle()


# -- flight -------------------------------------------------------------------------------------

def _state_lost(b, now: float, st) -> Setpoint:
    return b.next_phase(b.sup.state_loss(now), now, st, b.io.state_problem)


def _hold_here(b, st: VehicleState | None) -> Setpoint | None:
    """Closed-loop position hold where the phase found the vehicle (its hover point); None
    without a state (nothing is streamed that an OFFBOARD vehicle would fly open-loop)."""
    if st is None:
        return None
    if b.scratch.hold_at is None:
        b.scratch.hold_at = (st.p_ned[1], st.altitude)
        b.engagement.seed_guide()
    return b.engagement.hold_setpoint(b.scratch.hold_at, st)


def _hold_or_level(b, st: VehicleState | None) -> Setpoint:
    """The hold where the phase found the vehicle, or level without a state (a phase the
    autopilot is taking over from: it flies either)."""
    return b.engagement.level() if st is None else _hold_here(b, st)


def _takeoff(b, now: float, st: VehicleState | None) -> Setpoint:
    if st is None:
        return _state_lost(b, now, st)
    e, first = b.engagement, b.mission.holds[0]
    step = e.try_engage(st, first.reference(b.hover_altitude), b.facts)
    if step is not None:
        b.facts.hold = 0
        return b.next_phase(Event.ENGAGED, now, st, setpoint=e.apc_setpoint(step, st, b.facts))
    s = b.scratch
    if s.takeoff0 is None:
        s.takeoff0 = (now, st.p_ned[1], st.altitude)
    t0, y0, alt0 = s.takeoff0
    dt = now - t0
    y_ref = y0 + float(np.clip(first.p_y - y0, -0.5 * dt, 0.5 * dt))
    alt_ref = min(first.altitude, alt0 + b.config.climb_rate * dt)
    return e.hold_setpoint((y_ref, alt_ref), st)


def _mission(b, now: float, st: VehicleState | None) -> Setpoint:
    if st is None:
        return _state_lost(b, now, st)
    e, cfg = b.engagement, b.config
    h = e.handover
    i = b.mission.hold_at(now - h.mission_t0)
    if i is None:
        return b.next_phase(Event.MISSION_END, now, st)
    hold = b.mission.holds[i]
    r = hold.reference(b.hover_altitude)
    b.facts.hold = i
    if not h.engaged:
        step = e.try_engage(st, r, b.facts)
        if step is None:
            if now - h.since > cfg.takeoff_timeout_s:
                return b.next_phase(Event.NOT_ENGAGED, now, st)
            return e.hold_setpoint((hold.p_y, hold.altitude), st)
    else:
        step = e.step(st, r, b.facts)
    if step.fallback_count > cfg.max_fallback_steps:
        return b.next_phase(Event.FALLBACK_LIMIT, now, st,
                            f"{step.fallback_count - 1} consecutive fallback steps")
    # A roll off the model while the newest mode report already says "not OFFBOARD" is
    # the pilot's (a takeover being confirmed), not the model's.
    off_model = abs(st.model_gap) > cfg.max_model_gap
    gap = e.count_model_gap(off_model and b.telemetry.newest_mode_offboard() is not False)
    if gap >= cfg.model_gap_steps:
        return b.next_phase(Event.MODEL_MISMATCH, now, st,
                            f"the roll left the design's attitude model by more than "
                            f"{cfg.max_model_gap:g} rad for {gap} steps")
    return e.apc_setpoint(step, st, b.facts)


def _hold(b, now: float, st: VehicleState | None) -> Setpoint:
    if st is not None:
        sp = b.next_phase(Event.STATE_BACK, now, st, f"resume {b.sup.resume.name}")
        if sp is not SAME:
            return sp
    return b.engagement.level()


# -- landing ------------------------------------------------------------------------------------

def _landing(b, now: float, st: VehicleState | None) -> Setpoint:
    land, e = b.scratch.land, b.engagement
    if land is not None and land["t_touch"] is not None:
        return _ramp_down(b, now, land, st)              # on the ground: no state needed
    if st is None:
        return _state_lost(b, now, st)
    if land is None:
        land = b.scratch.land = {"t0": now, "y": st.p_ned[1], "alt0": st.altitude,
                                 "t_touch": None, "low_since": None}
    if st.altitude > 0.05 and not b.telemetry.on_ground and not _held_up(now, land):
        alt_ref = max(-0.5, land["alt0"] - b.config.descent_rate * (now - land["t0"]))
        sp = e.hold_setpoint((land["y"], alt_ref), st)
        if e.curve.ratio(sp.throttle) >= GROUND_THRUST_RATIO:
            land["low_since"] = None
        elif land["low_since"] is None:
            land["low_since"] = now
        return sp
    land["t_touch"], land["ratio"] = now, min(e.steady_ratio, 1.0)
    return _ramp_down(b, now, land, st)


def _held_up(now: float, land: dict) -> bool:
    """Touchdown told by the thrust: below GROUND_THRUST_RATIO for GROUND_THRUST_S, which no
    airborne vehicle keeps up (it would sink ever faster), so the ground holds it. The other
    two signs can both fail: PX4's altitude can drift by a few tenths of a metre over a
    flight, and after a touchdown at an estimated 0.13 m on PX4 SIH EKF2's altitude wandered
    up to 1.2 m while the vehicle stood on the ground with 0.45 m g of thrust, so its land
    detector never said ON_GROUND either (the landing timed out after 60 s)."""
    return land["low_since"] is not None and now - land["low_since"] >= GROUND_THRUST_S


def _ramp_down(b, now: float, land: dict, st) -> Setpoint:
    """After touchdown: level, thrust ramped to zero (PX4's land detector), then disarm."""
    frac = 1.0 - (now - land["t_touch"]) / b.config.landing_ramp_s
    if frac <= 0.0:
        sp = b.next_phase(Event.TOUCHED_DOWN, now, st)
        return idle() if sp is SAME else sp
    return Setpoint(0.0, 0.0, 0.0, b.engagement.curve.throttle(land["ratio"] * frac))


def _disarming(b, now: float, st) -> Setpoint:
    tel = b.telemetry
    if tel.heartbeat_after(b.scratch.entered_n) is not None and not tel.armed:
        event = Event.CONFIRMED                        # (also when PX4 disarmed itself)
    else:
        event = _confirm(b, now, _CMD_ARM, (0.0,), lambda: not tel.armed)
    if event is not None:
        b.dispatch(event, now)
        if event is Event.REFUSED:
            b.commander.cancel()                       # "not landed yet": ask again
    return idle()


# -- failsafe phases ----------------------------------------------------------------------------

def _autopilot_land(b, now: float, st) -> Setpoint:
    """AUTO.LAND asked for until confirmed; meanwhile a closed-loop hold with a state, level
    without one (the autopilot takes over from either)."""
    s = b.scratch
    if not s.mode_asked:
        event = _confirm(b, now, _CMD_MODE, _AUTO_LAND,
                         lambda: b.telemetry.main_mode == Mode.AUTO_LAND.main_mode)
        if event is not None:
            b.dispatch(event, now, b.commander.last_error or "")
            s.mode_asked = event is Event.CONFIRMED
            if event is Event.REFUSED:
                b.commander.cancel()
    return _hold_or_level(b, st)


def _reengage(b, now: float, st: VehicleState | None) -> Setpoint:
    event = _confirm(b, now, _CMD_MODE, _OFFBOARD, lambda: b.telemetry.offboard)
    if event is not None:
        sp = b.next_phase(event, now, st, b.commander.last_error or "")
        if sp is not SAME:
            return sp
    return _hold_or_level(b, st)                      # the switch-over setpoint


def _yielded(b, now: float, st) -> Setpoint | None:
    return _hold_here(b, st)


HANDLERS = {
    Phase.CONNECTING: _connecting, Phase.STREAMING: _streaming, Phase.OFFBOARD: _offboard,
    Phase.ARMING: _arming, Phase.TAKEOFF: _takeoff, Phase.MISSION: _mission,
    Phase.LANDING: _landing, Phase.DISARMING: _disarming, Phase.HOLD: _hold,
    Phase.AUTOPILOT_LAND: _autopilot_land, Phase.REENGAGE: _reengage, Phase.YIELDED: _yielded,
    Phase.DONE: lambda b, now, st: idle(), Phase.FAILED: lambda b, now, st: None,
}
"""The setpoint of each phase (and the events it raises itself)."""

ON_ENTRY = {Phase.TAKEOFF: _on_takeoff, Phase.MISSION: _on_mission, Phase.LANDING: _on_landing}
"""What entering a phase does, given the phase it was entered from."""

