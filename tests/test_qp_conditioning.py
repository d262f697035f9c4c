"""P_N under OSQP as the generated C runs it: embedded mode 2, adaptive rho on a fixed
interval, set up at a typical parameter, warm start from the last iterate.

One OSQP workspace with :data:`apc_codegen.qp.problems.EMBEDDED_OSQP_SETTINGS` replays the
parameters θ = (x, d_f⁰, r_f⁰) of a reference closed loop in order, as the generated C would. Every
solved step is compared with DAQP on the same P_N through the applied input
u = K(x - x̄(0)) + ū(0). No timing is asserted. (The generated C, with its polishing, is
tested over the drone's closed loop in test_codegen.py.)
"""

import numpy as np
import osqp
import scipy.sparse as sp

from apc_codegen.qp import problems
from apc_codegen.qp.controller import solve_with_qpsolvers
from apc_codegen.sim.closed_loop import simulate
from apc_codegen.sim.scenarios import scenario


def _applied_input(art, qp, z, theta):
    pr = problems.decode(qp, z)
    return art.K @ (theta[:art.n] - pr["x"][0]) + pr["u"][0]


def _replay(art, sc):
    """``(solved, |u - u_daqp|)`` per step of the embedded-like replay of the closed loop."""
    res = simulate(art, sc, "apc")
    thetas = [np.r_[x, d, r] for x, d, r in
              zip(res.trajectory["x"], res.trajectory["d_f"], res.trajectory["r_f"])]
    qp = problems.p_n(art)
    q, l, u = qp.vectors(problems.typical_theta(art, qp))
    solver = osqp.OSQP()
    solver.setup(sp.triu(qp.P, format="csc"), q, qp.A, l, u, **problems.EMBEDDED_OSQP_SETTINGS)
    solved, du = [], []
    for theta in thetas:
        solver.update(**dict(zip("qlu", qp.vectors(theta))))
        out = solver.solve(raise_error=False)
        ok = out.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        solved.append(ok)
        exact = solve_with_qpsolvers(qp, theta, "daqp")
        du.append(np.max(np.abs(_applied_input(art, qp, out.x, theta)
                                - _applied_input(art, qp, exact, theta))) if ok else np.nan)
    return np.array(solved), np.array(du)


def test_embedded_settings_are_embeddable():
    """Mode 2 adapts rho only on a fixed iteration interval (it has no timer), never polishes."""
    s = problems.EMBEDDED_OSQP_SETTINGS
    assert s["adaptive_rho"] == 1 and s["adaptive_rho_interval"] > 0
    assert s["polishing"] is False and s["warm_starting"]


def test_typical_theta_is_a_quarter_of_each_half_range(paper_design, drone_design):
    for design in (paper_design, drone_design):
        art = design.artifact()
        qp = problems.p_n(art)
        theta = problems.typical_theta(art, qp)
        E = np.eye(art.n)
        half = 0.5 * (art.X.support_lp(E) + art.X.support_lp(-E))
        np.testing.assert_allclose(theta[qp.theta_parts["x"]], 0.25 * half, rtol=1e-9)
        assert np.all(theta > 0)


def test_paper_fig7_every_step_solved_and_accurate(paper_design):
    art = paper_design.artifact()
    solved, du = _replay(art, scenario("paper-fig7", art))
    assert solved.all()
    assert np.nanmax(du) <= 1e-4

