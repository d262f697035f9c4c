"""The bridge's position/velocity filter on the mock's physics with PX4-like velocity noise."""

import math

import numpy as np
import pytest

from firmware_bridge.estimator import FilterConfig, KinematicFilter
from firmware_bridge.mock.physics import Quadrotor, VehicleParams


def _flight(seed: int = 2, seconds: float = 20.0):
    """The mock's quadrotor rolling ±0.1 rad every 2 s at hover thrust; samples at 50 Hz of
    (t, p, v_true, v_noisy, att, thrust ratio), with the velocity noise PX4 SIH's EKF shows
    (0.3 m/s white) and 5 mm on the position."""
    rng = np.random.default_rng(seed)
    prm = VehicleParams()
    quad = Quadrotor(prm, position=(0.0, 0.0, -1.6))
    quad.contact = False
    out = []
    for k in range(int(seconds * 50)):
        roll = 0.1 if (k // 100) % 2 else -0.1
        ratio = 1.0 / math.cos(roll)                          # holds the altitude
        quad.set_command(roll, 0.0, 0.0, prm.throttle_for(ratio * prm.mass * prm.g))
        quad.step(0.02)
        out.append((quad.t, quad.p + rng.normal(0, 0.005, 3), quad.v.copy(),
                    quad.v + rng.normal(0, 0.3, 3), quad.att.copy(), ratio))
    return out


def test_filter_removes_most_of_the_velocity_noise():
    kf = KinematicFilter(FilterConfig(), g=9.8)
    raw, filtered = [], []
    for k, (t, p, v, v_noisy, att, ratio) in enumerate(_flight()):
        kf.update(t, p, v_noisy, att, ratio)
        if k > 100:                                            # after 2 s
            raw.append(v_noisy - v)
            filtered.append(kf.x[:, 1] - v)
    raw, filtered = np.array(raw), np.array(filtered)
    assert np.std(raw[:, 1]) == pytest.approx(0.3, rel=0.1)
    assert np.std(filtered[:, 1]) < 0.25 * np.std(raw[:, 1])
    # and what the DOB reads, the one-step change, is smoother still
    assert np.std(np.diff(filtered[:, 1])) < 0.05 * np.std(np.diff(raw[:, 1]))


def test_prediction_to_the_step_uses_the_specific_force():
    kf = KinematicFilter(FilterConfig(max_lead_s=0.05), g=9.8)
    kf.update(1.0, (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0), 0.0)   # free fall
    p, v, lead = kf.at(1.02)
    assert lead == pytest.approx(0.02)
    np.testing.assert_allclose(v, [0.0, 1.0, 9.8 * 0.02])
    np.testing.assert_allclose(p, [0.0, 0.02, -1.0 + 9.8 * 0.02 ** 2 / 2])
    assert kf.at(2.0)[2] == 0.05                                # the lead is bounded
    assert kf.at(0.5)[2] == 0.0


def test_repeated_old_and_non_finite_samples_are_ignored():
    kf = KinematicFilter()
    kf.update(1.0, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    before = kf.x.copy()
    kf.update(1.0, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    kf.update(0.5, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    kf.update(1.1, (math.nan, 9.0, 9.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0)
    np.testing.assert_array_equal(kf.x, before)
    with pytest.raises(ValueError):
        FilterConfig(velocity_noise=0.0)
