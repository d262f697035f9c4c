"""``apc identify``: the vehicle's attitude loop and hover throttle, identified from a flight.

The design's prediction model needs the dynamics from the roll *command* φ_c that the bridge
sends to the roll φ that the vehicle flies (PX4's attitude and rate loops, its mixer and the
motors). They are measured, not assumed:

1. **Flight** (``--connect``): the bridge takes off as usual and then flies an
   :class:`ExcitationController` instead of APC: a gentle PD position hold with roll doublets
   and thrust steps added to it. Everything is recorded in the bridge's tlog (every setpoint
   sent and every ATTITUDE received, with their wall-clock times).
2. **Fit** (``--tlog``, or right after the flight): :func:`fit_attitude` fits a second-order
   loop with a dead time, ``φ'' = ω_n² (k φ_c(t - τ) - φ) - 2 ζ ω_n φ'``, to the measured roll and
   roll rate by simulation error (the whole record, driven by the commands as sent), and
   :func:`fit_hover_throttle` the throttle at which the climb rate does not change.
3. **Result**: ``identified.toml`` (the parameters, read by :func:`load_identified`),
   ``identify.json`` (fit quality) and ``identify.png`` (the fit against the data).
   :func:`attitude_model` turns the parameters into the exact zero-order-hold model of the
   design's sampling period, which ``designs/drone.toml`` embeds (a test keeps them equal).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from apc_codegen.errors import ApcError, UsageError
from firmware_bridge.attitude_model import (
    DRONE_STATES,
    AttitudeLoop,
    IdentifyError,
    attitude_model,
    drone_model,
    lateral_model,
    response,
    vertical_model,
)
from firmware_bridge.bridge_config import add_controller_folder
from firmware_bridge.state import StateConfig

__all__ = ["AttitudeLoop", "Excitation", "ExcitationController", "read_flight", "fit_attitude",
           "fit_hover_throttle", "attitude_model", "lateral_model", "vertical_model",
           "drone_model", "DRONE_STATES", "load_identified", "load_drag", "add_parsers"]


# -- the excitation flight ----------------------------------------------------------------------

@dataclass(frozen=True)
class Excitation:
    """Doublets on roll and steps on thrust, each followed by a settling gap.

    Attributes
    ----------
    roll : float
        Doublet amplitude [rad] (+roll, then -roll, each ``pulse`` long).
    thrust : float
        Amplitude of the thrust doublets in T/(m g).
    pulse, gap : float
        Length [s] of one half of a doublet and of the settling time after it.
    roll_doublets, thrust_doublets : int
        How many of each, roll first.
    lead : float
        Settling time [s] before the first doublet.
    """

    roll: float = 0.12
    thrust: float = 0.08
    pulse: float = 0.5
    gap: float = 3.0
    roll_doublets: int = 6
    thrust_doublets: int = 4
    lead: float = 4.0

    @property
    def duration(self) -> float:
        """Length [s] of the whole schedule."""
        return self.lead + (self.roll_doublets + self.thrust_doublets) * (2 * self.pulse + self.gap)

    def at(self, t: float) -> tuple[float, float]:
        """(roll offset [rad], thrust offset in T/(m g)) at schedule time ``t``."""
        if t < self.lead:
            return 0.0, 0.0
        period = 2 * self.pulse + self.gap
        i, tau = divmod(t - self.lead, period)
        sign = 1.0 if tau < self.pulse else -1.0 if tau < 2 * self.pulse else 0.0
        if i < self.roll_doublets:
            return sign * self.roll, 0.0
        if i < self.roll_doublets + self.thrust_doublets:
            return 0.0, sign * self.thrust
        return 0.0, 0.0


class ExcitationController:
    """A controller the bridge can fly in place of APC: PD hold plus :class:`Excitation`.

    It is a :class:`firmware_bridge.controllers.Controller` (``reset``, ``step``, ``close``)
    and uses only the position and velocity states of the design (``p_y, p_z, v_y, v_z``).

    Parameters
    ----------
    art : Artifact
        The design (its period, input bounds and state names).
    excitation : Excitation
        The schedule, started at the first step.
    """

    kind = "excitation"

    def __init__(self, art, excitation: Excitation, g: float = 9.8):
        self.art, self.excitation, self.g = art, excitation, g
        names = list(StateConfig.from_artifact(art, filter=None).names)
        self._idx = [names.index(s) for s in ("p_y", "p_z", "v_y", "v_z")]
        self._k = 0

    def reset(self, x, d_hat0=None) -> None:
        """Start the schedule again."""
        self._k = 0

    def step(self, x, r):
        """(φ_c, 1 - T/(m g)): PD towards ``r`` plus the schedule's offsets."""
        from firmware_bridge.controllers import StepResult
        p_y, p_z, v_y, v_z = (float(x[i]) for i in self._idx)
        t = self._k * float(self.art.ts)
        self._k += 1
        d_roll, d_thrust = self.excitation.at(t)
        roll = np.clip((1.0 * (r[0] - p_y) - 1.6 * v_y) / self.g, -0.15, 0.15) + d_roll
        down = np.clip((2.0 * (r[1] - p_z) - 2.4 * v_z) / self.g, -0.2, 0.2)
        u = np.array([roll, down - d_thrust])
        zeros = np.zeros(self.art.nd)
        return StepResult(u=u, d_hat=zeros, d_f=zeros, r_f=np.asarray(r, float),
                          x_s=np.zeros(self.art.n), u_s=np.zeros(self.art.m))

    def close(self) -> None:
        """Nothing to release."""


def fly_excitation(connect: str, design: str, log: str, excitation: Excitation,
                   hover_thrust: float = 0.49, lockstep: bool = False, on_bridge=None) -> dict:
    """Take off, fly the excitation at the design's hover point, land; returns the summary.

    ``on_bridge(bridge)`` is called once the bridge is bound (to start a mock at its port)."""
    from apc_codegen.design.artifact import load_artifact
    from firmware_bridge.bridge import Bridge, BridgeConfig
    from firmware_bridge.missions import Hold, Mission
    config = BridgeConfig(connect=connect, controller_folder=design, controller="python", log=log,
                          hover_thrust=hover_thrust, lockstep=lockstep,
                          max_wall_s=excitation.duration + 120.0)
    art = load_artifact(design)
    vehicle = art.extra.get("vehicle", {})
    controller = ExcitationController(art, excitation, float(vehicle.get("g", 9.8)))
    hold = Hold(0.0, float(vehicle.get("hover_altitude", 0.0)), excitation.duration)
    bridge = Bridge(config, mission=Mission("identify", (hold,)), controller=controller)
    if on_bridge is not None:
        on_bridge(bridge)
    return bridge.run()


# -- reading and fitting ------------------------------------------------------------------------

@dataclass
class Flight:
    """What a fit needs from a tlog, on one wall-clock time axis [s] from its first packet."""

    t_cmd: np.ndarray
    roll_cmd: np.ndarray
    throttle: np.ndarray
    t_att: np.ndarray
    roll: np.ndarray
    roll_rate: np.ndarray
    t_pos: np.ndarray
    v_down: np.ndarray


def read_flight(path: str | Path, autopilot: int = 1, clock: str = "wall") -> Flight:
    """Setpoints sent and ATTITUDE / LOCAL_POSITION_NED received, from a bridge's tlog.

    ``clock="wall"``: the tlog's own time stamps (when each packet was sent or received; a
    real-time flight). ``"vehicle"``: every message's ``time_boot_ms`` (a lockstep flight,
    whose simulated time is not the wall clock; a setpoint carries the time of the state it
    was computed from, which is when a lockstep vehicle applies it).
    """
    if clock not in ("wall", "vehicle"):
        raise IdentifyError(f"clock must be 'wall' or 'vehicle', got {clock!r}")
    from pymavlink import mavutil
    path = Path(path)
    if not path.is_file():
        raise IdentifyError(f"tlog {path}: no such file")
    mlog = mavutil.mavlink_connection(str(path), notimestamps=False)
    cmd, att, pos = [], [], []
    while True:
        try:
            msg = mlog.recv_match(type=["SET_ATTITUDE_TARGET", "ATTITUDE", "LOCAL_POSITION_NED"])
        except Exception as exc:                      # a damaged tail ends the log
            raise IdentifyError(f"tlog {path}: unreadable ({exc})") from None
        if msg is None:
            break
        t = float(msg._timestamp) if clock == "wall" else msg.time_boot_ms * 1e-3
        kind = msg.get_type()
        if kind == "SET_ATTITUDE_TARGET":
            w, x, y, z = msg.q
            cmd.append((t, math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), msg.thrust))
        elif msg.get_srcSystem() == autopilot and kind == "ATTITUDE":
            att.append((t, msg.roll, msg.rollspeed))
        elif msg.get_srcSystem() == autopilot:
            pos.append((t, msg.vz))
    if len(cmd) < 100 or len(att) < 100 or len(pos) < 100:
        raise IdentifyError(f"tlog {path}: {len(cmd)} setpoints, {len(att)} ATTITUDE and "
                            f"{len(pos)} LOCAL_POSITION_NED messages; a fit needs 100 of each")
    c, a, p = np.array(cmd), np.array(att), np.array(pos)
    t0 = min(c[0, 0], a[0, 0], p[0, 0])
    return Flight(c[:, 0] - t0, c[:, 1], c[:, 2], a[:, 0] - t0, a[:, 1], a[:, 2],
                  p[:, 0] - t0, p[:, 1])


def _simulate(loop: AttitudeLoop, f: Flight, t_grid: np.ndarray, x0) -> np.ndarray:
    """Roll and roll rate on ``t_grid`` (1 ms steps), driven by the commands as sent."""
    idx = np.searchsorted(f.t_cmd, t_grid - loop.delay, side="right") - 1
    u = np.where(idx >= 0, f.roll_cmd[np.clip(idx, 0, None)], f.roll_cmd[0])
    return response(loop, float(t_grid[1] - t_grid[0]), u, x0)


def _first_doublet(f: Flight) -> float:
    jumps = np.flatnonzero(np.abs(np.diff(f.roll_cmd)) > 0.05)
    if len(jumps) < 4:
        raise IdentifyError("the log holds fewer than two roll doublets (steps > 0.05 rad); "
                            "fly `apc identify --connect ...` to record one")
    return float(f.t_cmd[jumps[0] + 1])


def fit_attitude(f: Flight, excitation: Excitation,
                 max_delay: float = 0.06) -> tuple[AttitudeLoop, dict]:
    """Least-squares fit of :class:`AttitudeLoop` to the roll and roll rate of the doublets.

    The window runs from 1 s before the first roll jump of the log to the end of the roll
    doublets as ``excitation`` schedules them. Returns the loop and the fit facts (RMS errors,
    window, the step times of the fitted loop). The dead time is searched in
    ``[0, max_delay]``: a design with a one-step input memory needs it at most one period.
    """
    ex = excitation
    first = _first_doublet(f)
    t_a, t_b = first - 1.0, first + ex.roll_doublets * (2 * ex.pulse + ex.gap)
    grid = np.arange(t_a, t_b, 1e-3)
    sel = (f.t_att >= t_a + 0.01) & (f.t_att < t_b - 0.01)
    ta, roll, rate = f.t_att[sel], f.roll[sel], f.roll_rate[sel]
    x0 = (float(np.interp(t_a, f.t_att, f.roll)), float(np.interp(t_a, f.t_att, f.roll_rate)))
    rate_weight = 0.1            # rate is ~10x larger than the angle in a doublet

    def fit_at(delay: float):
        def residual(p):
            sim = _simulate(AttitudeLoop(p[0], p[1], delay), f, grid, x0)
            return np.r_[np.interp(ta, grid, sim[:, 0]) - roll,
                         rate_weight * (np.interp(ta, grid, sim[:, 1]) - rate)]
        return least_squares(residual, [9.0, 0.9], bounds=([1.0, 0.2], [60.0, 3.0]))

    # The dead time moves the input on a 1 ms grid, so it is searched, not differentiated:
    # 5 ms steps over [0, max_delay], then 1 ms steps around the best.
    coarse = {d: fit_at(d) for d in np.r_[np.arange(0.0, max_delay, 0.005), max_delay]}
    d0 = min(coarse, key=lambda d: coarse[d].cost)
    fine = {d: fit_at(d) for d in np.r_[np.arange(max(0.0, d0 - 0.004), min(d0 + 0.0041,
                                                                            max_delay), 0.001),
                                        d0]}
    delay = min(fine, key=lambda d: fine[d].cost)
    fit = fine[delay]
    if not fit.success:
        raise IdentifyError(f"the attitude fit did not converge: {fit.message}")
    loop = AttitudeLoop(float(fit.x[0]), float(fit.x[1]), float(delay))
    sim = _simulate(loop, f, grid, x0)
    err = np.interp(ta, grid, sim[:, 0]) - roll
    err_rate = np.interp(ta, grid, sim[:, 1]) - rate
    facts = {"window_s": [t_a, t_b], "samples": int(sel.sum()),
             "rms_roll_rad": float(np.sqrt(np.mean(err ** 2))),
             "max_roll_error_rad": float(np.max(np.abs(err))),
             "rms_roll_rate_rad_s": float(np.sqrt(np.mean(err_rate ** 2))),
             "roll_amplitude_rad": float(np.max(np.abs(roll))),
             "step_times_s": dict(zip(("10%", "50%", "63%", "90%"), loop.step_times()))}
    return loop, facts


def fit_hover_throttle(f: Flight, excitation: Excitation, lag: float = 0.05) -> float:
    """The throttle at which the vertical acceleration is zero, from the thrust doublets.

    The doublets follow the roll doublets as ``excitation`` schedules them (its first step is
    the first roll jump of the log). A line ``a_down = c (throttle - hover)`` is fitted to the
    vertical acceleration (the derivative of the climb rate) against the throttle sent ``lag``
    earlier.
    """
    ex = excitation
    t_a = _first_doublet(f) + ex.roll_doublets * (2 * ex.pulse + ex.gap)
    t_b = t_a + ex.thrust_doublets * (2 * ex.pulse + ex.gap)
    sel = np.flatnonzero((f.t_pos >= t_a) & (f.t_pos <= t_b))
    if len(sel) < 100:
        raise IdentifyError("too few samples around the thrust doublets to fit the hover "
                            "throttle")
    a_down = np.gradient(f.v_down[sel], f.t_pos[sel])
    thr = np.interp(f.t_pos[sel] - lag, f.t_cmd, f.throttle)
    slope, offset = np.polyfit(thr, a_down, 1)
    if slope >= 0:
        raise IdentifyError("more throttle did not mean more climb in this log")
    return float(-offset / slope)


# -- files --------------------------------------------------------------------------------------

def write_identified(out: Path, loop: AttitudeLoop, hover: float, facts: dict,
                     source: str) -> Path:
    """``identified.toml`` and ``identify.json`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# Identified by `apc identify` from {source}; do not edit by hand.",
             "[attitude]"]
    lines += [f"{k} = {v!r}" for k, v in asdict(loop).items()]
    lines += ["", "[thrust]", f"hover_throttle = {hover!r}", ""]
    path = out / "identified.toml"
    path.write_text("\n".join(lines))
    (out / "identify.json").write_text(json.dumps(
        {"attitude": asdict(loop), "hover_throttle": hover, "fit": facts, "source": source},
        indent=1) + "\n")
    return path


def load_identified(path: str | Path) -> tuple[AttitudeLoop, float]:
    """(attitude loop, hover throttle) from an ``identified.toml``."""
    body = _read_identified(path)
    try:
        return AttitudeLoop(**body["attitude"]), float(body["thrust"]["hover_throttle"])
    except (KeyError, TypeError, ValueError) as exc:
        raise IdentifyError(f"{path}: not an identified model ({exc})") from None


def load_drag(path: str | Path) -> float:
    """The linear drag [1/s] of an ``identified.toml`` (``[drag] coefficient``; 0 without)."""
    try:
        drag = float(_read_identified(path).get("drag", {}).get("coefficient", 0.0))
    except (TypeError, ValueError, AttributeError) as exc:
        raise IdentifyError(f"{path}: [drag] coefficient is not a number ({exc})") from None
    if not (math.isfinite(drag) and drag >= 0):
        raise IdentifyError(f"{path}: [drag] coefficient must be finite and >= 0 (got {drag})")
    return drag


def _read_identified(path: str | Path) -> dict:
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise IdentifyError(f"{path}: not an identified model ({exc})") from None


def plot_fit(f: Flight, loop: AttitudeLoop, facts: dict, out: Path) -> Path:
    """The measured roll and roll rate against the fitted loop, whole window and one doublet."""
    from apc_codegen.plots import pyplot as plt
    from apc_codegen.plots import save_figure
    t_a, t_b = facts["window_s"]
    grid = np.arange(t_a, t_b, 1e-3)
    x0 = (float(np.interp(t_a, f.t_att, f.roll)), float(np.interp(t_a, f.t_att, f.roll_rate)))
    sim = _simulate(loop, f, grid, x0)
    first = _first_doublet(f)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col")
    for col, (lo, hi) in enumerate(((t_a, t_b), (first - 0.3, first + 2.0))):
        cm = (f.t_cmd >= lo) & (f.t_cmd <= hi)
        am = (f.t_att >= lo) & (f.t_att <= hi)
        gm = (grid >= lo) & (grid <= hi)
        ax = axes[0, col]
        ax.step(f.t_cmd[cm], f.roll_cmd[cm], where="post", color="0.6", label="φ_c sent")
        ax.plot(f.t_att[am], f.roll[am], ".", ms=2, label="φ measured")
        ax.plot(grid[gm], sim[gm, 0], label="fit")
        ax.set_ylabel("roll [rad]")
        ax = axes[1, col]
        ax.plot(f.t_att[am], f.roll_rate[am], ".", ms=2, label="measured")
        ax.plot(grid[gm], sim[gm, 1], label="fit")
        ax.set_ylabel("roll rate [rad/s]")
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"attitude loop: ω_n {loop.omega_n:.2f} rad/s, ζ {loop.zeta:.3f}, "
                 f"dead time {1e3 * loop.delay:.1f} ms; "
                 f"RMS {1e3 * facts['rms_roll_rad']:.1f} mrad")
    fig.tight_layout()
    path = out / "identify.png"
    return save_figure(fig, path)


# -- command line -------------------------------------------------------------------------------

def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``identify`` subcommand."""
    p = subparsers.add_parser("identify", help="identify the attitude loop (flight or tlog)",
                              description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--tlog", help="fit a recorded excitation flight (a bridge tlog)")
    src.add_argument("--connect", help="fly the excitation first (udpin:127.0.0.1:14540)")
    src.add_argument("--sets", nargs="+", metavar="STEPS",
                     help="identify D_1, D_2 and E from flights' step logs (*.steps.npz) for "
                          "the design file --design-file; writes the sets file --out")
    add_controller_folder(p)
    p.add_argument("--design-file", default=None, metavar="TOML",
                   help="--sets: the design file whose model and D_1 rows the sets are "
                        "identified for")
    p.add_argument("--coverage", type=float, default=0.999,
                   help="--sets: quantile of each row's offset (default %(default)s)")
    p.add_argument("--beta", type=float, default=1e-6,
                   help="--sets: confidence parameter of the violation bound (%(default)g)")
    p.add_argument("--hover-thrust", type=float, default=0.5,
                   help="throttle assumed during take-off (default %(default)s)")
    p.add_argument("--clock", choices=("wall", "vehicle"), default="wall",
                   help="time axis of --tlog: wall (real-time flight) or vehicle (lockstep)")
    p.add_argument("--max-delay", type=float, default=1.0 / 30.0,
                   help="largest dead time [s] to fit: the design's period, since its model "
                        "keeps one past command (default %(default).4f)")
    p.add_argument("--out", default="build/identify", help="output folder")
    p.set_defaults(func=cmd_identify)
    return p


def cmd_identify(args) -> int:
    """Fly (optionally), fit, write ``identified.toml``, the JSON and the figure; or, with
    ``--sets``, identify the design's disturbance sets from flights."""
    if args.sets:
        return _cmd_sets(args)
    out = Path(args.out)
    tlog = args.tlog
    if args.connect:
        tlog = str(out / "excitation.tlog")
        summary = fly_excitation(args.connect, args.controller_folder, tlog, Excitation(),
                                 args.hover_thrust)
        if summary["result"] != "completed":
            raise IdentifyError(f"the excitation flight ended {summary['result']!r}")
    flight = read_flight(tlog, clock="wall" if args.connect else args.clock)
    loop, facts = fit_attitude(flight, Excitation(), args.max_delay)
    hover = fit_hover_throttle(flight, Excitation())
    path = write_identified(out, loop, hover, facts, Path(tlog).name)
    fig = plot_fit(flight, loop, facts, out)
    st = facts["step_times_s"]
    print(f"apc identify: ω_n {loop.omega_n:.3f} rad/s, ζ {loop.zeta:.3f}, dead time "
          f"{1e3 * loop.delay:.1f} ms; RMS {1e3 * facts['rms_roll_rad']:.2f}"
          f" mrad over {facts['samples']} samples; hover throttle {hover:.4f}")
    print("  step response 10/50/63/90 %: " + " / ".join(f"{1e3 * v:.0f}" for v in st.values())
          + " ms")
    print(f"  wrote {path}, {out / 'identify.json'} and {fig}")
    return 0


def main(argv=None) -> int:
    """``python -m firmware_bridge.identify``."""
    p = argparse.ArgumentParser(prog="python -m firmware_bridge.identify")
    sub = p.add_subparsers(dest="command", required=True)
    add_parsers(sub)
    args = p.parse_args(["identify"] + list(argv if argv is not None else sys.argv[1:]))
    try:
        return args.func(args)
    except ApcError as exc:
        print(f"apc identify: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())


def _cmd_sets(args) -> int:
    """``apc identify --sets``: the sets file of :mod:`firmware_bridge.disturbance_sets`."""
    from apc_codegen.design.config import parse_design, read_text_file
    from firmware_bridge import disturbance_sets as ds
    # The old spelling (--design with the TOML) still names it, with the flag's warning.
    design = Path(args.design_file or args.controller_folder)
    if design.suffix != ".toml":
        raise UsageError(f"--design-file {design}: --sets needs the design file (TOML) whose "
                         "model and D_1 rows the sets are identified for")
    try:
        data = tomllib.loads(read_text_file(design, "design file"))
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{design}: malformed TOML: {exc}") from None
    data.get("constraints", {}).pop("identified", None)    # the declared sets, not the last
    spec = parse_design(data, str(design))
    try:
        res = ds.residuals(args.sets, spec.A, spec.B, spec.Bd, list(spec.signals.states))
        ident = ds.identify_sets(res, spec.D1.A, args.coverage, args.beta)
    except ValueError as exc:
        raise IdentifyError(str(exc)) from None
    out = Path(args.out) / f"{spec.name}.sets.toml"
    command = "apc identify --sets " + " ".join(Path(f).name for f in args.sets) + \
        f" --design-file {design} --coverage {args.coverage:g} --beta {args.beta:g}"
    path = ds.write_sets_file(out, ident, spec.name, command)
    print(f"apc identify --sets: {ident.samples} steps of {len(res.flights)} flights; joint "
          f"coverage {100 * ident.stats['joint_coverage']:.2f} % ({ident.discarded} outside); "
          f"P(outside D_1) <= {ident.bound:.3g} (independent steps) and "
          f"{ident.bound_decorrelated:.3g} (one per {ident.lag} steps) at confidence "
          f"1 - {ident.beta:g}; E from {ident.truth_samples} steps with a truth")
    print(f"  wrote {path}")
    return 0
