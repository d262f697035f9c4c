"""The parametric QPs: form, affine parameter maps, and the paper's lemmas on their solutions."""

import numpy as np
import pytest
import scipy.sparse as sp

from apc_codegen.design import sets as S
from apc_codegen.qp import problems
from apc_codegen.qp.controller import OsqpSolver, solve_with_qpsolvers


@pytest.fixture(scope="module")
def art(paper_design):
    return paper_design.artifact()


@pytest.fixture(scope="module")
def qps(art):
    return {"p_d": problems.p_d(art), "p_r": problems.p_r(art), "p_n": problems.p_n(art),
            "conventional": problems.conventional_mpc(art)}


@pytest.mark.parametrize("name", ["p_d", "p_r", "p_n", "conventional"])
def test_standard_form(qps, name):
    qp = qps[name]
    assert sp.isspmatrix_csc(qp.P) and sp.isspmatrix_csc(qp.A)
    P = qp.P.toarray()
    np.testing.assert_allclose(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-9
    assert qp.A.shape == (len(qp.u0), qp.n_var)
    # q, l, u are affine in θ: the map of a sum is the sum of the maps (minus one offset).
    rng = np.random.default_rng(0)
    t1, t2 = rng.normal(size=(2, qp.n_theta))
    for v1, v2, v12, v0 in zip(qp.vectors(t1), qp.vectors(t2), qp.vectors(t1 + t2),
                               qp.vectors(np.zeros(qp.n_theta))):
        np.testing.assert_allclose(v12, v1 + v2 - v0)


def test_p_n_has_no_equality_rows_and_the_expected_size(qps, art):
    qp = qps["p_n"]
    _, l, u = qp.vectors(np.zeros(qp.n_theta))
    assert not np.any(np.isclose(l, u))
    assert qp.n_var == art.m * art.N + art.n + art.nd + art.p


def test_p_d_is_the_projection_onto_D_s(qps, art):
    solver = OsqpSolver(qps["p_d"])
    inside = np.array([0.1, 0.2])
    np.testing.assert_allclose(solver.solve(inside).z, inside, atol=1e-8)
    far = np.array([3.5, -4.5])                      # the d̂(0) of Fig. 7
    d_f = solver.solve(far).z
    assert art.sets.D_s.contains(d_f, 1e-8) and not art.sets.D_s.contains(far)
    np.testing.assert_allclose(d_f, [0.9, -0.5], atol=1e-8)   # the box corner of D_s
    np.testing.assert_allclose(d_f, solve_with_qpsolvers(qps["p_d"], far), atol=1e-7)


def test_p_r_returns_r_inside_the_deoa_set_and_its_projection_outside(qps, art):
    solver = OsqpSolver(qps["p_r"])
    d = np.array([0.8, 0.8])
    Y = S.deoa_set(art.A, art.B, art.Bd, art.C, art.sets.X_s, art.sets.U_s, d)
    r_in = np.array([-0.5, 0.3])
    assert Y.contains(r_in)
    np.testing.assert_allclose(solver.solve(np.r_[d, r_in]).z, r_in, atol=1e-8)
    r_out = np.array([-1.0, 1.0])
    r_f = solver.solve(np.r_[d, r_out]).z
    assert Y.contains(r_f, 1e-7) and not Y.contains(r_out)
    # r_f is the closest point: no vertex of Y_s is closer to r than r_f.
    assert np.linalg.norm(r_f - r_out) <= np.min(np.linalg.norm(Y.vertices - r_out, axis=1))


def test_p_n_at_a_steady_state_returns_it(qps, art):
    """Lemmas 13/20: at x = x_s(d_f, r_f), the optimum is that steady IOSD, cost-free."""
    d_f, r_f = np.array([-0.4, -0.4]), np.array([-1.0, 1.0])
    F, G = problems.steady_map(art)
    xu = F @ d_f + G @ r_f
    theta = np.r_[xu[:art.n], d_f, r_f]
    z = OsqpSolver(qps["p_n"]).solve(theta).z
    pr = problems.decode(qps["p_n"], z)
    np.testing.assert_allclose(pr["d_s"], d_f, atol=1e-7)
    np.testing.assert_allclose(pr["y_s"], r_f, atol=1e-7)
    np.testing.assert_allclose(pr["x"][0], xu[:art.n], atol=1e-7)
    np.testing.assert_allclose(pr["u"][0], xu[art.n:], atol=1e-7)


def test_shifted_candidate_is_feasible(qps, art):
    """(A.1): the shifted solution is feasible at k+1 for every disturbance in D_1."""
    qp = qps["p_n"]
    theta = np.r_[[-2.0, 1.0], [0.9, -0.5], [0.0, 0.5]]
    z = OsqpSolver(qp).solve(theta).z
    pr = problems.decode(qp, z)
    z_next = problems.shift(qp, z, art.K_bar)
    u = art.K @ (theta[:2] - pr["x"][0]) + pr["u"][0]
    for d in art.D1.vertices:
        x_next = art.A @ theta[:2] + art.B @ u + art.Bd @ d
        # d_f, r_f may move arbitrarily: they enter the cost only (Remark 14).
        assert qp.violation(z_next, np.r_[x_next, [-0.4, 0.8], [-1.0, 1.0]]) <= 1e-7


def test_the_artifact_records_p_n_rows_and_later_stages_read_them(drone_design, monkeypatch):
    """The pipeline computes P_N's kept rows once; P_N is then built from the
    artifact without an LP, and a row index beyond P_N is a design-file error."""
    from dataclasses import replace

    from apc_codegen.design.artifact import artifact_from_dict, content_hash
    from apc_codegen.errors import DesignFileError
    art = drone_design.artifact()
    full = problems._tube_mpc(art, estimate_in_model=False)
    assert np.array_equal(art.p_n_rows, problems.unimplied_rows(full))

    def no_lps(qp):
        raise AssertionError("P_N's row LPs ran again")
    monkeypatch.setattr(problems, "unimplied_rows", no_lps)
    assert problems.p_n(art).n_con == art.p_n_rows.size
    with pytest.raises(AssertionError, match="ran again"):
        problems.p_n(replace(art, p_n_rows=None))
    body = {**art.body, "qp": {"p_n_rows": [*art.p_n_rows.tolist(), full.n_con]}}
    body["hash"] = content_hash(body)
    with pytest.raises(DesignFileError, match=f"names row {full.n_con} of P_N"):
        problems.p_n(artifact_from_dict(body))


def test_dropped_rows_of_the_drone_p_n_are_implied(drone_design):
    """P_N keeps the rows no other θ-independent rows imply: 173 of 316 on the drone. Random
    points of the reduced feasible set (vertices found by DAQP for random costs) satisfy
    every dropped row, and the reduced and the full QP have the same solutions."""
    art = drone_design.artifact()
    full, reduced = problems._tube_mpc(art, estimate_in_model=False), problems.p_n(art)
    assert (full.n_con, reduced.n_con) == (316, 173)
    assert reduced.row_parts["tube"] == full.row_parts["tube"]      # θ-dependent: all kept
    rng = np.random.default_rng(3)
    hover = np.zeros(full.n_theta)
    for _ in range(30):
        theta = hover + np.r_[rng.uniform(-0.3, 0.3, art.n), np.zeros(art.nd + art.p)]
        q = rng.normal(size=full.n_var) * 1e3        # a vertex far out in a random direction
        lin = problems.ParametricQP("lin", 1e-6 * sp.eye(full.n_var, format="csc"), reduced.A,
                             q, np.zeros((full.n_var, full.n_theta)), reduced.l0, reduced.Gl,
                             reduced.u0, reduced.Gu)
        z = solve_with_qpsolvers(lin, theta, "daqp")
        assert full.violation(z, theta) <= 1e-7
        z_full = solve_with_qpsolvers(full, theta, "daqp")
        z_red = solve_with_qpsolvers(reduced, theta, "daqp")
        np.testing.assert_allclose(z_red, z_full, atol=1e-7)


def _block_qp(qp: problems.ParametricQP, blk) -> problems.ParametricQP:
    P, A = qp.P.tocsr()[blk.vars][:, blk.vars], qp.A.tocsr()[blk.rows][:, blk.vars]
    return problems.ParametricQP(f"{qp.name}-block", sp.csc_matrix(P), sp.csc_matrix(A),
                                 qp.q0[blk.vars], qp.Gq[blk.vars], qp.l0[blk.rows],
                                 qp.Gl[blk.rows], qp.u0[blk.rows], qp.Gu[blk.rows])


def test_the_drone_p_n_splits_into_its_channels_with_the_same_minimiser(drone_design, art):
    """The embedded target solves P_N's independent blocks one by one: on the drone
    they are the lateral (14 variables) and the vertical channel (8); every variable and row is
    in exactly one block, and the blocks' minimisers are the joint QP's. The paper example's
    P_N and the small QPs do not split."""
    from apc_codegen.qp.blocks import qp_blocks
    drone = drone_design.artifact()
    qp = problems.p_n(drone)
    blocks = qp_blocks(qp)
    assert sorted(len(b.vars) for b in blocks) == [8, 14]
    for part, size in (("vars", qp.n_var), ("rows", qp.n_con)):
        assert np.array_equal(np.sort(np.concatenate([getattr(b, part) for b in blocks])),
                              np.arange(size))
    rng = np.random.default_rng(5)
    for _ in range(10):
        theta = problems.typical_theta(drone, qp) * rng.uniform(-1, 1, qp.n_theta)
        z = solve_with_qpsolvers(qp, theta, "daqp")
        for blk in blocks:
            sub = _block_qp(qp, blk)
            np.testing.assert_allclose(solve_with_qpsolvers(sub, theta, "daqp"), z[blk.vars],
                                       atol=1e-7)
    assert len(qp_blocks(problems.p_n(art))) == 1
    assert all(len(qp_blocks(f(drone))) == 1 for f in (problems.p_d, problems.p_r))
