"""The vehicle's conventions, which the bridge and the mocked vehicle both follow.

PX4's flight modes and HEARTBEAT flags, the built-in missions' holds (paper Section 4.2),
``HOST:PORT`` endpoints (loopback unless allowed), MAVLink 2 signing (its key and epoch),
attitude quaternions and the local frame about a geodetic origin, and a UDP bind that names its
address when it fails.

This module is the lowest layer of the vehicle side: it imports nothing of the project, so the
bridge, the mock (which the bridge never imports) and the closed-loop scenarios of
:mod:`apc_codegen.sim` all take these from here.
"""

from __future__ import annotations

import enum
import hashlib
import ipaddress
import math
import socket
import time

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["Mode", "OFFBOARD_MAIN_MODE", "AUTO_MAIN_MODE", "px4_main_mode", "px4_sub_mode",
           "FORCE_DISARM_MAGIC", "MISSION_HOLDS", "WIND_TEST_HOLDS", "parse_host_port",
           "SIGNING_EPOCH", "parse_signing_key", "enable_signing", "euler_from_quaternion",
           "quaternion_from_euler", "local_from_geodetic", "geodetic_from_local", "bind_udp",
           "EARTH_RADIUS", "SIH_HOME"]

# -- PX4's modes --------------------------------------------------------------------------------

OFFBOARD_MAIN_MODE = 6
"""PX4's custom main mode of OFFBOARD (``custom_mode = 6 << 16``)."""
AUTO_MAIN_MODE = 4
"""PX4's custom main mode of the AUTO modes (sub modes: TAKEOFF 2, LOITER 3, LAND 6)."""
FORCE_DISARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air (PX4)."""

_AUTO_FLAGS = (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
               | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
_MANUAL_FLAGS = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED


def px4_main_mode(custom_mode: int) -> int:
    """PX4's main mode from HEARTBEAT.custom_mode (bits 16..23)."""
    return (int(custom_mode) >> 16) & 0xFF


def px4_sub_mode(custom_mode: int) -> int:
    """PX4's sub mode from HEARTBEAT.custom_mode (bits 24..31)."""
    return (int(custom_mode) >> 24) & 0xFF


class Mode(enum.Enum):
    """PX4's flight modes (those the bridge asks for and the mock implements), as
    ``(main_mode, sub_mode)``."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (AUTO_MAIN_MODE, 2)
    AUTO_LOITER = (AUTO_MAIN_MODE, 3)
    AUTO_LAND = (AUTO_MAIN_MODE, 6)
    OFFBOARD = (OFFBOARD_MAIN_MODE, 0)
    STABILIZED = (7, 0)

    @property
    def main_mode(self) -> int:
        """PX4 custom main mode."""
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        """PX4 custom sub mode (AUTO only)."""
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode in PX4's encoding: ``main << 16 | sub << 24``."""
        return (self.main_mode << 16) | (self.sub_mode << 24)

    @property
    def base_flags(self) -> int:
        """HEARTBEAT.base_mode flags of this mode (without SAFETY_ARMED)."""
        auto = self.main_mode in (AUTO_MAIN_MODE, OFFBOARD_MAIN_MODE)
        return mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_AUTO_FLAGS if auto else _MANUAL_FLAGS)

    @property
    def set_mode_params(self) -> tuple[int, int, int]:
        """The first three parameters of MAV_CMD_DO_SET_MODE that ask for this mode
        (base mode with CUSTOM_MODE_ENABLED, main mode, sub mode)."""
        return (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.main_mode, self.sub_mode)

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int = 0) -> "Mode | None":
        """The mode of a DO_SET_MODE request, or None if it is none of these."""
        for m in cls:
            if m.main_mode == main_mode and (main_mode != AUTO_MAIN_MODE or m.sub_mode == sub_mode):
                return m
        return None

    @classmethod
    def of_custom_mode(cls, custom_mode: int) -> "Mode | None":
        """The mode of a HEARTBEAT.custom_mode, or None if it is none of these."""
        return cls.from_px4(px4_main_mode(custom_mode), px4_sub_mode(custom_mode))


# -- the missions' holds ------------------------------------------------------------------------

MISSION_HOLDS = {
    "hover": ((0.0, 1.6, 60.0),),
    "wind-test": ((-1.0, 2.0, 30.0), (-1.0, 1.0, 50.0), (1.0, 1.0, 40.0)),
    "bungee-test": ((0.0, 2.0, 50.0), (-0.5, 2.0, 70.0), (-0.5, 1.5, 50.0)),
}
"""The built-in missions' holds, each ``(p_y [m], altitude [m], duration [s])`` (paper
Section 4.2: the wind test A -> B -> C, the bungee test D -> E -> F; the paper gives no
duration for the last hold)."""
WIND_TEST_HOLDS = MISSION_HOLDS["wind-test"]
"""The wind test's holds A (-1, 2) 30 s, B (-1, 1) 50 s, C (1, 1) 40 s."""

# -- endpoints ----------------------------------------------------------------------------------


def parse_host_port(host: str, port, where: str, allow_remote: bool = False,
                    remote_hint: str = "pass --allow-remote to fly a vehicle on another host"
                    ) -> tuple[str, int]:
    """A ``(host, port)`` address: an IP address (``localhost`` read as 127.0.0.1), loopback
    unless ``allow_remote``, the port a number in 0..65535.

    Raises
    ------
    ValueError
        ``where: ...`` naming what is wrong (``remote_hint`` for a host that is not loopback).
    """
    host = "127.0.0.1" if host == "localhost" else str(host)
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        raise ValueError(f"{where}: {host!r} is not an IP address") from None
    if not loopback and not allow_remote:
        raise ValueError(f"{where}: {host} is not a loopback address; {remote_hint}")
    text = str(port)
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise ValueError(f"{where}: port {port!r} is not in 0..65535")
    return host, int(text)


# -- signing ------------------------------------------------------------------------------------

SIGNING_EPOCH = 1420070400
"""MAVLink 2 signing timestamps count 10 µs from 2015-01-01 00:00 UTC."""


def enable_signing(mav, key: bytes, link_id: int = 0) -> None:
    """Sign everything ``mav`` (a pymavlink ``MAVLink``) sends with ``key`` and accept only
    correctly signed packets; the timestamp starts at now, in 10 µs since
    :data:`SIGNING_EPOCH`."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.allow_unsigned_callback = None
    mav.signing.timestamp = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 1e5)


def euler_from_quaternion(q) -> tuple[float, float, float]:
    """ZYX Euler angles of a unit quaternion ``(w, x, y, z)`` (MAVLink's order).

    Parameters
    ----------
    q : sequence of float
        Quaternion; it is normalised here.

    Returns
    -------
    tuple of float
        ``(roll, pitch, yaw)`` [rad].

    Raises
    ------
    ValueError
        If the quaternion is not finite or has (near) zero norm.
    """
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError(f"quaternion {tuple(q)} is not a finite non-zero quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_from_euler(roll: float, pitch: float,
                          yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of ZYX Euler angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


# -- frames -------------------------------------------------------------------------------------

#: Mean Earth radius [m] of PX4's local projection (CONSTANTS_RADIUS_OF_EARTH).
EARTH_RADIUS = 6371000.0
#: PX4 SIH's default home (lat [deg], lon [deg], alt [m] AMSL), as its ground truth reports it.
SIH_HOME = (47.3977432, 8.5455942, 489.399)


def local_from_geodetic(lat: float, lon: float, alt: float,
                        origin: tuple[float, float, float]) -> tuple[float, float, float]:
    """NED position [m] of a geodetic point (deg, deg, m AMSL) about ``origin`` (PX4's local
    projection, flat about the origin)."""
    lat0, lon0, alt0 = origin
    return (math.radians(lat - lat0) * EARTH_RADIUS,
            math.radians(lon - lon0) * EARTH_RADIUS * math.cos(math.radians(lat0)),
            -(alt - alt0))


def geodetic_from_local(north: float, east: float,
                        origin: tuple[float, float, float]) -> tuple[float, float]:
    """Latitude and longitude [deg] of a local (north, east) position [m] about ``origin``
    (the inverse of :func:`local_from_geodetic`)."""
    lat0, lon0, _ = origin
    return (lat0 + math.degrees(north / EARTH_RADIUS),
            lon0 + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(lat0)))))


# -- signing key and sockets --------------------------------------------------------------------

def parse_signing_key(text: str | bytes | None) -> bytes | None:
    """A 32-byte MAVLink 2 signing key from 64 hex digits or a passphrase (sha256 of it).

    Parameters
    ----------
    text : str, bytes or None
        64 hexadecimal digits, any other passphrase, or 32 raw bytes; None disables signing.
    """
    if text is None:
        return None
    if isinstance(text, (bytes, bytearray)):
        if len(text) != 32:
            raise ValueError(f"a raw signing key must be 32 bytes, got {len(text)}")
        return bytes(text)
    s = str(text).strip()
    if not s:
        raise ValueError("the signing key is empty")
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    return hashlib.sha256(s.encode("utf-8")).digest()


def bind_udp(sock: socket.socket, address: tuple[str, int], where: str) -> None:
    """Bind ``sock`` to ``address``; an OSError names the flag and the address.

    Raises
    ------
    OSError
        ``where: cannot bind UDP HOST:PORT (got Address already in use, want ...)``.
    """
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        host, port = address
        why = exc.strerror or type(exc).__name__
        raise OSError(f"{where}: cannot bind UDP {host}:{port} (got {why}, want a port no "
                      "other program holds: another bridge, mock or PX4 may have it)") from None
