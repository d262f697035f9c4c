"""Invariant sets of linear systems: template RPI sets and the maximal admissible set.

Both algorithms keep their cost and facet count bounded, which matters for the drone, whose
closed loop has a spectral radius of 0.9895:

* :func:`rpi_set` returns a robust positively invariant polytope with a *fixed* set of facet
  normals (a template), scaled so that invariance holds exactly. The shape comes from the
  support function of Raković et al. (2005)'s outer approximation of the minimal RPI set, which
  is cheap to evaluate however many terms it needs.
* :func:`maximal_admissible_set` is Gilbert & Tan (1991): it adds the rows ``H A^k`` one step at
  a time, skips each row that an LP proves redundant, and stops at the first step that adds
  nothing (finite determination holds when the constraint set is contracted, e.g. by λ < 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from apc_codegen.design.polytope import LP_TOL, Polytope, lp_max
from apc_codegen.errors import CertificationError, NumericalError

__all__ = ["template_directions", "modal_directions", "rakovic_support", "rpi_set", "RpiResult",
           "excess_max",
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


def excess_max(A: np.ndarray, W: Polytope, S: Polytope, count: int = 2000, seed: int = 0,
               alpha: float = 1e-3) -> float:
    """Largest relative excess ``max_c h_S(c) / h_R(c) - 1`` of ``S`` over Raković's outer
    approximation R of the mRPI set, over ``count`` unit directions drawn uniformly on the
    sphere (a fixed seed: reproducible) plus S's own facet normals, the axes and the
    diagonals ±e_i ± e_j. Measured in every direction, not only along the template's rows,
    so a template that misses a direction shows it (a sample: the true maximum can lie a
    little higher between the directions)."""
    n = A.shape[0]
    rng = np.random.default_rng(seed)
    E = np.eye(n)
    diagonals = [E[i] + sign * E[j] for i in range(n) for j in range(i + 1, n)
                 for sign in (1.0, -1.0)]
    D = np.vstack([rng.standard_normal((count, n)), S.A, E, *diagonals])
    D = _unit_rows(np.vstack([D, -D]))
    h_R, _ = rakovic_support(A, W, D, alpha)
    return float(np.max(S.support(D) / h_R) - 1.0)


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
            descent_steps: int = 40) -> RpiResult:
    """A robust positively invariant polytope ``A S ⊕ W ⊆ S`` with a template of facets.

    For a shape ``S(b) = {x | C x <= b}`` the invariance condition reads, row by row,
    ``γ a_j + h_W(c_j) <= γ b_j`` with ``a_j = h_{A S(b)}(c_j)``, so the smallest RPI scaling
    is ``γ* = max_j h_W(c_j) / (b_j - a_j)`` when every ``a_j < b_j``. Starting from the
    template hull of Raković's approximation, the shape is refined by ``b <- a + h_W(C)`` and the
    smallest resulting ``γ* S(b)`` is kept.

    In more than two dimensions that start may not be contractive (a slow mode beside a
    rotating pair). Then the modal rows alone (:func:`modal_directions`), which are, give an
    RPI seed; every template row is put at the seed's support and the one-step map
    ``b <- h_{A S(b)}(C) + h_W(C)`` is iterated ``descent_steps`` times. From an RPI set that
    map only shrinks the set and keeps it RPI, so every iterate is a valid tube.

    ``directions`` are extra facet normals to include (the rows of K, so that the input
    tube K S_K is tight).
    """
    n = A.shape[0]
    box_dirs = np.vstack([np.eye(n), -np.eye(n)])
    h_box, s = rakovic_support(A, W, box_dirs, alpha)
    scale = np.maximum(0.5 * (h_box[:n] + h_box[n:]), 1e-12)
    C = template_directions(n, facets, scale, A)
    if directions is not None and len(directions):
        C = _unique_rows(np.vstack([C, _unit_rows(np.vstack([directions, -directions]))]))
    h_ref, _ = rakovic_support(A, W, C, alpha)
    best, best_excess = _scaled_shape(A, W, C, h_ref, refinements)
    if best is None and n > 2:
        M = _unit_rows(modal_directions(A, facets))
        seed, _ = _scaled_shape(A, W, M, rakovic_support(A, W, M, alpha)[0], refinements)
        if seed is not None:
            hW, b = W.support(C), seed.support(C)
            for _ in range(descent_steps):
                b = Polytope(C, b).support(C @ A) + hW
            best, best_excess = Polytope(C, b), float(np.max(b / h_ref))
    if best is None:
        raise NumericalError("the template RPI computation found no contractive shape; "
                             "increase [sets] template_facets")
    best = best.minimal()
    return RpiResult(best, s, best_excess, invariance_margin(A, best, W))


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
