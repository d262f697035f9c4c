"""The hold loop's margins (apc_codegen.design.margins) describe the controller that runs.

The analytic loop gain is checked against the Python reference controller itself: closed on
the linear model around a steady state, with a small sinusoid added at one plant input and the
vehicle's predicted states run on the controller's commands (as the bridge does), the
controller's answer at that frequency must be the one the loop gain predicts.
"""

from __future__ import annotations

import numpy as np
import pytest

from apc_codegen.design.margins import (
    closed_loop_matrix,
    hold_loop_margins,
    loop_gain,
    predicted_states,
    sample_time,
)
from apc_codegen.qp.controller import ApcController


def measured_loop_gain(art, j: int, f: float, amplitude: float, settle: int,
                       periods: int, late: int = 0) -> complex:
    """-U_j / W_j at ``f`` [Hz at the design's sample time], W_j = u_j + δ the plant input;
    the measured states reach the controller ``late`` steps late."""
    ts = sample_time(art)
    pred = predicted_states(art)
    ctrl = ApcController(art)
    x, x_pred = np.zeros(art.n), np.zeros(art.n)
    per = 1.0 / (f * ts)
    steps = settle + int(round(periods * per))
    u_j, delta = np.zeros(steps), np.zeros(steps)
    history = [x.copy()] * (late + 1)
    for k in range(steps):
        seen = history[0].copy()
        seen[pred] = x_pred[pred]
        u = ctrl.step(seen, np.zeros(art.p)).u
        assert not ctrl.fallbacks
        w = u.copy()
        delta[k] = amplitude * np.sin(2 * np.pi * f * ts * k)
        w[j] += delta[k]
        x = art.A @ x + art.B @ w                  # the plant gets u plus the probe
        history = history[1:] + [x.copy()]
        x_pred = art.A @ x_pred + art.B @ u        # the prediction, the commands only
        u_j[k] = u[j]
    k = np.arange(settle, steps)
    basis = np.exp(-2j * np.pi * f * ts * k)
    T = (u_j[k] @ basis) / (delta[k] @ basis)      # U_j / Δ = -L / (1 + L)
    return -T / (1.0 + T)


@pytest.mark.parametrize("design, j, f, late", [("drone", 0, 1.5, 0), ("drone", 0, 0.3, 0),
                                                ("drone", 1, 2.0, 0), ("drone", 0, 1.2, 1),
                                                ("paper", 0, 0.1, 0), ("paper", 1, 0.25, 0)])
def test_the_loop_gain_is_the_reference_controllers(design, j, f, late, request):
    art = request.getfixturevalue(f"{design}_design").artifact()
    # The probe stays small: x - x_s inside S_K and u inside Ū, so no constraint is active.
    amplitude = 2e-3 if design == "drone" else 1e-2
    measured = measured_loop_gain(art, j, f, amplitude, settle=300, periods=12, late=late)
    analytic = loop_gain(art.A, art.B, art.Bd, art.C, art.K, art.L, predicted_states(art),
                         np.array([f]), sample_time(art), j, late=late)[0]
    assert abs(measured - analytic) <= 1e-6 * abs(analytic), (measured, analytic)


def test_the_drone_lateral_loop_is_the_sensitive_one(drone_design):
    lateral, vertical = hold_loop_margins(drone_design.artifact())
    assert (lateral.input, vertical.input) == ("roll_cmd", "thrust_dev")
    for m in (lateral, vertical):
        assert m.phase_margin_deg > 0 and m.gain_margin_db > 0      # stable, with margins
        # at the phase crossover |1 + L| = 1 - |L|, so M_s is at least 1 / (1 - |L|)
        assert m.peak_sensitivity >= 1.0 / (1.0 - 10 ** (-m.gain_margin_db / 20)) - 1e-6
    # The roll loop, through the attitude lag, is the one that peaks (the wobble PX4 shows).
    assert lateral.peak_sensitivity > vertical.peak_sensitivity
    assert 0.5 < lateral.peak_hz < 3.0


@pytest.mark.parametrize("design", ["drone", "paper"])
def test_the_nominal_closed_loop_separates_into_k_and_the_observer(design, request):
    """On the model itself the hold loop's modes are A + B K's and the observer's I - L B_d
    (eq. 4's error dynamics), plus the predicted states' copy of the attitude modes."""
    art = request.getfixturevalue(f"{design}_design").artifact()
    pred = predicted_states(art)
    modes = np.linalg.eigvals(closed_loop_matrix(art.A, art.B, art.Bd, art.C, art.K, art.L,
                                                 pred))
    for want in np.r_[np.linalg.eigvals(art.A + art.B @ art.K),
                      np.linalg.eigvals(np.eye(art.nd) - art.L @ art.Bd)]:
        assert np.min(np.abs(modes - want)) < 1e-6, (want, modes)
    assert len(modes) == art.n + len(pred) + art.nd
