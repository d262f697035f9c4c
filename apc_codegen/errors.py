"""Typed errors of the offline stage; the CLI maps each class to an exit code."""

__all__ = ["ApcError", "DesignFileError", "CertificationError", "NumericalError"]


class ApcError(Exception):
    """Base class of every error apc reports to a user (never shown as a traceback)."""

    exit_code = 1


class DesignFileError(ApcError):
    """The design file is malformed: bad TOML, a missing key, wrong dimensions, a bad set."""

    exit_code = 2


class CertificationError(ApcError):
    """The design does not certify: a gain, a set or an assumption fails, with its margin."""

    exit_code = 3


class NumericalError(ApcError):
    """A numerical routine (LP, vertex enumeration) failed on well-formed input."""

    exit_code = 4
