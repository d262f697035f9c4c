"""The mocked vehicle: physics unit tests and a tiny MAVLink client over loopback UDP.

Every socket is bound to 127.0.0.1 on a free port (port 0); every wait has a timeout.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.conventions import (
    FORCE_DISARM_MAGIC,
    Mode,
    euler_from_quaternion,
    parse_signing_key,
    quaternion_from_euler,
)
from firmware_bridge.mock.physics import (
    ATTITUDE_DELAY,
    BUNGEE_TEST_REFERENCES,
    MASS,
    WIND_TEST_REFERENCES,
    Bungee,
    Disturbance,
    Quadrotor,
    VehicleParams,
    Wind,
)
from firmware_bridge.mock.vehicle import (
    MockConfig,
    MockVehicle,
    parse_address,
)

LOOPBACK = "127.0.0.1"
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
CMD_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CMD_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
CMD_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
OFFBOARD = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)


# -- physics ------------------------------------------------------------------------------------

def ned(p_y: float, altitude: float) -> np.ndarray:
    return np.array([0.0, p_y, -altitude])


def test_hover_throttle_is_an_equilibrium():
    h = VehicleParams().hover_throttle
    assert h == 0.49                                   # PX4 SIH's, measured by apc identify
    quad = Quadrotor(position=(0.0, 0.0, -1.0))
    quad.set_command(0.0, 0.0, 0.0, h)
    quad.step(3.0)
    np.testing.assert_allclose(quad.p, [0.0, 0.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(quad.v, 0.0, atol=1e-9)
    assert VehicleParams().thrust(h) == pytest.approx(MASS * 9.8)
    assert VehicleParams().thrust(1.1 * h) == pytest.approx(1.1 * MASS * 9.8)


def test_thrust_curve_inverts():
    for f in (0.0, 0.3, 1.0):
        prm = VehicleParams(thrust_model_factor=f)
        for u in (0.1, 0.5, 0.7):
            assert prm.throttle_for(prm.thrust(u)) == pytest.approx(u)


def test_roll_command_acts_after_the_dead_time():
    """The second-order loop's step response is checked against PX4's in test_identify.py;
    here: nothing moves before the dead time, and the rate is the loop's own state."""
    quad = Quadrotor(position=(0.0, 0.0, -2.0))
    quad.set_command(0.2, 0.0, 0.0, 0.49)
    quad.step(ATTITUDE_DELAY - 0.004)
    assert quad.att[0] == 0.0 and quad.attitude_rates()[0] == 0.0
    quad.step(0.1)
    assert 0.0 < quad.att[0] < 0.2 and quad.attitude_rates()[0] > 0.0


def test_positive_roll_accelerates_towards_plus_y():
    quad = Quadrotor(position=(0.0, 0.0, -2.0))
    quad.set_command(0.1, 0.0, 0.0, 0.5)
    quad.step(1.0)
    assert quad.v[1] > 0.3 and quad.p[1] > 0.05
    assert abs(quad.v[0]) < 1e-12


def test_ground_contact():
    quad = Quadrotor()                                 # on the ground
    quad.set_command(0.0, 0.0, 0.0, 0.3)               # T < m g: it rests
    quad.step(1.0)
    assert quad.contact and quad.p[2] == 0.0 and not quad.v.any()
    quad = Quadrotor(position=(0.0, 0.0, -1.0))        # motors off in the air: it falls and stops
    quad.step(1.0)
    assert quad.contact and quad.p[2] == 0.0 and not quad.v.any()
    quad.set_command(0.0, 0.0, 0.0, 0.6)               # T > m g: it lifts off
    quad.step(0.5)
    assert not quad.contact and quad.p[2] < 0.0


def test_bungee_is_zero_when_slack_and_hookean_when_taut():
    band = Bungee(k_c=17.45, l_c=1.7, weight_accel=0.1)
    for y, alt in ((0.0, 1.0), (-0.5, 1.5), (1.0, 1.2)):
        p = ned(y, alt)
        assert np.linalg.norm(p) < 1.7
        np.testing.assert_array_equal(band.force(p), 0.0)
        np.testing.assert_allclose(band.acceleration(p, MASS), [0.0, 0.0, 0.1])
    p = ned(-0.5, 2.0)
    dist = np.linalg.norm(p)
    f = band.force(p)
    assert np.linalg.norm(f) == pytest.approx(17.45 * (dist - 1.7))
    np.testing.assert_allclose(f / np.linalg.norm(f), -p / dist)          # towards the anchor
    # sized so that pull + band weight reach the 1.5 m/s^2 envelope bound at |p| = 1.85 m
    assert band.acceleration(ned(0.0, 1.85), MASS)[2] == pytest.approx(1.5, abs=5e-3)
    down = [band.acceleration(ned(y, a), MASS)[2] for y, a in BUNGEE_TEST_REFERENCES]
    assert down[0] > 1.5 and down[1] > 1.5 and down[2] == pytest.approx(0.1)   # D, E out; F in


def _wind_extremes(level: str, p: np.ndarray) -> tuple[float, float]:
    wind = Wind(level)
    a = np.array([wind.acceleration(p, t) for t in np.linspace(0.0, wind.gust_period, 401)])
    assert np.all(a[:, 1] <= 0.0) and not a[:, 0].any()                  # blows towards -y
    return float(np.max(-a[:, 1])), float(np.max(a[:, 2]))


def test_wind_magnitudes_at_the_wind_test_references():
    for level in ("small", "middle", "large"):
        for y, alt in WIND_TEST_REFERENCES:
            lateral, down = _wind_extremes(level, ned(y, alt))
            assert lateral <= 0.3 + 1e-9 and 0.0 <= down <= 0.1
    closest = ned(1.0, 1.0)
    assert _wind_extremes("large", closest)[0] == pytest.approx(0.3, abs=0.005)
    assert _wind_extremes("middle", closest)[0] == pytest.approx(0.2, abs=0.005)
    assert _wind_extremes("small", closest)[0] == pytest.approx(0.1, abs=0.005)
    assert _wind_extremes("large", ned(-1.0, 1.0))[0] < _wind_extremes("large", closest)[0]
    np.testing.assert_array_equal(Wind("none").acceleration(closest, 1.0), 0.0)


def test_wind_stays_in_the_envelope_and_changes_slowly():
    wind, ts = Wind("large"), 1.0 / 30.0
    at_fan, _ = _wind_extremes("large", ned(2.5, 1.0))
    assert at_fan <= 0.4                 # 0.1 m/s² of D_1's 0.5 left for the attitude model
    # hovering anywhere, and flying at 1.5 m/s through the closest reference
    t = np.arange(0.0, 8.0, ts)
    a = np.array([wind.acceleration(ned(1.0, 1.0), tk) for tk in t])
    assert np.max(np.abs(np.diff(a, axis=0))) <= 0.015
    path = [ned(-1.0 + 1.5 * tk, 1.0) for tk in t[:40]]
    a = np.array([wind.acceleration(p, tk) for p, tk in zip(path, t)])
    assert np.max(np.abs(np.diff(a, axis=0))) <= 0.015


def test_quaternion_round_trip():
    for e in ((0.2, -0.1, 0.3), (-0.35, 0.0, 3.0)):
        np.testing.assert_allclose(euler_from_quaternion(quaternion_from_euler(*e)), e, atol=1e-12)
    with pytest.raises(ValueError):
        euler_from_quaternion((0.0, 0.0, 0.0, 0.0))


def test_config_is_loopback_only_and_keys_parse():
    with pytest.raises(ValueError):
        MockConfig(target=("10.0.0.1", 14540))
    with pytest.raises(ValueError):
        parse_address("192.168.1.2:14540")
    assert parse_address("localhost:14580") == ("127.0.0.1", 14580)
    assert parse_signing_key("00" * 32) == bytes(32)
    assert len(parse_signing_key("a passphrase")) == 32
    with pytest.raises(ValueError):
        MockConfig(wind="hurricane")


# -- a tiny MAVLink client --------------------------------------------------------------------

class Client:
    """A GCS-side MAVLink endpoint (system 255, component 190) on a loopback UDP socket."""

    def __init__(self, key: bytes | None = None, link_id: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(0.05)
        self.peer = None
        self.mav = mavlink.MAVLink(self, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.k = 0                                   # setpoints sent (lockstep steps)
        self.seen: dict[str, object] = {}            # latest message of each type

    @property
    def address(self):
        return self.sock.getsockname()

    def write(self, buf: bytes) -> None:
        self.sock.sendto(buf, self.peer)

    def messages(self, timeout: float):
        """Yield received messages until ``timeout`` s have passed."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for msg in self.mav.parse_buffer(data) or []:
                if not isinstance(msg, mavlink.MAVLink_bad_data):
                    self.seen[msg.get_type()] = msg
                    yield msg

    def drain(self) -> list:
        """Every message already received, without waiting."""
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                try:
                    data, _ = self.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                out += [m for m in self.mav.parse_buffer(data) or []
                        if not isinstance(m, mavlink.MAVLink_bad_data)]
        finally:
            self.sock.settimeout(0.05)
        return out

    def wait(self, kind: str, pred=lambda m: True, timeout: float = 3.0):
        for msg in self.messages(timeout):
            if msg.get_type() == kind and pred(msg):
                return msg
        return None

    def command(self, command: int, *params: float, timeout: float = 2.0):
        """Send a COMMAND_LONG; return its COMMAND_ACK (or None)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, command, 0, *p)
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout)

    def setpoint(self, throttle: float, roll: float = 0.0, type_mask: int = 0b111) -> None:
        self.mav.set_attitude_target_send(0, 1, 1, type_mask, quaternion_from_euler(roll, 0, 0),
                                          0.0, 0.0, 0.0, throttle)
        self.k += 1

    def step(self, throttle: float, roll: float = 0.0):
        """Lockstep: one setpoint, then the LOCAL_POSITION_NED that ends that step."""
        self.setpoint(throttle, roll)
        due = round(self.k * 1000.0 / 30.0) - 1
        msg = self.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms >= due)
        assert msg is not None, f"no LOCAL_POSITION_NED after step {self.k}"
        return msg

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fly():
    """Start a mock (in a thread) wired to a client: ``vehicle, client = fly(**config)``."""
    started = []

    def start(client: Client | None = None, **overrides):
        client = client or Client()
        cfg = MockConfig(listen=(LOOPBACK, 0), target=client.address, **overrides)
        vehicle = MockVehicle(cfg)
        client.peer = vehicle.address
        stop = threading.Event()
        thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
        thread.start()
        started.append((vehicle, client, stop, thread))
        return vehicle, client

    yield start
    for vehicle, client, stop, thread in started:
        stop.set()
        thread.join(timeout=5.0)
        vehicle.close()
        client.close()
        assert not thread.is_alive()
        assert vehicle.stats["handler_errors"] == 0


def arm_in_offboard(client: Client) -> None:
    """Lockstep: 1 s of idle setpoints, then OFFBOARD and ARM."""
    for _ in range(31):
        client.step(0.0)
    assert client.command(CMD_SET_MODE, *OFFBOARD).result == ACCEPTED
    assert client.command(CMD_ARM, 1).result == ACCEPTED


# -- MAVLink behaviour --------------------------------------------------------------------------

def test_heartbeat_uses_px4_encoding(fly):
    vehicle, client = fly()
    hb = client.wait("HEARTBEAT")
    assert hb is not None
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, mavlink.MAV_COMP_ID_AUTOPILOT1)
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == Mode.AUTO_LOITER.custom_mode    # HOLD at boot, as PX4 SIH
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    assert Mode.AUTO_LOITER.custom_mode == 4 << 16 | 3 << 24
    assert Mode.AUTO_LAND.custom_mode == 4 << 16 | 6 << 24
    assert Mode.AUTO_TAKEOFF.custom_mode == 4 << 16 | 2 << 24
    assert Mode.OFFBOARD.custom_mode == 6 << 16


def test_prearm_bit_becomes_healthy(fly):
    vehicle, client = fly(speed_factor=4.0)
    bit = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    first = client.wait("SYS_STATUS")
    # Like PX4: the bit is never present or enabled, only healthy once the checks pass.
    assert not first.onboard_control_sensors_present & bit
    assert not first.onboard_control_sensors_enabled & bit
    assert not first.onboard_control_sensors_health & bit              # t = 0: not ready yet
    healthy = client.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & bit)
    assert healthy is not None
    state = client.wait("EXTENDED_SYS_STATE")
    assert state.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def _position_period_ms(client: Client, duration: float) -> float:
    """The median period of LOCAL_POSITION_NED on the vehicle's own clock (its time_boot_ms
    stamps, not the arrival times)."""
    stamps = [m.time_boot_ms for m in client.messages(duration)
              if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(stamps) >= 3
    return float(np.median(np.diff(stamps)))


def test_set_message_interval_changes_the_position_rate(fly):
    vehicle, client = fly(speed_factor=4.0)

    def interval(us: float) -> None:
        # A CI run once saw no ACK within 2 s (not reproduced): a longer bound, and the
        # mock's counters (commands handled, handler errors) if it happens again.
        ack = client.command(CMD_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, us,
                             timeout=5.0)
        assert ack is not None and ack.result == ACCEPTED, (ack, vehicle.stats)

    assert _position_period_ms(client, 0.4) == pytest.approx(33.3, abs=1.5)   # 30 Hz default
    interval(100_000)
    assert _position_period_ms(client, 0.6) == pytest.approx(100.0, abs=1.5)  # 10 Hz
    interval(-1)
    list(client.messages(0.05))                                             # drain
    assert client.wait("LOCAL_POSITION_NED", timeout=0.4) is None          # disabled
    interval(0)
    assert _position_period_ms(client, 0.4) == pytest.approx(33.3, abs=1.5)   # default again
    assert client.command(CMD_INTERVAL, 99999, 1000).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert client.command(CMD_INTERVAL, 30, -5).result == mavlink.MAV_RESULT_DENIED
    assert client.command(4242).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_offboard_needs_a_setpoint_stream_and_arming_needs_prearm(fly):
    vehicle, client = fly(lockstep=True)
    assert client.wait("HEARTBEAT") is not None                            # lockstep announces
    assert client.command(CMD_SET_MODE, *OFFBOARD).result == TEMP_REJECTED  # no setpoint yet
    assert client.command(CMD_ARM, 1).result == TEMP_REJECTED              # prearm not ready
    client.step(0.0)
    assert client.command(CMD_SET_MODE, *OFFBOARD).result == ACCEPTED      # one, as PX4 SIH
    assert client.command(CMD_SET_MODE, 1, 4, 3).result == ACCEPTED        # back to HOLD
    for _ in range(30):
        client.step(0.0)
    assert client.command(CMD_SET_MODE, *OFFBOARD).result == ACCEPTED
    assert client.command(CMD_ARM, 1).result == ACCEPTED
    for _ in range(31):                              # past the next 1 Hz heartbeat (t = 2 s)
        client.step(0.0)
    hb = client.seen["HEARTBEAT"]
    assert hb.custom_mode == Mode.OFFBOARD.custom_mode
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert client.command(CMD_SET_MODE, 1, 4, 4).result == mavlink.MAV_RESULT_DENIED  # MISSION
    assert vehicle.snapshot()["mode"] == "OFFBOARD"


def test_lockstep_climb_hover_roll_and_disarm_in_air(fly):
    vehicle, client = fly(lockstep=True, drag=0.0)  # the climb figures below are drag-free
    arm_in_offboard(client)
    h = vehicle.config.hover_throttle                # the default mock's (PX4's 0.49)
    z = client.step(h).z
    assert z == pytest.approx(0.0, abs=1e-6)         # hover throttle on the ground: it rests
    for _ in range(30):                              # 1 s at 1.1 m g
        m = client.step(1.1 * h)
    assert m.z < -0.4 and m.vz < -0.9                # climbing (z is down)
    for _ in range(30):                              # 1 s at 0.9 m g: stops
        m = client.step(0.9 * h)
    z0 = m.z
    assert abs(m.vz) < 1e-3 and -z0 > 0.9
    for _ in range(30):                              # hover throttle holds the altitude
        m = client.step(h)
    assert abs(m.z - z0) < 1e-3 and abs(m.vz) < 1e-3
    assert client.command(CMD_ARM, 0).result == TEMP_REJECTED              # in the air
    assert vehicle.snapshot()["armed"]
    roll = 0.1
    for _ in range(30):                              # positive roll -> +y (NED east)
        m = client.step(h / math.cos(roll), roll)
    assert m.vy > 0.2 and m.y > 0.05 and abs(m.x) < 1e-6
    client.setpoint(h / math.cos(roll), roll)
    att = client.wait("ATTITUDE")
    assert att.roll > 0.05
    ack = client.command(CMD_ARM, 0, FORCE_DISARM_MAGIC)
    assert ack.result == ACCEPTED and not vehicle.snapshot()["armed"]
    for _ in range(9):
        m = client.step(h)                           # disarmed: motors off, it falls
    assert m.vz > 2.0
    for _ in range(20):
        m = client.step(h)
    assert m.z == 0.0 and m.vz == 0.0 and vehicle.snapshot()["contact"]


def test_type_mask_ignore_bits_keep_the_previous_setpoint(fly):
    vehicle, client = fly(lockstep=True)
    arm_in_offboard(client)
    for _ in range(3):
        client.step(0.6, roll=0.1)
    ignore_throttle = 0b111 | mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    ignore_attitude = 0b111 | mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    client.setpoint(0.0, roll=-0.3, type_mask=ignore_throttle)
    client.step(0.6, roll=0.1)
    traj = vehicle.trajectory()
    # inside the step after it: a command acts after the dead time (one period)
    i = np.searchsorted(traj["t"], (client.k - 2) / 30.0 + ATTITUDE_DELAY + 0.015)
    assert traj["throttle"][i] == pytest.approx(0.6)                 # throttle kept
    assert traj["att_cmd"][i][0] == pytest.approx(-0.3)              # attitude applied
    client.setpoint(0.3, roll=0.3, type_mask=ignore_attitude)
    client.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms >= round(client.k * 1000 / 30) - 1)
    snap = vehicle.snapshot()
    assert snap["throttle"] == pytest.approx(0.3)                    # throttle applied
    assert vehicle.quad.att_cmd[0] == pytest.approx(0.1)             # attitude kept
    client.mav.set_attitude_target_send(0, 1, 1, 0b111, [0.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    client.mav.set_attitude_target_send(0, 1, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, math.nan)
    client.mav.set_attitude_target_send(0, 7, 1, 0b111, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    assert client.command(CMD_INTERVAL, 30, 0).result == ACCEPTED    # processed in order
    assert vehicle.stats["invalid_setpoints"] == 2 and vehicle.stats["ignored"] == 1
    assert vehicle.t == pytest.approx(client.k / 30.0)               # none of them stepped


def test_offboard_loss_holds_then_lands_and_disarms(tmp_path):
    """Driven by hand in one thread: poll() handles what the client sent, step() lets
    simulated time run on without setpoints (deterministic, no wall-clock timing)."""
    client = Client()
    cfg = MockConfig(listen=(LOOPBACK, 0), target=client.address, lockstep=True, drag=0.0)
    with MockVehicle(cfg) as vehicle:
        client.peer = vehicle.address
        seen = []

        def handle() -> None:
            assert vehicle.poll(2.0) >= 1
            while vehicle.poll(0.0):
                pass
            seen.extend(client.drain())

        def stream(throttle: float, steps: int) -> None:
            for _ in range(steps):
                client.setpoint(throttle)
                handle()

        stream(0.0, 31)
        client.mav.command_long_send(1, 1, CMD_SET_MODE, 0, *OFFBOARD, 0, 0, 0, 0)
        client.mav.command_long_send(1, 1, CMD_ARM, 0, 1, 0, 0, 0, 0, 0, 0)
        handle()
        assert [m.result for m in seen if m.get_type() == "COMMAND_ACK"] == [ACCEPTED] * 2
        h = cfg.hover_throttle
        stream(1.1 * h, 30)
        stream(0.9 * h, 30)
        stream(h, 10)
        snap = vehicle.snapshot()
        assert snap["mode"] == "OFFBOARD" and snap["armed"] and snap["p"][2] < -0.9
        t_loss = snap["last_setpoint"]
        while vehicle.armed and vehicle.t < t_loss + 30.0:        # the link goes silent
            vehicle.step()
            seen.extend(client.drain())
        for _ in range(60):
            vehicle.step()
        seen.extend(client.drain())
        snap = vehicle.snapshot()
        traj = vehicle.trajectory()

    modes = [m.custom_mode for m in seen if m.get_type() == "HEARTBEAT"]
    order = [Mode.OFFBOARD.custom_mode, Mode.AUTO_LOITER.custom_mode, Mode.AUTO_LAND.custom_mode]
    assert [c for i, c in enumerate(modes) if i == 0 or c != modes[i - 1]][-3:] == order
    last_hb = [m for m in seen if m.get_type() == "HEARTBEAT"][-1]
    assert not last_hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    states = [m.landed_state for m in seen if m.get_type() == "EXTENDED_SYS_STATE"]
    assert mavlink.MAV_LANDED_STATE_LANDING in states
    assert states[-1] == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert not snap["armed"] and snap["landed"] and snap["p"][2] == 0.0
    t_hold = traj["t"][np.argmax((traj["t"] > t_loss) & (traj["mode"] == "AUTO_LOITER"))]
    t_land = traj["t"][np.argmax(traj["mode"] == "AUTO_LAND")]
    t_disarm = traj["t"][np.argmax((traj["t"] > t_land) & ~traj["armed"])]
    assert t_hold - t_loss == pytest.approx(1.0, abs=0.03)                # COM_OF_LOSS_T
    assert t_land - t_hold == pytest.approx(2.0, abs=0.03)                # hold, then land
    hold = (traj["t"] > t_hold + 1.0) & (traj["t"] < t_land)
    assert np.all(np.abs(traj["v"][hold]) < 0.3)                          # it holds
    descent = traj["v"][(traj["t"] > t_land + 1.5) & (traj["p"][:, 2] < -0.05), 2]
    assert descent.size > 10 and np.all(np.abs(descent - 0.5) < 0.05)    # 0.5 m/s down
    touchdown = traj["t"][np.argmax((traj["t"] > t_land) & (traj["p"][:, 2] == 0.0))]
    assert t_disarm - touchdown == pytest.approx(1.0, abs=0.05)           # land detector
    path = tmp_path / "run.npz"
    vehicle.save_record(path)
    with np.load(path) as rec:
        assert {"t", "p", "v", "att", "throttle", "a_dist", "mode", "armed"} <= set(rec.files)
        assert rec["p"].shape == (rec["t"].size, 3)


def test_real_time_offboard_loss_switches_to_hold(fly):
    vehicle, client = fly(speed_factor=4.0)
    ack, end = None, time.monotonic() + 10.0
    while time.monotonic() < end:                    # stream, and ask until accepted
        client.setpoint(0.0)
        list(client.messages(0.01))
        if vehicle.t > 1.2:
            ack = client.command(CMD_SET_MODE, *OFFBOARD, timeout=0.5)
            if ack is not None and ack.result == ACCEPTED:
                break
    assert ack is not None and ack.result == ACCEPTED
    hb = client.wait("HEARTBEAT", lambda m: m.custom_mode == Mode.AUTO_LOITER.custom_mode)
    assert hb is not None and vehicle.snapshot()["failsafe"]


def test_garbage_datagrams_are_counted_and_ignored(fly):
    vehicle, client = fly()
    assert client.wait("HEARTBEAT") is not None
    good = mavlink.MAVLink_command_long_message(1, 1, CMD_INTERVAL, 0, 30, 50_000, 0, 0, 0, 0, 0)
    packet = good.pack(mavlink.MAVLink(None, 255, 190))
    corrupted = bytearray(packet)
    corrupted[-1] ^= 0xFF
    rng = np.random.default_rng(7)
    junk = [rng.bytes(int(n)) for n in rng.integers(1, 300, 20)]
    junk += [b"\xfd", b"\xfd" * 500, packet[:7], packet[:-3], bytes(corrupted),
             b"\xfe\x09\x00\x01\x01\x00" + bytes(11), b"hello world"]
    for blob in junk:
        client.sock.sendto(blob, client.peer)
    ack = client.command(CMD_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000)
    assert ack is not None and ack.result == ACCEPTED                      # still alive
    assert vehicle.stats["garbage"] >= len(junk) - 5
    assert vehicle.stats["commands"] == 1                                  # none of it acted


def test_signing_drops_unsigned_commands(fly):
    key = parse_signing_key("apc mock vehicle test key")
    signed = Client(key=key)
    vehicle, _ = fly(client=signed, signing_key=key)
    hb = signed.wait("HEARTBEAT")
    assert hb is not None and hb.get_signed()                              # it signs
    unsigned = Client()
    unsigned.peer = vehicle.address
    assert unsigned.command(CMD_INTERVAL, 30, 100_000, timeout=0.5) is None
    wrong = Client(key=parse_signing_key("not the key"), link_id=2)
    wrong.peer = vehicle.address
    assert wrong.command(CMD_INTERVAL, 30, 100_000, timeout=0.5) is None
    assert vehicle.stats["rejected_signature"] >= 2 and vehicle.stats["commands"] == 0
    ack = signed.command(CMD_INTERVAL, 30, 100_000)
    assert ack is not None and ack.result == ACCEPTED and ack.get_signed()
    unsigned.close()
    wrong.close()


def test_lockstep_is_deterministic():
    """Driven by hand (poll + lockstep), wind, bungee and noise give identical runs."""
    def run() -> np.ndarray:
        client = Client()
        cfg = MockConfig(listen=(LOOPBACK, 0), target=client.address, lockstep=True,
                         wind="large", bungee=True, noise_pos_std=0.01, seed=3)
        with MockVehicle(cfg) as vehicle:
            client.peer = vehicle.address
            for k in range(75):
                if k == 31:
                    client.mav.command_long_send(1, 1, CMD_SET_MODE, 0, *OFFBOARD, 0, 0, 0, 0)
                    client.mav.command_long_send(1, 1, CMD_ARM, 0, 1, 0, 0, 0, 0, 0, 0)
                client.setpoint(0.6 if k > 31 else 0.0, roll=0.05)
                while vehicle.poll(1.0) and vehicle.t < (k + 1) / 30.0 - 1e-9:
                    pass
            zs = [m.z for m in client.messages(0.2) if m.get_type() == "LOCAL_POSITION_NED"]
            snap = vehicle.snapshot()
        client.close()
        assert snap["armed"] and snap["mode"] == "OFFBOARD"
        return np.concatenate([snap["p"], snap["v"], zs])
    a, b = run(), run()
    np.testing.assert_array_equal(a, b)
    assert a[2] < -0.1                               # it flew


def test_disturbance_is_applied_in_the_mock():
    cfg = MockConfig(listen=(LOOPBACK, 0), target=(LOOPBACK, 9), wind="large",
                     initial_position=(0.0, 1.0, -1.0))
    with MockVehicle(cfg) as v:
        a = v.snapshot()["a_dist"]
    expect = Disturbance(Wind("large")).acceleration(ned(1.0, 1.0), 0.0, MASS)
    np.testing.assert_allclose(a, expect)
    assert -a[1] == pytest.approx(0.285, abs=0.003)


def test_nan_in_unused_command_parameters_is_accepted_as_by_px4(fly):
    """MAVSDK fills the parameters a command does not use with NaN, as MAVLink allows; PX4 SIH
    ACKs such commands ACCEPTED, and so does the mock. A NaN where the command needs a value,
    or an infinity, is DENIED."""
    nan, inf = math.nan, math.inf
    unused = (nan,) * 6
    denied = mavlink.MAV_RESULT_DENIED
    lpn, request = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAV_CMD_REQUEST_MESSAGE
    vehicle, client = fly()
    assert client.wait("HEARTBEAT") is not None
    assert client.command(CMD_ARM, 0, *unused).result == ACCEPTED
    assert client.command(request, mavlink.MAVLINK_MSG_ID_HEARTBEAT, *unused).result == ACCEPTED
    assert client.command(CMD_INTERVAL, lpn, 20000, *unused[:5]).result == ACCEPTED
    assert client.command(CMD_ARM, nan).result == denied
    assert client.command(CMD_INTERVAL, lpn, nan).result == denied
    assert client.command(CMD_ARM, 0, inf).result == denied


def test_home_position_once_ready(fly):
    """HOME_POSITION at 1 Hz once the pre-arm checks pass (MAVSDK's is_home_position_ok),
    at PX4 SIH's default location."""
    from firmware_bridge.mock.sending import HOME_LAT_LON_ALT
    vehicle, client = fly()
    home = client.wait("HOME_POSITION", timeout=4.0)
    assert home is not None and vehicle.ready
    assert (home.latitude, home.longitude) == (round(HOME_LAT_LON_ALT[0] * 1e7),
                                               round(HOME_LAT_LON_ALT[1] * 1e7))
