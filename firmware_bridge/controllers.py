"""The controllers the bridge can fly, behind one small interface.

- ``c``: the generated C controller (:class:`apc_codegen.emit.binding.GeneratedController`), the
  default and the one the paper's timing refers to;
- ``python``: the Python reference of Algorithm 1
  (:class:`apc_codegen.qp.controller.ApcController`);
- ``zero-estimate``: the reference with the disturbance estimate forced to zero (d̂ ≡ 0), the
  paper's comparison of Section 4.2.1.

Every controller is reset with the observer state that makes the estimate start from a given
value, ``z(0) = d̂(0) - L x(0)`` (DOB 4b: d̂ = z + L x), so a hand-over at a state far from the
origin does not start with a spurious estimate of ``L x``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from apc_codegen.design.artifact import Artifact, load_artifact
from apc_codegen.emit.binding import GeneratedController
from apc_codegen.qp.controller import MODULES, ApcController, StepResult

__all__ = ["Controller", "Algorithm1", "FlownController", "CONTROLLER_KINDS", "make_controller",
           "MODULES", "StepResult"]

CONTROLLER_KINDS = ("c", "python", "zero-estimate")


@runtime_checkable
class Algorithm1(Protocol):
    """An implementation of Algorithm 1 (the generated C controller, the Python reference):
    restarted with the observer state ``z0``, stepped at a state towards a reference."""

    def reset(self, z0=None) -> None:
        """Restart with observer state ``z0`` (zero by default)."""

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of one QP."""

    def step(self, x, r) -> StepResult:
        """One step: u in U, and what the step found."""

    def close(self) -> None:
        """Release what the controller holds."""


@runtime_checkable
class Controller(Protocol):
    """What the bridge flies (:class:`FlownController`, or a test flight's controller such as
    :class:`firmware_bridge.identify.ExcitationController`): reset at a state with a given
    estimate d̂(0), stepped once per period."""

    kind: str
    art: Artifact

    def reset(self, x, d_hat0=None) -> None:
        """Restart at state ``x`` with d̂(0) = ``d_hat0`` (zero by default)."""

    def step(self, x, r) -> StepResult:
        """One step at ``x`` towards ``r`` (u in U; a failure is reported, never raised)."""

    def close(self) -> None:
        """Release what the controller holds."""


class FlownController:
    """An :class:`Algorithm1` as the bridge flies it (a :class:`Controller`): reset at a state
    with a given estimate, its iterations capped on demand.

    Parameters
    ----------
    kind : str
        One of :data:`CONTROLLER_KINDS`.
    folder : path
        The generated controller's folder (``c``), or any design artifact (the others).
    """

    def __init__(self, kind: str, folder: str | Path):
        if kind not in CONTROLLER_KINDS:
            raise ValueError(f"controller {kind!r}: expected one of {CONTROLLER_KINDS}")
        self.kind = kind
        self.art: Artifact = load_artifact(folder)
        self._inner: Algorithm1 = (
            GeneratedController(folder) if kind == "c" else
            ApcController(self.art, zero_estimate=kind == "zero-estimate"))

    def reset(self, x, d_hat0=None) -> None:
        """Restart Algorithm 1 with d̂(0) = ``d_hat0`` (zero by default) at state ``x``."""
        d = np.zeros(self.art.nd) if d_hat0 is None else np.asarray(d_hat0, float)
        self._inner.reset(d - self.art.L @ np.asarray(x, float))

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of one QP (tests force fallbacks with it)."""
        self._inner.set_max_iter(qp, max_iter)

    def step(self, x, r) -> StepResult:
        """One step of Algorithm 1 (u in U; a failed P_N is reported, never raised)."""
        return self._inner.step(x, r)

    def close(self) -> None:
        """Release the controller (the C workspace)."""
        self._inner.close()


def make_controller(kind: str, folder: str | Path) -> FlownController:
    """A controller by name (:data:`CONTROLLER_KINDS`) for the design in ``folder``."""
    return FlownController(kind, folder)
