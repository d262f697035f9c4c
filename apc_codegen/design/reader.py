"""Reading checked values out of a design's TOML tree, and the checks other tables share.

:class:`TableReader` reads typed numbers, matrices and polytopes from the tree and names
``file: [table].key`` in every error (:class:`~apc_codegen.errors.DesignFileError`);
:func:`check_number`, :func:`check_name`, :func:`check_codegen_table` and
:func:`check_vehicle_table` check the values of tables later stages read; :func:`read_text_file`
reads a bounded UTF-8 file. :mod:`.config` builds the design from them.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from apc_codegen.design.polytope import Polytope
from apc_codegen.errors import DesignFileError, describe, short_repr

__all__ = ["TableReader", "NAME_PATTERN", "MAX_ABS", "MAX_DIM", "MAX_ROWS", "MAX_FILE_BYTES",
           "check_number", "check_name", "check_codegen_table", "check_vehicle_table",
           "read_text_file"]

#: A design name is a C identifier: it becomes the generated code's symbol prefix and the
#: default folder ``generated/<name>``, so it can never be a path or carry C or make syntax.
NAME_PATTERN = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")
#: Largest magnitude of any number of a design (matrices, sets, gains): beyond it the LPs and
#: the DARE lose every digit (1e300 overflows them).
MAX_ABS = 1e8
#: Largest dimension (n, m, n_d, p) and number of rows of a set.
MAX_DIM = 64
MAX_ROWS = 2000
#: Largest design file read (bytes).
MAX_FILE_BYTES = 4 << 20
#: Bounds of the numbers of the [codegen] table.
BACKOFF_RANGE = (0.0, 1e-2)
ACCEPT_TOL_RANGE = (1e-15, 1e-3)


class TableReader:
    """Reads typed values from the TOML tree, naming ``file: [table].key`` in every error."""

    def __init__(self, source: str, data: dict):
        self.source, self.data = source, data

    def fail(self, key: str, msg: str):
        raise DesignFileError(f"{self.source}: {key}: {msg}")

    def get(self, key: str, default: Any = ...):
        node: Any = self.data
        parts = key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, dict):
                self.fail(".".join(parts[:i]), f"expected a table, got {short_repr(node)}")
            if part not in node:
                if default is not ...:
                    return default
                self.fail(key, "missing key")
            node = node[part]
        return node

    def matrix(self, key: str, shape: tuple[int | None, int | None]) -> np.ndarray:
        val = self.get(key)
        if isinstance(val, dict) and "diag" in val:
            M = np.diag(self.numbers(key + ".diag", val["diag"], 1))
        else:
            M = self.numbers(key, val, 2)
        for want, got, what in zip(shape, M.shape, ("rows", "columns")):
            if want is not None and want != got:
                self.fail(key, f"has {got} {what}, expected {want} "
                          f"(got shape {M.shape[0]}x{M.shape[1]}, want "
                          f"{shape[0] or '?'}x{shape[1] or '?'})")
        return M

    def numbers(self, key: str, val: Any, ndim: int) -> np.ndarray:
        """A list (``ndim`` 1) or a list of equal-length rows (2) of finite, bounded numbers.

        Every element is checked for its type first (no bool, no string, no deeper nesting),
        so nothing is coerced: ``true`` is not 1.0.
        """
        want = "a list of numbers" if ndim == 1 else "a list of equal-length rows of numbers"
        if isinstance(val, np.ndarray):
            val = val.tolist()
        if not isinstance(val, list) or not val:
            self.fail(key, describe("", "expected " + want, val)[2:])
        rows = [val] if ndim == 1 else val
        width = None
        for i, row in enumerate(rows):
            if ndim == 2 and (not isinstance(row, list) or not row):
                self.fail(f"{key}[{i}]", f"expected a non-empty row of numbers, got "
                          f"{short_repr(row)}")
            if width is None:
                width = len(row)
            elif len(row) != width:
                self.fail(key, f"rows of unequal length (got {len(row)} in row {i}, want "
                          f"{width})")
            for j, v in enumerate(row):
                where = f"{key}[{j}]" if ndim == 1 else f"{key}[{i}][{j}]"
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    self.fail(where, f"expected a number (got {short_repr(v)}, want a finite "
                              "number; true and false are not numbers)")
                if not math.isfinite(v):
                    self.fail(where, f"not a finite number (got {short_repr(v)}, want a finite "
                              "number)")
                if abs(v) > MAX_ABS:
                    self.fail(where, f"out of range (got {v:g}, want |value| <= {MAX_ABS:g})")
        if len(rows) > MAX_ROWS or (width or 0) > MAX_ROWS:
            self.fail(key, f"too large (got {len(rows)}x{width}, want at most {MAX_ROWS} rows "
                      "and columns)")
        return np.array(val, dtype=float)

    def only(self, key: str, allowed: set):
        """Fail on keys of the table ``key`` that the schema does not know (likely typos)."""
        table = self.data if not key else self.get(key, {})
        if isinstance(table, dict):
            unknown = sorted(set(table) - allowed)
            if unknown:
                self.fail(key or "(top level)", f"unknown key {unknown[0]!r} "
                          f"(got {unknown[0]!r}, want one of {sorted(allowed)})")

    def polytope(self, key: str, dim: int) -> Polytope:
        """A C-set given as a box (``lower``, ``upper``) or as ``A x <= b``."""
        val = self.get(key)
        if not isinstance(val, dict):
            self.fail(key, "expected a table {lower = [...], upper = [...]} or "
                      "{A = [[...]], b = [...]}")
        self.only(key, {"lower", "upper"} if ("lower" in val or "upper" in val) else {"A", "b"})
        if "lower" in val or "upper" in val:
            lo = self.numbers(key + ".lower", self.get(key + ".lower"), 1)
            hi = self.numbers(key + ".upper", self.get(key + ".upper"), 1)
            for k, v in ((".lower", lo), (".upper", hi)):
                if v.size != dim:
                    self.fail(key + k, f"has {v.size} entries, expected {dim} (got {v.size}, "
                              f"want {dim})")
            bad = np.flatnonzero((lo > 0) | (hi < 0))
            if bad.size:
                i = int(bad[0])
                self.fail(key, f"does not contain the origin: coordinate {i} (got "
                          f"[{lo[i]:g}, {hi[i]:g}], want lower <= 0 <= upper: express it "
                          "relative to an operating point)")
            if np.any(hi <= lo):
                i = int(np.flatnonzero(hi <= lo)[0])
                self.fail(key, f"coordinate {i} is empty (got upper {hi[i]:g} <= lower "
                          f"{lo[i]:g}, want upper > lower)")
            return Polytope.box(lo, hi)
        A = self.matrix(key + ".A", (None, dim))
        b = self.numbers(key + ".b", self.get(key + ".b"), 1)
        if b.size != A.shape[0]:
            self.fail(key + ".b", f"has {b.size} entries, expected {A.shape[0]} (got {b.size}, "
                      f"want one per row of A: {A.shape[0]})")
        if np.any(b < 0):
            i = int(np.flatnonzero(b < 0)[0])
            self.fail(key, f"does not contain the origin: row {i} (got b = {b[i]:g}, want "
                      "b >= 0)")
        P = Polytope.from_halfspaces(A, b)
        if not _positively_spanning(P.A):
            self.fail(key, "is unbounded (want a bounded polytope: a C-set)")
        return P

    def number(self, key: str, default: Any = ..., kind=float, lo=None, hi=None,
               open_interval: bool = False):
        val = self.get(key, default)
        try:
            return check_number(val, kind, lo, hi, open_interval)
        except ValueError as exc:
            self.fail(key, str(exc))


def _positively_spanning(A: np.ndarray) -> bool:
    """The rows of ``A`` positively span R^n, i.e. ``{x | A x <= b}`` is bounded for every b.

    They do iff they span R^n and some strictly positive combination of them is zero: one LP
    (λ >= 1, Aᵀλ = 0) and a rank, instead of 2n support LPs.
    """
    from scipy.optimize import linprog
    m, n = A.shape
    if m <= n or np.linalg.matrix_rank(A) < n:
        return False
    res = linprog(np.zeros(m), A_eq=A.T, b_eq=np.zeros(n), bounds=(1.0, None),
                  method="highs")
    return res.status == 0


def check_number(val, kind=float, lo=None, hi=None, open_interval: bool = False):
    """``val`` as ``kind`` if it is a finite number (not a bool) in range, else ValueError
    with the message ``what (got X, want Y)``."""
    brackets = "()" if open_interval else "[]"
    rng = (f"in {brackets[0]}{'-inf' if lo is None else f'{lo:g}'}, "
           f"{'inf' if hi is None else f'{hi:g}'}{brackets[1]}")
    noun = "an integer" if kind is int else "a number"
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise ValueError(f"expected {noun} (got {short_repr(val)}, want {noun} {rng})")
    if not math.isfinite(val):
        raise ValueError(f"not a finite number (got {short_repr(val)}, want {noun} {rng})")
    if kind is int and int(val) != val:
        raise ValueError(f"expected an integer (got {short_repr(val)}, want {noun} {rng})")
    val = kind(val)
    below = lo is not None and (val <= lo if open_interval else val < lo)
    above = hi is not None and (val >= hi if open_interval else val > hi)
    if below or above:
        raise ValueError(f"out of range (got {val:g}, want {noun} {rng})")
    return val


def check_name(name, where: str) -> str:
    """The design name, if it is a C identifier of at most 32 characters."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise DesignFileError(describe(where, "not a C identifier", name,
                                       "[A-Za-z_][A-Za-z0-9_]{0,31}, e.g. \"drone\""))
    return name


def check_codegen_table(table, where: str) -> dict:
    """The ``[codegen]`` table: known keys, choices and numbers in their documented ranges."""
    if not isinstance(table, dict):
        raise DesignFileError(describe(where, "expected a table", table,
                                       '[codegen] with backend = "osqp" | "daqp", ...'))
    allowed = {"backend": ("osqp", "daqp"), "float_type": ("double", "float")}
    ranges = {"backoff": BACKOFF_RANGE, "accept_tol": ACCEPT_TOL_RANGE}
    for key, val in table.items():
        if key in allowed:
            if val not in allowed[key] or not isinstance(val, str):
                raise DesignFileError(describe(f"{where}.{key}", "unknown value", val,
                                               " or ".join(map(repr, allowed[key]))))
        elif key in ranges:
            try:
                check_number(val, float, *ranges[key])
            except ValueError as exc:
                raise DesignFileError(f"{where}.{key}: {exc}") from None
        else:
            raise DesignFileError(describe(where, f"unknown key {short_repr(key)}",
                                           want=f"one of {sorted([*allowed, *ranges])}"))
    return table


#: The numbers of [vehicle] the bridge, the sim and the report read, and their ranges.
_VEHICLE_NUMBERS = {"mass": (0.0, 1e4), "g": (0.0, 100.0), "hover_altitude": (0.0, 1e4),
                    "drag": (0.0, 100.0)}
#: Those that may be 0 (the others must be positive).
_VEHICLE_MAY_BE_ZERO = ("hover_altitude", "drag")


def check_vehicle_table(table, where: str) -> dict:
    """The ``[vehicle]`` table: positive mass and g, a hover altitude, lists of state names."""
    if not isinstance(table, dict):
        raise DesignFileError(describe(where, "expected a table", table,
                                       "[vehicle] with mass, g, hover_altitude, states"))
    for key, (lo, hi) in _VEHICLE_NUMBERS.items():
        if key in table:
            try:
                check_number(table[key], float, lo, hi,
                             open_interval=key not in _VEHICLE_MAY_BE_ZERO)
            except ValueError as exc:
                raise DesignFileError(f"{where}.{key}: {exc}") from None
    for key in ("states", "predicted"):
        if key in table:
            val = table[key]
            if not isinstance(val, list) or not all(isinstance(v, str) and len(v) <= 64
                                                    for v in val):
                raise DesignFileError(describe(f"{where}.{key}", "expected a list of state "
                                               "names", val, 'e.g. ["p_y", "p_z", "v_y", "v_z"]'))
    return table


def read_text_file(path: Path, what: str, error=DesignFileError,
                   limit: int = MAX_FILE_BYTES) -> str:
    """The UTF-8 text of a file, or ``error`` naming the file and what is wrong with it."""
    try:
        if path.is_dir():
            raise error(describe(str(path), f"cannot read the {what}", "a folder", "a file"))
        with open(path, "rb") as f:
            raw = f.read(limit + 1)
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if len(raw) > limit:
        raise error(describe(str(path), f"the {what} is too large", f"more than {limit} bytes",
                             f"at most {limit} bytes"))
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise error(describe(str(path), f"the {what} is not UTF-8 text",
                             f"byte 0x{raw[exc.start]:02x} on line {line}",
                             "UTF-8 text: save the file as UTF-8")) from None
