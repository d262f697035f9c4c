"""What the bridge knows about the autopilot: the newest of each message, with a stamp.

:class:`Telemetry` keeps the newest HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE,
LOCAL_POSITION_NED and ATTITUDE of the autopilot and the COMMAND_ACKs addressed to the bridge,
each stamped with the bridge's clock (:mod:`firmware_bridge.clock`). Mode and armed state are
read from the newest HEARTBEAT only; callers that must not act on an old one ask for a
heartbeat *received after* a given message (:meth:`Telemetry.heartbeat_after`), by the order
of arrival, which is exact in real time and in lockstep alike.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.conventions import OFFBOARD_MAIN_MODE, px4_main_mode

__all__ = ["Stamped", "Telemetry", "VehicleReport"]

_KEPT = {"HEARTBEAT": "heartbeat", "SYS_STATUS": "sys_status",
         "EXTENDED_SYS_STATE": "ext_state", "LOCAL_POSITION_NED": "position",
         "ATTITUDE": "attitude", "CURRENT_MODE": "current_mode"}


@dataclass(frozen=True)
class VehicleReport:
    """What one HEARTBEAT says: armed, and in OFFBOARD."""

    armed: bool
    offboard: bool

    @classmethod
    def of(cls, hb) -> "VehicleReport":
        """The report of a HEARTBEAT message."""
        return cls(bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
                   px4_main_mode(hb.custom_mode) == OFFBOARD_MAIN_MODE)


@dataclass(frozen=True)
class Stamped:
    """A message with the bridge-clock time ``t`` [s] and the order ``n`` of its arrival."""

    msg: object
    t: float
    n: int


class Telemetry:
    """The newest autopilot messages and the acknowledgements addressed to the bridge.

    Parameters
    ----------
    own_system : int
        The bridge's system id (COMMAND_ACKs for other systems are ignored).
    """

    def __init__(self, own_system: int):
        self.own_system = own_system
        self.heartbeat: Stamped | None = None
        self.sys_status: Stamped | None = None
        self.ext_state: Stamped | None = None
        self.position: Stamped | None = None
        self.attitude: Stamped | None = None
        self.current_mode: Stamped | None = None    # PX4 sends it at once on a mode change
        self.acks: list[Stamped] = []
        self.received = 0
        self.last_wall = -math.inf          # time.monotonic() of the newest message
        self.counts: dict[str, int] = {}

    def update(self, msg, t: float) -> None:
        """Take one message of the autopilot received at bridge time ``t``."""
        kind = msg.get_type()
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.received += 1
        self.last_wall = time.monotonic()
        if kind in _KEPT:
            setattr(self, _KEPT[kind], Stamped(msg, t, self.received))
        elif kind == "COMMAND_ACK" and msg.target_system in (0, self.own_system):
            self.acks.append(Stamped(msg, t, self.received))

    # -- heartbeat-derived state --------------------------------------------------------------
    def heartbeat_after(self, n: int) -> Stamped | None:
        """The newest HEARTBEAT if it arrived after message number ``n``, else None."""
        hb = self.heartbeat
        return hb if hb is not None and hb.n > n else None

    @property
    def armed(self) -> bool:
        """SAFETY_ARMED in the newest HEARTBEAT."""
        return self.heartbeat is not None and VehicleReport.of(self.heartbeat.msg).armed

    @property
    def main_mode(self) -> int | None:
        """PX4 main mode of the newest HEARTBEAT (None before the first)."""
        return None if self.heartbeat is None else px4_main_mode(self.heartbeat.msg.custom_mode)

    @property
    def offboard(self) -> bool:
        """The newest HEARTBEAT reports OFFBOARD."""
        return self.heartbeat is not None and VehicleReport.of(self.heartbeat.msg).offboard

    def newest_mode_offboard(self) -> bool | None:
        """Whether the newest mode report (HEARTBEAT or CURRENT_MODE) says OFFBOARD (None
        before any): the earliest word of a switch, not yet a believed one."""
        reports = [s for s in (self.heartbeat, self.current_mode) if s is not None]
        if not reports:
            return None
        newest = max(reports, key=lambda s: s.n)
        return px4_main_mode(newest.msg.custom_mode) == OFFBOARD_MAIN_MODE

    @property
    def prearm_ok(self) -> bool:
        """The pre-arm check bit of the newest SYS_STATUS is healthy.

        PX4 reports MAV_SYS_STATUS_PREARM_CHECK in ``onboard_control_sensors_health`` only,
        never in present or enabled (its ``SYS_STATUS.hpp``), so only the health field counts.
        """
        st = self.sys_status
        return bool(st is not None
                    and st.msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    @property
    def on_ground(self) -> bool:
        """EXTENDED_SYS_STATE says ON_GROUND."""
        st = self.ext_state
        return bool(st and st.msg.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND)

    # -- acknowledgements ---------------------------------------------------------------------
    def take_ack(self, command: int, since: float) -> Stamped | None:
        """Remove and return the first COMMAND_ACK of ``command`` received at/after ``since``."""
        for i, st in enumerate(self.acks):
            if st.msg.command == command and st.t >= since:
                del self.acks[i]
                return st
        self.acks = [a for a in self.acks if a.t >= since - 5.0][-32:]
        return None

    # -- state --------------------------------------------------------------------------------
    def state_age(self, now: float) -> float:
        """Seconds since the newest LOCAL_POSITION_NED (inf before the first)."""
        return math.inf if self.position is None else now - self.position.t
