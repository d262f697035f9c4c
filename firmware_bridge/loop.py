"""The 30 Hz loop's side of the vehicle: what arrives, the state of the step, what is sent.

:class:`VehicleIO` owns the link to the autopilot (:mod:`.link` or :mod:`.serial_link`), the
ground station beside the bridge (:mod:`.gcs`), the motion capture and ground truth
(:mod:`.mocap`), the clock (:mod:`.clock`) and the state map (:mod:`.state`). Between two
steps :meth:`VehicleIO.pump` takes every message (at most one period, or 0.3 s in lockstep);
in a step :meth:`VehicleIO.state` builds x from the newest LOCAL_POSITION_NED (or pose) and
ATTITUDE, and :meth:`VehicleIO.send_setpoint` sends at most one SET_ATTITUDE_TARGET.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.clock import LockstepClock, RealTimeClock
from firmware_bridge.estimator import MOCAP_FILTER, FilterConfig
from firmware_bridge.gcs import GcsLink
from firmware_bridge.guidance import Setpoint, ThrustCurve, attitude_setpoint
from firmware_bridge.link import Endpoint, UdpPort
from firmware_bridge.mocap import (
    GroundTruth,
    MocapSpec,
    TiltCorrection,
    make_mocap,
    odometry_message,
)
from firmware_bridge.records import TlogWriter
from firmware_bridge.serial_link import SerialEndpoint, SerialPort, is_serial
from firmware_bridge.state import StateConfig, StateMap, VehicleState
from firmware_bridge.step_record import SentSetpoint, StepFacts
from firmware_bridge.streams import plan_streams
from firmware_bridge.telemetry import Telemetry

__all__ = ["VehicleIO"]

log = logging.getLogger(__name__)


class VehicleIO:
    """The link, the ground station, the mocap, the clock and the state map of one flight.

    Parameters
    ----------
    config : BridgeConfig
        The flight's configuration.
    art : Artifact
        The design (the state map and the filter).
    period : float
        The design's sampling time [s] (the loop's period).
    curve : ThrustCurve
        Throttle of a thrust ratio (the state map's input prediction).
    """

    def __init__(self, config, art, period: float, curve: ThrustCurve):
        self.config, self.period, self.curve = config, period, curve
        self.tlog = TlogWriter(config.log) if config.log else None
        self.port = self._open_port(config)
        self.gcs = (GcsLink(config.gcs, config.allow_remote, config.system_id,
                            config.component_id) if config.gcs else None)
        self.telemetry = Telemetry(config.system_id)
        self.clock = LockstepClock(period) if config.lockstep else RealTimeClock(period)
        self._open_mocap(config)
        self.state_map = StateMap(StateConfig.from_artifact(
            art, dataclasses.replace(MOCAP_FILTER,
                                     position_noise=self.mocap.spec.position_noise())
            if self.use_mocap else FilterConfig()))
        self.turned_off: list[int] = []                  # streams off on a narrow line
        self.streams = plan_streams(getattr(getattr(self.port, "endpoint", None), "capacity",
                                            None), config.position_rate_hz,
                                    config.attitude_rate_hz, self.truth is not None,
                                    config.lockstep, period)
        self.state_problem: str | None = None
        self._last_own_hb = -math.inf

    def _open_port(self, config):
        """The link to the autopilot: a serial line or UDP (pinned, loopback unless allowed)."""
        if is_serial(config.connect):
            return SerialPort(SerialEndpoint.parse(config.connect, config.baud),
                              config.system_id, config.component_id, config.autopilot,
                              config.signing_key, tap=self.tlog)
        endpoint = Endpoint.parse(config.connect, config.allow_remote)
        if config.signing_key is None and not endpoint.loopback:
            log.warning("the link to %s is not signed: anyone on that network can send the "
                        "bridge telemetry (pass --signing-key)", endpoint)
        return UdpPort(endpoint, config.system_id, config.component_id, config.autopilot,
                       config.signing_key, tap=self.tlog, pin_s=config.pin_confirm_s)

    def _open_mocap(self, config) -> None:
        """The mocap source and the ground truth the configuration asks for."""
        spec = MocapSpec.parse(config.mocap) if config.mocap else None
        sih = spec is not None and spec.kind == "sih"
        self.truth = GroundTruth(spec.origin if sih else None) if (config.truth or sih) \
            else None
        self.mocap = make_mocap(spec, self.truth) if spec is not None else None
        self.use_mocap = self.mocap is not None and config.state_source != "autopilot"
        self.pose = None                                  # the newest pose forwarded
        self.tilt = TiltCorrection() if self.use_mocap and config.tilt_correction else None

    def close(self) -> None:
        """Close the link, the mocap source, the ground station and the tlog."""
        self.port.close()
        if self.mocap is not None:
            self.mocap.close()
        if self.gcs is not None:
            self.gcs.close()
        if self.tlog is not None:
            self.tlog.close()
            if self.tlog.error:
                log.error("the tlog stopped: %s (%d packets not logged; control went on)",
                          self.tlog.error, self.tlog.dropped)

    # -- receiving ----------------------------------------------------------------------------
    def pump(self, timeout: float) -> list:
        """Every message that arrives within ``timeout``, taken into the telemetry, the state
        map and the ground truth; the mocap's poses forwarded."""
        msgs = self.port.receive(timeout)
        tel = self.telemetry
        if self.gcs is not None:
            self._route(msgs)
        for msg in msgs:
            t = self.clock.stamp(msg)
            tel.update(msg, t)
            if tel.position is not None and tel.position.msg is msg:   # the autopilot's
                if not self.use_mocap:
                    self.state_map.observe(msg, tel.attitude.msg if tel.attitude else None)
            elif self.truth is not None or self.mocap is not None:
                self._mocap_message(msg, t)
        if self.mocap is not None:
            self._forward_poses()
        return msgs

    def _route(self, msgs: list) -> None:
        """The ground station beside the bridge: the vehicle's packets to it, its packets to
        the vehicle (:mod:`.gcs`)."""
        for msg in msgs:
            self.gcs.from_vehicle(msg.get_msgbuf())
        for packet in self.gcs.to_vehicle():
            self.port.write(packet)

    def _mocap_message(self, msg, t: float) -> None:
        """SIH's ground truth (and the mocap frames made from it); without a mocap, the EKF's
        origin (GPS_GLOBAL_ORIGIN) as the truth's reference, so that the truth is in the frame
        the references are given in, PX4's local one; PX4's TIMESYNC requests answered, so
        that it can convert the poses' capture times to its own clock."""
        kind = msg.get_type()
        if kind == "HIL_STATE_QUATERNION" and self.truth is not None:
            sample = self.truth.feed(msg, t)
            if sample is not None and self.mocap is not None:
                self.mocap.frame(sample, time.monotonic())
        elif kind == "GPS_GLOBAL_ORIGIN" and self.truth is not None and self.mocap is None:
            self.truth.reference = (msg.latitude * 1e-7, msg.longitude * 1e-7,
                                    msg.altitude * 1e-3)
        elif kind == "TIMESYNC" and msg.tc1 == 0 and self.mocap is not None:
            self.port.send(self.port.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    def _forward_poses(self) -> None:
        """Every pose the source has released goes to the autopilot as ODOMETRY; the newest
        is the state's (with ``use_mocap``)."""
        for pose in self.mocap.poll(time.monotonic()):
            self.port.send(odometry_message(self.port.mav, pose))
            self.pose = pose
            if self.use_mocap:
                self.state_map.observe_pose(pose)

    # -- the step's state ---------------------------------------------------------------------
    def state(self, now: float, facts: StepFacts) -> VehicleState | None:
        """The state of this step, or None (``self.state_problem`` says why)."""
        tel, wall = self.telemetry, time.monotonic()      # a pose's clock
        self._note_truth(now, wall, facts)
        source = self.pose if self.use_mocap else tel.position
        if source is None or tel.attitude is None:
            self.state_problem = "no-state"
            return None
        # The filter predicts its newest sample to this step by the time since it arrived
        # (PX4 SITL's clock runs about 2 % slower than the wall clock: no common time axis);
        # a pose carries its capture time on the monotonic clock.
        if self.use_mocap:
            age = facts.mocap_age
            st = self.state_map.build_mocap(self.pose, tel.attitude.msg, age)
            if self.tilt is not None:
                self.tilt.update(tel.attitude.msg.roll, tel.attitude.msg.pitch, self.pose,
                                 wall)
        else:
            age = now - tel.position.t
            st = self.state_map.build(tel.position.msg, tel.attitude.msg, age)
        facts.state = st
        limit = self.config.stale_periods * self.period + 1e-6
        attitude_age = now - tel.attitude.t
        if age > limit or attitude_age > limit:
            # Which source went stale, and by how much (the failsafe's detail).
            self.state_problem = (f"stale-state: {'pose' if self.use_mocap else 'position'} "
                                  f"{age * 1e3:.0f} ms, attitude {attitude_age * 1e3:.0f} ms")
            return None
        if not (st.finite and np.all(np.isfinite(st.x))):
            self.state_problem = "non-finite-state"
            return None
        self.state_problem = None
        return st

    def _note_truth(self, now: float, wall: float, facts: StepFacts) -> None:
        """The ground truth and the mocap pose of this step, as received, and their ages at
        the step (``now`` on the bridge's clock, ``wall`` on the poses')."""
        if self.truth is not None and self.truth.latest is not None:
            facts.truth = self.truth.latest
            facts.truth_age = now - facts.truth.t
        if self.pose is not None:
            facts.pose, facts.mocap_age = self.pose, wall - self.pose.t

    # -- sending ------------------------------------------------------------------------------
    def send_setpoint(self, sp: Setpoint, st: VehicleState | None, now: float, u_box,
                      facts: StepFacts) -> None:
        """SET_ATTITUDE_TARGET of ``sp`` (in the autopilot's frame, the roll kept in
        ``u_box``), stamped with the state's time; the state map predicts its input."""
        stamp = st.stamp_ms if st is not None else int(round(now * 1000.0))
        sent = self._in_autopilot_frame(sp, u_box)
        self.port.send(attitude_setpoint(self.port.mav, self.config.autopilot, sent, stamp))
        self.clock.sent_setpoint()
        self.state_map.advance((sp.roll, 1.0 - self.curve.ratio(sp.throttle)))
        facts.setpoint = SentSetpoint(sp, sent, stamp)

    def _in_autopilot_frame(self, sp: Setpoint, u_box) -> Setpoint:
        """The setpoint as the autopilot must fly it: with the tilt correction, the attitude
        in its estimated frame (the roll kept inside U's bounds); else ``sp`` itself."""
        if self.tilt is None:
            return sp
        d_roll, d_pitch = self.tilt.offset
        lo, hi = u_box
        return dataclasses.replace(sp, roll=float(np.clip(sp.roll + d_roll, lo[0], hi[0])),
                                   pitch=sp.pitch + d_pitch)

    def own_heartbeat(self, now: float) -> None:
        """The bridge's HEARTBEAT, once a second."""
        if now - self._last_own_hb >= 1.0:
            self._last_own_hb = now
            self.port.send(self.port.mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE))

    def request_message(self, msg_id: int) -> None:
        """One message ``msg_id`` of the autopilot now (MAV_CMD_REQUEST_MESSAGE)."""
        self.port.send(self.port.mav.command_long_encode(
            *self.config.autopilot, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0,
            0, 0))

    def ask_current_mode(self) -> None:
        """One HEARTBEAT now: the fresh report that confirms or outvotes the first report of a
        mode change (:class:`.watch.LinkWatch`). PX4 sends a requested HEARTBEAT at once; a
        requested CURRENT_MODE only when its vehicle status changed since that stream's last
        message (it answers DENIED otherwise)."""
        self.request_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)

    def send_origin(self, origin) -> None:
        """SET_GPS_GLOBAL_ORIGIN of the mocap frame's (lat, lon, alt)."""
        lat, lon, alt = origin
        self.port.send(self.port.mav.set_gps_global_origin_encode(
            self.config.autopilot[0], int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1e3)), int(time.time() * 1e6)))
