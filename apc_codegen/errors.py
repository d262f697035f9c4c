"""Typed errors of apc; the CLI maps each class to an exit code (README, "Exit codes").

Every message is one line, ``where: what (got X, want Y)``: :func:`describe` builds it.
"""

from __future__ import annotations

__all__ = ["ApcError", "DesignFileError", "UsageError", "CertificationError", "NumericalError",
           "describe", "short_repr"]


class ApcError(Exception):
    """Base class of every error apc reports to a user (never shown as a traceback)."""

    exit_code = 1


class DesignFileError(ApcError):
    """The design file is malformed: bad TOML, a missing key, wrong dimensions, a bad set."""

    exit_code = 2


class UsageError(ApcError):
    """Bad input other than a design file: a flag, an output path, a mission file, a log."""

    exit_code = 2


class CertificationError(ApcError):
    """The design does not certify: a gain, a set or an assumption fails, with its margin."""

    exit_code = 3


class NumericalError(ApcError):
    """A numerical routine (LP, vertex enumeration) failed on well-formed input."""

    exit_code = 4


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
