"""Which messages the bridge asks the autopilot for, at which rates, on which link.

The bridge asks for exactly what it uses (MAV_CMD_SET_MESSAGE_INTERVAL, in STREAMING):

- *required* (a refusal ends the flight): LOCAL_POSITION_NED (50 Hz, one per step in
  lockstep; the state without a mocap, and PX4's view beside it with one) and ATTITUDE (100
  Hz: the measured roll, the yaw); with a ground truth, HIL_STATE_QUATERNION at 100 Hz;
- *optional* (a refusal is logged): CURRENT_MODE at 10 Hz, which PX4 sends at once on a mode
  change and then whenever its vehicle state is published (about 2 Hz on PX4 SIH, whatever
  the rate asked); with the fresh report the bridge requests on a change
  (:mod:`.watch`), a pilot's takeover is believed within a few steps (the mock does not have
  it);

and takes HEARTBEAT, SYS_STATUS and EXTENDED_SYS_STATE at the autopilot's 1 Hz.

On a line of less than :data:`NARROW_BYTES_S` (below 230400 baud: a 57600-baud telemetry
radio carries 5760 B/s) it needs less and asks for less: position and attitude at 30 Hz (one
per step) and CURRENT_MODE at 5 Hz; and it turns off every other stream the
autopilot sends on that line (:data:`KEPT` are never turned off). At 30 Hz the state takes
2.4 kB/s in (LOCAL_POSITION_NED and ATTITUDE, 40 bytes each with MAVLink 2's framing) and the
setpoints 1.5 kB/s out (SET_ATTITUDE_TARGET, 51 bytes): 42 % and 27 % of a 57600-baud line.
A ground station forwarded through such a line asks for its own streams; the summary's link
load says what that costs.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

__all__ = ["StreamPlan", "plan_streams", "KEPT", "NARROW_BYTES_S", "message_id"]

#: Below this capacity [B/s] a line is narrow (see the module doc).
NARROW_BYTES_S = 20000.0
_M = mavlink
#: Messages the bridge never turns off.
KEPT = frozenset({_M.MAVLINK_MSG_ID_HEARTBEAT, _M.MAVLINK_MSG_ID_SYS_STATUS,
                  _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, _M.MAVLINK_MSG_ID_COMMAND_ACK,
                  _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, _M.MAVLINK_MSG_ID_ATTITUDE,
                  _M.MAVLINK_MSG_ID_CURRENT_MODE, _M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
                  _M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, _M.MAVLINK_MSG_ID_TIMESYNC,
                  _M.MAVLINK_MSG_ID_STATUSTEXT})


def message_id(name: str) -> int | None:
    """The id of a message by its name (None for a name the dialect does not have)."""
    return getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)


@dataclass(frozen=True)
class StreamPlan:
    """The rates to ask for: ``required`` and ``optional`` as (message id, Hz); ``quiet``:
    turn off the autopilot's other streams on this line."""

    required: tuple
    optional: tuple
    quiet: bool

    def turn_off(self, seen: dict) -> list[int]:
        """The ids among ``seen`` (message name -> count) to turn off, in a fixed order."""
        if not self.quiet:
            return []
        asked = {i for i, _ in self.required + self.optional}
        ids = (message_id(name) for name in sorted(seen))
        return [i for i in ids if i is not None and i not in KEPT and i not in asked]


def plan_streams(capacity: float | None, position_hz: float, attitude_hz: float,
                 truth: bool, lockstep: bool, period: float) -> StreamPlan:
    """The plan for a line of ``capacity`` B/s (None: a datagram link, unlimited)."""
    narrow = capacity is not None and capacity < NARROW_BYTES_S
    step = 1.0 / period
    pos = step if (lockstep or narrow) else position_hz
    att = step if narrow else attitude_hz
    required = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, pos),
                (mavlink.MAVLINK_MSG_ID_ATTITUDE, att))
    if truth:
        required += ((mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 100.0),)
    optional = ((mavlink.MAVLINK_MSG_ID_CURRENT_MODE, 5.0 if narrow else 10.0),)
    return StreamPlan(required, optional, narrow)
