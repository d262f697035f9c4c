"""`apc identify`: the fit recovers a known attitude loop, and the drone design embeds the
identified one (so the design file, the identification and the mock cannot drift apart)."""

from pathlib import Path

import numpy as np
import pytest

from apc_codegen.design.gains import dare_gain
from firmware_bridge.identify import (
    AttitudeLoop,
    Excitation,
    Flight,
    IdentifyError,
    attitude_model,
    drone_model,
    fit_attitude,
    fit_hover_throttle,
    lateral_model,
    load_drag,
    load_identified,
    read_flight,
    vertical_model,
)
from firmware_bridge.mock.physics import (
    ATTITUDE_DELAY,
    ATTITUDE_OMEGA_N,
    ATTITUDE_ZETA,
    Quadrotor,
    VehicleParams,
)

ROOT = Path(__file__).resolve().parents[1]
IDENTIFIED = ROOT / "designs" / "px4_sih.identified.toml"
TS = 1.0 / 30.0
#: PX4 SIH's roll step response (../shared/px4-sitl/README.md): 10/50/63/90 % at these times.
PX4_STEP_TIMES = (0.100, 0.222, 0.264, 0.418)


def _excitation_flight(params: VehicleParams, excitation: Excitation, seed: int = 1) -> Flight:
    """The mock's physics flown open loop with the excitation around hover: commands held for
    one period (30 Hz), ATTITUDE sampled at 100 Hz with noise like PX4 SIH's (2 mrad on the
    angle, 0.09 rad/s on the rate), the climb rate at 50 Hz."""
    rng = np.random.default_rng(seed)
    quad = Quadrotor(params, position=(0.0, 0.0, -1.6))
    quad.contact = False
    steps = int(excitation.duration / TS)
    t_cmd, roll_cmd, thr, t_att, roll, rate, t_pos, v_down = ([] for _ in range(8))
    for k in range(steps):
        d_roll, d_thrust = excitation.at(k * TS)
        throttle = params.throttle_for((1.0 + d_thrust) * params.mass * params.g)
        quad.set_command(d_roll, 0.0, 0.0, throttle)
        t_cmd.append(quad.t), roll_cmd.append(d_roll), thr.append(throttle)
        for _ in range(10):
            quad.step(TS / 10)
            if len(t_att) < 3 * (k + 1) and quad.t >= len(t_att) * 0.01:
                t_att.append(quad.t)
                roll.append(quad.att[0] + rng.normal(0, 0.002))
                rate.append(quad.attitude_rates()[0] + rng.normal(0, 0.09))
            if quad.t >= len(t_pos) * 0.02:
                t_pos.append(quad.t), v_down.append(quad.v[2])
    arr = lambda v: np.asarray(v, float)  # noqa: E731
    return Flight(arr(t_cmd), arr(roll_cmd), arr(thr), arr(t_att), arr(roll), arr(rate),
                  arr(t_pos), arr(v_down))


@pytest.fixture(scope="module")
def mock_flight():
    return _excitation_flight(VehicleParams(hover_throttle=0.49), Excitation())


def test_fit_recovers_the_mock_attitude_loop(mock_flight):
    loop, facts = fit_attitude(mock_flight, Excitation(), max_delay=TS)
    assert loop.omega_n == pytest.approx(ATTITUDE_OMEGA_N, rel=0.03)
    assert loop.zeta == pytest.approx(ATTITUDE_ZETA, rel=0.05)
    assert loop.delay == pytest.approx(ATTITUDE_DELAY, abs=0.004)
    assert facts["rms_roll_rad"] < 0.004           # about the 2 mrad of noise it was given
    assert fit_hover_throttle(mock_flight, Excitation()) == pytest.approx(0.49, abs=0.005)


def test_fit_tells_a_different_loop_apart():
    """A slower loop is fitted as slower: the fit follows the data, not its start values."""
    slow = VehicleParams(attitude_omega_n=5.0, attitude_zeta=0.7, attitude_delay=0.01)
    loop, _ = fit_attitude(_excitation_flight(slow, Excitation(roll_doublets=3)),
                           Excitation(roll_doublets=3), max_delay=TS)
    assert loop.omega_n == pytest.approx(5.0, rel=0.05)
    assert loop.zeta == pytest.approx(0.7, rel=0.08)
    assert loop.delay == pytest.approx(0.01, abs=0.004)


def test_identified_loop_matches_px4s_measured_step_response():
    loop, hover = load_identified(IDENTIFIED)
    for got, px4 in zip(loop.step_times(), PX4_STEP_TIMES):
        assert got == pytest.approx(px4, rel=0.10)
    assert hover == pytest.approx(0.49, abs=0.01)


def test_mock_step_response_matches_the_identified_loop():
    """The mock's own roll step (its physics, 2 ms steps) against the identified loop."""
    quad = Quadrotor(VehicleParams(), position=(0.0, 0.0, -1.6))
    quad.contact = False
    quad.set_command(0.1, 0.0, 0.0, 0.49)
    t, phi = [], []
    while quad.t < 1.5:
        quad.step(0.001)
        t.append(quad.t), phi.append(quad.att[0] / 0.1)
    mock = [float(np.interp(f, np.maximum.accumulate(phi), t)) for f in (0.1, 0.5, 0.632, 0.9)]
    for got, px4 in zip(mock, PX4_STEP_TIMES):
        assert got == pytest.approx(px4, rel=0.10)
    loop, _ = load_identified(IDENTIFIED)
    np.testing.assert_allclose(mock, loop.step_times(), atol=0.004)


def test_drone_design_embeds_the_identified_model(drone_spec):
    loop, _ = load_identified(IDENTIFIED)
    drag = load_drag(IDENTIFIED)
    assert drag == pytest.approx(1.0) and drone_spec.extra["vehicle"]["drag"] == drag
    g = drone_spec.extra["vehicle"]["g"]
    A, B, C = drone_model(loop, drone_spec.ts, g, drag)
    np.testing.assert_allclose(drone_spec.A, A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(drone_spec.B, B, rtol=0, atol=1e-12)
    np.testing.assert_allclose(drone_spec.C, C, rtol=0, atol=0)
    # The ancillary gains: DARE of each channel (design file): lateral Q = diag(3, 1, 10, 0,
    # 0), R = 1; vertical Q = diag(10, 10), R = 10.
    Ay, By = lateral_model(loop, drone_spec.ts, g, drag)
    _, Ky = dare_gain(Ay, By, np.diag([3.0, 1.0, 10.0, 0.0, 0.0]), np.eye(1))
    np.testing.assert_allclose(drone_spec.K[0, [0, 2, 4, 5, 6]], Ky[0], atol=1e-12)
    Az, Bz = vertical_model(drone_spec.ts, g, drag)
    _, Kz = dare_gain(Az, Bz, np.diag([10.0, 10.0]), np.array([[10.0]]))
    np.testing.assert_allclose(drone_spec.K[1, [1, 3]], Kz[0], atol=1e-12)
    assert drone_spec.extra["vehicle"]["predicted"] == ["roll", "roll_rate", "roll_cmd_prev"]


def test_the_drag_enters_the_model_as_its_exact_sampling():
    """v' = -c v over one period: the velocity decays by exp(-c t_s), the position gains
    (1 - exp(-c t_s)) / c of it; no drag gives the paper's double integrator."""
    c, ts, g = 1.0, TS, 9.8
    Az, Bz = vertical_model(ts, g, c)
    e = np.exp(-c * ts)
    np.testing.assert_allclose(Az, [[1.0, (1 - e) / c], [0.0, e]], atol=1e-14)
    np.testing.assert_allclose(Bz[:, 0], g * np.array([(ts - (1 - e) / c) / c, (1 - e) / c]),
                               atol=1e-14)
    A0, B0 = vertical_model(ts, g, 0.0)
    np.testing.assert_allclose(A0, [[1.0, ts], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(B0[:, 0], [ts * ts / 2 * g, ts * g], atol=1e-15)
    loop = AttitudeLoop(8.0, 0.9, 0.02)
    Ay, _ = lateral_model(loop, ts, g, c)
    assert Ay[1, 1] == pytest.approx(e) and Ay[0, 1] == pytest.approx((1 - e) / c)


def test_attitude_model_is_the_lateral_models_attitude_block():
    loop = AttitudeLoop(8.0, 0.9, 0.02)
    A3, B3 = attitude_model(loop, TS)
    A5, B5 = lateral_model(loop, TS, 9.8)
    np.testing.assert_allclose(A3, A5[2:, 2:])
    np.testing.assert_allclose(B3, B5[2:])
    # The memory state holds the command; a held command is a fixed point at φ = φ_c.
    x = np.array([0.2, 0.0, 0.2])
    np.testing.assert_allclose(A3 @ x + B3[:, 0] * 0.2, x, atol=1e-12)


def test_dead_time_beyond_one_period_is_refused():
    with pytest.raises(IdentifyError, match="dead time"):
        attitude_model(AttitudeLoop(8.0, 0.9, 0.05), TS)


def test_log_without_doublets_is_a_clear_error(tmp_path):
    with pytest.raises(IdentifyError, match="no such file"):
        read_flight(tmp_path / "missing.tlog")
    quiet = _excitation_flight(VehicleParams(), Excitation(roll=0.0, thrust=0.0,
                                                          roll_doublets=1, thrust_doublets=0))
    with pytest.raises(IdentifyError, match="doublets"):
        fit_attitude(quiet, Excitation())


def test_identify_flight_against_the_mock_finds_its_loop(drone_design, tmp_path):
    """The same flight and fit as against PX4 (tests/test_px4_missions.py), through the bridge
    and the lockstep mock: they find the loop the mock flies, which is PX4's identified one."""
    import threading

    from firmware_bridge.identify import fly_excitation
    from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
    art_dir = tmp_path / "drone"
    drone_design.save(art_dir)
    started = {}

    def start_mock(bridge):
        vehicle = MockVehicle(MockConfig(listen=("127.0.0.1", 0), target=bridge.address,
                                         lockstep=True))
        stop = threading.Event()
        thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
        thread.start()
        started.update(vehicle=vehicle, stop=stop, thread=thread)

    log = tmp_path / "excitation.tlog"
    try:
        summary = fly_excitation("udpin:127.0.0.1:0", str(art_dir), str(log), Excitation(),
                                 lockstep=True, on_bridge=start_mock)
    finally:
        if started:
            started["stop"].set()
            started["thread"].join(timeout=5)
            started["vehicle"].close()
    assert summary["result"] == "completed", summary["failsafes"]
    loop, _ = fit_attitude(read_flight(log, clock="vehicle"), Excitation(), max_delay=TS)
    identified, _ = load_identified(IDENTIFIED)
    np.testing.assert_allclose(loop.step_times(), identified.step_times(), rtol=0.05)
