"""Design sweeps: a grid over design parameters, each point built and certified, on Dask.

Every grid point is the design file with some entries replaced; it goes through
:func:`~apc_codegen.design.build.build_design` (all checks of ``apc design``) as one Dask task. A
point whose design raises (an empty tightened set, ρ >= 1, a value out of range) is a point
that does not certify, with the error's message. Per point the sweep reports the set sizes,
Assumption 7's scale and margin, and the operability measure of Section 3.7: the size of the
part of ``(A - I) X_s ⊕ B U_s`` outside ``-B_d D_s`` (length, area or volume for n <= 3;
Assumption 7's margin otherwise).

Parameters and their grids (``lo:hi:count`` on the command line):

- ``lambda``, ``D1_scale``, ``D2_scale`` (D_1, D_2 scaled about the origin): numbers;
- ``N``, ``template_facets``: integers (rounded, repeats dropped);
- ``L``, ``K``, ``Q``, ``R``, ``Py``, ``Pd``: matrices, each end ``c*I``, ``c*diag(a, b, ..)``
  or ``c`` (c times the design's own matrix); between ends of the same form the coefficient
  is interpolated, otherwise the matrices are.
"""

from __future__ import annotations

import copy
import itertools
import json
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull

from apc_codegen import tables
from apc_codegen.design.build import build_design
from apc_codegen.design.config import load_design_file, parse_design
from apc_codegen.design.polytope import Polytope
from apc_codegen.errors import ApcError, UsageError
from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.scale.cluster import add_cluster_arguments, dask_client, progress, worker_count

__all__ = ["PARAMETERS", "parse_param", "grid", "operability", "evaluate_point", "sweep",
           "markdown_table", "add_parsers", "cmd_sweep"]

#: Sweepable parameters: name -> (table, key, kind) of the design file.
PARAMETERS = {
    "lambda": ("horizon", "lambda", "number"),
    "N": ("horizon", "N", "integer"),
    "template_facets": ("sets", "template_facets", "integer"),
    "D1_scale": ("constraints", "D1", "scale"),
    "D2_scale": ("constraints", "D2", "scale"),
    **{name: (table, name, "matrix") for table, names in
       (("gains", ("L", "K")), ("weights", ("Q", "R", "Py", "Pd"))) for name in names},
}
#: Largest COUNT of one --param axis, and the largest grid.
MAX_COUNT = 1000
MAX_POINTS = 100_000
#: Rows of the Markdown table and bars of the figure (best first).
TOP = 10
_SIZE_NAMES = {1: "length", 2: "area", 3: "volume"}


# ---------------------------------------------------------------------- the grid
def parse_param(text: str) -> tuple[str, tuple]:
    """``"name=lo:hi:count"`` (or ``"name=value"``) -> ``(name, (lo, hi, count))``."""
    name, eq, spec = text.partition("=")
    name, parts = name.strip(), spec.split(":")
    if not eq or name not in PARAMETERS or len(parts) not in (1, 3):
        raise UsageError(f"--param {text!r}: expected NAME=LO:HI:COUNT or NAME=VALUE "
                              f"with NAME one of {sorted(PARAMETERS)}")
    if len(parts) == 1:
        return name, (parts[0], parts[0], 1)
    try:
        count = int(parts[2])
    except ValueError:
        count = 0
    if not 1 <= count <= MAX_COUNT:
        raise UsageError(f"--param {text!r}: COUNT out of range (got {parts[2].strip()!r}, "
                              f"want an integer in [1, {MAX_COUNT}])")
    return name, (parts[0].strip(), parts[1].strip(), count)


def _number(name: str, text) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise UsageError(f"parameter {name}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise UsageError(f"parameter {name}: not a finite number (got {text!r}, want a "
                              "finite number)")
    return value


def _endpoint(name: str, text, base: np.ndarray) -> tuple[float, str, np.ndarray]:
    """``c*I``, ``c*diag(..)``, ``c`` or ``I`` / ``diag(..)`` -> (c, form, matrix of the form)."""
    s = str(text).replace(" ", "")
    head, star, form = s.partition("*")
    if not star:
        head, form = (s, "") if s[:1].isdigit() or s[:1] in "+-." else ("1", s)
    c = _number(name, head)
    if form == "":
        M = base
    elif form == "I":
        M = np.eye(*base.shape)
    elif form.startswith("diag(") and form.endswith(")"):
        M = np.diag([_number(name, v) for v in form[5:-1].split(",")])
    else:
        raise UsageError(f"parameter {name}: {text!r}: expected c*I, c*diag(a, b, ..) or c")
    if M.shape != base.shape:
        raise UsageError(f"parameter {name}: {text!r} is {M.shape[0]}x{M.shape[1]}, the "
                              f"design's {name} is {base.shape[0]}x{base.shape[1]}")
    return c, form, M


def _matrix_values(name: str, lo, hi, count: int, base: np.ndarray) -> list[tuple]:
    """(label, matrix) along the grid between two matrix expressions."""
    (c0, f0, M0), (c1, f1, M1) = _endpoint(name, lo, base), _endpoint(name, hi, base)
    out = []
    for t in np.linspace(0.0, 1.0, count):
        if f0 == f1:
            c = c0 + t * (c1 - c0)
            out.append((f"{c:.4g}*{f0 or name}", (c * M0).tolist()))
        else:
            out.append((f"{lo}..{hi}@{t:.3g}", ((1 - t) * c0 * M0 + t * c1 * M1).tolist()))
    return out


def _values(name: str, spec: tuple, base_spec) -> list[tuple]:
    """(label, value) of every grid value of one parameter."""
    lo, hi, count = spec
    kind = PARAMETERS[name][2]
    if kind == "matrix":
        return _matrix_values(name, lo, hi, count, getattr(base_spec, name))
    values = np.linspace(_number(name, lo), _number(name, hi), count)
    if kind == "integer":
        return [(int(v), int(v)) for v in np.unique(np.round(values))]
    return [(float(v), float(v)) for v in values]


def _apply(data: dict, name: str, value) -> None:
    """Write one parameter value into the TOML tree ``data`` (in place)."""
    table, key, kind = PARAMETERS[name]
    node = data.setdefault(table, {})
    if kind != "scale":
        node[key] = value
        return
    entry = node[key]
    for field in ("lower", "upper") if "lower" in entry else ("b",):
        entry[field] = [value * v for v in entry[field]]


def grid(design_file: str | Path, params: dict) -> tuple[dict, list[dict]]:
    """The design file's TOML tree and the grid: one ``{name: (label, value)}`` per point.

    Parameters
    ----------
    design_file : str or Path
        The design file the points modify.
    params : dict
        ``name -> (lo, hi, count)`` (or a single value), names from :data:`PARAMETERS`.
    """
    base_spec = load_design_file(design_file)      # validates the file, gives base matrices
    data = tomllib.loads(Path(design_file).read_text())
    axes = []
    for name, spec in params.items():
        if name not in PARAMETERS:
            raise UsageError(f"parameter {name!r}: expected one of {sorted(PARAMETERS)}")
        spec = tuple(spec) if isinstance(spec, (tuple, list)) else (spec, spec, 1)
        if len(spec) != 3 or int(spec[2]) < 1:
            raise UsageError(f"parameter {name}: expected (lo, hi, count), got {spec!r}")
        axes.append([(name, v) for v in _values(name, spec, base_spec)])
    size = int(np.prod([len(a) for a in axes]))
    if size > MAX_POINTS:
        raise UsageError(f"--param: the grid is too large (got {size} points, want at most "
                              f"{MAX_POINTS})")
    return data, [{name: v for name, v in combo} for combo in itertools.product(*axes)]


# ---------------------------------------------------------------------- one point
def _volume(V: np.ndarray) -> float:
    """Volume of the convex hull of the rows of V (0 when they span less than the space)."""
    V = V - V.mean(axis=0)
    if np.linalg.matrix_rank(V, tol=1e-9 * max(1.0, np.abs(V).max())) < V.shape[1]:
        return 0.0
    return float(ConvexHull(V).volume) if V.shape[1] > 1 else float(np.ptp(V))


def operability(A, B, Bd, X_s: Polytope, U_s: Polytope, D_s: Polytope) -> float:
    """Size of ``((A - I) X_s ⊕ B U_s) \\ (-B_d D_s)`` (Section 3.7), for ``n <= 3``.

    The sum is the hull of the sums of vertices; the part of ``-B_d D_s`` inside it is
    subtracted, so the measure stays right when Assumption 7 fails.
    """
    n = A.shape[0]
    reach = ((X_s.vertices @ (A - np.eye(n)).T)[:, None, :]
             + (U_s.vertices @ B.T)[None, :, :]).reshape(-1, n)
    covered = Polytope.intersect(Polytope.from_vertices(reach),
                                 Polytope.from_vertices(-(D_s.vertices @ Bd.T)))
    return _volume(reach) - _volume(covered.vertices)


def evaluate_point(data: dict, point: dict, source: str = "<sweep>") -> dict:
    """Build and certify the design of one grid point; its row of the sweep table.

    Parameters
    ----------
    data : dict
        The design file's TOML tree (not modified).
    point : dict
        ``name -> (label, value)`` of the point.
    source : str
        Name of the design file, for messages.
    """
    t0 = time.perf_counter()
    tree = copy.deepcopy(data)
    for name, (_, value) in point.items():
        _apply(tree, name, value)
    row = {name: label for name, (label, _) in point.items()}
    try:
        design = build_design(parse_design(tree, f"{source} {row}"))
        message = "; ".join(design.failures)
    except ApcError as exc:
        design, message = None, str(exc)
    if design is None or not design.complete:
        return {**row, "certified": False, "message": message, "S_K_facets": None,
                "Theta_facets": None, "assumption7_scale": None, "assumption7_margin": None,
                "operability": None, "operability_kind": None,
                "seconds": round(time.perf_counter() - t0, 3)}
    s, sets, a7 = design.spec, design.sets, design.assumption7
    if s.n <= 3:
        value = operability(s.A, s.B, s.Bd, sets.X_s, sets.U_s, sets.D_s)
        kind = _SIZE_NAMES[s.n]
    else:
        value, kind = a7.margin, "assumption7_margin"
    return {**row, "certified": design.verified, "message": message,
            "S_K_facets": sets.S_K.n_facets, "Theta_facets": sets.Theta.n_facets,
            "assumption7_scale": a7.scale, "assumption7_margin": a7.margin,
            "operability": value, "operability_kind": kind,
            "seconds": round(time.perf_counter() - t0, 3)}


# ---------------------------------------------------------------------- the sweep
def _ranking(rows: list[dict]) -> list[int]:
    """Row indices, certified points first, each group by decreasing operability."""
    def key(i):
        r = rows[i]
        return (not r["certified"], -(r["operability"] if r["operability"] is not None
                                      else -np.inf))
    return sorted(range(len(rows)), key=key)


def sweep(design_file: str | Path, params: dict, scheduler: str | None = None,
          n_workers: int | None = None, out_dir: str | Path = "build/sweep",
          show_progress: bool = True) -> list[dict]:
    """Evaluate a grid of designs on Dask; write ``sweep.json``, ``sweep.md``, ``sweep.png``.

    Parameters
    ----------
    design_file : str or Path
        The design file (TOML) the grid modifies.
    params : dict
        ``name -> (lo, hi, count)``, e.g. ``{"lambda": (0.9, 0.999, 12),
        "L": ("0.3*I", "0.9*I", 7)}``; names from :data:`PARAMETERS`.
    scheduler : str, optional
        Address of a running Dask scheduler; without it a LocalCluster on 127.0.0.1.
    n_workers : int, optional
        Workers of the LocalCluster (default one per core; ignored with ``scheduler``).
    out_dir : str or Path
        Folder of the results.
    show_progress : bool
        Show a progress bar of points done (on stderr).

    Returns
    -------
    list of dict
        One row per grid point, in grid order (the last parameter varies fastest): the
        parameter labels, ``certified``, ``message``, ``S_K_facets``, ``Theta_facets``,
        ``assumption7_scale``, ``assumption7_margin``, ``operability``, ``operability_kind``
        and ``seconds``.
    """
    data, points = grid(design_file, params)
    t0 = time.perf_counter()
    with dask_client(scheduler, n_workers) as client:
        workers = worker_count(client)
        [shared] = client.scatter([data], broadcast=True)
        futures = [client.submit(evaluate_point, shared, p, str(design_file), pure=False)
                   for p in points]
        progress(futures, [1] * len(futures), "point", show_progress)
        rows = client.gather(futures)
    order = _ranking(rows)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    body = {"design": data.get("name"), "params": {k: list(v) if isinstance(v, (tuple, list))
                                                   else v for k, v in params.items()},
            "points": len(rows), "certified": sum(r["certified"] for r in rows),
            "best": order[:TOP], "seconds": round(time.perf_counter() - t0, 3),
            "workers": workers, "rows": rows}
    (out / "sweep.json").write_text(json.dumps(body, indent=1) + "\n")
    (out / "sweep.md").write_text(markdown_table(rows, list(params), order))
    _plot(rows, list(params), order, out / "sweep.png")
    return rows


def markdown_table(rows: list[dict], names: list[str], order: list[int]) -> str:
    """The sweep as a Markdown table, best points first."""
    head = ["rank", "point", *names, "certified", "S_K", "Θ", "A7 scale", "operability",
            "note"]
    body = []
    for rank, i in enumerate(order, 1):
        r = rows[i]
        note = r["message"][:90].replace("|", "/") + ("…" if len(r["message"]) > 90 else "")
        body.append([_cell(c) for c in [
            rank, i, *(r[n] for n in names), "yes" if r["certified"] else "**no**",
            r["S_K_facets"], r["Theta_facets"], r["assumption7_scale"], r["operability"],
            note]])
    lines = tables.markdown_table(head, body)
    return "\n".join(lines) + "\n"


def _cell(value) -> str:
    if value is None:
        return "–"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _plot(rows: list[dict], names: list[str], order: list[int], path: Path) -> Path:
    """(a) operability of every point, (b) the best certified points."""
    fig, (ax_all, ax_best) = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
    kind = next((r["operability_kind"] for r in rows if r["operability_kind"]), "operability")
    ok = [i for i in range(len(rows)) if rows[i]["certified"]]
    bad = [i for i in range(len(rows)) if not rows[i]["certified"]]
    ax_all.scatter(ok, [rows[i]["operability"] for i in ok], color="tab:green", s=18,
                   label="certified")
    ax_all.scatter(bad, [rows[i]["operability"] or 0.0 for i in bad], color="0.5", marker="x",
                   s=18, label="not certified (0 if no design)")
    ax_all.set_xlabel("grid point (" + ", ".join(names) + "; last fastest)")
    ax_all.set_ylabel(kind)
    ax_all.legend(fontsize=8)
    best = [i for i in order[:TOP] if rows[i]["certified"]]
    labels = [", ".join(f"{n}={rows[i][n]}" for n in names) for i in best]
    ax_best.barh(range(len(best)), [rows[i]["operability"] for i in best], color="tab:green")
    ax_best.set_yticks(range(len(best)), labels, fontsize=7)
    ax_best.invert_yaxis()
    ax_best.set_xlabel(kind)
    ax_best.set_title(f"best {len(best)} certified points")
    for ax in (ax_all, ax_best):
        ax.grid(True, alpha=0.3)
    return save_figure(fig, path)


# ---------------------------------------------------------------------- command line
def add_parsers(subparsers) -> None:
    """Add the ``sweep`` subcommand to an :mod:`argparse` subparsers object."""
    p = subparsers.add_parser("sweep", help="certify a grid of design parameters on Dask")
    p.add_argument("design_file", help="design file (TOML)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI:COUNT",
                   help=f"a grid axis; NAME one of {', '.join(PARAMETERS)} (repeatable)")
    add_cluster_arguments(p)
    p.add_argument("--out", default="build/sweep", help="folder of the results")
    p.add_argument("--json", action="store_true", help="print sweep.json")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    """``apc sweep``: 0 when the sweep ran (points that do not certify are results)."""
    if not args.param:
        raise UsageError("apc sweep needs at least one --param NAME=LO:HI:COUNT")
    params = dict(parse_param(p) for p in args.param)
    from apc_codegen.validate import check_out_dir
    check_out_dir(args.out)
    sweep(args.design_file, params, args.scheduler, args.workers, args.out)
    out = Path(args.out)
    if args.json:
        print((out / "sweep.json").read_text(), end="")
    else:
        lines = (out / "sweep.md").read_text().splitlines()
        print("\n".join(lines[:TOP + 2]))
        print(f"\n  wrote {out / 'sweep.json'}, {out / 'sweep.md'} and {out / 'sweep.png'}")
    return 0
