"""The paper's rig on PX4 SITL: the flights that identify the drone design's disturbance sets,
the flights that validate it, PX4's own controller beside APC, and the page of the results.

::

    python -m firmware_bridge.tools.rig identify --out build/rig     # 4 flights, then apc identify
    python -m firmware_bridge.tools.rig validate --out build/rig     # wind tests, hover, baselines,
                                                               # the GPS setup: results.json
    python -m firmware_bridge.tools.rig page build/rig/results.json --out docs/px4-rig.md

Every flight starts a PX4 SITL of its own (:class:`.px4_sitl.Px4Sitl`: a fresh work folder,
one PX4 at a time). The rig's PX4 loads ``designs/px4-mocap-rig.params`` (EKF2 on external
vision) and the bridge runs with ``--mocap sih:seed=N``; the GPS setup is PX4 SIH's default,
with the state from EKF2's estimate and ``--truth``. Each mocap flight uses its own noise seed
(PX4 SIH seeds its sensor noise with a constant, so repeating a mission repeats its draw: the
validation flights are other missions or other mocap seeds than the identification's).

Tooling, not part of the bridge (which never imports it).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apc_codegen.tables import markdown_table
from firmware_bridge.bridge_config import add_controller_folder
from firmware_bridge.tools.px4_sitl import MOCAP_RIG_PARAMS, STARTED_TEXT, Px4Sitl, load_params

__all__ = ["Flight", "IDENTIFY", "VALIDATE", "fly", "identify", "validate", "write_page"]

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "designs" / "missions"
OFFBOARD_PORT = "udpin:127.0.0.1:14540"


@dataclass(frozen=True)
class Flight:
    """One flight of the campaign: its name, the controller, the setup and the mission."""

    name: str
    mission: str
    scale: float = 1.0
    seed: int = 0
    controller: str = "c"              # c, zero-estimate, px4-offboard, px4-loiter
    setup: str = "mocap"               # mocap (the rig) or gps (PX4 SIH's default)


IDENTIFY = (
    Flight("identify-hover", "hover", 1.0, 1),
    Flight("identify-box", str(MISSIONS / "box.toml"), 1.0, 2),
    Flight("identify-bungee-references", "bungee-test", 0.5, 3),
    Flight("identify-sweep", str(MISSIONS / "sweep.toml"), 1.0, 7),
)
"""The identification flights: never the wind test, which validates."""

IDENTIFY_GPS = (
    Flight("gps-identify-hover", "hover", 1.0, 0, "c", "gps"),
    Flight("gps-identify-box", str(MISSIONS / "box.toml"), 1.0, 0, "c", "gps"),
)
"""The GPS setup's identification flights (PX4 SIH's default: the state from EKF2)."""

VALIDATE = (
    Flight("wind-test-1", "wind-test", 1.0, 4),
    Flight("wind-test-2", "wind-test", 1.0, 5),
    Flight("wind-test-3", "wind-test", 1.0, 6),
    Flight("hover", "hover", 1.0, 8),
    Flight("wind-test-zero-estimate", "wind-test", 1.0, 4, "zero-estimate"),
    Flight("wind-test-px4-offboard", "wind-test", 1.0, 4, "px4-offboard"),
    Flight("wind-test-px4-loiter", "wind-test", 1.0, 4, "px4-loiter"),
    Flight("gps-wind-test", "wind-test", 1.0, 0, "c", "gps"),
    Flight("gps-wind-test-px4-offboard", "wind-test", 1.0, 0, "px4-offboard", "gps"),
    Flight("gps-wind-test-px4-loiter", "wind-test", 1.0, 0, "px4-loiter", "gps"),
)
"""The validation flights and the comparison beside them."""

#: The flights of the side-by-side table, in its order.
COMPARISON = ("wind-test-1", "wind-test-zero-estimate", "wind-test-px4-offboard",
              "wind-test-px4-loiter", "gps-wind-test", "gps-wind-test-px4-offboard",
              "gps-wind-test-px4-loiter")


def _px4(flight: Flight) -> Px4Sitl:
    if flight.setup == "mocap":
        return Px4Sitl(params=load_params(MOCAP_RIG_PARAMS), ready_text=STARTED_TEXT,
                       ready_timeout_s=90.0, lock_timeout_s=900.0, keep=True)
    return Px4Sitl(ready_timeout_s=90.0, lock_timeout_s=900.0, keep=True)


def fly(flight: Flight, design: str, out: Path) -> dict:
    """One flight against a PX4 SITL of its own; its record (a dict for results.json). The
    tlog, step log, summary and PX4's ULog go to ``out``."""
    from firmware_bridge.bridge import Bridge, BridgeConfig
    from firmware_bridge.tools.px4_baseline import BaselineConfig, fly_px4_controller
    out.mkdir(parents=True, exist_ok=True)
    mocap = f"sih:seed={flight.seed}" if flight.setup == "mocap" else None
    with _px4(flight) as px4:
        if flight.controller.startswith("px4-"):
            summary = fly_px4_controller(BaselineConfig(
                mode=flight.controller[4:], connect=OFFBOARD_PORT, mission=flight.mission,
                duration_scale=flight.scale, mocap=mocap))
        else:
            cfg = BridgeConfig(connect=OFFBOARD_PORT, controller_folder=design,
                               mission=flight.mission,
                               duration_scale=flight.scale, controller=flight.controller,
                               log=str(out / f"{flight.name}.tlog"), mocap=mocap,
                               truth=True, max_wall_s=120.0 * flight.scale + 150.0)
            summary = Bridge(cfg).run()
    ulogs = sorted(Path(px4.workdir).glob("log/*/*.ulg"))
    if ulogs:                                    # PX4 has stopped: its log is complete
        shutil.copy(ulogs[-1], out / f"{flight.name}.ulg")
    shutil.rmtree(px4.root_tmp, ignore_errors=True)
    record = _record(flight, summary)
    (out / f"{flight.name}.record.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def _record(flight: Flight, s: dict) -> dict:
    """What results.json keeps of a flight's summary."""
    base = {"name": flight.name, "mission": Path(flight.mission).stem, "scale": flight.scale,
            "seed": flight.seed, "controller": flight.controller, "setup": flight.setup}
    if flight.controller.startswith("px4-"):
        return {**base, "result": "completed", "holds": s["holds"]}
    holds = [{"reference": h["reference"], "estimate": h.get("estimate"),
              "truth": h.get("truth")} for h in s["tracking_error_end_of_each_hold"]]
    env = s["disturbance_outside_d1"]
    return {**base, "result": s["result"], "holds": holds,
            "period_p99_ms": s["period_ms"]["p99"], "fallback_steps": s["fallback_steps"],
            "failsafes": len(s["failsafes"]), "saturated_steps": s["saturated_steps"],
            "max_input_excess": s["max_input_excess"],
            "outside_d1": env["outside"], "steps_checked": env["steps"],
            "estimation_error": s.get("estimation_error")}


def identify(design_file: Path, design: str, out: Path, flights=IDENTIFY,
             coverage: float = 0.999) -> Path:
    """Fly the identification flights and write ``out/<design>.sets.toml``."""
    from firmware_bridge.identify import add_parsers
    for f in flights:
        fly(f, design, out)
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers())
    args = parser.parse_args(["identify", "--sets", *(str(out / f"{f.name}.steps.npz")
                                                      for f in flights),
                              "--design-file", str(design_file), "--coverage", str(coverage),
                              "--out", str(out)])
    args.func(args)
    return out


def coverage_of(steps: Path, design: str, sets_file: Path) -> dict:
    """How many of a flight's steps lie outside the design's D_1 and outside the identified
    part of it alone (the identification's generalisation)."""
    import tomllib

    from apc_codegen.design.artifact import load_artifact
    from firmware_bridge.disturbance_sets import residuals
    art = load_artifact(design)
    res = residuals([steps], art.A, art.B, art.Bd, list(art.signals.states))
    body = tomllib.loads(sets_file.read_text())
    H, b = np.array(body["D1"]["A"]), np.array(body["D1"]["b"])
    outside_total = np.any(res.d @ art.D1.A.T > art.D1.b + 1e-12, axis=1)
    outside_id = np.any(res.d @ H.T > b + 1e-12, axis=1)
    return {"steps": int(len(res.d)), "outside_d1": int(outside_total.sum()),
            "outside_identified": int(outside_id.sum())}


def validate(design: str, sets_file: Path, out: Path, flights=VALIDATE) -> Path:
    """Fly the validation flights and write ``out/results.json``."""
    records = []
    for f in flights:
        r = fly(f, design, out)
        steps = out / f"{f.name}.steps.npz"
        if f.setup == "mocap" and steps.exists():
            r["coverage"] = coverage_of(steps, design, sets_file)
        records.append(r)
    path = out / "results.json"
    path.write_text(json.dumps({
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()}, {_cores()} cores, Python {platform.python_version()}",
        "design": design, "sets": str(sets_file),
        "commands": [f"python -m firmware_bridge.tools.rig validate --out {out}"],
        "flights": records}, indent=1) + "\n")
    return path


def _cores() -> int:
    import os
    return os.cpu_count() or 0


# -- the page -----------------------------------------------------------------------------------

def _cm(v) -> str:
    return "—" if v is None else f"{100 * v:.2f}"


def _fig(h: dict, where: str, key: str) -> float | None:
    f = h.get(where)
    return None if f is None else f[key]


def _flight_rows(flights: list) -> list[str]:
    header = ["flight", "result", "hold: \\|mean of y − r\\| over the last 10 s, truth [cm]",
              "hold: rms over the second half, truth [cm]",
              "the same on the estimate (mean / rms)", "steps outside D_1",
              "outside the identified part", "fallbacks", "failsafes", "saturated",
              "loop p99 [ms]"]
    return markdown_table(header, [_flight_row(r) for r in flights])


def _flight_row(r: dict) -> list[str]:
    holds = r["holds"]
    truth_mean = " / ".join(_cm(_fig(h, "truth", "offset_last_10s_m")) for h in holds)
    truth_rms = " / ".join(_cm(_fig(h, "truth", "rms_second_half_m")) for h in holds)
    est = " / ".join(f"{_cm(_fig(h, 'estimate', 'offset_last_10s_m'))}, "
                     f"{_cm(_fig(h, 'estimate', 'rms_second_half_m'))}" for h in holds)
    cov = r.get("coverage") or {}
    n = cov.get("steps") or r.get("steps_checked")
    outside = (f"{cov['outside_d1']} of {n} ({100 * cov['outside_d1'] / n:.2f} %)"
               if cov else (f"{r['outside_d1']} of {n}" if "outside_d1" in r else "—"))
    ident = (f"{cov['outside_identified']} ({100 * cov['outside_identified'] / n:.2f} %)"
             if cov else "—")
    p99 = r.get("period_p99_ms")
    return [r["name"], r["result"], truth_mean, truth_rms, est, outside, ident,
            r.get("fallback_steps", "—"), r.get("failsafes", "—"), r.get("saturated_steps", "—"),
            "—" if p99 is None else f"{p99:.2f}"]


def _comparison(flights: list) -> list[str]:
    """One row per controller and setup: the mean over the holds of each figure."""
    header = ["setup", "controller", "mean over the holds: \\|mean of y − r\\| (last 10 s), "
              "estimate / truth [cm]", "rms over the second half, estimate / truth [cm]"]
    rows = []
    by_name = {r["name"]: r for r in flights}
    for r in (by_name[n] for n in COMPARISON if n in by_name):
        vals = {}
        for where in ("estimate", "truth"):
            for key in ("offset_last_10s_m", "rms_second_half_m"):
                v = [_fig(h, where, key) for h in r["holds"]]
                v = [x for x in v if x is not None]
                vals[where, key] = float(np.mean(v)) if v else None
        name = {"c": "APC", "zero-estimate": "APC, d̂ ≡ 0 (zero-estimate)",
                "px4-offboard": "PX4 position control, OFFBOARD position setpoints",
                "px4-loiter": "PX4 AUTO.LOITER, moved by DO_REPOSITION"}[r["controller"]]
        setup = "mocap rig" if r["setup"] == "mocap" else "GPS (PX4 SIH's default)"
        rows.append([setup, name, f"{_cm(vals['estimate', 'offset_last_10s_m'])} / "
                     f"{_cm(vals['truth', 'offset_last_10s_m'])}",
                     f"{_cm(vals['estimate', 'rms_second_half_m'])} / "
                     f"{_cm(vals['truth', 'rms_second_half_m'])}"])
    return markdown_table(header, rows)


def render_page(results: dict, sets: dict) -> str:
    """docs/px4-rig.md from results.json and the design's sets file (no figure by hand)."""
    flights = results["flights"]
    ident = sets["identification"]
    lines = [
        "# PX4 SITL in the mocap rig: measured",
        "",
        "Generated by `python -m firmware_bridge.tools.rig page docs/px4-rig.json` from that "
        "JSON and `designs/drone.sets.toml`; do not edit by hand (a test compares this page "
        "with them).",
        "",
        f"Date: {results['date']}. Machine: {results['machine']}. Design: `{results['design']}`.",
        "",
        "Commands:",
        "",
        *[f"    {c}" for c in results["commands"]],
        "",
        "## The identification",
        "",
        f"{ident['steps']} steps of {len(ident['flights'])} flights "
        f"({', '.join(ident['flights'])}); each row of D_1 at its {ident['coverage']} quantile: "
        f"{100 * ident['joint_coverage']:.2f} % of the steps inside every row. Scenario bound "
        f"(Campi & Garatti 2011) on the probability that a new step lies outside the "
        f"identified set, at confidence 1 − {ident['beta']:g}: {ident['violation_bound']:.3g} "
        f"for independent steps, {ident['violation_bound_decorrelated']:.3g} for steps "
        f"{ident['decorrelation_steps']} apart (the decorrelation time).",
        "",
        "## Every flight",
        "",
        "Holds in mission order; the figures are the summary's (`truth`: SIH's ground truth "
        "in the mission's frame, `estimate`: the state the controller saw, or PX4's EKF2 "
        "estimate for PX4's own controller). *Outside D_1*: steps whose one-step residual "
        "left the design's D_1 (the certificate's premise); *outside the identified part*: "
        "left the identified offsets alone, without the declared external disturbances.",
        "",
        *_flight_rows(flights),
        "",
        "## APC beside PX4's own controller (the wind test, the same harness)",
        "",
        *_comparison(flights),
        "",
    ]
    return "\n".join(lines)


README_BEGIN, README_END = "<!-- px4-rig:begin -->", "<!-- px4-rig:end -->"


def readme_block(results: dict) -> str:
    """README's table of the rig (between its markers): the side-by-side comparison."""
    return "\n".join([README_BEGIN, "", f"Measured {results['date']} ({results['machine']}; "
                      "[docs/px4-rig.md](docs/px4-rig.md) has every flight):", "",
                      *_comparison(results["flights"]), "", README_END])


def replace_block(text: str, block: str) -> str:
    """``text`` with its README block (markers included) replaced by ``block``."""
    i, j = text.find(README_BEGIN), text.find(README_END)
    if i < 0 or j < i:
        raise ValueError(f"README.md has no {README_BEGIN} ... {README_END} block")
    return text[:i] + block + text[j + len(README_END):]


def write_page(results_path: Path, sets_path: Path, out: Path,
               readme: Path | None = ROOT / "README.md") -> Path:
    """The page (and README's block) from the results' JSON and the sets file."""
    import tomllib
    results = json.loads(Path(results_path).read_text())
    sets = tomllib.loads(Path(sets_path).read_text())
    out.write_text(render_page(results, sets))
    if readme is not None and readme.exists():
        readme.write_text(replace_block(readme.read_text(), readme_block(results)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m firmware_bridge.tools.rig",
                                description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("identify", "identify-gps", "validate"):
        q = sub.add_parser(name)
        q.add_argument("--out", default="build/rig")
        add_controller_folder(q)
        q.add_argument("--design-file", default="designs/drone.toml")
        q.add_argument("--sets", default="designs/drone.sets.toml")
        q.add_argument("--only", nargs="*", help="fly only these flights (by name)")
    q = sub.add_parser("page")
    q.add_argument("results")
    q.add_argument("--sets", default="designs/drone.sets.toml")
    q.add_argument("--out", default="docs/px4-rig.md")
    a = p.parse_args(argv)
    if a.cmd == "page":
        print(write_page(Path(a.results), Path(a.sets), Path(a.out)))
        return 0
    chosen = {"identify": IDENTIFY, "identify-gps": IDENTIFY_GPS, "validate": VALIDATE}[a.cmd]
    if a.only:
        chosen = tuple(f for f in chosen if f.name in a.only)
    if a.cmd.startswith("identify"):
        identify(Path(a.design_file), a.controller_folder, Path(a.out), chosen)
    else:
        print(validate(a.controller_folder, Path(a.sets), Path(a.out), chosen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
