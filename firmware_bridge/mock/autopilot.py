"""The mock's autopilot: PX4's mode logic (offboard loss, hold, land, disarm) and the inner
commands each mode flies (:class:`AutopilotModes`, a part of :class:`.vehicle.MockVehicle`)."""

from __future__ import annotations

import logging
import math

import numpy as np
from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import Mode

__all__ = ["AutopilotModes"]

log = logging.getLogger(__name__)

TIME_EPS = 1e-9


class AutopilotModes:
    """PX4's mode logic of the mocked vehicle (see :mod:`.vehicle` for what it implements)."""

    def _offboard_signal_ok(self) -> bool:
        """A setpoint within the last ``offboard_loss_s`` (PX4: COM_OF_LOSS_T)."""
        return (self._sp_last is not None
                and self.t - self._sp_last <= self.config.offboard_loss_s + TIME_EPS)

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
        if self.mode is Mode.OFFBOARD and not self._offboard_signal_ok():
            self._set_mode(Mode.AUTO_LOITER, "offboard lost: hold", failsafe=True)
        elif (self.failsafe and self.mode is Mode.AUTO_LOITER and self.armed
              and self.t - self._failsafe_since >= cfg.failsafe_hold_s - TIME_EPS):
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
        landed = self._landed_timer >= 1.0 - TIME_EPS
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
