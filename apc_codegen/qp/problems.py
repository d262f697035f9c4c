"""The three parametric QPs of Algorithm 1 in OSQP standard form, and the baseline's two.

Each QP is ``min ½ zᵀ P z + qᵀ z  s.t.  l <= A z <= u`` with ``P``, ``A`` fixed sparse CSC
matrices and ``q, l, u`` affine in the online parameter θ: ``q = q0 + Gq θ`` and so on.

Formulation of P_N (eq. 14). The decision vector is ``z = (ū(0..N-1), x̄(0), x_s, u_s)``:
the pseudo steady disturbance and output follow from the steady pair, ``d_s = -B_d⁻¹((A - I)
x_s + B u_s)`` and ``y_s = C x_s`` (the IS reduction of Remark 19; it needs an invertible
B_d, as both reference designs have), and the predictions (14b) are condensed. So the QP has
no equality rows at all, which a first-order solver like OSQP needs (equality rows get a 10³
larger step size and dominate its conditioning), and the steady pair keeps physical units
(the OD form ``(d_s, y_s)`` multiplies d_s by 1/t_s in x_s and spreads the Hessian's
eigenvalues 30 times wider on the drone). With N = 3 the condensed matrices stay small
(16 variables for the drone). Opposite rows merge into two-sided rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from apc_codegen.design import gains
from apc_codegen.design.artifact import Artifact
from apc_codegen.design.polytope import LP_TOL, Polytope, lp_max
from apc_codegen.errors import DesignFileError, UnsupportedDesignError

__all__ = ["ParametricQP", "p_d", "p_r", "p_n", "p_n_rows", "decode", "shift", "backed_off",
           "backoff_vector", "steady_map", "conventional_mpc", "tracking_offset_free_mpc",
           "unimplied_rows", "select_rows", "typical_theta", "INF",
           "EMBEDDED_OSQP_SETTINGS"]

#: Bound used for one-sided rows (OSQP_INFTY; the C code clips to it too).
INF = 1e30

#: OSQP settings for P_N in the generated C (osqp codegen, embedded mode 2, no polishing in
#: OSQP itself, warm start from the previous iterate). Adaptive rho runs on a fixed iteration
#: interval (mode 2 refactors the KKT matrix in place; there is no timer to derive it from).
#: Why: on the drone, the steps right after a large reference jump end at a vertex whose
#: active rows (two adjacent tube facets, Ū at i = 0..2, one Θ row, two D_s rows) are nearly
#: dependent in the P⁻¹ metric: A_act P⁻¹ A_actᵀ has a condition number of 2e7 (5e4 after
#: the best diagonal scaling) and multipliers from 1e2 to 3e4. With a fixed rho, 2 % of the
#: drone-random steps reached max_iter; with this interval (and the cost scaling set up at
#: :func:`typical_theta`) none did, but a few steps in 10⁴ still need 2000-4000 iterations:
#: max_iter is set by the 33 ms budget instead (10⁴ iterations of the drone's P_N take about
#: 12 ms in C here). eps 1e-5 leaves |u - u*| up to 1e-2 along the Hessian's soft direction
#: (x̄(0)_v and x_s_v together). The C backend therefore runs OSQP in chunks of the adaptive-
#: rho interval and polishes after each one: the exact solution on the active set OSQP points
#: to is kept as soon as it verifies (92-98 % of the drone's steps; p99 300 iterations, not
#: 660). Before any of that, the polish's dual active-set method from the last step's active
#: set (apc_polish.h) ends all but one of the 7-state drone's 10⁴ bench steps.
EMBEDDED_OSQP_SETTINGS = dict(
    rho=0.1, sigma=1e-6, alpha=1.6, adaptive_rho=1, adaptive_rho_interval=50,
    polishing=False, scaling=10, eps_abs=1e-5, eps_rel=1e-5, max_iter=10000,
    check_termination=10, warm_starting=True, verbose=False)


@dataclass(frozen=True, eq=False)
class ParametricQP:
    """``min ½zᵀPz + qᵀz, l <= Az <= u`` with ``(q, l, u) = (q0, l0, u0) + G θ``.

    ``P`` is stored whole (symmetric); OSQP and its code generation take ``triu(P)``.
    """

    name: str
    P: sp.csc_matrix
    A: sp.csc_matrix
    q0: np.ndarray
    Gq: np.ndarray
    l0: np.ndarray
    Gl: np.ndarray
    u0: np.ndarray
    Gu: np.ndarray
    #: Named slices of z and of θ, e.g. {"u": slice(0, 6), ...}.
    z_parts: dict = field(default_factory=dict)
    theta_parts: dict = field(default_factory=dict)
    #: Named row blocks of A (e.g. "tube", "X_bar[1]", "Theta").
    row_parts: dict = field(default_factory=dict)
    #: Decoding maps ``name -> (E, E_t)``: the value is ``E z + E_t θ`` (e.g. "x_s", "x[1]").
    maps: dict = field(default_factory=dict)

    @property
    def n_var(self) -> int:
        return self.P.shape[0]

    @property
    def n_con(self) -> int:
        return self.A.shape[0]

    @property
    def n_theta(self) -> int:
        return self.Gq.shape[1]

    def vectors(self, theta: np.ndarray):
        """``(q, l, u)`` at the parameter θ."""
        theta = np.asarray(theta, float)
        return self.q0 + self.Gq @ theta, self.l0 + self.Gl @ theta, self.u0 + self.Gu @ theta

    def objective(self, z: np.ndarray, theta: np.ndarray) -> float:
        q, _, _ = self.vectors(theta)
        return float(0.5 * z @ (self.P @ z) + q @ z)

    def violation(self, z: np.ndarray, theta: np.ndarray) -> float:
        """Largest violation of ``l <= A z <= u`` (0 when feasible)."""
        _, l, u = self.vectors(theta)
        Az = self.A @ z
        return float(max(0.0, np.max(l - Az), np.max(Az - u)))


def _qp(name, H, q0, Gq, rows, theta_dim, z_parts, theta_parts, maps=None) -> ParametricQP:
    """Assemble from one-sided row blocks ``(label, A_block, u0_block, Gu_block)``.

    Opposite rows (``a z <= u_i``, ``-a z <= u_j``) of a block merge into one two-sided row
    ``-u_j <= a z <= u_i``: half the rows, and a thin slab is seen as nearly an equality by
    OSQP (which then raises its step size on that row).
    """
    A_rows, l0, u0, Gl, Gu, row_parts = [], [], [], [], [], {}
    for label, block, ub, G in rows:
        G = np.zeros((len(ub), theta_dim)) if G is None else G
        start = len(A_rows)
        used = np.zeros(len(ub), bool)
        for i in range(len(ub)):
            if used[i]:
                continue
            used[i] = True
            opp = [j for j in range(i + 1, len(ub)) if not used[j]
                   and np.allclose(block[j], -block[i], rtol=0, atol=1e-12)]
            A_rows.append(block[i])
            u0.append(ub[i])
            Gu.append(G[i])
            if opp:
                used[opp[0]] = True
                l0.append(-ub[opp[0]])
                Gl.append(-G[opp[0]])
            else:
                l0.append(-INF)
                Gl.append(np.zeros(theta_dim))
        row_parts[label] = slice(start, len(A_rows))
    A = np.array(A_rows)
    A[np.abs(A) < 1e-14] = 0.0
    H = 0.5 * (H + H.T)
    H[np.abs(H) < 1e-14] = 0.0
    return ParametricQP(
        name=name, P=sp.csc_matrix(H), A=sp.csc_matrix(A), q0=q0, Gq=Gq,
        l0=np.array(l0), Gl=np.array(Gl), u0=np.array(u0), Gu=np.array(Gu),
        z_parts=z_parts, theta_parts=theta_parts, row_parts=row_parts, maps=maps or {})


def steady_map(art: Artifact) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)`` with ``(x_s, u_s) = F d_s + G y_s`` of a design (:func:`gains.steady_map`)."""
    return gains.steady_map(art.A, art.B, art.Bd, art.C)


def p_d(art: Artifact, D_s: Polytope | None = None) -> ParametricQP:
    """P_d(d̂), eq. (7): ``d_f⁰ = argmin_{d_f ∈ D_s} |d_f - d̂|²``; θ = d̂."""
    D_s = D_s or art.sets.D_s
    nd = art.nd
    return _qp("p_d", 2 * np.eye(nd), np.zeros(nd), -2 * np.eye(nd),
               [("D_s", D_s.A, D_s.b, None)], nd,
               {"d_f": slice(0, nd)}, {"d_hat": slice(0, nd)})


def p_r(art: Artifact, X_s: Polytope | None = None, U_s: Polytope | None = None) -> ParametricQP:
    """P_r(d_f⁰, r), eq. (10): ``r_f⁰ = argmin_{r_f ∈ Y_s(d_f⁰)} |r_f - r|²``; θ = (d_f⁰, r).

    ``Y_s(d)`` (eq. 9) is ``{y | F d + G y ∈ X_s × U_s}`` by :func:`steady_map`.
    """
    X_s, U_s = X_s or art.sets.X_s, U_s or art.sets.U_s
    nd, p = art.nd, art.p
    F, G = steady_map(art)
    S = X_s.cartesian(U_s)
    Gu = np.hstack([-S.A @ F, np.zeros((S.n_facets, p))])
    return _qp("p_r", 2 * np.eye(p), np.zeros(p), np.hstack([np.zeros((p, nd)), -2 * np.eye(p)]),
               [("Y_s", S.A @ G, S.b, Gu)], nd + p,
               {"r_f": slice(0, p)}, {"d_f": slice(0, nd), "r": slice(nd, nd + p)})


class _Condensed:
    """Linear maps from z to predictions and steady values.

    For APC, z = (ū(0..N-1), x̄(0), x_s, u_s). For the offset-free baselines the disturbance
    is not a decision but the estimate d̂, a parameter, and every map gets a θ part (``*_t``)
    that multiplies θ = (x, d̂, r): with a free steady output z = (ū(0..N-1), x̄(0), y_s)
    (tracking), with the strict target y_s = r and z = (ū(0..N-1), x̄(0)).
    """

    def __init__(self, art: Artifact, estimate_in_model: bool = False,
                 strict_target: bool = False):
        n, m, nd, p, N = art.n, art.m, art.nd, art.p, art.N
        self.nth = n + nd + p
        self.su = slice(0, m * N)
        self.sx0 = slice(m * N, m * N + n)
        zero_t = lambda rows: np.zeros((rows, self.nth))  # noqa: E731
        th = np.eye(self.nth)
        self.y_s_t = zero_t(p)
        if estimate_in_model:
            # d_s = d̂ is a parameter, (x_s, u_s) = F d̂ + G y_s; y_s = r (strict) or in z.
            self.nz = m * N + n + (0 if strict_target else p)
            eye = np.eye(self.nz)
            self.sd, self.ss = None, slice(m * N + n, self.nz)
            self.d_s, self.d_s_t = np.zeros((nd, self.nz)), th[n:n + nd]
            self.y_s = eye[self.ss] if not strict_target else np.zeros((p, self.nz))
            if strict_target:
                self.y_s_t = th[n + nd:]
            F, G = steady_map(art)
            xu, xu_t = G @ self.y_s, F @ self.d_s_t + G @ self.y_s_t
        else:
            # z = (ū, x̄(0), x_s, u_s); d_s = -B_d⁻¹((A - I) x_s + B u_s), y_s = C x_s.
            self.nz = m * N + 2 * n + m
            eye = np.eye(self.nz)
            self.ss = slice(m * N + n, self.nz)
            xu, xu_t = eye[self.ss], zero_t(n + m)
            if art.Bd.shape[0] != art.Bd.shape[1] or np.linalg.cond(art.Bd) > 1e12:
                rows, cols = art.Bd.shape
                raise UnsupportedDesignError(f"P_N eliminates d_s through B_d⁻¹; this design's "
                                             f"B_d ({rows}x{cols}) is not invertible")
            Bd_inv = np.linalg.inv(art.Bd)
            self.d_s = -Bd_inv @ np.hstack([art.A - np.eye(n), art.B]) @ xu
            self.d_s_t = zero_t(nd)
            self.y_s = art.C @ xu[:n]
        self.x_s, self.u_s = xu[:n], xu[n:]
        self.x_s_t, self.u_s_t = xu_t[:n], xu_t[n:]
        self.u = [eye[i * m:(i + 1) * m] for i in range(N)]
        self.u_t = [zero_t(m)] * N
        # x̄(i+1) = A x̄(i) + B ū(i) + B_d d_s  (14b), as maps of z (and θ).
        self.x, self.x_t = [eye[self.sx0]], [zero_t(n)]
        for i in range(N):
            self.x.append(art.A @ self.x[-1] + art.B @ self.u[i] + art.Bd @ self.d_s)
            self.x_t.append(art.A @ self.x_t[-1] + art.B @ self.u_t[i] + art.Bd @ self.d_s_t)


def _tube_mpc(art: Artifact, estimate_in_model: bool, strict_target: bool = False,
              name: str = "p_n") -> ParametricQP:
    """P_N (APC) or an offset-free counterpart; see :func:`p_n`, :func:`conventional_mpc`,
    :func:`tracking_offset_free_mpc`."""
    n, nd, N = art.n, art.nd, art.N
    c, sets = _Condensed(art, estimate_in_model, strict_target), art.sets
    th = np.eye(c.nth)
    H, Gq = np.zeros((c.nz, c.nz)), np.zeros((c.nz, c.nth))

    def add(E, E_t, W):
        """Cost |E z + E_t θ|²_W -> ½ zᵀ(2H)z + (2 Gq θ)ᵀ z."""
        nonlocal H, Gq
        H += E.T @ W @ E
        Gq += E.T @ W @ E_t

    for i in range(N):
        add(c.x[i] - c.x_s, c.x_t[i] - c.x_s_t, art.Q)
        add(c.u[i] - c.u_s, c.u_t[i] - c.u_s_t, art.R)
    add(c.x[N] - c.x_s, c.x_t[N] - c.x_s_t, art.P)
    # V_y = |r_f - y_s|²_Py (θ's last block), V_d = |d_f - d_s|²_Pd when d_s is a decision.
    if not strict_target:
        add(c.y_s, -th[n + nd:], art.Py)
    if not estimate_in_model:
        add(c.d_s, -th[n:n + nd], art.Pd)

    def row(label, P, E, E_t, extra_t=None):
        """``P.A (E z + E_t θ) <= P.b`` as ``P.A E z <= P.b - P.A E_t θ``."""
        Gu = -P.A @ E_t + (0 if extra_t is None else extra_t)
        return (label, P.A @ E, P.b, Gu)

    x_t = th[:n]
    rows = [row("tube", sets.S_K, -c.x[0], -c.x_t[0] + x_t)]        # x - x̄(0) ∈ S_K (14a)
    for i in range(N):
        rows.append(row(f"X_bar[{i}]", sets.X_bar, c.x[i], c.x_t[i]))
        rows.append(row(f"U_bar[{i}]", sets.U_bar, c.u[i], c.u_t[i]))
    rows.append(row("Theta", sets.Theta, np.vstack([c.x[N], c.x_s, c.u_s]),
                    np.vstack([c.x_t[N], c.x_s_t, c.u_s_t])))
    # (14f) x_s ∈ X_s, u_s ∈ U_s is implied by (14d): Θ ⊆ X_a has the rows of λX̄ × λŪ.
    # Repeating them would make every active set with x_s on its bound degenerate.
    if not estimate_in_model:
        rows.append(row("D_s", sets.D_s, c.d_s, c.d_s_t))
    z_parts = {"u": c.su, "x0": c.sx0, "steady": c.ss}
    names = ("x", "d_hat", "r") if estimate_in_model else ("x", "d_f", "r_f")
    theta_parts = dict(zip(names, (slice(0, n), slice(n, n + nd), slice(n + nd, c.nth))))
    maps = {f"x[{i}]": (c.x[i], c.x_t[i]) for i in range(N + 1)}
    maps.update({f"u[{i}]": (c.u[i], c.u_t[i]) for i in range(N)})
    maps.update({"x_s": (c.x_s, c.x_s_t), "u_s": (c.u_s, c.u_s_t), "d_s": (c.d_s, c.d_s_t),
                 "y_s": (c.y_s, c.y_s_t)})
    return _qp(name, 2 * H, np.zeros(c.nz), 2 * Gq, rows, c.nth, z_parts, theta_parts, maps)


def p_n(art: Artifact) -> ParametricQP:
    """P_N(x, d_f⁰, r_f⁰), eq. (14) with cost (13); θ = (x, d_f⁰, r_f⁰).

    Rows: (14a) tube, (14c) X̄ and Ū for i = 0..N-1, (14d) col(x̄(N), x_s, u_s) ∈ Θ,
    (14f) D_s (X_s and U_s are rows of Θ already); (14b) and (14e) are eliminated (see the
    module docstring). Rows that the other rows imply for every θ are dropped
    (:func:`unimplied_rows`): the feasible set is the same, the QP half the size.
    """
    qp = _tube_mpc(art, estimate_in_model=False)
    return select_rows(qp, p_n_rows(art, qp))


def p_n_rows(art: Artifact, qp: ParametricQP | None = None) -> np.ndarray:
    """P_N's kept rows: those the artifact records (``qp.p_n_rows``, written by
    :func:`apc_codegen.pipeline.certify`), else :func:`unimplied_rows` now (about 1 s of LPs)."""
    qp = qp if qp is not None else _tube_mpc(art, estimate_in_model=False)
    if art.p_n_rows is None:
        return unimplied_rows(qp)
    if art.p_n_rows.size and art.p_n_rows[-1] >= qp.n_con:
        raise DesignFileError(f"design {art.name}: qp.p_n_rows names row {art.p_n_rows[-1]} "
                              f"of P_N, which has {qp.n_con} rows")
    return art.p_n_rows


def unimplied_rows(qp: ParametricQP) -> np.ndarray:
    """Indices of the rows of ``qp`` that its other θ-independent rows do not imply.

    A row is dropped when HiGHS finds ``max a·z <= u`` (and ``min a·z >= l``) over the rows
    still kept, to :data:`~apc_codegen.design.polytope.LP_TOL`; rows are tested in order, each
    against the ones kept so far, so a set of duplicates keeps exactly one. θ-dependent rows
    (the tube) are always kept and take no part in the test, so what is dropped is implied
    whatever θ is. On the drone that is 73 of P_N's 144 rows, all of them Θ's (103 -> 30):
    Θ is irredundant in its own space, but through the condensed dynamics most of its rows are
    implied by X̄ and Ū on the predicted states and inputs and by D_s.
    """
    A = qp.A.toarray()
    fixed = ~(np.any(qp.Gl != 0, axis=1) | np.any(qp.Gu != 0, axis=1))
    keep = np.ones(qp.n_con, bool)

    def implied(i: int) -> bool:
        rows = keep & fixed
        rows[i] = False
        hi, lo = rows & (qp.u0 < INF / 2), rows & (qp.l0 > -INF / 2)
        G, h = np.vstack([A[hi], -A[lo]]), np.r_[qp.u0[hi], -qp.l0[lo]]
        return all(bound_inf or lp_max(side * A[i], G, h)[0] <= side * bound + LP_TOL
                   for side, bound, bound_inf in ((1, qp.u0[i], qp.u0[i] >= INF / 2),
                                                   (-1, qp.l0[i], qp.l0[i] <= -INF / 2)))

    for i in tqdm(np.flatnonzero(fixed), desc="P_N's implied rows", unit=" row", leave=False,
                  disable=None, dynamic_ncols=True):
        keep[i] = not implied(i)
    return np.flatnonzero(keep)


def select_rows(qp: ParametricQP, idx: np.ndarray) -> ParametricQP:
    """``qp`` with the rows ``idx`` only (in order; each row block stays contiguous)."""
    A = qp.A.toarray()
    row_parts = {}
    for label, part in qp.row_parts.items():
        inside = np.flatnonzero((idx >= part.start) & (idx < part.stop))
        row_parts[label] = slice(int(inside[0]), int(inside[-1]) + 1) if inside.size \
            else slice(0, 0)
    return replace(qp, A=sp.csc_matrix(A[idx]), l0=qp.l0[idx], u0=qp.u0[idx], Gl=qp.Gl[idx],
                   Gu=qp.Gu[idx], row_parts=row_parts)


def conventional_mpc(art: Artifact) -> ParametricQP:
    """The conventional offset-free tube MPC (Fig. 2b, Remark 14); θ = (x, d̂, r).

    The classical design the paper compares with (Muske and Badgwell 2002, Pannocchia and
    Rawlings 2003, Maeder et al. 2009): the steady target follows from the disturbance
    *estimate* with the output equal to the reference, ``(x_s, u_s) = F d̂ + G r`` (eq. 14e
    with d_s = d̂ and y_s = r as equalities), and d̂ sits in the prediction model (14b). The
    same tube, sets, cost and control law as P_N. When the estimate moves, or r is not
    reachable under it, the target can leave Θ and the QP becomes infeasible: nothing keeps
    d̂ consistent with the previous plan, so recursive feasibility can be lost.
    """
    return _tube_mpc(art, estimate_in_model=True, strict_target=True, name="conventional_mpc")


def tracking_offset_free_mpc(art: Artifact) -> ParametricQP:
    """The stronger peer of :func:`conventional_mpc`: the same, but y_s is a decision with
    cost |r - y_s|²_Py (MPC for tracking, Limon et al. 2008), so an unreachable r alone never
    makes it infeasible; a moving d̂ still can."""
    return _tube_mpc(art, estimate_in_model=True, name="tracking_offset_free_mpc")


def decode(qp: ParametricQP, z: np.ndarray, theta: np.ndarray | None = None) -> dict:
    """Decode a tube-MPC solution z (at parameter θ): ū, x̄(0..N), x_s, u_s, d_s, y_s."""
    t = np.zeros(qp.n_theta) if theta is None else np.asarray(theta, float)
    val = {k: E @ z + Et @ t for k, (E, Et) in qp.maps.items()}
    N = sum(k.startswith("u[") for k in val)
    return {"u": np.array([val[f"u[{i}]"] for i in range(N)]),
            "x": np.array([val[f"x[{i}]"] for i in range(N + 1)]),
            **{k: val[k] for k in ("x_s", "u_s", "d_s", "y_s")}}


def shift(qp: ParametricQP, z: np.ndarray, K_bar: np.ndarray,
          theta: np.ndarray | None = None) -> np.ndarray:
    """The feasible candidate (A.1) at k+1 from the solution z at k."""
    pr = decode(qp, z, theta)
    u_term = K_bar @ (pr["x"][-1] - pr["x_s"]) + pr["u_s"]
    out = z.copy()   # the steady part of z stays (A.1)
    out[qp.z_parts["u"]] = np.vstack([pr["u"][1:], u_term]).reshape(-1)
    out[qp.z_parts["x0"]] = pr["x"][1]
    return out


def typical_theta(art: Artifact, qp: ParametricQP) -> np.ndarray:
    """A parameter of typical size: a quarter of each component's half-range.

    OSQP scales the cost by ``1/max(mean column norm of P, |q|_inf)`` at setup, and embedded
    code keeps that scaling, so the setup must see a q of the size the solves will see (with
    q = 0 the drone's P_N reached max_iter five times as often). Ranges: x ∈ X, d ∈ D_s and
    a reference in C·X (the output box of X).
    """
    def half_range(P: Polytope) -> np.ndarray:
        E = np.eye(P.dim)
        return 0.5 * (P.support(E) + P.support(-E))

    X, D_s = art.X, art.sets.D_s
    out_box = np.abs(art.C) @ half_range(X)
    ranges = {"x": half_range(X), "d_hat": half_range(D_s), "d_f": half_range(D_s),
              "r": out_box, "r_f": out_box}
    theta = np.zeros(qp.n_theta)
    for name, part in qp.theta_parts.items():
        theta[part] = 0.25 * ranges[name]
    return theta


def backoff_vector(qp: ParametricQP, delta: float) -> np.ndarray:
    """Per-row back-off: ``delta`` on every finite bound (rows are in their set's units)."""
    return np.full(qp.n_con, float(delta))


def backed_off(qp: ParametricQP, delta: float) -> ParametricQP:
    """The QP with every finite bound moved inwards by ``delta``.

    An approximate solution whose rows violate the backed-off QP by less than ``delta`` still
    satisfies the certified rows; the generated controller checks that before using it.
    """
    d = backoff_vector(qp, delta)
    finite_l = qp.l0 > -INF / 2
    return replace(qp, u0=qp.u0 - d, l0=np.where(finite_l, qp.l0 + d, qp.l0))
