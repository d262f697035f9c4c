"""Replay a flight log: the controller open loop over the recorded vehicle state.

``apc replay build/flight.tlog --controller-folder generated/drone --json``
``apc replay log_12_2026-12-14.ulg --controller-folder generated/drone --reference 0 1.6``

1. A tlog is read with pymavlink (``mavutil.mavlogfile``), keeping the autopilot's
   LOCAL_POSITION_NED and ATTITUDE and the bridge's SET_ATTITUDE_TARGET in file order. A PX4
   ULog (``.ulg``, what a real vehicle's SD card holds) is read with pyulog: the topics
   ``vehicle_local_position`` and ``vehicle_attitude`` give the same state.
2. Open loop: the state is resampled to the design's rate (30 Hz) by linear interpolation on
   the vehicle's ``time_boot_ms`` and the controller is stepped on every sample inside X (it is
   reset at the first one; the ground is outside X); the per-module times and fallbacks are
   reported. The reference
   is the recorded one for a bridge-written log, else ``--reference`` (default the hover point).
3. Regression, for a log the bridge wrote (its ``.steps.npz`` beside it): every bridge step is
   re-run on the state rebuilt from the messages that had arrived before its setpoint, with the
   recorded references and controller resets, and the recomputed roll and throttle are compared
   with the SET_ATTITUDE_TARGET in the tlog.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from pymavlink import mavutil
from pyulog import ULog
from pyulog.exceptions import ULogException

from apc_codegen.design.saturation import InputSaturation
from apc_codegen.errors import ApcError, UsageError, describe, short_repr
from firmware_bridge.bridge_config import add_controller_folder
from firmware_bridge.controllers import CONTROLLER_KINDS, MODULES, make_controller
from firmware_bridge.conventions import euler_from_quaternion
from firmware_bridge.guidance import ThrustCurve
from firmware_bridge.records import companion_paths, load_steps
from firmware_bridge.state import StateConfig, StateMap

__all__ = ["Flight", "read_tlog", "read_ulog", "read_log", "open_loop", "regression", "replay",
           "add_parsers",
           "cmd_replay", "main", "TOLERANCE"]

#: Largest difference of a recomputed setpoint from the recorded one (float32 on the wire).
TOLERANCE = 1e-6


@dataclass
class Flight:
    """What a tlog holds for the replay.

    Attributes
    ----------
    positions, attitudes : list
        The autopilot's LOCAL_POSITION_NED and ATTITUDE messages in file order.
    setpoints : list of tuple
        ``(SET_ATTITUDE_TARGET, newest position, newest attitude)`` per bridge setpoint.
    arrivals : list of list
        Per bridge setpoint, the ``(position, newest attitude)`` pairs that arrived since the
        previous one (what the bridge's state filter took in before that step).
    counts : dict
        Messages per type (all systems).
    damage : dict or None
        For a tlog that is not all MAVLink records: ``bytes`` of the file that are in no
        record, ``bad_records`` that fail their CRC (pymavlink's ``BAD_DATA``), the file's
        ``size`` (None for an intact log or a ULog).
    """

    positions: list = field(default_factory=list)
    attitudes: list = field(default_factory=list)
    setpoints: list = field(default_factory=list)
    arrivals: list = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    damage: dict | None = None


def read_tlog(path: str | Path, autopilot=(1, 1), bridge=(255, 191)) -> Flight:
    """Read a tlog with pymavlink (the bridge's, QGroundControl's or MAVProxy's)."""
    try:
        # The sequential reader: pymavlink's mmap reader (mavlink_connection's choice for a
        # .tlog) indexes the whole file first and raises on some garbled frames.
        conn = mavutil.mavlogfile(str(path))
    except Exception as exc:                   # pymavlink's own errors have no common base
        raise ValueError(describe(str(path), "not a readable tlog", f"{type(exc).__name__}: "
                                  f"{short_repr(str(exc))}", "a MAVLink telemetry log")) from None
    flight, pos, att, arrived = Flight(), None, None, []
    read = 0                                   # bytes of the records read (8-byte stamp each)
    try:
        while (msg := _next_message(conn)) is not None:
            kind = msg.get_type()
            flight.counts[kind] = flight.counts.get(kind, 0) + 1
            if kind != "BAD_DATA":
                read += 8 + len(msg.get_msgbuf())
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src == tuple(autopilot) and kind == "LOCAL_POSITION_NED":
                pos = msg
                flight.positions.append(msg)
                arrived.append((msg, att))
            elif src == tuple(autopilot) and kind == "ATTITUDE":
                att = msg
                flight.attitudes.append(msg)
            elif src == tuple(bridge) and kind == "SET_ATTITUDE_TARGET":
                flight.setpoints.append((msg, pos, att))
                flight.arrivals.append(arrived)
                arrived = []
    finally:
        conn.close()
    flight.damage = _damage(Path(path).stat().st_size, read, flight.counts.get("BAD_DATA", 0))
    return flight


def _damage(size: int, read: int, bad: int) -> dict | None:
    """What of a tlog of ``size`` bytes is not the ``read`` bytes of its records."""
    if size == read and bad == 0:
        return None
    return {"bytes": size - read, "bad_records": bad, "size": size}


def damage_text(damage: dict) -> str:
    """A tlog's damage in words."""
    return (f"{damage['bytes']} of its {damage['size']} bytes are in no MAVLink record and "
            f"{damage['bad_records']} record(s) fail their CRC (BAD_DATA)")


def _next_message(conn):
    """The next message of a tlog, or None at its end or at a damaged tail."""
    try:
        return conn.recv_match(blocking=False)
    except Exception:                          # a truncated or garbled packet ends the log
        return None


#: PX4 topics a ULog replay needs, and the fields read from each.
ULOG_TOPICS = {"vehicle_local_position": ("x", "y", "z", "vx", "vy", "vz"),
               "vehicle_attitude": ("q[0]", "q[1]", "q[2]", "q[3]")}


def read_ulog(path: str | Path) -> Flight:
    """Read a PX4 ULog with pyulog: ``vehicle_local_position`` and ``vehicle_attitude``.

    The samples become message-like records (``time_boot_ms`` from PX4's microsecond
    timestamps, NED position and velocity; roll, pitch, yaw from the quaternion), so the
    open loop treats them like a tlog's. A ULog has no bridge setpoints to compare with.

    Raises
    ------
    ValueError
        If the log lacks one of :data:`ULOG_TOPICS` or one of its fields.
    """
    try:
        log = ULog(str(path), message_name_filter_list=list(ULOG_TOPICS))
    except (ULogException, ValueError, IndexError, KeyError, EOFError, OSError,
            UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a readable ULog ({type(exc).__name__}: "
                         f"{short_repr(str(exc))})") from None
    data = {}
    for topic, fields in ULOG_TOPICS.items():
        try:
            d = log.get_dataset(topic).data
        except (KeyError, IndexError, ValueError):
            raise ValueError(f"{path}: the ULog has no {topic} topic (logged topics: "
                             f"{sorted({x.name for x in log.data_list})})") from None
        missing = [f for f in ("timestamp", *fields) if f not in d]
        if missing:
            raise ValueError(f"{path}: {topic} lacks the fields {missing}")
        data[topic] = d
    pos, att = data["vehicle_local_position"], data["vehicle_attitude"]
    flight = Flight(counts={topic: int(len(d["timestamp"])) for topic, d in data.items()})
    flight.positions = [SimpleNamespace(time_boot_ms=int(t // 1000), **{k: float(pos[k][i])
                                        for k in ULOG_TOPICS["vehicle_local_position"]})
                        for i, t in enumerate(pos["timestamp"])]
    quats = np.column_stack([att[f] for f in ULOG_TOPICS["vehicle_attitude"]])
    euler = np.array([euler_from_quaternion(q) for q in quats]).reshape(-1, 3)
    # vehicle_attitude has no rates: the Euler angles' time derivative stands in for them.
    t_att = att["timestamp"] * 1e-6
    rates = np.column_stack([_derivative(np.unwrap(euler[:, j]), t_att) for j in range(3)])
    flight.attitudes = [SimpleNamespace(time_boot_ms=int(t // 1000), roll=e[0], pitch=e[1],
                                        yaw=e[2], rollspeed=w[0], pitchspeed=w[1],
                                        yawspeed=w[2])
                        for t, e, w in zip(att["timestamp"], euler, rates)]
    return flight


def _derivative(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """dy/dt at every sample; samples that repeat a timestamp share its value."""
    keep = np.r_[True, np.diff(t) > 0] if len(t) else np.zeros(0, bool)
    if keep.sum() < 2:
        return np.zeros_like(y)
    return np.interp(t, t[keep], np.gradient(y[keep], t[keep]))


def read_log(path: str | Path, autopilot=(1, 1), bridge=(255, 191)) -> Flight:
    """A tlog (pymavlink) or, by its ``.ulg`` suffix, a PX4 ULog (pyulog)."""
    if Path(path).suffix.lower() == ".ulg":
        return read_ulog(path)
    return read_tlog(path, autopilot, bridge)


def _resample(flight: Flight, ts: float) -> tuple[np.ndarray, list, list]:
    """Positions and attitudes interpolated on a grid of period ``ts`` (vehicle time)."""
    tp = np.array([m.time_boot_ms for m in flight.positions], float) * 1e-3
    ta = np.array([m.time_boot_ms for m in flight.attitudes], float) * 1e-3
    if tp.size < 2 or ta.size < 2:
        return np.zeros(0), [], []
    tp, ip = np.unique(tp, return_index=True)
    ta, ia = np.unique(ta, return_index=True)
    grid = np.arange(max(tp[0], ta[0]), min(tp[-1], ta[-1]), ts)
    P = np.array([[getattr(flight.positions[i], k) for k in ("x", "y", "z", "vx", "vy", "vz")]
                  for i in ip])
    fields = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
    A = np.array([[getattr(flight.attitudes[i], k) for k in fields] for i in ia])
    A[:, 2] = np.unwrap(A[:, 2])
    Pg = np.column_stack([np.interp(grid, tp, P[:, j]) for j in range(6)])
    Ag = np.column_stack([np.interp(grid, ta, A[:, j]) for j in range(6)])
    pos = [SimpleNamespace(time_boot_ms=int(round(t * 1e3)), x=p[0], y=p[1], z=p[2], vx=p[3],
                           vy=p[4], vz=p[5]) for t, p in zip(grid, Pg)]
    att = [SimpleNamespace(**dict(zip(fields, a))) for a in Ag]
    return grid, pos, att


def _module_stats(times: list[dict]) -> dict:
    out = {}
    for key in MODULES:
        v = np.array([t[key] for t in times], float)
        v = v[np.isfinite(v)]
        out[key] = ({"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
                     "max": float(v.max())} if v.size else {"p50": None, "p99": None, "max": None})
    return out


def _reference_fn(steps, reference: np.ndarray):
    """r(vehicle time): the recorded reference of the nearest bridge step, else constant."""
    if steps is None:
        return lambda t: reference
    a = steps[0]
    ok = np.isfinite(a["stamp_ms"]) & np.all(np.isfinite(a["r"]), axis=1)
    if not ok.any():
        return lambda t: reference
    t_rec, r_rec = a["stamp_ms"][ok] * 1e-3, a["r"][ok]

    def r_at(t: float) -> np.ndarray:
        return r_rec[min(np.searchsorted(t_rec, t), len(t_rec) - 1)]
    return r_at


def open_loop(flight: Flight, controller, state_map: StateMap, reference_fn,
              keep_inputs: bool = False) -> dict:
    """Run ``controller`` over the resampled state from the first sample inside X.

    With ``keep_inputs`` the report also holds every computed input (``"u"``, one row per
    step), e.g. to compare two logs of the same flight.
    """
    art = controller.art
    grid, pos, att = _resample(flight, art.ts)
    times, inputs, fallbacks, unsolved, started = [], [], 0, 0, False
    for t, p, a in zip(grid, pos, att):
        state_map.observe(p, a)
        st = state_map.build(p, a)
        if not np.all(art.X.A @ st.x <= art.X.b):
            continue
        if not started:
            controller.reset(st.x)
            started = True
        step = controller.step(st.x, reference_fn(t))
        state_map.advance(step.u)          # the predicted states follow this controller's input
        times.append(step.modules_us)
        inputs.append(np.array(step.u, float))
        fallbacks += step.fallback
        unsolved += step.no_solution
    report = {"samples": int(grid.size), "steps": len(times),
              "outside_x": int(grid.size) - len(times),
              "fallback_steps": int(fallbacks), "no_solution_steps": int(unsolved),
              "modules_us": _module_stats(times),
              "duration_s": float(grid[-1] - grid[0]) if grid.size else 0.0}
    if keep_inputs:
        report["u"] = np.array(inputs).reshape(-1, art.m)
    return report


def _setpoint_values(msg) -> tuple[float, float]:
    return float(euler_from_quaternion(msg.q)[0]), float(msg.thrust)


def _sent_input(msg, curve) -> tuple[float, float]:
    """The design input (φ_c, 1 - T/(m g)) of a recorded setpoint."""
    roll, thr = _setpoint_values(msg)
    return roll, 1.0 - curve.ratio(thr)


def regression(flight: Flight, steps, controller, state_map: StateMap, curve,
               ground: float = 0.0) -> dict:
    """Re-run every recorded bridge step and compare the setpoints (see the module doc)."""
    a, _, _ = steps
    rows = np.flatnonzero(a["sent"] == 1)
    n = min(len(rows), len(flight.setpoints))
    worst = {"roll": 0.0, "throttle": 0.0, "state": 0.0}
    compared = misaligned = 0
    saturation = InputSaturation(controller.art.U)        # the bridge's own check of U
    for j, i in zip(range(n), rows):
        msg, pos, att = flight.setpoints[j]
        misaligned += int(msg.time_boot_ms) != int(a["sp_time_boot_ms"][i])
        for arrived_pos, arrived_att in flight.arrivals[j]:
            state_map.observe(arrived_pos, arrived_att)
        if not np.isfinite(a["stamp_ms"][i]) or pos is None or att is None:
            state_map.advance(_sent_input(msg, curve))
            continue
        st = state_map.build(pos, att, float(np.nan_to_num(a["lead_s"][i])))
        if "ground_set" in a and a["ground_set"][i] == 1:   # the bridge took the ground here
            state_map.set_ground(ground)
        state_map.advance(_sent_input(msg, curve))   # as the bridge did after sending
        worst["state"] = max(worst["state"], float(np.nanmax(np.abs(st.x - a["x"][i]))))
        if a["reset"][i] == 1:
            controller.reset(st.x, a["d_hat0"][i])
        if a["stepped"][i] != 1:
            continue
        step = controller.step(st.x, a["r"][i])
        if a["apc"][i] != 1:
            continue
        roll, thr = _setpoint_values(msg)
        u = saturation.apply(step.u)[0]
        worst["roll"] = max(worst["roll"], abs(float(u[0]) - roll))
        worst["throttle"] = max(worst["throttle"],
                                abs(float(np.float32(curve.throttle_of_input(u[1]))) - thr))
        compared += 1
    ok = (compared > 0 and misaligned == 0 and len(rows) == len(flight.setpoints)
          and max(worst["roll"], worst["throttle"]) <= TOLERANCE)
    return {"compared_steps": compared, "recorded_setpoints": len(flight.setpoints),
            "logged_steps_with_setpoint": int(len(rows)), "misaligned": int(misaligned),
            "max_roll_error": worst["roll"], "max_throttle_error": worst["throttle"],
            "max_state_error": worst["state"], "tolerance": TOLERANCE, "reproduced": bool(ok)}


def replay(log: str | Path, design: str | Path, controller: str | None = None,
           reference=None, autopilot=(1, 1)) -> dict:
    """Open-loop replay of ``log`` and, for a bridge-written log, the regression.

    Parameters
    ----------
    log : path
        The tlog, or a PX4 ULog (``.ulg``).
    design : path
        Generated controller folder (the one the flight used, for the regression).
    controller : str, optional
        ``c``, ``python`` or ``zero-estimate``; default the recorded one, else ``c``.
    reference : sequence of float, optional
        (p_y, altitude) for logs without a step log (default the hover point).
    autopilot : tuple of int
        The autopilot's (system, component) id.

    Returns
    -------
    dict
        The JSON report.
    """
    steps_path = companion_paths(log)["steps"]
    steps = _load_steps(steps_path) if steps_path.exists() else None
    cfg = steps[2]["config"] if steps else {}
    kind = controller or cfg.get("controller", "c")
    if kind not in CONTROLLER_KINDS:
        raise UsageError(describe(f"{steps_path}: config.controller", "unknown controller",
                                  kind, f"one of {list(CONTROLLER_KINDS)}"))
    flight = read_log(log, autopilot, (cfg.get("system_id", 255), cfg.get("component_id", 191)))
    _check_flight(log, flight, autopilot)
    ctrl = make_controller(kind, design)
    ctrl.art.require_ts("apc replay")
    try:
        StateConfig.from_artifact(ctrl.art)
        if ctrl.art.p != 2:
            raise ValueError(f"its output has {ctrl.art.p} entries, the references of a flight "
                             "are (p_y, altitude)")
    except ValueError as exc:
        ctrl.close()
        raise UsageError(describe(f"--controller-folder {design}", "not a vehicle design the "
                                  f"log can be replayed on ({exc})",
                                  want="the generated folder of the design the vehicle flew, "
                                  "e.g. generated/drone")) from None
    vehicle = ctrl.art.extra.get("vehicle", {})
    hover = float(vehicle.get("hover_altitude", 0.0))
    ground = float(steps[2].get("ground_z", 0.0)) if steps else 0.0

    def smap(at_ground: bool = True) -> StateMap:
        state_map = StateMap(StateConfig.from_artifact(ctrl.art))
        if at_ground:
            state_map.set_ground(ground)
        return state_map
    ref = np.array([0.0, 0.0]) if reference is None else \
        np.array([reference[0], -(reference[1] - hover)])
    report = {"log": str(log), "controller": kind, "design": ctrl.art.name,
              "messages": flight.counts, "damage": flight.damage,
              "open_loop": open_loop(flight, ctrl, smap(), _reference_fn(steps, ref))}
    report["regression"] = None
    if steps is not None:
        if steps[2].get("design_hash") != ctrl.art.hash:
            report["regression"] = {"reproduced": False,
                                    "error": "the log was flown with another design"}
        else:
            curve = ThrustCurve(cfg.get("hover_thrust", 0.49),
                                cfg.get("thrust_model_factor", 0.0))
            # the bridge's state map starts at ground 0 and takes the ground at arming
            report["regression"] = regression(flight, steps, make_controller(kind, design),
                                              smap(at_ground=False), curve, ground)
    ctrl.close()
    if report["open_loop"]["steps"] == 0:
        raise UsageError(describe(str(log), "nothing replayed: no sample of the log lies inside "
                                  "the design's X", f"{report['open_loop']['samples']} samples",
                                  "a flight of this design's vehicle (or the right "
                                  "--controller-folder)"))
    return report


#: The step-log columns the regression reads.
_STEP_COLUMNS = ("sent", "sp_time_boot_ms", "stamp_ms", "lead_s", "x", "reset", "d_hat0",
                 "stepped", "r", "apc")


def _load_steps(path: Path):
    """The ``.steps.npz`` beside a tlog, checked; a damaged one is a UsageError (exit 2)."""
    try:
        arrays, phases, meta = load_steps(path)
    except Exception as exc:          # zipfile, numpy and json each raise their own errors
        raise UsageError(describe(str(path), "unreadable step log", f"{type(exc).__name__}: "
                                  f"{short_repr(str(exc))}", "the .steps.npz the bridge wrote "
                                  "beside the tlog, or none")) from None
    if not isinstance(meta, dict) or not isinstance(meta.get("config", {}), dict):
        raise UsageError(describe(str(path), "step log without its configuration",
                                  type(meta).__name__, "the bridge's meta object"))
    meta.setdefault("config", {})
    missing = [c for c in _STEP_COLUMNS if c not in arrays]
    if missing:
        raise UsageError(describe(str(path), "step log without the columns the regression "
                                  "reads", missing, "every column of records.columns()"))
    lengths = {len(arrays[c]) for c in _STEP_COLUMNS}
    if len(lengths) != 1:
        raise UsageError(describe(str(path), "step log with columns of unequal length",
                                  sorted(lengths), "one row per bridge step"))
    return arrays, phases, meta


def _check_flight(log, flight: Flight, autopilot) -> None:
    """A log with no state of the autopilot is an error (exit 2), not an empty success."""
    if len(flight.positions) < 2 or len(flight.attitudes) < 2:
        total = sum(flight.counts.values())
        raise UsageError(describe(
            str(log), "no flight to replay: the log holds no LOCAL_POSITION_NED and ATTITUDE "
            f"stream of the autopilot {tuple(autopilot)}",
            f"{len(flight.positions)} positions and {len(flight.attitudes)} attitudes in "
            f"{total} messages", "a tlog or ULog of a flight (--target-system/-component "
            "name the autopilot)"))


# -- command line -------------------------------------------------------------------------------

def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``replay`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("replay", help="run the controller open loop over a tlog or ULog",
                              description=__doc__.splitlines()[0])
    _add_arguments(p)
    p.set_defaults(func=cmd_replay)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", help="a tlog (the bridge's --log, or any MAVLink telemetry log) or a "
                               "PX4 ULog (.ulg)")
    add_controller_folder(p)
    p.add_argument("--controller", choices=CONTROLLER_KINDS, default=None,
                   help="default: the one the log was flown with (else c)")
    p.add_argument("--reference", type=float, nargs=2, metavar=("P_Y", "ALTITUDE"),
                   help="reference for logs without a step log (default the hover point)")
    p.add_argument("--target-system", type=int, default=1, help="autopilot system id")
    p.add_argument("--target-component", type=int, default=1, help="autopilot component id")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def cmd_replay(args) -> int:
    """``apc replay``: 0 when the replay ran (and the regression, if any, reproduced)."""
    if not Path(args.log).is_file():
        shown = args.log if str(args.log).isprintable() else repr(str(args.log))
        print(f"apc replay: error: {shown}: no such log (want a tlog or .ulg file)",
              file=sys.stderr)
        return 2
    if not (1 <= args.target_system <= 255 and 0 <= args.target_component <= 255):
        print(f"apc replay: error: --target-system/--target-component: out of range (got "
              f"{args.target_system}/{args.target_component}, want 1..255 / 0..255)",
              file=sys.stderr)
        return 2
    try:
        report = replay(args.log, args.controller_folder, args.controller, args.reference,
                        (args.target_system, args.target_component))
    except (ValueError, OSError, ApcError) as exc:
        print(f"apc replay: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", 2)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        _print_report(args.log, report)
    reg = report["regression"]
    if reg is None or reg.get("reproduced"):
        return 0
    print(f"apc replay: {args.log}: not reproduced: {_why_not(report)}", file=sys.stderr)
    return 1


def _print_report(log, report: dict) -> None:
    """The human summary of a replay: rounded numbers, one line per part."""
    ol = report["open_loop"]
    p50 = ol["modules_us"]["step"]["p50"]
    step = "no step timed" if p50 is None else f"step p50 {p50:.1f} µs"
    print(f"apc replay {log}: {ol['steps']} open-loop steps of {ol['samples']} samples, "
          f"{ol['fallback_steps']} fallbacks, {step}")
    if report["damage"] is not None:
        print(f"  log: damaged: {damage_text(report['damage'])}")
    reg = report["regression"]
    if reg is None:
        return
    if "error" in reg:
        print(f"  regression: not run: {reg['error']}")
        return
    print(f"  regression: {'reproduced' if reg['reproduced'] else 'NOT reproduced'}: "
          f"{reg['compared_steps']} APC steps compared of {reg['recorded_setpoints']} "
          f"setpoints, max roll error {reg['max_roll_error']:.3g} rad, max throttle error "
          f"{reg['max_throttle_error']:.3g} (tolerance {reg['tolerance']:.0e}), max state "
          f"error {reg['max_state_error']:.3g}, {reg['misaligned']} misaligned")


def _why_not(report: dict) -> str:
    """Why a regression did not reproduce, on one line (the damage of the log first)."""
    reg = report["regression"]
    if report["damage"] is not None:
        return (f"the tlog is damaged: {damage_text(report['damage'])}, so the state the bridge "
                "saw there is not in the log")
    if "error" in reg:
        return reg["error"]
    return (f"max roll error {reg['max_roll_error']:.3g} rad, max throttle error "
            f"{reg['max_throttle_error']:.3g} (tolerance {reg['tolerance']:.0e}), "
            f"{reg['misaligned']} misaligned setpoints")


def main(argv=None) -> int:
    """``python -m firmware_bridge.replay``: the ``apc replay`` command on its own."""
    from apc_codegen.validate import OneLineArgumentParser
    p = OneLineArgumentParser(prog="python -m firmware_bridge.replay",
                              description=__doc__.splitlines()[0])
    _add_arguments(p)
    return cmd_replay(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
