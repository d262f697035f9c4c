"""Histogram of per-module solve times like the paper's Fig. 15."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["write_histograms"]

_LABELS = {"observer": "observer (DOB + P_d)", "reference": "reference (P_r)",
           "controller": "controller (P_N + eq. 12)", "step": "whole step"}


def write_histograms(rows: list[dict], result: dict, out: Path) -> list[Path]:
    """One panel per module on a log time axis, the 33.33 ms sample time marked."""
    from .bench import BUDGET_US, MODULES
    last = max(r["repeat"] for r in rows)
    fig, axes = plt.subplots(len(MODULES), 1, figsize=(7, 8), sharex=True)
    times = {m: np.array([r[c] for r in rows if r["repeat"] == last]) for m, c in MODULES.items()}
    lo = max(0.1, min(float(t.min()) for t in times.values()))
    bins = np.logspace(np.log10(lo), np.log10(BUDGET_US * 1.5), 80)
    for ax, (module, t) in zip(axes, times.items()):
        ax.hist(np.maximum(t, lo), bins=bins, color="0.5" if module == "step" else "C0")
        ax.axvline(BUDGET_US, color="C3", ls="--", lw=1)
        st = result["modules"][module]
        ax.set_title(f"{_LABELS[module]}: p50 {st['p50_us']:.1f} µs, p99 {st['p99_us']:.1f} µs, "
                     f"max {st['max_us']:.1f} µs", fontsize=9)
        ax.set_ylabel("steps")
        ax.set_xscale("log")
    axes[-1].set_xlabel("time per step [µs] (dashed: the 33.33 ms sample time)")
    fig.suptitle(f"{result['design']} — {result['backend']} — {len(times['step'])} steps", fontsize=10)
    fig.tight_layout()
    path = out / "histogram.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
