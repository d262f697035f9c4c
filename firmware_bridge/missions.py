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

from apc_codegen.design.config import read_text_file
from apc_codegen.errors import UsageError, describe, short_repr
from firmware_bridge.conventions import MISSION_HOLDS

__all__ = ["Hold", "Mission", "MissionError", "BUILTIN_MISSIONS", "load_mission"]


class MissionError(UsageError):
    """A mission name or file is malformed (exit 2)."""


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
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or \
                not (math.isfinite(factor) and factor > 0):
            raise MissionError(describe("--duration-scale", "not a positive number", factor,
                                        "a finite number > 0"))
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


BUILTIN_MISSIONS = {name: Mission(name, tuple(Hold(*h) for h in holds))
                    for name, holds in MISSION_HOLDS.items()}
"""The built-in missions (:data:`.conventions.MISSION_HOLDS`)."""


#: Ranges of a hold's numbers: (low, high, low open) in m, m and s. A mission is flown
#: indoors (the paper's 3 x 3 m room): 1 km and a day are generous bounds, not limits.
HOLD_RANGES = {"p_y": (-1000.0, 1000.0, False), "altitude": (0.0, 1000.0, True),
               "duration": (0.0, 86400.0, True)}


def _hold(where: str, i: int, entry) -> Hold:
    here = f"{where}: holds[{i}]"
    if not isinstance(entry, dict):
        raise MissionError(describe(here, "expected a table", entry,
                                    "{p_y = ..., altitude = ..., duration = ...}"))
    missing = {"p_y", "altitude", "duration"} - set(entry)
    unknown = set(entry) - {"p_y", "altitude", "duration"}
    if missing or unknown:
        raise MissionError(f"{here}: missing {sorted(missing)}, unknown {sorted(unknown)} "
                           "(want exactly p_y, altitude, duration)")
    values = {}
    for key, (lo, hi, lo_open) in HOLD_RANGES.items():
        v = entry[key]
        want = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MissionError(describe(f"{here}.{key}", "expected a number", v, want))
        if not math.isfinite(v) or (v <= lo if lo_open else v < lo) or v > hi:
            raise MissionError(describe(f"{here}.{key}", "out of range", v, want))
        values[key] = float(v)
    return Hold(values["p_y"], values["altitude"], values["duration"])


def _read(path: Path) -> dict:
    text = read_text_file(path, "mission file", MissionError, limit=1 << 20)
    try:
        return json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except RecursionError:
        raise MissionError(f"{path}: malformed mission file: nested too deeply") from None
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise MissionError(f"{path}: malformed mission file ({exc})") from None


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
    if not isinstance(body, dict):
        raise MissionError(describe(str(path), "expected a table with name and holds",
                                    type(body).__name__, '{"name": ..., "holds": [...]}'))
    holds = body.get("holds")
    if not isinstance(holds, list) or not holds or len(holds) > 10000:
        raise MissionError(describe(str(path), "needs a non-empty [[holds]] list",
                                    short_repr(holds), "1 to 10000 holds"))
    name = body.get("name", path.stem)
    if not isinstance(name, str) or not name or len(name) > 64 or not name.isprintable():
        raise MissionError(describe(f"{path}: name", "expected a short printable string", name,
                                    'e.g. "box"'))
    mission = Mission(name, tuple(_hold(str(path), i, h) for i, h in enumerate(holds)))
    return mission.scaled(duration_scale)
