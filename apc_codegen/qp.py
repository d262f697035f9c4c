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

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from .design import Artifact
from .polytope import Polytope

__all__ = ["ParametricQP", "p_d", "p_r", "p_n", "predictions", "shifted", "steady_map",
           "conventional_target", "conventional_mpc", "INF"]

#: Bound used for one-sided rows (OSQP_INFTY; the C code clips to it too).
INF = 1e30


@dataclass(frozen=True, eq=False)
class ParametricQP:
    """``min ½zᵀPz + qᵀz, l <= Az <= u`` with ``(q, l, u) = (q0, l0, u0) + G θ``."""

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
        name=name, P=sp.csc_matrix(np.triu(H)), A=sp.csc_matrix(A), q0=q0, Gq=Gq,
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
    """Linear maps from z = (ū(0..N-1), x̄(0), d_s, y_s) to predictions and steady values."""

    def __init__(self, art: Artifact):
        n, m, nd, p, N = art.n, art.m, art.nd, art.p, art.N
        self.nz = m * N + n + nd + p
        self.su = slice(0, m * N)
        self.sx0 = slice(m * N, m * N + n)
        self.sd = slice(m * N + n, m * N + n + nd)
        self.sy = slice(m * N + n + nd, self.nz)
        eye = np.eye(self.nz)
        self.u = [eye[i * m:(i + 1) * m] for i in range(N)]
        self.d_s, self.y_s = eye[self.sd], eye[self.sy]
        F, G = steady_map(art)
        xu = F @ self.d_s + G @ self.y_s
        self.x_s, self.u_s = xu[:n], xu[n:]
        # x̄(i+1) = A x̄(i) + B ū(i) + B_d d_s  (14b), as maps of z.
        self.x = [eye[self.sx0]]
        for i in range(N):
            self.x.append(art.A @ self.x[-1] + art.B @ self.u[i] + art.Bd @ self.d_s)


def p_n(art: Artifact) -> ParametricQP:
    """P_N(x, d_f⁰, r_f⁰), eq. (14) with cost (13); θ = (x, d_f⁰, r_f⁰).

    Rows: (14a) tube, (14c) X̄ and Ū for i = 0..N-1, (14d) col(x̄(N), x_s, u_s) ∈ Θ,
    (14f) X_s, U_s, D_s; (14b) and (14e) are eliminated (see the module docstring).
    """
    n, m, nd, p, N = art.n, art.m, art.nd, art.p, art.N
    c, S = _Condensed(art), art.sets
    nth = n + nd + p
    H = np.zeros((c.nz, c.nz))
    for i in range(N):
        ex, eu = c.x[i] - c.x_s, c.u[i] - c.u_s
        H += ex.T @ art.Q @ ex + eu.T @ art.R @ eu
    eN = c.x[N] - c.x_s
    H += eN.T @ art.P @ eN + c.d_s.T @ art.Pd @ c.d_s + c.y_s.T @ art.Py @ c.y_s
    # V_d + V_y = |d_f - d_s|²_Pd + |r_f - y_s|²_Py contribute -2 (d_fᵀ Pd d_s + r_fᵀ Py y_s).
    Gq = np.hstack([np.zeros((c.nz, n)), -2 * c.d_s.T @ art.Pd, -2 * c.y_s.T @ art.Py])
    tube = S["S_K"]
    Gx = np.hstack([np.eye(n), np.zeros((n, nd + p))])
    rows = [("tube", -tube.A @ c.x[0], tube.b, -tube.A @ Gx)]   # x - x̄(0) ∈ S_K
    for i in range(N):
        rows.append((f"X_bar[{i}]", S["X_bar"].A @ c.x[i], S["X_bar"].b, None))
        rows.append((f"U_bar[{i}]", S["U_bar"].A @ c.u[i], S["U_bar"].b, None))
    rows.append(("Theta", S["Theta"].A @ np.vstack([c.x[N], c.x_s, c.u_s]), S["Theta"].b, None))
    rows.append(("X_s", S["X_s"].A @ c.x_s, S["X_s"].b, None))
    rows.append(("U_s", S["U_s"].A @ c.u_s, S["U_s"].b, None))
    rows.append(("D_s", S["D_s"].A @ c.d_s, S["D_s"].b, None))
    return _qp("p_n", 2 * H, np.zeros(c.nz), 2 * Gq, rows, nth,
               {"u": c.su, "x0": c.sx0, "d_s": c.sd, "y_s": c.sy},
               {"x": slice(0, n), "d_f": slice(n, n + nd), "r_f": slice(n + nd, nth)})


def predictions(art: Artifact, z: np.ndarray) -> dict:
    """Decode a P_N solution: ū, x̄(0..N), x_s, u_s, d_s, y_s."""
    c = _Condensed(art)
    return {"u": np.array([E @ z for E in c.u]), "x": np.array([E @ z for E in c.x]),
            "x_s": c.x_s @ z, "u_s": c.u_s @ z, "d_s": c.d_s @ z, "y_s": c.y_s @ z}


def shifted(art: Artifact, z: np.ndarray) -> np.ndarray:
    """The feasible candidate (A.1) at k+1 from the solution z at k."""
    c = _Condensed(art)
    pr = predictions(art, z)
    u_term = art.K_bar @ (pr["x"][-1] - pr["x_s"]) + pr["u_s"]
    out = z.copy()
    out[c.su] = np.concatenate([pr["u"][1:].reshape(-1), u_term])
    out[c.sx0] = pr["x"][1]
    return out


# ------------------------------------------------------------------ the conventional baseline
def conventional_target(art: Artifact) -> ParametricQP:
    """Target calculation of offset-free MPC (Maeder et al. 2009): θ = (d̂, r).

    ``min |y_s - r|²  s.t. (A - I) x_s + B u_s = -B_d d̂, C x_s = y_s, x_s ∈ λX, u_s ∈ λU``:
    the disturbance *estimate* sits in the equality, so a fast-moving d̂ can leave no steady
    state at all (Remark 14). By Assumption 17 the decision is y_s alone.
    """
    qp = p_r(art, art.X.scaled(art.lam), art.U.scaled(art.lam))
    return replace(qp, name="conventional_target",
                   theta_parts={"d_hat": qp.theta_parts["d_f"], "r": qp.theta_parts["r"]})


def conventional_mpc(art: Artifact) -> ParametricQP:
    """Offset-free MPC with the estimate in the prediction model: θ = (x, d̂, x_s, u_s).

    ``min Σ|x(i) - x_s|²_Q + |u(i) - u_s|²_R + |x(N) - x_s|²_P`` over u(0..N-1) with
    ``x(0) = x``, ``x(i+1) = A x(i) + B u(i) + B_d d̂``, ``x(i) ∈ X`` (i >= 1), ``u(i) ∈ U``,
    ``col(x(N), x_s, u_s) ∈ Θ`` (Θ of the baseline, in X × U).
    """
    n, m, nd, N = art.n, art.m, art.nd, art.N
    nz, nth = m * N, n + nd + n + m
    eye = np.eye(nz)
    Eu = [eye[i * m:(i + 1) * m] for i in range(N)]
    th = np.eye(nth)
    Tx, Td, Txs, Tus = th[:n], th[n:n + nd], th[n + nd:2 * n + nd], th[2 * n + nd:]
    # x(i) = Xz[i] z + Xt[i] θ
    Xz, Xt = [np.zeros((n, nz))], [Tx]
    for i in range(N):
        Xz.append(art.A @ Xz[-1] + art.B @ Eu[i])
        Xt.append(art.A @ Xt[-1] + art.Bd @ Td)
    H, Gq = np.zeros((nz, nz)), np.zeros((nz, nth))
    for i in range(N + 1):
        W = art.P if i == N else art.Q
        H += Xz[i].T @ W @ Xz[i]
        Gq += Xz[i].T @ W @ (Xt[i] - Txs)
        if i < N:
            H += Eu[i].T @ art.R @ Eu[i]
            Gq -= Eu[i].T @ art.R @ Tus
    rows = []
    for i in range(N):
        if i > 0:
            rows.append((f"X[{i}]", art.X.A @ Xz[i], art.X.b, -art.X.A @ Xt[i]))
        rows.append((f"U[{i}]", art.U.A @ Eu[i], art.U.b, None))
    Th = art.sets["Theta_conv"]
    A1, A2, A3 = Th.A[:, :n], Th.A[:, n:2 * n], Th.A[:, 2 * n:]
    rows.append(("Theta", A1 @ Xz[N], Th.b, -(A1 @ Xt[N] + A2 @ Txs + A3 @ Tus)))
    return _qp("conventional_mpc", 2 * H, np.zeros(nz), 2 * Gq, rows, nth,
               {"u": slice(0, nz)},
               {"x": slice(0, n), "d_hat": slice(n, n + nd), "x_s": slice(n + nd, 2 * n + nd),
                "u_s": slice(2 * n + nd, nth)})
