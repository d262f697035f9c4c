"""Design files: TOML in, one validated, frozen :class:`DesignSpec` out.

Every check of the file's form happens here, once, and fails with a :class:`DesignFileError`
naming the file and the key. The schema is documented in ``docs/design-file.md``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DesignFileError
from .polytope import Polytope

__all__ = ["Dimensions", "DesignSpec", "load_design_file", "parse_design"]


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
class DesignSpec(Dimensions):
    """Everything a design file states: model (1), sets, weights (13), gains, horizon."""

    name: str
    A: np.ndarray
    B: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    X: Polytope
    U: Polytope
    D1: Polytope
    D2: Polytope
    Q: np.ndarray
    R: np.ndarray
    Py: np.ndarray
    Pd: np.ndarray
    K: np.ndarray
    L: np.ndarray
    N: int
    lam: float
    #: ``None`` means "compute from the DARE of (A, B, Q, R)".
    P: np.ndarray | None = None
    K_bar: np.ndarray | None = None
    ts: float | None = None
    template_facets: int = 24
    #: Free-form tables passed through to later stages ([vehicle], [codegen], [scenarios]).
    extra: dict = field(default_factory=dict)


class _Reader:
    """Reads typed values from the TOML tree, naming ``file: [table].key`` in every error."""

    def __init__(self, source: str, data: dict):
        self.source, self.data = source, data

    def fail(self, key: str, msg: str):
        raise DesignFileError(f"{self.source}: {key}: {msg}")

    def get(self, key: str, default: Any = ...):
        node: Any = self.data
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is not ...:
                    return default
                self.fail(key, "missing key")
            node = node[part]
        return node

    def matrix(self, key: str, shape: tuple[int | None, int | None]) -> np.ndarray:
        val = self.get(key)
        if isinstance(val, dict) and "diag" in val:
            M = np.diag(self._numbers(key + ".diag", val["diag"], 1))
        else:
            M = self._numbers(key, val, 2)
        for want, got, what in zip(shape, M.shape, ("rows", "columns")):
            if want is not None and want != got:
                self.fail(key, f"has {got} {what}, expected {want} "
                          f"(shape {M.shape[0]}x{M.shape[1]}, expected "
                          f"{shape[0] or '?'}x{shape[1] or '?'})")
        return M

    def _numbers(self, key: str, val: Any, ndim: int) -> np.ndarray:
        try:
            M = np.array(val, dtype=float)
        except (TypeError, ValueError):
            self.fail(key, "expected numbers in a " + ("list" if ndim == 1 else "list of rows"))
        if M.ndim != ndim:
            self.fail(key, f"expected a {'list' if ndim == 1 else 'list of equal-length rows'}"
                      f" of numbers, got {M.ndim}-D data")
        if not np.all(np.isfinite(M)):
            self.fail(key, "contains a non-finite number")
        return M

    def only(self, key: str, allowed: set):
        """Fail on keys of the table ``key`` that the schema does not know (likely typos)."""
        table = self.data if not key else self.get(key, {})
        if isinstance(table, dict):
            unknown = sorted(set(table) - allowed)
            if unknown:
                self.fail(key or "(top level)", f"unknown key {unknown[0]!r} "
                          f"(expected one of {sorted(allowed)})")

    def polytope(self, key: str, dim: int) -> Polytope:
        """A C-set given as a box (``lower``, ``upper``) or as ``A x <= b``."""
        val = self.get(key)
        if not isinstance(val, dict):
            self.fail(key, "expected a table {lower = [...], upper = [...]} or {A = [[...]], b = [...]}")
        self.only(key, {"lower", "upper"} if ("lower" in val or "upper" in val) else {"A", "b"})
        if "lower" in val or "upper" in val:
            lo = self._numbers(key + ".lower", self.get(key + ".lower"), 1)
            hi = self._numbers(key + ".upper", self.get(key + ".upper"), 1)
            for k, v in ((".lower", lo), (".upper", hi)):
                if v.size != dim:
                    self.fail(key + k, f"has {v.size} entries, expected {dim}")
            bad = np.flatnonzero((lo > 0) | (hi < 0))
            if bad.size:
                i = int(bad[0])
                self.fail(key, f"does not contain the origin: coordinate {i} ranges over "
                          f"[{lo[i]:g}, {hi[i]:g}] (express it relative to an operating point)")
            if np.any(hi <= lo):
                i = int(np.flatnonzero(hi <= lo)[0])
                self.fail(key, f"coordinate {i} has upper {hi[i]:g} <= lower {lo[i]:g}")
            return Polytope.box(lo, hi)
        A = self.matrix(key + ".A", (None, dim))
        b = self._numbers(key + ".b", self.get(key + ".b"), 1)
        if b.size != A.shape[0]:
            self.fail(key + ".b", f"has {b.size} entries, expected {A.shape[0]} (rows of A)")
        if np.any(b < 0):
            i = int(np.flatnonzero(b < 0)[0])
            self.fail(key, f"does not contain the origin: row {i} has b = {b[i]:g} < 0")
        P = Polytope.from_halfspaces(A, b)
        h = P.support_lp(np.vstack([np.eye(dim), -np.eye(dim)]))
        if not np.all(np.isfinite(h)):
            self.fail(key, "is unbounded (a C-set must be a bounded polytope)")
        return P

    def number(self, key: str, default: Any = ..., kind=float, lo=None, hi=None,
               open_interval: bool = False):
        val = self.get(key, default)
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            self.fail(key, f"expected a number, got {val!r}")
        if kind is int and int(val) != val:
            self.fail(key, f"expected an integer, got {val!r}")
        val = kind(val)
        below = lo is not None and (val <= lo if open_interval else val < lo)
        above = hi is not None and (val >= hi if open_interval else val > hi)
        if below or above:
            brackets = "()" if open_interval else "[]"
            self.fail(key, f"is {val:g}, must lie in {brackets[0]}{lo}, {hi}{brackets[1]}")
        return val


def _positive_definite(r: _Reader, key: str, M: np.ndarray, semi: bool = False):
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        r.fail(key, "is not symmetric")
    lo = float(np.min(np.linalg.eigvalsh(M)))
    if lo < 0 or (lo == 0 and not semi):
        r.fail(key, f"is not positive definite (smallest eigenvalue {lo:.3g})")


#: Known keys per table; [vehicle], [codegen] and other tables pass through to later stages.
_SCHEMA = {
    "model": {"A", "B", "Bd", "C", "ts"},
    "constraints": {"X", "U", "D1", "D2"},
    "weights": {"Q", "R", "Py", "Pd"},
    "gains": {"K", "L", "P", "K_bar"},
    "horizon": {"N", "lambda"},
    "sets": {"template_facets"},
}


def parse_design(data: dict, source: str = "<design>") -> DesignSpec:
    """Validate a parsed TOML tree and build the :class:`DesignSpec`."""
    r = _Reader(source, data)
    for table, allowed in _SCHEMA.items():
        r.only(table, allowed)
    A = r.matrix("model.A", (None, None))
    n = A.shape[0]
    if A.shape[1] != n:
        r.fail("model.A", f"must be square, got {A.shape[0]}x{A.shape[1]}")
    B = r.matrix("model.B", (n, None))
    m = B.shape[1]
    Bd = r.matrix("model.Bd", (n, None))
    nd = Bd.shape[1]
    C = r.matrix("model.C", (None, n))
    p = C.shape[0]
    spec = dict(
        name=str(r.get("name")),
        A=A, B=B, Bd=Bd, C=C,
        X=r.polytope("constraints.X", n), U=r.polytope("constraints.U", m),
        D1=r.polytope("constraints.D1", nd), D2=r.polytope("constraints.D2", nd),
        Q=r.matrix("weights.Q", (n, n)), R=r.matrix("weights.R", (m, m)),
        Py=r.matrix("weights.Py", (p, p)), Pd=r.matrix("weights.Pd", (nd, nd)),
        K=r.matrix("gains.K", (m, n)), L=r.matrix("gains.L", (nd, n)),
        N=r.number("horizon.N", kind=int, lo=1, hi=200),
        lam=r.number("horizon.lambda", 0.99, lo=0.0, hi=1.0, open_interval=True),
        ts=r.number("model.ts", None) if r.get("model.ts", None) is not None else None,
        template_facets=r.number("sets.template_facets", 24, kind=int, lo=4, hi=256),
    )
    for key in ("Q", "R", "Py", "Pd"):
        _positive_definite(r, "weights." + key, spec[key], semi=(key == "Q"))
    for key in ("P", "K_bar"):
        val = r.get("gains." + key, "dare")
        if isinstance(val, str):
            if val != "dare":
                r.fail("gains." + key, f'expected a matrix or "dare", got {val!r}')
            spec[key] = None
        else:
            spec[key] = r.matrix("gains." + key, (n, n) if key == "P" else (m, n))
    if (spec["P"] is None) != (spec["K_bar"] is None):
        r.fail("gains", 'give both P and K_bar, or let both be "dare"')
    if spec["P"] is not None:
        _positive_definite(r, "gains.P", spec["P"])
    spec["extra"] = {k: v for k, v in data.items()
                     if k not in ("name", "description", "model", "constraints", "weights",
                                  "gains", "horizon", "sets")}
    return DesignSpec(**spec)


def load_design_file(path: str | Path) -> DesignSpec:
    """Read and validate a design file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DesignFileError(f"{path}: cannot read the design file ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DesignFileError(f"{path}: malformed TOML: {exc}") from None
    return parse_design(data, str(path))
