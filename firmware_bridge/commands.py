"""COMMAND_LONG with its COMMAND_ACK checked: one command in flight, retries, clear results.

PX4 answers every command with a COMMAND_ACK; ``TEMPORARILY_REJECTED`` (e.g. OFFBOARD before
the setpoint stream is long enough, a disarm in the air) is worth retrying, the other refusals
are not. A command without an ACK is re-sent with ``confirmation`` incremented, as the MAVLink
command protocol asks; one never acknowledged is *unanswered*, which is not a refusal (the
autopilot said nothing: lost, busy, or not the one listening).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["Status", "Commander", "result_name", "command_name"]


class Status(enum.Enum):
    """Where a command stands."""

    PENDING = "pending"
    ACCEPTED = "accepted"
    FAILED = "failed"              # refused by the autopilot
    UNANSWERED = "unanswered"      # no COMMAND_ACK after every attempt


def result_name(result: int) -> str:
    """``MAV_RESULT_*`` name of a result code."""
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else str(result)


def command_name(command: int) -> str:
    """``MAV_CMD_*`` name of a command id."""
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else str(command)


@dataclass
class _InFlight:
    command: int
    params: tuple
    sent_at: float = 0.0
    resend_at: float = 0.0
    attempts: int = 0
    confirmation: int = 0
    first_sent: float = 0.0


class Commander:
    """Sends one command at a time and follows its acknowledgement.

    Parameters
    ----------
    port : MavlinkPort
        The link.
    telemetry : Telemetry
        Where ACKs arrive.
    target : tuple of int
        Autopilot (system, component).
    ack_timeout : float
        Bridge-clock seconds to wait for an ACK before re-sending.
    retry_after : float
        Seconds between attempts after ``TEMPORARILY_REJECTED``.
    max_attempts : int
        Attempts before giving up.
    """

    def __init__(self, port, telemetry, target: tuple[int, int], ack_timeout: float = 0.5,
                 retry_after: float = 0.5, max_attempts: int = 10):
        self.port, self.telemetry, self.target = port, telemetry, target
        self.ack_timeout, self.retry_after = ack_timeout, retry_after
        self.max_attempts = max_attempts
        self._cmd: _InFlight | None = None
        self.last_error = ""
        self.acked_at = 0
        self.log: list[dict] = []

    def _send(self, cmd: _InFlight, now: float) -> None:
        p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
        msg = self.port.mav.command_long_encode(self.target[0], self.target[1], cmd.command,
                                                cmd.confirmation, *p)
        self.port.send(msg)
        if cmd.attempts == 0:
            cmd.first_sent = now
        cmd.sent_at, cmd.resend_at, cmd.attempts = now, now + self.ack_timeout, cmd.attempts + 1

    def run(self, command: int, params: tuple, now: float) -> Status:
        """Drive ``command``: send it (first call), then check its ACK on every call.

        Returns
        -------
        Status
            PENDING until it is accepted, FAILED when refused, UNANSWERED with no ACK after
            every attempt (:attr:`last_error` says which). :attr:`acked_at` is the arrival
            number of the last ACK, for :meth:`Telemetry.heartbeat_after`.
        """
        cmd = self._cmd
        if cmd is None or cmd.command != command or cmd.params != tuple(params):
            cmd = self._cmd = _InFlight(command, tuple(params))
            self._send(cmd, now)
            return Status.PENDING
        ack = self.telemetry.take_ack(command, cmd.sent_at)
        if ack is not None:
            self.acked_at = ack.n
            return self._on_ack(cmd, ack.msg.result, now)
        if now >= cmd.resend_at:
            if cmd.attempts >= self.max_attempts:
                self._fail(cmd, f"{command_name(command)}: no COMMAND_ACK after "
                                f"{cmd.attempts} attempts in {now - cmd.first_sent:.1f} s")
                return Status.UNANSWERED
            cmd.confirmation = min(255, cmd.confirmation + 1)
            self._send(cmd, now)
        return Status.PENDING

    def _on_ack(self, cmd: _InFlight, result: int, now: float) -> Status:
        self.log.append({"t": now, "command": command_name(cmd.command),
                         "param1": float(cmd.params[0]) if cmd.params else 0.0,
                         "result": result_name(result)})
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self._cmd = None
            return Status.ACCEPTED
        if result == mavlink.MAV_RESULT_IN_PROGRESS:
            cmd.resend_at = now + self.ack_timeout
            return Status.PENDING
        if result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED and cmd.attempts < self.max_attempts:
            cmd.resend_at = now + self.retry_after
            return Status.PENDING
        return self._fail(cmd, f"{command_name(cmd.command)} refused: {result_name(result)}")

    def _fail(self, cmd: _InFlight, why: str) -> Status:
        self._cmd = None
        self.last_error = why
        return Status.FAILED

    def cancel(self) -> None:
        """Forget the command in flight (its late ACK is then ignored)."""
        self._cmd = None
