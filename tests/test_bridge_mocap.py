"""The bridge as the mocap rig's companion computer, against the mocked vehicle in real time
on loopback: it asks for the ground truth (the mock streams it as PX4 SIH does), forwards the
simulated mocap's poses as ODOMETRY, gives the autopilot the frame's origin, flies on the
poses and reports the flight on the truth."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from pymavlink import mavutil

from firmware_bridge.bridge import Bridge, BridgeConfig
from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
from firmware_bridge.records import truth_path

LOOPBACK = "127.0.0.1"


@pytest.fixture(scope="module")
def generated(drone_daqp):
    return drone_daqp


def _fly(generated, tmp_path, **config):
    log = tmp_path / "rig.tlog"
    cfg = BridgeConfig(connect=f"udpin:{LOOPBACK}:0", controller_folder=str(generated),
                       mission="hover",
                       duration_scale=0.25, log=str(log), max_wall_s=90.0, **config)
    bridge = Bridge(cfg)
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=bridge.address))
    stop = threading.Event()
    thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        summary = bridge.run()
    finally:
        stop.set()
        thread.join(timeout=5)
        vehicle.close()
    return summary, bridge, vehicle, log


def _sent(log, kind: str) -> list:
    conn = mavutil.mavlink_connection(str(log))
    out = []
    while (msg := conn.recv_match(blocking=False)) is not None:
        if msg.get_type() == kind and msg.get_srcSystem() == 255:
            out.append(msg)
    conn.close()
    return out


def test_the_bridge_flies_on_mocap_poses_and_reports_on_the_truth(generated, tmp_path):
    s, bridge, vehicle, log = _fly(generated, tmp_path, mocap="sih:seed=2,noise=0.001")
    assert s["result"] == "completed", s["failsafes"]
    assert s["fallback_steps"] == 0 and s["max_constraint_violation"] == 0.0
    # Every pose went to the autopilot as ODOMETRY: a frame of each truth sample (the mock
    # streams it at the mocap's 100 Hz; the last few may still be in the latency's queue).
    odometry = _sent(log, "ODOMETRY")
    flight_s = s["steps"] / 30.0
    truths = s["received"]["HIL_STATE_QUATERNION"]
    assert 0.97 * truths <= len(odometry) <= truths and truths > 50 * flight_s
    assert {m.frame_id for m in odometry} == {1} and {m.estimator_type for m in odometry} == {2}
    stamps = np.array([m.time_usec for m in odometry], float)
    assert np.all(np.diff(stamps) > 0)                        # capture times, in order
    origin = _sent(log, "SET_GPS_GLOBAL_ORIGIN")
    assert 1 <= len(origin) <= 3 and origin[0].latitude == 473977432
    assert s["received"]["HIL_STATE_QUATERNION"] > 50 * flight_s
    # The state was the poses': its position within the mocap's noise of the truth.
    a = bridge.steps.arrays()
    err = s["estimation_error"]
    assert err["steps"] > 100 and max(err["rms"][:2]) < 0.01
    assert np.nanmax(np.abs(a["x_raw"][a["apc"] == 1, 0] - truth_path(a)[0][a["apc"] == 1])) \
        < 0.02
    hold = s["tracking_error_end_of_each_hold"][0]
    assert hold["truth"]["offset_last_10s_m"] < 0.05 and hold["estimate"] is not None
    assert abs(hold["truth"]["rms_second_half_m"] - hold["estimate"]["rms_second_half_m"]) < 0.01


def test_a_mocap_source_that_delivers_nothing_fails_before_arming(generated, tmp_path):
    """A lab system that cannot be reached: the flight fails in STREAMING, naming why, and
    nothing is armed."""
    s, bridge, vehicle, _ = _fly(generated, tmp_path, mocap="vrpn:host=127.0.0.1,body=nobody",
                                 mocap_wait_s=2.0)
    assert s["result"].startswith("failed")
    detail = s["failsafes"][-1]["detail"]
    assert "no pose from vrpn at 127.0.0.1" in detail or "motion capture" in detail
    assert s["failsafes"][-1]["phase"] == "STREAMING" and not vehicle.snapshot()["armed"]
