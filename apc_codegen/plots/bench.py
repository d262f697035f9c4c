"""Histogram of per-module solve times like the paper's Fig. 15."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from apc_codegen.emit.targets import Target
from apc_codegen.plots import pyplot as plt
from apc_codegen.qp.controller import MODULES

__all__ = ["write_histograms"]

_LABELS = {"observer": "observer (DOB + P_d)", "reference": "reference (P_r)",
           "controller": "controller (P_N + eq. 12)", "step": "whole step"}


def write_histograms(rows: list[dict], result: dict, out: Path, columns: dict,
                     budget_us: float) -> list[Path]:
    """One panel per module (``columns``: module -> its time column) on a log time axis, the
    sample time ``budget_us`` marked."""
    last = max(r["repeat"] for r in rows)
    fig, axes = plt.subplots(len(columns), 1, figsize=(7, 8), sharex=True)
    times = {m: np.array([r[c] for r in rows if r["repeat"] == last]) for m, c in columns.items()}
    lo = max(0.1, min(float(t.min()) for t in times.values()))
    bins = np.logspace(np.log10(lo), np.log10(budget_us * 1.5), 80)
    for ax, (module, t) in zip(axes, times.items()):
        ax.hist(np.maximum(t, lo), bins=bins, color="0.5" if module == "step" else "C0")
        ax.axvline(budget_us, color="C3", ls="--", lw=1)
        st = result["modules"][module]
        ax.set_title(f"{_LABELS[module]}: p50 {st['p50_us']:.1f} µs, p99 {st['p99_us']:.1f} µs, "
                     f"max {st['max_us']:.1f} µs", fontsize=9)
        ax.set_ylabel("steps")
        ax.set_xscale("log")
    axes[-1].set_xlabel("time per step [µs] (dashed: the 33.33 ms sample time)")
    fig.suptitle(f"{result['design']} — {result['backend']} — {len(times['step'])} steps",
                 fontsize=10)
    fig.tight_layout()
    path = out / "histogram.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def target_histogram(rows: list[dict], result: dict, tgt: Target, out: Path) -> list[Path]:
    """Per-module histograms in instructions, with µs at the target's clock (CPI 1) on top."""
    fig, axes = plt.subplots(len(MODULES), 1, figsize=(7, 8), sharex=True)
    data = {m: np.array([r["ticks"][i] / tgt.ticks_per_instruction for r in rows])
            for i, m in enumerate(MODULES)}
    lo = max(10.0, min(float(v.min()) for v in data.values()))
    hi = max(float(data["step"].max()), result["budget_instructions"]) * 1.3
    bins = np.logspace(math.log10(lo), math.log10(hi), 80)
    for i, (ax, (module, v)) in enumerate(zip(axes, data.items())):
        ax.hist(np.maximum(v, lo), bins=bins, color="0.5" if module == "step" else "C0")
        ax.axvline(result["budget_instructions"], color="C3", ls="--", lw=1)
        st = result["modules"][module]
        ax.set_title(f"{module}: p50 {st['instructions_p50']:,} / p99 {st['instructions_p99']:,}"
                     f" / max {st['instructions_max']:,} instructions", fontsize=9)
        ax.set_ylabel("steps")
        ax.set_xscale("log")
        if i == 0:
            top = ax.secondary_xaxis("top", functions=(lambda x: x / tgt.clock_mhz,
                                                       lambda t: t * tgt.clock_mhz))
            top.set_xlabel(f"µs at {tgt.clock_mhz:g} MHz, CPI 1.0 assumed", fontsize=8)
    axes[-1].set_xlabel(f"instructions per step under QEMU {tgt.qemu_machine} (dashed: the "
                        f"budget, {tgt.budget_us:g} µs)")
    fig.suptitle(f"{result['design']} on {tgt.name} ({result['float_type']}) — "
                 f"{len(rows)} steps", fontsize=10)
    fig.tight_layout()
    path = out / "histogram.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
