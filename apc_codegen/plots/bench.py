"""Histogram of per-module solve times like the paper's Fig. 15."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from apc_codegen.emit.targets import Target
from apc_codegen.plots import pyplot as plt
from apc_codegen.plots import save_figure
from apc_codegen.qp.controller import MODULE_LABELS, MODULES

__all__ = ["write_histograms", "target_histogram", "flight_histogram"]


def _panels(data: dict, floor: float, top: float, budget: float, titles: dict):
    """One log-axis histogram per module of ``data`` (module -> values per step), from the
    smallest value (at least ``floor``) to ``top``, the ``budget`` dashed."""
    fig, axes = plt.subplots(len(data), 1, figsize=(7, 8), sharex=True)
    lo = max(floor, min(float(v.min()) for v in data.values()))
    bins = np.logspace(np.log10(lo), np.log10(top), 80)
    for ax, (module, v) in zip(axes, data.items()):
        ax.hist(np.maximum(v, lo), bins=bins, color="0.5" if module == "step" else "C0")
        ax.axvline(budget, color="C3", ls="--", lw=1)
        ax.set_title(titles[module], fontsize=9)
        ax.set_ylabel("steps")
        ax.set_xscale("log")
    return fig, axes


def _time_title(module: str, p50: float, p99: float, top: float) -> str:
    """A time panel's title: the module and its p50, p99 and max in µs."""
    return f"{MODULE_LABELS[module]}: p50 {p50:.1f} µs, p99 {p99:.1f} µs, max {top:.1f} µs"


def _save(fig, title: str, path: Path) -> Path:
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def write_histograms(rows: list[dict], result: dict, out: Path, columns: dict,
                     budget_us: float) -> list[Path]:
    """One panel per module (``columns``: module -> its time column) on a log time axis, the
    sample time ``budget_us`` marked."""
    last = max(r["repeat"] for r in rows)
    times = {m: np.array([r[c] for r in rows if r["repeat"] == last]) for m, c in columns.items()}
    st = result["modules"]
    titles = {m: _time_title(m, st[m]["p50_us"], st[m]["p99_us"], st[m]["max_us"])
              for m in times}
    fig, axes = _panels(times, 0.1, budget_us * 1.5, budget_us, titles)
    axes[-1].set_xlabel("time per step [µs] (dashed: the 33.33 ms sample time)")
    return [_save(fig, f"{result['design']} — {result['backend']} — {len(times['step'])} steps",
                  out / "histogram.png")]


def flight_histogram(times: dict, title: str, path: Path, budget_us: float) -> Path:
    """Fig. 15 of a flight: one panel per module (``times``: module -> its measured µs on each
    controller step of the flight, non-finite values left out), p50/p99/max in its title, the
    sample time ``budget_us`` dashed; written to ``path``."""
    data = {m: v[np.isfinite(v)] for m, v in times.items()}
    titles = {m: _time_title(m, *np.percentile(v, [50, 99]), v.max()) for m, v in data.items()}
    fig, axes = _panels(data, 0.1, budget_us * 1.5, budget_us, titles)
    axes[-1].set_xlabel(f"time per step [µs], as measured in flight (dashed: the "
                        f"{budget_us / 1e3:.2f} ms sample time)")
    return _save(fig, title, path)


def target_histogram(rows: list[dict], result: dict, tgt: Target, out: Path) -> list[Path]:
    """Per-module histograms in instructions, with µs at the target's clock (CPI 1) on top."""
    data = {m: np.array([r["ticks"][i] / tgt.ticks_per_instruction for r in rows])
            for i, m in enumerate(MODULES)}
    budget = result["budget_instructions"]
    st = result["modules"]
    titles = {m: f"{m}: p50 {st[m]['instructions_p50']:,} / p99 {st[m]['instructions_p99']:,}"
                 f" / max {st[m]['instructions_max']:,} instructions" for m in data}
    top = max(float(data["step"].max()), budget) * 1.3
    fig, axes = _panels(data, 10.0, top, budget, titles)
    secondary = axes[0].secondary_xaxis("top", functions=(lambda x: x / tgt.clock_mhz,
                                                          lambda t: t * tgt.clock_mhz))
    secondary.set_xlabel(f"µs at {tgt.clock_mhz:g} MHz, CPI 1.0 assumed", fontsize=8)
    axes[-1].set_xlabel(f"instructions per step under QEMU {tgt.qemu_machine} (dashed: the "
                        f"budget, {tgt.budget_us:g} µs)")
    return [_save(fig, f"{result['design']} on {tgt.name} ({result['float_type']}) — "
                       f"{len(rows)} steps", out / "histogram.png")]
