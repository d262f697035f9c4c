"""The named scenarios: plain data a closed loop runs over.

A :class:`Scenario` holds the initial state and observer state, and per-step disturbance and
reference sequences; :func:`scenario` builds one by name for a design.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apc_codegen.design.artifact import Artifact
from apc_codegen.errors import UsageError, describe
from apc_codegen.qp import problems
from apc_codegen.qp.controller import OsqpSolver
from firmware_bridge.conventions import WIND_TEST_HOLDS

__all__ = ["Scenario", "SCENARIOS", "GENERIC_SCENARIOS", "scenario", "check_scenario",
           "random_scenario", "reachable_reference", "acceleration_disturbance"]


@dataclass(frozen=True, eq=False)
class Scenario:
    """Disturbance and reference schedules of a closed-loop run (k = 0 .. steps-1)."""

    name: str
    design: str
    description: str
    x0: np.ndarray
    z0: np.ndarray
    d: np.ndarray       # (steps, n_d), the true disturbance d(k)
    r: np.ndarray       # (steps, p), the reference r(k)

    @property
    def steps(self) -> int:
        return len(self.d)


def _piecewise(pieces: list[tuple[int, list]]) -> np.ndarray:
    """Stack ``(count, value)`` pieces into one per-step array."""
    return np.vstack([np.tile(np.asarray(v, float), (n, 1)) for n, v in pieces])


def _paper_fig7(art: Artifact) -> Scenario:
    d = _piecewise([(20, [0.0, 0.8]), (20, [-0.4, -0.4]), (21, [0.8, 0.8])])
    r = _piecewise([(20, [0.0, 0.5]), (20, [-1.0, 1.0]), (21, [-1.0, 1.0])])
    return Scenario("paper-fig7", "paper_example", "Section 3.7, Fig. 7: k = 0..60",
                    np.array([-2.0, 1.0]), np.array([5.0, -5.0]), d, r)


def _feasibility_stress(art: Artifact) -> Scenario:
    """A bad initial estimate and a disturbance sweeping D_1 at the D_2 rate (Assumption 3)."""
    a, b = np.array([0.8, -0.4]), np.array([-0.4, 0.8])
    k = np.arange(61)
    s = np.minimum(k % 48, 48 - k % 48) / 24.0        # 0 -> 1 -> 0 in steps of 0.05 / 1.2
    d = a + np.outer(s, b - a)
    r = _piecewise([(30, [0.0, 0.5]), (31, [-1.0, 1.0])])
    return Scenario("feasibility-stress", "paper_example",
                    "z(0) far off, so d̂ moves fast; d sweeps D_1 vertex to vertex at |Δd| <= 0.05",
                    np.array([-2.0, 1.0]), np.array([9.0, -9.0]), d, r)


def acceleration_disturbance(art: Artifact, a_y: float, a_z: float) -> np.ndarray:
    """Disturbance of a constant acceleration (a_y, a_z) under the exact ZOH (drone frame,
    B_d = I): ``(t_s²/2 a, t_s a)`` on the design's (p, v) states, by their names
    (``[vehicle] states``; ``v_v``, ``v_w`` are older names of ``v_y``, ``v_z``)."""
    ts = art.ts
    names = art.extra.get("vehicle", {}).get("states") or ["p_y", "p_z", "v_y", "v_z"]
    pull = {"p_y": ts * ts / 2 * a_y, "p_z": ts * ts / 2 * a_z, "v_y": ts * a_y,
            "v_z": ts * a_z, "v_v": ts * a_y, "v_w": ts * a_z}
    return np.array([pull.get(s, 0.0) for s in names])


def _drone_ref(p_y: float, altitude: float, art: Artifact) -> list:
    """The paper's (p_y, -p_z) reference in the design's hover-relative, z-down output."""
    hover = art.extra.get("vehicle", {}).get("hover_altitude", 0.0)
    return [p_y, -(altitude - hover)]


#: The wind-test mission's hold times (s): A 30, B 50, C 40.
WIND_TEST_HOLDS_S = tuple(duration for _, _, duration in WIND_TEST_HOLDS)


def _drone_steps(art: Artifact, holds_s=WIND_TEST_HOLDS_S, name: str = "drone-steps") -> Scenario:
    """Wind-test references A -> B -> C, each for the mission's hold time (long enough for
    K̄'s slow mode, ρ = 0.9895: the final errors are converged offsets, not transients),
    under constant pulls inside D_1."""
    ref = lambda y, h: _drone_ref(y, h, art)  # noqa: E731
    pull = lambda a_y, a_z: acceleration_disturbance(art, a_y, a_z)  # noqa: E731
    n = [int(round(t / art.ts)) for t in holds_s]
    r = _piecewise([(k, ref(y, h)) for k, (y, h, _) in zip(n, WIND_TEST_HOLDS)])
    d = _piecewise([(n[0], pull(0.2, 0.5)), (n[1], pull(0.35, 1.0)), (n[2], pull(0.45, 1.2))])
    return Scenario(name, "drone", f"wind-test references on the linear model, holds "
                    f"{'/'.join(f'{t:g}' for t in holds_s)} s",
                    np.zeros(art.n), np.zeros(art.nd), d, r)


def _drone_steps_short(art: Artifact) -> Scenario:
    """:func:`_drone_steps` with 10 s holds (mid-transient: for quick tests)."""
    return _drone_steps(art, (10.0, 10.0, 10.0), "drone-steps-short")


# -- scenarios where the estimate moves (any design) --------------------------------------------

def _vertex_pairs(art: Artifact, count: int = 6) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``count`` pairs of D_1's vertices farthest apart, both ways round."""
    V = art.D1.vertices
    dist = np.linalg.norm(V[:, None, :] - V[None, :, :], axis=2)
    order = np.dstack(np.unravel_index(np.argsort(-dist, axis=None), dist.shape))[0]
    return [(V[i], V[j]) for i, j in order[:2 * count] if i != j]


def _far_vertices(art: Artifact, scale: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Two far vertices (a, b) of D_1, scaled towards the origin, chosen so that Y_s(a)
    reaches farthest beyond Y_s(b): the pair where a moving estimate matters most."""
    best, best_gap = None, -np.inf
    for a, b in _vertex_pairs(art):
        a, b = scale * a, scale * b
        edge = _edge_reference(art, a, away_from=b, beyond=0.0)
        gap = float(np.linalg.norm(reachable_reference(art, b, edge) - edge))
        if gap > best_gap:
            best, best_gap = (a, b), gap
    return best


def _ramp(a: np.ndarray, b: np.ndarray, rate: np.ndarray, hold: int) -> np.ndarray:
    """a (held), then towards b at most ``rate`` per step and component, b (held), back."""
    n = int(np.ceil(np.max(np.abs(b - a) / np.maximum(rate, 1e-12))))
    there = a + np.outer(np.arange(1, n + 1) / n, b - a)
    return np.vstack([np.tile(a, (hold, 1)), there, np.tile(b, (hold, 1)), there[::-1],
                      np.tile(a, (hold, 1))])


def _edge_reference(art: Artifact, d: np.ndarray, away_from: np.ndarray | None = None,
                    beyond: float = -1e-3) -> np.ndarray:
    """A point on the edge of Y_s(d) (eq. 9): the one of the 4p axis and diagonal directions
    that lies farthest outside Y_s(``away_from``) (reachable under d, not under the other
    disturbance), or the first output's upper edge without ``away_from``; moved ``beyond`` (a
    fraction of its size) further out (default 0.1 % inside, so that "at the edge" is not
    decided by rounding)."""
    size = 10.0 * np.max(np.abs(art.sets.X_s.support(np.vstack([art.C, -art.C]))))
    E = np.eye(art.p)
    dirs = np.vstack([E, -E, E + np.roll(E, 1, axis=0), E - np.roll(E, 1, axis=0)])
    best, best_gap = None, -np.inf
    for w in dirs[: 1 if away_from is None else len(dirs)]:
        edge = reachable_reference(art, d, size * w / np.linalg.norm(w))
        gap = 0.0 if away_from is None else \
            float(np.linalg.norm(reachable_reference(art, away_from, edge) - edge))
        if gap > best_gap:
            best, best_gap = edge, gap
    return best * (1.0 + beyond)


def _exact_start(art: Artifact, d0: np.ndarray, r0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At rest at the steady state of (d(0), r(0)), x(0) = x_s = F d + G r (eq. 14e), with
    z(0) such that d̂(0) = z(0) + L x(0) is the true d(0): every controller starts feasible
    and on target, so what follows is the estimate's doing, not the start's."""
    F, G = problems.steady_map(art)
    x0 = (F @ d0 + G @ r0)[:art.n]
    return x0, np.asarray(d0, float) - art.L @ x0


def _d2_rate(art: Artifact) -> np.ndarray:
    return art.D2.support(np.vstack([np.eye(art.nd)]))


def _estimate_ramp(art: Artifact) -> Scenario:
    """d ramps across D_1 at the D_2 rate while r stays at the edge of Y_s(d(0)) where it is
    not reachable under the far end of the ramp (exact d̂(0))."""
    a, b = _far_vertices(art)
    d = _ramp(a, b, _d2_rate(art), hold=30)
    r = np.tile(_edge_reference(art, a, away_from=b), (len(d), 1))
    x0, z0 = _exact_start(art, d[0], r[0])
    return Scenario("estimate-ramp", art.name, "d across D_1 at the D_2 rate, r at the edge of "
                    "Y_s(d(0)), exact d̂(0)", x0, z0, d, r)


def _estimate_steps(art: Artifact, every: int = 40) -> Scenario:
    """Reference steps while d̂ moves: every ``every`` steps r jumps to a point on the edge of
    Y_s(d(k)) for the *true* d(k) that is not reachable under d(k - 3) (where a lagging
    estimate still is), while d ramps at the D_2 rate."""
    a, b = _far_vertices(art)
    d = _ramp(a, b, _d2_rate(art), hold=every)
    r = np.zeros((len(d), art.p))
    for k0 in range(0, len(d), every):
        r[k0:k0 + every] = _edge_reference(art, d[k0], away_from=d[max(k0 - 3, 0)])
    x0, z0 = _exact_start(art, d[0], r[0])
    return Scenario("estimate-steps", art.name, "reference steps to the edge of Y_s(d) while d "
                    "ramps at the D_2 rate, exact d̂(0)", x0, z0, d, r)


def _edge_of_reach(art: Artifact, steps: int = 150) -> Scenario:
    """A constant d at 0.95 of D_1's vertex, exact d̂, references alternating every 30 steps
    between the edge of Y_s(d) and 2 % beyond it."""
    a, _ = _far_vertices(art, 0.95)
    d = np.tile(a, (steps, 1))
    edge, beyond = _edge_reference(art, a), _edge_reference(art, a, beyond=0.02)
    r = np.array([edge if (k // 30) % 2 == 0 else beyond for k in range(steps)])
    x0, z0 = _exact_start(art, a, r[0])
    return Scenario("edge-of-reach", art.name, "constant d near D_1's edge, r at and 2 % "
                    "beyond the edge of Y_s(d), exact d̂", x0, z0, d, r)


def random_scenario(art: Artifact, steps: int, seed: int, hold: int = 150) -> Scenario:
    """Random references (some unreachable) and disturbances drifting inside D_1 by D_2.

    References are drawn in the box of C X_s enlarged by 20 %; every ``hold`` steps a new one,
    and a new disturbance target (a vertex of D_1, scaled by 0.3..1) approached at the D_2 rate.
    """
    rng = np.random.default_rng(seed)
    dirs_y = np.vstack([np.eye(art.p), -np.eye(art.p)])
    h = art.sets.X_s.support(dirs_y @ art.C)
    lo, hi = -1.2 * h[art.p:], 1.2 * h[:art.p]
    step_max = art.D2.support(np.vstack([np.eye(art.nd), -np.eye(art.nd)]))[:art.nd]
    r, d = np.zeros((steps, art.p)), np.zeros((steps, art.nd))
    dk, ref, target = np.zeros(art.nd), np.zeros(art.p), np.zeros(art.nd)
    for k in range(steps):
        if k % hold == 0:
            ref = rng.uniform(lo, hi)
            target = art.D1.vertices[rng.integers(len(art.D1.vertices))] * rng.uniform(0.3, 1)
        dk = dk + np.clip(target - dk, -step_max, step_max)
        r[k], d[k] = ref, dk
    return Scenario(f"random-{seed}", art.name, f"{steps} random steps, seed {seed}",
                    np.zeros(art.n), np.zeros(art.nd), d, r)


def _drone_random(art: Artifact) -> Scenario:
    sc = random_scenario(art, 2400, 7)
    return Scenario("drone-random", "drone", sc.description, sc.x0, sc.z0, sc.d, sc.r)


SCENARIOS = {
    "paper-fig7": _paper_fig7,
    "feasibility-stress": _feasibility_stress,
    "drone-steps": _drone_steps,
    "drone-steps-short": _drone_steps_short,
    "drone-random": _drone_random,
    "estimate-ramp": _estimate_ramp,
    "estimate-steps": _estimate_steps,
    "edge-of-reach": _edge_of_reach,
}
#: Scenarios written for any design (the others name theirs).
GENERIC_SCENARIOS = ("estimate-ramp", "estimate-steps", "edge-of-reach")


def check_scenario(name: str, spec) -> None:
    """The named scenario can run on ``spec`` (a DesignSpec or an Artifact), else exit 2.

    Checked before any set is computed: the paper's scenarios need its 2-state design, the
    drone's steps a sample time and the (p_y, p_z) output of the drone's [vehicle] states.
    """
    if name not in SCENARIOS:
        raise UsageError(describe("--scenario", "unknown scenario", name,
                                       f"one of {sorted(SCENARIOS)}"))
    dims = f"n={spec.n}, n_d={spec.nd}, p={spec.p}"
    if name in ("paper-fig7", "feasibility-stress") and (spec.n, spec.nd, spec.p) != (2, 2, 2):
        raise UsageError(describe("--scenario", f"{name!r} is written for the "
                                       f"paper_example design, not for {spec.name!r}", dims,
                                       "n=2, n_d=2, p=2"))
    if name in ("drone-steps", "drone-steps-short"):
        names = (spec.extra.get("vehicle", {}).get("states")
                 or ["p_y", "p_z", "v_y", "v_z"])
        if spec.ts is None or spec.p != 2 or not (len(names) == spec.n == spec.nd):
            raise UsageError(describe(
                "--scenario", f"{name!r} is written for the drone design, not for "
                f"{spec.name!r}", f"{dims}, ts={spec.ts}",
                "a model.ts, p=2 and n = n_d = the [vehicle] states"))


def scenario(name: str, art: Artifact) -> Scenario:
    """The named scenario for this design (its dimensions must fit)."""
    check_scenario(name, art)
    sc = SCENARIOS[name](art)
    if sc.d.shape[1] != art.nd or sc.r.shape[1] != art.p or sc.x0.size != art.n:
        raise UsageError(f"scenario {name!r} is written for the {sc.design} design, "
                              f"not for {art.name!r} (n={art.n}, n_d={art.nd}, p={art.p})")
    return sc


def reachable_reference(art: Artifact, d: np.ndarray, r: np.ndarray) -> np.ndarray:
    """r_f⁰ of eq. (10) for a given disturbance: the closest point of Y_s(d) to r."""
    res = OsqpSolver(problems.p_r(art)).solve(np.r_[d, r])
    return res.z
