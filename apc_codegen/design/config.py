"""Design files: TOML in, one validated, frozen :class:`DesignSpec` out.

Every check of the file's form happens here and in :mod:`.reader`, once, and fails with a
:class:`DesignFileError` naming the file and the key. The schema is documented in
``docs/design-file.md``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from apc_codegen.design.polytope import Polytope
from apc_codegen.design.reader import (
    MAX_ABS,
    MAX_DIM,
    NAME_PATTERN,
    TableReader,
    check_codegen_table,
    check_name,
    check_vehicle_table,
    read_text_file,
)
from apc_codegen.errors import DesignFileError, NumericalError, describe, short_repr

__all__ = [
    "Dimensions", "Weighting", "DesignSpec", "Signals", "load_design_file", "parse_design",
    # the file reader's checks and limits, re-exported for the other readers of design files
    "NAME_PATTERN", "MAX_ABS", "MAX_DIM", "check_name", "check_codegen_table",
    "check_vehicle_table", "read_text_file",
]


@dataclass(frozen=True, eq=False)
class Dimensions:
    """n, m, n_d, p read off the model matrices A, B, B_d, C of a design."""

    A: np.ndarray
    B: np.ndarray
    Bd: np.ndarray
    C: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def nd(self) -> int:
        return self.Bd.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]


@dataclass(frozen=True, eq=False)
class Signals:
    """Names of the states, inputs, outputs and disturbances (``[signals]`` of a design file).

    Reports, plots, the generated C's comments and the bridge use these instead of guessing
    from shapes. Missing lists default to ``x1..``, ``u1..``, ``y1..``, ``d1..`` (the states to
    ``[vehicle] states`` where a vehicle design gives them).
    """

    states: tuple
    inputs: tuple
    outputs: tuple
    disturbances: tuple

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in _SIGNAL_PREFIX}


#: Each group of ``[signals]`` and the prefix of its default names.
_SIGNAL_PREFIX = {"states": "x", "inputs": "u", "outputs": "y", "disturbances": "d"}


@dataclass(frozen=True, eq=False)
class Weighting(Dimensions):
    """The weights (13), the gains K and L, the horizon N and λ: what a design file states
    and its artifact carries beside the model."""

    Q: np.ndarray
    R: np.ndarray
    Py: np.ndarray
    Pd: np.ndarray
    K: np.ndarray
    L: np.ndarray
    N: int
    lam: float


@dataclass(frozen=True, eq=False)
class DesignSpec(Weighting):
    """Everything a design file states: model (1), sets, weights (13), gains, horizon."""

    name: str
    X: Polytope
    U: Polytope
    D1: Polytope
    D2: Polytope
    #: ``None`` means "compute from the DARE of (A, B, Q, R)".
    P: np.ndarray | None = None
    K_bar: np.ndarray | None = None
    ts: float | None = None
    template_facets: int = 24
    #: S_K's template in channels of more than two dimensions (:data:`TUBE_TEMPLATES`).
    tube_template: str = "refined"
    #: How D_s is formed (:data:`STEADY_DISTURBANCE`): "paper" (eq. 6) or "D1".
    steady_disturbance: str = "paper"
    #: Free-form tables passed through to later stages ([vehicle], [codegen], [scenarios]).
    extra: dict = field(default_factory=dict)
    #: The names of x, u, y and d (``[signals]``).
    signals: Signals | None = None


#: S_K's templates in more than two dimensions: ``refined`` (the compact one, then refined
#: towards Raković's set in every sampled direction) or ``compact`` (axes, modal directions and
#: the images K A_K^i alone: fewer facets, so a smaller P_N, the same Ū); see
#: :func:`~apc_codegen.design.invariance.rpi_set`.
TUBE_TEMPLATES = ("refined", "compact")

#: ``[sets] D_s``: ``paper`` is eq. (6), ``D_s = D_1 ⊕ (-D_L)``. ``D1`` is ``D_s = D_1``, which
#: holds for the DOB (4) whenever ``L B_d = l I`` with ``0 < l <= 1``: then
#: ``d̂(k+1) = (1 - l) d̂(k) + l d(k)`` (from (4a), (4b) and (1)), a convex combination, so
#: ``d̂`` stays in D_1 once it is there and converges to it geometrically from anywhere (the
#: "for all k >= k_1" of the RAS set D_L). The tube then absorbs ``d - d_s`` in
#: ``D_1 ⊕ (-D_1)``, whatever D_2 is: a D_2 identified from a flight, which noise makes as
#: wide as D_1 ⊕ (-D_1), would make D_L = (I - A_L)^-1 D_2 five times that and the paper's D_s
#: useless.
STEADY_DISTURBANCE = ("paper", "D1")


def _positive_definite(r: TableReader, key: str, M: np.ndarray, semi: bool = False):
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        r.fail(key, "is not symmetric (want M = Mᵀ)")
    try:
        lo = float(np.min(np.linalg.eigvalsh(M)))
    except np.linalg.LinAlgError:
        raise NumericalError(f"{r.source}: {key}: the eigenvalues did not converge") from None
    if lo < 0 or (lo == 0 and not semi):
        r.fail(key, f"is not positive {'semi' if semi else ''}definite (got smallest "
               f"eigenvalue {lo:.3g}, want {'>=' if semi else '>'} 0)")


#: Known keys per table; [vehicle], [codegen] and other tables pass through to later stages.
_SCHEMA = {
    "model": {"A", "B", "Bd", "C", "ts"},
    "constraints": {"X", "U", "D1", "D2", "identified"},
    "weights": {"Q", "R", "Py", "Pd"},
    "gains": {"K", "L", "P", "K_bar"},
    "horizon": {"N", "lambda"},
    "sets": {"template_facets", "tube_template", "D_s"},
    "signals": set(_SIGNAL_PREFIX),
}


def _identified_sets(r: "TableReader", name, source: str, spec: dict) -> dict:
    """``[constraints] identified = "FILE"``: D_1, D_2 and E identified from flights
    (``apc identify --sets``, :mod:`firmware_bridge.disturbance_sets`), the file's path relative
    to the design file's folder. D_1 becomes the declared D_1 plus the identified offsets of
    its rows, D_2 the identified box, X the declared X tightened by the box E
    (``X ⊖ E``: the constraints then hold on the true state); ``extra["identification"]``
    records the file's provenance."""
    key = "constraints.identified"
    if not isinstance(name, str) or not name:
        r.fail(key, f"expected the path of a sets file (got {short_repr(name)})")
    base = Path(source).parent if source and not source.startswith("<") else Path(".")
    path = base / name
    try:
        body = tomllib.loads(read_text_file(path, "identified sets file"))
        H = np.asarray(body["D1"]["A"], float)
        b = np.asarray(body["D1"]["b"], float)
        lo, hi = (np.asarray(body["D2"][k], float) for k in ("lower", "upper"))
        e = np.asarray(body["E"]["half_width"], float)
        prov = dict(body["identification"])
    except DesignFileError as exc:
        r.fail(key, str(exc))
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        r.fail(key, f"{path} is not a sets file of apc identify --sets ({type(exc).__name__}: "
               f"{short_repr(str(exc))})")
    D1, X, nd, n = spec["D1"], spec["X"], spec["Bd"].shape[1], spec["A"].shape[0]
    if H.shape != D1.A.shape or not np.allclose(H, D1.A, atol=1e-9):
        r.fail(key, f"{path}: its D_1 rows are not those of the design's D_1 (got {H.shape[0]} "
               f"rows of {H.shape[1] if H.ndim == 2 else '?'}, want the design's "
               f"{D1.A.shape[0]} x {D1.A.shape[1]}): identify again with this design")
    shapes = ((b, H.shape[0], "D1.b"), (lo, nd, "D2.lower"), (hi, nd, "D2.upper"),
              (e, n, "E.half_width"))
    for v, size, what in shapes:
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            r.fail(key, f"{path}: {what} has {v.size} entries (want {size} finite numbers)")
    if np.any(b < 0) or np.any(lo > 0) or np.any(hi < 0) or np.any(e < 0):
        r.fail(key, f"{path}: an offset, a D_2 bound or a half-width excludes the origin "
               "(want b >= 0, lower <= 0 <= upper, half-width >= 0)")
    X_true = X
    X = X.pontryagin_difference(Polytope.box(-e, e))
    if X.chebyshev()[1] <= 0:
        r.fail(key, f"{path}: X ⊖ E is empty: the estimation error {e.tolist()} eats X")
    prov.update(file=str(name), X_declared=X_true.to_dict(), D1_declared=D1.to_dict(),
                D2_declared=spec["D2"].to_dict(), E_half_width=e.tolist(),
                D1_identified=b.tolist())
    extra = dict(spec["extra"])
    extra["identification"] = prov
    # D_2: the identified rates, and at least the declared D_2's box (the predicted states
    # show no change at all, and a C-set needs some width).
    decl = spec["D2"].support(np.vstack([np.eye(nd), -np.eye(nd)]))
    D2 = Polytope.box(np.minimum(lo, -decl[nd:]), np.maximum(hi, decl[:nd]))
    return {"D1": Polytope.from_halfspaces(D1.A, D1.b + b), "D2": D2, "X": X, "extra": extra}


def _check_convex_observer(r: "TableReader", LBd: np.ndarray) -> None:
    """``[sets] D_s = "D1"`` needs ``L B_d = l I`` with ``0 < l <= 1``."""
    l = float(LBd[0, 0]) if LBd.size else 0.0
    off = float(np.max(np.abs(LBd - l * np.eye(LBd.shape[0])))) if LBd.size else 0.0
    if off > 1e-12 or not 0.0 < l <= 1.0:
        r.fail("sets.D_s", f'"D1" needs the observer gain to make L B_d = l I with 0 < l <= 1 '
               f"(got L B_d with diagonal {np.round(np.diag(LBd), 6).tolist()} and largest "
               f'deviation from l I {off:.3g}; want "paper" for this L)')


def parse_design(data: dict, source: str = "<design>") -> DesignSpec:
    """Validate a parsed TOML tree and build the :class:`DesignSpec`."""
    if not isinstance(data, dict):
        raise DesignFileError(describe(source, "expected a table of design keys", data,
                                       "name, [model], [constraints], ..."))
    r = TableReader(source, data)
    for table, allowed in _SCHEMA.items():
        if table in data and not isinstance(data[table], dict):
            r.fail(table, f"expected a table (got {short_repr(data[table])}, want [{table}])")
        r.only(table, allowed)
    name = check_name(r.get("name"), f"{source}: name")
    description = data.get("description", "")
    if not isinstance(description, str):
        r.fail("description", f"expected a string (got {short_repr(description)})")
    A = r.matrix("model.A", (None, None))
    n = A.shape[0]
    if A.shape[1] != n:
        r.fail("model.A", f"must be square (got {A.shape[0]}x{A.shape[1]}, want n x n)")
    B = r.matrix("model.B", (n, None))
    m = B.shape[1]
    Bd = r.matrix("model.Bd", (n, None))
    nd = Bd.shape[1]
    C = r.matrix("model.C", (None, n))
    p = C.shape[0]
    for key, dim in (("model.A", n), ("model.B", m), ("model.Bd", nd), ("model.C", p)):
        if dim > MAX_DIM:
            r.fail(key, f"too large (got dimension {dim}, want at most {MAX_DIM})")
    ts = r.get("model.ts", None)
    spec = dict(
        name=name,
        A=A, B=B, Bd=Bd, C=C,
        X=r.polytope("constraints.X", n), U=r.polytope("constraints.U", m),
        D1=r.polytope("constraints.D1", nd), D2=r.polytope("constraints.D2", nd),
        Q=r.matrix("weights.Q", (n, n)), R=r.matrix("weights.R", (m, m)),
        Py=r.matrix("weights.Py", (p, p)), Pd=r.matrix("weights.Pd", (nd, nd)),
        K=r.matrix("gains.K", (m, n)), L=r.matrix("gains.L", (nd, n)),
        N=r.number("horizon.N", kind=int, lo=1, hi=200),
        lam=r.number("horizon.lambda", 0.99, lo=0.0, hi=1.0, open_interval=True),
        ts=None if ts is None else r.number("model.ts", lo=0.0, hi=3600.0,
                                            open_interval=True),
        template_facets=r.number("sets.template_facets", 24, kind=int, lo=4, hi=256),
        tube_template=r.get("sets.tube_template", "refined"),
        steady_disturbance=r.get("sets.D_s", "paper"),
    )
    if spec["steady_disturbance"] not in STEADY_DISTURBANCE:
        r.fail("sets.D_s", f"unknown choice (got {short_repr(spec['steady_disturbance'])}, "
               f"want one of {list(STEADY_DISTURBANCE)})")
    if spec["tube_template"] not in TUBE_TEMPLATES:
        r.fail("sets.tube_template", f"unknown template (got {short_repr(spec['tube_template'])}"
               f", want one of {list(TUBE_TEMPLATES)})")
    if spec["ts"] is not None and spec["ts"] >= 3600.0:
        r.fail("model.ts", f"out of range (got {spec['ts']:g}, want 0 < ts < 3600 s)")
    for key in ("Q", "R", "Py", "Pd"):
        _positive_definite(r, "weights." + key, spec[key], semi=(key == "Q"))
    for key in ("P", "K_bar"):
        val = r.get("gains." + key, "dare")
        if isinstance(val, str):
            if val != "dare":
                r.fail("gains." + key, f'expected a matrix or "dare" (got {short_repr(val)}, '
                       'want a matrix or "dare")')
            spec[key] = None
        else:
            spec[key] = r.matrix("gains." + key, (n, n) if key == "P" else (m, n))
    if (spec["P"] is None) != (spec["K_bar"] is None):
        r.fail("gains", 'give both P and K_bar, or let both be "dare" (got one of them, want '
               'both or neither)')
    if spec["P"] is not None:
        _positive_definite(r, "gains.P", spec["P"])
    if spec["steady_disturbance"] == "D1":
        _check_convex_observer(r, spec["L"] @ spec["Bd"])
    identified = r.get("constraints.identified", None)
    spec["extra"] = {k: v for k, v in data.items()
                     if k not in ("name", "description", "model", "constraints", "weights",
                                  "gains", "horizon", "sets", "signals")}
    if identified is not None:
        if "identification" in spec["extra"]:
            r.fail("identification", "is written from [constraints] identified; give one of "
                   "the two (got both)")
        spec.update(_identified_sets(r, identified, source, spec))
    if "codegen" in spec["extra"]:
        check_codegen_table(spec["extra"]["codegen"], f"{source}: [codegen]")
    if "vehicle" in spec["extra"]:
        check_vehicle_table(spec["extra"]["vehicle"], f"{source}: [vehicle]")
        _vehicle_states(r, spec["extra"]["vehicle"], n)
    spec["signals"] = _signals(r, {"states": n, "inputs": m, "outputs": p, "disturbances": nd},
                               spec["extra"].get("vehicle", {}).get("states"))
    if "vehicle" in spec["extra"]:
        _predicted_states(r, spec["extra"]["vehicle"].get("predicted"),
                          spec["signals"].states, A)
    return DesignSpec(**spec)


def _vehicle_states(r: TableReader, vehicle: dict, n: int) -> None:
    """``[vehicle] states``, when given: one distinct C identifier per row of ``model.A`` (the
    names ``[signals] states`` then defaults to and must equal)."""
    names = vehicle.get("states")
    if names is None:
        return
    if len(names) != n or not all(NAME_PATTERN.fullmatch(v) for v in names):
        r.fail("vehicle.states", f"expected {n} names, one per row of model.A, each a C "
               f"identifier (got {short_repr(names)})")
    if len(set(names)) != n:
        r.fail("vehicle.states", f"names repeat (got {short_repr(names)})")


def _predicted_states(r: TableReader, predicted, states: tuple, A: np.ndarray) -> None:
    """``[vehicle] predicted``: distinct names of the design's states whose rows of the model
    involve predicted states only (the bridge runs those rows on the commands it sent)."""
    if predicted is None:
        return
    for name in predicted:
        if name not in states:
            r.fail("vehicle.predicted", f"names no state of the design (got {short_repr(name)}, "
                   f"want one of {list(states)})")
    if len(set(predicted)) != len(predicted):
        r.fail("vehicle.predicted", f"names repeat (got {short_repr(predicted)})")
    rows = [states.index(name) for name in predicted]
    for i in rows:
        for j in np.flatnonzero(A[i]):
            if int(j) not in rows:
                r.fail("vehicle.predicted", f"the model row of {states[i]!r} involves the "
                       f"measured state {states[j]!r} (got model.A[{i}][{j}] = {A[i, j]:g}, "
                       "want predicted states' rows that involve predicted states and inputs "
                       "only, since the bridge runs them on the commands it sent)")


def _signals(r: TableReader, dims: dict, vehicle_states) -> Signals:
    """``[signals]``: per group, distinct C identifiers, one per row of its vector."""
    names = {}
    for group, dim in dims.items():
        default = ([f"{_SIGNAL_PREFIX[group]}{i + 1}" for i in range(dim)]
                   if group != "states" or vehicle_states is None else vehicle_states)
        val = r.get(f"signals.{group}", default)
        if not isinstance(val, list) or len(val) != dim or not all(
                isinstance(v, str) and NAME_PATTERN.fullmatch(v) for v in val):
            r.fail(f"signals.{group}", f"expected {dim} names, each a C identifier "
                   f"(got {short_repr(val)})")
        if len(set(val)) != dim:
            r.fail(f"signals.{group}", f"names repeat (got {short_repr(val)})")
        names[group] = tuple(val)
    if vehicle_states is not None and list(names["states"]) != list(vehicle_states):
        r.fail("signals.states", f"differs from [vehicle] states (got {list(names['states'])},"
               f" want {vehicle_states})")
    return Signals(**names)


def load_design_file(path: str | Path) -> DesignSpec:
    """Read and validate a design file."""
    path = Path(path)
    text = read_text_file(path, "design file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DesignFileError(f"{path}: malformed TOML: {exc}") from None
    except RecursionError:
        raise DesignFileError(describe(str(path), "malformed TOML: nested too deeply",
                                       want="arrays and tables nested a few levels")) from None
    return parse_design(data, str(path))
