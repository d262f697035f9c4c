"""The reference controller and closed loop: the paper's claims, measured."""

import json

import numpy as np
import pytest

from apc_codegen.cli import main
from apc_codegen.design.polytope import Polytope
from apc_codegen.design.saturation import InputSaturation
from apc_codegen.qp import problems
from apc_codegen.qp.controller import ApcController, _observer_step, solve_with_qpsolvers
from apc_codegen.sim.closed_loop import simulate
from apc_codegen.sim.scenarios import scenario
from tests.conftest import DESIGNS


@pytest.fixture(scope="module")
def art(paper_design):
    return paper_design.artifact()


@pytest.fixture(scope="module")
def fig7(art):
    return simulate(art, scenario("paper-fig7", art), "apc")


def test_fig7_constraints_and_feasibility(art, fig7):
    m = fig7.metrics(art)
    assert m["max_constraint_violation"] <= 1e-6
    assert m["infeasible_steps"] == 0 and m["fallback_steps"] == 0
    assert all(i.status["p_n"] == "solved" for i in fig7.infos)


def test_fig7_offset_free_in_the_second_phase(art, fig7):
    x, u = np.asarray(fig7.trajectory["x"]), np.asarray(fig7.trajectory["u"])
    r = np.array([-1.0, 1.0])
    assert np.linalg.norm(art.C @ x[39] - r) <= 1e-3
    F, G = problems.steady_map(art)
    u_steady = (F @ np.array([-0.4, -0.4]) + G @ r)[art.n:]
    np.testing.assert_allclose(u[39], u_steady, atol=1e-3)


def test_fig7_converges_to_the_reachable_reference_in_the_third_phase(art, fig7):
    m = fig7.metrics(art)
    assert m["distance_to_rf0_final"] <= 1e-3
    rf0 = np.asarray(m["rf0_final"])
    assert np.linalg.norm(rf0 - np.array([-1.0, 1.0])) > 0.05   # r lies outside Y_s(d)


def test_fig7_overshoots_from_the_bad_initial_estimate_but_stays_safe(art, fig7):
    x = np.asarray(fig7.trajectory["x"])
    d_hat = np.asarray(fig7.trajectory["d_hat"])
    assert np.linalg.norm(d_hat[0] - np.array([0.0, 0.8])) > 4       # z(0) is far off
    assert np.max(np.abs(x[:10, 1] - 0.5)) > 0.5                     # overshoot in k < 10
    assert np.all(x @ art.X.A.T <= art.X.b + 1e-9)


def test_reference_controller_agrees_with_daqp_on_every_qp(art):
    ctrl = ApcController(art, z0=[5.0, -5.0])
    worst = {name: 0.0 for name in ctrl.solvers}
    for name, solver in ctrl.solvers.items():
        solve = solver.solve

        def checked(theta, warm=None, _solve=solve, _name=name):
            res = _solve(theta, warm)
            ref = solve_with_qpsolvers(ctrl.qps[_name], theta, "daqp")
            worst[_name] = max(worst[_name], float(np.max(np.abs(res.z - ref))))
            return res
        solver.solve = checked
    sc = scenario("paper-fig7", art)
    x = sc.x0.copy()
    for k in range(sc.steps):
        u = ctrl.step(x, sc.r[k]).u
        x = art.A @ x + art.B @ u + art.Bd @ sc.d[k]
    assert all(v <= 1e-7 for v in worst.values()), worst


def test_forced_qp_failure_falls_back_to_the_shifted_solution_safely(art):
    """Iteration cap 1 after the first step: every step uses (A.1), no constraint breaks."""
    ctrl = ApcController(art, z0=[5.0, -5.0])
    sc = scenario("paper-fig7", art)
    x = sc.x0.copy()
    for k in range(40):
        info = ctrl.step(x, sc.r[k])
        if k == 0:
            ctrl.solvers["p_n"].solver.update_settings(max_iter=1)
        else:
            assert info.fallback and info.status["p_n"] != "solved"
        assert np.all(art.U.A @ info.u <= art.U.b + 1e-9)
        x = art.A @ x + art.B @ info.u + art.Bd @ sc.d[k]
        assert np.all(art.X.A @ x <= art.X.b + 1e-9)


def test_conventional_loses_feasibility_where_apc_does_not(art):
    sc = scenario("feasibility-stress", art)
    # Assumption 3 holds for the true d: d ∈ D_1 and |Δd| inside D_2 at every step.
    assert all(art.D1.contains(d, 1e-12) for d in sc.d)
    assert all(art.D2.contains(dd, 1e-12) for dd in np.diff(sc.d, axis=0))
    conv = simulate(art, sc, "conventional").metrics(art)
    apc = simulate(art, sc, "apc").metrics(art)
    assert conv["infeasible_steps"] > 0
    assert apc["infeasible_steps"] == 0 and apc["fallback_steps"] == 0
    assert apc["max_constraint_violation"] <= 1e-6


@pytest.mark.parametrize("design,name", [
    ("paper_design", "estimate-ramp"), ("paper_design", "estimate-steps"),
    ("paper_design", "edge-of-reach"), ("drone_design", "edge-of-reach")])
def test_with_the_strict_target_a_moving_estimate_costs_feasibility(design, name, request):
    """The scenarios of an exact d̂(0) with the vehicle at rest on target: the classical
    strict-target MPC becomes infeasible where APC never does (docs/controllers.md has the
    tracking peer's figures). Assumption 3 holds for the true d in every scenario. (On the
    drone, Y_s(d) is the whole position box for every d that U_s can hold, so only the edge
    of X_s makes the strict target fail; its ramps at the D_2 rate stay feasible.)"""
    a = request.getfixturevalue(design).artifact()
    sc = scenario(name, a)
    assert all(a.D1.contains(d, 1e-9) for d in sc.d)
    assert all(a.D2.contains(dd, 1e-9) for dd in np.diff(sc.d, axis=0))
    apc = simulate(a, sc, "apc").metrics(a)
    conv = simulate(a, sc, "conventional").metrics(a)
    assert apc["infeasible_steps"] == 0 and apc["fallback_steps"] == 0
    assert apc["max_constraint_violation"] <= 1e-6
    assert conv["infeasible_steps"] > 0, conv


def test_zero_estimate_keeps_an_offset_where_apc_has_none(art, fig7):
    zero = simulate(art, scenario("paper-fig7", art), "zero-estimate")
    y39 = art.C @ np.asarray(zero.trajectory["x"])[39]
    assert np.linalg.norm(y39 - np.array([-1.0, 1.0])) > 0.05
    assert zero.metrics(art)["max_constraint_violation"] <= 1e-6


def test_cli_sim_json(capsys):
    assert main(["sim", str(DESIGNS / "paper_example.toml"), "--scenario", "paper-fig7",
                 "--controller", "conventional", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("scenario", "controller", "steps", "infeasible_steps", "fallback_steps",
                "max_constraint_violation", "tracking_error_final", "distance_to_rf0_final"):
        assert key in out
    assert out["steps"] == 61 and out["controller"] == "conventional"
    assert set(out["trajectory"]) == {"k", "x", "u", "r", "d", "d_hat", "d_f", "r_f"}
    assert len(out["trajectory"]["x"]) == 61


def test_cli_sim_bad_names_exit_2_with_the_valid_ones(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", str(DESIGNS / "paper_example.toml"), "--scenario", "nope"])
    assert exc.value.code == 2
    assert "paper-fig7" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["sim", str(DESIGNS / "paper_example.toml"), "--scenario", "paper-fig7",
              "--controller", "pid"])
    assert exc.value.code == 2


def test_cli_sim_refuses_an_uncertified_design_unless_forced(tmp_path, capsys):
    text = (DESIGNS / "paper_example.toml").read_text().replace(
        "U  = { lower = [-6.0, -6.0], upper = [8.0, 8.0] }",
        "U  = { lower = [-5.0, -4.0], upper = [5.0, 5.0] }")
    path = tmp_path / "weak.toml"
    path.write_text(text)
    assert main(["sim", str(path), "--scenario", "paper-fig7"]) == 3
    assert "does not certify" in capsys.readouterr().err
    assert main(["sim", str(path), "--scenario", "paper-fig7", "--force", "--json"]) == 0
    cap = capsys.readouterr()
    assert "UNCERTIFIED" in cap.err and json.loads(cap.out)["certified"] is False


def test_input_saturation_of_a_box_and_of_a_polytope():
    box = InputSaturation(Polytope.box([-0.35, -0.4], [0.35, 0.7]))
    assert box.is_box
    np.testing.assert_array_equal(box.box[0], [-0.35, -0.4])
    u, sat, excess = box.apply([0.1, -0.2])
    assert not sat and excess == 0.0 and np.array_equal(u, [0.1, -0.2])
    u, sat, excess = box.apply([2.9, -0.2])                 # the roll of the bad flight
    assert sat and excess == pytest.approx(2.55) and np.array_equal(u, [0.35, -0.2])
    u, sat, excess = box.apply([-1.8, 1.0])
    assert sat and excess == pytest.approx(1.45) and np.array_equal(u, [-0.35, 0.7])
    u, sat, excess = box.apply([np.nan, 0.2])
    assert sat and excess >= 1e30 and np.array_equal(u, [0.0, 0.2])
    # A polytope (the corner u1 + u2 > 1 cut off): u scaled towards the origin into U.
    poly = InputSaturation(Polytope.from_halfspaces(
        [[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1]], [1, 1, 1, 1, 1]))
    assert not poly.is_box
    u, sat, excess = poly.apply([2.0, 2.0])
    np.testing.assert_allclose(u, [0.5, 0.5])
    assert sat and excess == pytest.approx(3 / np.sqrt(2))   # distance to u1 + u2 <= 1
    u, sat, excess = poly.apply([0.2, 0.3])
    assert not sat and excess == 0.0 and np.array_equal(u, [0.2, 0.3])


def test_reference_saturates_the_fallback_far_from_the_model(art):
    """Iteration cap 1 and a state 15 off the model: the fallback's control law leaves U, the
    input applied is saturated into U, and the DOB is updated with that applied input."""
    ctrl = ApcController(art, z0=[5.0, -5.0])
    sc = scenario("paper-fig7", art)
    x = sc.x0.copy()
    saturated = []
    for k in range(20):
        if k == 10:
            x = x + np.array([15.0, 15.0])
        z = ctrl.z.copy()
        info = ctrl.step(x, sc.r[k])
        if k == 0:
            ctrl.solvers["p_n"].solver.update_settings(max_iter=1)
        else:
            assert info.fallback
        assert np.all(art.U.A @ info.u <= art.U.b)
        assert info.input_excess == pytest.approx(
            max(0.0, float(np.max(art.U.A @ info.u_unsat - art.U.b))), abs=1e-12)
        assert info.saturated == (info.input_excess > 0)
        np.testing.assert_allclose(ctrl.z, _observer_step(art, z, x, info.u), atol=1e-12)
        saturated.append(info.saturated)
        x = art.A @ x + art.B @ info.u + art.Bd @ sc.d[k]
    assert not any(saturated[:10]) and all(saturated[10:])
