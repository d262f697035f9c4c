"""Invariant sets of linear systems: template RPI sets and the maximal admissible set.

Both algorithms keep their cost and facet count bounded, which matters for the drone, whose
closed loop has a spectral radius of 0.9895:

* :func:`rpi_set` returns a robust positively invariant polytope with a *fixed* set of facet
  normals (a template): the smallest RPI set of that template, the fixed point of its support
  recursion, by one HiGHS LP (Trodden 2016). Optionally it then refines the template within a
  facet budget, adding the directions in which the set exceeds the support function of
  Raković et al. (2005)'s outer approximation of the minimal RPI set the most (that support is
  cheap to evaluate however many terms it needs).
* :func:`maximal_admissible_set` is Gilbert & Tan (1991): it adds the rows ``H A^k`` one step at
  a time, skips each row that an LP proves redundant, and stops at the first step that adds
  nothing (finite determination holds when the constraint set is contracted, e.g. by λ < 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog
from tqdm import tqdm

from apc_codegen.design.polytope import LP_TOL, Polytope, lp_max
from apc_codegen.errors import CertificationError, NumericalError

__all__ = ["template_directions", "modal_directions", "rakovic_support", "rpi_set", "RpiResult",
           "excess_max", "template_fixed_point", "EXCESS_TARGET",
           "maximal_admissible_set", "spectral_radius"]


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(np.atleast_2d(M)))))


def template_directions(n: int, count: int, scale: np.ndarray,
                        A: np.ndarray | None = None) -> np.ndarray:
    """Unit facet normals of a template polytope in ``R^n``.

    In 2-D: ``count`` normals equally spaced in angle in the frame scaled by ``scale`` (the
    half-widths of the set to be wrapped), so the facets follow an elongated set; in higher
    dimensions: ``±e_i`` and ``±e_i ± e_j`` in that frame and, when the dynamics ``A`` are
    given, its modal directions (:func:`modal_directions`). The axis normals are always present.
    """
    if n == 1:
        dirs = np.array([[1.0], [-1.0]])
    elif n == 2:
        t = 2 * np.pi * np.arange(count) / count
        dirs = np.vstack([np.c_[np.cos(t), np.sin(t)], np.eye(2), -np.eye(2)])
    else:
        eye = np.eye(n)
        rows = [eye, -eye]
        for i in range(n):
            for j in range(i + 1, n):
                for si in (1, -1):
                    for sj in (1, -1):
                        rows.append((si * eye[i] + sj * eye[j])[None, :])
        dirs = np.vstack(rows)
    dirs = dirs / np.asarray(scale, float)[None, :]
    if A is not None and n > 2:
        dirs = np.vstack([dirs, modal_directions(A, count)])
    return _unique_rows(_unit_rows(dirs))


def modal_directions(A: np.ndarray, count: int) -> np.ndarray:
    """Normals that ``x+ = A x`` maps onto themselves: ``±w`` for each real left eigenvector
    ``w`` (``w A = λ w``), and ``count`` normals equally spaced in angle in the plane of each
    complex pair (``A`` turns that plane by the pair's angle and shrinks it by its modulus).

    A template without them is not contractive in more than two dimensions when ``A`` has a
    slow mode (the drone's lateral channel with its attitude loop: |λ| = 0.99 beside a
    rotating pair), because the support along ``c A`` then exceeds the support along ``c``.
    """
    lam, W = np.linalg.eig(A.T)            # columns: left eigenvectors of A
    rows = []
    for k in np.argsort(-np.abs(lam), kind="stable"):
        w = W[:, k]
        if abs(lam[k].imag) < 1e-12:
            v = np.real(w) / np.linalg.norm(np.real(w))
            rows += [v, -v]
        elif lam[k].imag > 0:
            t = 2 * np.pi * np.arange(count) / count
            rows += list(np.outer(np.cos(t), np.real(w)) + np.outer(np.sin(t), np.imag(w)))
    return np.array(rows) if rows else np.zeros((0, A.shape[0]))


def _rakovic_horizon(A: np.ndarray, W: Polytope, alpha: float, max_terms: int) -> int:
    """Smallest ``s`` with ``A^s W ⊆ α W`` (Raković et al. 2005, eq. 5)."""
    if np.any(W.b <= 1e-12):
        raise CertificationError(
            "the disturbance set of an RPI computation does not contain the origin in its "
            f"interior (smallest facet offset {W.b.min():.3g}); enlarge D_1 or D_2",
            check="W (RPI)", margin=float(W.b.min()))
    As = np.eye(A.shape[0])
    for s in range(1, max_terms + 1):
        As = A @ As
        if np.all(W.support(W.A @ As) <= alpha * W.b):
            return s
    raise NumericalError(f"no s <= {max_terms} with A^s W ⊆ {alpha} W (ρ(A) = "
                         f"{spectral_radius(A):.4f}); the RPI set would not be bounded in time")


def rakovic_support(A: np.ndarray, W: Polytope, directions: np.ndarray,
                    alpha: float = 1e-3, max_terms: int = 20000):
    """Support of Raković's outer approximation ``(1-α)^-1 ⊕_{i<s} A^i W`` of the mRPI set.

    Returns ``(h, s)``: the support in each direction and the number of terms.
    """
    s = _rakovic_horizon(A, W, alpha, max_terms)
    C = np.atleast_2d(directions).copy()
    h = np.zeros(len(C))
    for _ in range(s):
        h += W.support(C)
        C = C @ A
    return h / (1.0 - alpha), s


#: The largest excess over Raković's outer approximation in any direction that the template
#: refinement of :func:`rpi_set` aims for (3 %).
EXCESS_TARGET = 0.03


def sample_directions(n: int, count: int, seed: int, extra: np.ndarray | None = None):
    """``count`` unit directions drawn uniformly on the sphere (a fixed seed: reproducible),
    the axes, the diagonals ``e_i ± e_j`` and the rows of ``extra``, each with its negative."""
    rng = np.random.default_rng(seed)
    E = np.eye(n)
    diagonals = [E[i] + sign * E[j] for i in range(n) for j in range(i + 1, n)
                 for sign in (1.0, -1.0)]
    parts = [rng.standard_normal((count, n)), E, *diagonals]
    if extra is not None:
        parts.append(extra)
    D = np.vstack(parts)
    return _unit_rows(np.vstack([D, -D]))


def excess_max(A: np.ndarray, W: Polytope, S: Polytope, count: int = 2000, seed: int = 0,
               alpha: float = 1e-3) -> float:
    """Largest relative excess ``max_c h_S(c) / h_R(c) - 1`` of ``S`` over Raković's outer
    approximation R of the mRPI set, over ``count`` unit directions drawn uniformly on the
    sphere (a fixed seed: reproducible) plus S's own facet normals, the axes and the
    diagonals ±e_i ± e_j. Measured in every direction, not only along the template's rows,
    so a template that misses a direction shows it (a sample: the true maximum can lie a
    little higher between the directions). The template refinement of :func:`rpi_set`
    chooses its directions on another sample (another seed), so this one is an independent
    check of it."""
    D = sample_directions(A.shape[0], count, seed, S.A)
    h_R, _ = rakovic_support(A, W, D, alpha)
    return float(np.max(S.support(D) / h_R) - 1.0)


def template_fixed_point(A: np.ndarray, W: Polytope, C: np.ndarray) -> np.ndarray | None:
    """Offsets ``b`` of the smallest RPI set ``{x | C x <= b}`` of ``x+ = A x + w``, ``w ∈ W``,
    with the facet normals ``C`` fixed: the fixed point ``b = h_{A S(b)}(C) + h_W(C)``.

    One HiGHS LP (Trodden 2016, "A one-step approach to computing a polytopic robust
    positively invariant set"): maximise ``Σ ξ_j`` over ``ξ`` and one point ``x_j`` per row
    with ``ξ_j <= c_j A x_j + h_W(c_j)`` and ``C x_j <= ξ``. Every feasible ``ξ`` satisfies
    ``ξ <= T(ξ)`` for the monotone map ``T(b) = h_{A S(b)}(C) + h_W(C)``, and at the optimum
    no row can grow, so ``ξ* = T(ξ*)``. ``T`` is concave and positively homogeneous plus
    ``h_W > 0``, so that fixed point is unique and lies below every ``b`` with ``T(b) <= b``:
    it is the smallest RPI set of the template. Returns ``None`` when the LP is unbounded
    (the template is not contractive for ``A``: no RPI set of these normals exists).
    """
    m, n = C.shape
    h_W = W.support(C)
    CA = C @ A
    # Variables (ξ, x_1, ..., x_m). Row j: ξ_j - c_j A x_j <= h_W(c_j); block j: C x_j - ξ <= 0.
    first = sp.hstack([sp.eye(m), -sp.block_diag([CA[j:j + 1] for j in range(m)])])
    second = sp.hstack([-sp.vstack([sp.eye(m)] * m), sp.block_diag([C] * m)])
    res = linprog(np.r_[-np.ones(m), np.zeros(m * n)], A_ub=sp.vstack([first, second]).tocsc(),
                  b_ub=np.r_[h_W, np.zeros(m * m)], bounds=(None, None), method="highs")
    if res.status == 3:
        return None
    if res.status != 0:
        raise NumericalError(f"HiGHS failed on the template RPI LP ({m} rows in R^{n}): "
                             f"{res.message}")
    return res.x[:m]


@dataclass(frozen=True)
class RpiResult:
    """An RPI polytope with the facts of its computation."""

    set: Polytope
    rakovic_terms: int
    #: Largest ratio of the set's support to Raković's outer approximation (1.0 = as tight).
    excess_over_rakovic: float
    #: Verified margin ``min_j b_j - h_{A S ⊕ W}(c_j)`` (>= 0 means invariant).
    margin: float


def rpi_set(A: np.ndarray, W: Polytope, facets: int = 24, refinements: int = 8,
            alpha: float = 1e-3, directions: np.ndarray | None = None,
            descent_steps: int = 40, extra_facets: int = 0,
            target: float = EXCESS_TARGET, compact: bool = False) -> RpiResult:
    """A robust positively invariant polytope ``A S ⊕ W ⊆ S`` with a template of facets.

    The template is :func:`template_directions` plus ``±directions`` (the rows of K, so that
    the input tube K S_K is tight); the set is its smallest RPI set, the fixed point of the
    support recursion (:func:`template_fixed_point`, one LP), scaled by ``γ* (1 + 1e-9)``
    with ``γ* = max_j h_W(c_j) / (b_j - a_j)``, ``a_j = h_{A S(b)}(c_j)`` (``γ* = 1`` up to
    the LP's tolerance), so that invariance holds with margin.

    With ``extra_facets > 0`` the template is then refined (:func:`_refine`): the direction
    in which the set exceeds Raković's outer approximation the most is added with its image
    under ``A``, and the fixed point recomputed, until the excess is at most ``target`` or the
    set would have more than ``extra_facets`` facets beyond the first one. In more than two
    dimensions the refinement starts instead from a compact template (axes, 8 modal normals
    per rotating pair and the images ``c A^i`` of ``directions``, so that the support along
    them follows Raković's sum; see :func:`_images`), which leaves room for the added
    directions; the first set is kept if the refined one is not better. With ``compact`` (and
    ``directions``) the set in more than two dimensions is the compact template's own, not
    refined: fewer facets, as tight along ``directions`` and nearly so along the axes, looser
    in directions that neither give.

    If the template LP is unbounded (a template that is not contractive in more than two
    dimensions, when ``A`` has a slow mode beside a rotating pair), the modal rows alone
    (:func:`modal_directions`), which are, give an RPI seed; every template row is put at
    the seed's support and the one-step map ``b <- h_{A S(b)}(C) + h_W(C)`` is iterated
    ``descent_steps`` times. From an RPI set that map only shrinks the set and keeps it RPI.
    """
    n = A.shape[0]
    box_dirs = np.vstack([np.eye(n), -np.eye(n)])
    h_box, s = rakovic_support(A, W, box_dirs, alpha)
    scale = np.maximum(0.5 * (h_box[:n] + h_box[n:]), 1e-12)
    C = template_directions(n, facets, scale, A)
    extra = None
    if directions is not None and len(directions):
        extra = _unit_rows(np.vstack([directions, -directions]))
        C = _unique_rows(np.vstack([C, extra]))
    best = _fixed_point_set(A, W, C)
    if best is None:
        best = _descent_set(A, W, C, facets, refinements, alpha, descent_steps)
    if n > 2 and (extra_facets > 0 or compact):
        images = _images(A, W, directions, alpha) if extra is not None else np.zeros((0, n))
        start = _unique_rows(np.vstack([box_dirs, _unit_rows(modal_directions(A, 8)), images]))
        if compact:
            compact_set = _fixed_point_set(A, W, start)
            best = best if compact_set is None else compact_set
        else:
            best = _refine(A, W, start, best, best.n_facets + extra_facets, target, alpha)
    elif extra_facets > 0:
        best = _refine(A, W, best.A, best, best.n_facets + extra_facets, target, alpha)
    best = _verified_scaling(A, W, best)
    h_ref, _ = rakovic_support(A, W, best.A, alpha)
    return RpiResult(best, s, float(np.max(best.b / h_ref)), invariance_margin(A, best, W))


def _fixed_point_set(A: np.ndarray, W: Polytope, C: np.ndarray) -> Polytope | None:
    """The smallest RPI set of template ``C`` without its redundant rows (None: unbounded)."""
    b = template_fixed_point(A, W, C)
    return None if b is None else Polytope(C, b).minimal()


def _verified_scaling(A: np.ndarray, W: Polytope, S: Polytope) -> Polytope:
    """``γ* (1 + 1e-9) S`` with the smallest ``γ*`` that makes ``S`` RPI (see :func:`rpi_set`)."""
    b = S.support(S.A)
    a = Polytope(S.A, b).support(S.A @ A)
    if not np.all(b - a > 1e-12 * np.abs(b).max()):
        raise NumericalError("the template RPI set is not contractive")
    gamma = np.max(W.support(S.A) / (b - a)) * (1 + 1e-9)
    return Polytope(S.A, gamma * b)


def _images(A: np.ndarray, W: Polytope, directions: np.ndarray, alpha: float,
            tail: float = 0.2, max_terms: int = 30) -> np.ndarray:
    """``±c A^i`` for each row ``c`` of ``directions``, ``i = 0, 1, ...`` until Raković's
    support along ``c A^i`` is below ``tail`` of that along ``c``. The fixed point gives
    ``h_S(c) = Σ_{k<i} h_W(c A^k) + h_S(c A^i)``: exact but for the last term, so the excess
    along ``c`` is at most ``tail`` times the excess along ``c A^i``."""
    rows = []
    for c in np.atleast_2d(directions):
        h0 = rakovic_support(A, W, c[None, :], alpha)[0][0]
        ci = c.copy()
        for _ in range(max_terms):
            rows += [ci, -ci]
            ci = ci @ A
            if rakovic_support(A, W, ci[None, :], alpha)[0][0] < tail * h0:
                break
    return _unit_rows(np.array(rows))


def _refine(A: np.ndarray, W: Polytope, start: np.ndarray, incumbent: Polytope, budget: int,
            target: float, alpha: float, count: int = 4000, seed: int = 1,
            max_steps: int = 60) -> Polytope:
    """Greedy template refinement: from the template ``start``, add the direction ``c`` of the
    largest sampled excess over Raković's outer approximation, as ``±c`` and ``±c A`` (or
    fewer of them if the budget allows no more), and recompute the fixed point. Returns the
    set of the smallest sampled excess with at most ``budget`` facets among the iterates and
    ``incumbent``."""
    D = sample_directions(A.shape[0], count, seed)
    h_R, _ = rakovic_support(A, W, D, alpha)
    best, best_excess = incumbent, float(np.max(incumbent.support(D) / h_R)) - 1.0
    P = _fixed_point_set(A, W, start)
    for _ in range(max_steps):
        if P is None or P.n_facets > budget or best_excess <= target:
            break
        ratio = P.support(D) / h_R
        k = int(np.argmax(ratio))
        if ratio[k] - 1.0 < best_excess:
            best, best_excess = P, float(ratio[k]) - 1.0
        c = D[k]
        for new in (np.vstack([c, -c, c @ A, -(c @ A)]), np.vstack([c, -c]), c[None, :]):
            Q = _fixed_point_set(A, W, _unique_rows(np.vstack([P.A, _unit_rows(new)])))
            if Q is not None and Q.n_facets <= budget:
                break
        else:
            break
        P = Q
    return best


def _descent_set(A: np.ndarray, W: Polytope, C: np.ndarray, facets: int, refinements: int,
                 alpha: float, descent_steps: int) -> Polytope:
    """The fallback of :func:`rpi_set` for a template that is not contractive."""
    n = A.shape[0]
    h_ref, _ = rakovic_support(A, W, C, alpha)
    best, _ = _scaled_shape(A, W, C, h_ref, refinements)
    if best is None and n > 2:
        M = _unit_rows(modal_directions(A, facets))
        seed, _ = _scaled_shape(A, W, M, rakovic_support(A, W, M, alpha)[0], refinements)
        if seed is not None:
            hW, b = W.support(C), seed.support(C)
            for _ in range(descent_steps):
                b = Polytope(C, b).support(C @ A) + hW
            best = Polytope(C, b)
    if best is None:
        raise NumericalError("the template RPI computation found no contractive shape; "
                             "increase [sets] template_facets")
    return best.minimal()


def _unit_rows(M: np.ndarray) -> np.ndarray:
    M = np.atleast_2d(np.asarray(M, float))
    return M / np.linalg.norm(M, axis=1, keepdims=True)


def _unique_rows(M: np.ndarray) -> np.ndarray:
    """The rows of ``M`` without near-duplicates, in their first order (reproducible sets)."""
    out: list[np.ndarray] = []
    for d in M:
        if not any(np.max(np.abs(d - o)) < 1e-12 for o in out):
            out.append(d)
    return np.array(out)


def _scaled_shape(A: np.ndarray, W: Polytope, C: np.ndarray, h_ref: np.ndarray,
                  refinements: int) -> tuple[Polytope | None, float]:
    """The smallest ``γ* S(b)`` over the refinements of ``b = h_ref`` (see :func:`rpi_set`),
    with its largest ratio to ``h_ref``; ``(None, inf)`` if no shape was contractive."""
    hW = W.support(C)
    best, best_excess = None, np.inf
    b = h_ref.copy()
    for _ in range(refinements + 1):
        shape = Polytope(C, b)
        b = shape.support(C)                 # tighten rows that the other rows imply
        a = Polytope(C, b).support(C @ A)    # a_j = h_{A S(b)}(c_j)
        if np.all(b - a > 1e-12 * np.abs(b).max()):
            gamma = np.max(hW / (b - a)) * (1 + 1e-9)
            excess = float(np.max(gamma * b / h_ref))
            if excess < best_excess:
                best, best_excess = Polytope(C, gamma * b), excess
        b = a + hW
    return best, best_excess


def invariance_margin(A: np.ndarray, S: Polytope, W: Polytope | None = None) -> float:
    """``min_j b_j - max_{x in S} c_j A x - h_W(c_j)`` by HiGHS LPs (>= 0: ``A S ⊕ W ⊆ S``)."""
    CA = S.A @ A
    h = S.support_lp(CA)
    if W is not None:
        h = h + W.support_lp(S.A)
    return float(np.min(S.b - h))


def maximal_admissible_set(A: np.ndarray, X: Polytope, max_steps: int = 5000,
                           desc: str = "Gilbert-Tan") -> tuple[Polytope, int]:
    """The maximal positively invariant set of ``x+ = A x`` inside ``X`` (Gilbert & Tan 1991).

    Returns ``(O, k)`` where ``k`` is the determinedness index (the step that added nothing).
    """
    O_A, O_b = X.A.copy(), X.b.copy()
    H = X.A.copy()
    bar = tqdm(total=None, desc=desc, unit=" step", leave=False, disable=None)
    try:
        for k in range(1, max_steps + 1):
            H = H @ A
            added = False
            for h_row, b_i in zip(H, X.b):
                norm = np.linalg.norm(h_row)
                if norm < 1e-14:
                    continue
                c, d = h_row / norm, b_i / norm
                dup = np.max(np.abs(O_A - c), axis=1) < 1e-10
                if np.any(dup) and np.min(O_b[dup]) <= d + LP_TOL:
                    continue
                val, _ = lp_max(c, O_A, O_b)
                if not np.isfinite(val):
                    raise CertificationError(
                        "the invariant set for tracking is empty or unbounded "
                        f"(step {k} of Gilbert-Tan); check X̄, Ū and λ", check="Theta")
                if val > d + LP_TOL:
                    O_A, O_b = np.vstack([O_A, c]), np.r_[O_b, d]
                    added = True
            bar.update(1)
            bar.set_postfix(rows=len(O_b))
            if not added:
                return Polytope(O_A, O_b).minimal(), k
    finally:
        bar.close()
    raise NumericalError(f"Gilbert-Tan did not terminate within {max_steps} steps; "
                         "choose λ further from 1")
