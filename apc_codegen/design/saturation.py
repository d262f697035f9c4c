"""Saturation of the applied input to the input constraint set U.

Eq. (12), ``u = ū0 + K (x - x̄0)``, lies in U whenever the plant follows the model (Ū ⊕ K S_K
⊆ U, eq. 16). When it does not (a state far from the prediction, the shifted solution of A.1
on a state the tube does not cover), ``K (x - x̄0)`` is unbounded. Every controller therefore
saturates the input it returns, and so does the generated C (``templates/apc_controller.c.j2``
implements exactly what :meth:`InputSaturation.apply` does):

- U a box (every row of ``A u <= b`` constrains one input: the usual case, and every design
  given as ``{lower, upper}``): each input is clamped to its interval, the Euclidean
  projection onto the box (a saturated roll does not scale the thrust down);
- U a general polytope: ``u`` is scaled towards the origin (U is a C-set: the origin, the
  operating point, is inside) by the largest factor in (0, 1] that brings it into U. This
  keeps the direction of ``u``, needs no iterative solver, and is exact up to rounding.

A non-finite input component becomes 0 (inside U) with the excess :data:`INF`.

The excess is ``max_i max(0, a_i u - b_i)`` over the unit-norm rows of U: the largest
distance of the unsaturated ``u`` to one of U's half-spaces, for a box the largest distance
of one component to its interval; 0 exactly when ``u`` lies in U. A step is *saturated* when
its excess is > 0 (the input changed).
"""

from __future__ import annotations

import numpy as np

from apc_codegen.design.polytope import Polytope

__all__ = ["InputSaturation", "INF"]

#: The excess reported for a non-finite input (the C code's APC_INFTY).
INF = 1e30


class InputSaturation:
    """Saturation to one polytope U (rows as :class:`Polytope` keeps them: unit norm).

    Attributes
    ----------
    box : tuple of numpy.ndarray or None
        ``(lower, upper)`` when U is a box, else None.
    """

    def __init__(self, U: Polytope):
        self.A, self.b = np.asarray(U.A, float), np.asarray(U.b, float)
        self.dim = self.A.shape[1]
        self.box = _box_of(self.A, self.b)

    @property
    def is_box(self) -> bool:
        return self.box is not None

    def excess(self, u) -> float:
        """How far ``u`` lies outside U (0 inside), see the module docstring."""
        u = np.asarray(u, float).reshape(self.dim)
        if not np.all(np.isfinite(u)):
            return INF
        if self.box is not None:
            lo, hi = self.box
            return float(max(0.0, np.max(u - hi), np.max(lo - u)))
        return float(max(0.0, np.max(self.A @ u - self.b)))

    def apply(self, u) -> tuple[np.ndarray, bool, float]:
        """``(u saturated to U, saturated, excess)`` of the unsaturated input ``u``."""
        u = np.array(u, float).reshape(self.dim)
        finite = np.isfinite(u)
        excess = self.excess(u)
        if not finite.all():
            u = np.where(finite, u, 0.0)
        if self.box is not None:
            lo, hi = self.box
            u = np.minimum(np.maximum(u, lo), hi)
        else:
            Au = self.A @ u
            over = Au > self.b
            if over.any():
                u = u * float(np.min(self.b[over] / Au[over]))
        return u, excess > 0.0, excess


def _box_of(A: np.ndarray, b: np.ndarray):
    """(lower, upper) if every row of ``A u <= b`` bounds one coordinate, else None."""
    if A.size == 0 or np.any(np.count_nonzero(A, axis=1) != 1):
        return None
    m = A.shape[1]
    lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
    for a, beta in zip(A, b):
        j = int(np.flatnonzero(a)[0])
        if a[j] > 0:
            hi[j] = min(hi[j], beta / a[j])
        else:
            lo[j] = max(lo[j], beta / a[j])
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        return None
    return lo, hi
