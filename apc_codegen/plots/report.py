"""The design report: ``report.md`` with every check, every set and the figures of Fig. 5.

The four figures redraw Fig. 5 of the paper, one subplot per decoupled channel: (a) the state
tube, (b) the control tube, (c) the steady sets and (d) Assumption 7. Sets are products over
channels, so each channel's factor is read off the product by :func:`restrict`; a channel with
more than two states is drawn projected onto its first two.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.colors import to_rgba
from matplotlib.patches import Polygon

from apc_codegen.design.build import Channel, Design, restrict
from apc_codegen.design.polytope import Polytope
from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.tables import markdown_table

__all__ = ["write_report"]

#: Names of the drone's states and inputs (design files with a ``[vehicle]`` table).
#: Legend label, colour and edge line style of each drawn set.
STYLE = {
    "X": (r"$\mathbb{X}$", "0.45", "-"),
    "X_bar": (r"$\bar{\mathbb{X}}$", "tab:blue", "-"),
    "X_s": (r"$\mathbb{X}_s$", "tab:green", "--"),
    "S_K": (r"$S_K$", "tab:red", "-"),
    "U": (r"$\mathbb{U}$", "0.45", "-"),
    "U_bar": (r"$\bar{\mathbb{U}}$", "tab:blue", "-"),
    "U_s": (r"$\mathbb{U}_s$", "tab:green", "--"),
    "K_S_K": (r"$K S_K$", "tab:red", "-"),
    "reach": (r"$(A-I)\mathbb{X}_s \oplus B\mathbb{U}_s$", "tab:blue", "-"),
    "dist": (r"$-B_d \mathbb{D}_s$", "tab:orange", "-"),
}
FIGURES = {
    "state_tube.png": "(a) State tube",
    "control_tube.png": "(b) Control tube",
    "steady_sets.png": "(c) Steady sets",
    "assumption7.png": "(d) Assumption 7: disturbance set",
}


def write_report(design: Design, out_dir: str | Path) -> Path:
    """Write ``report.md`` and its four PNG figures into ``out_dir``.

    Parameters
    ----------
    design : Design
        A built design (:func:`apc_codegen.design.build.build_design`).
    out_dir : str or Path
        Folder for the report; created if missing.

    Returns
    -------
    Path
        The path of ``report.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _state_tube(design, out / "state_tube.png")
    _control_tube(design, out / "control_tube.png")
    _steady_sets(design, out / "steady_sets.png")
    _assumption7_figure(design, out / "assumption7.png")
    sections = [_header(design), _gains_table(design), _margins_table(design),
                _identification(design), _sets_table(design),
                _checks_table(design), _rpi_facts(design), _timing(design),
                _matrices(design), _failures(design), _figures()]
    path = out / "report.md"
    path.write_text("\n\n".join("\n".join(s) for s in sections) + "\n")
    return path


# ---------------------------------------------------------------------- names and geometry
def _names(design: Design) -> tuple[list[str], list[str]]:
    """State and input names (``[signals]`` of the design file)."""
    sig = design.spec.signals
    return list(sig.states), list(sig.inputs)


def _outline(P: Polytope) -> np.ndarray:
    """Vertices of ``P`` (projected onto its first two coordinates) in boundary order."""
    V = P.vertices
    if P.dim > 2:
        V = Polytope.from_vertices(V[:, :2]).vertices
    c = V.mean(axis=0)
    return V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]


def _factor(design: Design, name: str, index: tuple) -> Polytope:
    """The channel factor (coordinates ``index``) of a design set or of X, U."""
    P = getattr(design.spec, name) if name in ("X", "U") else getattr(design.sets, name)
    return restrict(P, index)


def _assumption7_sets(design: Design, ch: Channel) -> tuple[Polytope, Polytope]:
    """``(A - I) X_s ⊕ B U_s`` and ``-B_d D_s`` of one channel, in its state coordinates
    (projected onto its first two states when it has more)."""
    s = design.spec
    x, u, w = list(ch.states), list(ch.inputs), list(ch.dists)
    A_I = s.A[np.ix_(x, x)] - np.eye(len(x))
    keep = slice(0, min(len(x), 2))
    image = lambda name, index, M: Polytope.from_vertices(  # noqa: E731
        (_factor(design, name, index).vertices @ M.T)[:, keep])
    reach = image("X_s", ch.states, A_I).minkowski_sum(
        image("U_s", ch.inputs, s.B[np.ix_(x, u)]))
    return reach, image("D_s", ch.dists, -s.Bd[np.ix_(x, w)])


# ---------------------------------------------------------------------- drawing
def _panel(ax, regions: list[tuple[str, Polytope]], axis_names: list[str], title: str) -> None:
    """Draw ``(style key, set)`` pairs, largest first: polygons in 2-D, bars in 1-D."""
    if regions[0][1].dim == 1:
        _bars(ax, regions, axis_names[0])
    else:
        for key, P in regions:
            label, colour, line = STYLE[key]
            ax.add_patch(Polygon(_outline(P), closed=True, facecolor=to_rgba(colour, 0.2),
                                 edgecolor=colour, linestyle=line, linewidth=1.8, label=label))
        ax.autoscale_view()
        ax.set_xlabel(axis_names[0])
        ax.set_ylabel(axis_names[1])
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=9)
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)


def _bars(ax, regions: list[tuple[str, Polytope]], axis_name: str) -> None:
    """Intervals as horizontal bars, one row per set, the first on top."""
    rows = np.arange(len(regions))[::-1]
    for row, (key, P) in zip(rows, regions):
        lo, hi = P.vertices[:, 0].min(), P.vertices[:, 0].max()
        _, colour, line = STYLE[key]
        ax.barh(row, hi - lo, left=lo, height=0.6, color=to_rgba(colour, 0.35),
                edgecolor=colour, linestyle=line, linewidth=1.5)
    ax.set_yticks(rows, [STYLE[key][0] for key, _ in regions])
    ax.set_ylim(-0.7, len(regions) - 0.3)
    ax.use_sticky_edges = False  # bars stick to their left end; keep a margin there too
    ax.margins(x=0.05)
    ax.set_xlabel(axis_name)


def _channel_title(design: Design, i: int, names: list[str], index: tuple) -> str:
    """``channel i: (names)`` for a multi-channel design, else just the names."""
    shown = ", ".join(names[j] for j in index[:2])
    if len(design.channels) == 1:
        return f"({shown})"
    return f"channel {i + 1}: ({shown})"


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    save_figure(fig, path)


def _tube_figure(design: Design, path: Path, keys: tuple, space: str, title: str) -> None:
    """One panel per channel with the sets ``keys`` in the channel's states or inputs."""
    names = _names(design)[0 if space == "states" else 1]
    fig, axes = plt.subplots(1, len(design.channels), figsize=(5 * len(design.channels), 4),
                             squeeze=False)
    for i, (ax, ch) in enumerate(zip(axes[0], design.channels)):
        index = getattr(ch, space)
        regions = [(k, _factor(design, k, index)) for k in keys]
        _panel(ax, regions, [names[j] for j in index],
               f"{title} " + _channel_title(design, i, names, index))
    _save(fig, path)


def _state_tube(design: Design, path: Path) -> None:
    """Fig. 5(a): X, X̄, X_s and S_K per channel."""
    _tube_figure(design, path, ("X", "X_bar", "X_s", "S_K"), "states", "State tube")


def _control_tube(design: Design, path: Path) -> None:
    """Fig. 5(b): U, Ū, U_s and K S_K per channel."""
    _tube_figure(design, path, ("U", "U_bar", "U_s", "K_S_K"), "inputs", "Control tube")


def _steady_sets(design: Design, path: Path) -> None:
    """Fig. 5(c): X_s (left) and U_s (right), one row per channel."""
    states, inputs = _names(design)
    rows = len(design.channels)
    fig, axes = plt.subplots(rows, 2, figsize=(10, 4 * rows), squeeze=False)
    for i, (ax, ch) in enumerate(zip(axes, design.channels)):
        _panel(ax[0], [("X_s", _factor(design, "X_s", ch.states))],
               [states[j] for j in ch.states],
               "Steady states " + _channel_title(design, i, states, ch.states))
        _panel(ax[1], [("U_s", _factor(design, "U_s", ch.inputs))],
               [inputs[j] for j in ch.inputs],
               "Steady inputs " + _channel_title(design, i, inputs, ch.inputs))
    _save(fig, path)


def _assumption7_figure(design: Design, path: Path) -> None:
    """Fig. 5(d): ``-B_d D_s`` inside ``(A - I) X_s ⊕ B U_s`` per channel (Assumption 7)."""
    states, _ = _names(design)
    fig, axes = plt.subplots(1, len(design.channels), figsize=(5 * len(design.channels), 4),
                             squeeze=False)
    for i, (ax, ch) in enumerate(zip(axes[0], design.channels)):
        reach, dist = _assumption7_sets(design, ch)
        _panel(ax, [("reach", reach), ("dist", dist)], [states[j] for j in ch.states],
               "Assumption 7 " + _channel_title(design, i, states, ch.states))
    _save(fig, path)


# ---------------------------------------------------------------------- markdown
def _verdict(ok: bool | None) -> str:
    return {True: "pass", False: "**FAIL**", None: "derived"}[ok]


def _vector(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"


def _header(d: Design) -> list[str]:
    states, inputs = _names(d)
    lines = [f"# Design report: {d.spec.name}", "",
             f"Design hash: `{d.hash}`", "",
             f"Verified: **{'yes' if d.verified else 'NO'}**", "",
             f"Dimensions: n = {d.spec.n}, m = {d.spec.m}, n_d = {d.spec.nd}, "
             f"p = {d.spec.p}, N = {d.spec.N}, λ = {d.spec.lam}", "", "Channels:", ""]
    for i, ch in enumerate(d.channels):
        lines.append(f"{i + 1}. states ({', '.join(states[j] for j in ch.states)}), "
                     f"inputs ({', '.join(inputs[j] for j in ch.inputs)}), "
                     f"disturbances {list(ch.dists)}")
    return lines


def _gains_table(d: Design) -> list[str]:
    g, a7 = d.gains, d.assumption7
    r, c = g.steady_size
    rows = [[f"ρ({name})", f"{value:.4f}", "< 1", _verdict(value < 1.0)]
            for name, value in g.rho.items()]
    rows += [
        ["Inequality (23), largest eigenvalue", f"{g.riccati_residual:.3e}", "≤ 0",
         _verdict(d.riccati_ok)],
        ["Assumption 17, rank of [[A-I, B], [C, 0]]",
         f"{g.steady_rank} of {r}x{c}, condition {g.steady_condition:.4g}", "full rank",
         _verdict(g.assumption17)],
        ["Assumption 7, scale of -B_d D_s covered",
         f"{a7.scale:.4f} (margin {100 * a7.margin:+.2f} %, worst vertex "
         f"{_vector(a7.worst_vertex)}, {a7.vertices_checked} vertices)", "≥ 1",
         _verdict(a7.holds)],
    ]
    return ["## Gains and assumptions", ""] + markdown_table(
        ["Check", "Value", "Requirement", "Result"], rows)


def _margins_table(d: Design) -> list[str]:
    """The hold loop's margins per plant input (apc_codegen.design.margins; informative)."""
    timed = d.spec.ts is not None
    f_unit, t_unit, t_scale = ("Hz", "ms", 1e3) if timed else ("cycles/step", "steps", 1.0)
    db = lambda v: f"{v:.1f} dB" if np.isfinite(v) else "none"  # noqa: E731
    late = lambda m: ([f"{m.late_peak_sensitivity:.2f}", f"{m.late_peak_hz:.3g}"]  # noqa: E731
                      if m.late_stable else ["unstable", "—"])
    lines = ["## Margins of the hold loop", "",
             "Where no constraint is active APC is linear (u = u_s + K (x - x_s), d̂ from the "
             "observer); its loop broken at each plant input, with the predicted states run on "
             "the commands; and M_s once more with the measured states one step late (an "
             "autopilot's extra lag). Informative: the certificate does not rest on it.", ""]
    if not d.hold_loop:
        return lines + ["None: Assumption 17 fails, so the steady state is not unique."]
    header = ["Input", "Phase margin", f"at [{f_unit}]", f"Delay margin [{t_unit}]",
              "Gain margin", "Gain reduction margin", "Peak sensitivity M_s", f"at [{f_unit}]",
              "M_s, state one step late", f"at [{f_unit}]"]
    return lines + markdown_table(header, [
        [m.input, f"{m.phase_margin_deg:.1f}°", f"{m.crossover_hz:.3g}",
         f"{t_scale * m.delay_margin_s:.3g}", db(m.gain_margin_db),
         db(m.gain_reduction_margin_db), f"{m.peak_sensitivity:.2f}", f"{m.peak_hz:.3g}",
         *late(m)] for m in d.hold_loop])


def _identification(d: Design) -> list[str]:
    """Where D_1, D_2 and E came from, when the design file read identified sets."""
    prov = d.spec.extra.get("identification")
    if not prov:
        return ["## Disturbance sets", "", "D_1 and D_2 as the design file declares them."]
    names = list(d.spec.signals.states)
    e = ", ".join(f"{n} ±{v:.3g}" for n, v in zip(names, prov["E_half_width"]) if v > 0)
    return ["## Disturbance sets, identified from flights", "",
            f"`{prov['file']}` (`apc identify --sets`): {prov['steps']} steps of "
            f"{len(prov['flights'])} flights ({', '.join(prov['flights'])}), each row of D_1 at "
            f"its {prov['coverage']:g} quantile, {100 * prov['joint_coverage']:.2f} % of the "
            f"steps inside all rows ({prov['discarded']} outside).", "",
            f"D_1 is the declared D_1 plus the identified offsets, row by row; D_2 covers the "
            f"identified rates and the declared D_2. The scenario approach (Campi & Garatti "
            f"2011, {prov['support_constraints']} support constraints) bounds the probability "
            f"that a new step falls outside the identified set by {prov['violation_bound']:.3g} "
            f"at confidence 1 - {prov['beta']:g} for independent steps, and by "
            f"{prov['violation_bound_decorrelated']:.3g} for steps "
            f"{prov['decorrelation_steps']} apart (the decorrelation time; the steps of a "
            "flight are not independent).", "",
            f"X is tightened by the estimation error E measured against the ground truth "
            f"({prov['truth_steps']} steps): X ⊖ E with {e}, so that the state constraints "
            "hold on the true state (robust output-feedback tube MPC, Mayne et al. 2006)."]


def _sets_table(d: Design) -> list[str]:
    rows = []
    for name, st in d.set_status().items():
        P = getattr(d.sets, name)
        rows.append([name, P.dim, P.n_facets, len(P.vertices) if P.dim <= 6 else "—",
                     _verdict(st["verified"])])
    return ["## Sets", ""] + markdown_table(
        ["Set", "Dimension", "Facets", "Vertices", "Verified"], rows)


def _checks_table(d: Design) -> list[str]:
    return ["## Set checks", ""] + markdown_table(
        ["Set", "Property", "Margin", "Result"],
        [[c.set, c.property, f"{c.margin:.3e}", _verdict(c.passed)] for c in d.checks])


def _rpi_facts(d: Design) -> list[str]:
    info = d.info
    lines = ["## RPI sets", "",
             "Excess: the set's support over that of Raković's outer approximation of the "
             "minimal RPI set, minus one; along the template's own rows, and the largest "
             "over 2000 random unit directions plus the facet normals and axes (S_K). "
             f"S_K's template in channels of more than two dimensions: "
             f"`{d.spec.tube_template}` (`[sets] tube_template`).", ""]
    largest, rows = info.get("excess_max", {}), []
    for name in ("D_L", "S_K"):
        for i, (terms, ratio) in enumerate(zip(info["rakovic_terms"][name],
                                               info["excess_over_rakovic"][name])):
            worst = largest.get(name)
            rows.append([i + 1, name, terms, f"{100 * (ratio - 1):+.3g} %",
                         f"{100 * worst[i]:+.3g} %" if worst else "—"])
    lines += markdown_table(["Channel", "Set", "Raković terms", "Excess along the template",
                             "Largest excess"], rows)
    steps = ", ".join(str(s) for s in info["gilbert_tan_steps"])
    return lines + ["", f"Gilbert–Tan steps for Θ, per channel: {steps}"]


def _timing(d: Design) -> list[str]:
    return ["## Computation time", "",
            ", ".join(f"{k} {v:.2f} s" for k, v in d.seconds.items())]


def _matrix(M: np.ndarray) -> list[str]:
    return ["    " + " ".join(f"{v:10.4f}" for v in row) for row in np.atleast_2d(M)]


def _matrices(d: Design) -> list[str]:
    g = d.gains
    return ["## Terminal gains", "", f"P ({g.P_source}):", "", *_matrix(g.P), "",
            f"K̄ ({g.P_source}):", "", *_matrix(g.K_bar)]


def _failures(d: Design) -> list[str]:
    return ["## Failures", "", *([f"- {f}" for f in d.failures] or ["None."])]


def _figures() -> list[str]:
    lines = ["## Figures"]
    for name, caption in FIGURES.items():
        lines += ["", f"![{caption}]({name})"]
    return lines
