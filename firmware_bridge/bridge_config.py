"""A flight's configuration: every setting of the bridge, checked when it is made.

:class:`BridgeConfig` is frozen; the command line (:mod:`.bridge_cli`) fills it from its
arguments, tests and tools build it directly.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.controllers import CONTROLLER_KINDS
from firmware_bridge.conventions import parse_signing_key
from firmware_bridge.link import PIN_S, Endpoint
from firmware_bridge.mocap import MocapSpec
from firmware_bridge.serial_link import SerialEndpoint, is_serial

__all__ = ["BridgeConfig", "STATE_SOURCES", "add_controller_folder"]

#: Where the state's position and velocity can come from (BridgeConfig.state_source).
STATE_SOURCES = ("auto", "mocap", "autopilot")



@dataclass(frozen=True)
class BridgeConfig:
    """Everything a flight is configured by (frozen; the CLI fills it from its arguments).

    Parameters
    ----------
    connect : str
        ``udpin:HOST:PORT`` (PX4 SITL's offboard port 14540, the mock's default target) or
        ``udpout:HOST:PORT``; loopback only unless ``allow_remote``.
    allow_remote : bool
        Accept a non-loopback ``connect`` host (a real vehicle or a remote SITL).
    controller_folder : str
        Generated controller folder (``generated/drone``).
    mission : str
        ``hover``, ``wind-test``, ``bungee-test`` or a mission file.
    duration_scale : float
        Factor on every hold duration.
    controller : str
        ``c``, ``python`` or ``zero-estimate``.
    log : str, optional
        tlog path; the step log, summary and figures go next to it.
    hover_thrust, thrust_model_factor : float
        Thrust curve (:class:`.guidance.ThrustCurve`).
    lockstep : bool
        Follow the vehicle's simulated time instead of the wall clock.
    autopilot : tuple of int
        The autopilot's (system, component) id: state is accepted from it only.
    system_id, component_id : int
        The bridge's own ids.
    signing_key : bytes, optional
        MAVLink 2 signing key.
    position_rate_hz, attitude_rate_hz : float
        Rates requested for LOCAL_POSITION_NED and ATTITUDE (>= 30 Hz); in lockstep the
        position is asked for at exactly one message per step.
    stream_before_offboard_s : float
        Setpoints streamed before OFFBOARD is requested (>= 1 s).
    stale_periods : float
        State older than this many periods is stale.
    state_loss_land_s, heartbeat_timeout_s : float
        Failsafe timeouts (see the module docstring).
    max_fallback_steps : int
        Consecutive controller fallbacks flown before a landing starts.
    max_model_gap, model_gap_steps : float, int
        The measured roll may differ from the design model's predicted roll by at most
        ``max_model_gap`` [rad] for ``model_gap_steps`` consecutive steps of APC; beyond that
        the vehicle is not flying the identified attitude loop (a wrong design, a failing
        actuator) and the bridge lands. PX4 SIH's largest gap in a wind test is 0.036 rad;
        0.1 rad is a lateral acceleration error of about 1 m/s², twice D_1's bound.
    vehicle_lost_s : float
        Nothing at all from the autopilot for this long (wall clock) ends the flight with
        ``vehicle-lost`` (exit 7): the vehicle's own failsafes (COM_OF_LOSS_T) act by then.
    mode_confirm_s : float
        A mode or arming change is believed when consecutive HEARTBEATs say it over at least
        this long (:mod:`.watch`).
    pin_confirm_s : float
        With ``udpin``, the autopilot's endpoint is pinned after its HEARTBEATs span this long
        with no other endpoint claiming its ids (:class:`.link.EndpointPin`).
    connect_timeout_s, command_timeout_s, takeoff_timeout_s, landing_timeout_s, \
disarm_timeout_s, autopilot_land_timeout_s, yield_timeout_s : float
        Phase time limits (:func:`.supervisor.phase_timeouts`): CONNECTING and STREAMING;
        OFFBOARD, ARMING and REENGAGE; TAKEOFF; LANDING; DISARMING; AUTOPILOT_LAND; YIELDED.
    climb_rate, descent_rate, landing_ramp_s : float
        Take-off climb and landing descent [m/s]; thrust ramp-down after touchdown [s].
    max_wall_s : float, optional
        Wall-clock guard: stop (land) after this long, abort at 1.5 times it.
    baud : int, optional
        The baud rate of a serial ``connect`` given as a device path (``/dev/ttyUSB0``); a
        ``serial://DEVICE:BAUD`` string carries its own.
    gcs : str, optional
        A ground station beside the bridge (``udpout:HOST:PORT`` or ``udpin:HOST:PORT``): the
        vehicle's traffic is forwarded to it and its traffic to the vehicle, and APC's values
        go to it (:mod:`.gcs`).
    mocap : str, optional
        A motion-capture source (:class:`.mocap.MocapSpec`: ``sih`` or a lab system): its
        poses are forwarded to the autopilot as ODOMETRY (external vision for EKF2).
    state_source : str
        Where the state's position and velocity come from: ``mocap`` (the poses, filtered),
        ``autopilot`` (LOCAL_POSITION_NED, filtered) or ``auto`` (mocap when there is one).
    truth : bool
        Ask the autopilot for SIH's ground truth (HIL_STATE_QUATERNION; PX4 SITL only) and
        report the flight on it (implied by ``mocap="sih"``).
    mocap_wait_s : float
        Longest wait in STREAMING for the first pose (and, with ``sih``, the first truth).
    tilt_correction : bool
        With the state from the mocap: add the autopilot's attitude-estimation error, as the
        mocap measures it, to the roll and pitch sent (:class:`.mocap.TiltCorrection`), so
        that the vehicle's true attitude follows the input.
    """

    connect: str = "udpin:127.0.0.1:14540"
    allow_remote: bool = False
    controller_folder: str = "generated/drone"
    mission: str = "hover"
    duration_scale: float = 1.0
    controller: str = "c"
    log: str | None = None
    hover_thrust: float = 0.49
    thrust_model_factor: float = 0.0
    lockstep: bool = False
    autopilot: tuple[int, int] = (1, 1)
    system_id: int = 255
    component_id: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
    signing_key: bytes | None = None
    position_rate_hz: float = 50.0
    attitude_rate_hz: float = 100.0
    stream_before_offboard_s: float = 1.2
    stale_periods: float = 3.0
    state_loss_land_s: float = 0.5
    heartbeat_timeout_s: float = 2.5
    max_fallback_steps: int = 15
    max_model_gap: float = 0.1
    model_gap_steps: int = 15
    vehicle_lost_s: float = 5.0
    mode_confirm_s: float = 0.5
    pin_confirm_s: float = PIN_S
    connect_timeout_s: float = 30.0
    command_timeout_s: float = 10.0
    takeoff_timeout_s: float = 30.0
    landing_timeout_s: float = 60.0
    disarm_timeout_s: float = 20.0
    autopilot_land_timeout_s: float = 60.0
    yield_timeout_s: float = 120.0
    climb_rate: float = 0.6
    descent_rate: float = 0.4
    landing_ramp_s: float = 1.0
    max_wall_s: float | None = None
    baud: int | None = None
    gcs: str | None = None
    mocap: str | None = None
    state_source: str = "auto"
    truth: bool = False
    mocap_wait_s: float = 10.0
    tilt_correction: bool = True

    def __post_init__(self):
        object.__setattr__(self, "signing_key", parse_signing_key(self.signing_key))
        object.__setattr__(self, "autopilot", tuple(int(v) for v in self.autopilot))
        if self.controller not in CONTROLLER_KINDS:
            raise ValueError(f"controller must be one of {CONTROLLER_KINDS}")
        if min(self.position_rate_hz, self.attitude_rate_hz) < 30.0:
            raise ValueError("position and attitude rates must be at least 30 Hz")
        if self.stream_before_offboard_s < 1.0:
            raise ValueError("stream_before_offboard_s must be at least 1 s (PX4)")
        if not 1 <= self.max_fallback_steps:
            raise ValueError("max_fallback_steps must be at least 1")
        if not (self.max_model_gap > 0 and self.model_gap_steps >= 1):
            raise ValueError("max_model_gap must be positive and model_gap_steps at least 1")
        if not (0 < self.state_loss_land_s < 1.0 and self.stale_periods > 0):
            raise ValueError("state_loss_land_s must lie in (0, 1) s (PX4's COM_OF_LOSS_T)")
        limits = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name.endswith(("_timeout_s", "_lost_s", "_confirm_s"))}
        for name, value in limits.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number of seconds "
                                 f"(got {value!r})")
        if self.max_wall_s is not None and not (math.isfinite(self.max_wall_s)
                                                and self.max_wall_s > 0):
            raise ValueError(f"max_wall_s must be finite and positive (got {self.max_wall_s!r})")
        if self.state_source not in STATE_SOURCES:
            raise ValueError(f"--state {self.state_source!r}: want one of "
                             f"{', '.join(STATE_SOURCES)}")
        if is_serial(self.connect):
            SerialEndpoint.parse(self.connect, self.baud)    # a ValueError names what is wrong
            if self.lockstep:
                raise ValueError("--lockstep needs a simulator's datagram link, not a serial line")
        elif self.baud is not None:
            raise ValueError(f"--baud {self.baud}: --connect {self.connect!r} is not a serial "
                             "device")
        if self.gcs is not None:
            Endpoint.parse(self.gcs, self.allow_remote)
        if self.mocap is not None:
            MocapSpec.parse(self.mocap)                  # a ValueError names what is wrong
            if self.lockstep:
                raise ValueError("--mocap runs on the wall clock; it cannot be combined with "
                                 "--lockstep")
        elif self.state_source == "mocap":
            raise ValueError("--state mocap needs a --mocap source")
        if not (math.isfinite(self.mocap_wait_s) and self.mocap_wait_s > 0):
            raise ValueError(f"mocap_wait_s must be finite and positive (got "
                             f"{self.mocap_wait_s!r})")

    def describe(self) -> dict:
        """JSON-friendly view (the signing key is reduced to whether there is one)."""
        d = dataclasses.asdict(self)
        d["signing_key"] = self.signing_key is not None
        return d


class _OldFolderFlag(argparse.Action):
    """``--design FOLDER``, the flag's old name: still taken, with a warning on stderr."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: {option_string} is now --controller-folder (the generated "
              f"controller folder); {option_string} goes in the next release", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_controller_folder(p: argparse.ArgumentParser, default: str = "generated/drone") -> None:
    """``--controller-folder FOLDER``: the generated C controller (``apc codegen``'s output)
    a command flies or replays; ``--design`` still means it, with a warning."""
    p.add_argument("--controller-folder", dest="controller_folder", metavar="FOLDER",
                   default=default,
                   help="the generated controller folder (apc codegen --out; default "
                        "%(default)s)")
    p.add_argument("--design", dest="controller_folder", action=_OldFolderFlag,
                   help=argparse.SUPPRESS)
