"""The ``apc`` command line: one subcommand per pipeline stage.

Every :class:`~apc_codegen.errors.ApcError` becomes one line on stderr,
``apc COMMAND: error: where: what (got X, want Y)``, and its exit code (README, "Exit codes":
2 bad input, 3 the design does not certify, 4 a numerical failure or an internal error). A
user mistake never shows a traceback; an internal error (a bug) says so, exits 4 and shows
its traceback only under ``apc -v``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import traceback
import warnings
from pathlib import Path

from apc_codegen.design.build import Design
from apc_codegen.design.config import load_design_file
from apc_codegen.errors import EXIT_CODES, ApcError, CertificationError, UsageError, describe
from apc_codegen.pipeline import artifact_of, certify
from apc_codegen.validate import OneLineArgumentParser, check_flags, check_out_dir

__all__ = ["main", "console_main", "ApcArgumentParser", "EXIT_CODES"]

ApcArgumentParser = OneLineArgumentParser


def _fmt_status(ok: bool | None) -> str:
    return {True: "ok", False: "FAIL", None: "derived"}[ok]


def print_design_table(d: Design, out=sys.stdout) -> None:
    """The human summary of ``apc design``."""
    w = out.write
    if not d.complete:
        w(f"apc design {d.spec.name}  stopped after {d.seconds.get('total', 0):.1f} s\n\n")
        for c in d.checks:
            w(f"  [FAIL] {c.set}  (margin {c.margin:.3g})\n")
        w("\n  verified: NO\n")
        return
    g, a7 = d.gains, d.assumption7
    w(f"apc design {d.spec.name}  hash {d.hash[:12]}  {d.seconds.get('total', 0):.1f} s\n\n")
    rho = "  ".join(f"ρ({k})={v:.4f}" for k, v in g.rho.items())
    w(f"  {'gains':<14}{rho}  [ok]\n")
    w(f"  {'inequality 23':<14}largest eigenvalue {g.riccati_residual:.2e}  "
      f"[{_fmt_status(d.riccati_ok)}]\n")
    r, c = g.steady_size
    w(f"  {'Assumption 17':<14}rank {g.steady_rank} of {r}x{c}  "
      f"[{_fmt_status(g.assumption17)}]\n")
    w(f"  {'Assumption 7':<14}-B_d D_s covered up to scale {a7.scale:.4f} "
      f"(margin {100 * a7.margin:+.1f} %, {a7.vertices_checked} vertices)  "
      f"[{_fmt_status(a7.holds)}]\n")
    for m in d.hold_loop:
        late = f"{m.late_peak_sensitivity:.2f}" if m.late_stable else "unstable"
        w(f"  {'hold loop':<14}{m.input}: phase margin {m.phase_margin_deg:.1f}°, M_s "
          f"{m.peak_sensitivity:.2f} ({late} with the state one step late)  [info]\n")
    w(f"\n  {'set':<11}{'dim':>4}{'facets':>8}  check\n")
    status = d.set_status()
    for name, st in status.items():
        w(f"  {name:<11}{st['dim']:>4}{st['facets']:>8}  {_fmt_status(st['verified'])}\n")
    w("\n")
    for c in d.checks:
        w(f"  [{_fmt_status(c.passed):>4}] {c.set:<6} {c.property}  (margin {c.margin:.2e})\n")
    w(f"\n  verified: {'yes' if d.verified else 'NO'}\n")


def cmd_design(args) -> int:
    if args.out:
        check_out_dir(args.out)
    design = certify(load_design_file(args.design_file))
    if args.out and design.complete:
        out = Path(args.out)
        design.save(out)
        from apc_codegen.plots.report import write_report
        write_report(design, out)
    if args.json:
        print(json.dumps(design.summary(), indent=1))
    else:
        print_design_table(design)
        if args.out and design.complete:
            print(f"\n  wrote {Path(args.out) / 'design.json'} and {Path(args.out) / 'report.md'}")
    if not design.verified:
        raise CertificationError("the design does not certify: " + "; ".join(design.failures))
    return 0


def cmd_sim(args) -> int:
    from apc_codegen.sim.closed_loop import simulate
    from apc_codegen.sim.scenarios import check_scenario, scenario
    if args.out:
        check_out_dir(args.out)
    art = artifact_of(args.design, before_build=lambda spec: check_scenario(args.scenario,
                                                                                spec))
    if not art.verified:
        if not args.force:
            raise CertificationError(f"design {art.name!r} does not certify; run `apc design` "
                                     "for the failing condition, or pass --force")
        print(f"apc sim: warning: simulating the UNCERTIFIED design {art.name!r} (--force)",
              file=sys.stderr)
    sc = scenario(args.scenario, art)
    result = simulate(art, sc, args.controller)
    summary = result.to_json(art)
    if args.out:
        from apc_codegen.plots.sim import write_sim_plots
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sim.json").write_text(json.dumps(summary) + "\n")
        plots = write_sim_plots(art, result, out)
    if args.json:
        print(json.dumps(summary))
    else:
        for key in ("scenario", "controller", "certified", "steps", "infeasible_steps",
                    "fallback_steps", "max_constraint_violation", "tracking_error_final",
                    "distance_to_rf0_final"):
            print(f"  {key:<26}{summary[key]}")
        if args.out:
            print(f"  wrote {out / 'sim.json'} and " + ", ".join(str(p) for p in plots))
    return 0


def cmd_codegen(args) -> int:
    from apc_codegen.emit import generate
    from apc_codegen.emit.binding import build

    def out_of(name: str) -> Path:
        return Path(args.out) if args.out else Path("generated") / name

    art = artifact_of(args.design, before_build=lambda spec: check_out_dir(
        out_of(spec.name), "--out" if args.out else "the default --out generated/<name>"))
    if not art.verified and not args.force:
        raise CertificationError(f"design {art.name!r} does not certify; no code is generated "
                                 "for it (run `apc design` for the failing condition)")
    out = out_of(art.name)
    files = generate(art, out, target=args.target, float_type="float" if args.float else None,
                     backend=args.backend)
    print(f"apc codegen {art.name}: {len(files)} files in {out} (hash {art.hash[:12]})")
    if args.target != "host":
        if not args.no_build:
            from apc_codegen.emit.targets import build_target
            print(f"  built {build_target(out)} and {out / 'minimal.elf'} for {args.target}")
        return 0
    if not args.no_build:
        lib = build(out)
        print(f"  built {lib}, {out / 'libapc.a'} and {out / 'bench'}")
    return 0


def cmd_bench(args) -> int:
    from apc_codegen.bench.host import bench
    if args.out:
        check_out_dir(args.out)
    from apc_codegen.emit.targets import is_target_folder
    if is_target_folder(args.generated):
        if args.against:
            raise UsageError(describe("--against", "times host folders only",
                                      args.generated, "a folder of apc codegen --target host"))
        return _bench_target(args)
    steps = 10000 if args.steps is None else args.steps
    result = bench(args.generated, steps=steps, with_peers=args.peers, out_dir=args.out,
                   repeats=args.repeats, against=args.against)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"apc bench {result['design']} ({result['backend']}), {result['steps']} steps")
        for module, st in result["modules"].items():
            print(f"  {module:<11} p50 {st['p50_us']:8.2f} µs  p99 {st['p99_us']:8.2f} µs  "
                  f"max {st['max_us']:9.2f} µs  unsolved {st['unsolved']}")
        if result["backend"] == "osqp":
            print(f"  P_N polished on {result['modules']['controller']['polished']} of "
                  f"{result['steps']} steps")
        for row in result.get("c_peers", []):
            print(f"  {row['solver']:<12} in C ({row['qps']}): " + (
                f"skipped: {row['skipped']}" if "skipped" in row else
                f"p50 {row['p50_us']:9.2f} µs  p99 {row['p99_us']:9.2f} µs  "
                f"failures {row['failures']}"))
        for row in result["peers"]:
            print(f"  {row['solver']:<12} from Python: wall p50 {row['wall_p50_us']:9.2f} µs  "
                  f"failures {row['failures']}")
        if "step_over_limit" in result:
            ratio = result["step_over_limit"]
            print(f"  step / a loop of its {ratio['multiply_adds']:,} multiply-adds: "
                  f"{ratio['median']:.2f}x (median of "
                  + ", ".join(f"{r:.2f}" for r in ratio["rounds"]) + ")")
        if "against" in result:
            other = result["against"]
            print(f"  step beside {other['folder']} (alternating, same trajectory): p50 "
                  f"{other['p50_ratio']:.2f}x, p99 {other['p99_ratio']:.2f}x of its "
                  f"{other['p50_us']:.2f} / {other['p99_us']:.2f} µs")
        print(f"  figures: {', '.join(result['figures'])}")
    return 0


def _bench_target(args) -> int:
    from apc_codegen.bench.target import bench_target
    steps = 2000 if args.steps is None else args.steps
    result = bench_target(args.generated, steps=steps, out_dir=args.out)
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print(f"apc bench {result['design']} on {result['target']} ({result['float_type']}, QEMU "
          f"{result['qemu']['machine']}), {result['steps']} steps")
    for module, st in result["modules"].items():
        print(f"  {module:<11} instructions p50 {st['instructions_p50']:>9,}  p99 "
              f"{st['instructions_p99']:>9,}  max {st['instructions_max']:>10,}")
    print(f"  flash {result['flash_bytes']:,} B, RAM {result['ram_bytes']:,} B (data + bss + "
          f"peak stack), heap {result['heap_bytes']} B")
    print(f"  capped steps {result['capped_steps']} (caps {result['iteration_caps']}); worst step "
          f"{result['worst_step_instructions']['with_cap']:,} instructions with the caps, "
          f"{result['worst_step_instructions']['without_cap']:,} without")
    print(f"  host_identical {result['host_identical']}, max |du| vs double "
          f"{result['max_abs_du_vs_double']:.3g}, violations {result['violations']}, "
          f"fallbacks {result['fallback_steps']}")
    if result["double_same_caps_fallback_steps"] is not None:
        print(f"  fallbacks of the same build in double (same blocks and caps) "
              f"{result['double_same_caps_fallback_steps']}")
    print(f"  figures: {', '.join(result['figures'])}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = ApcArgumentParser(prog="apc", description="apc: certified augmented predictive "
                          "control, from a design file to embedded C and a MAVLink bridge",
                          epilog="exit codes: " + "; ".join(f"{k} {v}"
                                                            for k, v in EXIT_CODES.items()))
    p.add_argument("-v", "--verbose", dest="apc_verbose", action="store_true",
                   help="tracebacks of internal errors and the details of build failures")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("design", help="compute and verify gains, sets and checks of a design")
    d.add_argument("design_file", help="design file (TOML), e.g. designs/drone.toml")
    d.add_argument("--out", help="folder for design.json, report.md and figures")
    d.add_argument("--json", action="store_true", help="print the machine-readable summary")
    d.set_defaults(func=cmd_design)

    from apc_codegen.qp.controller import CONTROLLERS
    from apc_codegen.sim.scenarios import SCENARIOS
    s = sub.add_parser("sim", help="closed-loop simulation of a scenario on the linear model")
    s.add_argument("design", help="design file (TOML) or design artifact (design.json / folder)")
    s.add_argument("--scenario", required=True, choices=sorted(SCENARIOS))
    s.add_argument("--controller", default="apc", choices=CONTROLLERS)
    s.add_argument("--out", help="folder for sim.json and the figures")
    s.add_argument("--json", action="store_true", help="print the result as JSON")
    s.add_argument("--force", action="store_true", help="simulate an uncertified design")
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser("codegen", help="emit and build the C controller of a design")
    c.add_argument("design", help="design file (TOML) or design artifact (design.json / folder)")
    c.add_argument("--out", help="output folder (default generated/<design>)")
    c.add_argument("--float", action="store_true", help="single precision (default double)")
    c.add_argument("--backend", choices=("osqp", "daqp"), default=None,
                   help="QP solver of the C code (default: the design's [codegen] backend)")
    c.add_argument("--target", choices=("host", "cortex-m4f", "cortex-m7"), default="host",
                   help="where the C runs: this machine (default), or an MCU (freestanding, "
                        "static, float on cortex-m4f, double on cortex-m7; docs/embedded.md)")
    c.add_argument("--no-build", action="store_true", help="emit only, do not run make")
    c.add_argument("--force", action="store_true", help="emit code for an uncertified design")
    c.set_defaults(func=cmd_codegen)

    b = sub.add_parser("bench", help="time each module of the generated C (paper Fig. 15)")
    b.add_argument("generated", help="a generated controller folder, e.g. generated/drone")
    b.add_argument("--steps", type=int, default=None, help="length of the replayed trajectory "
                   "(default 10000; a --target folder: 2000, run under QEMU)")
    b.add_argument("--repeats", type=int, default=3, help="replays (the first one warms up)")
    b.add_argument("--peers", action="store_true", help="also solve the QPs with other solvers")
    b.add_argument("--out", help="folder for bench.json and histogram.png")
    b.add_argument("--against", help="another generated folder of the same design, timed "
                   "alternating with this one on the same trajectory")
    b.add_argument("--json", action="store_true", help="print the result as JSON")
    b.set_defaults(func=cmd_bench)

    from apc_codegen.scale import campaign, sweep
    campaign.add_parsers(sub)
    sweep.add_parsers(sub)
    from firmware_bridge import bridge_cli, identify, replay
    from firmware_bridge.mock import vehicle as mock_vehicle
    bridge_cli.add_parsers(sub)
    replay.add_parsers(sub)
    identify.add_parsers(sub)
    mock_vehicle.add_parsers(sub)
    return p


def _precheck(args) -> None:
    """What the flight commands would find out only after connecting: checked first here."""
    if args.command == "bridge":
        from apc_codegen.design.artifact import load_artifact
        from apc_codegen.validate import check_out_file
        from firmware_bridge.missions import load_mission
        load_artifact(args.controller_folder).require_ts("apc bridge")
        load_mission(args.mission, args.duration_scale)
        if args.log:
            check_out_file(args.log, "--log")
    elif args.command == "identify" and getattr(args, "out", None):
        check_out_dir(args.out)


#: The commands whose work runs in a worker thread (:func:`_interruptible`): the long LPs of
#: a design. The flight commands stay in the main thread, where they set their own signals.
INTERRUPTIBLE = ("design", "sim", "codegen")
#: Longest wait of the main thread for the worker [s]: Ctrl-C is answered within it.
INTERRUPT_POLL_S = 0.1


def _interruptible(fn, *args):
    """``fn(*args)`` in a daemon thread while the main thread waits in slices of
    :data:`INTERRUPT_POLL_S`, so that Ctrl-C (KeyboardInterrupt, which Python raises in the
    main thread only) is answered at once even during one HiGHS LP of a minute: HiGHS releases
    the GIL while it solves, the wait wakes, and the process exits 130 without waiting for the
    LP. What ``fn`` raises is raised here."""
    out: dict = {}

    def work():
        try:
            out["value"] = fn(*args)
        except BaseException as exc:                  # handed to the main thread
            out["error"] = exc
    worker = threading.Thread(target=work, name="apc-work", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(INTERRUPT_POLL_S)
    if "error" in out:
        raise out["error"]
    return out["value"]


def _one_line(text: str) -> str:
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


def main(argv: list[str] | None = None) -> int:
    """Run one ``apc`` command; returns its exit code (README, "Exit codes")."""
    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = bool(args.apc_verbose or getattr(args, "verbose", False))
    name = f"apc {args.command}"
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    with warnings.catch_warnings():
        if not verbose:     # numpy's and scipy's RuntimeWarnings are not for the user
            warnings.simplefilter("ignore")
        try:
            check_flags(args, sub.choices[args.command])
            _precheck(args)
            if args.command in INTERRUPTIBLE:
                return _interruptible(args.func, args)
            return args.func(args)
        except ApcError as exc:
            print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
            if verbose and getattr(exc, "detail", ""):
                print(exc.detail, file=sys.stderr)
            return exc.exit_code
        except KeyboardInterrupt:
            print(f"{name}: interrupted", file=sys.stderr)
            return 130
        except OSError as exc:
            where = exc.filename if exc.filename is not None else "a file"
            print(f"{name}: error: " + describe(str(where), "cannot read or write it",
                                                 exc.strerror or type(exc).__name__,
                                                 "a path apc may use"), file=sys.stderr)
            if verbose:
                traceback.print_exc()
            return 2
        except (Exception, RecursionError, MemoryError) as exc:   # a bug: say so, exit 4
            print(f"{name}: internal error: {type(exc).__name__}: {_one_line(exc)[:300]} "
                  "(not a problem of your input: please report it with the command line and "
                  f"its input files; `apc -v {args.command} ...` shows the traceback)",
                  file=sys.stderr)
            if verbose:
                traceback.print_exc()
            return 4


def console_main() -> None:
    """Entry point of the ``apc`` console script. Interrupted (130), it ends the process at
    once: a worker thread may still be inside an LP, and nothing of it is kept.

    Ctrl-C is answered whatever the process inherited: a shell starts a background job with
    SIGINT ignored (and Python keeps an ignored SIGINT), and a parent may hand it on blocked;
    ``kill -INT`` then did nothing. The flight commands set their own handlers on top."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
