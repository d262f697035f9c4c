"""``apc bridge``: the command line of the bridge (arguments, the summary it prints, the exit
code of the flight's result)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

from apc_codegen.errors import ApcError, result_exit_code
from firmware_bridge import bridge as flight
from firmware_bridge.bridge import Bridge
from firmware_bridge.bridge_config import STATE_SOURCES, BridgeConfig, add_controller_folder
from firmware_bridge.controllers import CONTROLLER_KINDS

__all__ = ["add_parsers", "cmd_bridge"]


def _add_arguments(p: argparse.ArgumentParser) -> None:
    d = BridgeConfig
    p.add_argument("--connect", default=d.connect,
                   help="udpin:HOST:PORT (PX4 SITL's offboard port) or udpout:HOST:PORT, "
                        "loopback only unless --allow-remote (default %(default)s); or a "
                        "serial line: serial:///dev/ttyACM0:921600, or /dev/ttyUSB0 with --baud")
    p.add_argument("--baud", type=int, default=None,
                   help="baud rate of a serial --connect given as a device path")
    p.add_argument("--gcs", default=None, metavar="ENDPOINT",
                   help="a ground station beside the bridge (udpout:127.0.0.1:14550): the "
                        "vehicle's traffic forwarded to it, its traffic to the vehicle, APC's "
                        "values (NAMED_VALUE_FLOAT, DEBUG_FLOAT_ARRAY) to it")
    p.add_argument("--allow-remote", action="store_true",
                   help="accept a --connect host that is not loopback (a real vehicle)")
    add_controller_folder(p, d.controller_folder)
    p.add_argument("--mission", default=d.mission,
                   help="hover, wind-test, bungee-test or a mission file (TOML/JSON)")
    p.add_argument("--duration-scale", type=float, default=d.duration_scale,
                   help="factor on every hold duration")
    p.add_argument("--controller", choices=CONTROLLER_KINDS, default=d.controller)
    p.add_argument("--log", default=None, help="tlog path; steps, summary, figures beside it")
    p.add_argument("--hover-thrust", type=float, default=d.hover_thrust,
                   help="throttle that holds the vehicle (thrust curve)")
    p.add_argument("--thrust-model-factor", type=float, default=d.thrust_model_factor,
                   help="PX4 THR_MDL_FAC of the thrust curve (0 = linear)")
    p.add_argument("--lockstep", action="store_true",
                   help="follow the vehicle's simulated time (the mock's --lockstep)")
    p.add_argument("--target-system", type=int, default=1, help="autopilot system id")
    p.add_argument("--target-component", type=int, default=1, help="autopilot component id")
    p.add_argument("--signing-key", default=None,
                   help="MAVLink 2 signing key: 64 hex digits or a passphrase (sha256)")
    p.add_argument("--max-fallback-steps", type=int, default=d.max_fallback_steps,
                   help="consecutive controller fallbacks that start a landing")
    p.add_argument("--mocap", default=None, metavar="SOURCE",
                   help="motion capture forwarded to the autopilot as ODOMETRY: sih (PX4 SIH's "
                        "ground truth, e.g. sih:noise=0.0005,latency=0.005,rate=100,seed=1) or "
                        "vicon|optitrack|qualisys|vrpn|nokov|fzmotion:host=H,body=NAME"
                        "[,frame=nwu|enu|ned][,origin=LAT/LON/ALT] (docs/sitl.md)")
    p.add_argument("--state", dest="state_source", choices=STATE_SOURCES, default="auto",
                   help="position/velocity from the mocap or the autopilot's estimate "
                        "(default: the mocap when there is one)")
    p.add_argument("--truth", action="store_true",
                   help="also ask PX4 SITL for SIH's ground truth and report the flight on it "
                        "(implied by --mocap sih)")
    p.add_argument("--no-plots", action="store_true", help="do not draw the figures")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log phase changes")


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``bridge`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("bridge", help="fly a mission over MAVLink (PX4 SITL or the mock)",
                              description=flight.__doc__.splitlines()[0])
    _add_arguments(p)
    p.set_defaults(func=cmd_bridge)
    return p


def _config(args) -> BridgeConfig:
    return BridgeConfig(connect=args.connect, allow_remote=args.allow_remote,
                        controller_folder=args.controller_folder, mission=args.mission,
                        duration_scale=args.duration_scale, controller=args.controller,
                        log=args.log, hover_thrust=args.hover_thrust,
                        thrust_model_factor=args.thrust_model_factor,
                        lockstep=args.lockstep,
                        autopilot=(args.target_system, args.target_component),
                        signing_key=args.signing_key,
                        max_fallback_steps=args.max_fallback_steps, mocap=args.mocap,
                        baud=args.baud, gcs=args.gcs,
                        state_source=args.state_source, truth=args.truth)


def _print_summary(s: dict, out=None) -> None:
    out = out or sys.stdout            # (looked up now: a default would keep the import's)
    p = s["period_ms"]
    out.write(f"apc bridge {s['mission']}: {s['result']}, {s['steps']} steps "
              f"({s['controller_steps']} APC), period p50 {p['p50']:.2f} / p99 {p['p99']:.2f} / "
              f"max {p['max']:.2f} ms, {s['overruns']} overruns, "
              f"{s['fallback_steps']} fallback steps, {s['saturated_steps']} saturated "
              f"(max excess {s['max_input_excess']:.3g})\n" if p["p50"] is not None else
              f"apc bridge {s['mission']}: {s['result']}\n")
    for h in s["tracking_error_end_of_each_hold"]:
        if h.get("reached"):
            last = (f" (last second: offset {100 * h['offset_m']:.1f} cm, rms "
                    f"{100 * h['rms_m']:.1f} cm)" if h["offset_m"] is not None else "")
            out.write(f"  hold {h['reference']}: |y - r| = {100 * h['error_m']:.1f} cm{last}, "
                      f"throttle {h['throttle']:.3f}\n")
    env = s.get("disturbance_outside_d1", {})
    if env.get("outside"):
        out.write(f"  disturbance outside D_1 (the certificate's premise) on {env['outside']} of "
                  f"{env['steps']} steps, up to {env['scale']['max']:.3g} times its bound; "
                  f"most often {env['rows'][0]['row']}\n")
    for f in s["failsafes"]:
        out.write(f"  failsafe t={f['t']:.2f} {f['kind']}: {f['action']}\n")


def cmd_bridge(args) -> int:
    """``apc bridge``: fly, write the records, print the summary; returns the exit status."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s bridge %(message)s")
    try:
        bridge = Bridge(_config(args))
    except ApcError as exc:                 # before ValueError/OSError: some subclass them
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (ValueError, OSError) as exc:
        print(f"apc bridge: error: {exc}", file=sys.stderr)
        return 2
    handlers = {sig: signal.signal(sig, lambda *_: bridge.request_stop())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = bridge.run()
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
    if args.log and not args.no_plots:
        from firmware_bridge.plots import write_flight_plots
        summary["figures"] = [str(p) for p in write_flight_plots(args.log)]
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print_summary(summary)
    code = result_exit_code(summary["result"])
    if code:
        print(f"apc bridge: {_why(summary)} (exit {code})", file=sys.stderr)
    return code


def _why(summary: dict) -> str:
    """One line: the result and the failsafe that decided it."""
    result, fs = summary["result"], summary["failsafes"]
    if not fs:
        return result
    last = fs[-1]
    detail = f" ({last['detail']})" if last.get("detail") else ""
    return f"{result}: {last['kind']} in {last['phase']}{detail}, {last['action']}"
