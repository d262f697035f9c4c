"""Safety campaigns and design sweeps on Dask LocalClusters (127.0.0.1, started per test)."""

import argparse
import json

import numpy as np
import pytest

from apc_codegen.errors import UsageError
from apc_codegen.scale import campaign as C
from apc_codegen.scale import sweep as S
from tests.conftest import DESIGNS

RUNS, STEPS = 200, 60


@pytest.fixture(scope="module")
def paper_art(paper_design):
    return paper_design.artifact()


@pytest.fixture(scope="module")
def cli():
    parser = argparse.ArgumentParser(prog="apc")
    sub = parser.add_subparsers(dest="command", required=True)
    C.add_parsers(sub)
    S.add_parsers(sub)
    return parser


def _npz(path):
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def test_draws_satisfy_assumption_3_and_cover_every_kind(paper_art):
    art, checker = paper_art, C.CampaignQPs(paper_art)
    draws = [C.draw_run(art, STEPS, 3, i, checker) for i in range(60)]
    assert {sc.description for sc in draws} == set(C.KINDS)
    for sc in draws:
        assert np.all(sc.d @ art.D1.A.T <= art.D1.b + 1e-12)
        assert np.all(np.diff(sc.d, axis=0) @ art.D2.A.T <= art.D2.b + 1e-12)
        d_hat0 = sc.z0 + art.L @ sc.x0
        assert checker.feasible(sc.x0, d_hat0, sc.r[0])
    adversarial = next(sc for sc in draws if sc.description == "adversarial")
    assert np.max(np.abs(np.diff(adversarial.d, axis=0))) >= art.D2.b.max() - 1e-12
    assert any(np.any(sc.x0 != 0) for sc in draws)
    again = C.draw_run(art, STEPS, 3, 7, checker)
    np.testing.assert_array_equal(again.d, draws[7].d)
    np.testing.assert_array_equal(again.z0, draws[7].z0)


def test_paper_campaign_is_safe_and_independent_of_the_worker_count(paper_art, tmp_path):
    results = {}
    for workers in (1, 2):
        summary = C.campaign(paper_art, RUNS, STEPS, seed=5, n_workers=workers,
                             out_dir=tmp_path, show_progress=False)
        assert summary["workers"] == workers
        assert summary["runs"] == RUNS and summary["steps"] == STEPS
        assert summary["violations"] == 0 and summary["runs_with_violation"] == 0
        assert summary["infeasible_steps"] == 0 and summary["worst_margin"] > 0
        results[workers] = _npz(tmp_path / "runs.npz")
    for key, value in results[1].items():
        np.testing.assert_array_equal(value, results[2][key], err_msg=key)
    rec = results[1]
    assert 0 < rec["r_reachable"].sum() < RUNS                 # inside and outside the DEOA set
    assert set(np.unique(rec["kind"])) == {0, 1, 2}
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["violations"] == 0 and (tmp_path / "campaign.png").stat().st_size > 0


def test_drone_campaign_is_safe(drone_design, tmp_path):
    summary = C.campaign(drone_design.artifact(), RUNS, STEPS, seed=2, n_workers=2,
                         out_dir=tmp_path, show_progress=False)
    assert summary["violations"] == 0 and summary["infeasible_steps"] == 0
    assert summary["worst_margin"] > 0
    assert len(_npz(tmp_path / "runs.npz")["margin"]) == RUNS


def test_conventional_campaign_on_paper_example_loses_feasibility(cli, tmp_path, capsys):
    args = cli.parse_args(["campaign", str(DESIGNS / "paper_example.toml"), "--runs", "100",
                           "--steps", str(STEPS), "--seed", "5", "--controller", "conventional",
                           "--workers", "2", "--out", str(tmp_path), "--json"])
    code = args.func(args)
    summary = json.loads(capsys.readouterr().out)
    assert summary["controller"] == "conventional" and summary["backend"] == "python"
    assert summary["infeasible_steps"] > 0 and summary["runs_with_infeasible"] > 0
    assert code == (1 if summary["violations"] else 0)


def test_sweep_flags_the_point_whose_tightened_set_is_empty(cli, tmp_path, capsys):
    args = cli.parse_args(["sweep", str(DESIGNS / "paper_example.toml"),
                           "--param", "D2_scale=1:30:2", "--param", "lambda=0.95:0.99:2",
                           "--workers", "2", "--out", str(tmp_path), "--json"])
    assert args.func(args) == 0
    body = json.loads(capsys.readouterr().out)
    rows = body["rows"]
    assert len(rows) == 4 and body["points"] == 4
    assert [(r["D2_scale"], r["lambda"]) for r in rows] == [(1, 0.95), (1, 0.99),
                                                           (30, 0.95), (30, 0.99)]
    for r in rows[:2]:
        assert r["certified"] and r["operability_kind"] == "area" and r["operability"] > 0
        assert r["assumption7_margin"] > 0 and r["S_K_facets"] > 0
    for r in rows[2:]:
        assert not r["certified"] and "X̄ = X ⊖ S_K is empty" in r["message"]
    assert rows[1]["operability"] > rows[0]["operability"]       # larger λ, larger X_s, U_s
    assert body["best"][0] == 1
    assert "| rank |" in (tmp_path / "sweep.md").read_text()
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_sweep_grid_of_matrix_expressions():
    _, points = S.grid(DESIGNS / "paper_example.toml", {"L": ("0.3*I", "0.9*I", 3), "N": (2, 4, 3)})
    assert [p["L"][0] for p in points[::3]] == ["0.3*I", "0.6*I", "0.9*I"]
    np.testing.assert_allclose(points[3]["L"][1], 0.6 * np.eye(2))
    assert [p["N"][0] for p in points[:3]] == [2, 3, 4]
    with pytest.raises(UsageError, match="L"):
        S.grid(DESIGNS / "paper_example.toml", {"L": ("0.3*J", "0.9*I", 3)})
    with pytest.raises(UsageError, match="NAME=LO:HI:COUNT"):
        S.parse_param("mu=1:2:3")
