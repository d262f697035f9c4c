"""The three parametric QPs of Algorithm 1 in OSQP standard form, and the baseline's two.

Each QP is ``min ½ zᵀ P z + qᵀ z  s.t.  l <= A z <= u`` with ``P``, ``A`` fixed sparse CSC
matrices and ``q, l, u`` affine in the online parameter θ: ``q = q0 + Gq θ`` and so on.

Formulation of P_N (eq. 14). Assumption 17 makes ``M = [[A - I, B], [C, 0]]`` invertible, so the
steady pair is a linear function of the pseudo steady disturbance and output (Remark 19),
``(x_s, u_s) = M⁻¹ (-B_d d_s, y_s)``, and the predictions (14b) are condensed into the decision
vector ``z = (ū(0..N-1), x̄(0), d_s, y_s)``. The QP then has no equality rows at all: for a
first-order solver like OSQP equality rows are the slow ones (they get a 10³ larger step size
and dominate the conditioning), and with N = 3 the condensed matrices stay small
(16 variables for the drone).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .design import Artifact
from .polytope import Polytope

__all__ = ["ParametricQP", "p_d", "p_r", "p_n", "predictions", "shifted", "steady_map",
           "conventional_mpc", "INF"]

#: Bound used for one-sided rows (OSQP_INFTY; the C code clips to it too).
INF = 1e30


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


def _qp(name, H, q0, Gq, rows, theta_dim, z_parts, theta_parts) -> ParametricQP:
    """Assemble from one-sided row blocks ``(label, A_block, u0_block, Gu_block)``."""
    A = np.vstack([r[1] for r in rows])
    u0 = np.concatenate([r[2] for r in rows])
    Gu = np.vstack([r[3] if r[3] is not None else np.zeros((len(r[2]), theta_dim))
                    for r in rows])
    row_parts, start = {}, 0
    for label, block, _, _ in rows:
        row_parts[label] = slice(start, start + block.shape[0])
        start += block.shape[0]
    A[np.abs(A) < 1e-14] = 0.0
    H = 0.5 * (H + H.T)
    H[np.abs(H) < 1e-14] = 0.0
    return ParametricQP(
        name=name, P=sp.csc_matrix(H), A=sp.csc_matrix(A), q0=q0, Gq=Gq,
        l0=np.full(len(u0), -INF), Gl=np.zeros_like(Gu), u0=u0, Gu=Gu,
        z_parts=z_parts, theta_parts=theta_parts, row_parts=row_parts)


def steady_map(art: Artifact) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)`` with ``(x_s, u_s) = F d_s + G y_s`` (Remark 19, from eq. 14e)."""
    n, m, p = art.n, art.m, art.p
    M = np.block([[art.A - np.eye(n), art.B], [art.C, np.zeros((p, m))]])
    Minv = np.linalg.inv(M)
    return Minv[:, :n] @ (-art.Bd), Minv[:, n:]


def p_d(art: Artifact, D_s: Polytope | None = None) -> ParametricQP:
    """P_d(d̂), eq. (7): ``d_f⁰ = argmin_{d_f ∈ D_s} |d_f - d̂|²``; θ = d̂."""
    D_s = D_s or art.sets["D_s"]
    nd = art.nd
    return _qp("p_d", 2 * np.eye(nd), np.zeros(nd), -2 * np.eye(nd),
               [("D_s", D_s.A, D_s.b, None)], nd,
               {"d_f": slice(0, nd)}, {"d_hat": slice(0, nd)})


def p_r(art: Artifact, X_s: Polytope | None = None, U_s: Polytope | None = None) -> ParametricQP:
    """P_r(d_f⁰, r), eq. (10): ``r_f⁰ = argmin_{r_f ∈ Y_s(d_f⁰)} |r_f - r|²``; θ = (d_f⁰, r).

    ``Y_s(d)`` (eq. 9) is ``{y | F d + G y ∈ X_s × U_s}`` by :func:`steady_map`.
    """
    X_s, U_s = X_s or art.sets["X_s"], U_s or art.sets["U_s"]
    nd, p = art.nd, art.p
    F, G = steady_map(art)
    S = X_s.cartesian(U_s)
    Gu = np.hstack([-S.A @ F, np.zeros((S.n_facets, p))])
    return _qp("p_r", 2 * np.eye(p), np.zeros(p), np.hstack([np.zeros((p, nd)), -2 * np.eye(p)]),
               [("Y_s", S.A @ G, S.b, Gu)], nd + p,
               {"r_f": slice(0, p)}, {"d_f": slice(0, nd), "r": slice(nd, nd + p)})


class _Condensed:
    """Linear maps from z to predictions and steady values.

    For APC, z = (ū(0..N-1), x̄(0), d_s, y_s). For the conventional baseline the disturbance is
    not a decision but the estimate d̂, a parameter: z = (ū(0..N-1), x̄(0), y_s), and every map
    gets a θ part (``*_t``) that multiplies θ = (x, d̂, r).
    """

    def __init__(self, art: Artifact, estimate_in_model: bool = False):
        n, m, nd, p, N = art.n, art.m, art.nd, art.p, art.N
        self.nz = m * N + n + p + (0 if estimate_in_model else nd)
        self.nth = n + nd + p
        self.su = slice(0, m * N)
        self.sx0 = slice(m * N, m * N + n)
        eye, th = np.eye(self.nz), np.eye(self.nth)
        zero_t = lambda rows: np.zeros((rows, self.nth))  # noqa: E731
        if estimate_in_model:
            self.sd = None
            self.d_s, self.d_s_t = np.zeros((nd, self.nz)), th[n:n + nd]
        else:
            self.sd = slice(m * N + n, m * N + n + nd)
            self.d_s, self.d_s_t = eye[self.sd], zero_t(nd)
        self.sy = slice(self.nz - p, self.nz)
        self.y_s = eye[self.sy]
        self.u = [eye[i * m:(i + 1) * m] for i in range(N)]
        F, G = steady_map(art)
        xu, xu_t = F @ self.d_s + G @ self.y_s, F @ self.d_s_t
        self.x_s, self.u_s = xu[:n], xu[n:]
        self.x_s_t, self.u_s_t = xu_t[:n], xu_t[n:]
        # x̄(i+1) = A x̄(i) + B ū(i) + B_d d_s  (14b), as maps of z (and θ).
        self.x, self.x_t = [eye[self.sx0]], [zero_t(n)]
        for i in range(N):
            self.x.append(art.A @ self.x[-1] + art.B @ self.u[i] + art.Bd @ self.d_s)
            self.x_t.append(art.A @ self.x_t[-1] + art.Bd @ self.d_s_t)


def _tube_mpc(art: Artifact, estimate_in_model: bool) -> ParametricQP:
    """P_N (APC) or its conventional counterpart; see :func:`p_n`, :func:`conventional_mpc`."""
    n, nd, p, N = art.n, art.nd, art.p, art.N
    c, S = _Condensed(art, estimate_in_model), art.sets
    th = np.eye(c.nth)
    H, Gq = np.zeros((c.nz, c.nz)), np.zeros((c.nz, c.nth))

    def add(E, E_t, W):
        """Cost |E z + E_t θ|²_W -> ½ zᵀ(2H)z + (2 Gq θ)ᵀ z."""
        nonlocal H, Gq
        H += E.T @ W @ E
        Gq += E.T @ W @ E_t

    for i in range(N):
        add(c.x[i] - c.x_s, c.x_t[i] - c.x_s_t, art.Q)
        add(c.u[i] - c.u_s, -c.u_s_t, art.R)
    add(c.x[N] - c.x_s, c.x_t[N] - c.x_s_t, art.P)
    # V_y = |r_f - y_s|²_Py (θ's last block), V_d = |d_f - d_s|²_Pd when d_s is a decision.
    add(c.y_s, -th[n + nd:], art.Py)
    if not estimate_in_model:
        add(c.d_s, -th[n:n + nd], art.Pd)

    def row(label, P, E, E_t, extra_t=None):
        """``P.A (E z + E_t θ) <= P.b`` as ``P.A E z <= P.b - P.A E_t θ``."""
        Gu = -P.A @ E_t + (0 if extra_t is None else extra_t)
        return (label, P.A @ E, P.b, Gu)

    x_t = th[:n]
    rows = [row("tube", S["S_K"], -c.x[0], -c.x_t[0] + x_t)]        # x - x̄(0) ∈ S_K (14a)
    for i in range(N):
        rows.append(row(f"X_bar[{i}]", S["X_bar"], c.x[i], c.x_t[i]))
        rows.append(row(f"U_bar[{i}]", S["U_bar"], c.u[i], np.zeros((art.m, c.nth))))
    rows.append(row("Theta", S["Theta"], np.vstack([c.x[N], c.x_s, c.u_s]),
                    np.vstack([c.x_t[N], c.x_s_t, c.u_s_t])))
    rows.append(row("X_s", S["X_s"], c.x_s, c.x_s_t))
    rows.append(row("U_s", S["U_s"], c.u_s, c.u_s_t))
    if not estimate_in_model:
        rows.append(row("D_s", S["D_s"], c.d_s, c.d_s_t))
    z_parts = {"u": c.su, "x0": c.sx0, "y_s": c.sy}
    if c.sd is not None:
        z_parts["d_s"] = c.sd
    names = ("x", "d_hat", "r") if estimate_in_model else ("x", "d_f", "r_f")
    theta_parts = dict(zip(names, (slice(0, n), slice(n, n + nd), slice(n + nd, c.nth))))
    return _qp("conventional_mpc" if estimate_in_model else "p_n", 2 * H, np.zeros(c.nz),
               2 * Gq, rows, c.nth, z_parts, theta_parts)


def p_n(art: Artifact) -> ParametricQP:
    """P_N(x, d_f⁰, r_f⁰), eq. (14) with cost (13); θ = (x, d_f⁰, r_f⁰).

    Rows: (14a) tube, (14c) X̄ and Ū for i = 0..N-1, (14d) col(x̄(N), x_s, u_s) ∈ Θ,
    (14f) X_s, U_s, D_s; (14b) and (14e) are eliminated (see the module docstring).
    """
    return _tube_mpc(art, estimate_in_model=False)


def conventional_mpc(art: Artifact) -> ParametricQP:
    """The conventional offset-free tube MPC (Fig. 2b, Remark 14); θ = (x, d̂, r).

    The same tube, sets, cost and control law as P_N, but the disturbance *estimate* d̂ sits in
    the prediction model (14b) and in the steady equality (14e) instead of the decision d_s,
    and the raw reference r replaces r_f⁰ (Maeder et al. 2009). Nothing keeps a fast-moving
    d̂ consistent with the previous plan, so recursive feasibility can be lost.
    """
    return _tube_mpc(art, estimate_in_model=True)


def predictions(art: Artifact, z: np.ndarray, theta: np.ndarray | None = None,
                estimate_in_model: bool = False) -> dict:
    """Decode a tube-MPC solution: ū, x̄(0..N), x_s, u_s, d_s, y_s."""
    c = _Condensed(art, estimate_in_model)
    t = np.zeros(c.nth) if theta is None else np.asarray(theta, float)
    return {"u": np.array([E @ z for E in c.u]),
            "x": np.array([E @ z + Et @ t for E, Et in zip(c.x, c.x_t)]),
            "x_s": c.x_s @ z + c.x_s_t @ t, "u_s": c.u_s @ z + c.u_s_t @ t,
            "d_s": c.d_s @ z + c.d_s_t @ t, "y_s": c.y_s @ z}


def shifted(art: Artifact, z: np.ndarray, theta: np.ndarray | None = None,
            estimate_in_model: bool = False) -> np.ndarray:
    """The feasible candidate (A.1) at k+1 from the solution z at k."""
    c = _Condensed(art, estimate_in_model)
    pr = predictions(art, z, theta, estimate_in_model)
    u_term = art.K_bar @ (pr["x"][-1] - pr["x_s"]) + pr["u_s"]
    out = z.copy()
    out[c.su] = np.concatenate([pr["u"][1:].reshape(-1), u_term])
    out[c.sx0] = pr["x"][1]
    return out
