"""Benchmark: per-module solve times of the generated C (paper Fig. 15) and peers side by side.

One closed-loop trajectory is recorded once (the generated controller flying the linear model
through a long random scenario); the C bench harness replays it, timing the observer
(DOB + P_d), reference (P_r) and controller (P_N + eq. 12) modules and the whole step; then
the same QPs of the same trajectory are solved by OSQP from Python and by every qpsolvers
backend installed here. Timing lives here and is printed as JSON; no test asserts a time.
"""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np
import qpsolvers
import scipy.sparse as sp

from apc_codegen.design.artifact import load_artifact
from apc_codegen.emit.binding import GeneratedController, build, codegen_info, write_trajectory
from apc_codegen.errors import UsageError, describe
from apc_codegen.plots.bench import write_histograms
from apc_codegen.qp import problems
from apc_codegen.qp.controller import MODULES, OsqpSolver
from apc_codegen.sim.scenarios import random_scenario

__all__ = ["record_trajectory", "run_harness", "module_stats", "peers", "daqp_ratio", "bench",
           "machine"]

#: The harness's column of each module's time.
COLUMNS = {m: f"t_{m}_us" for m in MODULES}
ITERS = {"observer": "it_pd", "reference": "it_pr", "controller": "it_pn"}
BUDGET_US = 1e6 / 30


def record_trajectory(folder: Path, art, steps: int, seed: int = 1) -> dict:
    """Fly the generated controller on the linear model; record x, r and every θ."""
    sc = random_scenario(art, steps, seed)
    ctrl = GeneratedController(folder, sc.z0)
    x = sc.x0.astype(float).copy()
    rec = {k: [] for k in ("x", "r", "d_hat", "d_f", "r_f")}
    for k in range(steps):
        res = ctrl.step(x, sc.r[k])
        u = res.u
        for key, val in (("x", x), ("r", sc.r[k]), ("d_hat", res.d_hat), ("d_f", res.d_f),
                         ("r_f", res.r_f)):
            rec[key].append(np.array(val, float))
        x = art.A @ x + art.B @ u + art.Bd @ sc.d[k]
    ctrl.close()
    return {"z0": sc.z0, **{k: np.array(v) for k, v in rec.items()}}


def run_harness(folder: Path, traj_file: Path, repeats: int = 3) -> list[dict]:
    """Run ``bench`` pinned to CPU 0; returns one row per timed step (warm-up excluded)."""
    cmd = [str(folder / "bench"), str(traj_file), "-c", "0", "-r", str(repeats)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(io.StringIO(out))]


def _pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def module_stats(rows: list[dict]) -> dict:
    """Per module: p50/p99/max µs (medians over the timed repeats), iterations, unsolved."""
    reps = sorted({r["repeat"] for r in rows})
    out = {}
    for module, col in COLUMNS.items():
        per_rep = [[r[col] for r in rows if r["repeat"] == rep] for rep in reps]
        stats = {f"{name}_us": float(np.median([_pct(v, q) for v in per_rep]))
                 for name, q in (("p50", 50), ("p99", 99), ("max", 100))}
        last = [r for r in rows if r["repeat"] == reps[-1]]
        if module in ITERS:
            it = [r[ITERS[module]] for r in last]
            solved = "ok_" + ITERS[module][3:]
            stats.update(iters_p50=_pct(it, 50), iters_p99=_pct(it, 99),
                         iters_max=float(max(it)),
                         unsolved=int(sum(r[solved] != 1 for r in last)))
            if module == "controller":
                stats["polished"] = int(sum(r["pol_pn"] for r in last))
        else:
            stats.update(iters_p50=None, iters_p99=None, iters_max=None,
                         unsolved=int(sum(r["fallback"] for r in last)))
        out[module] = stats
    return out


def _thetas(traj: dict) -> dict:
    """The parameters of P_d, P_r and P_N at every recorded step."""
    return {"p_d": traj["d_hat"], "p_r": np.hstack([traj["d_f"], traj["r"]]),
            "p_n": np.hstack([traj["x"], traj["d_f"], traj["r_f"]])}


def _reference(qps: dict, thetas: dict) -> dict:
    """High-accuracy solutions and objectives (OSQP at 1e-10, cross-checked by the tests)."""
    ref = {}
    for name, qp in qps.items():
        solver = OsqpSolver(qp)
        ref[name] = [solver.solve(t).z for t in thetas[name]]
    return ref


def _solve_peer(solver: str, qp: problems.ParametricQP, theta, dense: bool):
    """One solve with a qpsolvers backend: (x, internal seconds or None, wall seconds)."""
    q, l, u = qp.vectors(theta)
    lower = l > -problems.INF / 2
    G = sp.vstack([qp.A, -qp.A[lower]], format="csc")
    P = qp.P
    if dense:
        P, G = P.toarray(), G.toarray()
    problem = qpsolvers.Problem(P, q, G, np.r_[u, -l[lower]])
    kwargs = {"compute_timings": True} if solver in ("piqp", "proxqp") else {}
    t0 = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=solver, **kwargs)
    wall = time.perf_counter() - t0
    return (sol.x if sol.found else None), _internal_time(solver, sol.extras), wall


def _internal_time(solver: str, extras) -> float | None:
    """The solver's own timer, where qpsolvers passes one through (seconds)."""
    info = extras.get("info") if isinstance(extras, dict) else None
    if solver == "clarabel":
        return float(extras["solve_time"])
    if solver == "piqp" and info is not None:
        return float(info.run_time)
    if solver == "proxqp" and info is not None:
        return float(info.run_time) * 1e-6   # proxqp reports microseconds
    return None


def _solve_daqp(qp: problems.ParametricQP, theta):
    """DAQP through its own API, which reports its internal solve time."""
    from ctypes import c_double, c_int

    import daqp
    q, l, u = qp.vectors(theta)
    H = np.ascontiguousarray(qp.P.toarray())
    A = np.ascontiguousarray(qp.A.toarray())
    sense = np.zeros(len(u), dtype=c_int)
    t0 = time.perf_counter()
    x, _, flag, info = daqp.solve(H, q.astype(c_double), A, u.astype(c_double),
                                  np.maximum(l, -1e30).astype(c_double), sense)
    wall = time.perf_counter() - t0
    return (x if flag > 0 else None), float(info["solve_time"]), wall


def peers(qps: dict, thetas: dict, step_p50_us: float) -> list[dict]:
    """Every installed solver on the same QPs: time, accuracy against the reference."""
    ref = _reference(qps, thetas)
    rows = []
    osqp_solvers = {k: OsqpSolver(v, eps_abs=1e-5, eps_rel=1e-5, polishing=False)
                    for k, v in qps.items()}
    names = ["osqp-python"] + [s for s in qpsolvers.available_solvers if s != "osqp"]
    for name in names:
        internal, wall = np.zeros(len(thetas["p_n"])), np.zeros(len(thetas["p_n"]))
        has_timer, fails, viol, gap = True, 0, 0.0, 0.0
        for qname, qp in qps.items():
            for k, theta in enumerate(thetas[qname]):
                if name == "osqp-python":
                    t0 = time.perf_counter()
                    res = osqp_solvers[qname].solve(theta)
                    w = time.perf_counter() - t0
                    x, t_int = res.z, res.seconds
                elif name == "daqp":
                    x, t_int, w = _solve_daqp(qp, theta)
                else:
                    x, t_int, w = _solve_peer(name, qp, theta, dense=name == "quadprog")
                wall[k] += w
                if t_int is None:
                    has_timer = False
                else:
                    internal[k] += t_int
                if x is None:
                    fails += 1
                    continue
                viol = max(viol, qp.violation(x, theta))
                f_ref = qp.objective(ref[qname][k], theta)
                gap = max(gap, abs(qp.objective(x, theta) - f_ref) / max(1.0, abs(f_ref)))
        p50 = float(np.median(internal)) * 1e6 if has_timer else None
        rows.append({
            "solver": name,
            "internal_p50_us": p50,
            "internal_p99_us": float(np.percentile(internal, 99)) * 1e6 if has_timer else None,
            "wall_p50_us": float(np.median(wall)) * 1e6,
            "max_violation": viol, "objective_gap": gap, "failures": fails,
            "ratio_to_step": (p50 / step_p50_us) if p50 else None,
        })
    return rows


def daqp_ratio(folder: Path, traj_file: Path, qps: dict, thetas: dict, rounds: int = 3) -> dict:
    """Our step p50 over DAQP's own solve time (p50 of the sum over the three QPs per step).

    The two are timed in alternation, ``rounds`` times, and the median ratio is reported:
    this machine's speed drifts by up to 1.7x within a minute, so one ratio of two timings
    taken a minute apart would measure the drift.
    """
    ratios = []
    for _ in range(rounds):
        step = module_stats(run_harness(folder, traj_file, repeats=2))["step"]["p50_us"]
        internal = np.zeros(len(thetas["p_n"]))
        for name, qp in qps.items():
            internal += [_solve_daqp(qp, theta)[1] for theta in thetas[name]]
        ratios.append(step / (float(np.median(internal)) * 1e6))
    return {"rounds": ratios, "median": float(np.median(ratios))}


def machine() -> dict:
    """Where the figures were measured."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model or platform.processor(), "cores": os.cpu_count(),
            "system": platform.platform(), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d")}


def bench(folder: str | Path, steps: int = 10000, with_peers: bool = False,
          out_dir: str | Path | None = None, repeats: int = 3, seed: int = 1) -> dict:
    """Record, replay, time and (optionally) compare; writes JSON and PNGs to ``out_dir``."""
    folder = Path(folder)
    if not (folder / "Makefile").is_file() or not (folder / "apc_controller.h").is_file():
        raise UsageError(describe(str(folder), "not a generated controller folder",
                                  want="the --out folder of apc codegen, e.g. generated/drone"))
    art = load_artifact(folder)
    if not (folder / "bench").exists():
        build(folder)
    out = Path(out_dir) if out_dir else folder / "bench_out"
    out.mkdir(parents=True, exist_ok=True)
    traj = record_trajectory(folder, art, steps, seed)
    traj_file = write_trajectory(out / "trajectory.txt", traj["z0"], traj["x"], traj["r"])
    rows = run_harness(folder, traj_file, repeats)
    modules = module_stats(rows)
    result = {"design": art.name, "backend": _backend(folder), "steps": steps,
              "repeats_timed": repeats - 1, "modules": modules, "peers": [],
              "machine": machine()}
    if with_peers:
        qps = {"p_d": problems.p_d(art), "p_r": problems.p_r(art), "p_n": problems.p_n(art)}
        result["peers"] = peers(qps, _thetas(traj), modules["step"]["p50_us"])
        result["step_over_daqp"] = daqp_ratio(folder, traj_file, qps, _thetas(traj))
    result["figures"] = [str(p) for p in write_histograms(rows, result, out, COLUMNS, BUDGET_US)]
    (out / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def _backend(folder: Path) -> str:
    return codegen_info(folder)["backend"]
