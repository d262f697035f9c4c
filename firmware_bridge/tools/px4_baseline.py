"""PX4's own position controller flown through a mission, for the comparison with APC.

The same harness as the bridge's flights: the same missions and hold durations, the same
mocap rig (poses forwarded as ODOMETRY, :mod:`.mocap`) or PX4's default GPS setup, the same
ground truth (SIH's, :class:`.mocap.GroundTruth`) and the same figures per hold
(:func:`.records.hold_window_figures` on the estimate and on the truth). Instead of APC,
PX4 controls the position itself, in one of two ways:

- ``offboard``: OFFBOARD with SET_POSITION_TARGET_LOCAL_NED (position only) at each hold's
  reference, streamed at 30 Hz (PX4's multicopter position controller, default gains);
- ``loiter``: MAV_CMD_NAV_TAKEOFF, then AUTO.LOITER moved to each hold's reference by
  MAV_CMD_DO_REPOSITION (the position as latitude, longitude and altitude about the EKF's
  origin, GPS_GLOBAL_ORIGIN).

Mission time starts when the vehicle is first within 0.15 m of the first reference (or 20 s
after take-off), as the bridge's starts at APC's hand-over near it. Tooling, not part of the
bridge (which never imports it): ``python -m firmware_bridge.tools.rig`` flies it against PX4 SITL.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.commands import Commander, Status
from firmware_bridge.conventions import geodetic_from_local
from firmware_bridge.link import UdpPort
from firmware_bridge.missions import load_mission
from firmware_bridge.mocap import GroundTruth, MocapSpec, make_mocap, odometry_message
from firmware_bridge.records import hold_window_figures
from firmware_bridge.telemetry import Telemetry

__all__ = ["BaselineConfig", "fly_px4_controller", "MODES"]

MODES = ("offboard", "loiter")
_POSITION_ONLY = 0b0000_1111_1111_1000          # type_mask: x, y, z used; the rest ignored
_PERIOD = 1.0 / 30.0
ORIGIN_SENDS = 3


@dataclass(frozen=True)
class BaselineConfig:
    """One flight of PX4's own controller (see the module doc)."""

    mode: str = "offboard"
    connect: str = "udpin:127.0.0.1:14540"
    mission: str = "wind-test"
    duration_scale: float = 1.0
    mocap: str | None = None
    hover_altitude: float = 1.6
    timeout_s: float = 400.0
    autopilot: tuple = (1, 1)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: want one of {MODES}")


@dataclass
class _Run:
    """The flight's state and records."""

    t0: float = field(default_factory=time.monotonic)
    ground: float | None = None                 # EKF z at arming
    truth_ground: float | None = None
    rows: list = field(default_factory=list)    # (t, hold, est y, est alt, true y, true alt)

    def now(self) -> float:
        return time.monotonic() - self.t0


class _Link:
    """Port, telemetry, commands, the mocap and the ground truth of one baseline flight."""

    def __init__(self, cfg: BaselineConfig):
        self.cfg = cfg
        self.port = UdpPort(cfg.connect, 255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                            cfg.autopilot)
        self.tel = Telemetry(255)
        self.cmd = Commander(self.port, self.tel, cfg.autopilot)
        spec = MocapSpec.parse(cfg.mocap) if cfg.mocap else None
        self.truth = GroundTruth(spec.origin if spec else None)
        self.mocap = make_mocap(spec, self.truth) if spec else None
        self.origin = None                      # GPS_GLOBAL_ORIGIN (lat, lon, alt)
        self.origin_sent = 0
        self.keepalive = None                   # the setpoint stream, while one is needed

    def pump(self, timeout: float, run: _Run) -> None:
        for msg in self.port.receive(timeout):
            self.tel.update(msg, run.now())
            kind = msg.get_type()
            if kind == "HIL_STATE_QUATERNION":
                sample = self.truth.feed(msg, run.now())
                if sample is not None and self.mocap is not None:
                    self.mocap.frame(sample, time.monotonic())
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
                if self.mocap is None and self.truth.reference != self.origin:
                    self.truth.reference = self.origin      # truth in PX4's local frame
            elif kind == "TIMESYNC" and msg.tc1 == 0 and self.mocap is not None:
                self.port.send(self.port.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
        if self.mocap is not None:
            for pose in self.mocap.poll(time.monotonic()):
                self.port.send(odometry_message(self.port.mav, pose))
            origin = self.mocap.origin
            due = self.origin_sent < ORIGIN_SENDS and run.now() > self.origin_sent
            if origin is not None and due:
                lat, lon, alt = origin
                self.port.send(self.port.mav.set_gps_global_origin_encode(
                    self.cfg.autopilot[0], int(round(lat * 1e7)), int(round(lon * 1e7)),
                    int(round(alt * 1e3)), int(time.time() * 1e6)))
                self.origin_sent += 1

    def command(self, run: _Run, command: int, params: tuple, limit: float = 15.0) -> None:
        """Run a command to its ACK (bounded); RuntimeError when refused or unanswered."""
        end = run.now() + limit
        self.cmd.cancel()
        while run.now() < end:
            status = self.cmd.run(command, params, run.now())
            if status is Status.ACCEPTED:
                return
            if status is Status.FAILED:
                raise RuntimeError(self.cmd.last_error)
            if self.keepalive is not None:
                self.keepalive()
            self.pump(0.02, run)
        raise RuntimeError(f"command {command}: no answer within {limit:g} s")

    def close(self) -> None:
        self.port.close()
        if self.mocap is not None:
            self.mocap.close()


def _wait(link: _Link, run: _Run, pred, limit: float, what: str, each=None) -> None:
    """Pump until ``pred()``; ``each()`` every step (a setpoint); RuntimeError on the limit."""
    end = run.now() + limit
    while not pred():
        if run.now() > end:
            raise RuntimeError(f"{what}: not within {limit:g} s")
        if each is not None:
            each()
        link.pump(_PERIOD, run)


def _position(link: _Link, run: _Run) -> tuple[float, float] | None:
    """(p_y, altitude) of the EKF's estimate in the mission's frame."""
    pos = link.tel.position
    if pos is None or run.ground is None:
        return None
    return float(pos.msg.y), float(run.ground - pos.msg.z)


def _true_position(link: _Link, run: _Run) -> tuple[float, float]:
    s = link.truth.latest
    if s is None or run.truth_ground is None:
        return math.nan, math.nan
    return float(s.p[1]), float(run.truth_ground - s.p[2])


def _offboard_setpoint(link: _Link, run: _Run, y: float, altitude: float) -> None:
    z = (run.ground if run.ground is not None else link.tel.position.msg.z) - altitude
    link.port.send(link.port.mav.set_position_target_local_ned_encode(
        int(run.now() * 1000) & 0xFFFFFFFF, *link.cfg.autopilot, mavlink.MAV_FRAME_LOCAL_NED,
        _POSITION_ONLY, 0.0, y, z, 0, 0, 0, 0, 0, 0, 0, 0))


def _global(link: _Link, run: _Run, y: float, altitude: float) -> tuple[int, int, float]:
    """Latitude and longitude [1e-7 deg] and AMSL altitude [m] of a local reference."""
    north = float(link.tel.position.msg.x)              # hold the current north position
    lat, lon = geodetic_from_local(north, y, link.origin)
    alt0 = link.origin[2]
    return int(round(lat * 1e7)), int(round(lon * 1e7)), alt0 - (run.ground - altitude)


def fly_px4_controller(cfg: BaselineConfig) -> dict:
    """Fly ``cfg.mission`` with PX4's own position controller; the summary (per hold: the
    figures on the estimate and on the truth)."""
    mission = load_mission(cfg.mission, cfg.duration_scale)
    link, run = _Link(cfg), _Run()
    try:
        _prepare(link, run)
        holds = [(h.p_y, h.altitude, h.duration) for h in mission.holds]
        _take_off(link, run, holds[0])
        _fly_holds(link, run, holds)
        _land(link, run)
    finally:
        link.close()
    return _summary(run, mission, cfg)


def _prepare(link: _Link, run: _Run) -> None:
    _wait(link, run, lambda: link.tel.heartbeat is not None, 30.0, "HEARTBEAT")
    for msg_id, rate in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0),
                         (mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 100.0)):
        link.command(run, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / rate))
    _wait(link, run, lambda: link.tel.position is not None and link.truth.latest is not None,
          10.0, "LOCAL_POSITION_NED and HIL_STATE_QUATERNION")
    asked = {"t": -1.0}

    def ask_origin():                           # denied until the EKF has an origin
        if link.origin is None and run.now() - asked["t"] >= 1.0:
            link.port.send(link.port.mav.command_long_encode(
                *link.cfg.autopilot, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
            asked["t"] = run.now()
    _wait(link, run, lambda: link.origin is not None and link.tel.prearm_ok, 60.0,
          "the EKF's origin and PX4's pre-arm checks", ask_origin)
    run.ground = float(link.tel.position.msg.z)
    run.truth_ground = float(link.truth.latest.p[2])


def _take_off(link: _Link, run: _Run, first) -> None:
    y, alt, _ = first
    if link.cfg.mode == "offboard":
        link.keepalive = lambda: _offboard_setpoint(link, run, 0.0, -0.5)   # on the ground
        end = run.now() + 1.5
        _wait(link, run, lambda: run.now() > end, 5.0, "setpoint stream", link.keepalive)
        link.command(run, mavlink.MAV_CMD_DO_SET_MODE,
                     (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0))
        link.command(run, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
        return
    link.command(run, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))
    lat, lon, amsl = _global(link, run, float(link.tel.position.msg.y), alt)
    link.command(run, mavlink.MAV_CMD_NAV_TAKEOFF,
                 (0, 0, 0, math.nan, lat * 1e-7, lon * 1e-7, amsl))
    _wait(link, run, lambda: (_position(link, run) or (0, 0))[1] > alt - 0.2, 40.0, "take-off")


def _goto(link: _Link, run: _Run, y: float, alt: float) -> None:
    if link.cfg.mode == "loiter":
        lat, lon, amsl = _global(link, run, y, alt)
        link.command(run, mavlink.MAV_CMD_DO_REPOSITION,
                     (-1, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                      lat * 1e-7, lon * 1e-7, amsl))


def _fly_holds(link: _Link, run: _Run, holds) -> None:
    y0, alt0, _ = holds[0]
    _goto(link, run, y0, alt0)
    setpoint = {"ref": (y0, alt0)}

    def step():
        if link.cfg.mode == "offboard":
            _offboard_setpoint(link, run, *setpoint["ref"])
    link.keepalive = step if link.cfg.mode == "offboard" else None

    def near():
        p = _position(link, run)
        return p is not None and math.hypot(p[0] - y0, p[1] - alt0) < 0.15
    try:
        _wait(link, run, near, 20.0, "the first reference", step)
    except RuntimeError:
        pass                                    # start the mission clock anyway
    for i, (y, alt, duration) in enumerate(holds):
        setpoint["ref"] = (y, alt)
        if i:
            _goto(link, run, y, alt)
        end = run.now() + duration
        next_t = run.now()
        while run.now() < end:
            step()
            est = _position(link, run) or (math.nan, math.nan)
            run.rows.append((run.now(), i, *est, *_true_position(link, run)))
            next_t += _PERIOD
            while run.now() < next_t:
                link.pump(max(0.0, next_t - run.now()), run)


def _land(link: _Link, run: _Run) -> None:
    link.command(run, mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, 0))
    _wait(link, run, lambda: link.tel.heartbeat is not None and not link.tel.armed, 60.0,
          "landing and disarm")


def _summary(run: _Run, mission, cfg: BaselineConfig) -> dict:
    rows = np.array(run.rows, float)
    t, hold = rows[:, 0], rows[:, 1].astype(int)
    holds = []
    for i, h in enumerate(mission.holds):
        idx = np.flatnonzero(hold == i)
        ref = (h.p_y, h.altitude)
        holds.append({"reference": list(ref),
                      "estimate": hold_window_figures(t, rows[:, 2], rows[:, 3], idx, ref),
                      "truth": hold_window_figures(t, rows[:, 4], rows[:, 5], idx, ref)})
    return {"controller": f"px4-{cfg.mode}", "mission": mission.name,
            "mocap": cfg.mocap, "holds": holds, "steps": int(len(rows))}
