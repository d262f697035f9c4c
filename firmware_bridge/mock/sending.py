"""What the mock sends: HEARTBEAT, status, position, attitude, ground truth and the rest, in
PX4 SIH's encodings (:class:`Sending`, a part of :class:`.vehicle.MockVehicle`)."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import (
    SIH_HOME,
    geodetic_from_local,
    quaternion_from_euler,
)

__all__ = ["Sending"]


#: Home of the mock (HOME_POSITION): PX4 SIH's default location, where it boots.
HOME_LAT_LON_ALT = (47.397742, 8.545594, 488.0)


class Sending:
    """The messages of the mocked vehicle."""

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
        lat, lon = geodetic_from_local(float(q.p[0]), float(q.p[1]), SIH_HOME)
        alt0 = SIH_HOME[2]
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
