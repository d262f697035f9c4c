"""The Python reference controller: Algorithm 1 step by step, and the conventional baseline.

This is the ground truth the generated C is compared against. Every QP is solved by OSQP
(one workspace per QP, set up once, warm-started, high accuracy with polishing); the tests
cross-check each solution against DAQP through qpsolvers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import osqp
import qpsolvers
import scipy.sparse as sp

from apc_codegen.design.artifact import Artifact
from apc_codegen.design.saturation import InputSaturation
from apc_codegen.qp import problems

__all__ = ["QpResult", "OsqpSolver", "solve_with_qpsolvers", "StepResult", "ApcController",
           "ConventionalController", "CONTROLLERS", "make_controller"]

#: Settings of the reference solves: tight tolerances and polishing give vertex-accurate QPs.
REFERENCE_SETTINGS = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=False, max_iter=100000,
                          verbose=False, warm_starting=True)


@dataclass
class QpResult:
    z: np.ndarray | None
    status: str
    solved: bool
    iters: int
    #: OSQP's own run time of the solve (s).
    seconds: float = 0.0


class OsqpSolver:
    """One OSQP workspace for a :class:`~apc_codegen.qp.problems.ParametricQP`.

    When OSQP runs into its full iteration budget (the reference's 10⁵, not a cap a test set
    to force a failure), the same QP is solved again by DAQP (active set, exact to 1e-11)
    through qpsolvers. Some vertices of the drone's P_N have nearly dependent active rows
    on which ADMM stalls at 1e-10 while the active-set solution exists; a reference that fell
    back there would differ from an exact C backend for reasons of its own.
    """

    def __init__(self, qp: problems.ParametricQP, **settings):
        self.qp = qp
        self._empty_rows = np.asarray(abs(qp.A).sum(axis=1)).ravel() == 0
        q, l, u = qp.vectors(np.zeros(qp.n_theta))
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(qp.P, format="csc"), q, qp.A, l, u,
                          **{**REFERENCE_SETTINGS, **settings})

    def solve(self, theta: np.ndarray, warm: np.ndarray | None = None) -> QpResult:
        q, l, u = self.qp.vectors(theta)
        if self._bounds_contradict(l, u):
            # OSQP refuses such an update and would solve the previous data instead.
            return QpResult(None, "primal infeasible (bounds)", False, 0)
        l = np.minimum(l, u)                 # (rounding on a row whose l and u meet)
        self.solver.update(q=q, l=l, u=u)
        if warm is not None:
            self.solver.warm_start(x=warm)
        res = self.solver.solve(raise_error=False)
        solved = res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        budget = self.solver.settings.max_iter
        if not solved and res.info.iter >= budget >= REFERENCE_SETTINGS["max_iter"]:
            z = solve_with_qpsolvers(self.qp, theta, "daqp", primal_tol=1e-11)
            if z is not None:
                return QpResult(np.asarray(z, float), "solved (DAQP)", True,
                                int(res.info.iter), float(res.info.run_time))
        return QpResult(res.x.copy() if solved else None, res.info.status, bool(solved),
                        int(res.info.iter), float(res.info.run_time))


    def _bounds_contradict(self, l: np.ndarray, u: np.ndarray) -> bool:
        """l > u on a row, or a row without decision variables (a baseline's target rows
        depend on θ only) that θ violates: infeasible before any iteration."""
        tol, empty = 1e-9, self._empty_rows
        return bool(np.any(l > u + tol) or np.any(l[empty] > tol) or np.any(u[empty] < -tol))


def solve_with_qpsolvers(qp: problems.ParametricQP, theta: np.ndarray, solver: str = "daqp",
                         **settings):
    """Solve the same QP with another solver through qpsolvers (``settings`` are its own)."""
    q, l, u = qp.vectors(theta)
    lower = l > -problems.INF / 2
    G = sp.vstack([qp.A, -qp.A[lower]], format="csc")
    return qpsolvers.solve_qp(qp.P, q, G=G, h=np.r_[u, -l[lower]], solver=solver, **settings)


def _observer_step(art: Artifact, z: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """DOB (4a): ``z+ = (I - L B_d) z + (L - L A - L B_d L) x - L B u``."""
    L, I = art.L, np.eye(art.nd)
    return (I - L @ art.Bd) @ z + (L - L @ art.A - L @ art.Bd @ L) @ x - L @ art.B @ u


#: The timed modules of one step (paper Fig. 15): observer = DOB + P_d, reference = P_r,
#: controller = P_N + the control law (12), step = all of it.
MODULES = ("observer", "reference", "controller", "step")
#: How reports and figures name them.
MODULE_LABELS = {"observer": "observer (DOB + P_d)", "reference": "reference (P_r)",
                 "controller": "controller (P_N + eq. 12)", "step": "whole step"}


@dataclass(frozen=True, eq=False)
class StepResult:
    """What one step of any controller reports: the one contract of every controller.

    Every controller (:class:`ApcController`, :class:`ConventionalController`, the generated
    C through :class:`apc_codegen.emit.binding.GeneratedController`, and what the bridge flies)
    has ``reset(z0)`` and ``step(x, r) -> StepResult``; a step never raises for a QP that
    fails, it reports it here.

    Attributes
    ----------
    u : numpy.ndarray
        The applied input, always in U (the control law (12) saturated to U).
    d_hat, d_f, r_f : numpy.ndarray
        Estimate (4b), its projection (P_d), the reachable reference (P_r); a baseline
        reports y_s as ``r_f``.
    fallback : bool
        u comes from the shifted previous solution (A.1), or no solution exists yet.
    no_solution : bool
        P_N failed before any solution existed: u is zero and must not be flown.
    infeasible : bool
        A baseline's QP was infeasible (APC's P_N never is on a certified design).
    fallback_count : int
        Consecutive fallback steps.
    x_s, u_s : numpy.ndarray or None
        The steady target of P_N (None before any solution).
    iters, status : dict
        Iterations and solver status per QP.
    modules_us : dict
        Time of each module of :data:`MODULES` [µs] (NaN where the controller cannot tell).
    nominal : dict
        The decoded plan (Python controllers).
    u_unsat, saturated, input_excess
        The control law (12) before the saturation to U, whether it left U and by how much
        (see :mod:`apc_codegen.design.saturation`).
    detail : dict
        The backend's own report (the generated C's info struct).
    """

    u: np.ndarray
    d_hat: np.ndarray
    d_f: np.ndarray
    r_f: np.ndarray
    fallback: bool = False
    no_solution: bool = False
    infeasible: bool = False
    fallback_count: int = 0
    x_s: np.ndarray | None = None
    u_s: np.ndarray | None = None
    iters: dict = field(default_factory=dict)
    status: dict = field(default_factory=dict)
    modules_us: dict = field(default_factory=lambda: dict.fromkeys(MODULES, float("nan")))
    nominal: dict = field(default_factory=dict)
    u_unsat: np.ndarray | None = None
    saturated: bool = False
    input_excess: float = 0.0
    detail: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """P_N was solved and its solution met the certified rows (no fallback)."""
        return not (self.fallback or self.no_solution)

    @property
    def iterations(self) -> int:
        """Iterations of the MPC QP (P_N, or a baseline's)."""
        return int(self.iters.get("p_n", self.iters.get("mpc", 0)))


def _timed(t0: float) -> dict:
    """Module times of a Python step: only the whole step is known."""
    return {**dict.fromkeys(MODULES, float("nan")), "step": (time.perf_counter() - t0) * 1e6}


class ApcController:
    """Algorithm 1: DOB (4), P_d (7), P_r (10), P_N (14), control law (12) saturated to U.

    The input is saturated to U on every step, the fallback (A.1) included, and the DOB is
    updated with the saturated input (the one applied), as the generated C does.

    Parameters
    ----------
    art : Artifact
        The design.
    z0 : array
        Initial observer state z(0).
    zero_estimate : bool
        The paper's comparison of Section 4.2.1: the disturbance estimate forced to zero.
    backoff : float
        P_N is solved with its rows backed off by this much, and a solution is used only if
        it meets the certified rows to ``accept_tol`` (the generated C does the same).
    settings : dict
        OSQP settings for P_N (e.g. ``max_iter=1`` to force failures in tests).
    """

    def __init__(self, art: Artifact, z0=None, zero_estimate: bool = False,
                 backoff: float = 0.0, accept_tol: float = 1e-9, **settings):
        self.art, self.zero_estimate, self.accept_tol = art, zero_estimate, accept_tol
        self.certified = problems.p_n(art)
        self.qps = {"p_d": problems.p_d(art), "p_r": problems.p_r(art),
                    "p_n": problems.backed_off(self.certified, backoff)}
        self.solvers = {k: OsqpSolver(v, **(settings if k == "p_n" else {}))
                        for k, v in self.qps.items()}
        self.saturation = InputSaturation(art.U)
        self.reset(z0)

    def reset(self, z0=None) -> None:
        """Restart Algorithm 1 from the observer state z(0) = ``z0`` (zero by default)."""
        self.z = np.zeros(self.art.nd) if z0 is None else np.asarray(z0, float)
        self.z_prev: np.ndarray | None = None
        self.last = {k: None for k in self.qps}
        self.fallbacks = 0

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of one QP's OSQP workspace (tests force fallbacks with it)."""
        self.solvers[qp].solver.update_settings(max_iter=int(max_iter))

    def close(self) -> None:
        """Nothing to release (the generated C's counterpart frees its workspace)."""

    def _solve(self, name: str, theta: np.ndarray) -> QpResult:
        res = self.solvers[name].solve(theta, warm=self.last[name])
        if res.solved:
            self.last[name] = res.z
        return res

    def step(self, x: np.ndarray, r: np.ndarray) -> StepResult:
        art, t0 = self.art, time.perf_counter()
        x, r = np.asarray(x, float), np.asarray(r, float)
        d_hat = np.zeros(art.nd) if self.zero_estimate else self.z + art.L @ x     # (4b)
        # A failed static QP keeps its last solution (or, before any, its raw input): only an
        # uncertified design (--force) can make them fail, since D_s and Y_s(d_f) are non-empty.
        rd = self._solve("p_d", d_hat)
        d_f = self.last["p_d"] if self.last["p_d"] is not None else d_hat
        rr = self._solve("p_r", np.r_[d_f, r])
        r_f = self.last["p_r"] if self.last["p_r"] is not None else r
        theta = np.r_[x, d_f, r_f]
        rn = self._solve("p_n", theta)
        fallback = not rn.solved or self.certified.violation(rn.z, theta) > self.accept_tol
        self.fallbacks = self.fallbacks + 1 if fallback else 0
        report = dict(d_hat=d_hat, d_f=d_f, r_f=r_f, fallback=fallback,
                      fallback_count=self.fallbacks,
                      status={"p_d": rd.status, "p_r": rr.status, "p_n": rn.status},
                      iters={"p_d": rd.iters, "p_r": rr.iters, "p_n": rn.iters})
        if fallback and self.z_prev is None:    # no shifted solution (A.1) exists yet: u = 0
            u = np.zeros(art.m)
            self.z = _observer_step(art, self.z, x, u)
            return StepResult(u=u, no_solution=True, u_unsat=u, modules_us=_timed(t0),
                              **report)
        if fallback:
            zn = problems.shift(self.qps["p_n"], self.z_prev, art.K_bar)   # the candidate (A.1)
            self.last["p_n"] = zn          # warm-start the next solve from (A.1), as the C does
        else:
            zn = rn.z
        pr = problems.decode(self.qps["p_n"], zn)
        u_unsat = art.K @ (x - pr["x"][0]) + pr["u"][0]  # (12)
        u, saturated, excess = self.saturation.apply(u_unsat)
        self.z = _observer_step(art, self.z, x, u)       # (4a)
        self.z_prev = zn
        return StepResult(u=u, x_s=np.asarray(pr["x_s"]), u_s=np.asarray(pr["u_s"]), nominal=pr,
                          u_unsat=u_unsat, saturated=saturated, input_excess=excess,
                          modules_us=_timed(t0), **report)


class ConventionalController:
    """Offset-free tube MPC with d̂ in the model (Fig. 2b): the paper's baseline and its peer.

    ``strict=True`` (``conventional``): the classical steady target with y_s = r as an
    equality (:func:`apc_codegen.qp.problems.conventional_mpc`); ``strict=False``
    (``tracking-offset-free``): y_s free at a cost
    (:func:`~apc_codegen.qp.problems.tracking_offset_free_mpc`).
    Both share P_N's tube, sets and control law (12).

    What an infeasible step does: the shifted previous solution (A.1) at the previous θ, so
    the plan of the last feasible step goes on, or u = 0 before any feasible step; the input
    is saturated to U like APC's (a real actuator's input cannot leave U either). Violations
    that follow are this controller's, reported as its own.
    """

    def __init__(self, art: Artifact, z0=None, strict: bool = True, **settings):
        self.art = art
        build = problems.conventional_mpc if strict else problems.tracking_offset_free_mpc
        self.qps = {"mpc": build(art)}
        self.solver = OsqpSolver(self.qps["mpc"], **settings)
        self.saturation = InputSaturation(art.U)
        self.reset(z0)

    def reset(self, z0=None) -> None:
        """Restart from the observer state z(0) = ``z0`` (zero by default)."""
        self.z = np.zeros(self.art.nd) if z0 is None else np.asarray(z0, float)
        self.prev: tuple | None = None
        self.fallbacks = 0

    def step(self, x: np.ndarray, r: np.ndarray) -> StepResult:
        art, t0 = self.art, time.perf_counter()
        x, r = np.asarray(x, float), np.asarray(r, float)
        d_hat = self.z + art.L @ x
        theta = np.r_[x, d_hat, r]
        res = self.solver.solve(theta, warm=None if self.prev is None else self.prev[0])
        nominal = {}
        if res.solved:
            self.prev = (res.z, theta)
        elif self.prev is not None:
            z_prev, theta_prev = self.prev
            self.prev = (problems.shift(self.qps["mpc"], z_prev, art.K_bar, theta_prev), theta_prev)
        if self.prev is None:
            u = np.zeros(art.m)
        else:
            nominal = problems.decode(self.qps["mpc"], *self.prev)
            u = art.K @ (x - nominal["x"][0]) + nominal["u"][0]
        u_unsat = u
        u, saturated, excess = self.saturation.apply(u_unsat)
        self.z = _observer_step(art, self.z, x, u)
        self.fallbacks = 0 if res.solved else self.fallbacks + 1
        return StepResult(u=u, d_hat=d_hat, d_f=d_hat, r_f=nominal.get("y_s", r),
                          fallback=not res.solved, no_solution=self.prev is None,
                          infeasible=not res.solved, fallback_count=self.fallbacks,
                          x_s=nominal.get("x_s"), u_s=nominal.get("u_s"),
                          status={"mpc": res.status}, iters={"mpc": res.iters},
                          modules_us=_timed(t0), nominal=nominal, u_unsat=u_unsat,
                          saturated=saturated, input_excess=excess)


CONTROLLERS = ("apc", "conventional", "tracking-offset-free", "zero-estimate")


def make_controller(name: str, art: Artifact, z0=None, **settings):
    """Controller by name: ``apc``, ``conventional`` (strict target),
    ``tracking-offset-free`` or ``zero-estimate``."""
    if name == "apc":
        return ApcController(art, z0, **settings)
    if name == "zero-estimate":
        return ApcController(art, z0, zero_estimate=True, **settings)
    if name in ("conventional", "tracking-offset-free"):
        return ConventionalController(art, z0, strict=name == "conventional", **settings)
    raise ValueError(name)
