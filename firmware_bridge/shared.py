"""What the bridge and the mocked vehicle both need: attitude quaternions, the signing key, a
UDP bind that names its address when it fails.

The bridge never imports :mod:`firmware_bridge.mock`; the mock and the bridge share these.
"""

from __future__ import annotations

import hashlib
import math
import socket

__all__ = ["euler_from_quaternion", "quaternion_from_euler", "parse_signing_key", "bind_udp",
           "EARTH_RADIUS", "SIH_HOME"]

#: Mean Earth radius [m] of PX4's local projection (CONSTANTS_RADIUS_OF_EARTH).
EARTH_RADIUS = 6371000.0
#: PX4 SIH's default home (lat [deg], lon [deg], alt [m] AMSL), as its ground truth reports it.
SIH_HOME = (47.3977432, 8.5455942, 489.399)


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
