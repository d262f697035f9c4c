"""H-polytopes and the set algebra of tube MPC.

Linear programs go through scipy's HiGHS (``linprog(method="highs")``); conversions between
the H- and V-representation go through pycddlib. A :class:`Polytope` is the bounded set
``{x | A x <= b}`` with unit-norm rows, so that every row offset ``b_i`` is a distance and every
tolerance below is in the units of the set.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import cdd
import numpy as np
from scipy.optimize import linprog

from apc_codegen.errors import NumericalError

__all__ = ["Polytope", "lp_max", "LP_TOL"]

#: Tolerance of LP-based decisions (redundancy, containment), in the units of the set.
LP_TOL = 1e-9
#: Rows closer than this (after normalisation) are treated as the same half-space.
_ROW_TOL = 1e-10


#: HiGHS's feasibility tolerances, tighter than its defaults (1e-7): every set is checked to
#: LP_TOL = 1e-9, and with the defaults a polytope's support along its own facet normal could
#: exceed the facet's offset by 3e-8 (the drone's vertical Θ failed its invariance check so).
_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def lp_max(c: np.ndarray, A: np.ndarray, b: np.ndarray, A_eq=None, b_eq=None):
    """Maximise ``c @ x`` over ``{A x <= b, A_eq x = b_eq}`` with HiGHS.

    Returns
    -------
    (value, x) : tuple
        ``value`` is ``-inf`` for an infeasible and ``+inf`` for an unbounded problem
        (``x`` is then ``None``).
    """
    res = linprog(-np.asarray(c, float), A_ub=A, b_ub=b, A_eq=A_eq, b_eq=b_eq,
                  bounds=(None, None), method="highs", options=_HIGHS)
    if res.status == 0:
        return -res.fun, res.x
    if res.status == 2:
        return -np.inf, None
    if res.status == 3:
        return np.inf, None
    raise NumericalError(f"HiGHS failed on an LP of {len(c)} variables: {res.message}")


def _normalised(A: np.ndarray, b: np.ndarray):
    """Scale rows to unit norm, drop void rows ``0 x <= b`` (b >= 0), merge duplicates."""
    A = np.atleast_2d(np.asarray(A, float))
    b = np.asarray(b, float).reshape(-1)
    norms = np.linalg.norm(A, axis=1)
    void = norms < 1e-14
    if np.any(b[void] < -LP_TOL):
        raise NumericalError("a row 0 x <= b with b < 0 makes the set empty")
    A, b, norms = A[~void], b[~void], norms[~void]
    A, b = A / norms[:, None], b / norms
    keep: list[int] = []
    for i in range(len(b)):
        dup = [j for j in keep if np.max(np.abs(A[j] - A[i])) < _ROW_TOL]
        if dup:
            j = dup[0]
            b[j] = min(b[j], b[i])
        else:
            keep.append(i)
    return A[keep], b[keep]


def _frame(lower: np.ndarray, upper: np.ndarray):
    """Centre and per-coordinate half-range (never zero) of a bounding box."""
    centre = 0.5 * (lower + upper)
    half = 0.5 * (upper - lower)
    return centre, np.where(half > 1e-12 * max(1.0, float(np.max(half))), half, 1.0)


@dataclass(frozen=True, eq=False)
class Polytope:
    """A bounded polytope ``{x | A x <= b}`` in H-representation.

    Build one with :meth:`from_halfspaces`, :meth:`box` or :meth:`from_vertices`; the plain
    constructor takes rows that are already normalised.
    """

    A: np.ndarray
    b: np.ndarray

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_halfspaces(cls, A, b) -> "Polytope":
        """The set ``{x | A x <= b}``; rows are normalised and duplicates merged."""
        A, b = _normalised(A, b)
        return cls(A, b)

    @classmethod
    def box(cls, lower: Sequence[float], upper: Sequence[float]) -> "Polytope":
        """The box ``lower <= x <= upper``."""
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        n = lower.size
        return cls.from_halfspaces(np.vstack([np.eye(n), -np.eye(n)]), np.r_[upper, -lower])

    @classmethod
    def from_vertices(cls, V: np.ndarray) -> "Polytope":
        """The convex hull of the rows of ``V`` (full-dimensional or not)."""
        V = np.atleast_2d(np.asarray(V, float))
        # cdd works in floating point: give it coordinates of unit range around the centre,
        # rounded to 1e-9 of that range (near-duplicate points otherwise yield wrong hulls).
        centre, scale = _frame(V.min(axis=0), V.max(axis=0))
        Vs = np.unique(np.round((V - centre) / scale, 9), axis=0)
        gens = cdd.matrix_from_array(np.hstack([np.ones((len(Vs), 1)), Vs]).tolist(),
                                     rep_type=cdd.RepType.GENERATOR)
        # Floating-point cdd builds a wrong hull from many redundant points; drop them first.
        cdd.matrix_canonicalize(gens)
        ineq = cdd.copy_inequalities(cdd.polyhedron_from_matrix(gens))
        H = np.array(ineq.array, float).reshape(-1, V.shape[1] + 1)
        lin = sorted(ineq.lin_set)
        # cdd rows read 0 <= b + A' y, i.e. -A' y <= b; equalities become two inequalities.
        A, b = -H[:, 1:], H[:, 0]
        A, b = np.vstack([A, -A[lin]]), np.r_[b, -b[lin]]
        if A.size and np.max(A @ Vs.T - b[:, None]) > 1e-7 * max(1.0, np.abs(A).max()):
            raise NumericalError(f"cdd's hull of {len(Vs)} points leaves some outside "
                                 f"(by {np.max(A @ Vs.T - b[:, None]):.3g}); the set is too "
                                 "degenerate for floating-point vertex enumeration")
        # Back to x = centre + scale * y:  (A / scale) x <= b + (A / scale) centre.
        A = A / scale
        P = cls.from_halfspaces(A, b + A @ centre)
        kept = np.array(gens.array, float).reshape(-1, V.shape[1] + 1)[:, 1:]
        P.__dict__["vertices"] = centre + scale * kept
        return P

    # ------------------------------------------------------------------ basic facts
    @property
    def dim(self) -> int:
        return self.A.shape[1]

    @property
    def n_facets(self) -> int:
        return self.A.shape[0]

    @cached_property
    def vertices(self) -> np.ndarray:
        """Vertices by cdd's double description, in a frame scaled to the bounding box."""
        h = self.support_lp(np.vstack([np.eye(self.dim), -np.eye(self.dim)]))
        if not np.all(np.isfinite(h)):
            raise NumericalError("the polytope is empty or unbounded")
        centre, scale = _frame(-h[self.dim:], h[:self.dim])
        As = self.A * scale
        H = np.hstack([(self.b - self.A @ centre)[:, None], -As])
        mat = cdd.matrix_from_array(H.tolist(), rep_type=cdd.RepType.INEQUALITY)
        cdd.matrix_canonicalize(mat)
        gens = np.array(cdd.copy_generators(cdd.polyhedron_from_matrix(mat)).array, float)
        if gens.size == 0:
            return np.zeros((0, self.dim))
        if np.any(np.abs(gens[:, 0]) < 0.5):
            raise NumericalError("the polytope is unbounded (cdd found a ray)")
        return centre + scale * (gens[:, 1:] / gens[:, :1])

    def support(self, directions: np.ndarray) -> np.ndarray:
        """Support function ``h(c) = max_{x in P} c @ x`` for each row ``c``, from vertices."""
        D = np.atleast_2d(np.asarray(directions, float))
        return np.max(self.vertices @ D.T, axis=0)

    def support_lp(self, directions: np.ndarray) -> np.ndarray:
        """Support function by one HiGHS LP per direction (independent of :attr:`vertices`)."""
        D = np.atleast_2d(np.asarray(directions, float))
        return np.array([lp_max(c, self.A, self.b)[0] for c in D])

    def contains(self, x: np.ndarray, tol: float = LP_TOL) -> bool:
        return bool(np.all(self.A @ np.asarray(x, float) <= self.b + tol))

    def chebyshev(self):
        """Centre and radius of the largest ball inside; radius < 0 means empty."""
        n = self.dim
        c = np.r_[np.zeros(n), 1.0]
        A = np.hstack([self.A, np.ones((self.n_facets, 1))])
        val, z = lp_max(c, A, self.b)
        if not np.isfinite(val):
            return np.zeros(n), (-np.inf if val < 0 else np.inf)
        return z[:n], val

    def is_empty(self) -> bool:
        return self.chebyshev()[1] < LP_TOL

    # ------------------------------------------------------------------ set algebra
    def scaled(self, t: float) -> "Polytope":
        """``t P`` for ``t > 0``."""
        return Polytope(self.A, t * self.b)

    def __neg__(self) -> "Polytope":
        return Polytope(-self.A, self.b)

    def preimage(self, M: np.ndarray) -> "Polytope":
        """``{x | M x in P}``."""
        return Polytope.from_halfspaces(self.A @ M, self.b)

    def linear_map(self, M: np.ndarray) -> "Polytope":
        """``M P``; an invertible square map is exact in H-form, any other goes through vertices."""
        M = np.atleast_2d(np.asarray(M, float))
        if M.shape[0] == M.shape[1] and np.linalg.cond(M) < 1e12:
            return Polytope.from_halfspaces(self.A @ np.linalg.inv(M), self.b)
        return Polytope.from_vertices(self.vertices @ M.T)

    def minkowski_sum(self, other: "Polytope") -> "Polytope":
        """``P ⊕ Q`` as the hull of all vertex sums."""
        V = (self.vertices[:, None, :] + other.vertices[None, :, :]).reshape(-1, self.dim)
        return Polytope.from_vertices(V)

    def pontryagin_difference(self, other: "Polytope", M: np.ndarray | None = None) -> "Polytope":
        """``P ⊖ M Q = {x | x ⊕ M Q ⊆ P}``, exact by support functions (eq. 16).

        ``M`` defaults to the identity; ``Ū = U ⊖ K S_K`` is ``U.pontryagin_difference(S_K, K)``.
        """
        dirs = self.A if M is None else self.A @ M
        return Polytope(self.A, self.b - other.support(dirs))

    def cartesian(self, other: "Polytope") -> "Polytope":
        """``P × Q``."""
        n, m = self.dim, other.dim
        A = np.block([[self.A, np.zeros((self.n_facets, m))],
                      [np.zeros((other.n_facets, n)), other.A]])
        return Polytope(A, np.r_[self.b, other.b])

    def minimal(self) -> "Polytope":
        """The same set without redundant rows (one HiGHS LP per row)."""
        keep = np.ones(self.n_facets, bool)
        for i in range(self.n_facets):
            keep[i] = False
            A, b = self.A[keep], self.b[keep]
            # The relaxed row keeps the LP bounded while row i is left out.
            val, _ = lp_max(self.A[i], np.vstack([A, self.A[i]]), np.r_[b, self.b[i] + 1.0])
            keep[i] = val > self.b[i] + LP_TOL
        return Polytope(self.A[keep], self.b[keep])

    def containment_margin(self, other: "Polytope", M: np.ndarray | None = None) -> float:
        """``min_i b_i - h_{M Q}(a_i)``: ``>= 0`` iff ``M Q ⊆ P`` (Q = ``other``)."""
        dirs = self.A if M is None else self.A @ M
        h = other.support_lp(dirs)
        return float(np.min(self.b - h))

    def embed(self, n: int, index: Sequence[int]) -> "Polytope":
        """The cylinder of this set in ``R^n`` with its coordinates at ``index``."""
        A = np.zeros((self.n_facets, n))
        A[:, list(index)] = self.A
        return Polytope(A, self.b.copy())

    @staticmethod
    def intersect(*sets: "Polytope") -> "Polytope":
        """``P_1 ∩ P_2 ∩ ...`` of sets in the same space."""
        return Polytope.from_halfspaces(np.vstack([s.A for s in sets]),
                                        np.concatenate([s.b for s in sets]))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        return {"A": self.A.tolist(), "b": self.b.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Polytope":
        return cls(np.asarray(d["A"], float).reshape(-1, len(d["A"][0]) if d["A"] else 0),
                   np.asarray(d["b"], float))
