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

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from apc_codegen.design.artifact import Artifact, load_artifact
from apc_codegen.emit.binding import GeneratedController
from apc_codegen.qp.controller import MODULES, ApcController

__all__ = ["ControlStep", "CController", "PythonController", "CONTROLLER_KINDS",
           "make_controller", "MODULES"]

CONTROLLER_KINDS = ("c", "python", "zero-estimate")


@dataclass(frozen=True)
class ControlStep:
    """One step of a controller.

    Attributes
    ----------
    u : numpy.ndarray
        (φ_c [rad], 1 - T/(m g)), saturated to U by the controller.
    ok : bool
        P_N was solved and its solution met the certified rows (no fallback).
    fallback : bool
        u comes from the shifted previous solution (A.1), or no solution exists yet.
    fallback_count : int
        Consecutive fallback steps.
    no_solution : bool
        P_N failed before any solution existed (u is zero and must not be flown).
    d_hat, d_f, r_f, x_s, u_s : numpy.ndarray
        Estimate, its projection (P_d), reachable reference (P_r), steady target of P_N.
    iterations : int
        Iterations of P_N.
    modules_us : dict
        Time of each module of :data:`MODULES` [µs] (NaN where the controller cannot tell).
    saturated : bool
        The control law (12) left U and ``u`` is its saturation to U.
    input_excess : float
        How far the unsaturated input lay outside U (0 inside; see
        :mod:`apc_codegen.design.saturation`).
    u_unsat : numpy.ndarray, optional
        The control law (12) before the saturation.
    """

    u: np.ndarray
    ok: bool
    fallback: bool
    fallback_count: int
    no_solution: bool
    d_hat: np.ndarray
    d_f: np.ndarray
    r_f: np.ndarray
    x_s: np.ndarray
    u_s: np.ndarray
    iterations: int
    modules_us: dict = field(default_factory=dict)
    saturated: bool = False
    input_excess: float = 0.0
    u_unsat: np.ndarray | None = None


class CController:
    """The generated C controller of a ``generated/<design>/`` folder.

    Parameters
    ----------
    folder : path
        Generated controller folder (``design.json`` and ``libapc.so``).
    """

    kind = "c"

    def __init__(self, folder: str | Path):
        self.art: Artifact = load_artifact(folder)
        self._c = GeneratedController(folder)

    def reset(self, x, d_hat0=None) -> None:
        """Restart Algorithm 1 with d̂(0) = ``d_hat0`` (zero by default) at state ``x``."""
        self._c.reset(_z0(self.art, x, d_hat0))

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of one QP (tests force fallbacks with it)."""
        self._c.set_max_iter(qp, max_iter)

    def step(self, x, r) -> ControlStep:
        """One step of Algorithm 1 in C."""
        u, info = self._c.step(x, r)
        t = {"observer": info["t_observer_us"], "reference": info["t_reference_us"],
             "controller": info["t_controller_us"], "step": info["t_step_us"]}
        return ControlStep(u, info["rc"] == 0, info["fallback"], info["fallback_count"],
                           info["rc"] < 0, info["d_hat"], info["d_f"], info["r_f"],
                           info["x_s"], info["u_s"], info["p_n"]["iterations"], t,
                           info["saturated"], info["input_excess"], info["u_unsat"])

    def close(self) -> None:
        """Release the controller's workspace in the library."""
        self._c.close()


class PythonController:
    """The Python reference controller (OSQP), optionally with d̂ ≡ 0.

    Parameters
    ----------
    folder : path
        Design artifact (``design.json`` or its folder).
    zero_estimate : bool
        Force the disturbance estimate to zero (the paper's comparison).
    """

    def __init__(self, folder: str | Path, zero_estimate: bool = False):
        self.art: Artifact = load_artifact(folder)
        self.zero_estimate = zero_estimate
        self.kind = "zero-estimate" if zero_estimate else "python"
        self._ctrl: ApcController | None = None
        self._fallbacks = 0

    def reset(self, x, d_hat0=None) -> None:
        """Restart Algorithm 1 with d̂(0) = ``d_hat0`` (zero by default) at state ``x``."""
        self._ctrl = ApcController(self.art, _z0(self.art, x, d_hat0),
                                   zero_estimate=self.zero_estimate)
        self._fallbacks = 0

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of one QP's OSQP workspace."""
        self._controller().solvers[qp].solver.update_settings(max_iter=int(max_iter))

    def _controller(self) -> ApcController:
        if self._ctrl is None:
            raise RuntimeError("reset() the controller before stepping it")
        return self._ctrl

    def step(self, x, r) -> ControlStep:
        """One step of Algorithm 1 in Python; P_N failing at the very first step is reported
        as ``no_solution`` (u = 0)."""
        ctrl, art = self._controller(), self.art
        t0 = time.perf_counter()
        try:
            info = ctrl.step(x, r)
        except RuntimeError:
            zeros = np.zeros(art.nd)
            self._fallbacks += 1
            return ControlStep(np.zeros(art.m), False, True, self._fallbacks, True, zeros,
                               zeros, np.asarray(r, float), np.zeros(art.n), np.zeros(art.m),
                               0, _python_times(t0), False, 0.0, np.zeros(art.m))
        self._fallbacks = self._fallbacks + 1 if info.fallback else 0
        nominal = info.nominal
        return ControlStep(info.u, not info.fallback, info.fallback, self._fallbacks, False,
                           info.d_hat, info.d_f, info.r_f, np.asarray(nominal["x_s"]),
                           np.asarray(nominal["u_s"]), int(info.iters["p_n"]), _python_times(t0),
                           bool(info.saturated), float(info.input_excess), info.u_unsat)

    def close(self) -> None:
        """Nothing to release."""


def _python_times(t0: float) -> dict:
    step = (time.perf_counter() - t0) * 1e6
    return {"observer": float("nan"), "reference": float("nan"), "controller": float("nan"),
            "step": step}


def _z0(art: Artifact, x, d_hat0) -> np.ndarray:
    d = np.zeros(art.nd) if d_hat0 is None else np.asarray(d_hat0, float)
    return d - art.L @ np.asarray(x, float)


def make_controller(kind: str, folder: str | Path):
    """A controller by name (:data:`CONTROLLER_KINDS`) for the design in ``folder``."""
    if kind == "c":
        return CController(folder)
    if kind in ("python", "zero-estimate"):
        return PythonController(folder, zero_estimate=kind == "zero-estimate")
    raise ValueError(f"controller {kind!r}: expected one of {CONTROLLER_KINDS}")
