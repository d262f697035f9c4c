"""The mocked vehicle's configuration (:class:`MockConfig`) and its loopback addresses."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import (
    parse_host_port,
    parse_signing_key,
)
from firmware_bridge.mock.physics import (
    ATTITUDE_DELAY,
    ATTITUDE_OMEGA_N,
    ATTITUDE_ZETA,
    DRAG,
    WIND_LEVELS,
    Bungee,
    Disturbance,
    VehicleParams,
    Wind,
)

__all__ = ["MockConfig", "parse_address"]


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
    return _loopback((host, port))


def _loopback(addr) -> tuple[str, int]:
    host, port = addr
    return parse_host_port(host, port, f"address {host}:{port}",
                           remote_hint="the mock talks to loopback only")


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
