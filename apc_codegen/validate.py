"""Checks of the command line before any work starts: output paths and flag values.

Every failure is a :class:`~apc_codegen.errors.UsageError` (exit 2) with the one-line message
``--flag: what (got X, want Y)``.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path

from apc_codegen.errors import UsageError, describe

__all__ = ["check_out_dir", "check_out_file", "check_flags", "FLAG_RANGES",
           "OneLineArgumentParser"]


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors (``apc design: error: ... (see apc design --help)``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and not p.is_symlink():
        if p.parent == p:
            break
        p = p.parent
    return p


def _writable(folder: Path) -> bool:
    """A file can be created in ``folder`` (tried: permissions, read-only mounts, root)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def check_out_dir(path, flag: str = "--out") -> Path:
    """``path`` can be a folder we write into: an existing folder, or one that can be created.

    Nothing is created; the first existing ancestor must be a writable folder.
    """
    text = str(path)
    if not text or "\x00" in text:
        raise UsageError(describe(flag, "not a folder name", text, "a folder path"))
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise UsageError(describe(flag, "is an existing file, not a folder", text,
                                  "a folder (existing or new)"))
    base = _first_existing(p)
    if not base.is_dir():
        raise UsageError(describe(flag, f"lies under the file {base}", text,
                                  "a folder path whose parents are folders"))
    if not _writable(base):
        raise UsageError(describe(flag, f"the folder {base} is not writable", text,
                                  "a folder you can write to"))
    return p


def check_out_file(path, flag: str, suffix: str | None = None) -> Path:
    """``path`` is a file we can create or overwrite (``suffix`` appended if missing)."""
    text = str(path)
    if not text or "\x00" in text:
        raise UsageError(describe(flag, "not a file name", text, "a file path"))
    p = Path(text)
    if suffix and p.suffix != suffix:
        p = p.with_name(p.name + suffix)
    if p.is_dir():
        raise UsageError(describe(flag, "is a folder", str(p), "a file path"))
    if p.exists():
        if not os.access(p, os.W_OK) or not _writable(p.parent):
            raise UsageError(describe(flag, "the file is not writable", str(p),
                                      "a file you can write"))
        return p
    base = _first_existing(p.parent)
    if not base.is_dir():
        raise UsageError(describe(flag, f"lies under the file {base}", str(p),
                                  "a path whose parents are folders"))
    if not _writable(base):
        raise UsageError(describe(flag, f"the folder {base} is not writable", str(p),
                                  "a path you can write to"))
    return p


#: Ranges of the numeric flags of every command, by argparse ``dest``:
#: (low, high, low open, high open); None is unbounded.
FLAG_RANGES = {
    # apc bench / campaign / sim
    "steps": (1, 10_000_000, False, False),
    "repeats": (2, 1000, False, False),
    "runs": (1, 100_000_000, False, False),
    "batch": (1, 1_000_000, False, False),
    "seed": (0, 2**63 - 1, False, False),
    "workers": (1, 1024, False, False),
    # apc bridge / replay / identify
    "target_system": (1, 255, False, False),
    "target_component": (0, 255, False, False),
    "duration_scale": (0.0, 1000.0, True, False),
    "hover_thrust": (0.0, 1.0, True, True),
    "thrust_model_factor": (0.0, 1.0, False, False),
    "max_fallback_steps": (1, 1_000_000, False, False),
    "max_delay": (0.0, 1.0, False, False),
    # apc mock-vehicle
    "speed_factor": (0.0, None, True, False),
    "duration": (0.0, None, True, False),
    "bungee_k": (0.0, 1e4, False, False),
    "bungee_l": (0.0, 1e3, False, False),
    "hover_throttle": (0.0, 1.0, True, True),
    "position": (-1e4, 1e4, False, False),
    "noise": (0.0, 100.0, False, False),
    "reference": (-1e4, 1e4, False, False),
}


def _values(value):
    if isinstance(value, (list, tuple)):
        for v in value:
            yield from _values(v)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield value


def _range_text(lo, hi, lo_open, hi_open) -> str:
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    return f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"


def check_flags(args, parser) -> None:
    """Every numeric flag of the parsed ``args`` is finite and inside :data:`FLAG_RANGES`.

    ``parser`` is the (sub)parser that parsed them, for the flags' spellings.
    """
    spelled = {a.dest: (a.option_strings[-1] if a.option_strings else a.dest)
               for a in getattr(parser, "_actions", [])}
    for dest, value in vars(args).items():
        if dest not in spelled or callable(value):
            continue
        flag = spelled[dest]
        for text in (value if isinstance(value, (list, tuple)) else [value]):
            if isinstance(text, str) and "\x00" in text:
                raise UsageError(describe(flag, "contains a NUL byte", text,
                                          "a path or value without NUL"))
        for v in _values(value):
            if isinstance(v, float) and not math.isfinite(v):
                raise UsageError(describe(flag, "not a finite number", v,
                                          "a finite number" + (
                                              f" in {_range_text(*FLAG_RANGES[dest])}"
                                              if dest in FLAG_RANGES else "")))
            if dest in FLAG_RANGES:
                lo, hi, lo_open, hi_open = FLAG_RANGES[dest]
                bad = (lo is not None and (v <= lo if lo_open else v < lo)) or \
                      (hi is not None and (v >= hi if hi_open else v > hi))
                if bad:
                    raise UsageError(describe(flag, "out of range", v,
                                              _range_text(lo, hi, lo_open, hi_open)))
