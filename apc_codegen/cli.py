"""The ``apc`` command line: one subcommand per pipeline stage.

Every :class:`~apc_codegen.errors.ApcError` becomes one line on stderr and its exit code
(2: malformed input, 3: the design does not certify, 4: a numerical failure); a user mistake
never shows a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .config import load_design_file
from .design import Design, build_design
from .errors import ApcError, CertificationError

__all__ = ["main", "console_main"]


def _fmt_status(ok: bool | None) -> str:
    return {True: "ok", False: "FAIL", None: "derived"}[ok]


def print_design_table(d: Design, out=sys.stdout) -> None:
    """The human summary of ``apc design``."""
    g, a7 = d.gains, d.assumption7
    w = out.write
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
      f"[{_fmt_status(a7.holds)}]\n\n")
    w(f"  {'set':<11}{'dim':>4}{'facets':>8}  check\n")
    status = d.set_status()
    for name, st in status.items():
        w(f"  {name:<11}{st['dim']:>4}{st['facets']:>8}  {_fmt_status(st['verified'])}\n")
    w("\n")
    for c in d.checks:
        w(f"  [{_fmt_status(c.passed):>4}] {c.set:<6} {c.property}  (margin {c.margin:.2e})\n")
    w(f"\n  verified: {'yes' if d.verified else 'NO'}\n")


def cmd_design(args) -> int:
    design = build_design(load_design_file(args.design_file))
    if args.out:
        out = Path(args.out)
        design.save(out)
        from .report import write_report
        write_report(design, out)
    if args.json:
        print(json.dumps(design.summary(), indent=1))
    else:
        print_design_table(design)
        if args.out:
            print(f"\n  wrote {Path(args.out) / 'design.json'} and {Path(args.out) / 'report.md'}")
    if not design.verified:
        raise CertificationError("the design does not certify: " + "; ".join(design.failures))
    return 0


def load_any_design(path: str):
    """A design file (TOML, computed now) or a design artifact (design.json or its folder)."""
    from .design import load_artifact
    p = Path(path)
    if p.is_dir() or p.suffix == ".json":
        return load_artifact(p)
    return build_design(load_design_file(p)).artifact()


def cmd_sim(args) -> int:
    from .sim import scenario, simulate
    art = load_any_design(args.design)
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
        from .sim_plots import write_sim_plots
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
    from .binding import build
    from .codegen import generate
    art = load_any_design(args.design)
    if not art.verified and not args.force:
        raise CertificationError(f"design {art.name!r} does not certify; no code is generated "
                                 "for it (run `apc design` for the failing condition)")
    out = Path(args.out or Path("generated") / art.name)
    files = generate(art, out, float_type="float" if args.float else None, backend=args.backend)
    print(f"apc codegen {art.name}: {len(files)} files in {out} (hash {art.hash[:12]})")
    if not args.no_build:
        lib = build(out)
        print(f"  built {lib}, {out / 'libapc.a'} and {out / 'bench'}")
    return 0


def cmd_bench(args) -> int:
    from .bench import bench
    result = bench(args.generated, steps=args.steps, with_peers=args.peers, out_dir=args.out,
                   repeats=args.repeats)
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
        for row in result["peers"]:
            t = row["internal_p50_us"]
            print(f"  {row['solver']:<12} internal p50 {'—' if t is None else f'{t:9.2f} µs'}"
                  f"  wall p50 {row['wall_p50_us']:9.2f} µs  failures {row['failures']}")
        if "step_over_daqp" in result:
            ratio = result["step_over_daqp"]
            print(f"  step / DAQP's own solve time: {ratio['median']:.2f}x (median of "
                  + ", ".join(f"{r:.2f}" for r in ratio["rounds"]) + ")")
        print(f"  figures: {', '.join(result['figures'])}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="apc", description="apc: certified augmented predictive "
                                "control, from a design file to embedded C and a MAVLink bridge")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("design", help="compute and verify gains, sets and checks of a design")
    d.add_argument("design_file", help="design file (TOML), e.g. designs/drone.toml")
    d.add_argument("--out", help="folder for design.json, report.md and figures")
    d.add_argument("--json", action="store_true", help="print the machine-readable summary")
    d.set_defaults(func=cmd_design)

    from .controller import CONTROLLERS
    from .sim import SCENARIOS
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
    c.add_argument("--no-build", action="store_true", help="emit only, do not run make")
    c.add_argument("--force", action="store_true", help="emit code for an uncertified design")
    c.set_defaults(func=cmd_codegen)

    b = sub.add_parser("bench", help="time each module of the generated C (paper Fig. 15)")
    b.add_argument("generated", help="a generated controller folder, e.g. generated/drone")
    b.add_argument("--steps", type=int, default=10000, help="length of the replayed trajectory")
    b.add_argument("--repeats", type=int, default=3, help="replays (the first one warms up)")
    b.add_argument("--peers", action="store_true", help="also solve the QPs with other solvers")
    b.add_argument("--out", help="folder for bench.json and histogram.png")
    b.add_argument("--json", action="store_true", help="print the result as JSON")
    b.set_defaults(func=cmd_bench)

    from . import campaign, sweep
    campaign.add_parsers(sub)
    sweep.add_parsers(sub)
    from firmware_bridge import bridge, identify, mock_vehicle, replay
    bridge.add_parsers(sub)
    replay.add_parsers(sub)
    identify.add_parsers(sub)
    mock_vehicle.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ApcError as exc:
        print(f"apc {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130


def console_main() -> None:
    """Entry point of the ``apc`` console script."""
    sys.exit(main())


if __name__ == "__main__":
    console_main()
