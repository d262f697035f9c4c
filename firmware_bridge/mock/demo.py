"""``python -m firmware_bridge.mock.demo``: the mocked vehicle, the bridge, a shortened wind test.

Needs a generated controller (``make codegen`` writes ``generated/drone``). Starts the mocked
vehicle as a subprocess (middle wind, real time, on loopback ports chosen free), flies the wind
test at half its durations through the bridge over UDP (about 80 s), stops the mock, and writes
into ``build/demo/``: ``flight.tlog``, ``flight.steps.npz``, ``flight.summary.json``,
``flight_phase.png`` (Fig. 10 style), ``flight_signals.png`` (Fig. 11 style, with the true
disturbance of the mock) and ``flight_timing.png`` (Fig. 15 style: the generated C's module
times on every step of the flight), ``truth.npz`` (the mock's ground truth) and ``mock.log``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from apc_codegen.errors import result_exit_code
from firmware_bridge.bridge import Bridge, BridgeConfig
from firmware_bridge.bridge_config import add_controller_folder
from firmware_bridge.mock.physics import WIND_LEVELS
from firmware_bridge.plots import write_flight_plots

__all__ = ["run_demo", "main"]


def _start_mock(port: int, wind: str, lockstep: bool, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "firmware_bridge.mock.vehicle", "--wind", wind,
           "--listen", "127.0.0.1:0", "--target", f"127.0.0.1:{port}",
           "--record", str(out / "truth.npz")] + (["--lockstep"] if lockstep else [])
    log = open(out / "mock.log", "w")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def _stop_mock(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def run_demo(design: str = "generated/drone", out: str = "build/demo", wind: str = "middle",
             duration_scale: float = 0.5, lockstep: bool = False) -> tuple[dict, list[Path]]:
    """Fly the shortened wind test against the mock; returns (summary, figure paths)."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    config = BridgeConfig(connect="udpin:127.0.0.1:0", controller_folder=design,
                          mission="wind-test",
                          duration_scale=duration_scale, lockstep=lockstep,
                          log=str(out_dir / "flight.tlog"), max_wall_s=600.0)
    bridge = Bridge(config)
    mock = _start_mock(bridge.address[1], wind, lockstep, out_dir)
    previous = signal.signal(signal.SIGINT, lambda *_: bridge.request_stop())
    try:
        summary = bridge.run()
    finally:
        signal.signal(signal.SIGINT, previous)
        _stop_mock(mock)
    truth_path = out_dir / "truth.npz"
    truth = None
    if truth_path.exists():
        with np.load(truth_path) as f:
            truth = {"t": f["t"], "a_dist": f["a_dist"]}
    return summary, write_flight_plots(config.log, truth=truth)


def _print(summary: dict, figures: list[Path], out: Path) -> None:
    p = summary["period_ms"]
    print(f"demo: {summary['mission']} ({summary['result']}), {summary['steps']} steps, "
          f"loop period p50 {p['p50']:.2f} ms / p99 {p['p99']:.2f} ms / max {p['max']:.2f} ms, "
          f"{summary['overruns']} overruns, {summary['fallback_steps']} fallback steps")
    for h in summary["tracking_error_end_of_each_hold"]:
        if h.get("reached"):
            print(f"  end of hold at {h['reference']}: |y - r| = {100 * h['error_m']:.2f} cm")
    step = summary["modules_us"]["step"]
    if step["p50"] is not None:
        print(f"  controller step p50 {step['p50']:.1f} µs, max {step['max']:.1f} µs")
    print(f"  summary: {out / 'flight.summary.json'}")
    print(f"  log:     {out / 'flight.tlog'} (replay: apc replay {out / 'flight.tlog'} --json)")
    for path in figures:
        print(f"  figure:  {path}")


def main(argv=None) -> int:
    """Command line of the demo; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m firmware_bridge.mock.demo",
                                description=__doc__.splitlines()[0])
    add_controller_folder(p)
    p.add_argument("--out", default="build/demo", help="output folder")
    p.add_argument("--wind", choices=sorted(WIND_LEVELS, key=WIND_LEVELS.get), default="middle")
    p.add_argument("--duration-scale", type=float, default=0.5, help="factor on hold durations")
    p.add_argument("--lockstep", action="store_true", help="faster than real time")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s")
    if not (Path(args.controller_folder) / "libapc.so").exists():
        print(f"demo: {args.controller_folder}/libapc.so not found: run `make codegen` first",
              file=sys.stderr)
        return 2
    mode = "lockstep" if args.lockstep else "real time"
    print(f"demo: mocked vehicle ({args.wind} wind, {mode}) + bridge, wind test at "
          f"{args.duration_scale:g} x the paper's durations ...", flush=True)
    summary, figures = run_demo(args.controller_folder, args.out, args.wind, args.duration_scale,
                                args.lockstep)
    _print(summary, figures, Path(args.out))
    return result_exit_code(summary["result"])


if __name__ == "__main__":
    sys.exit(main())
