"""Closed-loop simulation on the linear plant (1).

:func:`simulate` runs one controller over a :class:`~apc_codegen.sim.scenarios.Scenario` and
returns a :class:`SimResult` with the trajectory and the figures of merit of the paper's claims.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from apc_codegen.design.artifact import Artifact
from apc_codegen.qp.controller import make_controller
from apc_codegen.sim.scenarios import Scenario, reachable_reference

__all__ = ["SimResult", "run", "simulate"]


@dataclass
class SimResult:
    scenario: str
    controller: str
    certified: bool
    trajectory: dict = field(default_factory=dict)
    infos: list = field(default_factory=list)

    def metrics(self, art: Artifact) -> dict:
        t = {k: np.asarray(v) for k, v in self.trajectory.items()}
        x, u = t["x"], t["u"]
        viol = max(0.0, float(np.max(x @ art.X.A.T - art.X.b)),
                   float(np.max(u @ art.U.A.T - art.U.b)))
        y_end = art.C @ x[-1]
        rf0 = reachable_reference(art, t["d"][-1], t["r"][-1])
        return {
            "infeasible_steps": int(sum("infeasible" in i.status.get("p_n", i.status.get("mpc", ""))
                                        for i in self.infos)),
            "fallback_steps": int(sum(i.fallback for i in self.infos)),
            "max_constraint_violation": viol,
            "tracking_error_final": float(np.linalg.norm(y_end - t["r"][-1])),
            "distance_to_rf0_final": float(np.linalg.norm(y_end - rf0)),
            "rf0_final": rf0.tolist(),
        }

    def to_json(self, art: Artifact) -> dict:
        return {"scenario": self.scenario, "controller": self.controller,
                "certified": self.certified, "steps": len(self.infos), **self.metrics(art),
                "trajectory": {k: np.asarray(v).tolist() for k, v in self.trajectory.items()}}


def run(art: Artifact, sc: Scenario, ctrl) -> tuple[dict, list]:
    """Any controller (``step(x, r)``: the Python ones, a generated folder's
    :class:`~apc_codegen.emit.binding.GeneratedController`) on the linear plant (1) over the
    scenario: the trajectory (k, x, u, r, d, d̂, d_f, r_f per step) and each step's result."""
    x = sc.x0.astype(float).copy()
    traj = {k: [] for k in ("k", "x", "u", "r", "d", "d_hat", "d_f", "r_f")}
    infos = []
    for k in range(sc.steps):
        info = ctrl.step(x, sc.r[k])
        for key, val in (("k", k), ("x", x), ("u", info.u), ("r", sc.r[k]), ("d", sc.d[k]),
                         ("d_hat", info.d_hat), ("d_f", info.d_f), ("r_f", info.r_f)):
            traj[key].append(np.array(val, float) if key != "k" else val)
        infos.append(info)
        x = art.A @ x + art.B @ info.u + art.Bd @ sc.d[k]
    return traj, infos


def simulate(art: Artifact, sc: Scenario, controller: str = "apc", **settings) -> SimResult:
    """Run ``controller`` (by name) on the linear plant (1) over the scenario."""
    traj, infos = run(art, sc, make_controller(controller, art, sc.z0, **settings))
    return SimResult(sc.name, controller, art.verified, traj, infos)
