"""A ground station beside the bridge: QGroundControl sees the vehicle through the companion
computer's one link, and sees what APC does.

``apc bridge --gcs udpout:127.0.0.1:14550`` (or ``udpin:HOST:PORT`` to wait for the station)
makes the bridge a router in the style of mavlink-router and MAVProxy's ``--out``:

- every CRC-valid packet the vehicle sends on the bridge's link goes to the station, as it came
  (:meth:`GcsLink.from_vehicle`);
- every CRC-valid packet the station sends goes to the vehicle, as it came
  (:meth:`GcsLink.to_vehicle`): the station's mode switch, its parameter and mission traffic;
  nothing the station sends is echoed back to it, and the bridge's own setpoints and commands go
  to the vehicle only;
- APC's internals go to the station alone, at :data:`TELEMETRY_HZ`: NAMED_VALUE_FLOAT
  (:data:`VALUE_NAMES`) and one DEBUG_FLOAT_ARRAY named ``apc`` (:data:`ARRAY_FIELDS`), which
  QGroundControl's MAVLink inspector and PlotJuggler plot live.

The station is an endpoint of the bridge's choosing, loopback unless ``--allow-remote``; a
``udpin`` station is pinned to the first address that speaks to it. A station that goes away
costs nothing: its datagrams stop, the bridge flies on.
"""

from __future__ import annotations

import math
import socket

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.link import Endpoint, frame_problem
from firmware_bridge.mavlink_io import parse_datagram

__all__ = ["GcsLink", "VALUE_NAMES", "ARRAY_FIELDS", "TELEMETRY_HZ", "apc_values"]

#: How often APC's values go to the station [Hz].
TELEMETRY_HZ = 10.0
#: NAMED_VALUE_FLOAT names (MAVLink allows 10 characters) and what each is.
VALUE_NAMES = {
    "apc_dhat_y": "d̂ lateral, as an acceleration [m/s²]",
    "apc_dhat_z": "d̂ vertical (down), as an acceleration [m/s²]",
    "apc_rf_y": "r_f⁰ lateral: the reference APC steers to [m]",
    "apc_rf_alt": "r_f⁰ as an altitude [m]",
    "apc_fallbk": "1 on a step that flew the certified shifted solution (A.1)",
    "apc_sat": "1 on a step whose input was saturated to U",
    "apc_stepus": "the controller's step time [µs]",
    "apc_phase": "the bridge's phase (firmware_bridge.supervisor.Phase)",
}
#: DEBUG_FLOAT_ARRAY ``apc``: its first entries, in order.
ARRAY_FIELDS = ("d_hat_y", "d_hat_z", "r_f_y", "r_f_alt", "fallback", "saturated", "step_us",
                "phase", "u_roll", "u_thrust_dev")


def apc_values(row: dict, period: float, hover_altitude: float) -> dict:
    """The telemetry of one step record of the bridge (NaN where the step has none)."""
    def get(key, i=None):
        v = row.get(key)
        if v is None:
            return math.nan
        return float(v if i is None else np.asarray(v, float)[i])
    return {"d_hat_y": get("d_hat", 2) / period, "d_hat_z": get("d_hat", 3) / period,
            "r_f_y": get("r_f", 0), "r_f_alt": hover_altitude - get("r_f", 1),
            "fallback": get("fallback"), "saturated": get("saturated"),
            "step_us": get("t_step_us"), "phase": get("phase"), "u_roll": get("u", 0),
            "u_thrust_dev": get("u", 1)}


class GcsLink:
    """The station's UDP endpoint (see the module doc).

    Parameters
    ----------
    endpoint : str
        ``udpout:HOST:PORT`` (send to a station listening there, QGroundControl's 14550) or
        ``udpin:HOST:PORT`` (bind, answer the first station that speaks).
    allow_remote : bool
        Accept a host that is not loopback.
    system_id, component_id : int
        The ids APC's values are sent with (the bridge's).
    """

    def __init__(self, endpoint: str, allow_remote: bool = False, system_id: int = 255,
                 component_id: int = 191):
        self.endpoint = Endpoint.parse(endpoint, allow_remote)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if self.endpoint.mode == "udpin":
            self.sock.bind((self.endpoint.host, self.endpoint.port))
            self.peer: tuple | None = None
        else:
            self.sock.bind((self.endpoint.host, 0))
            self.peer = (self.endpoint.host, self.endpoint.port)
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.counts = {"to_gcs": 0, "from_gcs": 0, "apc_values": 0, "dropped": 0,
                       "send_errors": 0}
        self._last_values = -math.inf
        self._t0: float | None = None

    def write(self, buf: bytes) -> None:
        """pymavlink's file interface: one packet to the station."""
        if self.peer is None:
            self.counts["dropped"] += 1
            return
        try:
            self.sock.sendto(bytes(buf), self.peer)
        except OSError:
            self.counts["send_errors"] += 1

    def from_vehicle(self, packet: bytes) -> None:
        """A packet the vehicle sent: to the station, as it came."""
        self.write(packet)
        self.counts["to_gcs"] += 1

    def to_vehicle(self) -> list[bytes]:
        """The station's CRC-valid packets received since the last call (raw, to forward)."""
        out: list[bytes] = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)      # non-blocking: empty raises
            except OSError:
                return out
            if self.endpoint.mode == "udpin":
                if self.peer is None:
                    self.peer = addr                      # pinned: the first station
                elif addr != self.peer:
                    continue
            elif addr != self.peer:
                continue
            if frame_problem(data) is not None:
                continue
            msgs, _ = parse_datagram(self.mav, data)
            for m in msgs:
                if isinstance(m, (mavlink.MAVLink_bad_data, mavlink.MAVLink_unknown)):
                    continue
                out.append(bytes(m.get_msgbuf()))
                self.counts["from_gcs"] += 1

    def values_due(self, now: float) -> bool:
        """Whether APC's values are due at the bridge's clock ``now`` [s] (the vehicle's in
        lockstep): at most :data:`TELEMETRY_HZ`."""
        return now - self._last_values >= 1.0 / TELEMETRY_HZ - 1e-3

    def send_values(self, values: dict, now: float) -> None:
        """APC's values to the station (when :meth:`values_due`); their time stamps count
        from the first."""
        self._last_values = now
        if self._t0 is None:
            self._t0 = now
        boot_ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        for name, key in zip(VALUE_NAMES, ARRAY_FIELDS):      # the array's first entries
            self.mav.named_value_float_send(boot_ms, name.encode(), float(values[key]))
        array = [float(values[k]) for k in ARRAY_FIELDS] + [math.nan] * (58 - len(ARRAY_FIELDS))
        self.mav.debug_float_array_send(int((now - self._t0) * 1e6), b"apc", 1, array)
        self.counts["apc_values"] += 1

    def close(self) -> None:
        self.sock.close()
