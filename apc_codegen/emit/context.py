"""The context every template of a controller folder is rendered from, built once.

:func:`build_context` canonicalises a design artifact, its three QPs, the resolved
:class:`~apc_codegen.emit.options.CodegenOptions` and a
:class:`~apc_codegen.emit.targets.Target` (the host is one more target) into a
:class:`Context`: a frozen mapping of plain values (strings, numbers, C initialisers as
text, and tuples and mappings of them), with a SHA-256 digest that goes into codegen.json.
Nothing is computed in a template but the glue.

The keys, by group:

- the design: ``name``, ``hash``, ``prefix`` (``drone_``), ``PREFIX``, ``signals``, the
  dimensions ``nx nu nd ny N``;
- the options: ``backend``, ``float_type``, ``backoff``, ``accept_tol``, ``primal_tol``;
- the target: ``target`` (``host`` or the MCU's name), ``target_kind`` (``host``/``mcu``),
  ``caps`` (each QP's iteration cap) and, for an MCU, its flags, clock, memory map, timer
  and budget (:class:`~apc_codegen.emit.targets.Target`'s fields);
- the controller's data: ``K``, ``K_bar``, ``L``, the observer's ``obs_*`` maps, U
  (``u_box`` and ``u_lo``/``u_hi`` or ``u_A``/``u_b``), P_N's sparse rows ``pn_A*``, its
  back-off, where x_s, u_s, x(0), u are in its z, the maps to x[1] and x[N];
- the QPs: ``qps`` (sizes, dense matrices and CSR parameter maps of P_d, P_r, P_N),
  ``max_n``, ``max_m``, ``index_type``;
- DAQP only: ``blocks`` (each QP block's LDP as DAQP's setup formed it, its bounds as affine
  maps of θ, P_N's certified rows), ``block_first``, ``max_nt``, ``max_group_cols``;
- the binding's structs: ``qp_info_fields``, ``info_fields``, ``init_codes``.
"""

from __future__ import annotations

import hashlib
import json
import re
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

from apc_codegen.design.artifact import Artifact
from apc_codegen.design.config import check_name
from apc_codegen.design.saturation import InputSaturation
from apc_codegen.emit.binding import C_TYPES, INFO_FIELDS, INIT_CODES, QP_INFO_FIELDS
from apc_codegen.emit.ldp import certified_rows, compose, daqp_setup
from apc_codegen.emit.options import HOST_ITER_LIMIT, CodegenOptions
from apc_codegen.emit.sources import DAQP_VERSION, daqp_sources
from apc_codegen.emit.targets import Target, iteration_caps
from apc_codegen.emit.writer import render_file
from apc_codegen.errors import DesignFileError, UnsupportedDesignError
from apc_codegen.qp import problems
from apc_codegen.qp.blocks import qp_blocks

__all__ = ["Context", "PREFIXES", "build_context", "c_array"]

#: The QPs of Algorithm 1 with their C keys (pd_workspace.c, PD_NVAR, drone_pd_solver).
PREFIXES = (("p_d", "pd"), ("p_r", "pr"), ("p_n", "pn"))
QP_TITLES = {"pd": "P_d", "pr": "P_r", "pn": "P_N"}
#: The per-backend part of apc_backend.h (the solver's state in a workspace).
BACKEND_HEADERS = {"osqp": "backend_osqp.h.j2", "daqp": "backend_daqp.h.j2"}
#: A group column without a pair (apc_daqp_workspace.h).
NO_PAIR = 255


@dataclass(frozen=True)
class Context:
    """The frozen values a controller folder is rendered from (see the module doc)."""

    values: types.MappingProxyType

    def digest(self) -> str:
        """SHA-256 of the values as canonical JSON (sorted keys)."""
        text = json.dumps(_thaw(self.values), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def _freeze(value):
    if isinstance(value, dict):
        return types.MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(_freeze(v) for v in value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _thaw(value):
    if isinstance(value, types.MappingProxyType):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


def build_qps(art: Artifact, opts: CodegenOptions) -> dict:
    """The three QPs; P_N's rows are backed off by ``opts.backoff``."""
    return {"p_d": problems.p_d(art), "p_r": problems.p_r(art),
            "p_n": problems.backed_off(problems.p_n(art), opts.backoff)}


def build_context(art: Artifact, qps: dict, opts: CodegenOptions, target: Target,
                  out: Path) -> Context:
    """The one context of ``art`` for ``target`` (DAQP's setup runs in ``out``)."""
    values = {**_design_context(art, qps, opts), **_target_context(target)}
    blocks = {name: qp_blocks(qps[name]) for name, _ in PREFIXES}   # each QP's, split once
    values["caps"] = ([HOST_ITER_LIMIT] * len(PREFIXES) if target.kind == "host" else
                      iteration_caps([qps[name] for name, _ in PREFIXES],
                                     [blocks[name] for name, _ in PREFIXES], target))
    if opts.backend == "daqp":
        values.update(_daqp_context(values, qps, blocks, opts, out))
    return Context(_freeze(values))


def _target_context(target: Target) -> dict:
    """The target's part: its name and kind; an MCU's flags, clock, memory map, timer."""
    values = {"target": target.name, "target_kind": target.kind}
    if target.kind == "mcu":
        values.update(cpu_flags=target.cpu_flags, qemu_machine=target.qemu_machine,
                      clock_mhz=target.clock_mhz, budget_us=target.budget_us,
                      flash_origin=target.flash_origin, flash_kb=target.flash_kb,
                      ram_origin=target.ram_origin, ram_kb=target.ram_kb, timer=target.timer,
                      icount_shift=target.icount_shift,
                      ticks_per_instruction=target.ticks_per_instruction, mcu=target.mcu,
                      daqp_sources=target.daqp_sources)
    return values


def _daqp_context(context: dict, qps: dict, qp_blocks_of: dict, opts: CodegenOptions,
                  out: Path) -> dict:
    """The DAQP backend's part of the context: every QP block (``qp_blocks_of``, by QP) with the LDP
    DAQP's setup forms for it (``daqp_render.c``, run here) and its bounds composed as affine
    maps of θ (:func:`apc_codegen.emit.ldp.compose`), as C initialisers in the build's
    precision; ``block_first``: each QP's first block; ``max_nt``."""
    backoff = {"p_d": np.zeros(qps["p_d"].n_con), "p_r": np.zeros(qps["p_r"].n_con),
               "p_n": problems.backoff_vector(qps["p_n"], opts.backoff)}
    single = opts.float_type == "float"
    cast = (lambda v: np.asarray(v, np.float32).astype(float)) if single else np.asarray  # noqa: E731
    blocks, first, parts = [], [0], []
    for index, (name, key) in enumerate(PREFIXES):
        qp = qps[name]
        H, A = qp.P.toarray(), qp.A.toarray()
        for i, blk in enumerate(qp_blocks_of[name]):
            v, r = blk.vars, blk.rows
            parts.append((qp, blk, name))
            blocks.append({"key": f"{key}{i}", "KEY": f"{key}{i}".upper(), "qp": QP_TITLES[key],
                           "qp_name": name, "qp_index": index, "n": len(v), "m": len(r),
                           "vars": _c_ints(v), "rows": _c_ints(r),
                           "H": c_array(H[np.ix_(v, v)]), "A": c_array(A[np.ix_(r, v)])})
        first.append(len(blocks))
    render_file("daqp_render.c.j2", out / "daqp_render.c", {**context, "blocks": blocks})
    setups = daqp_setup(out / "daqp_render.c", daqp_sources())
    group_cols = [1]
    for entry, (qp, blk, name) in zip(blocks, parts):
        setup = setups[entry["key"]]
        ldp = compose(qp, blk, setup)
        rows = None
        if name == "p_n":   # the QP whose rows are certified (and backed off)
            rows = certified_rows(qp, blk, setup, ldp, backoff[name], opts.accept_tol)
            group_cols += [len(g.plus) for g in rows.groups]
        entry.update(nt=len(ldp.theta), theta=_c_ints(ldp.theta), state=setup.state,
                     diagonal=int(setup.diagonal), sense=_c_ints(setup.sense),
                     **{k: c_array(cast(getattr(source, k)))
                        for source, keys in ((setup, ("M", "scaling")),
                                             (ldp, ("D", "d0", "width", "V", "v0")))
                        for k in keys},
                     rinv=c_array(cast(setup.rinv_packed)),
                     W=None if ldp.W is None else c_array(cast(ldp.W)),
                     certified=None if rows is None else _certified_context(rows, cast))
    return {"blocks": blocks, "block_first": first,
            "max_nt": max(1, max(e["nt"] for e in blocks)), "max_group_cols": max(group_cols)}


def _certified_context(rows, cast) -> dict:
    """:class:`~apc_codegen.emit.ldp.CertifiedRows` as C initialisers."""
    groups = [{"first": g.first, "rows": len(g.Q), "cols": len(g.plus), "plus": _c_ints(g.plus),
               "minus": _c_ints(np.where(g.minus >= 0, g.minus, NO_PAIR)),
               "Q": c_array(cast(g.Q))} for g in rows.groups]
    return {"groups": groups, **{k: c_array(cast(getattr(rows, k)))
                                 for k in ("u0", "width", "margin", "keep")}}


def _c_ints(values) -> str:
    return "{" + ", ".join(str(int(v)) for v in values) + "}" if len(values) else "{0}"


def c_array(values) -> str:
    """Numbers as a C initialiser, round-trip exact (repr, never %f)."""
    flat = np.asarray(values, float).reshape(-1)
    if flat.size == 0:
        return "{0}"
    items = [repr(float(v)) for v in flat]
    lines = [", ".join(items[i:i + 6]) for i in range(0, len(items), 6)]
    return "{\n    " + ",\n    ".join(lines) + "\n}"


def _csr(G: np.ndarray) -> dict:
    """A parameter map as CSR initialisers (most of its entries are zero)."""
    M = sp.csr_matrix(np.where(np.abs(G) > 0, G, 0.0))
    M.eliminate_zeros()
    return {"p": "{" + ", ".join(map(str, M.indptr)) + "}",
            "i": "{" + ", ".join(map(str, M.indices)) + "}" if M.nnz else "{0}",
            "x": c_array(M.data), "nnz": max(1, int(M.nnz))}


def _cholesky(H: np.ndarray, name: str) -> np.ndarray:
    """L with H = L Lᵀ (the polishing's factor; every QP of a design is strictly convex)."""
    try:
        return np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        raise UnsupportedDesignError(f"{name}: the cost matrix is not positive definite; "
                                     "check the weights Q, R, P_y, P_d of the design file"
                                     ) from None


def _qp_context(qp: problems.ParametricQP, key: str) -> dict:
    """Sizes, affine maps and (for DAQP) dense matrices of one QP, as C initialisers."""
    H = qp.P.toarray()
    return {"key": key, "KEY": key.upper(), "title": QP_TITLES[key], "n": qp.n_var, "m": qp.n_con,
            "nt": qp.n_theta, "H": c_array(H), "H_chol": c_array(_cholesky(H, qp.name)),
            "A": c_array(qp.A.toarray()),
            **{k: c_array(getattr(qp, k)) for k in ("q0", "l0", "u0")},
            **{k: _csr(getattr(qp, k)) for k in ("Gq", "Gl", "Gu")}}


def _design_context(art: Artifact, qps: dict, opts: CodegenOptions) -> dict:
    """The design's and the options' part of the context (the same for every target)."""
    pn = qps["p_n"]
    L, A, B, Bd = art.L, art.A, art.B, art.Bd
    A_csc = pn.A.tocsc()
    maps = {k: c_array(pn.maps[k][0]) for k in ("x[1]", f"x[{art.N}]")}
    sat = InputSaturation(art.U)
    # The name reaches C comments, a C string, the Makefile and README: it must be an
    # identifier (checked at load already; checked again here, where it is pasted).
    check_name(art.name, "design name")
    if not re.fullmatch(r"[0-9a-f]{64}", str(art.hash)):
        raise DesignFileError(f"design {art.name}: hash: not a SHA-256 digest")
    qp_list = [_qp_context(qps[name], key) for name, key in PREFIXES]
    prefix = f"{art.name}_"
    return {
        "name": art.name, "hash": art.hash, "osqp_version": osqp.__version__,
        "prefix": prefix, "PREFIX": prefix.upper(), "signals": art.signals.to_dict(),
        "qp_info_fields": _struct_fields(QP_INFO_FIELDS, prefix),
        "info_fields": _struct_fields(INFO_FIELDS, prefix), "init_codes": INIT_CODES,
        "backend_header": BACKEND_HEADERS[opts.backend],
        "max_n": max(q["n"] for q in qp_list), "max_m": max(q["m"] for q in qp_list),
        "daqp_version": DAQP_VERSION, "backend": opts.backend,
        "float_type": opts.float_type, "backoff": repr(float(opts.backoff)),
        "primal_tol": "(c_float)1e-6" if opts.float_type == "float" else "1e-9",
        "accept_tol": repr(float(opts.accept_tol)),
        "nx": art.n, "nu": art.m, "nd": art.nd, "ny": art.p, "N": art.N,
        "qps": qp_list,
        "K": c_array(art.K), "K_bar": c_array(art.K_bar), "L": c_array(L),
        "obs_Az": c_array(np.eye(art.nd) - L @ Bd),
        "obs_Gx": c_array(L - L @ A - L @ Bd @ L),
        "obs_Gu": c_array(-L @ B),
        "pn_x0": pn.z_parts["x0"].start, "pn_u": pn.z_parts["u"].start,
        "pn_map_x1": maps["x[1]"], "pn_map_xN": maps[f"x[{art.N}]"],
        **_steady_offsets(pn, art.n),
        "pn_Ap": "{" + ", ".join(map(str, A_csc.indptr)) + "}",
        "pn_Ai": "{" + ", ".join(map(str, A_csc.indices)) + "}",
        "pn_Ax": c_array(A_csc.data), "pn_nnz": int(A_csc.nnz),
        "pn_backoff": c_array(problems.backoff_vector(pn, opts.backoff)),
        "index_type": _index_type(max(max(q.n_var, q.n_con, q.n_theta, q.A.nnz, q.Gq.size,
                                          q.Gl.size, q.Gu.size) for q in qps.values())),
        **_input_set_context(sat),
    }


def _steady_offsets(pn: problems.ParametricQP, n: int) -> dict:
    """Where x_s and u_s are in P_N's z: its steady part, read directly (not through a map)."""
    start = pn.z_parts["steady"].start
    for key, offset in (("x_s", start), ("u_s", start + n)):
        E, E_t = pn.maps[key]
        pick = np.eye(pn.n_var)[offset:offset + E.shape[0]]
        if not (np.array_equal(E, pick) and not np.any(E_t)):
            raise UnsupportedDesignError(f"{pn.name}: {key} is not a part of z")
    return {"pn_xs": start, "pn_us": start + n}


def _index_type(largest: int) -> str:
    """The C type of the sparse maps' indices: 16 bits where they fit (half the flash)."""
    return "uint16_t" if largest < 2 ** 16 else "int32_t"


def _struct_fields(fields, prefix: str) -> list[dict]:
    """A field list of binding.py as C declarations (``decl``) with their comments."""
    out = []
    for name, kind, count, doc in fields:
        size = f"[{prefix.upper()}APC_{count}]" if count else ""
        out.append({"decl": f"{C_TYPES[kind].format(prefix=prefix)} {name}{size};", "doc": doc})
    return out


def _input_set_context(sat: InputSaturation) -> dict:
    """U for the saturation of the applied input: its box, or its rows (a general polytope)."""
    if sat.is_box:
        return {"u_box": True, "u_lo": c_array(sat.box[0]), "u_hi": c_array(sat.box[1])}
    return {"u_box": False, "u_rows": int(sat.A.shape[0]), "u_A": c_array(sat.A),
            "u_b": c_array(sat.b)}
