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
  and the bridge asks for it at 10 Hz; the armed flag is the newest HEARTBEAT's); a change is
  believed when at least two consecutive reports spanning ``confirm_s`` say it, or three in a
  row, so one forged or corrupted report is outvoted by the next real one. A switch out of
  OFFBOARD by someone else while the link is fine is the pilot's TAKEOVER. A disarm is
  believed only when the vehicle is also on the ground (EXTENDED_SYS_STATE ON_GROUND, or the
  altitude below ``ground_altitude``); a disarm reported while it is flying is a
  CONTRADICTION, a link-integrity failure.
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.supervisor import Event
from firmware_bridge.telemetry import (
    OFFBOARD_MAIN_MODE,
    Telemetry,
    VehicleReport,
    px4_main_mode,
)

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
    """

    def __init__(self, telemetry: Telemetry, heartbeat_timeout_s: float, vehicle_lost_s: float,
                 confirm_s: float = 0.5, ground_altitude: float = 0.3):
        self.tel = telemetry
        self.heartbeat_timeout_s, self.vehicle_lost_s = heartbeat_timeout_s, vehicle_lost_s
        self.confirm_s, self.ground_altitude = confirm_s, ground_altitude
        self.heartbeat_lost = False
        self._lost_at_n = 0
        self.believed: VehicleReport | None = None      # None until the vehicle is armed
        self._seen_n = 0                                  # newest HEARTBEAT looked at
        self._run: tuple[VehicleReport, float, int] | None = None   # report, since, count
        self._contradiction = False

    def believe(self, report: VehicleReport) -> None:
        """Start watching from a report the bridge confirmed itself (after arming)."""
        self.believed, self._run, self._contradiction = report, None, False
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
            self.heartbeat_lost, self._run = False, None
            report = VehicleReport.of(tel.heartbeat.msg)
            if self.believed is not None and report.armed and not report.offboard:
                self.believed, self._seen_n = report, tel.heartbeat.n
                return [Event.HEARTBEAT_BACK_ELSEWHERE]
            return [Event.HEARTBEAT_BACK]          # (a disarm in it is voted on as usual)
        return []

    def _reports(self) -> list:
        """The mode reports that arrived since the last look, in their order: (report, t, n)."""
        tel, out = self.tel, []
        armed = VehicleReport.of(tel.heartbeat.msg).armed
        for st in (tel.heartbeat, tel.current_mode):
            if st is None or st.n <= self._seen_n:
                continue
            offboard = px4_main_mode(st.msg.custom_mode) == OFFBOARD_MAIN_MODE
            rep = VehicleReport.of(st.msg) if st is tel.heartbeat else VehicleReport(armed,
                                                                                     offboard)
            out.append((rep, st.t, st.n))
        return sorted(out, key=lambda r: r[2])

    def _mode_events(self, altitude: float | None) -> list[Event]:
        if self.believed is None:
            return []
        for report, t, n in self._reports():
            self._seen_n = n
            if report == self.believed:
                self._run = None
                continue
            if self._run is None or self._run[0] != report:
                self._run = (report, t, 1)
            else:
                self._run = (report, self._run[1], self._run[2] + 1)
            seen, since, count = self._run
            if count >= 3 or (count >= 2 and t - since >= self.confirm_s):
                return self._changed(self.believed, seen, altitude)
        return []

    def _changed(self, old: VehicleReport, new: VehicleReport, altitude) -> list[Event]:
        if old.armed and not new.armed:
            if not self._on_ground(altitude):
                if self._contradiction:
                    return []
                self._contradiction = True
                return [Event.CONTRADICTION]
            self.believed, self._run = new, None
            return [Event.DISARMED]
        self.believed, self._run = new, None
        if not new.armed:
            return []
        return [Event.OFFBOARD_AGAIN if new.offboard else Event.TAKEOVER]

    def _on_ground(self, altitude: float | None) -> bool:
        ext = self.tel.ext_state
        if ext is not None:
            return ext.msg.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        return altitude is not None and altitude < self.ground_altitude
