"""The offline stage on both reference designs: gains, every set check, Assumption 7, artifact."""

import json

import numpy as np
import pytest

from apc_codegen.cli import main
from apc_codegen.design import sets as S
from apc_codegen.design.artifact import read_artifact_body
from apc_codegen.design.build import build_design, find_channels
from apc_codegen.design.gains import dare_gain, riccati_residual
from tests.conftest import DESIGNS

PAPER_P = np.array([[1.96, 1.17], [1.17, 2.54]])
PAPER_KBAR = np.array([[-0.74, -0.80], [-0.43, -0.74]])
PAPER_DRONE_K = np.array([[-0.61, 0.0, -1.96, 0.0], [0.0, -0.27, 0.0, -0.88]])
PAPER_DRONE_P = np.array([[969.54, 0, 50.53, 0], [0, 989.24, 0, 114.49],
                          [50.53, 0, 161.62, 0], [0, 114.49, 0, 373.71]])


def test_paper_example_gains_equal_the_printed_values(paper_design):
    np.testing.assert_allclose(np.round(paper_design.gains.P, 2), PAPER_P)
    np.testing.assert_allclose(np.round(paper_design.gains.K_bar, 2), PAPER_KBAR)
    assert paper_design.gains.rho["A_K"] == pytest.approx(0.418, abs=1e-3)
    assert paper_design.gains.rho["A_L"] == pytest.approx(0.5)


def _paper_drone_B(ts=1 / 30, g=9.8):
    return np.vstack([np.zeros((2, 2)), ts * g * np.eye(2)])


def test_paper_drone_K_is_the_dare_gain_of_its_model(drone_spec):
    # The paper's model (double integrators, its B without the ZOH position term) and its
    # Q, R give its printed K ...
    ts = drone_spec.ts
    A = np.block([[np.eye(2), ts * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    Q, R = np.diag([1.0, 1.0, 10.0, 10.0]), np.diag([1.0, 10.0])
    P, K = dare_gain(A, _paper_drone_B(), Q, R)
    np.testing.assert_allclose(np.round(K, 2), PAPER_DRONE_K)
    # ... and its printed P is ten times the DARE solution; both satisfy inequality (23).
    np.testing.assert_allclose(PAPER_DRONE_P, 10 * P, rtol=2e-3, atol=0.05)
    for PP in (P, PAPER_DRONE_P):
        assert riccati_residual(A, _paper_drone_B(), Q, R, PP, K) <= 1e-6 * PP.max()
    # The paper's vertical gain is within 10 % of the DARE gain of its Q = diag(1, 10),
    # R = 10 on the vertical double integrator; the drone design, on the rig, uses the DARE
    # gain of Q = diag(10, 10) on its model with drag instead (tests/test_identify.py).
    _, Kz = dare_gain(A[np.ix_([1, 3], [1, 3])], _paper_drone_B()[[1, 3]][:, [1]],
                      np.diag([1.0, 10.0]), np.array([[10.0]]))
    np.testing.assert_allclose(Kz[0], PAPER_DRONE_K[1, [1, 3]], rtol=0.1)
    assert not np.any(np.delete(drone_spec.K[1], [1, 3]))


def test_drone_rho_is_its_ancillary_gains(drone_design):
    """ρ(A_K) of the rig's design: its slowest mode is the vertical one's, exp(-c t_s) of the
    drag (0.9672; the paper's gain left 0.9895 without drag); ρ(A_L) = 0.8 as in the paper."""
    spec = drone_design.spec
    A_K = spec.A + spec.B @ spec.K
    assert drone_design.gains.rho["A_K"] == pytest.approx(max(abs(np.linalg.eigvals(A_K))))
    assert drone_design.gains.rho["A_K"] == pytest.approx(0.9672, abs=1e-4)
    assert drone_design.gains.rho["A_L"] == pytest.approx(0.8)


@pytest.mark.parametrize("which", ["paper_design", "drone_design"])
def test_every_set_check_passes(which, request):
    d = request.getfixturevalue(which)
    assert d.checks, "no checks ran"
    failed = [c for c in d.checks if not c.passed]
    assert not failed, failed
    assert d.verified and not d.failures
    for name in ("D_L", "D_s", "W_L", "S_K", "X_bar", "U_bar", "Theta", "X_s", "U_s"):
        assert d.set_status()[name]["verified"] is True, name


@pytest.mark.parametrize("which, margin", [("paper_design", 0.05), ("drone_design", 0.01)])
def test_assumption7_holds_with_positive_margin(which, margin, request):
    """The drone's margin is small by choice: its declared bungee pull is the largest the
    thrust bound allows with the rig's identified residual on top (designs/drone.toml)."""
    a7 = request.getfixturevalue(which).assumption7
    assert a7.holds and a7.margin > margin


def test_assumption7_margin_is_the_critical_scaling(paper_design):
    # Scaling D_s by the reported factor puts the worst vertex exactly on the boundary.
    d = paper_design
    t = d.assumption7.scale
    for factor, holds in ((0.999 * t, True), (1.001 * t, False)):
        a7 = S.assumption7(d.spec.A, d.spec.B, d.spec.Bd, d.sets.X_s, d.sets.U_s,
                           d.sets.D_s.scaled(factor))
        assert a7.holds is holds


def test_tube_is_rpi_and_tightening_is_exact(paper_design):
    d = paper_design
    A_K = d.spec.A + d.spec.B @ d.spec.K
    # Sampled check on top of the LP check: vertices of A_K S_K + W_L stay in S_K.
    V = (d.sets.S_K.vertices @ A_K.T)[:, None, :] + d.sets.W_L.vertices[None, :, :]
    assert all(d.sets.S_K.contains(v, 1e-8) for v in V.reshape(-1, 2))
    # X̄ = X ⊖ S_K for boxes minus a symmetric S_K is the box shrunk by S_K's extent.
    ext = d.sets.S_K.support(np.eye(2))
    np.testing.assert_allclose(d.sets.X_bar.support(np.eye(2)), 4 - ext, atol=1e-9)


def test_steady_sets_are_lambda_tightened_sets(paper_design):
    d = paper_design
    I2 = np.vstack([np.eye(2), -np.eye(2)])
    np.testing.assert_allclose(d.sets.X_s.support(I2), 0.99 * d.sets.X_bar.support(I2))
    np.testing.assert_allclose(d.sets.U_s.support(I2), 0.99 * d.sets.U_bar.support(I2))


def test_drone_decouples_into_y_and_z(drone_design):
    chans = [(c.states, c.inputs, c.dists) for c in drone_design.channels]
    # y with its attitude loop (p_y, v_y, φ, φ', φ_c(k-1)), and z.
    assert chans == [((0, 2, 4, 5, 6), (0,), (0, 2, 4, 5, 6)), ((1, 3), (1,), (1, 3))]
    # The independent study's sizes were for 2-D channels (Θ about 200 rows); the lateral
    # channel in 5-D gives about twice as many, and a larger S_K.
    assert 300 <= drone_design.sets.Theta.n_facets <= 500
    assert drone_design.sets.S_K.n_facets <= 160


def test_deoa_set_contains_the_steady_outputs(paper_design):
    d, s = paper_design, paper_design.spec
    Y = S.deoa_set(s.A, s.B, s.Bd, s.C, d.sets.X_s, d.sets.U_s, np.array([-0.4, -0.4]))
    assert Y.contains([-1.0, 1.0])          # Fig. 7: r = (-1, 1) is reachable for k in 20..39
    Y2 = S.deoa_set(s.A, s.B, s.Bd, s.C, d.sets.X_s, d.sets.U_s, np.array([0.8, 0.8]))
    assert not Y2.contains([-1.0, 1.0])     # ... and not for k in 40..60


def test_artifact_is_byte_identical_and_hash_checked(paper_spec, tmp_path):
    a = build_design(paper_spec).save(tmp_path / "a")
    b = build_design(paper_spec).save(tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()
    body = read_artifact_body(tmp_path / "a")
    assert body["verified"] and len(body["hash"]) == 64
    body["lambda"] = 0.5
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "design.json").write_text(json.dumps(body))
    with pytest.raises(Exception, match="hash mismatch"):
        read_artifact_body(tmp_path / "c")


@pytest.mark.parametrize("name", ["paper_example", "drone"])
def test_cli_json_summary(name, capsys, monkeypatch, request):
    """``apc design --json``; the drone's certification is the session's (the same
    ``pipeline.certify`` of the same file), so the suite computes it once."""
    if name == "drone":
        import apc_codegen.cli as cli_module
        drone = request.getfixturevalue("drone_design")
        monkeypatch.setattr(cli_module, "certify", lambda spec: drone)
    assert main(["design", str(DESIGNS / f"{name}.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("design", "seconds", "P", "K_bar", "rho", "assumption7", "assumption17",
                "sets", "verified"):
        assert key in out, key
    assert set(out["rho"]) == {"A_K", "A_L", "A_Kbar"}
    assert out["assumption7"]["holds"] and out["assumption7"]["margin"] > 0
    assert out["verified"] is True and out["design"] == name
    assert all(v["facets"] > 0 for v in out["sets"].values())


def test_find_channels_keeps_a_coupled_system_whole(paper_spec, paper_design):
    assert len(find_channels(paper_spec, paper_design.gains.K_bar)) == 1


def test_the_tube_excess_is_measured_in_every_direction_not_only_the_templates(paper_design):
    """S_K's excess over Raković's outer approximation, the largest over 2000+
    directions, is reported, and the refined template keeps it below 3 % in every direction:
    along (1, -1), which the plain template missed by 22 %, and on a dense independent
    sample of 20000 directions (support by HiGHS LPs along (1, -1), independent of the
    vertices used inside)."""
    from apc_codegen.design.invariance import EXCESS_TARGET, rakovic_support, sample_directions
    d, spec = paper_design, paper_design.spec
    A_K = spec.A + spec.B @ spec.K
    s_k = d.summary()["sets"]["S_K"]
    along_rows = d.info["excess_over_rakovic"]["S_K"][0] - 1.0
    assert s_k["excess_max"] >= along_rows - 1e-9
    assert s_k["excess_max"] <= EXCESS_TARGET
    c = np.array([[1.0, -1.0]]) / np.sqrt(2.0)
    h_r, _ = rakovic_support(A_K, d.sets.W_L, c)
    gap = float(d.sets.S_K.support_lp(c)[0] / h_r[0] - 1.0)
    assert gap <= s_k["excess_max"] + 1e-6     # (the diagonal is sampled)
    D = sample_directions(2, 20000, seed=7)
    h_R, _ = rakovic_support(A_K, d.sets.W_L, D)
    assert float(np.max(d.sets.S_K.support(D) / h_R)) - 1.0 <= EXCESS_TARGET
    # The template fixed point is at most the Raković sum nowhere: S_K contains the mRPI set.
    assert float(np.min(d.sets.S_K.support(D) / h_R)) >= 1.0 - 1e-3 - 1e-9


def test_the_drone_tube_is_tight_along_k_and_within_its_facet_budget(drone_design):
    """On the drone, each channel's S_K has at most 8 facets more than the plain
    template's set (102 lateral, 20 vertical); the vertical one is within 3 % of Raković's
    outer approximation in every sampled direction. The lateral 5-D channel is not (about
    81 %: 110 facets cannot follow that set in 5-D), but the images K A_K^i in its template
    make the support along K, which sets Ū_y, follow Raković's sum to about 5 %."""
    from apc_codegen.design.invariance import EXCESS_TARGET, rakovic_support
    d, spec = drone_design, drone_design.spec
    lateral, vertical = d.summary()["sets"]["S_K"]["excess_max_per_channel"]
    assert vertical <= EXCESS_TARGET
    assert lateral < 0.85
    for ch, plain in zip(d.channels, (102, 20)):
        x = list(ch.states)
        S = d.sets.S_K.A[:, x]
        assert np.sum(np.linalg.norm(S, axis=1) > 0.5) <= plain + 8
    y = list(d.channels[0].states)
    A_K = (spec.A + spec.B @ spec.K)[np.ix_(y, y)]
    K = spec.K[np.ix_([0], y)]
    W = d.sets.W_L
    rows = np.abs(W.A[:, y]).sum(axis=1) > 0.5
    from apc_codegen.design.polytope import Polytope
    W_y = Polytope(W.A[np.ix_(rows, y)], W.b[rows])
    h_r, _ = rakovic_support(A_K, W_y, np.vstack([K, -K]))
    h_s = d.sets.K_S_K.support(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert np.all(h_s <= 1.06 * h_r)


def test_a_compact_tube_template_halves_the_lateral_tube_and_keeps_u_bar(drone_design):
    """``[sets] tube_template = "compact"``: the drone's 5-D lateral S_K is the compact
    template's own set (axes, modal normals, the images K A_K^i), without the refinement
    towards every direction: half the facets, so fewer rows in P_N, with Ū and the tube's
    reach along the position and velocity axes within a few per cent of the refined set's,
    and the vertical (2-D) channel as before. Every check still holds."""
    from dataclasses import replace

    from apc_codegen.pipeline import certify
    refined = drone_design
    compact = certify(replace(refined.spec, tube_template="compact"))
    assert compact.verified, compact.failures
    y, z = (list(ch.states) for ch in compact.channels)
    facets = [[int(np.sum(np.linalg.norm(d.sets.S_K.A[:, c], axis=1) > 0.5)) for c in (y, z)]
              for d in (refined, compact)]
    assert facets[1][0] <= 0.6 * facets[0][0] and facets[1][1] == facets[0][1], facets
    assert len(compact.p_n_rows) < len(refined.p_n_rows)
    U_ref, U_cmp = refined.sets.U_bar, compact.sets.U_bar
    assert np.array_equal(U_ref.A, U_cmp.A) and np.all(U_cmp.b >= 0.99 * U_ref.b)
    # X̄'s position rows within 2 % and its velocity rows within 15 % (12.5 % on the rig's
    # design); its attitude rows (which the predicted attitude never comes near) may lose more.
    X_ref, X_cmp = refined.sets.X_bar, compact.sets.X_bar
    assert np.array_equal(X_ref.A, X_cmp.A)
    kinematic = np.abs(X_ref.A[:, 4:]).sum(axis=1) == 0
    position = kinematic & (np.abs(X_ref.A[:, :2]).sum(axis=1) > 0)
    assert np.all(X_cmp.b[position] >= 0.98 * X_ref.b[position]), (X_ref.b, X_cmp.b)
    assert np.all(X_cmp.b[kinematic] >= 0.85 * X_ref.b[kinematic]), (X_ref.b, X_cmp.b)
    assert compact.summary()["sets"]["S_K"]["excess_max_per_channel"][1] <= 0.03


def test_signals_name_every_vector_and_bad_names_are_refused(drone_design):
    """``[signals]``: the names reach the artifact; a wrong count, a name that is
    not a C identifier, a repeat, or states that differ from ``[vehicle] states`` are errors."""
    import tomllib

    from apc_codegen.design.config import parse_design
    from apc_codegen.errors import DesignFileError
    art = drone_design.artifact()
    assert art.signals.inputs == ("roll_cmd", "thrust_dev")
    assert art.signals.states == tuple(art.extra["vehicle"]["states"])
    tree = tomllib.loads((DESIGNS / "paper_example.toml").read_text())
    assert parse_design(tree, "t").signals.outputs == ("y1", "y2")     # the defaults
    for bad, words in ((["u1"], "expected 2 names"),
                       (["u1", "2u"], "expected 2 names, each a C identifier"),
                       (["u1", "u1"], "names repeat")):
        with pytest.raises(DesignFileError, match=f"signals.inputs: {words}"):
            parse_design({**tree, "signals": {"inputs": bad}}, "t")
    drone = tomllib.loads((DESIGNS / "drone.toml").read_text())
    drone["signals"]["states"] = ["q", *drone["signals"]["states"][1:]]
    with pytest.raises(DesignFileError, match=r"signals.states: differs from \[vehicle\] states"):
        parse_design(drone, str(DESIGNS / "drone.toml"))


def test_a_design_that_stops_early_is_a_design_with_its_failed_check(paper_spec):
    """build_design returns, never raises, for a design that does not certify: an
    unstable K stops it before any set, as one failed check with its margin."""
    from dataclasses import replace

    from apc_codegen.errors import CertificationError
    d = build_design(replace(paper_spec, K=np.array([[0.5, 0.0], [0.0, 0.5]])))
    assert not d.complete and not d.verified and d.sets is None
    (check,) = d.checks
    assert check.set == "rho(A_K)" and not check.passed and check.margin < 0
    assert check.margin == pytest.approx(1.0 - max(abs(np.linalg.eigvals(
        paper_spec.A + paper_spec.B @ np.diag([0.5, 0.5])))))
    assert d.failures == [check.detail] and "ρ(A_K)" in check.detail
    assert d.summary()["verified"] is False and d.hash is None
    with pytest.raises(CertificationError, match="no sets, no artifact"):
        d.artifact()
