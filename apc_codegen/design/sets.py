"""The sets of APC (Sections 2.2, 3.2, 3.3), each with the LP check of its defining property.

The functions take plain matrices and :class:`Polytope` objects, so that the design stage can
run them on the whole system or on each decoupled channel of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import reduce

import numpy as np

from apc_codegen.design.invariance import RpiResult, maximal_admissible_set, rpi_set
from apc_codegen.design.polytope import LP_TOL, Polytope, lp_max
from apc_codegen.errors import CertificationError

__all__ = [
    "estimation_error_set", "steady_disturbance_set", "tube_disturbance_set", "tube_set",
    "tightened_sets", "augmented_system", "admissible_augmented_set", "invariant_set_for_tracking",
    "terminal_set", "deoa_set", "sum_margin", "minkowski_margin", "assumption7", "Assumption7",
]


def estimation_error_set(L: np.ndarray, Bd: np.ndarray, D2: Polytope, facets: int) -> RpiResult:
    """``D_L``: RPI set of the estimation error ``d̃+ = A_L d̃ + Δd``, ``Δd ∈ D_2`` (eq. 5)."""
    A_L = np.eye(Bd.shape[1]) - L @ Bd
    return rpi_set(A_L, D2, facets=facets)


def steady_disturbance_set(D1: Polytope, D_L: Polytope) -> Polytope:
    """``D_s = D_1 ⊕ (-D_L)`` (eq. 6)."""
    return D1.minkowski_sum(-D_L)


def tube_disturbance_set(Bd: np.ndarray, D1: Polytope, D_L: Polytope | None) -> Polytope:
    """``W_L = B_d (D_1 ⊕ (-D_1) ⊕ D_L)``, the disturbance of the error system (15);
    ``D_L`` None: ``B_d (D_1 ⊕ (-D_1))``, for ``D_s = D_1`` (``[sets] D_s = "D1"``)."""
    W = D1.minkowski_sum(-D1)
    return (W if D_L is None else W.minkowski_sum(D_L)).linear_map(Bd)


#: Facets that the template refinement of S_K may add to the plain template's set.
TUBE_EXTRA_FACETS = 8


def tube_set(A: np.ndarray, B: np.ndarray, K: np.ndarray, W_L: Polytope, facets: int,
             template: str = "refined") -> RpiResult:
    """``S_K``: RPI set of ``e+ = A_K e + w``, ``w ∈ W_L`` (eq. 15), ``A_K = A + B K``.

    The rows of K are facet normals of the template, so that ``K S_K``, which tightens U into
    Ū, is as small as the template allows (in more than two dimensions with their images
    ``K A_K^i``, which make the support along K follow Raković's sum). The template is then
    refined by up to :data:`TUBE_EXTRA_FACETS` facets towards an excess of at most 3 % over
    Raković's outer approximation in every direction (:func:`rpi_set`). With ``template``
    "compact" a channel of more than two dimensions keeps the compact template's set, without
    that refinement (``[sets] tube_template``).
    """
    return rpi_set(A + B @ K, W_L, facets=facets, directions=K,
                   extra_facets=TUBE_EXTRA_FACETS, compact=template == "compact")


def tightened_sets(X: Polytope, U: Polytope, S_K: Polytope, K: np.ndarray):
    """``X̄ = X ⊖ S_K`` and ``Ū = U ⊖ K S_K`` (eq. 16); an empty one raises."""
    X_bar = X.pontryagin_difference(S_K)
    U_bar = U.pontryagin_difference(S_K, K)
    for name, s, full in (("X̄ = X ⊖ S_K", X_bar, X), ("Ū = U ⊖ K S_K", U_bar, U)):
        _, radius = s.chebyshev()
        if radius < LP_TOL:
            worst = int(np.argmin(s.b))
            raise CertificationError(
                f"{name} is empty: the tube eats the constraint set (Chebyshev radius "
                f"{radius:.3g}; row {worst} keeps {s.b[worst]:.4g} of {full.b[worst]:.4g}). "
                "Shrink D_1 or D_2, or choose a K with a smaller tube",
                check=name.split(" ")[0], margin=float(radius))
    return X_bar, U_bar


def augmented_system(A: np.ndarray, B: np.ndarray, K_bar: np.ndarray) -> np.ndarray:
    """``A_a`` of eq. (19), acting on ``x_a = col(x̄_N, x_s, u_s)``."""
    n, m = B.shape
    AK = A + B @ K_bar
    return np.block([
        [AK, np.eye(n) - AK, np.zeros((n, m))],
        [np.zeros((n, n)), np.eye(n), np.zeros((n, m))],
        [np.zeros((m, 2 * n)), np.eye(m)],
    ])


def admissible_augmented_set(X_bar: Polytope, U_bar: Polytope, K_bar: np.ndarray,
                             lam: float) -> Polytope:
    """``X_a = {x_a ∈ X̄ × λX̄ × λŪ | [K̄, -K̄, I] x_a ∈ Ū}`` (after eq. 20)."""
    m = U_bar.dim
    box = X_bar.cartesian(X_bar.scaled(lam)).cartesian(U_bar.scaled(lam))
    terminal_input = U_bar.preimage(np.hstack([K_bar, -K_bar, np.eye(m)]))
    return Polytope.intersect(box, terminal_input)


def invariant_set_for_tracking(A: np.ndarray, B: np.ndarray, K_bar: np.ndarray,
                               X_bar: Polytope, U_bar: Polytope, lam: float,
                               desc: str = "Θ (Gilbert-Tan)"):
    """``Θ``: the maximal set with ``A_a Θ ⊆ Θ ⊆ X_a`` (eq. 20), finitely determined for λ < 1.

    Returns ``(Θ, steps)``.
    """
    X_a = admissible_augmented_set(X_bar, U_bar, K_bar, lam)
    return maximal_admissible_set(augmented_system(A, B, K_bar), X_a, desc=desc)


def terminal_set(Theta: Polytope, U_s: Polytope, x_s: np.ndarray, n: int) -> Polytope:
    """``X̄_f(x_s) = {x̄_N | col(x̄_N, x_s, u_s) ∈ Θ for all u_s ∈ U_s}`` (eq. 21)."""
    H1, H2, H3 = Theta.A[:, :n], Theta.A[:, n:2 * n], Theta.A[:, 2 * n:]
    return Polytope.from_halfspaces(H1, Theta.b - H2 @ x_s - U_s.support(H3))


def deoa_set(A, B, Bd, C, X_s: Polytope, U_s: Polytope, d_s: np.ndarray) -> Polytope:
    """DEOA set ``Y_s(d_s)`` (eq. 9), by the inverse of Assumption 17.

    With ``M = [[A - I, B], [C, 0]]`` nonsingular, ``(x_s, u_s) = M^{-1} (-B_d d_s, y_s)``,
    so ``Y_s(d_s)`` is the preimage of ``X_s × U_s`` under that affine map of ``y_s``.
    """
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    M = np.block([[A - np.eye(n), B], [C, np.zeros((p, m))]])
    Minv = np.linalg.inv(M)
    G, g = Minv[:, n:], Minv[:, :n] @ (-Bd @ d_s)
    S = X_s.cartesian(U_s)
    return Polytope.from_halfspaces(S.A @ G, S.b - S.A @ g)


def sum_margin(outer: Polytope, parts: list, maps: list) -> float:
    """``min_i b_i - Σ_k h_{P_k}(M_kᵀ a_i)`` by LPs: ``>= 0`` iff ``⊕_k M_k P_k ⊆ outer``."""
    h = sum(P.support_lp(outer.A @ M) for P, M in zip(parts, maps))
    return float(np.min(outer.b - h))


def minkowski_margin(total: Polytope, parts: list[Polytope], maps: list[np.ndarray] | None = None):
    """Check ``total = M_1 P_1 ⊕ ... ⊕ M_k P_k`` both ways by LPs; returns the worst margin.

    ``⊇``: every facet offset of ``total`` bounds the sum of the parts' supports. ``⊆``: every
    vertex of ``total`` is ``Σ M_i p_i`` for some ``p_i ∈ P_i`` (one feasibility LP each).
    """
    maps = maps or [np.eye(total.dim)] * len(parts)
    outer = sum_margin(total, parts, maps)
    product = reduce(Polytope.cartesian, parts)
    A_eq = np.hstack(maps)
    k = A_eq.shape[0]
    # Feasibility with slack: minimise the residual t of |Σ M_i p_i - v| <= t, per vertex v.
    A_full = np.block([
        [product.A, np.zeros((product.n_facets, 1))],
        [A_eq, -np.ones((k, 1))],
        [-A_eq, -np.ones((k, 1))],
    ])
    cost = np.r_[np.zeros(A_eq.shape[1]), -1.0]
    worst = 0.0
    for v in total.vertices:
        val, _ = lp_max(cost, A_full, np.r_[product.b, v, -v])
        worst = max(worst, -val)
    return min(outer, -worst)


@dataclass(frozen=True)
class Assumption7:
    """Result of the exact check of (8): ``(A - I) X_s ⊕ B U_s ⊇ -B_d D_s``."""

    holds: bool
    #: Largest ``t`` with ``t (-B_d D_s)`` still covered (``t > 1`` holds with margin t - 1).
    scale: float
    worst_vertex: list
    vertices_checked: int

    @property
    def margin(self) -> float:
        return self.scale - 1.0


def assumption7(A, B, Bd, X_s: Polytope, U_s: Polytope, D_s: Polytope) -> Assumption7:
    """Check Assumption 7 at every vertex ``v`` of ``-B_d D_s`` by one LP each.

    Each LP maximises ``t`` over ``(x, u, t)`` with ``(A - I) x + B u = t v``, ``x ∈ X_s``,
    ``u ∈ U_s``; the assumption holds iff ``min_v t_v >= 1``.
    """
    n, m = B.shape
    S = X_s.cartesian(U_s)
    A_ub = np.hstack([S.A, np.zeros((S.n_facets, 1))])
    AB = np.hstack([A - np.eye(n), B])
    vertices = np.unique(np.round(-(D_s.vertices @ Bd.T), 14), axis=0)
    worst_t, worst_v = np.inf, None
    for v in vertices:
        if np.linalg.norm(v) < 1e-14:
            continue
        val, _ = lp_max(np.r_[np.zeros(n + m), 1.0], A_ub, S.b,
                        A_eq=np.hstack([AB, -v[:, None]]), b_eq=np.zeros(n))
        if val < worst_t:
            worst_t, worst_v = val, v
    worst_t = float(max(worst_t, 0.0)) if np.isfinite(worst_t) else 0.0
    return Assumption7(holds=worst_t >= 1.0 - LP_TOL, scale=worst_t,
                       worst_vertex=[] if worst_v is None else worst_v.tolist(),
                       vertices_checked=len(vertices))

