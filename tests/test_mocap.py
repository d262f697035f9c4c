"""Motion capture (firmware_bridge/mocap.py): the source specs, SIH's ground truth in a local
frame, the simulated lab system made of it, the lab systems' frames, ODOMETRY and the tilt
correction."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from firmware_bridge.mocap import (
    EARTH_RADIUS,
    GroundTruth,
    LabMocap,
    MocapSpec,
    Pose,
    SimulatedMocap,
    TiltCorrection,
    lab_pose_to_ned,
    odometry_message,
)

ROOT = Path(__file__).resolve().parents[1]


def _hil(lat_e7: int, lon_e7: int, alt_mm: int, q=(1.0, 0.0, 0.0, 0.0), v_cm=(0, 0, 0)):
    return SimpleNamespace(lat=lat_e7, lon=lon_e7, alt=alt_mm, attitude_quaternion=list(q),
                           vx=v_cm[0], vy=v_cm[1], vz=v_cm[2])


@pytest.mark.parametrize("text, fragment", [
    ("bogus", "unknown source 'bogus'"),
    ("sih:noise=abc", "noise='abc' is not a number"),
    ("sih:rate=0", "rate=0 is outside"),
    ("sih:dropout=1", "dropout=1 is outside"),
    ("sih:host=x", "'host=x' is not one of"),
    ("vicon:host=10.0.0.2", "body=NAME is required"),
    ("vicon:body=cf,frame=xyz", "frame='xyz' is not one of"),
    ("optitrack:body=cf,origin=1/2", "is not LAT/LON/ALT"),
    ("optitrack:body=cf,origin=95/2/3", "is not a position on Earth"),
])
def test_a_bad_mocap_source_is_named_with_what_is_wrong(text, fragment):
    with pytest.raises(ValueError, match="--mocap") as exc:
        MocapSpec.parse(text)
    assert fragment in str(exc.value)


def test_mocap_specs_take_their_defaults_and_keys():
    s = MocapSpec.parse("sih")
    assert (s.kind, s.rate, s.noise, s.latency, s.dropout, s.seed) == \
        ("sih", 100.0, 0.0005, 0.005, 0.0, 0)
    s = MocapSpec.parse("sih:noise=0.001,seed=7,latency=0,origin=47.1/8.2/400")
    assert (s.noise, s.seed, s.latency, s.origin) == (0.001, 7, 0.0, (47.1, 8.2, 400.0))
    v = MocapSpec.parse("vicon:host=192.168.1.5,body=drone1")
    assert (v.kind, v.host, v.body, v.frame, v.origin) == \
        ("vicon", "192.168.1.5", "drone1", "nwu", None)
    # The filter's noise: a lab system's own; SIH's quantum (uniform: q / sqrt 12) with the
    # added noise, per axis (north 1.1 cm, east 0.75 cm, altitude 1 mm).
    assert v.position_noise() == (0.0005,) * 3
    n, e, d = MocapSpec.parse("sih:noise=0").position_noise()
    assert n == pytest.approx(0.0111 / math.sqrt(12), rel=0.01)
    assert e == pytest.approx(0.0075 / math.sqrt(12), rel=0.01)
    assert d == pytest.approx(0.001 / math.sqrt(12), rel=0.01)


def test_ground_truth_is_projected_about_its_first_sample():
    truth = GroundTruth()
    lat0, lon0 = 473977432, 85455942
    truth.feed(_hil(lat0, lon0, 489399), 0.0)
    s = truth.feed(_hil(lat0 + 9, lon0 - 13, 489399 + 1250, v_cm=(10, -20, 5)), 0.01)
    north = math.radians(9e-7) * EARTH_RADIUS
    east = -math.radians(13e-7) * EARTH_RADIUS * math.cos(math.radians(47.3977432))
    np.testing.assert_allclose(s.p, [north, east, -1.25], atol=1e-9)
    np.testing.assert_allclose(s.v, [0.1, -0.2, 0.05])
    assert truth.reference == pytest.approx((47.3977432, 8.5455942, 489.399))
    assert truth.count == 2
    assert truth.feed(_hil(lat0, lon0, 0, q=(math.nan, 0, 0, 0)), 0.02) is None


def test_the_simulated_mocap_decimates_delays_and_adds_seeded_noise():
    spec = MocapSpec.parse("sih:rate=50,noise=0.001,latency=0.02,seed=3")
    truth = GroundTruth((47.0, 8.0, 400.0))
    mocap = SimulatedMocap(spec, truth)
    frames = []
    for i in range(100):                                    # 1 s of truth at 100 Hz
        sample = truth.feed(_hil(470000000, 80000000, 401000), i * 0.01)
        mocap.frame(sample, 10.0 + i * 0.01)
        frames += mocap.poll(10.0 + i * 0.01)
    frames += mocap.poll(20.0)
    assert 48 <= len(frames) <= 51                           # 50 Hz kept of 100
    z = np.array([f.p[2] for f in frames])
    assert abs(z.mean() + 1.0) < 0.001 and 0.0005 < z.std() < 0.0015
    # Released only when their latency has passed.
    mocap2 = SimulatedMocap(spec, truth)
    mocap2.frame(truth.feed(_hil(470000000, 80000000, 401000), 0.0), 5.0)
    assert mocap2.poll(5.019) == [] and len(mocap2.poll(5.0201)) == 1
    again = SimulatedMocap(spec, GroundTruth((47.0, 8.0, 400.0)))
    for i in range(10):
        again.frame(truth.feed(_hil(470000000, 80000000, 401000), 0.0), 10.0 + i * 0.01)
    np.testing.assert_allclose([f.p for f in again.poll(20.0)], [f.p for f in frames[:5]])


def test_the_simulated_mocap_keeps_its_rate_when_samples_arrive_in_bursts():
    """Truth samples at 100 Hz received four at a time every 40 ms (a loaded host) are all
    frames of a 100 Hz system; samples at 250 Hz make 100 Hz frames."""
    truth = GroundTruth((47.0, 8.0, 400.0))
    spec = MocapSpec.parse("sih:latency=0")
    bursts = SimulatedMocap(spec, truth)
    for i in range(400):                                    # 4 s, received in bursts
        bursts.frame(truth.feed(_hil(470000000, 80000000, 400000), 0.0), 0.04 * (i // 4))
    assert len(bursts.poll(100.0)) >= 395
    fast = SimulatedMocap(spec, truth)
    for i in range(1000):                                   # 4 s at 250 Hz
        fast.frame(truth.feed(_hil(470000000, 80000000, 400000), 0.0), 0.004 * i)
    assert 395 <= len(fast.poll(100.0)) <= 405


def test_the_simulated_mocap_loses_the_frames_it_is_told_to():
    truth = GroundTruth((47.0, 8.0, 400.0))
    mocap = SimulatedMocap(MocapSpec.parse("sih:dropout=0.3,seed=1,latency=0"), truth)
    for i in range(2000):
        mocap.frame(truth.feed(_hil(470000000, 80000000, 400000), 0.0), i * 0.01)
    got = len(mocap.poll(100.0))
    assert got + mocap.dropped == 2000 and 0.25 < mocap.dropped / 2000 < 0.35


@pytest.mark.parametrize("frame", ["nwu", "enu", "ned"])
def test_lab_frames_become_ned_with_a_forward_right_down_body(frame):
    """A vehicle 1 m north, 2 m east and 3 m up, rolled 0.2 rad right and yawed 0.5 rad
    towards east, as each world frame reports it."""
    roll, yaw = 0.2, 0.5
    q_ned = Rotation.from_euler("ZYX", [yaw, 0.0, roll])
    if frame == "ned":
        p, rot = (1.0, 2.0, -3.0), q_ned
    elif frame == "nwu":
        flip = Rotation.from_rotvec([math.pi, 0, 0])
        p, rot = (1.0, -2.0, 3.0), flip * q_ned * flip
    else:                                                   # enu world, forward-left-up body
        M = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        D = np.diag([1.0, -1.0, -1.0])
        p, rot = (2.0, 1.0, 3.0), Rotation.from_matrix(M.T @ q_ned.as_matrix() @ D)
    x, y, z, w = rot.as_quat()
    pn, qn = lab_pose_to_ned(frame, p, (w, x, y, z))
    np.testing.assert_allclose(pn, [1.0, 2.0, -3.0], atol=1e-12)
    r, pitch, ya = Pose(0.0, pn, qn).euler
    assert (r, pitch, ya) == pytest.approx((roll, 0.0, yaw), abs=1e-9)


def test_odometry_is_what_px4s_ekf2_fuses():
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
    pose = Pose(12.345678, np.array([1.0, -2.0, -0.5]), np.array([1.0, 0.0, 0.0, 0.0]))
    msg = odometry_message(mav, pose)
    back = mav.decode(bytearray(msg.pack(mav)))
    assert back.time_usec == 12345678
    assert back.frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert back.child_frame_id == mavlink.MAV_FRAME_BODY_FRD     # else PX4 drops the velocity
    assert back.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
    assert (back.x, back.y, back.z) == pytest.approx((1.0, -2.0, -0.5))
    assert all(math.isnan(v) for v in (back.vx, back.vy, back.vz, back.pose_covariance[0]))


def test_the_tilt_correction_low_passes_the_autopilots_error_and_clips_it():
    tilt = TiltCorrection(tau=0.3, limit=0.05)
    assert np.all(tilt.offset == 0.0)
    true = Pose(0.0, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))
    for i in range(300):                                    # 3 s of a 0.02 rad roll error
        tilt.update(0.02, -0.01, true, i * 0.01)
    assert tilt.offset == pytest.approx([0.02, -0.01], abs=1e-4)
    tilt.update(0.5, 0.0, true, 3.01)                       # a jump is followed, slowly
    assert 0.02 < tilt.offset[0] <= 0.05
    for i in range(300):
        tilt.update(0.5, 0.0, true, 3.02 + i * 0.01)
    assert tilt.offset[0] == pytest.approx(0.05)            # ... and never beyond the limit


class _FakeSystem:
    """What motioncapture.connect returns: frames with the bodies given."""

    def __init__(self, bodies):
        self.bodies, self.frames = bodies, 0

    def waitForNextFrame(self):                             # noqa: N802 (the package's name)
        time.sleep(0.002)
        self.frames += 1

    @property
    def rigidBodies(self):                                  # noqa: N802
        return self.bodies


def _body(position, q):
    rot = SimpleNamespace(w=q[0], x=q[1], y=q[2], z=q[3])
    return SimpleNamespace(position=np.array(position, float), rotation=rot)


def fake_drone(kind, config):
    """``connect`` of a system that sees "drone" and "other" (run in the reader process)."""
    return _FakeSystem({"drone": _body((1.0, -2.0, 3.0), (1.0, 0.0, 0.0, 0.0)),
                        "other": _body((9.0, 9.0, 9.0), (1.0, 0.0, 0.0, 0.0))})


def fake_empty(kind, config):
    return _FakeSystem({})


def fake_refusing(kind, config):
    raise RuntimeError(f"Error connecting QTM on address: {config['hostname']}:22222")


def _poll_until(lab, pred, limit=20.0):
    """Poll ``lab`` until ``pred(poses so far)`` or the limit; the poses."""
    poses, end = [], time.monotonic() + limit
    while not pred(poses, lab) and time.monotonic() < end:
        poses += lab.poll(time.monotonic())
        time.sleep(0.01)
    return poses


def test_a_lab_system_delivers_the_named_bodys_pose_in_ned():
    lab = LabMocap(MocapSpec.parse("vicon:body=drone,rate=1000"),
                   connect="tests.test_mocap:fake_drone")
    try:
        poses = _poll_until(lab, lambda p, _: len(p) >= 5)
    finally:
        lab.close()
    assert len(poses) >= 5 and lab.error is None
    np.testing.assert_allclose(poses[-1].p, [1.0, 2.0, -3.0])      # nwu -> ned
    assert all(0 < time.monotonic() - p.t < 30 for p in poses)    # the bridge's clock


def test_a_lab_system_without_the_body_or_the_package_says_why():
    lab = LabMocap(MocapSpec.parse("qualisys:body=drone"), connect="tests.test_mocap:fake_empty")
    _poll_until(lab, lambda _, lab: lab.error is not None)
    lab.close()
    assert "no rigid body 'drone'" in lab.error
    lab = LabMocap(MocapSpec.parse("qualisys:host=10.1.2.3,body=drone"),
                   connect="tests.test_mocap:fake_refusing")
    _poll_until(lab, lambda _, lab: lab.error is not None)
    lab.close()
    assert lab.error == "qualisys at 10.1.2.3: Error connecting QTM on address: 10.1.2.3:22222"


def test_a_lab_reader_that_blocks_in_the_package_is_stopped_without_harm():
    """VRPN's reader blocks in waitForNextFrame with no server; closing stops its process,
    and this process exits normally (in the reader's own process the package aborts)."""
    code = ("from firmware_bridge.mocap import LabMocap, MocapSpec; import time; "
            "l = LabMocap(MocapSpec.parse('vrpn:host=127.0.0.1,body=x')); time.sleep(1.0); "
            "l.poll(time.monotonic()); l.close(); print('closed', l.error)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "closed None"
