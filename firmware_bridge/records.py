"""What a flight leaves behind: the tlog, the per-step internals and the summary.

Next to ``--log build/flight.tlog`` the bridge writes

- ``flight.tlog``: every valid MAVLink packet received and every packet sent, each preceded by
  its wall-clock time in µs as a big-endian uint64 (the format QGroundControl, MAVProxy and
  ``pymavlink.mavutil.mavlink_connection`` read);
- ``flight.steps.npz``: one row per bridge step (:func:`columns`), the phase names and the
  run's configuration;
- ``flight.summary.json``: :func:`summarize`.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from pathlib import Path

import numpy as np

from firmware_bridge.controllers import MODULES

__all__ = ["TlogWriter", "StepLog", "columns", "summarize", "disturbance_envelope",
           "flight_path", "truth_path", "hold_window_figures", "estimation_error",
           "companion_paths", "load_steps"]

log = logging.getLogger(__name__)

#: Per-step columns and their widths. ``u`` is the input flown (always in U), ``u_cmd`` the
#: control law (12) before any saturation; ``saturated`` (it left U), ``input_excess`` (how far,
#: 0 inside; see :mod:`apc_codegen.design.saturation`) and ``clipped`` (the bridge's own check of U
#: had to clip what the controller returned) on every controller step.
def columns(n: int, nd: int) -> dict[str, int]:
    """The per-step columns and their widths for a design with n states and n_d disturbances.
    ``x`` is the state the controller saw, ``x_raw`` the same measured (they differ in the
    predicted states, see :mod:`.state`), ``model_gap`` the measured minus predicted roll."""
    return {**_COLUMNS, "x_raw": n, "x": n, "x_s": n, "d_hat0": nd, "d_hat": nd, "d_f": nd}


_COLUMNS = {
    "k": 1, "t": 1, "wall": 1, "phase": 1, "hold": 1, "stamp_ms": 1, "state_age": 1,
    "p_ned": 3, "v_ned": 3, "att": 3, "model_gap": 1, "lead_s": 1, "ground_set": 1, "r": 2,
    "sent": 1, "reset": 1, "stepped": 1, "apc": 1, "ok": 1, "fallback": 1,
    "fallback_count": 1, "iterations": 1,
    "u": 2, "u_cmd": 2, "saturated": 1, "input_excess": 1, "clipped": 1,
    "r_f": 2, "u_s": 2,
    "t_observer_us": 1, "t_reference_us": 1, "t_controller_us": 1, "t_step_us": 1,
    "sp_roll": 1, "sp_pitch": 1, "sp_yaw": 1, "sp_throttle": 1, "sp_time_boot_ms": 1,
    "truth_p": 3, "truth_v": 3, "truth_age": 1, "mocap_p": 3, "mocap_age": 1,
    "tilt_offset": 2,
}


def companion_paths(log: str | Path) -> dict[str, Path]:
    """The files written next to a tlog: steps, summary and figure stem."""
    log = Path(log)
    stem = log.with_suffix("")
    return {"steps": stem.with_name(stem.name + ".steps.npz"),
            "summary": stem.with_name(stem.name + ".summary.json"),
            "figures": stem}


class TlogWriter:
    """Append raw packets with their time to a tlog; a failing disk never stops the caller.

    A write that raises (a full disk, a removed medium) ends the log: the error is kept in
    ``error``, a warning goes to the log (stderr) at once, while the flight can still be landed,
    later packets are counted in ``dropped``, and :meth:`close` never raises. The file is
    flushed every ``flush_s`` seconds, so a killed process loses at most that much, and a disk
    that takes no more is found within ``flush_s`` of the first packet it could not take.

    Parameters
    ----------
    path : str or Path
        The file (created, parent folders too).
    flush_s : float
        Longest time between flushes [s].
    """

    def __init__(self, path: str | Path, flush_s: float = 1.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self.flush_s, self._flushed = float(flush_s), time.monotonic()
        self.packets = self.dropped = self.errors = 0
        self.error: str | None = None

    def __call__(self, packet: bytes) -> None:
        """Write one packet stamped with the current wall-clock time."""
        if self._f.closed or self.error is not None:
            self.dropped += 1
            return
        try:
            self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + packet)
            if time.monotonic() - self._flushed >= self.flush_s:
                self._f.flush()
                self._flushed = time.monotonic()
        except OSError as exc:
            self.error = f"{self.path}: {exc.strerror or exc}"
            self.dropped += 1
            self.errors += 1
            log.warning("the tlog cannot be written any more (%s): the flight goes on "
                        "unrecorded; land when you can", self.error)
            return
        self.packets += 1

    def close(self) -> None:
        """Flush and close (idempotent, never raises)."""
        if self._f.closed:
            return
        try:
            self._f.close()
        except OSError as exc:
            self.error = self.error or f"{self.path}: {exc.strerror or exc}"
            self.errors += 1

    def facts(self) -> dict:
        """What the summary reports about the log."""
        return {"packets": self.packets, "dropped": self.dropped, "errors": self.errors,
                "error": self.error}


class StepLog:
    """Rows of :func:`columns`; a missing value is NaN.

    Parameters
    ----------
    n, nd : int
        The design's numbers of states and disturbances.
    """

    def __init__(self, n: int, nd: int):
        self.columns = columns(n, nd)
        self._rows: list[dict] = []

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, **values) -> None:
        """Add one step; unknown keys are an error."""
        unknown = set(values) - set(self.columns)
        if unknown:
            raise KeyError(f"unknown step-log columns {sorted(unknown)}")
        self._rows.append(values)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every column as an array of shape (steps,) or (steps, width)."""
        out = {}
        for name, width in self.columns.items():
            col = np.full((len(self._rows), width), np.nan)
            for i, row in enumerate(self._rows):
                if name in row and row[name] is not None:
                    col[i] = row[name]
            out[name] = col[:, 0] if width == 1 else col
        return out

    def save(self, path: str | Path, phases: list[str], meta: dict) -> Path:
        """Write the arrays, the phase names and ``meta`` (as JSON) to an ``.npz``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, phase_names=np.array(phases), meta=json.dumps(meta), **self.arrays())
        return path


def load_steps(path: str | Path) -> tuple[dict[str, np.ndarray], list[str], dict]:
    """Read a ``.steps.npz``: (arrays, phase names, meta)."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k not in ("phase_names", "meta")}
        return arrays, [str(p) for p in f["phase_names"]], json.loads(str(f["meta"]))


def flight_path(a: dict, hover_altitude: float) -> tuple[np.ndarray, np.ndarray]:
    """(p_y, altitude) of every step in the mission's frame: the altitude over the ground the
    vehicle was armed on, as the bridge measured it (PX4's local origin need not be on the
    ground: PX4 SIH's is up to 0.6 m off it); NaN up to the step that set that ground (its
    state was built before)."""
    ground_set = np.nan_to_num(a["ground_set"])
    armed = np.cumsum(ground_set) - ground_set > 0
    return (np.where(armed, a["x_raw"][:, 0], np.nan),
            np.where(armed, hover_altitude - a["x_raw"][:, 1], np.nan))


def _stats(values) -> dict:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(np.max(v))}


#: The window at the end of a hold over which its offset is averaged [s].
OFFSET_WINDOW_S = 1.0
#: The window at the end of a hold over which its mean error is judged [s].
MEAN_WINDOW_S = 10.0


def truth_path(a: dict) -> tuple[np.ndarray, np.ndarray]:
    """(p_y, altitude) of the ground truth at every step, in the mission's frame: lateral as
    the truth's frame has it (its origin is where the vehicle stood at boot, as the mocap's
    is), the altitude over the truth's own height at the step that set the ground (NaN
    before it, or everywhere without a truth)."""
    tp = a.get("truth_p")
    n = len(a["t"])
    if tp is None or "ground_set" not in a or not np.isfinite(tp).any():
        return np.full(n, np.nan), np.full(n, np.nan)
    # The newest truth sample of a step is up to one stream period old: carried to the step
    # by its velocity, as the state is.
    tp = tp + a["truth_v"] * np.nan_to_num(a["truth_age"])[:, None]
    ground = np.flatnonzero(np.nan_to_num(a["ground_set"]) == 1)
    z0 = tp[ground[0], 2] if ground.size else np.nan
    armed = np.arange(n) >= (ground[0] if ground.size else n)
    return np.where(armed, tp[:, 1], np.nan), np.where(armed, -(tp[:, 2] - z0), np.nan)


def hold_window_figures(t: np.ndarray, y: np.ndarray, alt: np.ndarray, idx: np.ndarray,
                        reference) -> dict | None:
    """The hold's figures on one position (truth or estimate): the mean of y - r over its last
    :data:`MEAN_WINDOW_S` (per axis, and its norm) and the rms of |y - r| over its second
    half (and per axis); None without a finite sample in either window."""
    ry, ralt = reference
    e = np.column_stack([y[idx] - ry, alt[idx] - ralt])
    ti = t[idx]
    last = (ti > ti[-1] - MEAN_WINDOW_S) & np.all(np.isfinite(e), axis=1)
    half = (ti >= ti[0] + (ti[-1] - ti[0]) / 2) & np.all(np.isfinite(e), axis=1)
    if not (last.any() and half.any()):
        return None
    mean = e[last].mean(axis=0)
    rms_axes = np.sqrt(np.mean(e[half] ** 2, axis=0))
    return {"mean_last_10s_m": mean.tolist(), "offset_last_10s_m": float(np.linalg.norm(mean)),
            "rms_second_half_m": float(np.sqrt(np.sum(rms_axes ** 2))),
            "rms_second_half_axes_m": rms_axes.tolist(), "samples": int(half.sum())}


def _holds(a: dict, mission, hover_altitude: float, curve) -> list[dict]:
    """Tracking error at the last mission step of each hold (``error_m``), and over its last
    :data:`OFFSET_WINDOW_S`: ``offset_m``, the norm of the mean of y - r there (the hold's
    offset, which APC makes zero, without the noise of one sample), and ``rms_m``, the rms
    of |y - r| there."""
    out = []
    est_y, est_alt = a["x_raw"][:, 0], hover_altitude - a["x_raw"][:, 1]
    true_y, true_alt = truth_path(a)
    for i, hold in enumerate(mission.holds):
        idx = np.flatnonzero(a["hold"] == i)
        if idx.size == 0:
            out.append({"reference": [hold.p_y, hold.altitude], "reached": False})
            continue
        j = idx[-1]
        r = hold.reference(hover_altitude)
        y = a["x_raw"][j, :2]
        window = idx[a["t"][idx] > a["t"][j] - OFFSET_WINDOW_S]
        e = a["x_raw"][window, :2] - r
        e = e[np.all(np.isfinite(e), axis=1)]          # steps without a state say nothing
        offset = rms = None
        if len(e):
            offset = float(np.linalg.norm(e.mean(axis=0)))
            rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
        out.append({"reference": [hold.p_y, hold.altitude], "reached": True,
                    "t": float(a["t"][j]), "error_m": float(np.linalg.norm(y - r)),
                    "offset_m": offset, "rms_m": rms,
                    "error_y_m": float(y[0] - r[0]), "error_altitude_m": float(r[1] - y[1]),
                    "position": [float(y[0]), float(hover_altitude - y[1])],
                    "distance_from_origin_m": float(np.linalg.norm(a["p_ned"][j])),
                    "throttle": float(a["sp_throttle"][j]),
                    "thrust_ratio": float(curve.ratio(a["sp_throttle"][j])),
                    "u": a["u"][j].tolist(), "r_f": a["r_f"][j].tolist(),
                    "d_hat_accel": (a["d_hat"][j, 2:4] / _period(a)).tolist(),
                    "estimate": hold_window_figures(a["t"], est_y, est_alt, idx,
                                                    (hold.p_y, hold.altitude)),
                    "truth": hold_window_figures(a["t"], true_y, true_alt, idx,
                                                 (hold.p_y, hold.altitude))})
    return out


def estimation_error(a: dict, hover_altitude: float) -> dict | None:
    """How far the state the controller saw lay from the ground truth over APC's steps:
    mean, rms and the extreme of (state - truth) per axis, position (p_y, altitude) and
    velocity (v_y, v_z; the truth's in NED, quantised to 1 cm/s). None without a truth."""
    ty, talt = truth_path(a)
    apc = (a["apc"] == 1) & np.isfinite(ty)
    if not apc.any():
        return None
    e = np.column_stack([a["x"][apc, 0] - ty[apc],
                         (hover_altitude - a["x"][apc, 1]) - talt[apc],
                         a["x"][apc, 2] - a["truth_v"][apc, 1],
                         a["x"][apc, 3] - a["truth_v"][apc, 2]])
    e = e[np.all(np.isfinite(e), axis=1)]
    return {"axes": ["p_y", "altitude", "v_y", "v_z"], "steps": int(len(e)),
            "mean": e.mean(axis=0).tolist(), "rms": np.sqrt(np.mean(e ** 2, axis=0)).tolist(),
            "p0.5": np.percentile(e, 0.5, axis=0).tolist(),
            "p99.5": np.percentile(e, 99.5, axis=0).tolist(),
            "max_abs": np.abs(e).max(axis=0).tolist()} if len(e) else None


def _period(a: dict) -> float:
    """The step period of a log (median of the bridge-time differences)."""
    dt = np.diff(a["t"])
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else 1.0 / 30.0


def _violation(a: dict, art) -> float:
    m = a["stepped"] == 1
    if not m.any():
        return 0.0
    x, u = a["x"][m], a["u"][m]
    vx = x @ art.X.A.T - art.X.b
    vu = u @ art.U.A.T - art.U.b
    return float(max(0.0, np.nanmax(vx), np.nanmax(vu)))


def _max_excess(values) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(max(0.0, v.max())) if v.size else 0.0


def disturbance_envelope(a: dict, art) -> dict:
    """How far the disturbance the vehicle showed lay outside the certified D_1.

    The certificate (recursive feasibility of P_N, Assumption 7) holds for every disturbance
    in D_1. Over each pair of consecutive APC steps the disturbance that the model (1) needs,
    ``d(k)`` with ``B_d d(k) = x(k+1) - A x(k) - B u(k)`` (least squares; ``x`` the state the
    controller saw, so an estimator's corrections count), is checked against D_1's rows
    ``H d <= h``. Its *scale* is ``max_i H_i d / h_i``: 1 on D_1's boundary, the factor by
    which D_1 would have to grow to contain it.

    Returns
    -------
    dict
        ``steps`` (pairs checked), ``outside`` (pairs with scale > 1), ``scale`` (p50, p99,
        max), ``unmatched_max`` (the largest residual component that B_d cannot produce; 0
        when B_d is invertible) and ``rows``: each row of D_1 that was ever exceeded, as
        text, with its count of steps outside and its largest scale, most often first.
    """
    s = (a["stepped"] == 1) & (a["apc"] == 1)
    pair = s[:-1] & s[1:] & (np.diff(a["k"]) == 1) & (a["reset"][1:] != 1)
    w = (a["x"][1:] - a["x"][:-1] @ art.A.T - a["u"][:-1] @ art.B.T)[pair]
    w = w[np.all(np.isfinite(w), axis=1)]
    H, h = art.D1.A, art.D1.b                     # a C-set: h > 0 (the origin is interior)
    d = np.linalg.lstsq(art.Bd, w.T, rcond=None)[0].T if w.size else np.zeros((0, art.nd))
    ratio = d @ H.T / h
    scale = ratio.max(axis=1) if w.size else np.zeros(0)
    names = art.signals.disturbances
    rows = [{"row": _row_text(H[i], h[i], names), "outside": int(n),
             "scale_max": float(ratio[:, i].max())}
            for i, n in enumerate((ratio > 1.0).sum(axis=0)) if n]
    return {"steps": int(len(w)), "outside": int((scale > 1.0).sum()), "scale": _stats(scale),
            "unmatched_max": float(np.abs(w - d @ art.Bd.T).max()) if w.size else 0.0,
            "rows": sorted(rows, key=lambda r: -r["outside"])}


def _row_text(coef: np.ndarray, bound: float, names) -> str:
    """One row of a polytope as ``d_p_y - 0.01667 d_v_y <= 5e-05``."""
    text = ""
    for c, name in zip(coef, names):
        if abs(c) > 1e-12:
            sign = ("-" if c < 0 else "") if not text else (" - " if c < 0 else " + ")
            text += f"{sign}{'' if abs(c) == 1 else f'{abs(c):.4g} '}{name}"
    return f"{text} <= {bound:.4g}"


def summarize(a: dict, art, mission, curve, run: dict) -> dict:
    """The summary JSON of a flight.

    Parameters
    ----------
    a : dict
        :meth:`StepLog.arrays`.
    art : Artifact
        The design (constraint sets, hover altitude).
    mission : Mission
        The mission flown.
    curve : ThrustCurve
        The thrust curve (relative thrust of the reported throttles).
    run : dict
        Run-level facts: overruns, failsafes, result, link statistics, ...

    Returns
    -------
    dict
        ``mission, steps, period_ms, overruns, modules_us, fallback_steps, failsafes,
        tracking_error_end_of_each_hold, max_constraint_violation, saturated_steps,
        max_input_excess, disturbance_outside_d1`` and the run facts. ``saturated_steps``
        counts the controller steps whose input was saturated to U, ``max_input_excess`` is
        the largest distance by which an unsaturated input lay outside U (0 when it never
        left U); the inputs flown are the saturated ones, so ``max_constraint_violation`` is
        about X alone unless an input left U after all. ``disturbance_outside_d1`` is
        :func:`disturbance_envelope`.
    """
    hover = art.extra.get("vehicle", {}).get("hover_altitude", 0.0)
    stepped = a["stepped"] == 1
    streaming = a["phase"] > 0
    period_ms = np.diff(a["wall"][streaming]) * 1e3 if streaming.sum() > 1 else []
    modules = {m: _stats(a[f"t_{m}_us"][stepped]) for m in MODULES}
    return {"mission": mission.name, "steps": int(len(a["k"])),
            "controller_steps": int(stepped.sum()), "period_ms": _stats(period_ms),
            "overruns": int(run.get("overruns", 0)), "modules_us": modules,
            "fallback_steps": int(np.nansum(a["fallback"][stepped])),
            "failsafes": run.get("failsafes", []),
            "tracking_error_end_of_each_hold": _holds(a, mission, hover, curve),
            "max_constraint_violation": _violation(a, art),
            "saturated_steps": int(np.nansum(a["saturated"][stepped])),
            "max_input_excess": _max_excess(a["input_excess"][stepped]),
            "disturbance_outside_d1": disturbance_envelope(a, art),
            "estimation_error": estimation_error(a, hover),
            **{k: v for k, v in run.items() if k not in ("overruns", "failsafes")}}
