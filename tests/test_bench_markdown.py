"""docs/benchmarks.md is rendered from the JSON of the measurements: a real (short) result in,
its numbers out. No time is asserted."""

import json

import pytest

from apc_codegen.bench.markdown import fmt_count, fmt_us, load_result, machine_line, main, render
from apc_codegen.cli import main as apc


@pytest.fixture(scope="module")
def result_dir(drone_daqp, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-md") / "drone-daqp"
    code = apc(["bench", str(drone_daqp), "--steps", "200", "--repeats", "2", "--json",
                "--out", str(out)])
    assert code == 0
    return out


def test_the_page_carries_the_numbers_of_bench_json(result_dir, tmp_path):
    data = json.loads((result_dir / "bench.json").read_text())
    page = tmp_path / "docs" / "benchmarks.md"
    command = f".venv/bin/apc bench DRONE --steps 200 --out {result_dir}"
    assert main([str(result_dir), "--out", str(page), "--command", command,
                 "--figure", str(result_dir)]) == 0
    md = page.read_text()
    assert md.startswith("# Benchmarks")
    assert machine_line(data["machine"]) in md and data["machine"]["date"] in md
    assert f"```\n{command}\n```" in md
    assert f"`{result_dir / 'bench.json'}`" in md
    step, ctrl = data["modules"]["step"], data["modules"]["controller"]
    row = next(line for line in md.splitlines() if line.startswith("| whole step |"))
    assert row.split(" | ")[1:4] == [fmt_us(step["p50_us"]), fmt_us(step["p99_us"]),
                                     fmt_us(step["max_us"])]
    row = next(line for line in md.splitlines() if line.startswith("| controller "))
    iters = " / ".join(fmt_count(ctrl[f"iters_{q}"]) for q in ("p50", "p99", "max"))
    assert f"| {iters} | {fmt_count(ctrl['unsolved'])} |" in row
    assert f"{data['steps']:,} steps" in md
    # The histogram is copied beside the page and referenced relative to it.
    assert (page.parent / "bench-drone-daqp.png").stat().st_size > 10000
    assert "](bench-drone-daqp.png)" in md
    # No peers were run: no peers table, no ratio.
    assert "| solver |" not in md and "step_over_limit" not in md


def test_formats_and_optional_sections(result_dir):
    assert fmt_us(3.7049) == "3.7" and fmt_us(1234.4) == "1,234" and fmt_us(None) == "—"
    assert fmt_count(4.0) == "4" and fmt_count(9.16) == "9.2" and fmt_count(1.00000001) == "1"
    res = load_result(result_dir)
    assert res["kind"] == "host"
    # The peers table and the ratio appear when the JSON has them (the figures of the result).
    data = json.loads(json.dumps(res["data"]))
    data["peers"] = [{"solver": "quadprog", "wall_p50_us": 94.0, "wall_p99_us": 210.0,
                      "max_violation": 8.7e-7, "objective_gap": 8e-9, "failures": 0}]
    data["c_peers"] = [{"solver": "daqp", "qps": "P_d + P_r + P_N", "p50_us": 2.26,
                        "p99_us": 9.0, "max_us": 40.0, "failures": 0, "max_violation": 1e-12,
                        "objective_gap": 0.0},
                       {"solver": "cvxpygen", "qps": "P_N", "skipped": "no compiler"}]
    data["step_rounds"] = [{"p50_us": 1.1, "p99_us": 3.0}, {"p50_us": 1.3, "p99_us": 3.4},
                           {"p50_us": 1.2, "p99_us": 3.1}]
    data["step_over_limit"] = {"multiply_adds": 6200, "limit_us": 0.5,
                               "rounds": [2.52, 2.74, 2.6], "median": 2.6}
    data["against"] = {"folder": "build/old", "rounds": [{"p50_us": 4.0, "p99_us": 9.0}] * 3,
                       "p50_us": 4.0, "p99_us": 9.0, "p50_ratio": 0.3, "p99_ratio": 0.344}
    md = render([{**res, "data": data}], date="today")
    assert "| `build/old` | 4.0 | 9.0 |" in md and "| 0.30 | 0.34 |" in md
    row = next(line for line in md.splitlines() if line.startswith("| quadprog |"))
    assert row.split(" | ")[1:3] == ["94.0", "210.0"]
    row = next(line for line in md.splitlines() if line.startswith("| daqp |"))
    assert row.split(" | ")[1:5] == ["P_d + P_r + P_N", "2.3", "9.0", "40.0"]
    row = next(line for line in md.splitlines() if line.startswith("| apc step"))
    assert row.split(" | ")[2:4] == ["1.2", "3.1"]          # the medians of the rounds
    assert "| cvxpygen | P_N | skipped: no compiler |" in md
    assert "6,200 multiply-adds" in md and "**2.60×**, the median of 2.52, 2.74, 2.60" in md
    assert "Written today." in md
