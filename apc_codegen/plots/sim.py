"""Figures of a closed-loop run: the trajectories of Fig. 7 and the DEOA sets of Fig. 6(b).

``trajectories.png`` stacks (a) the outputs with their references and the bounds of X and X̄,
(b) the inputs with the bounds of U and Ū and (c) the true, estimated and filtered
disturbance. ``deoa.png`` (two outputs only) draws the DEOA set Y_s(d_f(k)) every
:data:`DEOA_EVERY` samples in the output plane, with the output trajectory and references.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize

from apc_codegen.design.artifact import Artifact
from apc_codegen.design.polytope import Polytope
from apc_codegen.design.sets import deoa_set
from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.sim.closed_loop import SimResult

__all__ = ["write_sim_plots"]

#: Sampling interval of the DEOA outlines (Fig. 6 draws one every 10 samples).
DEOA_EVERY = 10
#: The output axis's unit of a vehicle design (a ``[vehicle]`` table: positions in m).
VEHICLE_OUTPUT_UNIT = "[m, relative to hover, z down]"
LEGEND = dict(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)


def write_sim_plots(art: Artifact, result: SimResult, out_dir: str | Path) -> list[Path]:
    """Write ``trajectories.png`` and, for two outputs, ``deoa.png`` into ``out_dir``.

    Parameters
    ----------
    art : Artifact
        The design the run used.
    result : SimResult
        The closed-loop run (:func:`apc_codegen.sim.closed_loop.simulate`).
    out_dir : str or Path
        Folder for the figures; created if missing.

    Returns
    -------
    list of Path
        The paths of the written figures.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traj = {key: np.asarray(val) for key, val in result.trajectory.items()}
    title = f"{result.scenario} — {result.controller}"
    paths = [_trajectories(art, traj, title, out / "trajectories.png")]
    if art.p == 2:
        paths.append(_deoa(art, traj, title, out / "deoa.png"))
    return paths


# ---------------------------------------------------------------------- names and bounds
def _names(art: Artifact) -> tuple[list[str], list[str], str]:
    """Output names, input names (``[signals]`` of the design file) and the output unit."""
    unit = f" {VEHICLE_OUTPUT_UNIT}" if art.extra.get("vehicle") else ""
    return list(art.signals.outputs), list(art.signals.inputs), unit


def _bounds(P: Polytope, M: np.ndarray) -> np.ndarray:
    """``(lower, upper)`` of each ``(M x)_i`` over ``x in P``, as an array of shape (rows, 2)."""
    h = P.support(np.vstack([M, -M]))
    rows = len(M)
    return np.column_stack([-h[rows:], h[:rows]])


# ---------------------------------------------------------------------- Fig. 7
def _trajectories(art: Artifact, t: dict, title: str, path: Path) -> Path:
    """Fig. 7: (a) outputs, (b) inputs, (c) disturbances, sharing the k axis."""
    ys, us, unit = _names(art)
    fig, (ax_y, ax_u, ax_d) = plt.subplots(3, 1, figsize=(11, 10), sharex=True,
                                           layout="constrained")
    _output_panel(ax_y, art, t, ys)
    _input_panel(ax_u, art, t, us)
    _disturbance_panel(ax_d, t)
    ax_y.set_ylabel("(a) state-related" + unit)
    ax_u.set_ylabel("(b) input-related")
    ax_d.set_ylabel("(c) disturbance-related")
    ax_d.set_xlabel("k")
    for ax in (ax_y, ax_u, ax_d):
        ax.grid(True, alpha=0.3)
        ax.legend(ncol=2, **LEGEND)
    fig.suptitle(title)
    return save_figure(fig, path)


def _draw_bounds(ax, bounds: np.ndarray, colour: str, label: str, line: str) -> None:
    """Two horizontal lines at ``bounds = (lower, upper)``, one legend entry."""
    ax.axhline(bounds[0], color=colour, linestyle=line, linewidth=0.9, alpha=0.7, label=label)
    ax.axhline(bounds[1], color=colour, linestyle=line, linewidth=0.9, alpha=0.7)


def _output_panel(ax, art: Artifact, t: dict, names: list[str]) -> None:
    """y = C x with r (dashed), r_f (dotted) and the bounds of X (thin) and X̄ (dash-dot)."""
    k, y = t["k"], t["x"] @ art.C.T
    X, X_bar = _bounds(art.X, art.C), _bounds(art.sets.X_bar, art.C)
    for i, name in enumerate(names):
        c = f"C{i}"
        ax.plot(k, y[:, i], color=c, linewidth=1.6, label=name)
        ax.plot(k, t["r"][:, i], color=c, linestyle="--", drawstyle="steps-post",
                label=f"$r$ {name}")
        ax.plot(k, t["r_f"][:, i], color=c, linestyle=":", linewidth=1.8, label=f"$r_f$ {name}")
        _draw_bounds(ax, X[i], c, rf"$\mathbb{{X}}$ {name}", "-")
        _draw_bounds(ax, X_bar[i], c, rf"$\bar{{\mathbb{{X}}}}$ {name}", "-.")


def _input_panel(ax, art: Artifact, t: dict, names: list[str]) -> None:
    """u as steps with the bounds of U (thin) and Ū (dash-dot)."""
    eye = np.eye(art.m)
    U, U_bar = _bounds(art.U, eye), _bounds(art.sets.U_bar, eye)
    for j, name in enumerate(names):
        c = f"C{j}"
        ax.plot(t["k"], t["u"][:, j], color=c, linewidth=1.4, drawstyle="steps-post", label=name)
        _draw_bounds(ax, U[j], c, rf"$\mathbb{{U}}$ {name}", "-")
        _draw_bounds(ax, U_bar[j], c, rf"$\bar{{\mathbb{{U}}}}$ {name}", "-.")


def _disturbance_panel(ax, t: dict) -> None:
    """d (solid steps), d̂ (dashed) and d_f (dotted) per component."""
    k = t["k"]
    for i in range(t["d"].shape[1]):
        c = f"C{i}"
        ax.plot(k, t["d"][:, i], color=c, linewidth=1.6, drawstyle="steps-post",
                label=f"$d_{i + 1}$")
        ax.plot(k, t["d_hat"][:, i], color=c, linestyle="--", label=rf"$\hat{{d}}_{i + 1}$")
        ax.plot(k, t["d_f"][:, i], color=c, linestyle=":", linewidth=1.8,
                label=f"$d_{{f,{i + 1}}}$")


# ---------------------------------------------------------------------- Fig. 6(b)
def _outline(P: Polytope) -> np.ndarray:
    """Vertices of a 2-D polytope in boundary order, closed (first vertex repeated)."""
    V = P.vertices
    c = V.mean(axis=0)
    V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
    return np.vstack([V, V[:1]])


def _deoa(art: Artifact, t: dict, title: str, path: Path) -> Path:
    """Fig. 6(b): Y_s(d_f(k)) every DEOA_EVERY samples, coloured by k, with y, r and r_f."""
    ys, _, unit = _names(art)
    k = t["k"]
    cmap, norm = plt.get_cmap("viridis"), Normalize(k[0], k[-1])
    fig, ax = plt.subplots(figsize=(8, 6.5), layout="constrained")
    empty = _deoa_outlines(ax, art, t, cmap, norm)
    y = t["x"] @ art.C.T
    ax.plot(y[:, 0], y[:, 1], color="black", linewidth=1.2, label=r"$y(k) = C x(k)$")
    ax.plot(t["r"][:, 0], t["r"][:, 1], "rx", markersize=10, markeredgewidth=2, label="$r(k)$")
    ax.scatter(t["r_f"][:, 0], t["r_f"][:, 1], c=k, cmap=cmap, norm=norm, s=18,
               edgecolors="black", linewidths=0.5, zorder=3, label="$r_f(k)$")
    fig.colorbar(ScalarMappable(norm, cmap), ax=ax, label="k")
    ax.set_xlabel(ys[0] + unit)
    ax.set_ylabel(ys[1] + unit)
    note = f"\nempty at k = {', '.join(map(str, empty))}" if empty else ""
    ax.set_title(f"{title}: DEOA set $\\mathbb{{Y}}_s(d_f(k))$ every {DEOA_EVERY} samples{note}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


def _deoa_outlines(ax, art: Artifact, t: dict, cmap, norm) -> list[int]:
    """Draw Y_s(d_f(k)) every DEOA_EVERY samples and at the last; return the k where it is empty.

    It is empty only when d_f lies outside D_s, i.e. without P_d (the conventional MPC).
    Equal sets recur (equal d_f), so earlier ones are drawn wider to stay visible.
    """
    k = t["k"]
    label, empty = r"$\mathbb{Y}_s(d_f(k))$", []
    for s in sorted(set(range(0, len(k), DEOA_EVERY)) | {len(k) - 1}):
        Y_s = deoa_set(art.A, art.B, art.Bd, art.C, art.sets.X_s, art.sets.U_s,
                       t["d_f"][s])
        if Y_s.is_empty():
            empty.append(int(k[s]))
            continue
        ax.plot(*_outline(Y_s).T, color=cmap(norm(k[s])), linewidth=1.0 + 4.0 * (1 - norm(k[s])),
                label=label)
        label = None
    return empty

