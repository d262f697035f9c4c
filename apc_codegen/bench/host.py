"""Benchmark: per-module solve times of the generated C (paper Fig. 15) and peers side by side.

One closed-loop trajectory is recorded once (the generated controller flying the linear model
through a long random scenario); the C bench harness replays it, timing the observer
(DOB + P_d), reference (P_r) and controller (P_N + eq. 12) modules and the whole step. With
peers, the same QPs of the same trajectory are solved in C by DAQP's own API, OSQP's generated
code and CVXPYgen's solver (:mod:`apc_codegen.bench.peers`), timed in rounds alternating with
the harness and with the limit of a step (a plain loop of as many multiply-adds as the step
does), and from Python by OSQP and every qpsolvers backend installed here (wall time of the
call, and accuracy). Timing lives here and is printed as JSON; no test asserts a time.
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

from apc_codegen.bench import peers
from apc_codegen.design.artifact import load_artifact
from apc_codegen.emit.binding import GeneratedController, build, codegen_info, write_trajectory
from apc_codegen.errors import UsageError, describe
from apc_codegen.plots.bench import write_histograms
from apc_codegen.qp import problems
from apc_codegen.qp.controller import MODULES, OsqpSolver
from apc_codegen.sim import closed_loop
from apc_codegen.sim.scenarios import random_scenario

__all__ = ["record_trajectory", "run_harness", "module_stats", "python_peers",
           "step_multiply_adds", "run_limit", "timed_rounds", "bench", "machine"]

#: The harness's column of each module's time.
COLUMNS = {m: f"t_{m}_us" for m in MODULES}
ITERS = {"observer": "it_pd", "reference": "it_pr", "controller": "it_pn"}
BUDGET_US = 1e6 / 30


def record_trajectory(folder: Path, art, steps: int, seed: int = 1) -> dict:
    """Fly the generated controller on the linear model; record x, r and every θ."""
    sc = random_scenario(art, steps, seed)
    ctrl = GeneratedController(folder, sc.z0)
    traj, _ = closed_loop.run(art, sc, ctrl)
    ctrl.close()
    return {"z0": sc.z0, **{k: np.array(traj[k]) for k in ("x", "r", "d_hat", "d_f", "r_f")}}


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
    """One solve with a qpsolvers backend: (x or None, wall seconds of the call)."""
    q, l, u = qp.vectors(theta)
    lower = l > -problems.INF / 2
    G = sp.vstack([qp.A, -qp.A[lower]], format="csc")
    P = qp.P
    if dense:
        P, G = P.toarray(), G.toarray()
    problem = qpsolvers.Problem(P, q, G, np.r_[u, -l[lower]])
    t0 = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=solver)
    return (sol.x if sol.found else None), time.perf_counter() - t0


def _accuracy(qp: problems.ParametricQP, x, theta, z_ref) -> tuple[float, float]:
    """(violation, relative objective gap to the reference) of a solution x."""
    f_ref = qp.objective(z_ref, theta)
    return qp.violation(x, theta), abs(qp.objective(x, theta) - f_ref) / max(1.0, abs(f_ref))


def python_peers(qps: dict, thetas: dict, ref: dict) -> list[dict]:
    """Every installed solver called from Python on the same QPs: the wall time of the calls
    (P_d + P_r + P_N per step; a Python call's own timer measures something else than a C
    solve, so none is reported), and the accuracy against the reference."""
    rows = []
    osqp_solvers = {k: OsqpSolver(v, eps_abs=1e-5, eps_rel=1e-5, polishing=False)
                    for k, v in qps.items()}
    names = ["osqp-python"] + [s for s in qpsolvers.available_solvers if s != "osqp"]
    for name in names:
        wall = np.zeros(len(thetas["p_n"]))
        fails, viol, gap = 0, 0.0, 0.0
        for qname, qp in qps.items():
            for k, theta in enumerate(thetas[qname]):
                t0 = time.perf_counter()
                if name == "osqp-python":
                    x = osqp_solvers[qname].solve(theta).z
                    w = time.perf_counter() - t0
                else:
                    x, w = _solve_peer(name, qp, theta, dense=name == "quadprog")
                wall[k] += w
                if x is None:
                    fails += 1
                    continue
                v, g = _accuracy(qp, x, theta, ref[qname][k])
                viol, gap = max(viol, v), max(gap, g)
        rows.append({"solver": name, "wall_p50_us": float(np.median(wall)) * 1e6,
                     "wall_p99_us": float(np.percentile(wall, 99)) * 1e6,
                     "max_violation": viol, "objective_gap": gap, "failures": fails})
    return rows


#: What each C peer solves per step.
PEER_SCOPE = {"daqp": "P_d + P_r + P_N", "osqp-codegen": "P_d + P_r + P_N",
              "cvxpygen": "P_N"}


def step_multiply_adds(folder: Path, modules: dict) -> int | None:
    """The multiply-adds of a DAQP step at the bench's median iteration counts (None for
    another backend): per QP block of n variables, m rows and n_θ parameters, its LDP's
    bounds (m n_θ), v(θ) (n n_θ), R⁻¹ (n(n+1)/2) and one scan of M w per iteration (m n);
    the estimate (4b), the control law (12) and the observer update (4a)."""
    info = codegen_info(folder)
    if "ldp_blocks" not in info:
        return None
    art = load_artifact(folder)
    iters = {"p_d": modules["observer"]["iters_p50"], "p_r": modules["reference"]["iters_p50"],
             "p_n": modules["controller"]["iters_p50"]}
    per_qp = {q: sum(b["qp"] == q for b in info["ldp_blocks"]) for q in iters}
    work = art.nd * art.n + art.m * art.n + art.nd * (art.nd + art.n + art.m)
    for b in info["ldp_blocks"]:
        n, m, nt = b["n"], b["m"], b["nt"]
        scans = max(1.0, iters[b["qp"]] / per_qp[b["qp"]])
        work += m * nt + n * nt + n * (n + 1) // 2 + round(scans * m * n)
    return int(work)


def run_limit(folder: Path, macs: int, repeats: int = 2) -> float:
    """The p50 time [µs] of the harness's plain loop of ``macs`` multiply-adds."""
    cmd = [str(folder / "bench"), "-l", str(macs), "-c", "0", "-r", str(repeats)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.split()
    return float(np.median([float(v) for v in out[1:]]))


def timed_rounds(folder: Path, traj_file: Path, programs: dict, data: Path | None,
                 macs: int | None, rounds: int = 3, against: Path | None = None) -> dict:
    """The harness, the harness of ``against`` (another generated folder of the same design),
    the limit loop and every C peer in turn, ``rounds`` times: per round the step's p50/p99
    (and the other folder's), the limit's p50 and each peer's p50/p99/max, and its last run."""
    out = {"step": [], "against": [], "limit": [], "peers": {name: [] for name in programs},
           "last": {}}
    for _ in range(rounds):
        step = module_stats(run_harness(folder, traj_file, repeats=2))["step"]
        out["step"].append((step["p50_us"], step["p99_us"]))
        if against:
            other = module_stats(run_harness(against, traj_file, repeats=2))["step"]
            out["against"].append((other["p50_us"], other["p99_us"]))
        if macs:
            out["limit"].append(run_limit(folder, macs))
        for name, program in programs.items():
            res = peers.run_peer(program, data)
            out["peers"][name].append(tuple(float(np.percentile(res["us"], q))
                                            for q in (50, 99, 100)))
            out["last"][name] = res
    return out


def c_peer_rows(qps: dict, thetas: dict, ref: dict, timed: dict, skipped: dict) -> list[dict]:
    """bench.json's rows of the C peers: median p50/p99/max over the rounds, accuracy on P_N."""
    rows = []
    for name, runs in timed["peers"].items():
        last = timed["last"][name]
        viol, gap = 0.0, 0.0
        for k, z in enumerate(last["z_pn"]):
            if last["solved"][k]:
                v, g = _accuracy(qps["p_n"], z, thetas["p_n"][k], ref["p_n"][k])
                viol, gap = max(viol, v), max(gap, g)
        p50, p99, mx = (float(np.median([r[i] for r in runs])) for i in range(3))
        rows.append({"solver": name, "qps": PEER_SCOPE[name], "p50_us": p50, "p99_us": p99,
                     "max_us": mx, "failures": int((~last["solved"]).sum()),
                     "max_violation": viol, "objective_gap": gap})
    rows += [{"solver": name, "qps": PEER_SCOPE[name], "skipped": why}
             for name, why in skipped.items()]
    return rows


def limit_ratio(timed: dict, macs: int | None) -> dict | None:
    """``step_over_limit``: the step's p50 over the limit loop's, per round, and the median."""
    if not macs:
        return None
    ratios = [step[0] / limit for step, limit in zip(timed["step"], timed["limit"])]
    return {"multiply_adds": macs, "limit_us": float(np.median(timed["limit"])),
            "rounds": ratios, "median": float(np.median(ratios))}


def against_ratio(timed: dict, against: Path) -> dict:
    """Our step beside the other folder's on the same trajectory, per round and the medians
    (``p50_ratio``, ``p99_ratio``: ours over theirs, per round, then the median)."""
    ours, theirs = timed["step"], timed["against"]
    return {"folder": str(against),
            "rounds": [{"p50_us": b[0], "p99_us": b[1]} for b in theirs],
            "p50_us": float(np.median([b[0] for b in theirs])),
            "p99_us": float(np.median([b[1] for b in theirs])),
            "p50_ratio": float(np.median([a[0] / b[0] for a, b in zip(ours, theirs)])),
            "p99_ratio": float(np.median([a[1] / b[1] for a, b in zip(ours, theirs)]))}


def _check_against(folder: Path, against: Path) -> None:
    """``against`` must be a built host folder of the same design."""
    mine = json.loads((folder / "design.json").read_text())["hash"]
    design = against / "design.json"
    if not (against / "bench").is_file() or not design.is_file():
        raise UsageError(describe(str(against), "not a built generated controller folder",
                                  "no bench or design.json", "the --out folder of apc codegen"))
    theirs = json.loads(design.read_text())["hash"]
    if theirs != mine:
        raise UsageError(describe(str(against), "another design than the benched folder",
                                  theirs[:12], f"design {mine[:12]}"))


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
          out_dir: str | Path | None = None, repeats: int = 3, seed: int = 1,
          against: str | Path | None = None) -> dict:
    """Record, replay, time and (optionally) compare, with the C peers and with the harness of
    another generated folder of the same design (``against``) on the same trajectory; writes
    JSON and PNGs to ``out_dir``."""
    folder = Path(folder)
    if not (folder / "Makefile").is_file() or not (folder / "apc_controller.h").is_file():
        raise UsageError(describe(str(folder), "not a generated controller folder",
                                  want="the --out folder of apc codegen, e.g. generated/drone"))
    against = Path(against) if against else None
    if against:
        _check_against(folder, against)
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
        thetas = _thetas(traj)
        ref = _reference(qps, thetas)
        data = peers.write_qp_data(out / "qp_data.txt", qps, thetas)
        programs, skipped = peers.build_peers(art, qps, out / "peers")
        macs = step_multiply_adds(folder, modules)
        timed = timed_rounds(folder, traj_file, programs, data, macs, against=against)
        result["c_peers"] = c_peer_rows(qps, thetas, ref, timed, skipped)
        ratio = limit_ratio(timed, macs)
        if ratio:
            result["step_over_limit"] = ratio
        result["peers"] = python_peers(qps, thetas, ref)
    elif against:
        timed = timed_rounds(folder, traj_file, {}, None, None, against=against)
    if with_peers or against:
        result["step_rounds"] = [{"p50_us": a, "p99_us": b} for a, b in timed["step"]]
    if against:
        result["against"] = against_ratio(timed, against)
    result["figures"] = [str(p) for p in write_histograms(rows, result, out, COLUMNS, BUDGET_US)]
    (out / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def _backend(folder: Path) -> str:
    return codegen_info(folder)["backend"]
