"""P_N under OSQP in embedded mode: rho fixed, no polishing, warm start from the last iterate.

One OSQP workspace with :data:`apc_codegen.qp.EMBEDDED_OSQP_SETTINGS` replays the parameters
θ = (x, d_f⁰, r_f⁰) of a reference closed loop in order, as the generated C would. Every
solved step is compared with DAQP on the same P_N through the applied input
u = K(x - x̄(0)) + ū(0). No timing is asserted.
"""

from dataclasses import replace

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from apc_codegen import qp as Q
from apc_codegen.controller import solve_with_qpsolvers
from apc_codegen.sim import scenario, simulate


def _applied_input(art, qp, z, theta):
    pr = Q.decode(qp, z)
    return art.K @ (theta[:art.n] - pr["x"][0]) + pr["u"][0]


def _replay(art, sc):
    """``(solved, |u - u_daqp|)`` per step of the embedded-like replay of the closed loop."""
    res = simulate(art, sc, "apc")
    thetas = [np.r_[x, d, r] for x, d, r in
              zip(res.trajectory["x"], res.trajectory["d_f"], res.trajectory["r_f"])]
    qp = Q.p_n(art)
    q, l, u = qp.vectors(np.zeros(qp.n_theta))
    solver = osqp.OSQP()
    solver.setup(sp.triu(qp.P, format="csc"), q, qp.A, l, u, **Q.EMBEDDED_OSQP_SETTINGS)
    solved, du = [], []
    for theta in thetas:
        solver.update(**dict(zip("qlu", qp.vectors(theta))))
        out = solver.solve(raise_error=False)
        ok = out.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        solved.append(ok)
        if ok:
            exact = solve_with_qpsolvers(qp, theta, "daqp")
            du.append(np.max(np.abs(_applied_input(art, qp, out.x, theta)
                                    - _applied_input(art, qp, exact, theta))))
        else:
            du.append(np.nan)
    return np.array(solved), np.array(du)


def _window(sc, steps):
    return replace(sc, d=sc.d[:steps], r=sc.r[:steps])


def test_embedded_settings_are_embeddable():
    s = Q.EMBEDDED_OSQP_SETTINGS
    assert s["adaptive_rho"] is False and s["polishing"] is False and s["warm_starting"]
    assert s["max_iter"] <= 4000


def test_paper_fig7_every_step_solved_and_accurate(paper_design):
    art = paper_design.artifact()
    solved, du = _replay(art, scenario("paper-fig7", art))
    assert solved.all()
    assert np.nanmax(du) <= 1e-4


@pytest.fixture(scope="module")
def drone_replay(drone_design):
    art = drone_design.artifact()
    # Two reference jumps (k = 150, 300) of drone-random; the reference changes every 150 steps.
    return _replay(art, _window(scenario("drone-random", art), 320))


def test_drone_steps_away_from_reference_jumps_are_solved_and_accurate(drone_replay):
    solved, du = drone_replay
    k = np.arange(len(solved))
    calm = (k % 150) >= 10
    assert solved[calm].all()
    assert np.nanmax(du[calm]) <= 1e-4
    assert np.nanmax(du) <= 1e-4          # whatever is reported solved is accurate
