"""docs/benchmarks.md from the JSON the measurements wrote (``make bench`` runs it).

``python -m apc_codegen.bench.markdown RESULT_DIRS... --out docs/benchmarks.md`` reads each
folder's ``bench.json`` (``apc bench``: the host harness, :mod:`apc_codegen.bench.host`, or a
``--target`` folder under QEMU, :mod:`apc_codegen.bench.target`) or ``link-bench.json``
(:mod:`firmware_bridge.link_bench`) and renders one section per result. Every figure in the
page comes from those files; ``--command`` (repeatable) names the commands that wrote them,
``--figure DIR`` copies that result's ``histogram.png`` beside the page.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

from apc_codegen.qp.controller import MODULE_LABELS
from apc_codegen.tables import markdown_table

__all__ = ["load_result", "render", "fmt_us", "fmt_count", "machine_line", "figure_name",
           "main"]



def load_result(folder: str | Path) -> dict:
    """One result folder: ``{"kind": "host" | "target" | "link", "dir": ..., "data": ...}``."""
    folder = Path(folder)
    if (folder / "bench.json").is_file():
        data = json.loads((folder / "bench.json").read_text())
        return {"kind": "target" if "target" in data else "host", "dir": folder, "data": data}
    if (folder / "link-bench.json").is_file():
        return {"kind": "link", "dir": folder,
                "data": json.loads((folder / "link-bench.json").read_text())}
    raise FileNotFoundError(f"{folder}: neither bench.json nor link-bench.json")


# ---- formatting ---------------------------------------------------------------------------

def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def fmt_us(v) -> str:
    """A time in µs: one decimal below 1000, whole µs with thousands separators above."""
    if _missing(v):
        return "—"
    return f"{v:.1f}" if abs(v) < 1000 else f"{v:,.0f}"


def fmt_count(v) -> str:
    """Iterations, instructions, bytes: an integer with thousands separators."""
    if _missing(v):
        return "—"
    r = round(float(v), 1)
    return f"{round(r):,}" if r.is_integer() else f"{r:,.1f}"


def _fmt_g(v, digits: int = 2) -> str:
    """A small accuracy figure (violation, gap, |Δu|) in scientific notation."""
    if _missing(v):
        return "—"
    return "0" if v == 0 else f"{v:.{digits}e}"


def _ms(v) -> str:
    return "—" if _missing(v) else f"{v:.1f}"


def _kib(n: int) -> str:
    return f"{n:,} B ({n / 1024:.1f} KiB)"


def _yes(v) -> str:
    return "yes" if v else "**no**"


def _iterations(st: dict) -> str:
    """A module's iterations ``p50 / p99 / max`` ("—" for the whole step)."""
    if st.get("iters_p50") is None:
        return "—"
    return " / ".join(fmt_count(st[f"iters_{q}"]) for q in ("p50", "p99", "max"))


def machine_line(m: dict) -> str:
    """The ``machine`` entry of a bench.json as one line."""
    return (f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('system', '?')}, "
            f"Python {m.get('python', '?')}")


def figure_name(result: dict) -> str:
    """The file name a result's histogram gets beside the page (bench-drone-daqp.png, ...)."""
    d = result["data"]
    return f"bench-{d['design']}-{d['target'] if result['kind'] == 'target' else d['backend']}.png"


def _title(result: dict) -> str:
    d = result["data"]
    if result["kind"] == "host":
        peers = ", with the peer solvers" if d.get("peers") else ""
        return f"{d['design']}, {d['backend']}{peers}, {d['steps']:,} steps (this machine)"
    if result["kind"] == "target":
        return f"{d['design']}, {d['target']} ({d['float_type']}, QEMU {d['qemu']['machine']})"
    return "The bridge's loop under a datagram flood"


def _anchor(title: str) -> str:
    keep = [c for c in title.lower() if c.isalnum() or c in " -_"]
    return "".join(keep).replace(" ", "-")


# ---- sections -----------------------------------------------------------------------------

def _provenance(result: dict, machine: dict | None) -> list[str]:
    d = result["data"]
    m = d.get("machine") if isinstance(d, dict) else None
    src = f"`{result['dir'] / ('link-bench.json' if result['kind'] == 'link' else 'bench.json')}`"
    line = f"Source: {src}"
    if m and (machine is None or m != machine):
        line += f"; measured {m.get('date', '?')} on {machine_line(m)}"
    return [line + ".", ""]


def _host(result: dict, figure: str | None) -> list[str]:
    d = result["data"]
    mods = d["modules"]
    out = [f"{d['steps']:,} steps of the recorded closed loop, each figure the median over "
           f"{d['repeats_timed']} timed replays (after one warm-up), times in µs.", ""]
    rows = []
    for key, label in MODULE_LABELS.items():
        st = mods[key]
        rows.append([label, fmt_us(st["p50_us"]), fmt_us(st["p99_us"]), fmt_us(st["max_us"]),
                     _iterations(st), fmt_count(st["unsolved"])])
    out += markdown_table(["module", "p50", "p99", "max", "iterations p50 / p99 / max",
                   "unsolved (step: fallbacks)"], rows)
    ctrl = mods["controller"]
    if d["backend"] == "osqp" and "polished" in ctrl:
        out += ["", f"P_N ended by the polish on {ctrl['polished']:,} of {d['steps']:,} steps "
                f"({100 * ctrl['polished'] / d['steps']:.0f} %)."]
    if d.get("c_peers"):
        out += _c_peers(d)
    if "step_over_limit" in d:
        r = d["step_over_limit"]
        out += ["", f"Our step p50 over a plain loop of its {r['multiply_adds']:,} multiply-adds "
                f"(`step_over_limit`; the loop {fmt_us(r['limit_us'])} µs, timed in the same "
                f"rounds): **{r['median']:.2f}×**, the median of "
                + ", ".join(f"{x:.2f}" for x in r["rounds"]) + "."]
    if "against" in d:
        out += _against(d)
    if d.get("peers"):
        out += ["", "Peers called from Python on the same QPs (wall time of the calls for "
                "P_d + P_r + P_N per step: OSQP warm at eps 1e-5, every other solver cold on "
                "every QP; accuracy against OSQP at 1e-10):", ""]
        rows = [[p["solver"], fmt_us(p["wall_p50_us"]), fmt_us(p.get("wall_p99_us")),
                 _fmt_g(p["max_violation"]), _fmt_g(p["objective_gap"], 1),
                 fmt_count(p["failures"])] for p in d["peers"]]
        out += markdown_table(["solver", "wall p50 (Python call)", "wall p99", "max violation",
                       "objective gap", "failures"], rows)
    if figure:
        out += ["", f"![{d['design']}, {d['backend']}: per-module time histogram]({figure})"]
    return out


def _c_peers(d: dict) -> list[str]:
    """The C peers beside our step, timed in the same rounds (medians over them)."""
    mods = d["modules"]
    rounds = d.get("step_rounds") or []
    ours = [["apc step (this folder)", "P_d + P_r + P_N + observer + eq. (12)",
             fmt_us(mods["step"]["p50_us"]), fmt_us(mods["step"]["p99_us"]),
             fmt_us(mods["step"]["max_us"]), fmt_count(mods["step"]["unsolved"]), "—", "—"]]
    if rounds:
        ours[0][2:4] = [fmt_us(_median([r["p50_us"] for r in rounds])),
                        fmt_us(_median([r["p99_us"] for r in rounds]))]
    rows = [[p["solver"], p["qps"], "skipped: " + p["skipped"], "", "", "", "", ""]
            if "skipped" in p else
            [p["solver"], p["qps"], fmt_us(p["p50_us"]), fmt_us(p["p99_us"]),
             fmt_us(p["max_us"]), fmt_count(p["failures"]), _fmt_g(p["max_violation"]),
             _fmt_g(p["objective_gap"], 1)] for p in d["c_peers"]]
    return ["", f"Peers in C on the same QPs and trajectory, each pinned to CPU 0 and timed in "
            f"{len(rounds) or 1} rounds alternating with our harness (per step, µs; DAQP's "
            "C API with its own update of each QP, OSQP's generated code with the backend's "
            "settings but without apc's polish, CVXPYgen's solver of P_N; failures: steps "
            "not solved; accuracy of P_N against OSQP at 1e-10):", ""] + markdown_table(
        ["solver", "QPs per step", "p50", "p99", "max", "failures", "max violation",
         "objective gap"], ours + rows)


def _against(d: dict) -> list[str]:
    """Our step beside another generated folder's, timed alternating on the same trajectory."""
    a, rounds = d["against"], d.get("step_rounds") or []
    ours = (_median([r["p50_us"] for r in rounds]), _median([r["p99_us"] for r in rounds]))
    return ["", f"Our step beside the generated code of `{a['folder']}` (the same design, "
            f"its harness on the same trajectory, timed in {len(a['rounds'])} rounds "
            "alternating with ours; µs):", ""] + markdown_table(
        ["code", "step p50", "step p99"],
        [["this folder", fmt_us(ours[0]), fmt_us(ours[1])],
         [f"`{a['folder']}`", fmt_us(a["p50_us"]), fmt_us(a["p99_us"])],
         ["ours / theirs (median over the rounds)", f"{a['p50_ratio']:.2f}",
          f"{a['p99_ratio']:.2f}"]])


def _median(values) -> float:
    v = sorted(values)
    return 0.5 * (v[(len(v) - 1) // 2] + v[len(v) // 2])


def _target(result: dict, figure: str | None) -> list[str]:
    d = result["data"]
    mhz = d["clock_mhz"]
    out = [f"{d['steps']:,} steps on {d['mcu']} at {mhz:g} MHz, instructions counted by QEMU "
           f"(`-icount shift={d['qemu']['icount_shift']}`); µs at {mhz:g} MHz with CPI "
           f"{d['cpi_assumed']:g} assumed.", ""]
    rows = []
    for key, label in MODULE_LABELS.items():
        st = d["modules"][key]
        rows.append([label] + [fmt_count(st[f"instructions_{q}"]) for q in ("p50", "p99", "max")]
                    + [fmt_us(st["max_us"]), _iterations(st), fmt_count(st["unsolved"]),
                       fmt_count(st.get("capped"))])
    out += markdown_table(["module", "instructions p50", "p99", "max", "max µs",
                   "iterations p50 / p99 / max", "unsolved (step: fallbacks)", "capped"], rows)
    ram, caps, worst = d["ram"], d["iteration_caps"], d["worst_step_instructions"]
    items = [
        ("flash (.text + .data of the smallest firmware)", _kib(d["flash_bytes"])),
        ("RAM (.data + .bss + peak stack of the step)",
         f"{_kib(d['ram_bytes'])}: {ram['data']:,} + {ram['bss']:,} + {ram['stack_peak']:,}"),
        ("heap", f"{d['heap_bytes']:,} B"),
        ("budget", f"{d['budget_instructions']:,} instructions"),
        ("iteration caps P_d / P_r / P_N",
         " / ".join(str(caps[k]) for k in ("p_d", "p_r", "p_n"))),
        ("steps that reached a cap", fmt_count(d["capped_steps"])),
        ("worst step with / without the caps",
         f"{worst['with_cap']:,} / {worst['without_cap']:,} instructions"),
        ("bit-identical to the same sources on the host", _yes(d["host_identical"])),
        ("max |Δu| vs the host double build (before the first fallback / whole run)",
         f"{_fmt_g(d['max_abs_du_vs_double_before_fallback'])} / "
         f"{_fmt_g(d['max_abs_du_vs_double'])}"),
        ("first fallback step", "none" if d["first_fallback_step"] is None
         else f"{d['first_fallback_step']:,}"),
        ("fallback steps (certified shifted solution)", fmt_count(d["fallback_steps"])),
        ("fallback steps of the same build in double (same blocks and caps)",
         "—" if d.get("double_same_caps_fallback_steps") is None
         else fmt_count(d["double_same_caps_fallback_steps"])),
        ("constraint violations (max)",
         f"{d['violations']:,} ({_fmt_g(d['max_constraint_violation'])})"),
    ]
    items += [(name, f"`{version}`") for name, version in d.get("toolchain", {}).items()]
    out += [""] + markdown_table(["", ""], [[k, v] for k, v in items])
    if figure:
        out += ["", f"![{d['design']} on {d['target']}: instructions per module]({figure})"]
    return out


def _link(result: dict) -> list[str]:
    floods = result["data"]
    out = ["A real-time hover flight against `apc mock-vehicle` per flood, flooded from a third "
           "process over loopback in mid-mission; loop period in ms (during the flood window / "
           "over the whole flight).", ""]
    rows = []
    for f in floods:
        p = f["period_ms"]
        during, flight = p.get("during_flood"), p.get("flight")

        def three(s):
            return "—" if not s else " / ".join(_ms(s[q]) for q in ("p50", "p99", "max"))
        rejected = ", ".join(f"{k} {v:,}" for k, v in f["rejected_datagrams"].items() if v)
        rows.append([f["flood"], f"{f['datagrams']:,}",
                     f"{f['rate_target']:,.0f} / " + ("—" if _missing(f["rate_achieved"])
                                                     else f"{f['rate_achieved']:,.0f}"),
                     three(during) + ("" if not during else f" ({during['steps']} steps)"),
                     three(flight), f["result"], str(len(f["failsafes"])),
                     fmt_count(f["overruns"]), rejected or "none",
                     f"{f['tlog_records']:,} / {f['tlog_bad_records']:,}",
                     f"{_yes(f['replay_reproduced'])} ({f['replay_compared_steps']:,} steps)"])
    out += markdown_table(["flood", "datagrams", "rate target / achieved [1/s]",
                   "period during flood p50 / p99 / max", "period over the flight",
                   "result", "failsafes", "overruns", "rejected datagrams",
                   "tlog records / failing CRC", "apc replay reproduces"], rows)
    return out


# ---- the page -----------------------------------------------------------------------------

def render(results: list[dict], commands: list[str] = (), figures: dict | None = None,
           date: str | None = None) -> str:
    """The markdown page. ``figures``: result dir -> the figure's path relative to the page."""
    figures = figures or {}
    machines = [r["data"]["machine"] for r in results
                if isinstance(r["data"], dict) and "machine" in r["data"]]
    machine = machines[0] if machines else None
    date = date or time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out = ["# Benchmarks", "",
           "<!-- Written by `python -m apc_codegen.bench.markdown` (`make bench`); do not edit: "
           "every figure comes from the JSON files named in each section. -->", "",
           f"Written {date}. Measured on: {machine_line(machine) if machine else 'unknown'}"
           + (f" ({machine['date']})" if machine else "") + ".", ""]
    if commands:
        out += ["Commands:", "", "```"] + list(commands) + ["```", ""]
    out += ["Timing is measured, never asserted by the tests. This machine's speed drifts "
            "between runs (a VM shares its cores), so single figures scatter; compare the "
            "figures of one page with each other.", ""]
    out += ["Sections:", ""] + [f"* [{_title(r)}](#{_anchor(_title(r))})" for r in results]
    for r in results:
        out += ["", f"## {_title(r)}", ""] + _provenance(r, machine)
        if r["kind"] == "host":
            out += _host(r, figures.get(str(r["dir"])))
        elif r["kind"] == "target":
            out += _target(r, figures.get(str(r["dir"])))
        else:
            out += _link(r)
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apc_codegen.bench.markdown",
                                description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", help="folders with bench.json or link-bench.json")
    p.add_argument("--out", default="docs/benchmarks.md", help="the markdown file to write")
    p.add_argument("--command", action="append", default=[],
                   help="a command that produced the results (repeatable, listed in order)")
    p.add_argument("--figure", action="append", default=[], metavar="DIR",
                   help="copy this result's histogram.png beside the page (repeatable)")
    args = p.parse_args(argv)
    results = [load_result(d) for d in args.results]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figures = {}
    for folder in args.figure:
        r = next((r for r in results if Path(r["dir"]) == Path(folder)), None)
        if r is None:
            p.error(f"--figure {folder}: not one of the results")
        src = Path(folder) / "histogram.png"
        if r["kind"] == "link" or not src.is_file():
            p.error(f"--figure {folder}: no histogram.png there")
        dest = out.parent / figure_name(r)
        shutil.copyfile(src, dest)
        figures[str(r["dir"])] = os.path.relpath(dest, out.parent)
    out.write_text(render(results, args.command, figures))
    print(f"wrote {out}" + (f" and {', '.join(figures.values())}" if figures else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
