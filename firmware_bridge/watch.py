"""What the link and the vehicle's reports say, turned into supervisor events.

:class:`LinkWatch` is read once per step, after the messages of the step arrived. It raises:

- HEARTBEAT_LOST / HEARTBEAT_BACK / HEARTBEAT_BACK_ELSEWHERE: the 1 Hz HEARTBEAT stopped for
  ``heartbeat_timeout_s`` and came back (in OFFBOARD or not);
- VEHICLE_LOST: nothing at all from the autopilot for ``vehicle_lost_s`` of wall-clock time (in
  lockstep the vehicle's time stops with the vehicle, so only the wall clock can tell);
- TAKEOVER, OFFBOARD_AGAIN, DISARMED, CONTRADICTION: a change of the vehicle's mode or
  arming, believed only once it is *consistent*. A report is one HEARTBEAT or one
  CURRENT_MODE (from the pinned endpoint: :mod:`.link` drops every other; PX4 sends
  CURRENT_MODE at once on a mode change, 2 ms after a ground station's switch on PX4 SIH,
  and otherwise as often as its state is published, about 2 Hz on PX4 SIH, whatever rate is
  asked; the armed flag is the newest HEARTBEAT's); a change is believed when at least two
  consecutive reports say it and the second one answered the bridge's request for a fresh
  report (a HEARTBEAT asked for with MAV_CMD_REQUEST_MESSAGE, sent by ``ask`` when the first
  report of a change arrives) or the two span ``confirm_s``, or three in a row, so one forged
  or corrupted report is outvoted by the next real one. Arming and mode are voted on
  separately, since only HEARTBEAT carries the arming flag. A switch out of
  OFFBOARD by someone else while the link is fine is the pilot's TAKEOVER. A disarm is
  believed only when the vehicle is also on the ground (EXTENDED_SYS_STATE ON_GROUND, or the
  altitude below ``ground_altitude``); a disarm reported while it is flying is a
  CONTRADICTION, a link-integrity failure.
"""

from __future__ import annotations

import dataclasses
import time

from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.conventions import OFFBOARD_MAIN_MODE, px4_main_mode
from firmware_bridge.supervisor import Event
from firmware_bridge.telemetry import Telemetry, VehicleReport

__all__ = ["LinkWatch"]


class LinkWatch:
    """Heartbeat loss, vehicle loss and consistent mode changes.

    Parameters
    ----------
    telemetry : Telemetry
        The bridge's telemetry.
    heartbeat_timeout_s, vehicle_lost_s, confirm_s : float
        See the module docstring.
    ground_altitude : float
        Below this altitude [m] a disarm is consistent with being on the ground.
    ask : callable, optional
        ``ask()`` requests one CURRENT_MODE of the autopilot now; called when the first report
        of a change arrives from a vehicle that sends CURRENT_MODE.
    """

    def __init__(self, telemetry: Telemetry, heartbeat_timeout_s: float, vehicle_lost_s: float,
                 confirm_s: float = 0.5, ground_altitude: float = 0.3, ask=None):
        self.tel, self.ask = telemetry, ask
        self._asked_n: int | None = None                 # message count when ``ask`` was sent
        self.heartbeat_timeout_s, self.vehicle_lost_s = heartbeat_timeout_s, vehicle_lost_s
        self.confirm_s, self.ground_altitude = confirm_s, ground_altitude
        self.heartbeat_lost = False
        self._lost_at_n = 0
        self.believed: VehicleReport | None = None      # None until the vehicle is armed
        self._seen_n = 0                                  # newest mode report looked at
        self._runs: dict[str, tuple[float, int]] = {}  # field -> (since, count) of a change
        self._contradiction = False

    def believe(self, report: VehicleReport) -> None:
        """Start watching from a report the bridge confirmed itself (after arming)."""
        self.believed, self._runs, self._contradiction = report, {}, False
        seen = [st.n for st in (self.tel.heartbeat, self.tel.current_mode) if st is not None]
        if seen:
            self._seen_n = max(seen)

    def events(self, now: float, altitude: float | None) -> list[Event]:
        """Events of this step (bridge time ``now``; the state's altitude if there is one)."""
        tel = self.tel
        if tel.heartbeat is None:
            return []
        if time.monotonic() - tel.last_wall > self.vehicle_lost_s:
            return [Event.VEHICLE_LOST]
        out = self._heartbeat_events(now)
        if not self.heartbeat_lost:
            out += self._mode_events(altitude)
        return out

    def _heartbeat_events(self, now: float) -> list[Event]:
        tel = self.tel
        if not self.heartbeat_lost and now - tel.heartbeat.t > self.heartbeat_timeout_s:
            self.heartbeat_lost, self._lost_at_n = True, tel.received
            return [Event.HEARTBEAT_LOST]
        if self.heartbeat_lost and tel.heartbeat_after(self._lost_at_n) is not None:
            self.heartbeat_lost, self._runs = False, {}
            report = VehicleReport.of(tel.heartbeat.msg)
            if self.believed is not None and report.armed and not report.offboard:
                self.believed, self._seen_n = report, tel.heartbeat.n
                return [Event.HEARTBEAT_BACK_ELSEWHERE]
            return [Event.HEARTBEAT_BACK]          # (a disarm in it is voted on as usual)
        return []

    def _reports(self) -> list:
        """The reports that arrived since the last look, in their order: (fields, t, n), with
        the fields each carries: a HEARTBEAT ``armed`` and ``offboard``, a CURRENT_MODE only
        ``offboard`` (it has no arming flag)."""
        out = []
        for st in (self.tel.heartbeat, self.tel.current_mode):
            if st is None or st.n <= self._seen_n:
                continue
            fields = (dataclasses.asdict(VehicleReport.of(st.msg)) if st is self.tel.heartbeat
                      else {"offboard": px4_main_mode(st.msg.custom_mode) == OFFBOARD_MAIN_MODE})
            out.append((fields, st.t, st.n))
        return sorted(out, key=lambda r: r[2])

    def _mode_events(self, altitude: float | None) -> list[Event]:
        """Arming and mode are voted on separately: only HEARTBEATs say whether the vehicle is
        armed, and a fresh report that answered the bridge's request confirms a mode."""
        if self.believed is None:
            return []
        for fields, t, n in self._reports():
            self._seen_n = n
            for field, value in fields.items():
                if self._vote(field, value, t, n):
                    events = self._changed(field, value, altitude)
                    if events:
                        return events
        return []

    def _vote(self, field: str, value: bool, t: float, n: int) -> bool:
        """Count one report of ``field``; True once a change of it is consistent."""
        if value == getattr(self.believed, field):
            self._runs.pop(field, None)
            return False
        run = self._runs.get(field)
        if run is None:
            self._runs[field] = run = (t, 1)
            if field == "offboard":
                self._ask_again()
        else:
            self._runs[field] = run = (run[0], run[1] + 1)
        since, count = run
        answered = field == "offboard" and self._asked_n is not None and n > self._asked_n
        return count >= 3 or (count >= 2 and (answered or t - since >= self.confirm_s))

    def _ask_again(self) -> None:
        """Ask for a fresh report of the mode (only from a vehicle that sends CURRENT_MODE)."""
        self._asked_n = None
        if self.ask is not None and self.tel.current_mode is not None:
            self._asked_n = self.tel.received
            self.ask()

    def _changed(self, field: str, value: bool, altitude) -> list[Event]:
        """Believe a consistent change of ``field``; the events it raises."""
        if field == "armed" and not value:
            if not self._on_ground(altitude):
                if self._contradiction:
                    return []
                self._contradiction = True
                return [Event.CONTRADICTION]
            self.believed, self._runs = dataclasses.replace(self.believed, armed=False), {}
            return [Event.DISARMED]
        self.believed = dataclasses.replace(self.believed, **{field: value})
        self._runs.pop(field, None)
        if field == "armed" or not self.believed.armed:
            return []
        return [Event.OFFBOARD_AGAIN if value else Event.TAKEOVER]

    def _on_ground(self, altitude: float | None) -> bool:
        ext = self.tel.ext_state
        if ext is not None:
            return ext.msg.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        return altitude is not None and altitude < self.ground_altitude
