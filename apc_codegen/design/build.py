"""The offline stage: :class:`DesignSpec` -> :class:`Design` (gains, verified sets, checks).

``build_design`` reads top to bottom as Sections 2.2, 3.2 and 3.3 of the paper. When the model,
the gains and the constraint sets decouple into independent channels (the drone's y and z
axes), every set is computed per channel, in low dimension, and assembled as a product; every
check then runs on the assembled sets, so the assembly is verified too.

The :class:`Design` serialises to one ``design.json`` with a content hash; later stages (QPs,
code generation, the bridge) read only that file.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from tqdm import tqdm

from apc_codegen.design import sets as S
from apc_codegen.design.artifact import (
    FORMAT,
    Artifact,
    DesignSets,
    artifact_from_dict,
    content_hash,
    save_artifact_body,
)
from apc_codegen.design.config import DesignSpec
from apc_codegen.design.gains import Gains, compute_gains
from apc_codegen.design.invariance import excess_max, invariance_margin
from apc_codegen.design.margins import hold_loop_margins
from apc_codegen.design.polytope import LP_TOL, Polytope
from apc_codegen.errors import (
    ApcError,
    CertificationError,
    DesignFileError,
    NumericalError,
    short_repr,
)

__all__ = ["Channel", "SetCheck", "Design", "build_design", "find_channels", "restrict"]


@dataclass(frozen=True)
class Channel:
    """Indices of one decoupled channel: its states, inputs and disturbances."""

    states: tuple
    inputs: tuple
    dists: tuple


@dataclass(frozen=True)
class SetCheck:
    """The LP check of one set's defining property; ``margin >= 0`` means it holds."""

    set: str
    property: str
    margin: float
    passed: bool
    #: The whole message where a failure stopped the design (its sets could not be built).
    detail: str = ""


def _rows_touching(M: np.ndarray) -> list[np.ndarray]:
    return [np.flatnonzero(np.abs(row) > 1e-12 * max(1.0, np.abs(M).max())) for row in M]


def find_channels(spec: DesignSpec, K_bar: np.ndarray) -> list[Channel]:
    """Split (states, inputs, disturbances) into independent channels by union-find.

    Two variables share a channel when a nonzero entry of A, B, B_d, K, K̄ or L couples them, or
    when one row of X, U, D_1 or D_2 constrains both.
    """
    n, m, nd = spec.n, spec.m, spec.nd
    parent = list(range(n + m + nd))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def join(group):
        group = list(group)
        for j in group[1:]:
            parent[root(j)] = root(group[0])

    blocks = [  # (matrix, row offset, column offset) in the joint index space
        (spec.A, 0, 0), (spec.B, 0, n), (spec.Bd, 0, n + m),
        (spec.K, n, 0), (K_bar, n, 0), (spec.L, n + m, 0),
    ]
    for M, ro, co in blocks:
        for i, cols in enumerate(_rows_touching(M)):
            join([ro + i] + [co + j for j in cols])
    for P, off in ((spec.X, 0), (spec.U, n), (spec.D1, n + m), (spec.D2, n + m)):
        for cols in _rows_touching(P.A):
            if len(cols):
                join([off + j for j in cols])
    groups: dict[int, list[int]] = {}
    for i in range(n + m + nd):
        groups.setdefault(root(i), []).append(i)
    channels = []
    for members in groups.values():
        ch = Channel(tuple(i for i in members if i < n),
                     tuple(i - n for i in members if n <= i < n + m),
                     tuple(i - n - m for i in members if i >= n + m))
        if not ch.states:
            raise DesignFileError(f"inputs {list(ch.inputs)} / disturbances {list(ch.dists)} "
                                  "act on no state: check model.B and model.Bd")
        channels.append(ch)
    return sorted(channels, key=lambda c: c.states)


def restrict(P: Polytope, index: tuple) -> Polytope:
    """The rows of ``P`` that touch only ``index``, in those coordinates."""
    others = np.setdiff1d(np.arange(P.dim), index)
    rows = np.all(np.abs(P.A[:, others]) < 1e-12, axis=1)
    return Polytope(P.A[rows][:, list(index)], P.b[rows])


def _assemble(parts: list[tuple[Polytope, list]], dim: int) -> Polytope:
    """The product of per-channel sets, each placed at its coordinates of ``R^dim``."""
    return Polytope.intersect(*[P.embed(dim, idx) for P, idx in parts])


@dataclass(frozen=True, eq=False)
class Design:
    """The design artifact: spec, gains, every set, every check, and a content hash."""

    spec: DesignSpec
    gains: Gains | None
    channels: list
    #: None when a failed check stopped the design before its sets existed (:attr:`complete`).
    sets: DesignSets | None
    checks: list
    assumption7: S.Assumption7 | None
    info: dict
    seconds: dict = field(default_factory=dict)
    #: P_N's rows that its other rows do not imply, recorded by the QP stage
    #: (:func:`apc_codegen.pipeline.certify`) so that no later stage re-runs their LPs.
    p_n_rows: tuple | None = None

    @property
    def complete(self) -> bool:
        """Every set was built (a failed gain or an empty set stops the build earlier)."""
        return self.sets is not None

    @property
    def verified(self) -> bool:
        return bool(self.complete and all(c.passed for c in self.checks)
                    and self.assumption7.holds and self.gains.assumption17 and self.riccati_ok)

    @property
    def riccati_ok(self) -> bool:
        return bool(self.gains is not None and self.gains.riccati_residual
                    <= 1e-8 * max(1.0, np.abs(self.gains.P).max()))

    @property
    def failures(self) -> list[str]:
        """One line per failed condition, with its margin."""
        out = [c.detail or f"{c.set}: {c.property} fails by {-c.margin:.3g}"
               for c in self.checks if not c.passed]
        if not self.complete:
            return out
        a7 = self.assumption7
        if not a7.holds:
            out.append(f"Assumption 7 fails: -B_d D_s is covered only up to scale {a7.scale:.4f}"
                       f" (worst vertex {np.round(a7.worst_vertex, 6).tolist()}, short by "
                       f"{1 - a7.scale:.3g})")
        if not self.gains.assumption17:
            r, c = self.gains.steady_size
            out.append(f"Assumption 17 fails: [[A-I, B], [C, 0]] is {r}x{c} with rank "
                       f"{self.gains.steady_rank}")
        if not self.riccati_ok:
            out.append(f"inequality (23) fails: its largest eigenvalue is "
                       f"{self.gains.riccati_residual:.3g} > 0")
        return out

    @cached_property
    def hold_loop(self) -> list:
        """The hold loop's margins per input (:func:`margins.hold_loop_margins`), computed
        once for the summary, the report and the CLI."""
        return hold_loop_margins(self.artifact())

    def set_status(self) -> dict:
        """Per set: facet count and whether all its checks passed (None: derived, no check)."""
        out = {}
        for name, P in (self.sets.items() if self.complete else ()):
            mine = [c.passed for c in self.checks if name in c.set.split(",")]
            out[name] = {"facets": P.n_facets, "dim": P.dim,
                         "verified": all(mine) if mine else None}
        return out

    def summary(self) -> dict:
        """The machine-readable summary that ``apc design --json`` prints."""
        if not self.complete:
            return {"design": self.spec.name, "hash": None, "verified": False,
                    "seconds": round(self.seconds.get("total", 0.0), 3),
                    "checks": [asdict(c) for c in self.checks], "failures": self.failures}
        g, a7 = self.gains, self.assumption7
        return {
            "design": self.spec.name,
            "hash": self.hash,
            "seconds": round(self.seconds.get("total", 0.0), 3),
            "P": g.P.tolist(),
            "P_source": g.P_source,
            "K_bar": g.K_bar.tolist(),
            "rho": g.rho,
            "riccati_residual": g.riccati_residual,
            "assumption7": {"holds": a7.holds, "margin": a7.margin, "scale": a7.scale,
                            "worst_vertex": a7.worst_vertex},
            "assumption17": g.assumption17,
            "sets": self._sets_summary(),
            "hold_loop": [m.to_dict() for m in self.hold_loop],
            "verified": self.verified,
            "failures": self.failures,
        }

    def _sets_summary(self) -> dict:
        """:meth:`set_status`, with S_K's largest excess over Raković's outer approximation
        in any direction (a fraction; per channel and the largest)."""
        out = self.set_status()
        per = self.info.get("excess_max", {}).get("S_K")
        if per:
            out["S_K"].update(excess_max=max(per), excess_max_per_channel=per)
        return out

    # ---------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        if not self.complete:
            raise CertificationError(f"design {self.spec.name} does not certify: "
                                     + "; ".join(self.failures) + " (no sets, no artifact)")
        s, g = self.spec, self.gains
        body = {
            "format": FORMAT,
            "name": s.name,
            "dims": {"n": s.n, "m": s.m, "nd": s.nd, "p": s.p, "N": s.N},
            "model": {"A": s.A.tolist(), "B": s.B.tolist(), "Bd": s.Bd.tolist(),
                      "C": s.C.tolist(), "ts": s.ts},
            "constraints": {k: getattr(s, k).to_dict() for k in ("X", "U", "D1", "D2")},
            "weights": {k: getattr(s, k).tolist() for k in ("Q", "R", "Py", "Pd")},
            "gains": {"K": s.K.tolist(), "L": s.L.tolist(), "P": g.P.tolist(),
                      "K_bar": g.K_bar.tolist(), "P_source": g.P_source},
            "lambda": s.lam,
            "template_facets": s.template_facets,
            "tube_template": s.tube_template,
            "steady_disturbance": s.steady_disturbance,
            "rho": g.rho,
            "riccati_residual": g.riccati_residual,
            "assumption17": {"holds": g.assumption17, "rank": g.steady_rank,
                             "size": list(g.steady_size), "condition": g.steady_condition},
            "assumption7": {"holds": self.assumption7.holds, "scale": self.assumption7.scale,
                            "margin": self.assumption7.margin,
                            "worst_vertex": self.assumption7.worst_vertex,
                            "vertices_checked": self.assumption7.vertices_checked},
            "channels": [{"states": list(c.states), "inputs": list(c.inputs),
                          "dists": list(c.dists)} for c in self.channels],
            "sets": self.sets.to_dict(),
            "checks": [{"set": c.set, "property": c.property, "margin": c.margin,
                        "passed": c.passed} for c in self.checks],
            "info": self.info,
            "verified": self.verified,
            "extra": s.extra,
            "signals": s.signals.to_dict(),
        }
        if self.p_n_rows is not None:
            body["qp"] = {"p_n_rows": list(self.p_n_rows)}
        body["hash"] = content_hash(body)
        return body

    @property
    def hash(self) -> str | None:
        return self.to_dict()["hash"] if self.complete else None

    def artifact(self) -> Artifact:
        """The design as later stages see it (the same object :func:`load_artifact` returns)."""
        return artifact_from_dict(self.to_dict())

    def save(self, out_dir: str | Path) -> Path:
        """Write ``design.json`` (byte-identical for the same design) into ``out_dir``."""
        return save_artifact_body(self.to_dict(), out_dir)


# ---------------------------------------------------------------------- the offline stage
class _Stages:
    """The stages of a design as one progress bar on a terminal (nothing elsewhere): the bar
    names the stage under way, e.g. ``S_K channel 2/2``."""

    PER_CHANNEL = 5

    def __init__(self, name: str, channels: int):
        self.bar = tqdm(total=2 + self.PER_CHANNEL * channels, desc=f"apc design {name}",
                        unit=" stage", leave=False, disable=None, dynamic_ncols=True)
        self.started = False

    def __call__(self, what: str) -> None:
        """The stage ``what`` begins (the previous one is done)."""
        if self.started:
            self.bar.update(1)
        self.started = True
        self.bar.set_postfix_str(what)

    def close(self) -> None:
        self.bar.close()


def _channel_sets(spec: DesignSpec, K_bar: np.ndarray, ch: Channel, tag: str,
                  stage=lambda what: None) -> dict:
    """All sets of one channel, in its own coordinates (``stage(name)`` before each)."""
    x, u, d = list(ch.states), list(ch.inputs), list(ch.dists)
    A, B, Bd = spec.A[np.ix_(x, x)], spec.B[np.ix_(x, u)], spec.Bd[np.ix_(x, d)]
    K, Kb, L = spec.K[np.ix_(u, x)], K_bar[np.ix_(u, x)], spec.L[np.ix_(d, x)]
    X, U = restrict(spec.X, ch.states), restrict(spec.U, ch.inputs)
    D1, D2 = restrict(spec.D1, ch.dists), restrict(spec.D2, ch.dists)
    f = spec.template_facets

    stage(f"D_L {tag}")
    D_L = S.estimation_error_set(L, Bd, D2, f)
    convex = spec.steady_disturbance == "D1"
    D_s = D1 if convex else S.steady_disturbance_set(D1, D_L.set)
    W_L = S.tube_disturbance_set(Bd, D1, None if convex else D_L.set)
    stage(f"S_K {tag}")
    S_K = S.tube_set(A, B, K, W_L, f, spec.tube_template)
    stage(f"S_K's excess {tag}")
    S_K_excess = excess_max(A + B @ K, W_L, S_K.set)
    stage(f"X̄, Ū {tag}")
    X_bar, U_bar = S.tightened_sets(X, U, S_K.set, K)
    stage(f"Θ {tag}")
    Theta, steps = S.invariant_set_for_tracking(A, B, Kb, X_bar, U_bar, spec.lam,
                                                desc=f"Θ {tag}")
    return {"D_L": D_L, "D_s": D_s, "W_L": W_L, "S_K": S_K, "S_K_excess_max": S_K_excess,
            "X_bar": X_bar,
            "U_bar": U_bar, "Theta": Theta, "gt_steps": steps,
            "K_S_K": S_K.set.linear_map(K) if len(u) else None}


#: What a numerical routine raises when the numbers of a design defeat it (overflow, a
#: singular matrix, NaNs reaching scipy): a numerical failure (exit 4), not a traceback.
_NUMERICAL = (np.linalg.LinAlgError, FloatingPointError, OverflowError, ZeroDivisionError,
              ValueError)


def build_design(spec: DesignSpec) -> Design:
    """Compute gains and every set of the design, and verify each by LPs.

    Always returns a :class:`Design`: one that does not certify carries its failed checks
    with their margins. A failure that leaves nothing to build on (ρ >= 1, no stabilising
    DARE solution, an empty tightened set or Θ) returns an incomplete design
    (``complete`` false, no sets) whose one check is that failure.

    Raises
    ------
    NumericalError
        A numerical routine failed on the design's numbers.
    """
    t0 = time.perf_counter()
    try:
        return _build_design(spec)
    except CertificationError as exc:           # a check that stops the build: its margin
        check = SetCheck(exc.check, "holds", exc.margin, False, detail=str(exc))
        return Design(spec, None, [], None, [check], None, {},
                      {"total": time.perf_counter() - t0})
    except ApcError:
        raise                       # typed already (DesignFileError is a ValueError too)
    except _NUMERICAL as exc:
        raise NumericalError(f"design {spec.name}: numerical failure while computing the sets "
                             f"(got {type(exc).__name__}: {short_repr(str(exc), 120)}; want "
                             "better-scaled matrices and sets)") from exc


def _build_design(spec: DesignSpec) -> Design:
    t0 = time.perf_counter()
    seconds = {}
    gains = compute_gains(spec)
    channels = find_channels(spec, gains.K_bar)
    stages = _Stages(spec.name, len(channels))
    try:
        return _build_sets(spec, gains, channels, stages, t0, seconds)
    finally:
        stages.close()


def _build_sets(spec: DesignSpec, gains: Gains, channels: list, stage, t0: float,
                seconds: dict) -> Design:
    n, m, nd = spec.n, spec.m, spec.nd
    per = [_channel_sets(spec, gains.K_bar, ch, f"channel {i + 1}/{len(channels)}", stage)
           for i, ch in enumerate(channels)]
    seconds["sets"] = time.perf_counter() - t0

    def assemble(key, space, dim):
        return _assemble([(p[key].set if hasattr(p[key], "set") else p[key], space(ch))
                          for p, ch in zip(per, channels)], dim)

    xs = lambda ch: list(ch.states)            # noqa: E731
    us = lambda ch: list(ch.inputs)            # noqa: E731
    ds = lambda ch: list(ch.dists)             # noqa: E731
    theta_idx = lambda ch: list(ch.states) + [n + i for i in ch.states] + \
        [2 * n + i for i in ch.inputs]         # noqa: E731
    X_bar, U_bar = assemble("X_bar", xs, n), assemble("U_bar", us, m)
    Theta, U_s = assemble("Theta", theta_idx, 2 * n + m), U_bar.scaled(spec.lam)
    sets = DesignSets(
        D_L=assemble("D_L", ds, nd), D_s=assemble("D_s", ds, nd), W_L=assemble("W_L", xs, n),
        S_K=assemble("S_K", xs, n), K_S_K=assemble("K_S_K", us, m), X_bar=X_bar, U_bar=U_bar,
        Theta=Theta, X_s=X_bar.scaled(spec.lam), U_s=U_s,
        X_f0=S.terminal_set(Theta, U_s, np.zeros(n), n))

    t1 = time.perf_counter()
    stage("the LP checks of the sets")
    checks = _verify(spec, gains, sets)
    stage("Assumption 7")
    a7 = S.assumption7(spec.A, spec.B, spec.Bd, sets.X_s, sets.U_s, sets.D_s)
    seconds["checks"] = time.perf_counter() - t1
    seconds["total"] = time.perf_counter() - t0
    info = {
        "rakovic_terms": {"D_L": [p["D_L"].rakovic_terms for p in per],
                          "S_K": [p["S_K"].rakovic_terms for p in per]},
        "excess_over_rakovic": {"D_L": [p["D_L"].excess_over_rakovic for p in per],
                                "S_K": [p["S_K"].excess_over_rakovic for p in per]},
        "excess_max": {"S_K": [p["S_K_excess_max"] for p in per]},
        "gilbert_tan_steps": [p["gt_steps"] for p in per],
    }
    return Design(spec, gains, channels, sets, checks, a7, info, seconds)


def _check(name: str, prop: str, margin: float) -> SetCheck:
    return SetCheck(name, prop, float(margin), bool(margin >= -LP_TOL))


def _verify(spec: DesignSpec, gains: Gains, sets: DesignSets) -> list[SetCheck]:
    """The LP check of each set's defining property, on the assembled sets."""
    n, m, nd = spec.n, spec.m, spec.nd
    I_n, I_d = np.eye(n), np.eye(nd)
    A_L = I_d - spec.L @ spec.Bd
    A_K = spec.A + spec.B @ spec.K
    A_a = S.augmented_system(spec.A, spec.B, gains.K_bar)
    X_a = S.admissible_augmented_set(sets.X_bar, sets.U_bar, gains.K_bar, spec.lam)
    Th = sets.Theta
    checks = [
        _check("D_L", "A_L D_L ⊕ D_2 ⊆ D_L (RPI, eq. 5)",
               invariance_margin(A_L, sets.D_L, spec.D2)),
        *_steady_disturbance_checks(spec, sets, I_d),
        _check("S_K", "A_K S_K ⊕ W_L ⊆ S_K (RPI, eq. 15)",
               invariance_margin(A_K, sets.S_K, sets.W_L)),
        _check("X_bar", "X̄ ⊕ S_K ⊆ X (eq. 16)",
               S.sum_margin(spec.X, [sets.X_bar, sets.S_K], [I_n, I_n])),
        _check("X_bar", "X̄ non-empty (Chebyshev radius)", sets.X_bar.chebyshev()[1]),
        _check("U_bar", "Ū ⊕ K S_K ⊆ U (eq. 16)",
               S.sum_margin(spec.U, [sets.U_bar, sets.S_K], [np.eye(m), spec.K])),
        _check("U_bar", "Ū non-empty (Chebyshev radius)", sets.U_bar.chebyshev()[1]),
        _check("Theta", "A_a Θ ⊆ Θ (eq. 20)", invariance_margin(A_a, Th)),
        _check("Theta", "Θ ⊆ X_a (eq. 20)", X_a.containment_margin(Th)),
    ]
    checks += _steady_set_checks(spec, sets, n, m)
    return checks


def _steady_disturbance_checks(spec: DesignSpec, sets: DesignSets, I_d) -> list[SetCheck]:
    """D_s and W_L against their definitions: eq. (6) and (15), or with ``[sets] D_s = "D1"``
    D_s = D_1 (L B_d = l I, checked when the design file was read) and W_L without D_L."""
    if spec.steady_disturbance == "D1":
        return [_check("D_s", "D_s = D_1 (the DOB's estimate is a convex combination of d: "
                              "L B_d = l I, 0 < l <= 1)",
                       S.minkowski_margin(sets.D_s, [spec.D1], [I_d])),
                _check("W_L", "W_L = B_d (D_1 ⊕ -D_1)",
                       S.minkowski_margin(sets.W_L, [spec.D1, spec.D1], [spec.Bd, -spec.Bd]))]
    return [_check("D_s", "D_s = D_1 ⊕ (-D_L) (eq. 6)",
                   S.minkowski_margin(sets.D_s, [spec.D1, sets.D_L], [I_d, -I_d])),
            _check("W_L", "W_L = B_d (D_1 ⊕ -D_1 ⊕ D_L)",
                   S.minkowski_margin(sets.W_L, [spec.D1, spec.D1, sets.D_L],
                                      [spec.Bd, -spec.Bd, spec.Bd]))]


def _steady_set_checks(spec: DesignSpec, sets: DesignSets, n: int, m: int) -> list[SetCheck]:
    """``X_s × U_s = Proj_{(x_s, u_s)} Θ`` (eq. 21) by LPs, and by cdd in low dimension.

    ``⊆``: the support of Θ along every facet normal of ``X_s × U_s`` is at most its offset.
    ``⊇``: every vertex ``(x_s, u_s)`` of ``X_s × U_s`` gives a steady point ``(x_s, x_s, u_s)``
    of ``A_a`` that lies in Θ.
    """
    Th = sets.Theta
    XU = sets.X_s.cartesian(sets.U_s)
    dirs = np.hstack([np.zeros((XU.n_facets, n)), XU.A])
    inner = float(np.min(XU.b - Th.support_lp(dirs)))
    corners = _box_corners(sets.X_s, sets.U_s)
    outer = min(float(np.min(Th.b - Th.A @ np.r_[xs, xs, us])) for xs, us in corners)
    checks = [_check("X_s,U_s", "Proj_{x_s,u_s} Θ ⊆ X_s × U_s (support LPs)", inner),
              _check("X_s,U_s", "X_s × U_s ⊆ Proj_{x_s,u_s} Θ (steady points in Θ)", outer)]
    if Th.dim <= 6:
        proj = Polytope.from_vertices(Th.vertices[:, n:])
        gap = float(np.max(np.abs(proj.support(XU.A) - XU.b)))
        gap = max(gap, float(np.max(np.abs(XU.support(proj.A) - proj.b))))
        checks.append(_check("X_s,U_s", "X_s × U_s equals the cdd projection of Θ",
                             -gap + 1e-7))
    return checks


def _box_corners(X_s: Polytope, U_s: Polytope):
    """Vertex pairs of ``X_s × U_s`` (product of the two vertex lists)."""
    return [(xv, uv) for xv in X_s.vertices for uv in U_s.vertices]
