"""Missions: a sequence of holds, each a reference (p_y, altitude) kept for a duration.

Built in (paper Section 4.2; references as (p_y, -p_z) = (p_y, altitude) in metres):

- ``hover``: (0, 1.6) for 60 s;
- ``wind-test`` (4.2.1): A (-1, 2) for 30 s -> B (-1, 1) for 50 s -> C (1, 1) for 40 s;
- ``bungee-test`` (4.2.2): D (0, 2) for 50 s -> E (-0.5, 2) for 70 s -> F (-0.5, 1.5) for 50 s.

The paper gives no duration for the last hold; 40 s and 50 s leave the slow closed loop
(ρ(A_K) = 0.9895, a time constant of about 3 s) time to settle. Mission time starts at the
hand-over from take-off to APC, so the first hold includes the approach to its reference.

A mission file is TOML (or JSON with the same structure)::

    name = "box"
    [[holds]]
    p_y = 0.0
    altitude = 1.6
    duration = 20.0      # seconds
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from apc_codegen.errors import ApcError

__all__ = ["Hold", "Mission", "MissionError", "BUILTIN_MISSIONS", "load_mission"]


class MissionError(ApcError):
    """A mission name or file is malformed."""

    exit_code = 2


@dataclass(frozen=True)
class Hold:
    """One reference (p_y [m], altitude [m]) held for ``duration`` seconds."""

    p_y: float
    altitude: float
    duration: float

    def reference(self, hover_altitude: float) -> np.ndarray:
        """The design's output reference r = (p_y, -(altitude - hover_altitude))."""
        return np.array([self.p_y, -(self.altitude - hover_altitude)])


@dataclass(frozen=True)
class Mission:
    """A named sequence of holds."""

    name: str
    holds: tuple[Hold, ...]

    @property
    def duration(self) -> float:
        """Total duration [s]."""
        return sum(h.duration for h in self.holds)

    def scaled(self, factor: float) -> "Mission":
        """The same mission with every duration multiplied by ``factor`` (> 0)."""
        if not (math.isfinite(factor) and factor > 0):
            raise MissionError(f"--duration-scale must be positive, got {factor}")
        return replace(self, holds=tuple(replace(h, duration=h.duration * factor)
                                         for h in self.holds))

    def hold_at(self, t: float) -> int | None:
        """Index of the hold active at mission time ``t`` (None once the mission is over)."""
        end = 0.0
        for i, h in enumerate(self.holds):
            end += h.duration
            if t < end:
                return i
        return None

    def hold_ends(self) -> list[float]:
        """Mission time at which each hold ends."""
        return list(np.cumsum([h.duration for h in self.holds]))


BUILTIN_MISSIONS = {
    "hover": Mission("hover", (Hold(0.0, 1.6, 60.0),)),
    "wind-test": Mission("wind-test", (Hold(-1.0, 2.0, 30.0), Hold(-1.0, 1.0, 50.0),
                                       Hold(1.0, 1.0, 40.0))),
    "bungee-test": Mission("bungee-test", (Hold(0.0, 2.0, 50.0), Hold(-0.5, 2.0, 70.0),
                                           Hold(-0.5, 1.5, 50.0))),
}


def _hold(i: int, entry) -> Hold:
    if not isinstance(entry, dict):
        raise MissionError(f"holds[{i}] must be a table with p_y, altitude, duration")
    missing = {"p_y", "altitude", "duration"} - set(entry)
    unknown = set(entry) - {"p_y", "altitude", "duration"}
    if missing or unknown:
        raise MissionError(f"holds[{i}]: missing {sorted(missing)}, unknown {sorted(unknown)}")
    try:
        hold = Hold(float(entry["p_y"]), float(entry["altitude"]), float(entry["duration"]))
    except (TypeError, ValueError):
        raise MissionError(f"holds[{i}]: p_y, altitude and duration must be numbers") from None
    if not all(math.isfinite(v) for v in (hold.p_y, hold.altitude, hold.duration)):
        raise MissionError(f"holds[{i}]: values must be finite")
    if hold.duration <= 0 or hold.altitude <= 0:
        raise MissionError(f"holds[{i}]: duration and altitude must be positive")
    return hold


def _read(path: Path) -> dict:
    try:
        text = path.read_text()
        return json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except OSError as exc:
        raise MissionError(f"mission file {path}: {exc.strerror}") from None
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise MissionError(f"mission file {path}: {exc}") from None


def load_mission(spec: str, duration_scale: float = 1.0) -> Mission:
    """A built-in mission by name, or a mission file, scaled in time.

    Parameters
    ----------
    spec : str
        ``hover``, ``wind-test``, ``bungee-test`` or the path of a TOML/JSON mission file.
    duration_scale : float
        Factor on every hold duration (``--duration-scale``).

    Raises
    ------
    MissionError
        If the name is unknown and no such file exists, or the file is malformed.
    """
    if spec in BUILTIN_MISSIONS:
        return BUILTIN_MISSIONS[spec].scaled(duration_scale)
    path = Path(spec)
    if not path.is_file():
        raise MissionError(f"mission {spec!r}: not one of {sorted(BUILTIN_MISSIONS)} and no "
                           "such file")
    body = _read(path)
    holds = body.get("holds")
    if not isinstance(holds, list) or not holds:
        raise MissionError(f"mission file {path}: needs a non-empty [[holds]] list")
    mission = Mission(str(body.get("name", path.stem)),
                      tuple(_hold(i, h) for i, h in enumerate(holds)))
    return mission.scaled(duration_scale)
