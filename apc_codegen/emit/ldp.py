"""DAQP's dual problem (its LDP) of each QP block, composed at codegen as affine maps of θ.

DAQP solves ``min ½zᵀHz + fᵀz, l <= Az <= u`` through a least-distance problem: with
``H = RᵀR`` (R upper triangular), ``v = R⁻ᵀf`` and ``w = Rz + v`` the QP is

    min ½|w|²  s.t.  s ⊙ (l + Ā v) <= M w <= s ⊙ (u + Ā v),   Ā = A R⁻¹,  M = diag(s) Ā,

with ``s_i = 1/|Ā_i|`` (DAQP normalises the rows), and ``z = R⁻¹(w - v)``. DAQP's own setup
forms R⁻¹, M and s once, at codegen (``daqp_render.c``, :func:`daqp_setup`). Of the QP only
``f = q0 + Gq θ`` and the bounds ``l = l0 + Gl θ``, ``u = u0 + Gu θ`` depend on the parameter,
so the LDP's bounds are affine maps of θ, composed here (:func:`compose`):

    d_u(θ) = D θ + d0,     D = diag(s) Gu + M R⁻ᵀ Gq,   d0 = s ⊙ u0 + M R⁻ᵀ q0,
    d_l(θ) = d_u(θ) - w(θ), w(θ) = s ⊙ (u0 - l0 + (Gu - Gl) θ),
    v(θ)   = V θ + v0,     V = R⁻ᵀ Gq,                v0 = R⁻ᵀ q0.

A step is then one evaluation of d(θ) (m·n_θ multiply-adds), DAQP's active-set iterations on
the LDP, and ``z = R⁻¹(w - v(θ))``.

The certified rows ``l - δ <= A z <= u + δ`` (the QP is solved with its rows backed off by δ)
must hold for the solution the controller applies, z, which single precision maps back from w
only up to the cancellation in ``w - v`` (|v| reaches 40 on the drone's P_N after a reference
jump, and an active row of z can then miss its bound by 1e-3 while M w meets it). So the rows
are checked where they are certified, in the QP's own coordinates (:func:`certified_rows`):
the slack ``r = u0 + Gu θ - A z`` of every row, by groups of rows, each dense over the few
components of ``y = (z, θ)`` it reads (a tube row reads ``x - x̄(0)``: a column pair). The same
scan tells the controller which rows DAQP may leave out of its scans in the next solve (those
far from their bounds, while the working set stays). Nothing that depends on the design alone
is computed online.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apc_codegen.errors import ToolchainError, UnsupportedDesignError
from apc_codegen.qp.blocks import Block
from apc_codegen.qp.problems import INF, ParametricQP

__all__ = ["DaqpSetup", "ComposedLdp", "RowGroup", "CertifiedRows", "daqp_setup", "compose",
           "certified_rows", "solve_composed", "GROUP_COST", "KEEP"]

#: What a group of rows costs apart from its multiply-adds (the gather of its components of y,
#: a loop set up), in multiply-adds: two adjacent groups are evaluated as one where the zeros
#: that adds cost less.
GROUP_COST = 24

#: A row whose slack exceeds KEEP in the LDP's units (its rows have unit norm, so this is the
#: distance of w from the row's bound) stays out of DAQP's scans in the next solve, while the
#: working set stays; a solve whose working set changes scans every row (module docstring).
KEEP = 1e-2


@dataclass(frozen=True, eq=False)
class DaqpSetup:
    """What DAQP's ``setup_daqp`` formed for one block (read back from ``daqp_render``).

    ``Rinv`` is R⁻¹ as a full upper triangular matrix; ``diagonal`` says DAQP keeps only its
    diagonal (``RinvD``, a diagonal H). ``state`` and ``sense`` are DAQP's flags after setup.
    """

    n: int
    m: int
    state: int
    sense: np.ndarray
    M: np.ndarray
    Rinv: np.ndarray
    diagonal: bool
    scaling: np.ndarray

    @property
    def rinv_packed(self) -> np.ndarray:
        """R⁻¹ as DAQP stores it: the upper triangle row by row, or its diagonal."""
        if self.diagonal:
            return np.diag(self.Rinv).copy()
        return np.concatenate([self.Rinv[i, i:] for i in range(self.n)])


@dataclass(frozen=True, eq=False)
class ComposedLdp:
    """One block's LDP as affine maps of the θ components ``theta`` it reads (module doc)."""

    theta: np.ndarray      # indices into θ of the columns of D and V
    D: np.ndarray          # m x len(theta)
    d0: np.ndarray
    width: np.ndarray      # d_u - d_l at θ = 0 (s ⊙ (u0 + INF) on one-sided rows, as DAQP)
    W: np.ndarray | None   # m x len(theta): how the width moves with θ (None: it does not)
    V: np.ndarray          # n x len(theta)
    v0: np.ndarray

    def bounds(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(d_l(θ), d_u(θ))``."""
        th = np.asarray(theta, float)[self.theta]
        du = self.D @ th + self.d0
        return du - self.width - (0 if self.W is None else self.W @ th), du

    def v(self, theta: np.ndarray) -> np.ndarray:
        return self.V @ np.asarray(theta, float)[self.theta] + self.v0


def _parse_block(entry: dict) -> DaqpSetup:
    n, m = entry["n"], entry["m"]
    hexes = lambda key: np.array([float.fromhex(v) for v in entry[key]])  # noqa: E731
    packed = hexes("Rinv")
    Rinv = np.zeros((n, n))
    if entry["diagonal"]:
        Rinv[np.diag_indices(n)] = packed
    else:
        at = 0
        for i in range(n):
            Rinv[i, i:] = packed[at:at + n - i]
            at += n - i
    return DaqpSetup(n=n, m=m, state=int(entry["state"]), sense=np.array(entry["sense"], int),
                     M=hexes("M").reshape(m, n), Rinv=Rinv, diagonal=bool(entry["diagonal"]),
                     scaling=hexes("scaling"))


def daqp_setup(render_c: Path, daqp_csrc: Path) -> dict[str, DaqpSetup]:
    """Compile and run ``daqp_render.c`` (every block's H and A as data, all of DAQP, in
    double); returns DAQP's setup of each block by its key."""
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "daqp_render"
        cmd = ["cc", "-std=c99", "-O2", "-ffp-contract=off", f"-I{daqp_csrc / 'include'}",
               str(render_c), *map(str, sorted((daqp_csrc / "src").glob("*.c"))), "-lm",
               "-o", str(exe)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise ToolchainError(f"{render_c}: compiling DAQP's setup failed: "
                                 f"{res.stderr.strip()[-300:]}")
        res = subprocess.run([str(exe)], capture_output=True, text=True)
        if res.returncode != 0:
            raise UnsupportedDesignError(f"{render_c.parent}: {res.stderr.strip()[-300:]}")
    return {key: _parse_block(entry) for key, entry in json.loads(res.stdout).items()}


def compose(qp: ParametricQP, block: Block, setup: DaqpSetup) -> ComposedLdp:
    """The LDP of ``block`` of ``qp`` as affine maps of θ (the module's equations)."""
    v_idx, r_idx = block.vars, block.rows
    s, M, Rinv = setup.scaling, setup.M, setup.Rinv
    Gq, Gu, Gl = qp.Gq[v_idx], qp.Gu[r_idx], qp.Gl[r_idx]
    u0, l0 = qp.u0[r_idx], qp.l0[r_idx]
    two_sided = (l0 > -INF / 2)[:, None]
    V_full, v0 = Rinv.T @ Gq, Rinv.T @ qp.q0[v_idx]
    D_full = s[:, None] * Gu + M @ V_full
    d0 = s * u0 + M @ v0
    width = s * (u0 - np.where(two_sided[:, 0], l0, -INF))
    # Opposite rows merged into one (problems._qp) move together; what is left of Gu - Gl
    # there is the rounding of two matrix products.
    apart = Gu - Gl
    apart[np.abs(apart) <= 1e-12 * np.abs(Gu).max(axis=1, keepdims=True, initial=1.0)] = 0.0
    W_full = np.where(two_sided, s[:, None] * apart, 0.0)
    used = np.flatnonzero(np.any(D_full != 0, axis=0) | np.any(V_full != 0, axis=0)
                          | np.any(W_full != 0, axis=0) | np.any(Gu != 0, axis=0)
                          | np.any(Gl != 0, axis=0))
    W = W_full[:, used] if np.any(W_full != 0) else None
    return ComposedLdp(theta=used, D=D_full[:, used], d0=d0, width=width, W=W,
                       V=V_full[:, used], v0=v0)


@dataclass(frozen=True, eq=False)
class RowGroup:
    """Rows ``first ..`` of a block, dense over the few components of ``y = (z_b, θ_b)`` they
    read: ``r = u0 + Q ŷ`` with ``ŷ_k = y[plus_k] - y[minus_k]`` (``minus_k = -1``: ``y[plus_k]``
    alone; a pair is a component of z and one of θ whose columns are opposite, as a tube row's
    x̄(0) and x)."""

    first: int
    plus: np.ndarray
    minus: np.ndarray
    Q: np.ndarray

    @property
    def cost(self) -> int:
        return GROUP_COST + self.Q.size


@dataclass(frozen=True, eq=False)
class CertifiedRows:
    """A block's rows in the QP's own coordinates (module docstring): the upper slack
    ``r = u0 + Gu θ - A z`` by :class:`RowGroup`, the lower one ``width - r``; ``margin`` is
    what the acceptance test allows, ``δ + tol``; ``keep`` is :data:`KEEP` in each row's
    units."""

    groups: tuple
    u0: np.ndarray
    width: np.ndarray
    margin: np.ndarray
    keep: np.ndarray

    def slack(self, z: np.ndarray, theta_b: np.ndarray) -> np.ndarray:
        """The upper slack ``r`` of every row at ``(z, θ_b)`` (θ_b: the block's components)."""
        y = np.r_[z, theta_b]
        r = np.array(self.u0, float)
        for g in self.groups:
            yg = y[g.plus] - np.where(g.minus >= 0, y[g.minus], 0.0)
            r[g.first:g.first + len(g.Q)] += g.Q @ yg
        return r


def _group(first: int, Q: np.ndarray) -> RowGroup:
    """Rows ``Q`` (over all of y) as a group over the columns they read, opposite columns paired."""
    cols = list(np.flatnonzero(np.any(Q != 0, axis=0)))
    tol = 1e-12 * max(1.0, float(np.abs(Q).max(initial=0.0)))
    plus, minus = [], []
    while cols:
        a = cols.pop(0)
        b = next((c for c in cols if np.allclose(Q[:, c], -Q[:, a], rtol=0, atol=tol)), None)
        if b is not None:
            cols.remove(b)
        plus.append(a)
        minus.append(-1 if b is None else b)
    return RowGroup(first, np.array(plus, int), np.array(minus, int), Q[:, plus])


def _row_labels(qp: ParametricQP) -> np.ndarray:
    labels = np.zeros(qp.n_con, int)
    for i, part in enumerate(qp.row_parts.values()):
        labels[part] = i + 1
    return labels


def certified_rows(qp: ParametricQP, block: Block, setup: DaqpSetup, ldp: ComposedLdp,
                   backoff: np.ndarray, accept_tol: float) -> CertifiedRows:
    """The rows of ``block`` of ``qp`` as :class:`CertifiedRows`: grouped by the QP's row
    blocks (``row_parts``: the tube, X̄(i), Ū(i), Θ, D_s), adjacent groups merged where that is
    cheaper (:data:`GROUP_COST`). ``backoff`` is δ per row of ``qp``."""
    r_idx, v_idx = block.rows, block.vars
    A = qp.A.toarray()[np.ix_(r_idx, v_idx)]
    Gu, Gl = qp.Gu[r_idx], qp.Gl[r_idx]
    u0, l0 = qp.u0[r_idx], qp.l0[r_idx]
    two_sided = l0 > -INF / 2
    moves = np.where(two_sided[:, None], Gu - Gl, 0.0)
    if np.any(np.abs(moves) > 1e-12 * np.abs(Gu).max(axis=1, keepdims=True, initial=1.0)):
        raise UnsupportedDesignError(f"{qp.name}: a two-sided row whose bounds move apart "
                                     "with θ cannot be checked as a certified row")
    Q = np.hstack([-A, Gu[:, ldp.theta]])
    labels = _row_labels(qp)[r_idx]
    starts = [0] + [i for i in range(1, len(r_idx)) if labels[i] != labels[i - 1]]
    groups = [_group(a, Q[a:b]) for a, b in zip(starts, starts[1:] + [len(r_idx)])]
    merged = True
    while merged:
        merged = False
        for i in range(len(groups) - 1):
            a, b = groups[i], groups[i + 1]
            both = _group(a.first, Q[a.first:b.first + len(b.Q)])
            if both.cost <= a.cost + b.cost:
                groups[i:i + 2] = [both]
                merged = True
                break
    return CertifiedRows(groups=tuple(groups), u0=u0, width=np.where(two_sided, u0 - l0, INF),
                         margin=backoff[r_idx] + accept_tol, keep=KEEP / setup.scaling)


def solve_composed(setup: DaqpSetup, ldp: ComposedLdp, theta: np.ndarray) -> np.ndarray:
    """The block's minimiser at θ from its composed LDP (Python's DAQP on ``min ½|w|²``):
    what the generated C computes, for the tests."""
    from ctypes import c_int

    import daqp
    dl, du = ldp.bounds(theta)
    w, _, flag, _ = daqp.solve(np.eye(setup.n), np.zeros(setup.n), setup.M, du,
                               np.maximum(dl, -1e30), np.zeros(setup.m, dtype=c_int),
                               primal_tol=1e-12)
    if flag <= 0:
        raise ArithmeticError(f"DAQP exit {flag} on the composed LDP")
    return setup.Rinv @ (w - ldp.v(theta))
