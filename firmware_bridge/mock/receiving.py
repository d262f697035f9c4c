"""What the mock does with what it receives: datagrams, setpoints and commands, answered
as PX4 answers them (:class:`Receiving`, a part of :class:`.vehicle.MockVehicle`)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import (
    FORCE_DISARM_MAGIC,
    Mode,
    euler_from_quaternion,
    px4_main_mode,
    px4_sub_mode,
)
from firmware_bridge.mavlink_io import parse_datagram

__all__ = ["Receiving"]

log = logging.getLogger(__name__)


_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
_TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
_DENIED = mavlink.MAV_RESULT_DENIED
_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED


class Receiving:
    """Datagrams, SET_ATTITUDE_TARGET and COMMAND_LONG/COMMAND_INT of the mocked vehicle."""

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
                main_mode, sub_mode = px4_main_mode(msg.custom_mode), px4_sub_mode(msg.custom_mode)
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
