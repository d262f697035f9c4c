"""The benchmark runs end to end; it asserts structure, never a time."""

import json
import shutil

import numpy as np
import pytest
import qpsolvers

from apc_codegen.bench.host import MODULES, bench
from apc_codegen.emit import generate
from apc_codegen.emit.binding import build
from apc_codegen.errors import UsageError


@pytest.fixture(scope="module")
def folder(paper_design, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "paper_example"
    generate(paper_design.artifact(), out, backend="daqp")
    build(out)
    return out


def test_bench_reports_every_module_and_every_installed_peer(folder, tmp_path):
    result = bench(folder, steps=60, with_peers=True, out_dir=tmp_path, repeats=2)
    assert result["backend"] == "daqp" and result["steps"] == 60
    for module in MODULES:
        st = result["modules"][module]
        assert 0 < st["p50_us"] <= st["p99_us"] <= st["max_us"]
        assert st["unsolved"] == 0
    solvers = {row["solver"] for row in result["peers"]}
    assert solvers == {"osqp-python"} | (set(qpsolvers.available_solvers) - {"osqp"})
    for row in result["peers"]:
        assert row["wall_p50_us"] > 0 and row["max_violation"] >= 0 and row["objective_gap"] >= 0
        assert "internal_p50_us" not in row     # a Python call's own timer is not reported
    # Peers' accuracy is what it is (the report shows it); the exact solvers must be exact.
    for name in ("daqp", "quadprog"):
        row = next(r for r in result["peers"] if r["solver"] == name)
        assert row["failures"] == 0 and row["objective_gap"] < 1e-6, row
    # The C peers ran on the same trajectory: DAQP's C API exact on every step.
    c_peers = {row["solver"]: row for row in result["c_peers"]}
    assert set(c_peers) == {"daqp", "osqp-codegen", "cvxpygen"}
    daqp = c_peers["daqp"]
    assert daqp["failures"] == 0 and daqp["objective_gap"] < 1e-6 and daqp["max_violation"] < 1e-8
    assert 0 < daqp["p50_us"] <= daqp["p99_us"] <= daqp["max_us"]
    for row in c_peers.values():
        assert "skipped" in row or row["p50_us"] > 0
    ratio = result["step_over_limit"]
    assert ratio["multiply_adds"] > 100 and ratio["limit_us"] > 0
    assert len(ratio["rounds"]) == 3 and ratio["median"] == np.median(ratio["rounds"]) > 0
    assert len(result["step_rounds"]) == 3
    assert (tmp_path / "histogram.png").stat().st_size > 10000
    assert (tmp_path / "bench.json").exists()


def test_bench_times_another_folder_of_the_design_alternating(folder, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(folder, other)
    result = bench(folder, steps=40, out_dir=tmp_path / "out", repeats=2, against=other)
    a = result["against"]
    assert a["folder"] == str(other) and len(a["rounds"]) == len(result["step_rounds"]) == 3
    assert 0 < a["p50_us"] <= a["p99_us"]
    ours = [r["p50_us"] for r in result["step_rounds"]]
    assert a["p50_ratio"] == np.median([o / t["p50_us"] for o, t in zip(ours, a["rounds"])])
    design = json.loads((other / "design.json").read_text())
    (other / "design.json").write_text(json.dumps({**design, "hash": "0" * 64}))
    with pytest.raises(UsageError, match="another design"):
        bench(folder, steps=40, out_dir=tmp_path / "out", repeats=2, against=other)
