"""The drone design flown against real PX4 (SITL, SIH quadrotor): the mocap rig as the paper
flew it, the links a real vehicle is flown over, the pilot's takeover and a lost companion.

Every test starts its own PX4 (:class:`firmware_bridge.tools.px4_sitl.Px4Sitl`: a fresh work folder,
so a fresh estimator, and the machine-wide lock) and stops it by PID at the end. Skipped with
one line where the shared build is absent.

- The rig's wind test at the paper's durations, over a 921600-baud serial line (a pair of
  pseudo-terminals joined by a paced relay, tests/serial_relay.py; PX4 serves it with its own
  ``mavlink start -d``), with a ground station on the bridge's forwarded port: the certificate's
  premise and the holds on SIH's ground truth.
- The rig's hover on UDP with forged HEARTBEATs from another endpoint.
- The hover over a 57600-baud radio line: its load.
- The pilot's takeover from a ground station on PX4's own GCS link, and the lost companion (the
  bridge killed with SIGKILL), both on PX4 SIH's GPS setup.
- The excitation flight of ``apc identify``: the roll loop PX4 flies is the identified one.

Nothing here asserts a wall-clock time of the bridge's loop; the takeover's and the lost
companion's bounds are on PX4's and the bridge's own reported events.
"""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.bridge import Bridge, BridgeConfig, Phase
from firmware_bridge.conventions import OFFBOARD_MAIN_MODE, px4_main_mode
from firmware_bridge.identify import (
    Excitation,
    fit_attitude,
    fly_excitation,
    load_identified,
    read_flight,
)
from firmware_bridge.tools.px4_sitl import (
    MOCAP_RIG_PARAMS,
    STARTED_TEXT,
    Px4Sitl,
    available,
    load_params,
)
from tests.ground_station import Station
from tests.serial_relay import PtyRelay

ROOT = Path(__file__).resolve().parents[1]
OFFBOARD_PORT = "udpin:127.0.0.1:14540"
GCS_PORT = 14550                       # PX4 SITL's GCS link sends there (from 18570)
#: PX4 SIH's roll step response (../shared/px4-sitl/README.md): 10/50/63/90 % at these times.
PX4_STEP_TIMES = (0.100, 0.222, 0.264, 0.418)
IDENTIFIED = ROOT / "designs" / "px4_sih.identified.toml"
COM_OF_LOSS_T = 1.0                    # PX4's offboard-loss timeout (default)
PX4_CHECK_S = 1.0                      # a failsafe decision may wait for PX4's next check

PX4_OK, PX4_REASON = available()
pytestmark = pytest.mark.skipif(not PX4_OK, reason=PX4_REASON)


@pytest.fixture(scope="module")
def generated(drone_daqp):
    """The drone's C controller (DAQP), built once per session (conftest)."""
    return drone_daqp


def rig() -> Px4Sitl:
    """PX4 as the mocap rig's flight controller (EKF2 on external vision)."""
    return Px4Sitl(params=load_params(MOCAP_RIG_PARAMS), ready_text=STARTED_TEXT,
                   ready_timeout_s=90.0, lock_timeout_s=900.0)


def serve_serial(px4: Px4Sitl, device: str, baud: int, rate: int) -> None:
    """PX4's own MAVLink instance on a serial line (its ``mavlink start -d``)."""
    out = subprocess.run([str(px4.root_tmp / "bin" / "px4-mavlink"), "start", "-d", device,
                          "-b", str(baud), "-m", "onboard", "-r", str(rate)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr


def report(name: str, s: dict) -> None:
    holds = [(h["truth"] or h["estimate"] or {}) for h in s["tracking_error_end_of_each_hold"]]
    cm = [(round(100 * h["offset_last_10s_m"], 2), round(100 * h["rms_second_half_m"], 2))
          for h in holds if h]
    env = s["disturbance_outside_d1"]
    load = s.get("link_load") or {}
    nan = float("nan")
    print(f"\n{name}: {s['result']}, holds (mean over the last 10 s / rms over the second "
          f"half, cm) {cm}, fallbacks {s['fallback_steps']}, "
          f"failsafes {[f['kind'] for f in s['failsafes']]}, "
          f"period p99 {s['period_ms']['p99']:.2f} ms, outside D_1 {env['outside']} of "
          f"{env['steps']}, link load in/out "
          f"{load.get('in_fraction', nan):.2f}/{load.get('out_fraction', nan):.2f}")


def assert_certified_flight(s: dict) -> None:
    """Completed with no fallback, no failsafe, every input inside U; the certificate's
    premise on at least 99 % of the steps."""
    assert s["result"] == "completed", s["failsafes"]
    assert s["failsafes"] == [] and s["fallback_steps"] == 0
    assert s["saturated_steps"] == 0 and s["max_input_excess"] == 0.0
    assert s["max_constraint_violation"] == 0.0
    env = s["disturbance_outside_d1"]
    assert env["steps"] > 1000 and env["outside"] <= 0.01 * env["steps"], env


def test_the_rig_flies_the_wind_test_over_serial_offset_free_on_the_truth(generated, tmp_path):
    """The paper's durations; the pose from the mocap (SIH's truth, its own noise seed), the
    companion on PX4's TELEM-like serial line at 921600 baud, a ground station beside it."""
    log = tmp_path / "wind.tlog"
    with rig() as px4, PtyRelay(921600) as line:
        serve_serial(px4, line.px4_device, 921600, 46080)      # half the line, as PX4's own
        station = Station()
        try:
            cfg = BridgeConfig(connect=f"serial://{line.bridge_device}:921600",
                               controller_folder=str(generated), mission="wind-test", log=str(log),
                               mocap="sih:seed=11", gcs=f"udpout:127.0.0.1:{station.port}",
                               max_wall_s=300.0)
            bridge = Bridge(cfg)
            s = bridge.run()
        finally:
            station.close()
    report("rig wind test over serial", s)
    assert_certified_flight(s)
    for h in s["tracking_error_end_of_each_hold"]:       # on SIH's ground truth
        assert h["truth"]["offset_last_10s_m"] <= 0.01, h["truth"]
        assert h["truth"]["rms_second_half_m"] <= 0.03, h["truth"]
    err = s["estimation_error"]
    assert max(err["rms"][:2]) < 0.01                     # the state was the mocap's
    load = s["link_load"]
    assert load["error"] is None and max(load["in_fraction"], load["out_fraction"]) < 0.8
    # The ground station saw the vehicle and APC through the companion's one line.
    a = bridge.steps.arrays()
    mission = np.flatnonzero(a["phase"] == int(Phase.MISSION))
    t0, t1 = a["wall"][mission[0]], a["wall"][mission[-1]]
    for key in ("HEARTBEAT", "ATTITUDE", "NAMED_VALUE_FLOAT:apc_dhat_y",
                "NAMED_VALUE_FLOAT:apc_stepus", "DEBUG_FLOAT_ARRAY"):
        key_rate = station.rate(key, t0, t1)
        assert key_rate >= (0.8 if key == "HEARTBEAT" else 5.0), (key, key_rate)
    assert s["gcs"]["to_gcs"] > 1000 and s["gcs"]["apc_values"] > 500


class _Spoofer:
    """Forged HEARTBEATs with PX4's ids (1/1) from another port, mid-mission: AUTO.LAND and
    armed, then disarmed."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mission_steps, self.sent = 0, 0

    def __call__(self, bridge) -> None:
        if bridge.phase.name != "MISSION":
            return
        self.mission_steps += 1
        custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        forged = {150: (custom | mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 4 << 16 | 6 << 24),
                  400: (custom, 6 << 16)}.get(self.mission_steps)
        if forged is not None:
            msg = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                    mavlink.MAV_AUTOPILOT_PX4, *forged,
                                                    mavlink.MAV_STATE_ACTIVE, 3)
            self.sock.sendto(msg.pack(self.mav), bridge.address)
            self.sent += 1


def test_the_rig_hovers_and_ignores_heartbeats_forged_from_another_endpoint(generated,
                                                                            tmp_path):
    spoofer = _Spoofer()
    with rig():
        cfg = BridgeConfig(connect=OFFBOARD_PORT, controller_folder=str(generated), mission="hover",
                           duration_scale=0.5, log=str(tmp_path / "hover.tlog"),
                           mocap="sih:seed=12", max_wall_s=200.0)
        s = Bridge(cfg, on_step=spoofer).run()
    spoofer.sock.close()
    report("rig hover with forged heartbeats", s)
    assert spoofer.sent == 2 and s["result"] == "completed"
    # The second claimant is told once (it never changes what the bridge believes) and its
    # packets are dropped.
    assert [f["kind"] for f in s["failsafes"]] == ["two-endpoints"]
    assert s["rejected_datagrams"]["unpinned"] == 2 and s["fallback_steps"] == 0
    h = s["tracking_error_end_of_each_hold"][0]["truth"]
    assert h["offset_last_10s_m"] <= 0.01 and h["rms_second_half_m"] <= 0.03


def test_a_57600_baud_radio_line_carries_the_hover_with_margin(generated, tmp_path):
    """A SiK radio's 57600 baud (5760 B/s): the bridge asks for one state per step and turns
    PX4's other streams off; both directions stay below 80 % of the line."""
    with Px4Sitl(ready_timeout_s=90.0, lock_timeout_s=900.0) as px4, PtyRelay(57600) as line:
        serve_serial(px4, line.px4_device, 57600, 5760)
        cfg = BridgeConfig(connect=line.bridge_device, baud=57600, controller_folder=str(generated),
                           mission="hover", duration_scale=0.5,
                           log=str(tmp_path / "radio.tlog"), max_wall_s=200.0)
        s = Bridge(cfg).run()
    report("hover over a 57600-baud line", s)
    assert s["result"] == "completed" and s["fallback_steps"] == 0, s["failsafes"]
    load = s["link_load"]
    assert load["capacity_bytes_per_s"] == 5760.0
    assert load["in_fraction"] < 0.8 and load["out_fraction"] < 0.8, load
    assert len(s["streams_turned_off"]) >= 5                 # PX4's onboard streams
    assert mavlink.MAVLINK_MSG_ID_HIGHRES_IMU in s["streams_turned_off"]
    print(f"  relay: moved {line.moved} B, dropped {line.dropped} B")


def test_the_pilots_takeover_is_recognised_yielded_to_and_the_bridge_exits_after_the_disarm(
        generated, tmp_path):
    """Mid-mission a ground station on PX4's GCS link switches to AUTO.LOITER (the pilot's
    mode switch); later it lands the vehicle. The bridge records a takeover, not a model
    mismatch, yields at once, never asks for OFFBOARD again, and exits after the disarm."""
    with Px4Sitl(ready_timeout_s=90.0, lock_timeout_s=900.0):
        pilot = Station(GCS_PORT)
        events = {}

        def switch(bridge):
            if bridge.phase is Phase.MISSION and "switch" not in events and \
                    bridge.facts.t - bridge.engagement.handover.mission_t0 > 8.0:
                pilot.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                 mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                 4, 3, 0, 0, 0, 0)
                events["switch"] = time.monotonic()
            if bridge.phase is Phase.YIELDED and "yielded" not in events:
                events["yielded"] = time.monotonic()
            if "yielded" in events and "land" not in events and \
                    time.monotonic() - events["yielded"] > 4.0:
                pilot.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_LAND, 0,
                                                 0, 0, 0, math.nan, math.nan, math.nan, 0)
                events["land"] = time.monotonic()

        cfg = BridgeConfig(connect=OFFBOARD_PORT, controller_folder=str(generated), mission="hover",
                           log=str(tmp_path / "takeover.tlog"), max_wall_s=200.0)
        s = Bridge(cfg, on_step=switch).run()
        exited = time.monotonic()
        pilot.close()
    print(f"\ntakeover: {s['result']}, failsafes {s['failsafes']}")
    kinds = [f["kind"] for f in s["failsafes"]]
    assert kinds == ["takeover", "disarmed"], kinds       # never a model mismatch
    assert s["result"] == "yielded"
    # PX4 switched when it accepted the pilot's command (its ACK to the station).
    switched = next(t for t in pilot.times["COMMAND_ACK"] if t > events["switch"])
    print(f"  yielded {events['yielded'] - switched:.3f} s after PX4's ACK of the switch")
    assert events["yielded"] - switched <= 0.5, (events, switched)
    # No request for OFFBOARD after the switch: PX4 never took a setpoint of ours again.
    modes = [c for c in s["commands"] if c["command"] == "MAV_CMD_DO_SET_MODE"]
    assert len(modes) == 1
    assert pilot.mode_change(switched, offboard=True) is None
    disarmed = next(t for t, hb in pilot.heartbeats
                    if t > events["land"] and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    print(f"  exited {exited - disarmed:.3f} s after the disarm")
    assert exited - disarmed <= 5.0


def test_a_companion_killed_mid_flight_leaves_px4_to_its_offboard_loss_failsafe(generated,
                                                                               tmp_path):
    """`apc bridge` killed with SIGKILL mid-mission: PX4 leaves OFFBOARD by its own failsafe
    (COM_OBL_RC_ACT) within its COM_OF_LOSS_T (1 s), plus one of its checks (1 s) when the
    decision waits for the next, plus 0.5 s, seen from a ground station; it then lands and
    disarms."""
    with Px4Sitl(ready_timeout_s=90.0, lock_timeout_s=900.0):
        station = Station(GCS_PORT)
        proc = subprocess.Popen([str(Path(sys.executable).with_name("apc")), "bridge",
                                 "--connect", OFFBOARD_PORT, "--controller-folder", str(generated),
                                 "--mission", "hover", "--no-plots"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            end = time.monotonic() + 90.0
            airborne = None
            while time.monotonic() < end:
                hb = station.heartbeats[-1][1] if station.heartbeats else None
                if hb is not None and px4_main_mode(hb.custom_mode) == OFFBOARD_MAIN_MODE \
                        and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                    airborne = airborne or time.monotonic()
                    if time.monotonic() - airborne > 15.0:
                        break
                time.sleep(0.05)
            assert airborne is not None, "the bridge never flew PX4 in OFFBOARD"
            killed = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
            deadline = killed + 30.0
            while station.mode_change(killed, offboard=False) is None and \
                    time.monotonic() < deadline:
                time.sleep(0.05)
            left = station.mode_change(killed, offboard=False)
            after = station.heartbeats[-1][1]
            # Then the pilot lands it (whatever COM_OBL_RC_ACT made of it without an RC).
            station.conn.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0,
                                               math.nan, math.nan, math.nan, 0)
            while time.monotonic() < killed + 60.0 and station.heartbeats[-1][1].base_mode \
                    & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
                time.sleep(0.2)
            disarmed = not station.heartbeats[-1][1].base_mode \
                & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            station.close()
    assert left is not None, "PX4 never left OFFBOARD"
    reports = [(round(t - killed, 3), m.get_type(), px4_main_mode(m.custom_mode))
               for t, m in station.modes if killed - 0.5 < t < killed + 3.0]
    print(f"\nlost companion: PX4 left OFFBOARD {left - killed:.2f} s after the kill, for main "
          f"mode {px4_main_mode(after.custom_mode)}; mode reports around it {reports}")
    # PX4 reports the loss at COM_OF_LOSS_T (a status report sent at once) and switches either
    # then or at its next failsafe check, a second later (measured 1.02-1.06 s and 2.00-2.06 s
    # over nine runs, with COM_OBL_RC_ACT 0 and 5 alike): the bound is PX4's, one check late.
    assert left - killed <= COM_OF_LOSS_T + PX4_CHECK_S + 0.5
    assert disarmed


def test_px4_roll_step_response_is_the_identified_one(generated, tmp_path):
    """`apc identify`'s flight and fit against PX4: its roll loop matches PX4's measured step
    response and the loop the design (and the mock, tests/test_identify.py) carry."""
    log = tmp_path / "excitation.tlog"
    with Px4Sitl(ready_timeout_s=90.0, lock_timeout_s=900.0):
        summary = fly_excitation(OFFBOARD_PORT, str(generated), str(log), Excitation())
    assert summary["result"] == "completed", summary["failsafes"]
    loop, facts = fit_attitude(read_flight(log), Excitation(), max_delay=1.0 / 30.0)
    identified, _ = load_identified(IDENTIFIED)
    print(f"\nPX4 roll loop: {loop}, step times {facts['step_times_s']}")
    for got, px4, ref in zip(loop.step_times(), PX4_STEP_TIMES, identified.step_times()):
        assert got == pytest.approx(px4, rel=0.10)
        assert got == pytest.approx(ref, rel=0.10)
    assert facts["rms_roll_rad"] < 0.006
