"""Independent blocks of a parametric QP: variables and rows that no cost term or row couples.

The drone's P_N is two QPs in one: the vertical and the lateral channel share neither a cost
term nor a row (every set of the design is a product of the channels' sets), so its 22 x 147
problem is a 8-variable and a 14-variable one. An active-set iteration costs about n·m, so the
embedded target solves each block on its own (:mod:`apc_codegen.emit.targets`): the same
minimiser, since the QP is strictly convex and separable, at roughly half the work.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["Block", "qp_blocks", "COUPLING_TOL", "MIN_BLOCK_WORK"]

#: A cost entry below this fraction of the largest one is rounding of the condensing
#: (E'WE of two channels' maps), not a coupling: 1e-14 against 1e4 on the drone.
COUPLING_TOL = 1e-12

#: Blocks whose n·m is below this are merged: a solve's fixed cost (about 120 n·m units on a
#: Cortex-M, :data:`apc_codegen.emit.targets.COST`) would outweigh what the split saves.
MIN_BLOCK_WORK = 256


@dataclass(frozen=True)
class Block:
    """Variables ``vars`` and rows ``rows`` (indices into the QP's z and rows) of one block."""

    vars: np.ndarray
    rows: np.ndarray

    @property
    def work(self) -> int:
        return len(self.vars) * len(self.rows)


def qp_blocks(qp, min_work: int = MIN_BLOCK_WORK) -> list[Block]:
    """The independent blocks of ``qp`` (a :class:`~apc_codegen.qp.problems.ParametricQP`).

    Two variables are coupled by a cost entry larger than :data:`COUPLING_TOL` times the
    largest or by a row that has both; rows with no variable (bounds on θ alone) go with the
    first block. Blocks smaller than ``min_work`` (n·m) are merged into one; a QP that does not
    split returns one block of all its variables and rows.
    """
    H, A = abs(sp.csr_matrix(qp.P)), abs(sp.csr_matrix(qp.A))
    n, m = H.shape[0], A.shape[0]
    H = H.multiply(H > COUPLING_TOL * (H.max() if H.nnz else 1.0))
    graph = sp.bmat([[H, (A > 0).T], [A > 0, None]], format="csr")
    _, label = connected_components(graph, directed=False)
    var_label, row_label = label[:n], label[n:]
    blocks, small = [], []
    for b in np.unique(var_label):
        vars_b = np.flatnonzero(var_label == b)
        rows_b = np.flatnonzero(row_label == b)
        (blocks if len(vars_b) * len(rows_b) >= min_work else small).append((vars_b, rows_b))
    if small:
        blocks.append(tuple(np.concatenate(part) for part in zip(*small)))
    if len(blocks) == 1:
        return [Block(np.arange(n), np.arange(m))]
    free_rows = np.setdiff1d(np.arange(m), np.concatenate([r for _, r in blocks]))
    blocks[0] = (blocks[0][0], np.concatenate([blocks[0][1], free_rows]))
    return [Block(np.sort(v), np.sort(r)) for v, r in blocks]
