"""docs/controllers.md is what the generator makes of docs/controllers.json, the JSON's figures
agree with each other and with the claims the page makes, and the measuring path runs (on a
short plan, in seconds). No time is asserted."""

from __future__ import annotations

import json
import shlex

import pytest

from apc_codegen.cli import build_parser
from apc_codegen.scale import results as R
from apc_codegen.scale.campaign import VIOLATION_TOL
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def committed():
    return json.loads((ROOT / "docs" / "controllers.json").read_text())


def test_the_controllers_page_is_generated_from_its_json(committed):
    assert (ROOT / "docs" / "controllers.md").read_text() == R.render_page(committed)


def _check_commands(results: dict) -> None:
    """Each entry's command, parsed by `apc`'s own parser, asks for what the entry measured."""
    parser = build_parser()
    for s in results["sims"]:
        a = parser.parse_args(shlex.split(s["command"])[1:])
        assert (a.command, a.design, a.scenario, a.controller, a.json) == \
            ("sim", R.DESIGN_FILES[s["design"]], s["scenario"], s["controller"], True)
    for c in results["campaigns"]:
        a = parser.parse_args(shlex.split(c["command"])[1:])
        assert (a.command, a.design, a.controller, a.runs, a.steps, a.seed, a.workers,
                a.python, a.json) == \
            ("campaign", R.DESIGN_FILES[c["design"]], c["controller"], c["runs"], c["steps"],
             c["seed"], c["workers"], c["python"], True)


def _check_figures(results: dict) -> None:
    """The figures are counts of what they say, and APC keeps its certificate."""
    certified = {n: d["certified"] for n, d in results["designs"].items()}
    for s in results["sims"]:
        assert 0 <= s["infeasible_steps"] <= s["steps"]
        assert len(s["hold_end_offsets"]) == len(s["hold_end_times_s"]) >= 1
        if s["controller"] == "apc" and certified[s["design"]]:
            assert s["infeasible_steps"] == 0, s["command"]
            assert s["max_constraint_violation"] <= VIOLATION_TOL, s["command"]
    offsets = {s["controller"]: s["hold_end_offsets"] for s in results["sims"]
               if s["table"] == "offsets"}
    if {"apc", "zero-estimate"} <= set(offsets):     # APC removes the offset d̂ ≡ 0 keeps
        assert all(a < z for a, z in zip(offsets["apc"], offsets["zero-estimate"]))
    reachable = {}
    for c in results["campaigns"]:
        steps = c["runs"] * c["steps"]
        assert c["runs_with_infeasible"] <= min(c["runs"], c["infeasible_steps"]) <= steps
        assert c["runs_with_violation"] <= min(c["runs"], c["violations"]) <= steps
        assert c["runs_with_fallback"] <= min(c["runs"], c["fallback_steps"]) <= steps
        assert 0 <= c["runs_reachable"] <= c["runs"]
        assert (c["worst_margin"] < -VIOLATION_TOL) == (c["violations"] > 0)
        assert c["backend"] == ("python" if c["python"] or c["controller"] != "apc" else "daqp")
        if c["controller"] == "apc" and certified[c["design"]]:
            assert (c["violations"], c["infeasible_steps"]) == (0, 0), c["command"]
        # The same draws for every controller of a table: the same reachable final references.
        key = (c["table"], c["design"], c["runs"], c["steps"], c["seed"])
        assert reachable.setdefault(key, c["runs_reachable"]) == c["runs_reachable"]


def test_the_controllers_json_is_consistent(committed):
    _check_commands(committed)
    _check_figures(committed)
    assert set(committed["designs"]) == {"paper_example", "drone"}
    assert all(committed["designs"][n]["file"] == f for n, f in R.DESIGN_FILES.items())


def test_the_controllers_json_measured_the_plan(committed):
    """Every entry of the plan is in the JSON, in its order (no table of an older plan)."""
    sims = [(s["table"], s["design"], s["scenario"], s["controller"]) for s in committed["sims"]]
    assert sims == [(s.table, s.design, s.scenario, s.controller) for s in R.PLAN.sims]
    camps = [(c["table"], c["design"], c["controller"], c["runs"], c["steps"], c["seed"],
              c["workers"], c["python"]) for c in committed["campaigns"]]
    assert camps == [(c.table, c.design, c.controller, c.runs, c.steps, c.seed, c.workers,
                      c.python) for c in R.PLAN.campaigns]


def test_measuring_a_short_plan_gives_a_consistent_json_and_its_page(paper_design, tmp_path):
    """The measuring path end to end on the paper example: one scenario and the three
    controllers in a 3-run × 20-step campaign on one worker (APC by the Python reference;
    the generated C in a campaign is tests/test_campaign.py's)."""
    plan = R.Plan(
        sims=tuple(R.SimSpec("feasibility", "paper_example", "edge-of-reach", c)
                   for c in R.BASELINES),
        campaigns=R._side_by_side("paper_example", "paper_example", 3, 20, 7, 1))
    results = R.measure(plan, tmp_path / "work", {"paper_example": paper_design.artifact()},
                        show_progress=False)
    results = json.loads(json.dumps(results))                  # what the file holds
    assert set(results["designs"]) == {"paper_example"}
    _check_commands(results)
    _check_figures(results)
    assert [(c["controller"], c["runs"] * c["steps"], c["workers"])
            for c in results["campaigns"]] == [(c, 60, 1) for c in R.BASELINES]
    # The conventional MPC loses feasibility on edge-of-reach (r beyond the edge of Y_s(d)).
    by = {s["controller"]: s for s in results["sims"]}
    assert by["conventional"]["infeasible_steps"] > 0 == by["apc"]["infeasible_steps"]
    page = R.render_page(results)
    row = next(line for line in page.splitlines() if line.startswith("| `edge-of-reach` |"))
    assert row == (f"| `edge-of-reach` | paper example | {by['apc']['steps']} | 0 | "
                   f"{by['conventional']['infeasible_steps']} | "
                   f"{by['tracking-offset-free']['infeasible_steps']} |")
    for c in results["campaigns"]:
        assert f"    {c['command']}" in page
        row = next(line for line in page.splitlines()
                   if line.startswith(f"| {R.LABELS[c['controller']]} |"))
        assert row.split(" | ")[1:5] == [R._count(c[k]) for k in (
            "infeasible_steps", "runs_with_infeasible", "violations", "runs_with_violation")]
    assert "`zero-estimate` |" not in page                     # no offsets measured, no rows
    # Measured again on top of these results, every entry is kept (nothing runs again) ...
    saved = []
    again = R.measure(plan, tmp_path / "none", {"paper_example": paper_design.artifact()},
                      show_progress=False, previous=results, save=saved.append)
    assert (again["sims"], again["campaigns"]) == (results["sims"], results["campaigns"])
    assert len(saved) == len(plan.sims) + len(plan.campaigns)
    assert not (tmp_path / "none").exists()
    # ... but none of a design whose hash has changed since.
    stale = {**results, "designs": {"paper_example": {**results["designs"]["paper_example"],
                                                      "hash": "0" * 64}}}
    assert R._reusable(stale, {"paper_example": paper_design.artifact().hash}) == {}
