"""Typed errors of apc; the CLI maps each class to an exit code (README, "Exit codes").

Every message is one line, ``where: what (got X, want Y)``: :func:`describe` builds it.
"""

from __future__ import annotations

import enum

__all__ = ["ApcError", "DesignFileError", "UsageError", "CertificationError", "NumericalError",
           "UnsupportedDesignError", "ToolchainError", "EXIT_CODES", "BridgeResult",
           "BRIDGE_RESULTS",
           "result_exit_code", "describe", "short_repr"]


class ApcError(Exception):
    """Base class of every error apc reports to a user (never shown as a traceback)."""

    exit_code = 1


class DesignFileError(ApcError, ValueError):
    """The design file or artifact is malformed: bad TOML, a missing key, wrong dimensions."""

    exit_code = 2


class UsageError(ApcError, ValueError):
    """Bad input other than a design: a flag, an output path, a mission file, a log."""

    exit_code = 2


class CertificationError(ApcError, ValueError):
    """The design does not certify: a gain, a set or an assumption fails, with its margin.

    ``check`` names what failed and ``margin`` by how much (negative, or NaN where the
    failure has no size); :func:`apc_codegen.design.build.build_design` turns it into a
    failed check of the :class:`~apc_codegen.design.build.Design` it returns.
    """

    exit_code = 3

    def __init__(self, message: str, check: str = "design", margin: float = float("nan")):
        super().__init__(message)
        self.check, self.margin = check, margin


class NumericalError(ApcError, ArithmeticError):
    """A numerical routine (LP, DARE, vertex enumeration) failed on well-formed input."""

    exit_code = 4


class UnsupportedDesignError(ApcError, NotImplementedError):
    """A well-formed design outside what apc builds (e.g. a B_d that P_N cannot eliminate)."""

    exit_code = 9


class ToolchainError(ApcError, OSError):
    """A tool apc runs failed or is missing: the C compiler, make, QEMU, a source download."""

    exit_code = 10


#: Every exit status of every command, bridge included (README, "Exit codes"). The bridge's
#: results are named in the rows of their codes (:data:`BRIDGE_RESULTS`).
EXIT_CODES = {
    0: "success (bridge: completed, or stopped by the operator before or after a landing)",
    1: "a result that is not a success: replay did not reproduce the setpoints, a campaign run "
       "left X or U",
    2: "bad input: design file, artifact, flag, path, mission file or log",
    3: "the design does not certify",
    4: "numerical failure or internal error",
    5: "bridge: landed after a failsafe (landed-after-failsafe), the autopilot landed "
       "(autopilot-landed), or yielded to someone else (yielded)",
    6: "bridge: failed (failed: a command refused, two endpoints claiming the vehicle, a phase's "
       "time limit) or aborted by a second signal (aborted)",
    7: "bridge: vehicle lost in any phase (vehicle-lost: nothing from it for 5 s), no vehicle "
       "(no-vehicle: no HEARTBEAT within the connect time), or gave up waiting for the "
       "autopilot (gave-up: a command never acknowledged, no disarm after AUTO.LAND)",
    8: "campaign, sweep: the Dask cluster cannot be reached",
    9: "the design is well-formed but of a kind apc does not build",
    10: "a tool failed or is missing: compiler, make, QEMU, a source download",
    130: "interrupted (Ctrl-C)",
}

class BridgeResult(enum.StrEnum):
    """How a flight of the bridge ended (``Supervisor.result``; the summary's ``result`` is its
    value). Its exit code is its row of :data:`BRIDGE_RESULTS`."""

    COMPLETED = "completed"
    STOPPED = "stopped"
    LANDED_AFTER_FAILSAFE = "landed-after-failsafe"
    AUTOPILOT_LANDED = "autopilot-landed"
    YIELDED = "yielded"
    FAILED = "failed"
    ABORTED = "aborted"
    VEHICLE_LOST = "vehicle-lost"
    NO_VEHICLE = "no-vehicle"
    GAVE_UP = "gave-up"

    @property
    def exit_code(self) -> int:
        """The result's code of :data:`EXIT_CODES`."""
        return BRIDGE_RESULTS[self]


_R = BridgeResult
#: The bridge's results and their exit codes; each result is named in its code's row of
#: :data:`EXIT_CODES` (one cause, one code, in every phase of a flight).
BRIDGE_RESULTS = {_R.COMPLETED: 0, _R.STOPPED: 0, _R.LANDED_AFTER_FAILSAFE: 5,
                  _R.AUTOPILOT_LANDED: 5, _R.YIELDED: 5, _R.FAILED: 6, _R.ABORTED: 6,
                  _R.VEHICLE_LOST: 7, _R.NO_VEHICLE: 7, _R.GAVE_UP: 7}


def result_exit_code(result: BridgeResult | str) -> int:
    """The exit code of a bridge result (:data:`BRIDGE_RESULTS`), given as the enum or as its
    value (a summary's ``result``).

    Raises
    ------
    ValueError
        For a result that is none of :class:`BridgeResult` (a bug of the bridge, not of its
        input).
    """
    return BridgeResult(result).exit_code


def short_repr(value, limit: int = 60) -> str:
    """``repr`` of a value on one line, cut to ``limit`` characters."""
    if isinstance(value, float):
        text = f"{value:g}"
    else:
        text = repr(value)
    text = text.replace("\n", "\\n").replace("\r", "\\r")
    return text if len(text) <= limit else text[:limit - 3] + "..."


def describe(where: str, what: str, got=..., want: str | None = None) -> str:
    """The one-line message ``where: what (got X, want Y)``."""
    extra = []
    if got is not ...:
        extra.append(f"got {short_repr(got)}")
    if want is not None:
        extra.append(f"want {want}")
    return f"{where}: {what}" + (f" ({', '.join(extra)})" if extra else "")
