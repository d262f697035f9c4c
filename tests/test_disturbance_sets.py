"""Disturbance sets identified from flights (`apc identify --sets`), the design that reads
them (`[constraints] identified`), and D_s = D_1 for the paper's DOB (`[sets] D_s`)."""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from apc_codegen.design.build import build_design
from apc_codegen.design.config import load_design_file, parse_design
from apc_codegen.errors import DesignFileError
from firmware_bridge import disturbance_sets as ds
from firmware_bridge.records import StepLog

ROOT = Path(__file__).resolve().parents[1]
DRONE = ROOT / "designs" / "drone.toml"
TS = 1.0 / 30.0
A_Y, A_Z, P_NOISE, E_Y = 0.3, 0.2, 0.001, 0.005     # the made-up flight's bounds


def _made_up_flight(path: Path, spec, steps: int, seed: int) -> dict:
    """A flight whose residual is known: x(k+1) = A x(k) + B u(k) + B_d d(k) with the lateral
    and vertical accelerations uniform in ±A_Y and ±A_Z (entering as (t_s²/2 a, t_s a)), a
    position error uniform in ±P_NOISE per step, and a ground truth off the state by a lateral
    error uniform in ±E_Y."""
    rng = np.random.default_rng(seed)
    n, nd = spec.n, spec.nd
    x = np.zeros(n)
    log = StepLog(n, nd)
    d = np.zeros((steps, nd))
    a_y, a_z = rng.uniform(-A_Y, A_Y, steps), rng.uniform(-A_Z, A_Z, steps)
    d[:, 0] = TS * TS / 2 * a_y + rng.uniform(-P_NOISE, P_NOISE, steps)
    d[:, 1] = TS * TS / 2 * a_z + rng.uniform(-P_NOISE, P_NOISE, steps)
    d[:, 2], d[:, 3] = TS * a_y, TS * a_z
    e_y = rng.uniform(-E_Y, E_Y, steps)
    for k in range(steps):
        u = np.array([0.05 * math.sin(k / 20), 0.02 * math.cos(k / 30)])
        # NED, its origin on the ground the vehicle was armed on (step 0): east = p_y, down
        # = p_z - hover altitude.
        truth = np.array([0.0, x[0] - e_y[k], x[1] - 1.6 if k else 0.0])
        log.append(k=k, t=k * TS, wall=k * TS, phase=5, hold=0, stepped=1, apc=1, reset=0,
                   x=x, x_raw=x, u=u, att=np.zeros(3), ground_set=int(k == 0),
                   truth_p=truth, truth_v=np.array([0.0, x[2], x[3]]), truth_age=0.0)
        x = spec.A @ x + spec.B @ u + spec.Bd @ d[k]
    log.save(path, ["MISSION"], {"hover_altitude": 1.6})
    return {"d": d, "e_y": e_y}


@pytest.fixture(scope="module")
def drone_declared():
    data = tomllib.loads(DRONE.read_text())
    data["constraints"].pop("identified", None)
    return parse_design(data, str(DRONE))


def test_identified_sets_are_the_made_up_flights_bounds(tmp_path, drone_declared):
    spec = drone_declared
    truth = [_made_up_flight(tmp_path / f"f{i}.steps.npz", spec, 6000, seed=i) for i in (1, 2)]
    res = ds.residuals([tmp_path / "f1.steps.npz", tmp_path / "f2.steps.npz"], spec.A, spec.B,
                       spec.Bd, list(spec.signals.states))
    assert res.d.shape == (11998, 7)                 # consecutive pairs of both flights
    known = np.vstack([t["d"][:-1] for t in truth])
    np.testing.assert_allclose(res.d, known, atol=1e-12)
    ident = ds.identify_sets(res, spec.D1.A, coverage=0.999, beta=1e-6)
    rows = {tuple(np.round(r / np.abs(r).max(), 4)): b for r, b in zip(spec.D1.A, ident.d1)}
    # |d_vy| <= A_Y t_s and |d_vz| <= A_Z t_s: the 0.999 quantile of a uniform is 0.998 of its
    # bound; the position rows d_p - t_s/2 d_v are the position error alone: ±P_NOISE.
    assert rows[(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)] == pytest.approx(A_Y * TS, rel=0.01)
    assert rows[(0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)] == pytest.approx(A_Z * TS, rel=0.01)
    assert rows[(1.0, 0.0, -0.0167, 0.0, 0.0, 0.0, 0.0)] == pytest.approx(P_NOISE, rel=0.01)
    assert rows[(0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0)] == 0.0     # predicted states: none
    assert ident.support == 8 and 0.992 <= ident.stats["joint_coverage"] <= 0.999
    # D_2: the change of a uniform is triangular on ±2 bound; its 0.999 quantile.
    assert ident.d2_upper[2] == pytest.approx(2 * A_Y * TS * (1 - math.sqrt(0.002)), rel=0.02)
    # E: the lateral truth error, its quantile of |e| at 0.999 of the bound; no truth elsewhere.
    assert ident.e_half[0] == pytest.approx(E_Y, rel=0.01)
    assert ident.e_half[1] == pytest.approx(0.0, abs=1e-9)    # the altitude truth is exact
    assert list(ident.e_half[4:]) == [0.0, 0.0, 0.0]
    # Independent samples: the decorrelation time is one step, both bounds agree.
    assert res.lag == 1 and ident.bound == ident.bound_decorrelated
    assert ident.bound == pytest.approx(ds.scenario_bound(11998, ident.discarded, 8, 1e-6))


def test_the_scenario_bound_is_campi_and_garattis():
    # No discarding, one decision variable: (1 - eps)^N = beta.
    n, beta = 1000, 1e-6
    assert ds.scenario_bound(n, 0, 1, beta) == pytest.approx(1 - beta ** (1 / n), rel=1e-6)
    # With k discarded and d variables: C(k + d - 1, k) * binom.cdf(k + d - 1; n, eps) = beta.
    for k, d in ((10, 8), (40, 12)):
        eps = ds.scenario_bound(20000, k, d, beta)
        c = math.comb(k + d - 1, k)
        assert c * binom.cdf(k + d - 1, 20000, eps) == pytest.approx(beta, rel=1e-4)
        assert c * binom.cdf(k + d - 1, 20000, eps * 0.99) > beta
    assert ds.scenario_bound(5, 5, 8, beta) == 1.0


def test_a_design_reads_its_identified_sets(tmp_path, drone_declared):
    spec = drone_declared
    _made_up_flight(tmp_path / "f.steps.npz", spec, 3000, seed=3)
    res = ds.residuals([tmp_path / "f.steps.npz"], spec.A, spec.B, spec.Bd,
                       list(spec.signals.states))
    ident = ds.identify_sets(res, spec.D1.A)
    sets = ds.write_sets_file(tmp_path / "drone.sets.toml", ident, "drone", "made up")
    data = tomllib.loads(DRONE.read_text())
    data["constraints"]["identified"] = sets.name
    got = parse_design(data, str(tmp_path / "drone.toml"))
    np.testing.assert_allclose(got.D1.b, spec.D1.b + ident.d1, rtol=1e-12)
    # X tightened by E: the lateral position bound by the identified truth error.
    hi = got.X.support(np.eye(7))
    assert hi[0] == pytest.approx(2.5 - ident.e_half[0]) and hi[4] == pytest.approx(0.6)
    prov = got.extra["identification"]
    assert prov["file"] == "drone.sets.toml" and prov["flights"] == ["f.steps.npz"]
    assert prov["coverage"] == 0.999 and prov["violation_bound"] == pytest.approx(ident.bound)
    # The D_2 box covers the identified rates and at least the declared one.
    d2 = got.D2.support(np.eye(7))
    assert d2[2] == pytest.approx(max(ident.d2_upper[2], 5e-4)) and d2[4] == pytest.approx(1e-5)


def test_identified_sets_for_another_template_are_refused(tmp_path, drone_declared):
    spec = drone_declared
    _made_up_flight(tmp_path / "f.steps.npz", spec, 500, seed=4)
    res = ds.residuals([tmp_path / "f.steps.npz"], spec.A, spec.B, spec.Bd,
                       list(spec.signals.states))
    ident = ds.identify_sets(res, np.vstack([np.eye(7), -np.eye(7)]))
    ds.write_sets_file(tmp_path / "other.sets.toml", ident, "drone", "made up")
    data = tomllib.loads(DRONE.read_text())
    data["constraints"]["identified"] = "other.sets.toml"
    with pytest.raises(DesignFileError, match="its D_1 rows are not those of the design"):
        parse_design(data, str(tmp_path / "drone.toml"))
    data["constraints"]["identified"] = "missing.sets.toml"
    with pytest.raises(DesignFileError, match="missing.sets.toml"):
        parse_design(data, str(tmp_path / "drone.toml"))


def test_apc_identify_sets_writes_the_sets_file(tmp_path, drone_declared):
    _made_up_flight(tmp_path / "f.steps.npz", drone_declared, 2000, seed=5)
    out = subprocess.run([sys.executable, "-m", "apc_codegen.cli", "identify", "--sets",
                          str(tmp_path / "f.steps.npz"), "--design-file", str(DRONE),
                          "--coverage", "0.99", "--out", str(tmp_path / "id")],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "joint coverage" in out.stdout and "P(outside D_1) <=" in out.stdout
    body = tomllib.loads((tmp_path / "id" / "drone.sets.toml").read_text())
    assert body["identification"]["coverage"] == 0.99 and body["identification"]["steps"] == 1999
    bad = subprocess.run([sys.executable, "-m", "apc_codegen.cli", "identify", "--sets",
                          str(tmp_path / "nothing.steps.npz"), "--design-file", str(DRONE),
                          "--out", str(tmp_path / "id2")], capture_output=True, text=True,
                         cwd=ROOT)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
    assert "nothing.steps.npz: not a step log" in bad.stderr


def test_d_s_d1_is_d_1_and_the_tube_absorbs_d1_minus_d1(paper_spec):
    """The paper example's L B_d = 0.5 I: with [sets] D_s = "D1" its D_s is D_1 itself, W_L
    is B_d (D_1 ⊕ -D_1) and Assumption 7 has more margin than with eq. (6)'s D_s."""
    convex = build_design(replace(paper_spec, steady_disturbance="D1"))
    paper = build_design(paper_spec)
    assert convex.verified and paper.verified
    D1 = paper_spec.D1
    assert np.allclose(convex.sets.D_s.support(D1.A), D1.b, atol=1e-9)
    assert convex.assumption7.scale > paper.assumption7.scale
    names = {c.property for c in convex.checks}
    assert "W_L = B_d (D_1 ⊕ -D_1)" in names
    assert all(c.passed for c in convex.checks)


def test_d_s_d1_needs_a_dob_whose_l_bd_is_a_scalar(paper_spec):
    data = tomllib.loads((ROOT / "designs" / "paper_example.toml").read_text())
    data.setdefault("sets", {})["D_s"] = "D1"
    data["gains"]["L"] = [[0.5, 0.0], [0.0, 0.5]]        # L B_d = [[0.5, 0.5], [0, 0.5]]
    with pytest.raises(DesignFileError, match='"D1" needs the observer gain to make L B_d = l I'):
        parse_design(data, "paper.toml")
    data["sets"]["D_s"] = "both"
    with pytest.raises(DesignFileError, match="sets.D_s"):
        parse_design(data, "paper.toml")
    assert load_design_file(ROOT / "designs" / "paper_example.toml").steady_disturbance == "paper"
