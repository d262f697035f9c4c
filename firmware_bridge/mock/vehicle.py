"""A mocked PX4 vehicle: speaks MAVLink 2 over UDP like PX4 SITL and flies :mod:`.physics`.

The mock is the embedded default peer of the bridge. It binds ``127.0.0.1:14580`` and sends to
``127.0.0.1:14540`` (PX4 SITL's offboard ports; both configurable, loopback only), and also
replies to whoever sends it valid MAVLink. It is system 1, component 1 (AUTOPILOT1), reports
PX4's custom-mode encoding and behaves like PX4 where the bridge can see it:

- HEARTBEAT, SYS_STATUS (with ``MAV_SYS_STATUS_PREARM_CHECK`` healthy once ready),
  EXTENDED_SYS_STATE and, once ready, HOME_POSITION at 1 Hz, CURRENT_MODE at 2 Hz and at once
  on a mode change, LOCAL_POSITION_NED at 30 Hz, ATTITUDE at 100 Hz; rates change with
  ``MAV_CMD_SET_MESSAGE_INTERVAL``, MAV_CMD_REQUEST_MESSAGE sends one now.
- A COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to it (PX4's result codes:
  refused transitions are ``TEMPORARILY_REJECTED``, malformed requests ``DENIED``, unknown
  commands ``UNSUPPORTED``). A NaN in a parameter the command does not need means "unused"
  (MAVLink allows it, MAVSDK sends it, PX4 accepts it); a NaN in one it needs, or an infinity
  anywhere, is ``DENIED`` (:data:`_NEEDED_PARAMS`).
- OFFBOARD needs a setpoint (SET_ATTITUDE_TARGET) within the last ``offboard_loss_s`` (1 s),
  as PX4 SIH does (it accepted OFFBOARD right after MAVSDK's first setpoint); in OFFBOARD
  and armed the setpoint's attitude (quaternion) and throttle drive the attitude loop and the
  thrust curve. Offboard loss (no setpoint for 1 s) holds position (AUTO.LOITER), then lands
  (AUTO.LAND, 0.5 m/s) 2 s later and disarms on the ground.
- Disarming in the air is refused unless forced (param2 = 21196).

Time is simulated. In the default real-time mode simulated time runs ``speed_factor`` times
wall-clock time (like ``PX4_SIM_SPEED_FACTOR``). In ``lockstep`` mode simulated time advances
by exactly ``lockstep_dt`` (1/30 s) per valid SET_ATTITUDE_TARGET received, after which the
messages due in that interval are sent at once (LOCAL_POSITION_NED at least once per step);
while no setpoint arrives, the mock announces itself (HEARTBEAT and state) once per wall-clock
second so a client can find it. Commands are handled immediately in both modes.

Example::

    python -m firmware_bridge.mock.vehicle --wind large --lockstep --record run.npz
"""

from __future__ import annotations

import argparse
import enum
import ipaddress
import json
import logging
import math
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.mavlink_io import parse_datagram
from firmware_bridge.mock.physics import (
    ATTITUDE_DELAY,
    ATTITUDE_OMEGA_N,
    ATTITUDE_ZETA,
    DRAG,
    WIND_LEVELS,
    Bungee,
    Disturbance,
    Quadrotor,
    Sensor,
    VehicleParams,
    Wind,
)
from firmware_bridge.shared import (
    EARTH_RADIUS,
    SIH_HOME,
    bind_udp,
    euler_from_quaternion,
    parse_signing_key,
    quaternion_from_euler,
)

__all__ = [
    "Mode",
    "MockConfig",
    "MockVehicle",
    "FORCE_DISARM_MAGIC",
    "parse_address",
    "add_parsers",
    "cmd_mock_vehicle",
    "main",
]

log = logging.getLogger(__name__)

FORCE_DISARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4)."""

_EPS = 1e-9
#: Most simulated time [s] integrated in one pass of the real-time loop.
_MAX_SIM_STEP = 0.25
#: Wall-clock lag [s] beyond which the real-time clock stops catching up.
_MAX_LAG_S = 1.0
_SIGNING_EPOCH = 1420070400          # MAVLink signing timestamps count 10 us from 2015-01-01

_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
_TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
_DENIED = mavlink.MAV_RESULT_DENIED
_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED

#: CURRENT_MODE's rate [Hz] besides the report at once on a change: PX4 SIH sends it with each
#: publication of its vehicle status, about twice a second, whatever rate is asked.
CURRENT_MODE_HZ = 2.0
#: Home of the mock (HOME_POSITION): PX4 SIH's default location, where it boots.
HOME_LAT_LON_ALT = (47.397742, 8.545594, 488.0)

_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
               | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
_MANUAL_FLAGS = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED


class Mode(enum.Enum):
    """The PX4 flight modes the mock implements, as ``(main_mode, sub_mode)``."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)
    STABILIZED = (7, 0)

    @property
    def main_mode(self) -> int:
        """PX4 custom main mode."""
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        """PX4 custom sub mode (AUTO only)."""
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode in PX4's encoding: ``main << 16 | sub << 24``."""
        return (self.main_mode << 16) | (self.sub_mode << 24)

    @property
    def base_flags(self) -> int:
        """HEARTBEAT.base_mode flags of this mode (without SAFETY_ARMED)."""
        auto = self.main_mode in (4, 6)
        return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_AUTO_FLAGS if auto else _MANUAL_FLAGS)

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int = 0) -> "Mode | None":
        """The mode of a DO_SET_MODE request, or None if the mock does not implement it."""
        for m in cls:
            if m.main_mode == main_mode and (main_mode != 4 or m.sub_mode == sub_mode):
                return m
        return None


# -- configuration ------------------------------------------------------------------------------

def parse_address(text: str) -> tuple[str, int]:
    """Parse ``"host:port"`` into a loopback ``(host, port)`` pair.

    Parameters
    ----------
    text : str
        ``"127.0.0.1:14580"``; ``localhost`` is accepted and mapped to 127.0.0.1.

    Raises
    ------
    ValueError
        If the text is malformed, the port is out of range or the host is not loopback.
    """
    host, sep, port = str(text).rpartition(":")
    if not sep or not host:
        raise ValueError(f"address {text!r} is not of the form host:port")
    try:
        port_n = int(port)
    except ValueError:
        raise ValueError(f"address {text!r}: port {port!r} is not an integer") from None
    return _loopback((host, port_n))


def _loopback(addr) -> tuple[str, int]:
    host, port = addr
    host = "127.0.0.1" if host == "localhost" else str(host)
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"address {host!r} is not a loopback address; the mock talks to "
                         "loopback only")
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port {port} is out of range")
    return host, int(port)


@dataclass(frozen=True)
class MockConfig:
    """Everything the mocked vehicle can be told (frozen; ``dataclasses.replace`` for variants).

    Parameters
    ----------
    wind : str
        Fan setting of the wind test: ``"none"``, ``"small"``, ``"middle"``, ``"large"``.
    bungee : bool
        Attach the resistance band of the bungee test (anchor at the origin).
    bungee_k, bungee_l, bungee_weight_accel : float
        Band stiffness k_c [N/m], nominal length l_c [m], weight as an acceleration [m/s^2].
    mass, g, hover_throttle, thrust_model_factor : float
        Vehicle parameters, see :class:`firmware_bridge.mock.physics.VehicleParams`. The default
        hover throttle is PX4 SIH's measured 0.49 (``apc identify``), which is also the
        bridge's default thrust model.
    attitude_omega_n, attitude_zeta, attitude_delay, drag : float
        The attitude loop (default: PX4 SIH's, identified) and the linear drag.
    listen, target : tuple of (str, int)
        Address the mock binds (port 0 picks a free port) and the address it sends to.
    reply_to_sender : bool
        Also send to every address valid MAVLink came from.
    position_rate_hz, attitude_rate_hz, status_rate_hz : float
        Default rates of LOCAL_POSITION_NED, ATTITUDE and of the 1 Hz status messages
        (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE); 0 disables a stream.
    speed_factor : float
        Simulated seconds per wall-clock second (real-time mode).
    lockstep : bool
        Advance time by ``lockstep_dt`` per SET_ATTITUDE_TARGET instead of by the clock.
    noise_pos_std, noise_vel_std, noise_att_std : float
        Gaussian noise on reported position [m], velocity [m/s], attitude [rad].
    seed : int
        Seed of the noise generator.
    signing_key : bytes or None
        32-byte MAVLink 2 signing key: sign everything sent, drop unsigned/badly signed input.
    initial_position : tuple of float
        Start position (NED) [m]; (0, 0, 0) is on the ground below the bungee anchor.
    ready_after_s : float
        Simulated time after which the prearm checks pass.
    offboard_loss_s, failsafe_hold_s : float
        No setpoint for ``offboard_loss_s`` -> hold; ``failsafe_hold_s`` later -> land.
    land_speed, takeoff_speed, takeoff_altitude : float
        AUTO.LAND descent rate, AUTO.TAKEOFF climb rate [m/s] and target altitude [m].
    disarm_after_land_s : float
        Auto-disarm this long after a landing (outside AUTO.LAND, which disarms at once).
    physics_dt, control_dt : float
        Internal integration step and autopilot logic period [s].
    record_period_s : float
        Period of the ground-truth recording [s] (0: every control tick).
    """

    wind: str = "none"
    bungee: bool = False
    bungee_k: float = 17.45
    bungee_l: float = 1.7
    bungee_weight_accel: float = 0.1
    mass: float = 1.87
    g: float = 9.8
    hover_throttle: float = 0.49
    thrust_model_factor: float = 0.0
    attitude_omega_n: float = ATTITUDE_OMEGA_N
    attitude_zeta: float = ATTITUDE_ZETA
    attitude_delay: float = ATTITUDE_DELAY
    drag: float = DRAG
    listen: tuple[str, int] = ("127.0.0.1", 14580)
    target: tuple[str, int] = ("127.0.0.1", 14540)
    reply_to_sender: bool = True
    system_id: int = 1
    component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    position_rate_hz: float = 30.0
    attitude_rate_hz: float = 100.0
    status_rate_hz: float = 1.0
    speed_factor: float = 1.0
    lockstep: bool = False
    lockstep_dt: float = 1.0 / 30.0
    noise_pos_std: float = 0.0
    noise_vel_std: float = 0.0
    noise_att_std: float = 0.0
    seed: int = 0
    signing_key: bytes | None = None
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ready_after_s: float = 1.0
    offboard_loss_s: float = 1.0
    failsafe_hold_s: float = 2.0
    land_speed: float = 0.5
    takeoff_speed: float = 1.0
    takeoff_altitude: float = 2.5
    disarm_after_land_s: float = 2.0
    physics_dt: float = 0.002
    control_dt: float = 0.01
    record_period_s: float = 0.01

    def __post_init__(self):
        object.__setattr__(self, "listen", _loopback(self.listen))
        object.__setattr__(self, "target", _loopback(self.target))
        object.__setattr__(self, "signing_key", parse_signing_key(self.signing_key))
        object.__setattr__(self, "initial_position", tuple(float(c) for c in self.initial_position))
        if self.wind not in WIND_LEVELS:
            raise ValueError(f"wind must be one of {sorted(WIND_LEVELS)}, got {self.wind!r}")
        positive = ("speed_factor", "lockstep_dt", "physics_dt", "control_dt", "offboard_loss_s",
                    "land_speed", "takeoff_speed", "takeoff_altitude")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("position_rate_hz", "attitude_rate_hz", "status_rate_hz", "ready_after_s",
                     "failsafe_hold_s", "disarm_after_land_s", "record_period_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not (1 <= self.system_id <= 255 and 0 <= self.component_id <= 255):
            raise ValueError("system_id must lie in 1..255 and component_id in 0..255")
        # The physics parameter classes check the rest.
        self.vehicle_params()
        self.disturbance()

    def vehicle_params(self) -> VehicleParams:
        """The physical parameters as :class:`~firmware_bridge.mock.physics.VehicleParams`."""
        return VehicleParams(self.mass, self.g, self.hover_throttle, self.thrust_model_factor,
                             self.attitude_omega_n, self.attitude_zeta, self.attitude_delay,
                             drag=self.drag)

    def disturbance(self) -> Disturbance:
        """The configured wind and bungee as :class:`~firmware_bridge.mock.physics.Disturbance`."""
        bungee = Bungee(self.bungee_k, self.bungee_l, weight_accel=self.bungee_weight_accel)
        return Disturbance(Wind(self.wind), bungee if self.bungee else None)

    def describe(self) -> dict:
        """JSON-friendly view (the signing key is not included)."""
        d = asdict(self)
        d["signing_key"] = self.signing_key is not None
        return d


# -- message streams ----------------------------------------------------------------------------

@dataclass
class _Stream:
    """One periodic message: its default and current interval (None = off) and next due time."""

    msg_id: int
    default: float | None
    interval: float | None = None
    next_due: float = 0.0

    def __post_init__(self):
        self.interval = self.default


def _interval(rate_hz: float) -> float | None:
    return 1.0 / rate_hz if rate_hz > 0 else None


class _UdpLink:
    """A UDP socket that MAVLink writes into: sends to the target and to known senders."""

    def __init__(self, listen, target, reply_to_sender: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bind_udp(self.sock, listen, "--listen")
        self.sock.setblocking(False)
        self.target = target
        self.reply_to_sender = reply_to_sender
        self.peers: list[tuple[str, int]] = []
        self.sent = 0
        self.send_errors = 0

    def add_peer(self, addr) -> None:
        if self.reply_to_sender and addr != self.target and addr not in self.peers:
            self.peers = (self.peers + [addr])[-8:]

    def write(self, buf: bytes) -> None:
        for addr in [self.target] + self.peers:
            try:
                self.sock.sendto(buf, addr)
                self.sent += 1
            except OSError:
                self.send_errors += 1

    def close(self) -> None:
        self.sock.close()


# -- the vehicle --------------------------------------------------------------------------------

class MockVehicle:
    """The mocked PX4 vehicle: MAVLink endpoint, autopilot state machine and physics.

    Parameters
    ----------
    config : MockConfig
        Configuration; the socket is bound at construction.

    Notes
    -----
    Use it from a test in a thread::

        vehicle = MockVehicle(MockConfig(listen=("127.0.0.1", 0), target=client_addr))
        stop = threading.Event()
        threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True).start()
        ...
        stop.set(); vehicle.close()

    or drive it by hand with :meth:`poll` (handle pending datagrams) and :meth:`step`
    (advance simulated time). All public methods are thread-safe.
    """

    def __init__(self, config: MockConfig | None = None):
        self.config = cfg = config or MockConfig()
        self.quad = Quadrotor(cfg.vehicle_params(), cfg.disturbance(), cfg.initial_position,
                              cfg.physics_dt)
        self.sensor = Sensor(cfg.noise_pos_std, cfg.noise_vel_std, cfg.noise_att_std, cfg.seed)
        self._lock = threading.RLock()
        self._link = _UdpLink(cfg.listen, cfg.target, cfg.reply_to_sender)
        self.mav = mavlink.MAVLink(self._link, srcSystem=cfg.system_id,
                                   srcComponent=cfg.component_id)
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            self.mav.signing.secret_key = cfg.signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.allow_unsigned_callback = None
            since_epoch = max(time.time(), _SIGNING_EPOCH) - _SIGNING_EPOCH
            self.mav.signing.timestamp = int(since_epoch * 1e5)     # MAVLink's 10 µs units
        self.stats = dict(datagrams=0, messages=0, garbage=0, rejected_signature=0, ignored=0,
                          setpoints=0, invalid_setpoints=0, commands=0, handler_errors=0)
        status = _interval(cfg.status_rate_hz)
        self._streams = {s.msg_id: s for s in (
            _Stream(mavlink.MAVLINK_MSG_ID_HEARTBEAT, status),
            _Stream(mavlink.MAVLINK_MSG_ID_SYS_STATUS, status),
            _Stream(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, status),
            _Stream(mavlink.MAVLINK_MSG_ID_HOME_POSITION, status),
            _Stream(mavlink.MAVLINK_MSG_ID_CURRENT_MODE, _interval(CURRENT_MODE_HZ)),
            _Stream(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _interval(cfg.position_rate_hz)),
            _Stream(mavlink.MAVLINK_MSG_ID_ATTITUDE, _interval(cfg.attitude_rate_hz)),
            _Stream(mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, None),     # off until asked
        )}
        self._senders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home_position,
            mavlink.MAVLINK_MSG_ID_CURRENT_MODE: self._send_current_mode,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: self._send_ground_truth,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
        }
        # autopilot state
        self.mode = Mode.AUTO_LOITER                  # PX4 SIH boots in HOLD (AUTO.LOITER)
        self.armed = False
        self.failsafe = False
        self._failsafe_since = 0.0
        self._hold_target = self.quad.p.copy()
        self._hold_yaw = 0.0
        self._landed_timer = 1.0 if self.quad.contact else 0.0
        self.landed = self.quad.contact
        self._taken_off = False
        # offboard setpoint stream
        self._sp_att = np.zeros(3)
        self._sp_throttle = 0.0
        self._sp_last: float | None = None
        self._sp_wall_last = -math.inf
        # clocks and recording
        self._wall0 = time.monotonic()
        self._sim0 = 0.0
        self._closed = False
        self._record: list[tuple] = []
        self._next_record = 0.0

    # -- public API ---------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) of the mock."""
        return self._link.sock.getsockname()

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.quad.t

    @property
    def ready(self) -> bool:
        """True once the prearm checks pass."""
        return self.t >= self.config.ready_after_s - _EPS

    def snapshot(self) -> dict:
        """A consistent copy of the ground truth and the autopilot state."""
        with self._lock:
            q = self.quad
            return dict(t=q.t, p=q.p.copy(), v=q.v.copy(), att=q.att.copy(), throttle=q.throttle,
                        a_dist=q.disturbance_acceleration(), mode=self.mode.name,
                        custom_mode=self.mode.custom_mode, armed=self.armed, landed=self.landed,
                        contact=q.contact, failsafe=self.failsafe, last_setpoint=self._sp_last,
                        stats=dict(self.stats, sent=self._link.sent))

    def poll(self, timeout: float = 0.0) -> int:
        """Handle the datagrams that are pending, waiting up to ``timeout`` s for the first.

        Returns
        -------
        int
            Number of datagrams handled.
        """
        if self._closed:
            return 0
        try:
            readable, _, _ = select.select([self._link.sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return 0
        if not readable:
            return 0
        handled = 0
        while handled < 256:
            try:
                data, addr = self._link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            with self._lock:
                if not self.config.lockstep:
                    self._advance_to(self._sim_now())
                self._on_datagram(data, addr)
            handled += 1
        return handled

    def step(self, dt: float | None = None) -> None:
        """Advance simulated time by ``dt`` (default ``lockstep_dt``), sending what falls due.

        In lockstep LOCAL_POSITION_NED is sent at least once per step (unless its rate was
        set below the step rate or it is disabled).
        """
        dt = self.config.lockstep_dt if dt is None else float(dt)
        with self._lock:
            t_end = self.t + dt
            sent = self._advance_to(t_end)
            lpn = self._streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
            if (lpn.msg_id not in sent and lpn.interval is not None
                    and lpn.interval <= dt + _EPS):
                self._send_local_position()
                lpn.next_due = self.t + lpn.interval

    def serve_forever(self, stop_event: threading.Event | None = None,
                      duration: float | None = None) -> None:
        """Run until ``stop_event`` is set (or ``duration`` wall-clock seconds have passed).

        Parameters
        ----------
        stop_event : threading.Event, optional
            Set it from another thread (or a signal handler) to stop; it is looked at every
            50 ms at most (each socket wait and each catch-up of the clock is that short).
        duration : float, optional
            Stop after this many wall-clock seconds.
        """
        stop_event = stop_event or threading.Event()
        start = time.monotonic()
        with self._lock:
            self._wall0, self._sim0 = start, self.t
        last_announce = -math.inf
        while not stop_event.is_set() and not self._closed:
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if self.config.lockstep:
                if now - self._sp_wall_last >= 1.0 and now - last_announce >= 1.0:
                    with self._lock:
                        self._announce()
                    last_announce = now
                self.poll(0.05)
            else:
                with self._lock:
                    # Behind by more than _MAX_SIM_STEP: catch up in chunks for at most
                    # 50 ms of wall time per pass, so the socket is still polled and
                    # --duration and the stop event are honoured. More than _MAX_LAG_S of
                    # wall time behind (a speed factor beyond what the machine integrates),
                    # the clock gives up catching up and goes on from the present state.
                    target = self._sim_now()
                    if target - self.t <= _MAX_SIM_STEP:
                        self._advance_to(target)
                        wait = (self._next_due() - self.t) / self.config.speed_factor
                    else:
                        budget = time.monotonic() + 0.05
                        while self.t < target - _EPS and time.monotonic() < budget:
                            self._advance_to(min(target, self.t + _MAX_SIM_STEP))
                        if (target - self.t) / self.config.speed_factor > _MAX_LAG_S:
                            self._sim0, self._wall0 = self.t, time.monotonic()
                        wait = 0.0
                self.poll(min(max(wait, 0.0), 0.02))

    def close(self) -> None:
        """Close the socket (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._link.close()

    def __enter__(self) -> "MockVehicle":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def trajectory(self) -> dict[str, np.ndarray]:
        """The recorded ground truth as arrays (one row per record tick)."""
        with self._lock:
            rows = list(self._record)
        if not rows:
            rows = [self._record_row()]
        cols = list(zip(*rows))
        out = {k: np.asarray(c) for k, c in zip(
            ("t", "p", "v", "att", "att_cmd", "throttle", "a_dist", "custom_mode", "armed",
             "landed"), cols)}
        out["mode"] = np.array([Mode.from_px4((c >> 16) & 0xFF, (c >> 24) & 0xFF).name
                                for c in out["custom_mode"]])
        return out

    def save_record(self, path) -> None:
        """Save :meth:`trajectory` and the configuration to an ``.npz`` file."""
        np.savez(path, config=json.dumps(self.config.describe()), **self.trajectory())

    # -- clock and scheduling -----------------------------------------------------------------
    def _sim_now(self) -> float:
        return self._sim0 + (time.monotonic() - self._wall0) * self.config.speed_factor

    def _next_due(self) -> float:
        dues = [s.next_due for s in self._streams.values() if s.interval is not None]
        return min(dues, default=self.t + 0.02)

    def _advance_to(self, t_end: float) -> set[int]:
        """Integrate to ``t_end``, sending each stream at its due times; returns ids sent."""
        sent: set[int] = set()
        while True:
            due = self._next_due()
            if due > t_end + _EPS:
                break
            self._integrate_to(max(due, self.t))
            for s in self._streams.values():
                if s.interval is not None and s.next_due <= self.t + _EPS:
                    self._senders[s.msg_id]()
                    sent.add(s.msg_id)
                    s.next_due += s.interval
                    if s.next_due <= self.t + _EPS:
                        s.next_due = self.t + s.interval
        self._integrate_to(t_end)
        return sent

    def _integrate_to(self, t_end: float) -> None:
        while self.t < t_end - _EPS:
            self._tick(min(self.config.control_dt, t_end - self.t))
        if t_end > self.quad.t:
            self.quad.t = t_end

    def _tick(self, h: float) -> None:
        """One autopilot period: mode logic, commands, physics, land detector, recording."""
        self._update_modes()
        self.quad.set_command(*self._commands())
        self.quad.step(h)
        self._update_landed(h)
        if self.t >= self._next_record - _EPS:
            self._record.append(self._record_row())
            self._next_record = self.t + self.config.record_period_s

    def _record_row(self) -> tuple:
        q = self.quad
        return (q.t, q.p.copy(), q.v.copy(), q.att.copy(), q.att_cmd.copy(), q.throttle,
                q.disturbance_acceleration(), self.mode.custom_mode, self.armed, self.landed)

    # -- autopilot state machine --------------------------------------------------------------
    def _offboard_signal_ok(self) -> bool:
        """A setpoint within the last ``offboard_loss_s`` (PX4: COM_OF_LOSS_T)."""
        return (self._sp_last is not None
                and self.t - self._sp_last <= self.config.offboard_loss_s + _EPS)

    def _set_mode(self, mode: Mode, reason: str, failsafe: bool = False) -> None:
        changed = mode is not self.mode
        if changed:
            log.info("t=%.3f mode %s -> %s (%s)", self.t, self.mode.name, mode.name, reason)
        self.mode = mode
        if changed and self._streams[mavlink.MAVLINK_MSG_ID_CURRENT_MODE].interval is not None:
            self._send_current_mode()                     # as PX4: at once on a change
        self.failsafe = failsafe
        self._failsafe_since = self.t
        self._hold_target = self.quad.p.copy()
        self._hold_yaw = float(self.quad.att[2])
        if mode is Mode.AUTO_TAKEOFF:
            self._hold_target[2] = -self.config.takeoff_altitude

    def _update_modes(self) -> None:
        """Failsafes and automatic transitions, evaluated every autopilot period."""
        cfg = self.config
        if self.mode is Mode.OFFBOARD and (self._sp_last is None
                                           or self.t - self._sp_last > cfg.offboard_loss_s + _EPS):
            self._set_mode(Mode.AUTO_LOITER, "offboard lost: hold", failsafe=True)
        elif (self.failsafe and self.mode is Mode.AUTO_LOITER and self.armed
              and self.t - self._failsafe_since >= cfg.failsafe_hold_s - _EPS):
            self._set_mode(Mode.AUTO_LAND, "offboard lost: land", failsafe=True)
        elif self.mode is Mode.AUTO_TAKEOFF and self.quad.altitude >= cfg.takeoff_altitude - 0.05:
            self._set_mode(Mode.AUTO_LOITER, "takeoff altitude reached")
        if self.armed and self.landed and (
                self.mode is Mode.AUTO_LAND
                or (self._taken_off and self._landed_timer >= 1.0 + cfg.disarm_after_land_s)):
            self._disarm("landed")

    def _update_landed(self, h: float) -> None:
        q = self.quad
        low_thrust = q.altitude < 0.1 and q.thrust < 0.1 * q.params.mass * q.params.g
        self._landed_timer = self._landed_timer + h if (q.contact or low_thrust) else 0.0
        landed = self._landed_timer >= 1.0 - _EPS
        if self.landed and not landed and self.armed:
            self._taken_off = True
        self.landed = landed

    def _disarm(self, reason: str) -> None:
        log.info("t=%.3f disarmed (%s)", self.t, reason)
        self.armed = False
        self._taken_off = False

    def _landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Mode.AUTO_LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        climbing = self.quad.v[2] < -0.05 and self.quad.altitude < 0.3
        if self.mode is Mode.AUTO_TAKEOFF or (self.armed and climbing):
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR

    # -- inner commands -----------------------------------------------------------------------
    def _commands(self) -> tuple[float, float, float, float]:
        """(roll, pitch, yaw, throttle) for the attitude loop in the current mode."""
        yaw = float(self.quad.att[2])
        if not self.armed:
            return 0.0, 0.0, yaw, 0.0
        if self.mode is Mode.OFFBOARD:
            return (*self._sp_att, self._sp_throttle)
        if self.mode is Mode.AUTO_LAND:
            return self._hold_command(vz_ref=self.config.land_speed)
        if self.mode is Mode.AUTO_TAKEOFF:
            return self._hold_command(vz_ref=-self.config.takeoff_speed)
        if self.landed:
            return 0.0, 0.0, yaw, 0.0          # armed on the ground in a hold mode: idle
        return self._hold_command()

    def _hold_command(self, vz_ref: float | None = None) -> tuple[float, float, float, float]:
        """A PD position hold (or vertical-speed hold) through the attitude loop."""
        q, prm = self.quad, self.quad.params
        e = self._hold_target - q.p
        a = np.empty(3)
        a[:2] = np.clip(1.2 * e[:2] - 1.8 * q.v[:2], -3.0, 3.0)
        a[2] = 2.0 * e[2] - 2.4 * q.v[2] if vz_ref is None else 2.0 * (vz_ref - q.v[2])
        a[2] = min(3.0, max(-3.0, a[2]))
        f = prm.g * np.array([0.0, 0.0, 1.0]) - a       # wanted (T/m) R e3
        cy, sy = math.cos(self._hold_yaw), math.sin(self._hold_yaw)
        bx, by = cy * f[0] + sy * f[1], -sy * f[0] + cy * f[1]
        roll = math.atan2(-by, math.hypot(bx, f[2]))
        pitch = math.atan2(bx, f[2])
        roll, pitch = (min(0.35, max(-0.35, x)) for x in (roll, pitch))
        thrust = prm.mass * f[2] / (math.cos(roll) * math.cos(pitch))
        throttle = min(0.9, prm.throttle_for(thrust))
        return roll, pitch, self._hold_yaw, throttle

    # -- receiving ----------------------------------------------------------------------------
    def _on_datagram(self, data: bytes, addr) -> None:
        self.stats["datagrams"] += 1
        msgs, garbage = parse_datagram(self.mav, data)
        self.stats["garbage"] += garbage
        for msg in msgs:
            if isinstance(msg, mavlink.MAVLink_bad_data):
                key = "rejected_signature" if "signature" in str(msg.reason).lower() else "garbage"
                self.stats[key] += 1
                continue
            self.stats["messages"] += 1
            self._link.add_peer(addr)
            try:
                self._dispatch(msg)
            except Exception:                             # noqa: BLE001
                self.stats["handler_errors"] += 1
                log.exception("error handling %s", msg.get_type())

    def _for_us(self, target_system: int, target_component: int) -> bool:
        ok = (target_system in (0, self.config.system_id)
              and target_component in (0, self.config.component_id))
        if not ok:
            self.stats["ignored"] += 1
        return ok

    def _dispatch(self, msg) -> None:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            if self._for_us(msg.target_system, msg.target_component):
                self._on_setpoint(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            if self._for_us(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                          msg.param7)
                self._on_command(msg, msg.command, params)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_INT:
            if self._for_us(msg.target_system, msg.target_component):
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
                self._on_command(msg, msg.command, params)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_MODE:
            if self._for_us(msg.target_system, 0):
                main_mode, sub_mode = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
                result = self._cmd_set_mode((msg.base_mode, main_mode, sub_mode))
                self._ack(msg, mavlink.MAV_CMD_DO_SET_MODE, result)

    def _on_setpoint(self, msg) -> None:
        """SET_ATTITUDE_TARGET: store the setpoint, refresh proof of life, step in lockstep."""
        mask = msg.type_mask
        att = self._sp_att
        if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            try:
                att = np.array(euler_from_quaternion(msg.q))
            except ValueError:
                self.stats["invalid_setpoints"] += 1
                return
        throttle = self._sp_throttle
        if not mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            if not math.isfinite(msg.thrust):
                self.stats["invalid_setpoints"] += 1
                return
            throttle = min(1.0, max(0.0, float(msg.thrust)))
        self._sp_att, self._sp_throttle, self._sp_last = att, throttle, self.t
        self._sp_wall_last = time.monotonic()
        self.stats["setpoints"] += 1
        if self.config.lockstep:
            self.step()

    # -- commands -----------------------------------------------------------------------------
    def _ack(self, msg, command: int, result: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(),
                                  msg.get_srcComponent())

    def _on_command(self, msg, command: int, params: tuple) -> None:
        self.stats["commands"] += 1
        handlers = {
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink.MAV_CMD_NAV_TAKEOFF: lambda p: self._cmd_set_mode((1, 4, 2)),
            mavlink.MAV_CMD_NAV_LAND: lambda p: self._cmd_set_mode((1, 4, 6)),
        }
        handler = handlers.get(command)
        params = _used_params(command, params)
        if handler is None:
            result = _UNSUPPORTED
        elif params is None:
            result = _DENIED
        else:
            result = handler(params)
        self._ack(msg, command, result)

    def _cmd_set_mode(self, params) -> int:
        base_mode, main_mode, sub_mode = int(params[0]), int(params[1]), int(params[2])
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return _UNSUPPORTED                           # only PX4 custom modes are understood
        mode = Mode.from_px4(main_mode, sub_mode)
        if mode is None:
            return _DENIED
        if mode is Mode.OFFBOARD and not self._offboard_signal_ok():
            log.info("t=%.3f OFFBOARD refused: no setpoint stream", self.t)
            return _TEMP_REJECTED
        if mode is not self.mode or self.failsafe:
            self._set_mode(mode, "commanded")
        return _ACCEPTED

    def _cmd_arm_disarm(self, params) -> int:
        action, forced = round(params[0]), round(params[1]) == FORCE_DISARM_MAGIC
        if action == 1:
            if self.armed:
                return _ACCEPTED
            if not self.ready or (self.mode is Mode.OFFBOARD and not self._offboard_signal_ok()):
                return _TEMP_REJECTED
            self.armed, self._taken_off = True, False
            log.info("t=%.3f armed", self.t)
            return _ACCEPTED
        if action == 0:
            if not self.armed:
                return _ACCEPTED
            if not self.landed and not forced:
                log.info("t=%.3f disarm refused: not landed", self.t)
                return _TEMP_REJECTED
            self._disarm("forced" if forced else "commanded")
            return _ACCEPTED
        return _DENIED

    def _cmd_set_message_interval(self, params) -> int:
        stream = self._streams.get(int(params[0]))
        if stream is None:
            return _UNSUPPORTED
        us = params[1]
        if us == -1:
            stream.interval = None
        elif us == 0:
            stream.interval = stream.default
        elif us > 0:
            stream.interval = max(us, 1000.0) * 1e-6
        else:
            return _DENIED
        stream.next_due = self.t
        return _ACCEPTED

    def _cmd_get_message_interval(self, params) -> int:
        stream = self._streams.get(int(params[0]))
        if stream is None:
            self.mav.message_interval_send(int(params[0]), 0)
            return _ACCEPTED
        us = -1 if stream.interval is None else int(round(stream.interval * 1e6))
        self.mav.message_interval_send(stream.msg_id, us)
        return _ACCEPTED

    def _cmd_request_message(self, params) -> int:
        sender = self._senders.get(int(params[0]))
        if sender is None:
            return _UNSUPPORTED
        sender()
        return _ACCEPTED

    def _cmd_request_capabilities(self, params) -> int:
        self._send_autopilot_version()
        return _ACCEPTED

    # -- sending ------------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        return int(round(self.t * 1000.0)) & 0xFFFFFFFF

    def _announce(self) -> None:
        """Send every status and state message once (lockstep discovery)."""
        for msg_id, stream in self._streams.items():
            if stream.interval is not None:
                self._senders[msg_id]()

    def _send_heartbeat(self) -> None:
        base = self.mode.base_flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        state = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                self.mode.custom_mode, state)

    def _send_current_mode(self) -> None:
        self.mav.current_mode_send(0, self.mode.custom_mode, self.mode.custom_mode)

    def _send_sys_status(self) -> None:
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
                   | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                   | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                   | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        # Like PX4 (SYS_STATUS.hpp): the pre-arm bit lives in the health field only.
        health = sensors | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if self.ready else 0)
        self.mav.sys_status_send(sensors, sensors, health, 200, 16200, -1, 100, 0, 0, 0, 0, 0, 0)

    def _send_home_position(self) -> None:
        """Where the vehicle booted (PX4 sends it once its position is valid: here, ready)."""
        if not self.ready:
            return
        lat, lon, alt = HOME_LAT_LON_ALT
        x, y, z = self.config.initial_position
        self.mav.home_position_send(int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), x, y, z,
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                    int(self.t * 1e6))

    def _send_extended_sys_state(self) -> None:
        self.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _send_local_position(self) -> None:
        m = self.quad.measure(self.sensor)
        self.mav.local_position_ned_send(self._time_boot_ms(), *(float(c) for c in m.p),
                                         *(float(c) for c in m.v))

    def _send_attitude(self) -> None:
        m = self.quad.measure(self.sensor)
        self.mav.attitude_send(self._time_boot_ms(), *(float(c) for c in m.att),
                               *(float(c) for c in m.rates))

    def _send_ground_truth(self) -> None:
        """The true state as PX4 SIH streams it: HIL_STATE_QUATERNION with the position in
        integers (1e-7° about SIH's home, mm), the velocity in cm/s and time_usec 0."""
        q = self.quad
        lat0, lon0, alt0 = SIH_HOME
        lat = lat0 + math.degrees(q.p[0] / EARTH_RADIUS)
        lon = lon0 + math.degrees(q.p[1] / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        att = quaternion_from_euler(*(float(a) for a in q.att))
        v = np.clip(np.round(q.v * 100.0), -32767, 32767).astype(int)
        self.mav.hil_state_quaternion_send(
            0, [float(c) for c in att], float(q.att_rate[0]), float(q.att_rate[1]), 0.0,
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((alt0 - q.p[2]) * 1e3)),
            int(v[0]), int(v[1]), int(v[2]), 0, 0, 0, 0, 0)

    def _send_autopilot_version(self) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        self.mav.autopilot_version_send(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)


#: The parameters (0-based) each command needs; the others may be NaN ("unused").
_NEEDED_PARAMS = {
    mavlink.MAV_CMD_DO_SET_MODE: (0, 1), mavlink.MAV_CMD_COMPONENT_ARM_DISARM: (0,),
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1), mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: (0,),
    mavlink.MAV_CMD_REQUEST_MESSAGE: (0,),
}


def _used_params(command: int, params: tuple) -> tuple | None:
    """The parameters with each NaN the command does not need read as 0, or None (DENIED)
    when a needed one is NaN or any one is infinite."""
    needed = _NEEDED_PARAMS.get(command, ())
    out = []
    for i, p in enumerate(params):
        p = float(p)
        if math.isinf(p) or (math.isnan(p) and i in needed):
            return None
        out.append(0.0 if math.isnan(p) else p)
    return tuple(out)


# -- command line -------------------------------------------------------------------------------

def _noise(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 3 or not all(math.isfinite(v) and 0 <= v <= 100 for v in parts):
        raise argparse.ArgumentTypeError(f"not POS[,VEL[,ATT]] (got {text!r}, want "
                                         "1 to 3 finite std devs in [0, 100], e.g. 0.01,0.02)")
    pos = parts[0]
    vel = parts[1] if len(parts) > 1 else pos
    att = parts[2] if len(parts) > 2 else pos / 10.0
    return pos, vel, att


def _address(text: str) -> tuple[str, int]:
    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_DESCRIPTION = "Mocked PX4 quadrotor speaking MAVLink 2 over UDP (loopback only)."


def _parser() -> argparse.ArgumentParser:
    from apc_codegen.validate import OneLineArgumentParser
    p = OneLineArgumentParser(prog="python -m firmware_bridge.mock.vehicle",
                              description=_DESCRIPTION)
    _add_arguments(p)
    return p


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``mock-vehicle`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("mock-vehicle", help="run the mocked PX4-like vehicle on UDP",
                              description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=cmd_mock_vehicle)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--wind", choices=sorted(WIND_LEVELS, key=WIND_LEVELS.get), default="none",
                   help="desk-fan setting of the wind test (default: none)")
    p.add_argument("--bungee", action="store_true", help="attach the bungee (anchor at the origin)")
    p.add_argument("--bungee-k", type=float, default=MockConfig.bungee_k, help="k_c [N/m]")
    p.add_argument("--bungee-l", type=float, default=MockConfig.bungee_l, help="l_c [m]")
    p.add_argument("--hover-throttle", type=float, default=MockConfig.hover_throttle)
    p.add_argument("--listen", type=_address, default="127.0.0.1:14580", help="bind address")
    p.add_argument("--target", type=_address, default="127.0.0.1:14540", help="send address")
    p.add_argument("--speed-factor", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (real-time mode)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance 1/30 s per SET_ATTITUDE_TARGET instead of by the clock")
    p.add_argument("--noise", type=_noise, default=(0.0, 0.0, 0.0), metavar="POS[,VEL[,ATT]]",
                   help="sensor noise std devs [m, m/s, rad] (VEL defaults to POS, ATT to POS/10)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--signing-key", default=None,
                   help="MAVLink 2 signing key: 64 hex digits or a passphrase (sha256)")
    p.add_argument("--position", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="initial NED position [m]")
    p.add_argument("--record", default=None, metavar="FILE.npz",
                   help="save the ground-truth trajectory here on exit")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many wall-clock seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="log mode changes")


def main(argv=None) -> int:
    """Run the mocked vehicle until Ctrl-C / SIGTERM (or ``--duration``).

    Returns
    -------
    int
        Process exit status.
    """
    return cmd_mock_vehicle(_parser().parse_args(argv))


def _check_args(args) -> Path | None:
    """Flags the configuration does not check itself; returns the file --record writes.

    Raises ValueError with a one-line ``--flag: what (got X, want Y)``.
    """
    def finite(flag, values, lo=None, hi=None, lo_open=False):
        for v in values:
            if not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) \
                    or (hi is not None and v > hi):
                rng = f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, " \
                      f"{hi if hi is not None else 'inf'}]"
                raise ValueError(f"{flag}: out of range (got {v:g}, want a finite number in "
                                 f"{rng})")
    finite("--position", args.position, -1e4, 1e4)
    finite("--speed-factor", [args.speed_factor], 0.0, None, lo_open=True)
    finite("--bungee-k", [args.bungee_k], 0.0, 1e4)
    finite("--bungee-l", [args.bungee_l], 0.0, 1e3)
    finite("--hover-throttle", [args.hover_throttle], 0.0, 1.0, lo_open=True)
    if args.duration is not None:
        finite("--duration", [args.duration], 0.0, None, lo_open=True)
    if not 0 <= args.seed < 2**63:
        raise ValueError(f"--seed: out of range (got {args.seed}, want 0 <= seed < 2**63)")
    if not args.record:
        return None
    from apc_codegen.errors import ApcError
    from apc_codegen.validate import check_out_file
    try:                               # numpy appends .npz to a name without it
        return check_out_file(args.record, "--record", ".npz")
    except ApcError as exc:
        raise ValueError(str(exc)) from None


def _on_signals(handler) -> dict:
    """Route SIGINT and SIGTERM to ``handler``; returns the handlers they had (none outside
    the main thread). SIGINT is set explicitly: a shell starts a background job with SIGINT
    ignored, and Python keeps an ignored SIGINT, so Ctrl-C (or ``kill -INT``) would do nothing.
    The serving loop checks the stop event at least every 50 ms."""
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:                               # not in the main thread
            break
    return previous


def cmd_mock_vehicle(args) -> int:
    """``apc mock-vehicle``: run until Ctrl-C / SIGTERM (or ``--duration``); exit status."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s mock_vehicle %(message)s")
    try:
        record = _check_args(args)
        listen = args.listen if isinstance(args.listen, tuple) else parse_address(args.listen)
        target = args.target if isinstance(args.target, tuple) else parse_address(args.target)
        pos_std, vel_std, att_std = args.noise
        config = MockConfig(wind=args.wind, bungee=args.bungee, bungee_k=args.bungee_k,
                            bungee_l=args.bungee_l, hover_throttle=args.hover_throttle,
                            listen=listen, target=target, speed_factor=args.speed_factor,
                            lockstep=args.lockstep, noise_pos_std=pos_std, noise_vel_std=vel_std,
                            noise_att_std=att_std, seed=args.seed, signing_key=args.signing_key,
                            initial_position=tuple(args.position))
        vehicle = MockVehicle(config)
    except (ValueError, OSError) as exc:
        print(f"mock vehicle: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()

    previous = _on_signals(_stop)
    print(f"mock vehicle: listening on {vehicle.address[0]}:{vehicle.address[1]}, sending to "
          f"{config.target[0]}:{config.target[1]} ({'lockstep' if config.lockstep else 'real time'}"
          f", wind {config.wind}, bungee {'on' if config.bungee else 'off'})", file=sys.stderr)
    try:
        vehicle.serve_forever(stop, duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        vehicle.close()
        if record is not None:
            try:
                record.parent.mkdir(parents=True, exist_ok=True)
                vehicle.save_record(record)
            except OSError as exc:
                print(f"mock vehicle: error: --record: cannot write {record} "
                      f"({exc.strerror or exc})", file=sys.stderr)
                return 2
            print(f"mock vehicle: trajectory saved to {record}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
