"""The controllers side by side, measured: docs/controllers.json, then docs/controllers.md.

::

    python -m apc_codegen.scale.results measure --out docs/controllers.json
    python -m apc_codegen.scale.results page docs/controllers.json > docs/controllers.md

``measure`` runs :data:`PLAN` in this process: closed loops of the named scenarios
(:func:`apc_codegen.sim.simulate`, what ``apc sim --json`` prints) and safety campaigns
(:func:`apc_codegen.scale.campaign.campaign`, what ``apc campaign --json`` prints), each on a
design certified afresh from its file. The JSON keeps the date, the machine, the equivalent
command of every entry and its figures; ``page`` renders it and nothing else (every figure
of the page is one of the JSON's).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import ExitStack
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from apc_codegen.bench.host import machine
from apc_codegen.bench.markdown import machine_line
from apc_codegen.design.artifact import Artifact
from apc_codegen.pipeline import artifact_of
from apc_codegen.scale.campaign import campaign
from apc_codegen.scale.cluster import dask_client
from apc_codegen.sim import scenario, simulate
from apc_codegen.tables import markdown_table

__all__ = ["DESIGN_FILES", "BASELINES", "SimSpec", "CampaignSpec", "Plan", "PLAN", "measure",
           "render_page", "main"]

#: The designs measured, by name, and the files they are certified from.
DESIGN_FILES = {"paper_example": "designs/paper_example.toml", "drone": "designs/drone.toml"}
#: APC and the two baselines of README's "Closed loop on the linear model", in table order.
BASELINES = ("apc", "conventional", "tracking-offset-free")
#: Column headings of the controllers.
LABELS = {"apc": "APC", "conventional": "conventional (strict target)",
          "tracking-offset-free": "tracking-offset-free", "zero-estimate": "zero-estimate"}
#: The summary figures of a campaign the JSON keeps.
CAMPAIGN_FIGURES = ("runs", "steps", "seed", "backend", "violations", "runs_with_violation",
                    "infeasible_steps", "runs_with_infeasible", "fallback_steps",
                    "runs_with_fallback", "worst_margin", "runs_reachable", "median_error_r",
                    "median_error_rf0", "seconds", "runs_per_second",
                    "cpu_seconds", "runs_per_cpu_second")


@dataclass(frozen=True)
class SimSpec:
    """One closed loop: ``apc sim DESIGN --scenario S --controller C --json``."""

    table: str              # "feasibility" or "offsets": the page's table it belongs to
    design: str
    scenario: str
    controller: str

    def command(self) -> str:
        return (f"apc sim {DESIGN_FILES[self.design]} --scenario {self.scenario} "
                f"--controller {self.controller} --json")


@dataclass(frozen=True)
class CampaignSpec:
    """One campaign: ``apc campaign DESIGN --controller C --runs R --steps S --seed N``."""

    table: str              # the page's table it belongs to
    design: str
    controller: str
    runs: int
    steps: int
    seed: int
    workers: int | None = None          # None: one per core (the command's default)
    python: bool = False                # APC by the Python reference, not the generated C

    def command(self) -> str:
        return " ".join([f"apc campaign {DESIGN_FILES[self.design]} --controller "
                         f"{self.controller}", *(["--python"] if self.python else []),
                         f"--runs {self.runs} --steps {self.steps} --seed {self.seed}",
                         *([f"--workers {self.workers}"] if self.workers else []), "--json"])


@dataclass(frozen=True)
class Plan:
    sims: tuple[SimSpec, ...]
    campaigns: tuple[CampaignSpec, ...]

    def designs(self) -> list[str]:
        used = {s.design for s in self.sims} | {c.design for c in self.campaigns}
        return [d for d in DESIGN_FILES if d in used]


def _side_by_side(table: str, design: str, runs: int, steps: int, seed: int, workers: int):
    """The campaigns of :data:`BASELINES` on the same draws (APC by the Python reference)."""
    return tuple(CampaignSpec(table, design, c, runs, steps, seed, workers, c == "apc")
                 for c in BASELINES)


PLAN = Plan(
    sims=tuple(SimSpec("feasibility", d, s, c)
               for d, s in (("paper_example", "estimate-ramp"), ("paper_example", "estimate-steps"),
                            ("paper_example", "edge-of-reach"), ("drone", "edge-of-reach"))
               for c in BASELINES)
    + tuple(SimSpec("offsets", "drone", "drone-steps", c) for c in ("apc", "zero-estimate")),
    campaigns=_side_by_side("paper_example", "paper_example", 200, 300, 7, 2)
    + _side_by_side("drone", "drone", 100, 300, 7, 2)
    + (CampaignSpec("drone-c", "drone", "apc", 2000, 600, 1),),
)
"""What docs/controllers.json holds: README's former tables, measured again."""


# -- measuring ----------------------------------------------------------------------------------

def _hold_ends(r: np.ndarray) -> list[int]:
    """The last step of each constant piece of the reference."""
    changes = np.any(r[1:] != r[:-1], axis=1)
    return [int(k) for k in np.flatnonzero(changes)] + [len(r) - 1]


def _sim(spec: SimSpec, art: Artifact) -> dict:
    """The figures of ``apc sim --json`` and ``|y - r|`` at the end of each hold."""
    result = simulate(art, scenario(spec.scenario, art), spec.controller)
    x, r = np.asarray(result.trajectory["x"]), np.asarray(result.trajectory["r"])
    ends = _hold_ends(r)
    m = result.metrics(art)
    return {**asdict(spec), "command": spec.command(), "certified": result.certified,
            "steps": len(result.infos), "infeasible_steps": m["infeasible_steps"],
            "fallback_steps": m["fallback_steps"],
            "max_constraint_violation": m["max_constraint_violation"],
            "hold_end_times_s": [None if art.ts is None else round((k + 1) * art.ts, 6)
                                 for k in ends],
            "hold_end_offsets": [float(np.linalg.norm(art.C @ x[k] - r[k])) for k in ends]}


def _campaign(spec: CampaignSpec, art: Artifact, work: Path, scheduler: str,
              show: bool) -> dict:
    in_c = spec.controller == "apc" and not spec.python
    out = work / f"{spec.design}-{spec.controller}-{'c' if in_c else 'python'}"
    s = campaign(art, spec.runs, spec.steps, spec.seed, spec.controller,
                 use_python_reference=spec.python, scheduler=scheduler, out_dir=out,
                 show_progress=show)
    return {**asdict(spec), "command": spec.command(), "certified": art.verified,
            **{k: s[k] for k in CAMPAIGN_FIGURES}}


def _say(show: bool, text: str) -> None:
    if show:
        print(text, file=sys.stderr, flush=True)


def _spec_key(kind: str, fields_of: dict) -> tuple:
    cls = SimSpec if kind == "sims" else CampaignSpec
    return kind, tuple(fields_of[f.name] for f in fields(cls))


def _reusable(previous: dict | None, hashes: dict) -> dict:
    """The entries of an earlier (partial) results dict measured on today's designs."""
    if not previous:
        return {}
    same = {n for n, d in previous.get("designs", {}).items() if hashes.get(n) == d["hash"]}
    return {_spec_key(kind, e): e for kind in ("sims", "campaigns")
            for e in previous.get(kind, []) if e["design"] in same}


def measure(plan: Plan = PLAN, work: str | Path = "build/controllers",
            designs: dict[str, Artifact] | None = None, show_progress: bool = True,
            previous: dict | None = None, save=None) -> dict:
    """Run ``plan``; the results as the dict of docs/controllers.json.

    Parameters
    ----------
    plan : Plan
        The closed loops and campaigns.
    work : str or Path
        Folder of the campaigns' own output (``runs.npz``, ``summary.json``, the C).
    designs : dict, optional
        Artifacts by design name; the others are certified from :data:`DESIGN_FILES`.
    show_progress : bool
        One line per entry and the campaigns' progress bars, on stderr.
    previous : dict, optional
        Earlier results: their entries of the plan on designs of the same hash are kept, not
        measured again (a measurement stopped half-way goes on where it stopped).
    save : callable, optional
        Called with the results so far after every entry.
    """
    started = time.perf_counter()
    arts = dict(designs or {})
    for name in plan.designs():
        if name not in arts:
            _say(show_progress, f"certifying {DESIGN_FILES[name]}")
            arts[name] = artifact_of(DESIGN_FILES[name])
    kept = _reusable(previous, {n: arts[n].hash for n in plan.designs()})
    results = {"sims": [], "campaigns": []}

    def record(kind: str, spec, run) -> None:
        entry = kept.get(_spec_key(kind, asdict(spec)))
        _say(show_progress, ("kept: " if entry else "") + spec.command())
        results[kind].append(entry or run(spec))
        results.update(_header(arts, plan, time.perf_counter() - started))
        if save is not None:
            save(results)

    for spec in plan.sims:
        record("sims", spec, lambda sp: _sim(sp, arts[sp.design]))
    with ExitStack() as clusters:
        scheduler = {}                          # one LocalCluster per worker count, reused

        def run(spec: CampaignSpec) -> dict:
            if spec.workers not in scheduler:
                client = clusters.enter_context(dask_client(None, spec.workers))
                scheduler[spec.workers] = client.scheduler.address
            return _campaign(spec, arts[spec.design], Path(work), scheduler[spec.workers],
                             show_progress)

        for spec in plan.campaigns:
            record("campaigns", spec, run)
    results.update(_header(arts, plan, time.perf_counter() - started))
    return {k: results[k] for k in (*_header(arts, plan, 0), "sims", "campaigns")}


def _header(arts: dict, plan: Plan, seconds: float) -> dict:
    """Date, machine, Python, the commands, the designs and the time taken."""
    m = machine()
    return {"date": m.pop("date"), "machine": m, "python": m["python"],
            "commands": ["python -m apc_codegen.scale.results measure --out "
                         "docs/controllers.json",
                         "python -m apc_codegen.scale.results page docs/controllers.json "
                         "> docs/controllers.md"],
            "designs": {n: {"file": DESIGN_FILES[n], "hash": arts[n].hash,
                            "certified": arts[n].verified} for n in plan.designs()},
            "seconds": round(seconds, 1)}


# -- the page -----------------------------------------------------------------------------------

def _fmt(v: float) -> str:
    """A distance: three significant digits from 1e-3 up, else in powers of ten."""
    return f"{v:#.3g}" if v >= 1e-3 else ("0" if v == 0 else f"{v:.1e}")


def _count(v: int) -> str:
    return f"{v:,}".replace(",", " ")


def _feasibility_rows(sims: list) -> list[str]:
    rows = {}
    for s in sims:
        if s["table"] == "feasibility":
            rows.setdefault((s["scenario"], s["design"]), {})[s["controller"]] = s
    header = ["scenario (exact d̂(0))", "design", "steps", *(LABELS[c] for c in BASELINES)]
    return markdown_table(header, [
        [f"`{name}`", design.replace("_", " "), next(iter(by.values()))["steps"],
         *(_count(by[c]["infeasible_steps"]) if c in by else "—" for c in BASELINES)]
        for (name, design), by in rows.items()])


def _offset_rows(sims: list) -> list[str]:
    chosen = [s for s in sims if s["table"] == "offsets"]
    if not chosen:
        return []
    times = chosen[0]["hold_end_times_s"]
    header = ["controller", *(f"\\|y − r\\| at {t:g} s [m]" for t in times)]
    return markdown_table(header, [[f"`{s['controller']}`", *map(_fmt, s["hold_end_offsets"])]
                                   for s in chosen])


def _campaign_rows(runs: list) -> list[str]:
    header = ["controller", "infeasible steps", "runs affected", "steps outside X or U",
              "runs with a violation", "median final \\|y − r_f⁰\\|",
              "runs with a reachable final r"]
    return markdown_table(header, [
        [LABELS[c["controller"]], _count(c["infeasible_steps"]), c["runs_with_infeasible"],
         _count(c["violations"]), c["runs_with_violation"], _fmt(c["median_error_rf0"]),
         f"{c['runs_reachable']} of {c['runs']}"] for c in runs])


def _campaign_section(title: str, runs: list) -> list[str]:
    if not runs:
        return []
    first = runs[0]
    python = ", APC by the Python reference (`--python`)" if first["python"] else ""
    return [f"### {title}", "",
            f"{first['runs']} runs × {first['steps']} steps, seed {first['seed']}{python}; "
            "the same draws for every controller:",
            "", *(f"    {c['command']}" for c in runs), "", *_campaign_rows(runs), ""]


def _c_section(runs: list, cores: int) -> list[str]:
    """APC's campaigns with the generated C (``workers`` None: one per core, as the CLI)."""
    header = ["runs × steps", "steps outside X or U", "infeasible steps", "fallback steps",
              "worst constraint margin", "workers", "wall time [s]", "runs/s",
              "runs per CPU second"]
    lines = []
    for c in runs:
        row = [f"{_count(c['runs'])} × {c['steps']}", _count(c["violations"]),
               _count(c["infeasible_steps"]), _count(c["fallback_steps"]),
               f"{c['worst_margin']:.2g}", c["workers"] or cores, f"{c['seconds']:.1f}",
               f"{c['runs_per_second']:.1f}", f"{c['runs_per_cpu_second']:.1f}"]
        lines += ["### APC on the drone, the generated C", "", f"    {c['command']}", "",
                  *markdown_table(header, [row]), "",
                  "The generated C (DAQP) runs on a Dask LocalCluster of the workers shown; "
                  "*fallback steps* are the steps that flew the shifted plan; the *worst "
                  "constraint margin* is the smallest distance to the boundary of X or U over "
                  "every step of every run (negative: outside). The wall time was measured at "
                  "the lowest priority (`nice -n 19`) on a machine shared with other work; "
                  "runs per CPU second count the workers' own time, which a busy machine does "
                  "not inflate.", ""]
    return lines


def render_page(results: dict) -> str:
    """docs/controllers.md from docs/controllers.json (no figure by hand)."""
    sims, camps = results["sims"], results["campaigns"]
    by_table = lambda t: [c for c in camps if c["table"] == t]  # noqa: E731
    designs = ", ".join(f"`{d['file']}` ({'certified' if d['certified'] else 'NOT certified'}"
                        f", hash {d['hash'][:12]})" for d in results["designs"].values())
    lines = [
        "# APC beside the offset-free baselines: measured",
        "",
        "Generated by `python -m apc_codegen.scale.results page docs/controllers.json` from "
        "that JSON (`make results` measures it again and writes both); do not edit by hand "
        "(a test compares this page with its JSON).",
        "",
        f"Date: {results['date']}. Machine: {machine_line(results['machine'])}. "
        f"Designs: {designs}. Every design is certified afresh from its file; every entry "
        "below names the `apc` command that gives the same figures.",
        "",
        "Controllers ([design.md](design.md#closed-loop-on-the-linear-model-algorithm-1-in-"
        "python)): `apc` is Algorithm 1; "
        "`conventional` is the paper's baseline (Fig. 2b), offset-free tube MPC whose steady "
        "target is computed from the estimate with y_s = r as an equality, with the same "
        "tube, sets and control law; `tracking-offset-free` is its stronger peer with y_s a "
        "decision at a cost |r − y_s|², so an unreachable r alone never makes it infeasible; "
        "`zero-estimate` is APC with d̂ ≡ 0. An infeasible baseline step flies the shifted "
        "plan of its last feasible step at that step's θ (u = 0 before any); what follows "
        "is counted as that controller's own.",
        "",
        "## Infeasible steps on the named scenarios",
        "",
        "Steps at which the controller's QP (P_N for APC, the baseline's MPC) has no "
        "solution, out of the scenario's steps (`apc sim DESIGN --scenario S --controller C "
        "--json`, its `infeasible_steps`). Each scenario starts at rest on target with an "
        "exact d̂(0): `estimate-ramp` moves d across D_1 at the D_2 rate with r on the "
        "edge of Y_s(d(0)), `estimate-steps` steps r to the edge of Y_s(d(k)) for the true "
        "d while the estimate lags, `edge-of-reach` holds d near D_1's edge with r at and "
        "2 % beyond the edge of Y_s(d).",
        "",
        *_feasibility_rows(sims),
        "",
        "## Offsets at the end of the holds (`drone-steps`)",
        "",
        "The wind test's references at its hold times under constant pulls inside D_1; "
        "|y − r| (Euclidean, over p_y and p_z) at the last step of each hold, where the "
        "loop has converged: APC removes the offset that `zero-estimate` keeps.",
        "",
        *_offset_rows(sims),
        "",
        "## Safety campaigns",
        "",
        "Each run draws a disturbance sequence inside Assumption 3, a reference inside and "
        "outside the DEOA set and an initial estimate off d(0) by up to the campaign's "
        "error ([campaigns.md](campaigns.md)). Columns: *infeasible "
        "steps*, the steps whose QP had no solution, summed over the runs; *runs affected*, "
        "the runs with at least one; *steps outside X or U*, the steps at which the state "
        "left the original X or the input left U (by more than 1e-9); *runs with a "
        "violation*, the runs with at least one; *median final |y − r_f⁰|*, over the runs, "
        "the distance of the last output to r_f⁰, the reachable reference of eq. (10) for "
        "the true final disturbance; *runs with a reachable final r*, those whose final r "
        "lies in the DEOA set (r_f⁰ = r), the same for every controller since the draws "
        "are. The baselines' violations follow their infeasible steps (the shifted plan of "
        "an unstable plant under saturated inputs diverges) and are theirs, not APC's.",
        "",
        *_campaign_section("The paper example", by_table("paper_example")),
        *_campaign_section("The drone", by_table("drone")),
        *_c_section(by_table("drone-c"), results["machine"]["cores"]),
    ]
    return "\n".join(lines)


# -- command line -------------------------------------------------------------------------------

def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apc_codegen.scale.results",
                                description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("measure", help="run the closed loops and campaigns, write the JSON")
    q.add_argument("--out", default="docs/controllers.json")
    q.add_argument("--work", default="build/controllers",
                   help="folder of the campaigns' own output (build/controllers)")
    q.add_argument("--resume", action="store_true",
                   help="keep the entries of WORK/results.partial.json (written after every "
                        "entry), else of OUT, that were measured on designs of today's hash")
    q = sub.add_parser("page", help="print the page of a results JSON")
    q.add_argument("results")
    a = p.parse_args(argv)
    if a.cmd == "page":
        sys.stdout.write(render_page(json.loads(Path(a.results).read_text())))
        return 0
    out = Path(a.out)
    partial = Path(a.work) / "results.partial.json"
    earlier = next((f for f in (partial, out) if f.exists()), None) if a.resume else None
    previous = json.loads(earlier.read_text()) if earlier else None
    out.parent.mkdir(parents=True, exist_ok=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    save = lambda r: partial.write_text(json.dumps(r, indent=1) + "\n")  # noqa: E731
    save(measure(work=a.work, previous=previous, save=save))
    partial.replace(out)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
