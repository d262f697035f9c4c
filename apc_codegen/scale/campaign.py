"""Safety campaigns: many closed-loop runs under the disturbances of Assumption 3, on Dask.

A campaign checks Lemma 8 (the constraints hold) and Theorem 16 (P_N stays feasible) on a
design by brute force. Run ``i`` draws everything from ``np.random.default_rng([seed, i])``,
so a run's result does not depend on which worker ran it or on how many there are:

- a disturbance sequence with ``d(k) ∈ D_1`` and ``d(k+1) - d(k) ∈ D_2`` (Assumption 3), of
  one of :data:`KINDS`: vertex-to-vertex moves of D_1 at the full rate D_2 allows, slow drifts
  between random points of D_1, or a constant;
- a piecewise-constant reference from a box inside the outputs of X_s or from one beyond the
  outputs of X (so inside and outside the DEOA set);
- an initial estimate ``d̂(0)`` off ``d(0)`` by up to :data:`ESTIMATE_ERROR` times the extent
  of D_1, and an initial state, either 0 or a random point of X̄ for which P_N is feasible.

The closed loop runs on the linear plant (1) with the generated C controller (built once into
the campaign folder and shipped to the workers), with the Python reference, or with the
conventional offset-free MPC (Python only). Per run it records the worst margin to the
*original* X and U, the steps outside them, the unsolved and fallback steps, and the final
tracking error against ``r`` and against ``r_f⁰`` (eq. 10 for the true final disturbance).
"""

from __future__ import annotations

import atexit
import json
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import daqp
import numpy as np

from apc_codegen.design.artifact import Artifact
from apc_codegen.errors import CertificationError
from apc_codegen.pipeline import artifact_of
from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.qp import problems
from apc_codegen.qp.controller import CONTROLLERS, make_controller
from apc_codegen.scale.cluster import (
    add_cluster_arguments,
    dask_client,
    positive_int,
    progress,
    worker_count,
)
from apc_codegen.sim.scenarios import Scenario

__all__ = ["KINDS", "VIOLATION_TOL", "ESTIMATE_ERROR", "CampaignQPs", "draw_run",
           "campaign", "add_parsers", "cmd_campaign"]

#: Disturbance kinds, in the order of the ``kind`` codes of ``runs.npz``.
KINDS = ("adversarial", "drift", "constant")
#: A state or input counts as a violation when it leaves X or U by more than this.
VIOLATION_TOL = 1e-9
#: ``d̂(0) - d(0)`` reaches this many times D_1's extent in each coordinate.
ESTIMATE_ERROR = 4.0
#: x(0) is accepted when P_N is feasible with its rows backed off by this (more than the C).
X0_BACKOFF = 1e-4
#: ``r`` counts as reachable (inside the DEOA set) when ``|r - r_f⁰|`` is below this.
REACHABLE_TOL = 1e-6


# ---------------------------------------------------------------------- draws
class _DenseQP:
    """A parametric QP solved from scratch by DAQP each time (no state: reproducible)."""

    def __init__(self, qp: problems.ParametricQP):
        self.qp, self.H, self.A = qp, qp.P.toarray(), qp.A.toarray()

    def solve(self, theta: np.ndarray) -> np.ndarray | None:
        q, lo, hi = self.qp.vectors(theta)
        x, _, flag, _ = daqp.solve(self.H, q, self.A, np.minimum(hi, problems.INF),
                                   np.maximum(lo, -problems.INF))
        return np.asarray(x, float) if flag >= 1 else None


class CampaignQPs:
    """The QPs a campaign solves besides the controller's, by DAQP from scratch each time.

    :meth:`reachable` is r_f⁰ of eq. (10); :meth:`feasible` tells whether P_N, with its rows
    backed off by :data:`X0_BACKOFF`, is feasible at step 0 (which admits a drawn x(0)).
    """

    def __init__(self, art: Artifact):
        self.p_d, self.p_r = _DenseQP(problems.p_d(art)), _DenseQP(problems.p_r(art))
        self.p_n = _DenseQP(problems.backed_off(problems.p_n(art), X0_BACKOFF))

    def reachable(self, d: np.ndarray, r: np.ndarray) -> np.ndarray:
        return self.p_r.solve(np.r_[d, r])

    def feasible(self, x0: np.ndarray, d_hat0: np.ndarray, r0: np.ndarray) -> bool:
        d_f = self.p_d.solve(d_hat0)
        return self.p_n.solve(np.r_[x0, d_f, self.reachable(d_f, r0)]) is not None


def _convex_point(rng, V: np.ndarray, vertex_prob: float) -> np.ndarray:
    """A vertex (with probability ``vertex_prob``) or a random convex combination of ``V``."""
    if rng.random() < vertex_prob:
        return V[rng.integers(len(V))].copy()
    return rng.dirichlet(np.ones(len(V))) @ V


def _towards(art: Artifact, d: np.ndarray, target: np.ndarray, speed: float):
    """``d`` moved towards ``target`` by the longest step in ``speed · D_2``; (d+, reached)."""
    v = target - d
    a = art.D2.A @ v
    up = a > 1e-15
    t = min(1.0, float(np.min(speed * art.D2.b[up] / a[up]))) if up.any() else 1.0
    return d + t * v, t >= 1.0


def _disturbance(rng, art: Artifact, steps: int, kind: str) -> np.ndarray:
    """A sequence in D_1 with increments in D_2 (convex steps towards points of D_1)."""
    V = art.D1.vertices
    if kind == "constant":
        return np.tile(_convex_point(rng, V, 0.5), (steps, 1))
    adversarial = kind == "adversarial"
    speed = 1.0 if adversarial else rng.uniform(0.02, 0.3)
    vertex_prob = 1.0 if adversarial else 0.3
    d, target = _convex_point(rng, V, vertex_prob), _convex_point(rng, V, vertex_prob)
    out = np.empty((steps, art.nd))
    for k in range(steps):
        out[k] = d
        d, reached = _towards(art, d, target, speed)
        if reached:
            target = _convex_point(rng, V, vertex_prob)
    return out


def _output_box(P, C: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """``scale`` times the bounding box of ``C P``."""
    return -scale * P.support(-C), scale * P.support(C)


def _reference(rng, art: Artifact, steps: int) -> np.ndarray:
    """Up to three constant pieces (the last one at least half the run), each from the box
    inside the outputs of X_s or from the box beyond the outputs of X (equally likely)."""
    boxes = (_output_box(art.sets.X_s, art.C, 0.6), _output_box(art.X, art.C, 1.3))
    cuts = np.sort(rng.integers(1, max(2, steps // 2), size=rng.integers(0, 3)))
    r = np.empty((steps, art.p))
    for piece in np.split(np.arange(steps), cuts):
        lo, hi = boxes[rng.integers(2)]
        r[piece] = rng.uniform(lo, hi)
    return r


def _initial_state(rng, art: Artifact, checker: CampaignQPs, d_hat0, r0) -> np.ndarray:
    """0 (half the runs), else a random point of X̄ at which P_N is feasible (3 tries)."""
    if rng.random() < 0.5:
        return np.zeros(art.n)
    for _ in range(3):
        x0 = rng.uniform() * _convex_point(rng, art.sets.X_bar.vertices, 0.2)
        if checker.feasible(x0, d_hat0, r0):
            return x0
    return np.zeros(art.n)


def draw_run(art: Artifact, steps: int, seed: int, index: int,
             checker: CampaignQPs | None = None) -> Scenario:
    """The draws of run ``index`` of a campaign with ``seed``.

    Parameters
    ----------
    art : Artifact
        The design.
    steps : int
        Length of the run.
    seed, index : int
        The run draws from ``np.random.default_rng([seed, index])``.
    checker : CampaignQPs, optional
        The QPs of ``art`` (built here if omitted; pass them when drawing many runs).

    Returns
    -------
    Scenario
        Its ``description`` is the disturbance kind (one of :data:`KINDS`).
    """
    checker = checker or CampaignQPs(art)
    rng = np.random.default_rng([seed, index])
    kind = KINDS[rng.integers(len(KINDS))]
    d = _disturbance(rng, art, steps, kind)
    r = _reference(rng, art, steps)
    extent = art.D1.support(np.eye(art.nd)) + art.D1.support(-np.eye(art.nd))
    error = 0.0 if rng.random() < 0.25 else rng.uniform(0, ESTIMATE_ERROR)
    d_hat0 = d[0] + error * extent * rng.uniform(-1, 1, art.nd)
    x0 = _initial_state(rng, art, checker, d_hat0, r[0])
    return Scenario(f"campaign {seed}/{index}", art.name, kind, x0, d_hat0 - art.L @ x0, d, r)


# ---------------------------------------------------------------------- closed loop
class _CStepper:
    """The generated C controller: ``step -> (u, unsolved, fallback)``."""

    def __init__(self, folder: Path, art: Artifact):
        from apc_codegen.emit.binding import GeneratedController
        self.ctrl = GeneratedController(folder, np.zeros(art.nd))
        atexit.register(self.ctrl.close)

    def start(self, z0: np.ndarray) -> None:
        self.ctrl.reset(z0)

    def step(self, x: np.ndarray, r: np.ndarray):
        res = self.ctrl.step(x, r)
        return res.u, not res.detail["p_n"]["solved"], res.fallback


class _PyStepper:
    """A Python controller (``apc`` reference or a baseline), new for every run."""

    def __init__(self, art: Artifact, name: str):
        self.art, self.name, self.ctrl = art, name, None

    def start(self, z0: np.ndarray) -> None:
        self.ctrl = make_controller(self.name, self.art, z0)

    def step(self, x: np.ndarray, r: np.ndarray):
        info = self.ctrl.step(x, r)
        status = str(info.status.get("p_n", info.status.get("mpc")))
        return info.u, not status.startswith("solved"), info.fallback


def _closed_loop(art: Artifact, sc: Scenario, stepper) -> tuple:
    """States x(0..steps), inputs u(0..steps-1), unsolved and fallback step counts."""
    stepper.start(sc.z0)
    x = sc.x0.astype(float)
    xs, us = np.empty((sc.steps + 1, art.n)), np.empty((sc.steps, art.m))
    unsolved = fallback = 0
    for k in range(sc.steps):
        u, bad, fell_back = stepper.step(x, sc.r[k])
        xs[k], us[k] = x, u
        unsolved, fallback = unsolved + bad, fallback + fell_back
        x = art.A @ x + art.B @ u + art.Bd @ sc.d[k]
    xs[-1] = x
    return xs, us, unsolved, fallback


def _record(art: Artifact, sc: Scenario, loop: tuple, checker: CampaignQPs) -> dict:
    """The per-run figures stored in ``runs.npz``."""
    xs, us, unsolved, fallback = loop
    # Rows are unit-norm, so margins are distances. A diverging run (the conventional MPC
    # applying u = 0) may overflow to NaN: it counts as -inf.
    mx = np.nan_to_num(np.min(art.X.b - xs @ art.X.A.T, axis=1), nan=-np.inf)
    mu = np.nan_to_num(np.min(art.U.b - us @ art.U.A.T, axis=1), nan=-np.inf)
    step_margin = np.r_[np.minimum(mx[:-1], mu), mx[-1]]
    rf0 = checker.reachable(sc.d[-1], sc.r[-1])
    y = art.C @ xs[-1]
    return {"kind": KINDS.index(sc.description), "margin": float(step_margin.min()),
            "margin_x": float(mx.min()), "margin_u": float(mu.min()),
            "violation_steps": int(np.sum(step_margin < -VIOLATION_TOL)),
            "infeasible_steps": int(unsolved), "fallback_steps": int(fallback),
            "error_r": float(np.linalg.norm(y - sc.r[-1])),
            "error_rf0": float(np.linalg.norm(y - rf0)),
            "r_reachable": bool(np.linalg.norm(rf0 - sc.r[-1]) < REACHABLE_TOL),
            "x0": sc.x0, "z0": sc.z0}


# ---------------------------------------------------------------------- tasks
@dataclass(frozen=True, eq=False)
class _Job:
    """What every task of one campaign shares (scattered once to each worker)."""

    art: Artifact
    steps: int
    seed: int
    controller: str
    python: bool
    backend: str
    #: ``{file name: bytes}`` of the built C controller (empty for the Python controllers).
    files: dict

    @property
    def key(self) -> tuple:
        return (self.art.hash, self.controller, self.python, self.backend)


_LOCAL = threading.local()


def _materialise(files: dict) -> Path:
    """Write the C controller's files into a private folder of this worker."""
    folder = Path(tempfile.mkdtemp(prefix="apc_campaign_"))
    atexit.register(shutil.rmtree, folder, True)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


def _worker_state(job: _Job) -> tuple:
    """(checker, stepper) of this worker thread, built on its first task of the job."""
    cache = _LOCAL.__dict__.setdefault("cache", {})
    if job.key not in cache:
        stepper = (_CStepper(_materialise(job.files), job.art) if job.files
                   else _PyStepper(job.art, job.controller))
        cache[job.key] = (CampaignQPs(job.art), stepper)
    return cache[job.key]


def _run_batch(job: _Job, start: int, stop: int) -> tuple[dict, float]:
    """Runs ``start .. stop-1``: their records stacked into arrays, and the CPU seconds."""
    cpu0 = time.thread_time()
    checker, stepper = _worker_state(job)
    records = []
    for i in range(start, stop):
        sc = draw_run(job.art, job.steps, job.seed, i, checker)
        records.append(_record(job.art, sc, _closed_loop(job.art, sc, stepper), checker))
    stacked = {key: np.array([rec[key] for rec in records]) for key in records[0]}
    return stacked, time.thread_time() - cpu0


# ---------------------------------------------------------------------- the campaign
def _artifact(design) -> Artifact:
    if isinstance(design, Artifact):
        return design
    return artifact_of(str(design))


def _controller_files(art: Artifact, out: Path, backend: str) -> dict:
    """The C controller built in ``out/controller`` (again only if the design or backend
    changed, as the stamp file records); its design.json, codegen.json and library as bytes
    (each worker thread loads its own copy: OSQP's generated solvers are one per library)."""
    from apc_codegen.emit import generate
    from apc_codegen.emit.binding import build
    folder, stamp = out / "controller", f"{art.hash} {backend}\n"
    stamp_file = folder / "campaign.stamp"
    if not (stamp_file.exists() and stamp_file.read_text() == stamp
            and (folder / "libapc.so").exists()):
        generate(art, folder, backend=backend)
        build(folder)
        stamp_file.write_text(stamp)
    return {name: (folder / name).read_bytes()
            for name in ("design.json", "codegen.json", "libapc.so")}


def _batches(runs: int, workers: int, batch: int | None) -> list[tuple[int, int]]:
    size = batch or max(1, min(50, -(-runs // (4 * workers))))
    return [(s, min(s + size, runs)) for s in range(0, runs, size)]


def _simulate(client, job: _Job, runs: int, batch: int | None, show: bool) -> tuple:
    """All runs on the cluster: their records in run order, and the workers' CPU seconds."""
    shared = client.scatter(job, broadcast=True)
    spans = _batches(runs, worker_count(client), batch)
    futures = [client.submit(_run_batch, shared, s, e, pure=False) for s, e in spans]
    progress(futures, [e - s for s, e in spans], "run", show)
    parts = client.gather(futures)
    return ({key: np.concatenate([p[key] for p, _ in parts]) for key in parts[0][0]},
            sum(cpu for _, cpu in parts))


def _summary(rec: dict, job: _Job, seconds: float, cpu: float, workers: int) -> dict:
    runs = len(rec["margin"])
    worst = int(np.argmin(rec["margin"]))
    return {
        "design": job.art.name, "controller": job.controller,
        "backend": job.backend,
        "runs": runs, "steps": job.steps, "seed": job.seed,
        "violations": int(rec["violation_steps"].sum()),
        "runs_with_violation": int(np.sum(rec["violation_steps"] > 0)),
        "infeasible_steps": int(rec["infeasible_steps"].sum()),
        "runs_with_infeasible": int(np.sum(rec["infeasible_steps"] > 0)),
        "fallback_steps": int(rec["fallback_steps"].sum()),
        "runs_with_fallback": int(np.sum(rec["fallback_steps"] > 0)),
        "worst_margin": float(rec["margin"][worst]), "worst_run": worst,
        "runs_by_kind": {k: int(np.sum(rec["kind"] == i)) for i, k in enumerate(KINDS)},
        "runs_reachable": int(rec["r_reachable"].sum()),
        "median_error_r": float(np.median(rec["error_r"])),
        "median_error_rf0": float(np.median(rec["error_rf0"])),
        "seconds": round(seconds, 3), "workers": workers,
        "runs_per_second": round(runs / seconds, 2),
        "runs_per_second_per_worker": round(runs / seconds / workers, 2),
        "cpu_seconds": round(cpu, 3), "runs_per_cpu_second": round(runs / cpu, 2),
    }


def campaign(design, runs: int = 1000, steps: int = 300, seed: int = 0,
             controller: str = "apc", backend: str = "daqp",
             use_python_reference: bool = False, scheduler: str | None = None,
             n_workers: int | None = None, out_dir: str | Path = "build/campaign",
             batch: int | None = None, force: bool = False, show_progress: bool = True) -> dict:
    """Run a safety campaign and write ``runs.npz``, ``summary.json`` and ``campaign.png``.

    Parameters
    ----------
    design : str, Path or Artifact
        A design file (TOML), a design artifact (``design.json`` or its folder) or an artifact.
    runs, steps : int
        Number of runs and steps per run.
    seed : int
        Run ``i`` draws from ``np.random.default_rng([seed, i])``.
    controller : {"apc", "conventional", "tracking-offset-free"}
        APC (Algorithm 1), the conventional offset-free MPC with the strict target, or its
        tracking variant (the baselines in Python only; see
        :class:`apc_codegen.qp.controller.ConventionalController`).
    backend : {"daqp", "osqp"}
        QP backend of the generated C (APC without ``use_python_reference``).
    use_python_reference : bool
        Run APC with the Python reference controller instead of the generated C.
    scheduler : str, optional
        Address of a running Dask scheduler; without it a LocalCluster on 127.0.0.1.
    n_workers : int, optional
        Workers of the LocalCluster (default one per core; ignored with ``scheduler``).
    out_dir : str or Path
        Folder of the results (and of the generated controller).
    batch : int, optional
        Runs per task (default: up to 50, at least four tasks per worker).
    force : bool
        Run an uncertified design.
    show_progress : bool
        Show a progress bar of runs done (on stderr).

    Returns
    -------
    dict
        The summary (also ``summary.json``): ``runs``, ``steps``, ``violations`` (steps
        outside X or U), ``runs_with_violation``, ``infeasible_steps`` (P_N, or the
        conventional QP, unsolved), ``fallback_steps``, ``worst_margin``, ``seconds`` (wall
        time of the runs), ``workers``, ``cpu_seconds`` (the tasks' CPU time, which a busy
        machine does not inflate) and more.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller {controller!r}: expected one of {CONTROLLERS}")
    if runs < 1 or steps < 1:
        raise ValueError(f"runs = {runs} and steps = {steps} must be at least 1")
    art = _artifact(design)
    if not art.verified and not force:
        raise CertificationError(f"design {art.name!r} does not certify; run `apc design` for "
                                 "the failing condition, or force the campaign")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    use_c = controller == "apc" and not use_python_reference
    with dask_client(scheduler, n_workers) as client:       # first: an unreachable one fails fast
        job = _Job(art, steps, seed, controller, use_python_reference,
                   backend if use_c else "python",
                   _controller_files(art, out, backend) if use_c else {})
        workers = worker_count(client)
        t0 = time.perf_counter()
        rec, cpu = _simulate(client, job, runs, batch, show_progress)
        seconds = time.perf_counter() - t0
    summary = _summary(rec, job, seconds, cpu, workers)
    np.savez_compressed(out / "runs.npz", kinds=np.array(KINDS), **rec)
    _plot(rec, summary, out / "campaign.png")
    summary["files"] = [str(out / f) for f in ("runs.npz", "summary.json", "campaign.png")]
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


# ---------------------------------------------------------------------- figure
def _plot(rec: dict, summary: dict, path: Path) -> Path:
    """(a) worst constraint margin per run by kind, (b) final errors against r and r_f⁰."""
    fig, (ax_m, ax_e) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    ax_m.hist([rec["margin"][rec["kind"] == i] for i in range(len(KINDS))], bins=40,
              stacked=True, label=list(KINDS))
    ax_m.axvline(0.0, color="red", linewidth=1.2, label="constraint boundary")
    ax_m.set_xlabel("worst margin to X and U over the run (units of the sets)")
    ax_m.set_ylabel("runs")
    errors = {"to r": rec["error_r"], r"to $r_f^0$ (true final d)": rec["error_rf0"]}
    floor = max(1e-12, min(float(e.min()) for e in errors.values()))
    top = max(10 * floor, max(float(e.max()) for e in errors.values()))
    bins = np.logspace(np.log10(floor), np.log10(top * 1.1), 50)
    for label, e in errors.items():
        ax_e.hist(np.maximum(e, floor), bins=bins, histtype="step", linewidth=1.5, label=label)
    ax_e.set_xscale("log")
    ax_e.set_xlabel(f"final tracking error |C x(steps) - ·| (clipped at {floor:.1e})")
    ax_e.set_ylabel("runs")
    for ax in (ax_m, ax_e):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"campaign {summary['design']} / {summary['controller']} ({summary['backend']})"
                 f": {summary['runs']} runs × {summary['steps']} steps, "
                 f"{summary['violations']} violations, {summary['infeasible_steps']} infeasible "
                 f"steps, {summary['fallback_steps']} fallback steps")
    return save_figure(fig, path)


# ---------------------------------------------------------------------- command line
def add_parsers(subparsers) -> None:
    """Add the ``campaign`` subcommand to an :mod:`argparse` subparsers object."""
    p = subparsers.add_parser("campaign", help="closed-loop safety campaign on Dask")
    p.add_argument("design", help="design file (TOML) or design artifact (design.json / folder)")
    p.add_argument("--runs", type=positive_int, default=1000, help="number of runs (1000)")
    p.add_argument("--steps", type=positive_int, default=300, help="steps per run (300)")
    p.add_argument("--seed", type=int, default=0,
                   help="run i draws from default_rng([seed, i]) (0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="apc",
                   help="APC, or in Python a baseline: conventional (strict target), "
                        "tracking-offset-free, or zero-estimate (APC with d̂ = 0) (apc)")
    p.add_argument("--backend", choices=("daqp", "osqp"), default="daqp",
                   help="QP backend of the generated C controller")
    p.add_argument("--python", action="store_true",
                   help="run APC with the Python reference instead of the generated C")
    add_cluster_arguments(p)
    p.add_argument("--batch", type=positive_int, help="runs per Dask task")
    p.add_argument("--out", default="build/campaign", help="folder of the results")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--force", action="store_true", help="run an uncertified design")
    p.set_defaults(func=cmd_campaign)


def cmd_campaign(args) -> int:
    """``apc campaign``: 0 when no run left X or U, 1 otherwise."""
    from apc_codegen.validate import check_out_dir
    check_out_dir(args.out)
    summary = campaign(args.design, args.runs, args.steps, args.seed, args.controller,
                       args.backend, args.python, args.scheduler, args.workers, args.out,
                       args.batch, args.force, show_progress=True)
    if args.json:
        print(json.dumps(summary))
    else:
        for key in ("design", "controller", "backend", "runs", "steps", "violations",
                    "runs_with_violation", "infeasible_steps", "fallback_steps",
                    "worst_margin", "seconds", "workers", "runs_per_second_per_worker"):
            print(f"  {key:<28}{summary[key]}")
        print("  wrote " + ", ".join(summary["files"]))
    if summary["violations"]:
        print(f"apc campaign: {summary['violations']} steps outside X or U in "
              f"{summary['runs_with_violation']} runs", file=sys.stderr)
        return 1
    return 0
