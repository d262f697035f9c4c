"""The design artifact: ``design.json`` with its content hash, read back as an :class:`Artifact`.

:func:`load_artifact` is the one loader: it checks the hash, then every field later stages
read, as a design file is checked (a crafted or damaged artifact is a
:class:`DesignFileError`, never a traceback).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from apc_codegen.design.config import (
    Signals,
    Weighting,
    check_name,
    parse_design,
    read_text_file,
)
from apc_codegen.design.polytope import Polytope
from apc_codegen.design.reader import TableReader
from apc_codegen.errors import DesignFileError, describe, short_repr

__all__ = ["FORMAT", "Artifact", "DesignSets", "content_hash", "read_artifact_body",
           "save_artifact_body", "load_artifact", "artifact_from_dict"]

FORMAT = "apc-design/1"


def content_hash(body: dict) -> str:
    """SHA-256 of the canonical JSON of everything but the hash itself."""
    canon = json.dumps({k: v for k, v in body.items() if k != "hash"}, sort_keys=True,
                       separators=(",", ":"))
    return hashlib.sha256(canon.encode()).hexdigest()


def save_artifact_body(body: dict, out_dir: str | Path) -> Path:
    """Write ``design.json`` of ``body`` into ``out_dir``: sorted keys, one space of indent,
    so the same design gives the same bytes wherever it is written (``apc design``, a
    generated controller folder)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "design.json"
    path.write_text(json.dumps(body, indent=1, sort_keys=True) + "\n")
    return path


def read_artifact_body(path: str | Path) -> dict:
    """Read a ``design.json`` (or the folder holding one), check its hash and its content.

    Every field later stages read is validated as a design file is (a crafted or damaged
    artifact is a :class:`DesignFileError`, exit 2, never a traceback).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "design.json"
    text = read_text_file(path, "design artifact", limit=256 << 20)
    try:
        body = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DesignFileError(f"{path}: cannot read the design artifact (malformed JSON: "
                              f"{exc})") from None
    except RecursionError:
        raise DesignFileError(describe(str(path), "malformed design artifact: JSON nested too "
                                       "deeply")) from None
    if not isinstance(body, dict):
        raise DesignFileError(describe(str(path), "not a design artifact", type(body).__name__,
                                       f"a JSON object of format {FORMAT!r}"))
    if body.get("format") != FORMAT:
        raise DesignFileError(describe(str(path), f"not an {FORMAT} artifact",
                                       body.get("format"), repr(FORMAT)))
    try:
        digest = content_hash(body)
    except (TypeError, ValueError, RecursionError):
        raise DesignFileError(f"{path}: malformed design artifact") from None
    if digest != body.get("hash"):
        raise DesignFileError(f"{path}: content hash mismatch: the artifact was edited by hand")
    validate_artifact(body, str(path))
    return body


def _set(space: str):
    """A field of :class:`DesignSets` living in ``space``: "x", "u", "d" or "theta"."""
    return field(metadata={"space": space})


@dataclass(frozen=True, eq=False)
class DesignSets:
    """Every set of a design, by its name in the paper (Sections 2.2, 3.2, 3.3; eq. numbers in
    :mod:`apc_codegen.design.sets`). Iterating gives the names, :meth:`items` the pairs."""

    D_L: Polytope = _set("d")       #: estimation-error set of the DOB (after eq. 5)
    D_s: Polytope = _set("d")       #: steady disturbance set, the range of d_f⁰ (7)
    W_L: Polytope = _set("x")       #: disturbance set of the tube dynamics
    S_K: Polytope = _set("x")       #: the tube: an RPI set of A_K under W_L
    K_S_K: Polytope = _set("u")     #: K S_K, what the tube costs the input
    X_bar: Polytope = _set("x")     #: X ⊖ S_K (16)
    U_bar: Polytope = _set("u")     #: U ⊖ K S_K (16)
    Theta: Polytope = _set("theta")  #: invariant set for tracking in (x, x_s, u_s)
    X_s: Polytope = _set("x")       #: λ X̄, the steady states
    U_s: Polytope = _set("u")       #: λ Ū, the steady inputs
    X_f0: Polytope = _set("x")      #: the terminal set for x_s = 0, u_s = 0

    def __iter__(self):
        return (f.name for f in fields(self))

    def items(self):
        return ((name, getattr(self, name)) for name in self)

    def to_dict(self) -> dict:
        return {name: P.to_dict() for name, P in self.items()}

    @classmethod
    def from_dict(cls, body: dict) -> "DesignSets":
        return cls(**{f.name: Polytope.from_dict(body[f.name]) for f in fields(cls)})

    @staticmethod
    def dims(n: int, m: int, nd: int) -> dict:
        """Each set's dimension for a design of these dimensions."""
        size = {"x": n, "u": m, "d": nd, "theta": 2 * n + m}
        return {f.name: size[f.metadata["space"]] for f in fields(DesignSets)}


_RESERVED = ("name", "description", "model", "constraints", "weights", "gains", "horizon", "sets",
             "qp", "signals")


def validate_artifact(body: dict, source: str) -> None:
    """Check an artifact's JSON body field by field (the spec part as a design file is)."""
    r = TableReader(source, body)
    for key in ("name", "dims", "model", "constraints", "weights", "gains", "lambda",
                "template_facets", "sets", "verified", "signals"):
        r.get(key)
    check_name(body["name"], f"{source}: name")
    for key in ("dims", "model", "constraints", "weights", "gains", "sets"):
        if not isinstance(body[key], dict):
            r.fail(key, f"expected an object (got {short_repr(body[key])})")
    if "ts" not in body["model"]:
        r.fail("model.ts", "missing key (want the sample time in s, or null for a design "
               "without one)")
    if not isinstance(body["verified"], bool):
        r.fail("verified", f"expected true or false (got {short_repr(body['verified'])})")
    extra = body.get("extra", {})
    if not isinstance(extra, dict) or any(k in extra for k in _RESERVED):
        r.fail("extra", f"expected an object of pass-through tables (got {short_repr(extra)})")
    _check_p_n_rows(r, body.get("qp"))
    mdl, g = body["model"], body["gains"]
    tree = {
        "name": body["name"],
        "model": {k: mdl.get(k) for k in ("A", "B", "Bd", "C") if k in mdl},
        "constraints": body["constraints"], "weights": body["weights"],
        "gains": {k: g[k] for k in ("K", "L", "P", "K_bar") if k in g},
        "horizon": {"N": body["dims"].get("N"), "lambda": body["lambda"]},
        # An artifact written before tube_template existed takes the design file's default.
        "sets": {**{k: body[k] for k in ("template_facets", "tube_template") if k in body},
                 **({"D_s": body["steady_disturbance"]} if "steady_disturbance" in body
                    else {})},
        "signals": body["signals"],
        **extra,
    }
    if mdl["ts"] is not None:
        tree["model"]["ts"] = mdl["ts"]
    spec = parse_design(tree, source)
    dims = {"n": spec.n, "m": spec.m, "nd": spec.nd, "p": spec.p, "N": spec.N}
    for key, want in dims.items():
        got = body["dims"].get(key)
        if isinstance(got, bool) or got != want:
            r.fail(f"dims.{key}", f"does not match the matrices (got {short_repr(got)}, "
                   f"want {want})")
    for name, dim in DesignSets.dims(spec.n, spec.m, spec.nd).items():
        val = r.get(f"sets.{name}")
        if not isinstance(val, dict) or set(val) != {"A", "b"}:
            r.fail(f"sets.{name}", f"expected an object {{A, b}} (got {short_repr(val)})")
        A = r.numbers(f"sets.{name}.A", val["A"], 2)
        b = r.numbers(f"sets.{name}.b", val["b"], 1)
        if A.shape[1] != dim or b.size != A.shape[0]:
            r.fail(f"sets.{name}", f"wrong shape (got A {A.shape[0]}x{A.shape[1]} and "
                   f"{b.size} offsets, want {dim} columns and one offset per row)")


def _check_p_n_rows(r: TableReader, qp) -> None:
    """``qp.p_n_rows``, when present: increasing row indices (their range is P_N's, checked
    when P_N is built)."""
    if qp is None:
        return
    rows = qp.get("p_n_rows") if isinstance(qp, dict) else None
    if set(qp if isinstance(qp, dict) else ()) != {"p_n_rows"} or not isinstance(rows, list) \
            or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in rows) \
            or any(b <= a for a, b in zip(rows, rows[1:])):
        r.fail("qp", f"expected {{p_n_rows: increasing row indices}} (got {short_repr(qp)})")


@dataclass(frozen=True, eq=False)
class Artifact(Weighting):
    """What the QPs, the code generator and the bridge read: matrices and sets, no checks."""

    name: str
    hash: str
    verified: bool
    ts: float | None
    P: np.ndarray
    K_bar: np.ndarray
    X: Polytope
    U: Polytope
    D1: Polytope
    D2: Polytope
    sets: DesignSets
    extra: dict
    signals: Signals
    #: P_N's kept rows (``qp.p_n_rows``), or None when the QP stage has not recorded them.
    p_n_rows: np.ndarray | None
    #: The JSON body it was read from (written out again unchanged by code generation).
    body: dict

    def require_ts(self, what: str) -> float:
        """The sample time, or a :class:`DesignFileError` saying ``what`` needs one."""
        if self.ts is None:
            raise DesignFileError(describe(f"design {self.name}: model.ts", f"missing: {what} "
                                           "needs the sample time", None,
                                           "a number of seconds > 0 in [model] ts"))
        return float(self.ts)


def artifact_from_dict(body: dict) -> Artifact:
    """Rebuild the :class:`Artifact` from the JSON body of ``design.json``."""
    arr = lambda v: np.asarray(v, float)  # noqa: E731
    mdl, w, g, c = body["model"], body["weights"], body["gains"], body["constraints"]
    return Artifact(
        name=body["name"], hash=body["hash"], verified=body["verified"],
        A=arr(mdl["A"]), B=arr(mdl["B"]), Bd=arr(mdl["Bd"]), C=arr(mdl["C"]), ts=mdl["ts"],
        Q=arr(w["Q"]), R=arr(w["R"]), Py=arr(w["Py"]), Pd=arr(w["Pd"]),
        K=arr(g["K"]), L=arr(g["L"]), P=arr(g["P"]), K_bar=arr(g["K_bar"]),
        N=int(body["dims"]["N"]), lam=float(body["lambda"]),
        **{k: Polytope.from_dict(c[k]) for k in ("X", "U", "D1", "D2")},
        sets=DesignSets.from_dict(body["sets"]),
        extra=body.get("extra", {}), body=body,
        signals=Signals(**{k: tuple(v) for k, v in body["signals"].items()}),
        p_n_rows=(np.asarray(body["qp"]["p_n_rows"], int) if "qp" in body else None),
    )


def load_artifact(path: str | Path) -> Artifact:
    """Read ``design.json`` (hash and content checked) as an :class:`Artifact`."""
    body = read_artifact_body(path)
    try:
        return artifact_from_dict(body)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise DesignFileError(f"{path}: malformed design artifact ({type(exc).__name__}: "
                              f"{short_repr(str(exc))})") from None
