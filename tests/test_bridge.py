"""The bridge against the mocked vehicle over loopback UDP (lockstep), and the paper's flights.

Every socket is bound to 127.0.0.1 on a free port; every flight has a wall-clock guard. Faults
are injected from ``on_step`` hooks in the bridge's thread: MAVLink commands to the mock from a
separate client (stream rates, mode changes), spoofed or random datagrams at the bridge's port,
or a patched sender of the mock (non-finite state).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from apc_codegen.errors import result_exit_code
from firmware_bridge import bridge_cli
from firmware_bridge import replay as replay_cli
from firmware_bridge.bridge import Bridge, BridgeConfig, Phase
from firmware_bridge.controllers import make_controller
from firmware_bridge.conventions import parse_signing_key, quaternion_from_euler
from firmware_bridge.gcs import ARRAY_FIELDS, VALUE_NAMES
from firmware_bridge.guidance import RATES_IGNORED
from firmware_bridge.link import Endpoint
from firmware_bridge.link_bench import tlog_bad_records
from firmware_bridge.missions import BUILTIN_MISSIONS, MissionError, load_mission
from firmware_bridge.mock import vehicle as mock_cli
from firmware_bridge.mock.demo import run_demo
from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
from firmware_bridge.replay import open_loop, read_tlog, read_ulog, replay
from firmware_bridge.state import StateConfig, StateMap
from tests.ground_station import Station
from tests.ulog_writer import write_ulog

LOOPBACK = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[1]
CMD_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
CURRENT_MODE = 436.0                   # the development dialect's CURRENT_MODE id
LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
TOL = 0.05                                       # |y - r| at the end of a hold [m]
WEAK_HOVER = 0.51                                # a mock 4 % weaker than the thrust model


@pytest.fixture(scope="module")
def generated(drone_daqp):
    """The drone's C controller (DAQP), built once per session (conftest)."""
    return drone_daqp


# -- harness ------------------------------------------------------------------------------------

class Injector:
    """A third MAVLink endpoint on loopback: commands to the mock, forged packets anywhere."""

    def __init__(self, system: int = 250, component: int = 190, key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.peer = None
        self.mav = mavlink.MAVLink(self, srcSystem=system, srcComponent=component)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.peer)

    def to(self, address) -> "Injector":
        self.peer = tuple(address)
        return self

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)

    def position(self, y: float) -> None:
        self.mav.local_position_ned_send(0, 0.0, y, -1.0, 0.0, 0.0, 0.0)

    def close(self) -> None:
        self.sock.close()


@dataclass
class Ctx:
    """What a fault-injecting action sees: the bridge, the mock and a client aimed at it."""

    bridge: Bridge
    vehicle: MockVehicle
    mock: Injector
    kill: threading.Event          # set: the mock stops serving (a vehicle lost)


@dataclass
class Flight:
    summary: dict
    bridge: Bridge
    vehicle: MockVehicle
    traj: dict
    steps: dict
    log: Path

    def phases(self) -> list[str]:
        """Distinct phases in the order they were entered."""
        codes = self.steps["phase"].astype(int)
        keep = np.r_[True, codes[1:] != codes[:-1]]
        return [Phase(c).name for c in codes[keep]]

    def events(self) -> list[str]:
        return [f["kind"] for f in self.summary["failsafes"]]

    def rows(self, phase: Phase) -> np.ndarray:
        return np.flatnonzero(self.steps["phase"] == int(phase))


def in_mission(actions: dict, ctx: Ctx):
    """on_step hook: run ``actions[n](ctx)`` at the n-th step after the hand-over to APC."""
    seen = {"n": None}

    def hook(b: Bridge) -> None:
        if seen["n"] is None and b.phase is Phase.MISSION:
            seen["n"] = 0
        if seen["n"] is None:
            return
        if seen["n"] in actions:
            actions[seen["n"]](ctx)
        seen["n"] += 1
    return hook


def fly(generated, tmp_path, mission="hover", scale=0.2, wind="none", bungee=False,
        controller="c", actions=None, mock=None, name="flight", hook=None, **config) -> Flight:
    """One flight of the bridge against the lockstep mock, in this process (``hook(ctx)``
    makes the bridge's ``on_step`` instead of ``actions``)."""
    log = tmp_path / f"{name}.tlog"
    cfg = BridgeConfig(connect=f"udpin:{LOOPBACK}:0", controller_folder=str(generated),
                       mission=mission,
                       duration_scale=scale, controller=controller, lockstep=True, log=str(log),
                       max_wall_s=150.0, **config)
    bridge = Bridge(cfg)
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=bridge.address, lockstep=True,
                                     wind=wind, bungee=bungee, record_period_s=0.02,
                                     **(mock or {})))
    stop = threading.Event()
    ctx = Ctx(bridge, vehicle, Injector().to(vehicle.address), stop)
    bridge.on_step = hook(ctx) if hook else in_mission(actions, ctx) if actions else None
    thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        summary = bridge.run()
    finally:
        stop.set()
        thread.join(timeout=5)
        vehicle.close()
        ctx.mock.close()
    return Flight(summary, bridge, vehicle, vehicle.trajectory(), bridge.steps.arrays(), log)


def landed_and_disarmed(f: Flight) -> bool:
    snap = f.vehicle.snapshot()
    return (not snap["armed"]) and snap["landed"] and snap["p"][2] == 0.0


# -- the paper's flights (cached: the sequence and replay tests reuse the middle-wind one) ------

_FLIGHTS: dict = {}


def paper_flight(generated, tmp_path_factory, key: tuple,
                 hover_throttle: float = MockConfig.hover_throttle) -> Flight:
    """A mission at half the paper's durations (cached per key and mock hover throttle)."""
    if (key, hover_throttle) not in _FLIGHTS:
        mission, wind, controller = key
        tmp = tmp_path_factory.mktemp("paper")
        _FLIGHTS[key, hover_throttle] = fly(
            generated, tmp, mission=mission, scale=0.5, wind=wind,
            bungee=mission == "bungee-test", controller=controller,
            mock={"hover_throttle": hover_throttle}, name=f"{mission}-{wind}-{controller}")
        s = _FLIGHTS[key, hover_throttle].summary
        holds = [(h["reference"], round(100 * h["error_m"], 2), round(h["throttle"], 4),
                  h["position"]) for h in s["tracking_error_end_of_each_hold"]]
        print(f"\n{key} hover throttle {hover_throttle}: holds (ref, cm, throttle, position) "
              f"{holds}, fallback steps {s['fallback_steps']}, U_s {s['u_s_thrust_max']}")
    return _FLIGHTS[key, hover_throttle]


@pytest.fixture(scope="module")
def middle(generated, tmp_path_factory) -> Flight:
    return paper_flight(generated, tmp_path_factory, ("wind-test", "middle", "c"))


# -- the sequence -------------------------------------------------------------------------------

def test_full_sequence_arms_enters_offboard_flies_and_lands(middle):
    f = middle
    assert f.summary["result"] == "completed" and f.events() == []
    assert f.phases() == ["CONNECTING", "STREAMING", "OFFBOARD", "ARMING", "TAKEOFF", "MISSION",
                          "LANDING", "DISARMING"]
    commands = [(c["command"], c["result"]) for c in f.summary["commands"]]
    accepted = [c for c, r in commands if r == "MAV_RESULT_ACCEPTED"]
    assert accepted == ["MAV_CMD_SET_MESSAGE_INTERVAL"] * 3 + [
        "MAV_CMD_DO_SET_MODE", "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_COMPONENT_ARM_DISARM"]
    assert all(r in ("MAV_RESULT_ACCEPTED", "MAV_RESULT_TEMPORARILY_REJECTED")
               for _, r in commands)
    intervals = [c["param1"] for c in f.summary["commands"]
                 if c["command"] == "MAV_CMD_SET_MESSAGE_INTERVAL"]
    assert intervals[-1] == CURRENT_MODE                       # the optional stream, asked last
    t = f.steps["t"]
    assert t[f.rows(Phase.OFFBOARD)[0]] - t[f.rows(Phase.STREAMING)[0]] >= 1.0
    modes = set(f.traj["mode"][f.traj["armed"]])
    assert modes == {"OFFBOARD"}                              # no failsafe of the autopilot
    assert landed_and_disarmed(f)
    s = f.summary
    for key in ("mission", "steps", "period_ms", "overruns", "modules_us", "fallback_steps",
                "failsafes", "tracking_error_end_of_each_hold", "max_constraint_violation",
                "saturated_steps", "max_input_excess", "disturbance_outside_d1"):
        assert key in s
    assert set(s["modules_us"]) == {"observer", "reference", "controller", "step"}
    assert s["max_constraint_violation"] == 0.0
    assert s["saturated_steps"] == 0 and s["max_input_excess"] == 0.0   # never left U


def test_apc_takes_over_only_after_the_ground_is_set(middle):
    """The hand-over waits for TAKEOFF's own step: the state of the step that confirmed the
    arming was built before the ground was set (on PX4 SIH the origin is 0.5 m below it)."""
    a = middle.steps
    armed_at = np.flatnonzero(a["ground_set"] == 1)
    first_apc = np.flatnonzero(a["apc"] == 1)[0]
    assert armed_at.size == 1 and first_apc > armed_at[0]
    assert not np.any((a["apc"] == 1) & (a["phase"] == int(Phase.ARMING)))


def test_one_setpoint_per_step_with_body_rates_ignored(middle):
    conn = mavutil.mavlink_connection(str(middle.log))
    sent = []
    while (msg := conn.recv_match(blocking=False)) is not None:
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            sent.append(msg)
    conn.close()
    assert len(sent) == int(np.nansum(middle.steps["sent"])) > 1000
    assert {m.type_mask for m in sent} == {RATES_IGNORED}
    assert {(m.target_system, m.target_component) for m in sent} == {(1, 1)}
    assert all(0.0 <= m.thrust <= 1.0 for m in sent)
    streaming = middle.steps["phase"] >= int(Phase.STREAMING)
    assert np.all(middle.steps["sent"][streaming] == 1)      # the stream never pauses


def test_replay_reproduces_the_recorded_setpoints(middle, generated):
    report = replay(middle.log, generated)
    reg = report["regression"]
    assert reg["reproduced"], reg
    assert reg["compared_steps"] == int(np.nansum(middle.steps["apc"]))
    # The predicted attitude states and the state filter's thrust are re-run on the setpoints
    # as the tlog holds them (float32), not on the bridge's float64 commands.
    assert reg["max_throttle_error"] < 1e-6 and reg["max_roll_error"] < 1e-6
    assert reg["max_state_error"] < 1e-6
    ol = report["open_loop"]
    assert ol["steps"] > 1000 and ol["no_solution_steps"] == 0
    assert ol["modules_us"]["step"]["p50"] > 0


def test_a_ulog_of_the_flight_replays_like_its_tlog(middle, generated, tmp_path):
    """The same flight as a PX4 ULog (vehicle_local_position, vehicle_attitude at their
    recorded times, as PX4 logs them) gives the same open-loop inputs as the tlog."""
    flight = read_tlog(middle.log)
    pos_fields = [("uint64_t", "timestamp")] + [("float", k) for k in
                                                ("x", "y", "z", "vx", "vy", "vz")]
    pos_rows = [(m.time_boot_ms * 1000, m.x, m.y, m.z, m.vx, m.vy, m.vz)
                for m in flight.positions]
    att_rows = [(m.time_boot_ms * 1000, *quaternion_from_euler(m.roll, m.pitch, m.yaw))
                for m in flight.attitudes]
    ulg = write_ulog(tmp_path / "flight.ulg", {
        "vehicle_local_position": (pos_fields, pos_rows),
        "vehicle_attitude": ([("uint64_t", "timestamp"), ("float[4]", "q")], att_rows)})
    from_ulog = read_ulog(ulg)
    assert from_ulog.counts == {"vehicle_local_position": len(pos_rows),
                                "vehicle_attitude": len(att_rows)}
    reference = np.array([-1.0, 0.4])        # (p_y, -(altitude - hover)): altitude 1.2 m

    def inputs(f):
        ctrl = make_controller("c", generated)
        smap = StateMap(StateConfig.from_artifact(ctrl.art))
        try:
            return open_loop(f, ctrl, smap, lambda t: reference, keep_inputs=True)
        finally:
            ctrl.close()

    a, b = inputs(flight), inputs(from_ulog)
    assert a["steps"] > 1000 and a["steps"] == b["steps"]
    np.testing.assert_allclose(b["u"], a["u"], atol=1e-5)
    report = replay(ulg, generated, reference=(-1.0, 1.2))     # the same reference
    assert report["regression"] is None and report["open_loop"]["steps"] == a["steps"]
    (tmp_path / "bad.ulg").write_bytes(b"not a log")
    with pytest.raises(ValueError, match="not a readable ULog"):
        read_ulog(tmp_path / "bad.ulg")


def test_cli_glue_parses_the_manual_commands(middle, generated, capsys):
    parser = argparse.ArgumentParser(prog="apc")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in (bridge_cli, replay_cli, mock_cli):
        module.add_parsers(sub)
    args = parser.parse_args(["bridge", "--connect", "udpin:127.0.0.1:14540",
                              "--controller-folder", "generated/drone", "--mission", "wind-test",
                              "--log", "build/flight.tlog"])
    assert args.func is bridge_cli.cmd_bridge and args.mission == "wind-test"
    assert args.controller_folder == "generated/drone" and capsys.readouterr().err == ""
    # The flag's old name still works for a release, with one line on stderr that says so.
    old = parser.parse_args(["replay", "f.tlog", "--design", "generated/paper"])
    assert old.controller_folder == "generated/paper"
    warned = capsys.readouterr().err
    assert warned.count("\n") == 1 and "--design is now --controller-folder" in warned
    args = parser.parse_args(["mock-vehicle", "--wind", "middle"])
    assert args.func is mock_cli.cmd_mock_vehicle and args.wind == "middle"
    args = parser.parse_args(["replay", str(middle.log), "--controller-folder", str(generated),
                              "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["regression"]["reproduced"]


def test_demo_flies_and_draws_the_figures(generated, tmp_path):
    """``make demo``'s flight, shortened and in lockstep: the mock runs as a subprocess."""
    out = tmp_path / "demo"
    summary, figures = run_demo(str(generated), str(out), "middle", 0.1, lockstep=True)
    assert summary["result"] == "completed"
    assert [p.name for p in figures] == ["flight_phase.png", "flight_signals.png",
                                         "flight_timing.png"]
    assert all(p.stat().st_size > 10_000 for p in figures)
    for name in ("flight.tlog", "flight.steps.npz", "flight.summary.json", "truth.npz"):
        assert (out / name).exists(), name


def test_bad_configuration_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="--allow-remote"):
        Endpoint.parse("udpin:10.0.0.2:14540")
    # Parsing only: no socket is opened on a non-loopback address.
    assert Endpoint.parse("udpout:10.0.0.2:14580", allow_remote=True).host == "10.0.0.2"
    with pytest.raises(ValueError, match="not an IP address"):
        Endpoint.parse("udpin:vehicle.local:14540", allow_remote=True)
    with pytest.raises(ValueError, match="udpin"):
        Endpoint.parse("tcp:127.0.0.1:5760")
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        BridgeConfig(state_loss_land_s=1.5)
    with pytest.raises(MissionError, match="no such file"):
        load_mission("no-such-mission")
    bad = tmp_path / "m.toml"
    bad.write_text("[[holds]]\np_y = 0.0\naltitude = 1.0\n")
    with pytest.raises(MissionError, match="missing"):
        load_mission(str(bad))
    good = tmp_path / "box.toml"
    good.write_text('name = "box"\n[[holds]]\np_y = 0.5\naltitude = 1.2\nduration = 10\n')
    m = load_mission(str(good), duration_scale=0.5)
    assert m.name == "box" and m.holds[0].duration == 5.0
    assert BUILTIN_MISSIONS["wind-test"].duration == 120.0


# -- a ground station beside the bridge -----------------------------------------------------------

def test_a_ground_station_sees_the_vehicle_and_apc_and_is_heard_by_the_vehicle(generated,
                                                                             tmp_path):
    """``--gcs``: the vehicle's packets reach the station as they came, APC's values at 10 Hz
    (one per three steps), the station's command reaches the vehicle and its answer comes
    back; neither the bridge's setpoints nor the station's own packets are echoed to it."""
    station = Station()
    asked = {}

    def ask(c: Ctx):
        def hook(bridge):
            if bridge.phase is Phase.MISSION and not asked and station.heartbeats:
                station.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                                   mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                                                   0, 0, 0, 0, 0, 0)
                asked["k"] = bridge.k
        return hook

    try:
        f = fly(generated, tmp_path, hook=ask, gcs=f"udpout:{LOOPBACK}:{station.port}")
        time.sleep(0.3)                                   # the last datagrams in flight
    finally:
        station.close()
    assert f.summary["result"] == "completed" and asked
    gcs = f.summary["gcs"]
    assert gcs["from_gcs"] >= 1 and gcs["to_gcs"] > 100
    steps = f.summary["steps"]
    for name in VALUE_NAMES:
        n = len(station.times[f"NAMED_VALUE_FLOAT:{name}"])
        assert n >= 0.9 * steps / 3, (name, n, steps)
    assert len(station.times["DEBUG_FLOAT_ARRAY"]) >= 0.9 * steps / 3
    for kind in ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"):
        assert station.sources[kind] == {(1, 1)}, kind            # the vehicle's, as it came
    acks = [m for m in station.received if m.get_type() == "COMMAND_ACK"
            and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE]
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED]
    assert "SET_ATTITUDE_TARGET" not in station.times and "COMMAND_LONG" not in station.times
    # The values are the step records' (d̂ lateral as an acceleration).
    dhat = [m.value for m in station.received if m.get_type() == "NAMED_VALUE_FLOAT"
            and m.name == "apc_dhat_y"]
    recorded = f.steps["d_hat"][:, 2] / f.bridge.period
    recorded = recorded[np.isfinite(recorded)]
    assert np.isfinite(dhat).any() and max(abs(np.nanmax(dhat)), abs(np.nanmin(dhat))) \
        <= np.abs(recorded).max() + 1e-6


def test_the_values_for_the_ground_station_are_listed_in_the_docs():
    text = (ROOT / "docs" / "real-vehicle.md").read_text()
    for name in (*VALUE_NAMES, *ARRAY_FIELDS):
        assert f"`{name}`" in text, name


# -- failsafes ----------------------------------------------------------------------------------

def _position_stream(rate_hz: float):
    return lambda c: c.mock.command(CMD_INTERVAL, LPN, 1e6 / rate_hz if rate_hz > 0 else -1)


def test_stale_state_levels_then_resumes(generated, tmp_path):
    f = fly(generated, tmp_path, actions={60: _position_stream(0), 70: _position_stream(30)})
    assert f.summary["result"] == "completed"
    assert f.events() == ["state-lost", "state-back"]
    assert f.summary["failsafes"][0]["detail"].startswith("stale-state: position ")
    hold = f.rows(Phase.HOLD)
    assert 1 <= hold.size <= 8
    level = hold[:-1]                # the last HOLD step saw the state return and resumed
    assert np.all(f.steps["sp_roll"][level] == 0.0) and np.all(f.steps["sp_pitch"][level] == 0.0)
    detected = hold[0] - 1                                   # the step that switched to HOLD
    assert 3 / 30 < f.steps["state_age"][detected] <= 4.5 / 30   # > 3 periods, at once
    assert f.steps["sp_roll"][detected] == 0.0
    assert "MISSION" in f.phases()[f.phases().index("HOLD"):]
    assert landed_and_disarmed(f)


def test_stale_state_that_persists_makes_the_autopilot_land(generated, tmp_path):
    f = fly(generated, tmp_path, actions={60: _position_stream(0)})
    assert f.summary["result"] == "autopilot-landed"
    assert f.events() == ["state-lost", "timeout", "disarmed"]
    t_hold = f.steps["t"][f.rows(Phase.HOLD)[0]]
    t_land = f.steps["t"][f.rows(Phase.AUTOPILOT_LAND)[0]]
    assert 0.45 <= t_land - t_hold < 1.0                     # shorter than COM_OF_LOSS_T
    modes = set(f.traj["mode"][f.traj["armed"]])             # (HOLD at boot, unarmed)
    assert "AUTO_LAND" in modes and "AUTO_LOITER" not in modes   # PX4's own failsafe not needed
    assert landed_and_disarmed(f)


def _poison_position(c: Ctx, count: int = 6) -> None:
    """The mock's next ``count`` LOCAL_POSITION_NED carry a NaN."""
    v, left = c.vehicle, {"n": count}
    good = v._senders[LPN]

    def nan_position():
        left["n"] -= 1
        if left["n"] <= 0:
            v._senders[LPN] = good
        v.mav.local_position_ned_send(v._time_boot_ms(), math.nan, 0.0, -1.0, 0.0, 0.0, 0.0)
    v._senders[LPN] = nan_position


def test_non_finite_state_levels_then_resumes(generated, tmp_path):
    f = fly(generated, tmp_path, actions={60: _poison_position})
    assert f.summary["result"] == "completed"
    assert f.events() == ["state-lost", "state-back"]
    assert f.summary["failsafes"][0]["detail"] == "non-finite-state"
    stepped = f.steps["stepped"] == 1
    assert np.all(np.isfinite(f.steps["x"][stepped]))        # the controller never saw a NaN
    assert landed_and_disarmed(f)


def _flapping_attitude(seconds: float = 3.4):
    """action: every other ATTITUDE of the mock (50 a second at its 100 Hz) carries a NaN for
    ``seconds`` of vehicle time, then all are good again."""
    def action(c: Ctx) -> None:
        v, good, n = c.vehicle, c.vehicle._senders[mavlink.MAVLINK_MSG_ID_ATTITUDE], [0]
        end = v.t + seconds

        def attitude():
            n[0] += 1
            if v.t >= end or n[0] % 2:
                return good()
            v.mav.attitude_send(v._time_boot_ms(), math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)
        v._senders[mavlink.MAVLINK_MSG_ID_ATTITUDE] = attitude
    return action


def test_a_state_that_keeps_turning_non_finite_lands(generated, tmp_path):
    """Intermittent NaN (50 non-finite ATTITUDE a second for 3.4 s): each loss alone would be a
    short HOLD and a resume, but the loss after STATE_LOSS_LIMIT of them within the window is
    STATE_UNRELIABLE, and the autopilot lands; the mission is not completed."""
    from firmware_bridge.supervisor import STATE_LOSS_LIMIT
    f = fly(generated, tmp_path, scale=0.3, actions={60: _flapping_attitude()})
    events = f.events()
    assert events[:2 * STATE_LOSS_LIMIT] == ["state-lost", "state-back"] * STATE_LOSS_LIMIT
    assert events[2 * STATE_LOSS_LIMIT] == "state-unreliable", events
    assert f.summary["result"] in ("landed-after-failsafe", "autopilot-landed")
    assert result_exit_code(f.summary["result"]) == 5
    assert "AUTO_LAND" in set(f.traj["mode"]) and landed_and_disarmed(f)


def test_every_controller_the_bridge_flies_speaks_the_controller_protocol(generated):
    """Each --controller kind is a Controller around an Algorithm1 that steps into U, and the
    identification flight's excitation is a Controller too; an object without the methods is
    not one."""
    from firmware_bridge.controllers import CONTROLLER_KINDS, Algorithm1, Controller
    from firmware_bridge.identify import Excitation, ExcitationController
    for kind in CONTROLLER_KINDS:
        c = make_controller(kind, generated)
        try:
            assert isinstance(c, Controller) and isinstance(c._inner, Algorithm1), kind
            x = np.zeros(c.art.n)
            c.reset(x)
            step = c.step(x, np.zeros(2))
            assert c.art.U.contains(step.u), (kind, step.u)
        finally:
            c.close()
    assert isinstance(ExcitationController(c.art, Excitation()), Controller)
    assert not isinstance(object(), Controller) and not isinstance(c.art, Algorithm1)


def test_controller_fallback_is_flown_then_lands(generated, tmp_path):
    f = fly(generated, tmp_path, actions={30: lambda c: c.bridge.controller.set_max_iter("p_n", 1)})
    assert f.summary["result"] == "landed-after-failsafe"
    assert f.events() == ["fallback-limit"]
    fb = (f.steps["fallback"] == 1) & (f.steps["apc"] == 1)
    assert fb.sum() == f.bridge.config.max_fallback_steps    # flown on the shifted solution
    art = f.bridge.art
    u = f.steps["u"][fb]
    assert np.all(u @ art.U.A.T <= art.U.b + 1e-9)
    assert f.phases()[-2:] == ["LANDING", "DISARMING"]
    assert landed_and_disarmed(f)


def _far_from_the_model(c: Ctx, steps: int = 4) -> None:
    """The controller sees the vehicle 3 m off to the side for ``steps`` steps (outside X: P_N
    is infeasible and the fallback's K (x - x̄0) asks for a roll of about -1.8 rad)."""
    ctrl, left = c.bridge.controller, {"n": steps}
    inner = ctrl.step

    def step(x, r):
        if left["n"] > 0:
            left["n"] -= 1
            x = np.asarray(x, float).copy()
            x[0] += 3.0
        return inner(x, r)
    ctrl.step = step


def _unsaturated_controller(c: Ctx, steps: int = 3) -> None:
    """For ``steps`` steps the controller returns an input outside U as if it did not saturate
    (roll 0.9 rad, thrust input 1 below the controller's): the bridge's own check must clip."""
    ctrl, left = c.bridge.controller, {"n": steps}
    inner = ctrl.step

    def step(x, r):
        s = inner(x, r)
        if left["n"] <= 0:
            return s
        left["n"] -= 1
        u = np.array([0.9, s.u[1] - 1.0])
        return dataclasses.replace(s, u=u, saturated=False, input_excess=0.0, u_unsat=None)
    ctrl.step = step


def test_inputs_flown_stay_in_u_when_the_controller_asks_for_more(generated, tmp_path):
    """A state far from the model (the C controller saturates its fallback) and a controller
    that returns an input outside U (the bridge clips, roll directly and 1 - T/(m g) before the
    throttle): every input flown lies in U and the summary counts and sizes the saturation."""
    f = fly(generated, tmp_path, actions={30: _far_from_the_model,
                                          120: _unsaturated_controller})
    s, a = f.summary, f.steps
    lo, hi = np.array([-0.35, -0.4]), np.array([0.35, 0.7])          # designs/drone.toml's U
    stepped = a["stepped"] == 1
    u = a["u"][stepped]
    assert np.all(u >= lo) and np.all(u <= hi)
    flown = (a["apc"] == 1) & (a["sent"] == 1)
    assert np.all(np.abs(a["sp_roll"][flown]) <= 0.35)
    sat = stepped & (a["saturated"] == 1)
    clipped = stepped & (a["clipped"] == 1)
    assert clipped.sum() == 3 and (sat & ~clipped).sum() >= 1
    # The controller's own saturation: the fallback asked for far more roll than U allows.
    own = np.flatnonzero(sat & ~clipped)
    assert np.all(a["fallback"][own] == 1)
    assert np.all(np.abs(a["u_cmd"][own, 0]) > 0.35) and np.all(np.abs(a["u"][own, 0]) == 0.35)
    assert np.nanmax(a["input_excess"][own]) > 1.0
    # The bridge's clip: the roll at U's bound, the thrust input clipped before the throttle.
    rows = np.flatnonzero(clipped)
    assert np.all(a["u"][rows, 0] == 0.35) and np.all(a["sp_roll"][rows] == 0.35)
    cmd = a["u_cmd"][rows]
    assert np.all(cmd[:, 0] == 0.9)
    np.testing.assert_allclose(a["input_excess"][rows],
                               np.max(np.c_[cmd - hi, lo - cmd, np.zeros(3)], axis=1))
    thrust = np.clip(a["u_cmd"][rows, 1], lo[1], hi[1])
    np.testing.assert_array_equal(a["u"][rows, 1], thrust)
    curve = f.bridge.curve
    np.testing.assert_allclose(a["sp_throttle"][rows],
                               [curve.throttle_of_input(v) for v in thrust])
    assert np.all(a["input_excess"][stepped & ~sat] == 0.0)
    assert s["saturated_steps"] == int(sat.sum())
    assert s["max_input_excess"] == pytest.approx(float(np.nanmax(a["input_excess"][stepped])))
    assert s["max_input_excess"] > 1.0
    assert s["max_constraint_violation"] == 0.0               # the inputs flown are in U
    assert s["result"] in ("completed", "landed-after-failsafe")
    assert landed_and_disarmed(f)


def test_a_vehicle_off_the_attitude_model_makes_the_bridge_land(generated, tmp_path):
    """A mock whose roll loop is three times slower than the identified one (ω_n 2.9 rad/s):
    its roll leaves the predicted one by more than 0.1 rad on the first reference jump, and the
    bridge lands instead of flying a controller certified for another vehicle."""
    f = fly(generated, tmp_path, mission="wind-test", scale=0.2,
            mock={"attitude_omega_n": 2.9, "attitude_zeta": 0.6})
    assert "model-mismatch" in f.events()
    assert f.summary["result"] == "landed-after-failsafe"
    gap = np.abs(f.steps["model_gap"][f.steps["apc"] == 1])
    assert np.nanmax(gap) > 0.1
    assert landed_and_disarmed(f)


class _FullDisk:
    """A file whose writes fail after ``ok`` of them, and whose close fails too (ENOSPC)."""

    def __init__(self, ok: int):
        self.ok, self.closed = ok, False

    def write(self, data: bytes) -> int:
        self.ok -= 1
        if self.ok < 0:
            raise OSError(28, "No space left on device")
        return len(data)

    def flush(self) -> None:
        if self.ok < 0:
            raise OSError(28, "No space left on device")

    def close(self) -> None:
        self.closed = True
        raise OSError(28, "No space left on device")


def test_a_touchdown_the_altitude_and_land_detector_miss_is_told_by_the_thrust(generated,
                                                                              tmp_path):
    """PX4 SIH, 2026-12-22: after a touchdown at an estimated 0.13 m, EKF2's altitude wandered
    up and PX4 never said ON_GROUND; the landing timed out. Here the mock's altitude reads
    0.3 m high from mid-mission on and it never reports ON_GROUND: the bridge tells the
    touchdown by its thrust command (below 0.7 m g for 2 s) and lands, disarms, completes."""
    def drift(ctx):
        vehicle, measure = ctx.vehicle, ctx.vehicle.sensor.measure

        def high(quad):
            m = measure(quad)                       # once: a noisy sensor draws per call
            return dataclasses.replace(m, p=m.p - np.array([0.0, 0.0, 0.3]))
        vehicle.sensor.measure = high
        vehicle._landed_state = lambda: mavlink.MAV_LANDED_STATE_IN_AIR
    f = fly(generated, tmp_path, actions={10: drift}, landing_timeout_s=30.0)
    assert f.summary["result"] == "completed" and f.events() == []
    landing = f.rows(Phase.LANDING)
    touch = landing[np.flatnonzero(f.steps["sp_throttle"][landing] == 0.0)[0]]
    assert f.steps["x_raw"][touch, 1] < 1.6 - 0.2                 # an estimate 0.2+ m up
    ratio = [f.bridge.curve.ratio(v) for v in f.steps["sp_throttle"][landing]]
    assert min(ratio[:np.flatnonzero(np.asarray(ratio) == 0.0)[0]]) < 0.7
    assert landed_and_disarmed(f)


def test_a_tlog_that_cannot_be_written_never_stops_control(generated, tmp_path):
    """The disk fills mid-flight: the tlog ends, the flight does not."""
    told = []

    class Told(logging.Handler):
        def emit(self, record):                    # the step and phase the warning came at
            told.append((record.getMessage(), bridge.k, bridge.phase, bridge.tlog.errors))

    def fill(c: Ctx) -> None:
        nonlocal bridge
        bridge = c.bridge
        c.bridge.tlog._f = _FullDisk(ok=200)
    bridge, handler = None, Told(logging.WARNING)
    logging.getLogger("firmware_bridge.records").addHandler(handler)
    try:
        f = fly(generated, tmp_path, actions={10: fill})
    finally:
        logging.getLogger("firmware_bridge.records").removeHandler(handler)
    assert f.summary["result"] == "completed" and f.events() == []
    assert len(told) == 1 and "the tlog cannot be written any more" in told[0][0]
    _, k, phase, errors = told[0]
    assert phase is Phase.MISSION and errors == 1             # at the first failed write
    tlog = f.summary["tlog"]
    assert "No space left" in tlog["error"] and tlog["dropped"] > 1000
    assert f.summary["log_errors"] >= 1
    assert json.loads(f.log.with_suffix(".summary.json").read_text())["log_errors"] >= 1
    assert f.summary["controller_steps"] > 0.9 * 0.2 * 60 * 30
    assert landed_and_disarmed(f)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full on this machine")
def test_a_tlog_on_a_full_disk_is_told_on_stderr_while_the_flight_goes_on(generated, tmp_path):
    """``--log`` on /dev/full (every write fails with ENOSPC): the bridge says so on stderr
    while it is still flying, not only in the summary at DONE, and the flight completes."""
    (tmp_path / "full.tlog").symlink_to("/dev/full")
    proc, vehicle, stop = _bridge_process(generated, tmp_path, "full", wait_airborne=False)
    try:
        deadline = time.monotonic() + 60                 # only to stop the test
        line = ""
        while time.monotonic() < deadline and "tlog cannot be written" not in line:
            line = proc.stderr.readline()
            if not line:
                break
        running_when_told = proc.poll() is None
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
        stop.set()
        vehicle.close()
    assert "the tlog cannot be written any more" in line and "No space left" in line, err
    assert running_when_told
    assert proc.returncode == 0, err
    summary = json.loads((tmp_path / "full.summary.json").read_text())
    assert summary["result"] == "completed" and summary["log_errors"] >= 1


def test_lost_heartbeat_keeps_streaming_and_reengages_offboard(generated, tmp_path):
    """The vehicle's status messages stop (HEARTBEAT and CURRENT_MODE) while it switches to
    AUTO.LOITER; when they come back, the bridge re-engages OFFBOARD."""
    def lose(c: Ctx) -> None:
        for msg_id in (HEARTBEAT, CURRENT_MODE):
            c.mock.command(CMD_INTERVAL, msg_id, -1)
        c.mock.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)

    def restore(c: Ctx) -> None:
        for msg_id in (HEARTBEAT, CURRENT_MODE):
            c.mock.command(CMD_INTERVAL, msg_id, 0)
    f = fly(generated, tmp_path, scale=0.3, actions={30: lose, 150: restore})
    assert f.summary["result"] == "completed"
    # The re-engagement is confirmed by the vehicle's own report of OFFBOARD (CURRENT_MODE at
    # once, and the fresh one the bridge asks for), before the command's HEARTBEAT check.
    assert f.events() == ["heartbeat-lost", "heartbeat-back-elsewhere", "offboard-again"]
    modes = f.traj["mode"][f.traj["armed"]]
    changes = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    assert changes == ["OFFBOARD", "AUTO_LOITER", "OFFBOARD"]
    streaming = f.steps["phase"] >= int(Phase.STREAMING)
    assert np.all(f.steps["sent"][streaming] == 1)
    assert landed_and_disarmed(f)


def test_stop_request_lands_then_exits(generated, tmp_path):
    f = fly(generated, tmp_path, actions={30: lambda c: c.bridge.request_stop()})
    assert f.summary["result"] == "stopped" and f.events() == ["stop"]
    assert f.rows(Phase.MISSION).size < 0.5 * 0.2 * 60 * 30
    assert landed_and_disarmed(f)


def _bridge_process(generated, tmp_path, name: str, wait_airborne: bool = True):
    """``python -m apc_codegen.cli bridge`` against a mock in this process, once airborne
    (unless not ``wait_airborne``): (process, vehicle, the mock's stop event)."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind((LOOPBACK, 0))
    port = probe.getsockname()[1]
    probe.close()
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=(LOOPBACK, port),
                                     lockstep=True))
    stop = threading.Event()
    threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True).start()
    cmd = [sys.executable, "-m", "apc_codegen.cli", "bridge",
           "--connect", f"udpin:{LOOPBACK}:{port}",
           "--controller-folder", str(generated), "--mission", "hover", "--lockstep", "--no-plots",
           "--log", str(tmp_path / f"{name}.tlog")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    end = time.monotonic() + 60
    while (wait_airborne and time.monotonic() < end and -vehicle.snapshot()["p"][2] < 1.0
           and proc.poll() is None):
        time.sleep(0.05)
    return proc, vehicle, stop


def test_sigterm_lands_then_exits(generated, tmp_path):
    proc, vehicle, stop = _bridge_process(generated, tmp_path, "sigterm")
    try:
        assert -vehicle.snapshot()["p"][2] >= 1.0, "the bridge did not take off"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        proc.kill()
        stop.set()
        vehicle.close()
    assert proc.returncode == 0
    summary = json.loads((tmp_path / "sigterm.summary.json").read_text())
    assert summary["result"] == "stopped"
    assert [e["kind"] for e in summary["failsafes"]] == ["stop"]
    snap = vehicle.snapshot()
    assert not snap["armed"] and snap["landed"]


def test_a_lost_vehicle_is_one_line_and_exit_7_from_the_command(generated, tmp_path):
    proc, vehicle, stop = _bridge_process(generated, tmp_path, "lost")
    try:
        assert -vehicle.snapshot()["p"][2] >= 1.0, "the bridge did not take off"
        stop.set()                                         # the vehicle goes silent
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        stop.set()
        vehicle.close()
    assert proc.returncode == 7, err
    lines = [line for line in err.splitlines() if line.startswith("apc bridge:")]
    assert len(lines) == 1 and "vehicle-lost" in lines[0] and "Traceback" not in err, err
    assert "nothing from system 1/1" in lines[0]
    summary = json.loads((tmp_path / "lost.summary.json").read_text())
    kinds = [e["kind"] for e in summary["failsafes"]]
    assert summary["result"] == "vehicle-lost" and kinds[0] == "state-lost", kinds
    assert kinds[-1] == "vehicle-lost"


def silence_in(phase: Phase):
    """hook: the mock stops serving (a vehicle lost) at the first step of ``phase``."""
    def hook(ctx: Ctx):
        def on_step(b: Bridge) -> None:
            if b.phase is phase:
                ctx.kill.set()
        return on_step
    return hook


@pytest.mark.parametrize("phase", [Phase.STREAMING, Phase.OFFBOARD, Phase.ARMING, Phase.TAKEOFF,
                                   Phase.MISSION, Phase.LANDING], ids=lambda p: p.name)
def test_a_vehicle_lost_in_any_phase_exits_7(generated, tmp_path, phase):
    """One cause, one code: the vehicle goes silent in each phase of a real flight, and every
    flight ends FAILED with ``vehicle-lost`` and exit 7, the table's code for it."""
    f = fly(generated, tmp_path, hook=silence_in(phase), vehicle_lost_s=1.0)
    assert phase.name in f.phases()
    assert f.summary["result"] == "vehicle-lost", f.summary["result"]
    assert f.events()[-1] == "vehicle-lost"
    assert result_exit_code(f.summary["result"]) == 7
    assert f.summary["failsafes"][-1]["phase"] in (phase.name, "HOLD")


def test_no_vehicle_at_all_exits_7(generated, tmp_path):
    """Nobody answers: CONNECTING's time limit ends the flight with ``no-vehicle``, exit 7
    (the same code as a vehicle lost later; no longer 6)."""
    cfg = BridgeConfig(connect=f"udpin:{LOOPBACK}:0", controller_folder=str(generated),
                       lockstep=True,
                       connect_timeout_s=0.5, max_wall_s=30.0)
    summary = Bridge(cfg).run()
    assert summary["result"] == "no-vehicle" and result_exit_code(summary["result"]) == 7
    assert "no HEARTBEAT from system 1 component 1" in summary["failsafes"][-1]["detail"]


def mute_acks(ctx: Ctx):
    """hook: the mock executes commands but never sends a COMMAND_ACK."""
    ctx.vehicle._ack = lambda *args: None
    return None


def test_a_command_never_acknowledged_is_not_called_a_refusal(generated, tmp_path):
    """A vehicle that streams telemetry but acknowledges nothing: the stream-rate command goes
    unanswered after every attempt, and the bridge gives up (``gave-up``, exit 7, the table's
    code for an autopilot that does not answer), saying so, not that something was refused."""
    f = fly(generated, tmp_path, hook=mute_acks)
    assert f.summary["result"] == "gave-up" and result_exit_code(f.summary["result"]) == 7
    last = f.summary["failsafes"][-1]
    assert (last["kind"], last["phase"]) == ("no-ack", "STREAMING")
    assert "no COMMAND_ACK after 10 attempts" in last["detail"]
    why = bridge_cli._why(f.summary)
    assert "refused" not in why and "does not answer" in why, why
    assert not f.traj["armed"].any()


# -- security -----------------------------------------------------------------------------------

def test_spoofed_packets_from_another_system_are_ignored(generated, tmp_path):
    spoofers = [Injector(system=2, component=1), Injector(system=1, component=42)]

    def spoof(c: Ctx) -> None:
        for s in spoofers:
            s.to(c.bridge.address).position(50.0)
            s.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 3 << 24,
                                 mavlink.MAV_STATE_STANDBY)
    f = fly(generated, tmp_path, actions={n: spoof for n in range(20, 60)})
    for s in spoofers:
        s.close()
    assert f.summary["result"] == "completed" and f.events() == []
    assert f.summary["link"]["foreign"] >= 2 * 2 * 40
    assert np.nanmax(np.abs(f.steps["p_ned"][:, 1])) < 3.0
    assert landed_and_disarmed(f)


def test_a_spoofer_with_the_autopilots_ids_on_another_port_is_ignored(generated, tmp_path):
    """HEARTBEATs from system 1/1 on another UDP port, once the vehicle is armed, saying
    AUTO.LAND and armed, then disarmed, and false positions. The bridge pinned the mock's
    endpoint before arming: it records the second endpoint, neither yields nor exits, and
    sends nothing to the spoofer."""
    spoofer = Injector(system=1, component=1)
    land = 4 << 16 | 6 << 24
    armed = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    def spoof(c: Ctx) -> None:
        spoofer.to(c.bridge.address)
        spoofer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                   armed if c.bridge.k % 2 else
                                   mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, land,
                                   mavlink.MAV_STATE_ACTIVE)
        spoofer.position(50.0)
    f = fly(generated, tmp_path, actions={n: spoof for n in range(20, 60)})
    spoofer.sock.setblocking(False)
    with pytest.raises(BlockingIOError):
        spoofer.sock.recvfrom(65535)                      # nothing was sent to the spoofer
    spoofer.close()
    assert f.summary["result"] == "completed"
    assert f.events() == ["two-endpoints"]               # told, once; flown on the pinned one
    assert f.summary["failsafes"][0]["phase"] == "MISSION"
    assert f.summary["link"]["unpinned"] >= 2 * 40
    assert np.nanmax(np.abs(f.steps["p_ned"][:, 1])) < 3.0
    assert landed_and_disarmed(f)


def _forged_heartbeat(base_mode: int, custom_mode: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base_mode, custom_mode,
        mavlink.MAV_STATE_ACTIVE, 3).pack(mav)


def test_one_forged_heartbeat_from_the_vehicles_own_endpoint_is_outvoted(generated, tmp_path):
    """A spoof sent from the pinned endpoint itself (where pinning cannot help): a
    forged AUTO.LAND-and-armed HEARTBEAT, later a forged disarmed one. A mode or arming change
    is believed only when consecutive HEARTBEATs say it, and the next real one contradicts
    each. The mission completes."""
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    frames = {40: _forged_heartbeat(custom | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                    4 << 16 | 6 << 24),
              120: _forged_heartbeat(custom, 6 << 16)}

    def forge(frame: bytes):
        return lambda c: c.vehicle._link.sock.sendto(frame, c.bridge.address)
    f = fly(generated, tmp_path, actions={k: forge(v) for k, v in frames.items()})
    assert f.summary["result"] == "completed" and f.events() == []
    assert f.summary["received"]["HEARTBEAT"] >= 10
    assert np.nanmax(np.abs(f.steps["p_ned"][:, 1])) < 3.0
    assert landed_and_disarmed(f)


def _set_mode(main: int, sub: int = 0):
    return lambda c: c.mock.command(mavlink.MAV_CMD_DO_SET_MODE,
                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def test_a_takeover_yields_with_a_closed_loop_hold_and_offboard_again_lands(generated, tmp_path):
    """Someone switches the vehicle to AUTO.LOITER: the vehicle reports it at once in
    CURRENT_MODE, the bridge asks for a fresh one, believes the two and yields within a few
    steps, streaming a closed-loop hold, never open-loop setpoints. Switched back to OFFBOARD,
    it lands under its own control and exits with the vehicle disarmed on the ground."""
    f = fly(generated, tmp_path, scale=0.35, actions={30: _set_mode(4, 3), 150: _set_mode(6)})
    assert f.summary["result"] == "landed-after-failsafe"
    assert f.events() == ["takeover", "offboard-again"]
    yielded = f.rows(Phase.YIELDED)
    assert yielded[0] - f.rows(Phase.MISSION)[0] - 30 <= 3          # not the 1 Hz HEARTBEAT's
    assert yielded.size > 60
    sent = yielded[f.steps["sent"][yielded] == 1]
    assert np.all(np.isfinite(f.steps["x"][sent]))          # a state behind every setpoint
    assert f.phases()[-3:] == ["YIELDED", "LANDING", "DISARMING"]
    assert np.nanmax(np.abs(f.steps["p_ned"][:, 1])) < 3.0
    assert landed_and_disarmed(f)


def test_signing_drops_unsigned_and_badly_signed_packets(generated, tmp_path):
    key = parse_signing_key("apc bridge test key")
    unsigned = Injector(system=1, component=1)
    wrong = Injector(system=1, component=1, key=parse_signing_key("another key"))

    def spoof(c: Ctx) -> None:
        for s in (unsigned, wrong):
            s.to(c.bridge.address).position(50.0)
    f = fly(generated, tmp_path, actions={n: spoof for n in range(20, 50)},
            mock={"signing_key": key}, signing_key=key)
    unsigned.close()
    wrong.close()
    assert f.summary["result"] == "completed" and f.events() == []
    assert f.summary["link"]["rejected_signature"] >= 60
    assert np.nanmax(np.abs(f.steps["p_ned"][:, 1])) < 3.0
    assert f.vehicle.stats["rejected_signature"] == 0       # everything the bridge sent was signed
    assert landed_and_disarmed(f)


def test_frames_of_unknown_message_ids_stay_out_of_the_tlog(generated, tmp_path):
    """pymavlink returns MAVLink_unknown for an unknown id before any CRC or signature check:
    such frames are garbage to the bridge, not flight-log records."""
    noise = Injector()
    frame = bytes([0xFD, 4, 0, 0, 7, 1, 1, 0xF0, 0xFF, 0x00, 1, 2, 3, 4, 0xAB, 0xCD])

    def inject(c: Ctx) -> None:
        for _ in range(20):
            noise.sock.sendto(frame, c.bridge.address)
    f = fly(generated, tmp_path, actions={n: inject for n in range(10, 30)})
    noise.close()
    assert f.summary["result"] == "completed" and f.events() == []
    assert f.summary["link"]["garbage"] >= 400
    conn = mavutil.mavlink_connection(str(f.log))
    kinds = set()
    while (msg := conn.recv_match(blocking=False)) is not None:
        kinds.add(msg.get_type())
    conn.close()
    assert kinds and not any(k.startswith("UNKNOWN") for k in kinds), kinds


def test_ten_thousand_random_datagrams_do_not_stop_it(generated, tmp_path):
    """A flood (its timing is measured by firmware_bridge.link_bench): 10⁴ random
    datagrams, half of them 1400 bytes, half short ones starting like MAVLink frames. No
    failsafe, every rejection counted by reason, a tlog of CRC-valid records only, and the
    replay of that tlog reproduces the flight."""
    rng = np.random.default_rng(11)
    noise = Injector()
    prefixes = [b"", b"\xfd", b"\xfe", b"\xfd\x09\x00\x00\x00\x01\x01"]

    def flood(c: Ctx) -> None:
        for i in range(200):
            blob = (rng.bytes(1400) if i % 2 else
                    prefixes[i // 2 % 4] + rng.bytes(int(rng.integers(1, 280))))
            noise.sock.sendto(blob, c.bridge.address)
    f = fly(generated, tmp_path, actions={n: flood for n in range(10, 60)})
    noise.close()
    assert f.summary["result"] == "completed" and f.events() == []
    link, rejected = f.summary["link"], f.summary["rejected_datagrams"]
    assert link["datagrams"] >= 10_000
    assert link["garbage"] + rejected["over_budget"] >= 10_000 - 10
    assert rejected["framing"] > 5_000 and rejected["truncated"] + rejected["unknown_id"] > 0
    records, bad = tlog_bad_records(f.log)
    assert records > 1000 and bad == 0
    reg = replay(f.log, generated)["regression"]
    assert reg["reproduced"] and reg["compared_steps"] == int(np.nansum(f.steps["apc"])), reg
    assert landed_and_disarmed(f)


# -- the paper's results against the mock -------------------------------------------------------

def test_a_holds_offset_is_the_mean_error_of_its_last_second():
    """The summary's ``offset_m`` and ``rms_m`` of a hold, on a log made up for it: hold 0
    ends on 1 s of lateral noise of ±2 cm about a 1 cm offset (its last sample +3 cm), after
    a 10 cm error earlier in the hold that the window leaves out; hold 1 sits 2 cm low, with
    one step of its last second without a state."""
    from firmware_bridge.guidance import ThrustCurve
    from firmware_bridge.missions import Hold, Mission
    from firmware_bridge.records import OFFSET_WINDOW_S, _holds
    mission = Mission("made-up", (Hold(0.0, 1.6, 3.0), Hold(1.0, 1.0, 2.0)))
    hover, dt = 1.6, 1.0 / 30.0
    t = np.arange(150) * dt
    hold = np.where(t < 3.0, 0, 1)
    x_raw = np.zeros((t.size, 7))
    x_raw[:, 0] = np.where(t < 3.0, 0.0, 1.0)
    x_raw[:, 1] = np.where(t < 3.0, 0.0, 0.6 + 0.02)        # 2 cm low: p_z is down
    last = np.flatnonzero((hold == 0) & (t > t[hold == 0][-1] - OFFSET_WINDOW_S))
    x_raw[:last[0], 0] = 0.10
    x_raw[last, 0] = 0.01 + 0.02 * (-1.0) ** (last[-1] - last)
    x_raw[-5] = np.nan
    n = t.size
    a = {"hold": hold, "t": t, "x_raw": x_raw, "p_ned": np.zeros((n, 3)),
         "sp_throttle": np.full(n, 0.49), "u": np.zeros((n, 2)), "r_f": np.zeros((n, 2)),
         "d_hat": np.zeros((n, 7))}
    h0, h1 = _holds(a, mission, hover, ThrustCurve(0.49))
    assert len(last) == 30
    assert h0["error_m"] == pytest.approx(0.03)
    assert h0["offset_m"] == pytest.approx(0.01)
    assert h0["rms_m"] == pytest.approx(np.sqrt(0.01 ** 2 + 0.02 ** 2))
    for key in ("error_m", "offset_m", "rms_m"):
        assert h1[key] == pytest.approx(0.02), key
    assert h1["error_altitude_m"] == pytest.approx(-0.02)


@pytest.mark.parametrize("wind", ["none", "small", "middle", "large"])
def test_wind_test_is_offset_free(generated, tmp_path_factory, wind):
    """Section 4.2.1: |y - r| <= 5 cm at the end of each hold, for each wind level."""
    f = paper_flight(generated, tmp_path_factory, ("wind-test", wind, "c"))
    holds = f.summary["tracking_error_end_of_each_hold"]
    assert f.summary["result"] == "completed"
    assert [h["reached"] for h in holds] == [True] * 3
    errors = [h["error_m"] for h in holds]
    assert max(errors) <= TOL, errors
    assert f.summary["max_constraint_violation"] == 0.0
    # The fan is sized inside D_1's lateral |a_y| <= 0.5 m/s²: no step needed more.
    env = f.summary["disturbance_outside_d1"]
    assert env["steps"] > 1000 and env["unmatched_max"] == 0.0
    assert not [r for r in env["rows"] if r["row"].lstrip("-").startswith("d_v_y ")], env


def test_zero_estimate_keeps_an_offset_under_the_middle_wind(generated, tmp_path_factory):
    """A vehicle 4 % weaker than the bridge's thrust model (hover throttle 0.51 against PX4's
    0.49), as a real vehicle is never exactly modelled. With d̂ ≡ 0 that and the wind leave an
    offset of more than 5 cm at every hold (5.7-7.7 cm measured with the rig's drone design,
    whose vertical gain is stiffer than the paper's); APC (same flight) stays within 1 mm."""
    zero = paper_flight(generated, tmp_path_factory, ("wind-test", "middle", "zero-estimate"),
                        WEAK_HOVER)
    apc = paper_flight(generated, tmp_path_factory, ("wind-test", "middle", "c"), WEAK_HOVER)
    e_zero = [h["error_m"] for h in zero.summary["tracking_error_end_of_each_hold"]]
    e_apc = [h["error_m"] for h in apc.summary["tracking_error_end_of_each_hold"]]
    assert min(e_zero) > 0.05 and max(e_apc) <= 0.001, (e_zero, e_apc)


def test_a_perfect_thrust_model_leaves_only_the_wind_offset(generated, tmp_path_factory):
    """With the mock's hover throttle equal to the bridge's (0.49, the default) only the fan
    pushes: the zero-estimate offset is smaller at every hold than on a 4 % weaker vehicle,
    and at hold C (the closest to the fan) still more than 3 cm."""
    exact = paper_flight(generated, tmp_path_factory, ("wind-test", "middle", "zero-estimate"))
    weak = paper_flight(generated, tmp_path_factory, ("wind-test", "middle", "zero-estimate"),
                        WEAK_HOVER)
    e_exact = [h["error_m"] for h in exact.summary["tracking_error_end_of_each_hold"]]
    e_weak = [h["error_m"] for h in weak.summary["tracking_error_end_of_each_hold"]]
    assert e_exact[2] > 0.03, e_exact
    assert all(x < w for x, w in zip(e_exact, e_weak)), (e_exact, e_weak)


def test_bungee_test_holds_at_the_limit_then_tracks(generated, tmp_path_factory):
    """Section 4.2.2: D and E are unreachable (the band's pull exceeds what U_s's thrust bound
    can hold); the drone holds at the limit, the throttle at that bound or above it (the
    ancillary feedback K (x - x̄) adds to u_s, inside U), where the band's pull balances the
    thrust it flies; F is tracked."""
    f = paper_flight(generated, tmp_path_factory, ("bungee-test", "none", "c"))
    s = f.summary
    d, e, last = s["tracking_error_end_of_each_hold"]
    bound = s["u_s_thrust_max"]
    mass, k_c, l_c, w = 1.87, 17.45, 1.7, 0.1                 # the mock's band
    u_max = f.bridge.curve.throttle(1.0 + f.bridge.art.U.support(np.array([[0.0, -1.0]]))[0])
    for hold in (d, e):
        assert hold["error_m"] > TOL and hold["position"][1] < hold["reference"][1] - TOL
        assert bound["throttle"] - 0.01 <= hold["throttle"] <= u_max + 1e-9
    # The static balance at D: the band pulls what the flown thrust lifts beyond the weight
    # (the bridge's linear curve through its hover throttle, on the mock's).
    a_held = 9.8 * (d["throttle"] / f.vehicle.config.hover_throttle - 1.0)
    assert abs(d["distance_from_origin_m"] - (l_c + mass * (a_held - w) / k_c)) < 0.03
    real_ratio = bound["throttle"] / f.vehicle.config.hover_throttle
    a_max = 9.8 * (real_ratio - 1.0)                          # the pull U_s's thrust can hold
    assert last["error_m"] <= TOL
    assert s["result"] == "completed"
    # At D and E the band pulls a_max down, beyond D_1's downward bound (d_v_z <= b t_s): the
    # summary names that row as the one exceeded most often, by at least a_max / bound.
    env = s["disturbance_outside_d1"]
    pull = env["rows"][0]
    D1 = f.bridge.art.D1
    row = int(np.argmax(D1.A[:, 3]))                          # d_v_z <= b
    down = D1.b[row] / D1.A[row, 3] / f.bridge.period          # [m/s²]
    assert a_max > down and pull["row"] == f"d_v_z <= {D1.b[row] / D1.A[row, 3]:.4g}", env
    assert pull["outside"] > env["steps"] / 3 and pull["scale_max"] >= 0.95 * a_max / down


# -- the endpoint pin -------------------------------------------------------------------------

def _hb(source: int = 1):
    mav = mavlink.MAVLink(None, srcSystem=source, srcComponent=1)
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)


def test_one_packet_does_not_pin_an_endpoint_a_heartbeat_stream_does():
    from firmware_bridge.link import PIN_S, EndpointPin
    pin, a = EndpointPin(), ("127.0.0.1", 5000)
    pos = mavlink.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0)
    assert pin.check(_hb(), a, 0.0) == "pinning" and pin.peer is None
    assert pin.check(pos, a, 0.5) == "pinning"                    # only HEARTBEATs count
    assert pin.check(_hb(), a, 1.0) == "pinning"
    assert pin.check(_hb(), a, PIN_S) is None and pin.peer == a   # the stream spans PIN_S
    assert pin.check(pos, a, PIN_S + 0.1) is None and pin.contender is None


def test_a_gap_in_the_heartbeats_restarts_the_pin_and_a_second_endpoint_blocks_it():
    from firmware_bridge.link import PIN_GAP_S, PIN_S, EndpointPin
    pin, a, b = EndpointPin(), ("127.0.0.1", 5000), ("127.0.0.1", 5001)
    pin.check(_hb(), a, 0.0)
    assert pin.check(_hb(), a, PIN_GAP_S + 0.1) == "pinning"     # started anew
    assert pin.check(_hb(), b, PIN_GAP_S + 0.2) == "unpinned"    # a second claimant
    assert pin.contender == (a, b)
    assert pin.check(_hb(), a, 10 * PIN_S) == "pinning" and pin.peer is None   # never pinned


def test_a_pinned_endpoint_stays_and_a_later_claimant_is_recorded():
    from firmware_bridge.link import EndpointPin
    a, b, c = ("127.0.0.1", 5000), ("127.0.0.1", 5001), ("127.0.0.1", 5002)
    pin = EndpointPin(peer=a)                                     # udpout: given
    assert pin.check(_hb(), a, 0.0) is None
    assert pin.check(_hb(), b, 0.1) == "unpinned" and pin.check(_hb(), c, 0.2) == "unpinned"
    assert pin.contender == (a, b) and pin.peer == a
