"""Figures of a flight, like the paper's Fig. 10/11 (wind test) and Fig. 13/14 (bungee test).

- ``<stem>_phase.png``: the phase plane (p_y, altitude) with the references, the reachable
  references r_f and the flown path (take-off and landing thin, APC bold);
- ``<stem>_signals.png``: (a) outputs with references and r_f, (b) inputs (roll and throttle,
  with U and the throttle bound of U_s), (c) disturbance estimates d̂ and d_f as accelerations,
  with the true disturbance of the mock when its record is given;
- ``<stem>_timing.png``: the controller's module times on each of its steps in the flight
  (observer, reference, controller, whole step), like the paper's Fig. 15, against the sample
  time.

:func:`write_comparison` puts several flights into one phase plane (e.g. the wind levels and
the zero-estimate variant, as in Fig. 10).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.plots.bench import flight_histogram
from firmware_bridge.controllers import MODULES
from firmware_bridge.records import companion_paths, flight_path, load_steps

__all__ = ["write_flight_plots", "write_comparison"]

_LETTERS = {"wind-test": "ABC", "bungee-test": "DEF"}


def _load(log) -> tuple[dict, list[str], dict]:
    return load_steps(companion_paths(log)["steps"])


def _phase_plane(ax, a: dict, meta: dict, label: str | None = None, color=None) -> None:
    hover = meta["hover_altitude"]
    apc = a["stepped"] == 1
    y, alt = flight_path(a, hover)
    ax.plot(y, alt, lw=0.6, color=color or "0.6")
    ax.plot(np.where(apc, y, np.nan), np.where(apc, alt, np.nan), lw=1.6, color=color,
            label=label)
    rf = a["r_f"]
    ax.plot(rf[:, 0], hover - rf[:, 1], ls=":", lw=1.0, color=color or "C3")


def _references(ax, meta: dict) -> None:
    mission = meta["mission"]
    letters = _LETTERS.get(mission["name"], "")
    for i, h in enumerate(mission["holds"]):
        ax.plot(h["p_y"], h["altitude"], "k*", ms=10)
        name = letters[i] if i < len(letters) else str(i + 1)
        ax.annotate(f"Ref {name}", (h["p_y"], h["altitude"]), textcoords="offset points",
                    xytext=(6, 6), fontsize=8)


def _finish_phase(ax, meta: dict) -> None:
    if meta["mission"]["name"] == "bungee-test":
        th = np.linspace(0, np.pi, 200)
        ax.plot(1.7 * np.cos(th), 1.7 * np.sin(th), "k--", lw=0.7, label="band slack ($l_c$)")
    ax.set_xlabel("$p_y$ [m]")
    ax.set_ylabel("altitude $-p_z$ [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def _truth(a: dict, truth: dict | None):
    """The mock's true disturbance on the bridge's time axis (via LOCAL_POSITION_NED stamps)."""
    if truth is None:
        return None
    ok = np.isfinite(a["stamp_ms"])
    if ok.sum() < 2:
        return None
    t_vehicle = a["stamp_ms"][ok] * 1e-3
    t_bridge = np.interp(truth["t"], t_vehicle, a["t"][ok], left=np.nan, right=np.nan)
    return t_bridge, truth["a_dist"]


def _signals(a: dict, meta: dict, title: str, truth, path: Path, u_s_throttle) -> Path:
    hover, ts = meta["hover_altitude"], meta["period"]
    t, apc = a["t"], a["stepped"] == 1
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    ax = axes[0]
    ax.plot(t, a["x_raw"][:, 0], label="$p_y$")
    ax.plot(t, hover - a["x_raw"][:, 1], label="altitude")
    ax.plot(t, a["r"][:, 0], "k--", lw=0.8, label="$r$")
    ax.plot(t, hover - a["r"][:, 1], "k--", lw=0.8)
    ax.plot(t, a["r_f"][:, 0], ":", color="C3", label="$r_f$")
    ax.plot(t, hover - a["r_f"][:, 1], ":", color="C3")
    ax.set_ylabel("(a) outputs [m]")
    ax = axes[1]
    ax.plot(t, a["sp_roll"], label="roll $\\varphi_c$ [rad]")
    ax.plot(t, a["sp_throttle"], label="throttle")
    ax.axhline(0.35, color="0.5", lw=0.6, ls="--")
    ax.axhline(-0.35, color="0.5", lw=0.6, ls="--", label="U (roll)")
    if u_s_throttle is not None:
        ax.axhline(u_s_throttle, color="C3", lw=0.8, ls=":", label="throttle bound of $U_s$")
    ax.set_ylabel("(b) inputs")
    ax = axes[2]
    for j, name in ((2, "lateral"), (3, "down")):
        ax.plot(t, np.where(apc, a["d_hat"][:, j] / ts, np.nan), lw=0.8,
                label=f"$\\hat d$ {name}")
        ax.plot(t, np.where(apc, a["d_f"][:, j] / ts, np.nan), lw=1.2, ls="--",
                label=f"$d_f$ {name}")
    tr = _truth(a, truth)
    if tr is not None:
        ax.plot(tr[0], tr[1][:, 1], color="k", lw=0.7, label="true lateral (mock)")
        ax.plot(tr[0], tr[1][:, 2], color="0.4", lw=0.7, label="true down (mock)")
    ax.set_ylabel("(c) disturbance [m/s$^2$]")
    ax.set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def write_flight_plots(log: str | Path, truth: dict | None = None,
                       u_s_throttle: float | None = None) -> list[Path]:
    """Write the phase-plane and signal figures of a bridge-written flight.

    Parameters
    ----------
    log : str or Path
        The flight's tlog (its ``.steps.npz`` is read).
    truth : dict, optional
        The mock's record (``t``, ``a_dist``) for the true disturbance.
    u_s_throttle : float, optional
        The throttle bound of U_s to mark (read from the summary when omitted).

    Returns
    -------
    list of Path
        The figures: phase plane, signals and, if the controller stepped, its times.
    """
    a, _, meta = _load(log)
    paths = companion_paths(log)
    if u_s_throttle is None and paths["summary"].exists():
        u_s_throttle = json.loads(paths["summary"].read_text())["u_s_thrust_max"]["throttle"]
    stem = paths["figures"]
    title = f"{meta['mission']['name']} — {meta['config']['controller']}"
    fig, ax = plt.subplots(figsize=(7, 5))
    _phase_plane(ax, a, meta, label="APC path", color="C0")
    _references(ax, meta)
    _finish_phase(ax, meta)
    ax.set_title(title, fontsize=10)
    phase = stem.with_name(stem.name + "_phase.png")
    fig.tight_layout()
    save_figure(fig, phase)
    signals = _signals(a, meta, title, truth, stem.with_name(stem.name + "_signals.png"),
                       u_s_throttle)
    timing = _timing(a, meta, title, stem.with_name(stem.name + "_timing.png"))
    return [phase, signals] + ([timing] if timing else [])


def _timing(a: dict, meta: dict, title: str, path: Path) -> Path | None:
    """The module times of the controller's steps (``<stem>_timing.png``); None (no figure)
    when the controller never stepped."""
    stepped = a["stepped"] == 1
    times = {m: np.asarray(a[f"t_{m}_us"][stepped], float) for m in MODULES}
    if not all(np.isfinite(v).any() for v in times.values()):
        return None
    return flight_histogram(times, f"{title} — controller times in flight, "
                                   f"{int(stepped.sum())} steps", path, 1e6 * meta["period"])


def write_comparison(logs: dict[str, str | Path], out: str | Path) -> Path:
    """Several flights of one mission in one phase plane (Fig. 10 / Fig. 13 style)."""
    fig, ax = plt.subplots(figsize=(7, 5))
    meta = None
    for i, (label, log) in enumerate(logs.items()):
        a, _, meta = _load(log)
        _phase_plane(ax, a, meta, label=label, color=f"C{i}")
    if meta is not None:
        _references(ax, meta)
        _finish_phase(ax, meta)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    return save_figure(fig, out)
