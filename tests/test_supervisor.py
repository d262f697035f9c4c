"""The bridge's supervisor: the table's safety properties, and every (phase, event) pair driven
through a real Bridge (its dispatch, entry actions and the new phase's setpoint).

No vehicle is needed: the bridge's port is bound on loopback and sends to nobody (``unsent``);
its telemetry is fed with messages packed here.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from apc_codegen.errors import BRIDGE_RESULTS, EXIT_CODES, result_exit_code
from firmware_bridge.bridge import Bridge, BridgeConfig
from firmware_bridge.step_record import StepFacts
from firmware_bridge.supervisor import (
    ARMED_PHASES,
    RESUME,
    STATE_LOSS_LIMIT,
    STATE_LOSS_WINDOW_S,
    TABLE,
    TERMINAL,
    Event,
    Phase,
    Supervisor,
    phase_timeouts,
    table_markdown,
)
from firmware_bridge.telemetry import VehicleReport

ACTIVE = [p for p in Phase if p not in TERMINAL]
LANDINGS = {Phase.LANDING, Phase.DISARMING, Phase.AUTOPILOT_LAND}


def test_the_table_covers_every_phase_and_event():
    assert set(TABLE) == set(itertools.product(Phase, Event))
    for (phase, event), row in TABLE.items():
        if row.result is not None:
            assert row.result in BRIDGE_RESULTS, (phase, event, row)
        if phase in TERMINAL:
            assert row.next is None, (phase, event)


def test_every_phase_has_a_time_limit_and_the_limits_end_every_flight():
    """Following TIMEOUT from any phase reaches DONE or FAILED in a few steps: no wait is
    unbounded, and the sum of the limits bounds the time to the end."""
    limits = phase_timeouts(BridgeConfig(), mission_s=60.0)
    for start in ACTIVE:
        assert np.isfinite(limits[start]) and limits[start] > 0, start
        phase, total = start, 0.0
        for _ in range(6):
            if phase in TERMINAL:
                break
            total += limits[phase]
            nxt = TABLE[phase, Event.TIMEOUT].next
            assert nxt not in (None, RESUME), (start, phase)
            phase = nxt
        assert phase in TERMINAL, start
        assert total < 400.0, (start, total)


def test_signals_land_first_and_abort_second():
    for phase in ACTIVE:
        stop, abort = TABLE[phase, Event.STOP], TABLE[phase, Event.ABORT]
        assert abort.next is Phase.FAILED and abort.result == "aborted", phase
        if phase in ARMED_PHASES:          # armed in the air: never leave without landing
            assert stop.next in LANDINGS or (stop.next is None and phase in LANDINGS), phase
        elif phase is Phase.ARMING:
            assert stop.next is Phase.DISARMING
        else:
            assert stop.next is Phase.DONE and stop.result == "stopped", phase


def test_a_lost_vehicle_ends_every_phase_with_exit_7():
    """One cause, one code: nothing from the vehicle (VEHICLE_LOST, or CONNECTING's time limit
    with no HEARTBEAT at all) ends every phase with exit 7, the code the table gives it."""
    for phase in ACTIVE:
        event = Event.TIMEOUT if phase is Phase.CONNECTING else Event.VEHICLE_LOST
        row = TABLE[phase, event]
        assert row.next is Phase.FAILED, phase
        assert result_exit_code(row.result) == 7, (phase, row.result)
    assert "vehicle lost in any phase" in EXIT_CODES[7] and "no vehicle" in EXIT_CODES[7]


def test_a_takeover_is_never_answered_by_open_loop_flight():
    """Leaving OFFBOARD yields; OFFBOARD again while yielded lands under closed-loop
    control; a disarm is believed only on the ground (a contradiction lands)."""
    for phase in (Phase.TAKEOFF, Phase.MISSION, Phase.LANDING, Phase.HOLD):
        assert TABLE[phase, Event.TAKEOVER].next is Phase.YIELDED
        assert TABLE[phase, Event.CONTRADICTION].next in (Phase.LANDING, None)
    assert TABLE[Phase.YIELDED, Event.OFFBOARD_AGAIN].next is Phase.LANDING


def test_the_documented_table_is_the_table(tmp_path):
    from pathlib import Path
    doc = Path(__file__).resolve().parents[1] / "docs" / "supervisor.md"
    assert doc.read_text() == table_markdown(), "regenerate: python -m firmware_bridge.supervisor"


# -- every pair through a real bridge ------------------------------------------------------------

class _Sink:
    def write(self, buf: bytes) -> None:
        pass


@pytest.fixture(scope="module")
def bridge(drone_design, tmp_path_factory):
    folder = tmp_path_factory.mktemp("supervisor") / "drone"
    drone_design.save(folder)
    b = Bridge(BridgeConfig(connect="udpin:127.0.0.1:0", controller_folder=str(folder),
                            controller="python", mission="hover"))
    yield b
    b.port.close()


def _feed(b: Bridge, now: float, altitude: float, armed: bool = True) -> None:
    """One HEARTBEAT (armed, OFFBOARD), SYS_STATUS, LOCAL_POSITION_NED and ATTITUDE."""
    mav = mavlink.MAVLink(_Sink(), srcSystem=1, srcComponent=1)
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    ms = int(now * 1000)
    msgs = [mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                              mavlink.MAV_AUTOPILOT_PX4, base, 6 << 16,
                                              mavlink.MAV_STATE_ACTIVE, 3),
            mav.local_position_ned_encode(ms, 0.0, 0.0, -altitude, 0.0, 0.0, 0.0),
            mav.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)]
    for m in msgs:
        b.telemetry.update(m, now)
        if m.get_type() == "LOCAL_POSITION_NED":
            b.state_map.observe(m, b.telemetry.attitude.msg if b.telemetry.attitude else None)


def _start(b: Bridge, phase: Phase, now: float) -> None:
    b.sup.start_in(phase, now)
    b.scratch = type(b.scratch)(entered_n=b.telemetry.received)
    b.engagement.handover = type(b.engagement.handover)(engaged=False, mission_t0=now)
    b.watch.believe(VehicleReport(armed=True, offboard=True))
    b.commander.cancel()


@pytest.mark.parametrize("phase", list(Phase), ids=lambda p: p.name)
def test_every_event_in_every_phase_is_handled(bridge, phase):
    """Dispatch each event in ``phase``: the phase entered is the table's, the result is the
    table's, and the next setpoint (with and without a state) is finite, in U, and never an
    open-loop setpoint in YIELDED."""
    b = bridge
    roll_max = float(np.max(b.art.U.support(np.array([[1.0, 0.0], [-1.0, 0.0]]))))
    for i, event in enumerate(Event):
        now = 100.0 + 10.0 * i
        _feed(b, now, altitude=b.hover_altitude)
        _start(b, phase, now)
        row = TABLE[phase, event]
        b.dispatch(event, now + 0.01, "test")
        expected = phase if row.next is None else Phase.MISSION if row.next == RESUME \
            else row.next
        assert b.phase is expected, (phase, event)
        if row.result is not None:
            assert b.result == row.result, (phase, event)
        if b.phase in TERMINAL:
            continue
        for with_state in (True, False):
            b.facts = StepFacts(0, now + 0.02, 0.0, 0.0)
            st = b.io.state(now + 0.02, b.facts) if with_state else None
            assert (st is not None) == with_state
            before = b.phase
            sp = b.handle(now + 0.02, st)
            if before is Phase.YIELDED and not with_state:
                assert sp is None, (phase, event)
            if sp is None:
                continue
            values = np.array([sp.roll, sp.pitch, sp.yaw, sp.throttle])
            assert np.all(np.isfinite(values)), (phase, event, sp)
            limit = roll_max if b.facts.apc else b.guide.max_tilt    # APC's U, or the hold's
            assert abs(sp.roll) <= limit + 1e-9, (phase, event, sp)
            assert 0.0 <= sp.throttle <= 1.0, (phase, event, sp)
            _start(b, expected, now)                       # again from the entered phase


@pytest.mark.parametrize("phase", ACTIVE, ids=lambda p: p.name)
def test_a_lost_vehicle_exits_7_from_every_phase_of_a_real_bridge(bridge, phase):
    """The bridge itself, put in each phase and told the vehicle is lost (or, in CONNECTING,
    that its time limit passed without a HEARTBEAT): FAILED, and the result's exit code is 7."""
    b = bridge
    _feed(b, 50.0, altitude=b.hover_altitude)
    _start(b, phase, 50.0)
    b.dispatch(Event.TIMEOUT if phase is Phase.CONNECTING else Event.VEHICLE_LOST, 50.01)
    assert b.phase is Phase.FAILED, phase
    assert result_exit_code(b.result) == 7, (phase, b.result)


def test_an_unanswered_command_is_never_a_refusal_and_two_endpoints_arm_nothing():
    """NO_ACK before arming gives up with exit 7 (not the 6 of a refusal), and its action
    never says "refused"; TWO_ENDPOINTS ends every phase before arming without arming, and is
    only noted once armed."""
    for phase in ACTIVE:
        row = TABLE[phase, Event.NO_ACK]
        assert "refused" not in row.note, phase
        if phase in (Phase.STREAMING, Phase.OFFBOARD, Phase.ARMING):
            assert result_exit_code(row.result) == 7, phase
        two = TABLE[phase, Event.TWO_ENDPOINTS]
        if phase in (Phase.CONNECTING, Phase.STREAMING, Phase.OFFBOARD):
            assert two.next is Phase.FAILED and result_exit_code(two.result) == 6, phase
        elif phase is Phase.ARMING:
            assert two.next is Phase.DISARMING, phase
        else:
            assert two.next is None and two.failsafe, phase


def test_repeated_state_losses_escalate_to_a_landing():
    """Up to STATE_LOSS_LIMIT losses within the window are each a STATE_LOST (HOLD, then
    resume); the next one is STATE_UNRELIABLE, which hands the landing to the autopilot from
    every phase the bridge flies; losses spread wider than the window never escalate."""
    sup = Supervisor({})
    events = [sup.state_loss(1.0 + 2.0 * i) for i in range(STATE_LOSS_LIMIT + 1)]
    assert events == [Event.STATE_LOST] * STATE_LOSS_LIMIT + [Event.STATE_UNRELIABLE]
    sparse = Supervisor({})
    step = STATE_LOSS_WINDOW_S / STATE_LOSS_LIMIT + 0.01
    assert {sparse.state_loss(i * step) for i in range(20)} == {Event.STATE_LOST}
    for phase in (Phase.TAKEOFF, Phase.MISSION, Phase.LANDING):
        row = TABLE[phase, Event.STATE_UNRELIABLE]
        assert row.next is Phase.AUTOPILOT_LAND and result_exit_code(row.result) == 5
