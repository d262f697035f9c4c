"""Motion capture: the pose of the vehicle from a lab's system, or from PX4 SIH's ground truth.

The paper's rig: a motion-capture system sees the vehicle, a companion computer forwards the
pose to the flight controller (PX4's EKF2 fuses it as external vision instead of GPS) and runs
the controller on it. ``apc bridge --mocap SOURCE`` makes the bridge that companion computer:

- every pose is forwarded to the autopilot on the bridge's own link as MAVLink ``ODOMETRY``
  (:func:`odometry_message`), at the rate the source delivers (capped by ``rate``), stamped with
  its capture time on the bridge's monotonic clock (the bridge answers PX4's TIMESYNC, so PX4
  can convert the stamp; before its time sync has converged PX4 stamps on receipt);
- the bridge can take its state from the same poses (``--state mocap``, the default with a
  mocap source; :mod:`.state`).

``SOURCE`` is ``KIND[:key=value,key=value...]`` (:class:`MocapSpec`):

- ``sih``: PX4 SIH's ground truth, which PX4 streams as ``HIL_STATE_QUATERNION`` when asked for
  (:class:`GroundTruth`), turned into what a lab's system would deliver
  (:class:`SimulatedMocap`): ``rate`` [Hz, default 100], white position ``noise`` [m, default
  0.0005], ``latency`` [s, default 0.005], ``dropout`` (probability that a frame is lost,
  default 0) and ``seed`` (of the noise and the dropouts, default 0). The truth's position
  arrives as integers (latitude and longitude in 1e-7°: 1.11 cm north, 0.75 cm east at SIH's
  latitude; altitude in mm): against the float ground truth of the same flight's ULog its
  lateral error is 2.6-3.1 mm rms, which is larger than the default noise and sets the rig's
  real measurement noise (docs/sitl.md).
- ``vicon``, ``optitrack``, ``qualisys``, ``vrpn``, ``nokov``, ``fzmotion``: a real system
  through the ``motioncapture`` package (libmotioncapture's Python binding;
  :class:`LabMocap`): ``host`` (the system's address), ``body`` (the rigid body's name,
  required) and ``frame``, the system's world frame: ``nwu`` (x forward, y left, z up, the
  usual z-up calibration; default), ``enu`` or ``ned``; bodies are taken as
  forward-left-up in ``nwu``/``enu`` and forward-right-down in ``ned``.

Every source takes ``rate`` and ``origin=LAT/LON/ALT`` (degrees, degrees, metres): the global
position the mocap frame's origin is given to the autopilot (SET_GPS_GLOBAL_ORIGIN), which
PX4 needs to arm and to run its failsafes without GPS; ``sih`` defaults to SIH's own home.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from firmware_bridge.conventions import EARTH_RADIUS, local_from_geodetic

__all__ = ["MocapSpec", "Pose", "TruthSample", "GroundTruth", "SimulatedMocap", "LabMocap",
           "TiltCorrection", "make_mocap", "odometry_message", "lab_pose_to_ned", "LAB_KINDS",
           "EARTH_RADIUS"]

#: The motion-capture systems of the ``motioncapture`` package.
LAB_KINDS = ("vicon", "optitrack", "qualisys", "vrpn", "nokov", "fzmotion")
_FRAMES = ("nwu", "enu", "ned")
_SIH_DEFAULTS = {"rate": 100.0, "noise": 0.0005, "latency": 0.005, "dropout": 0.0, "seed": 0}
_LAB_DEFAULTS = {"rate": 100.0, "host": "localhost", "frame": "nwu", "noise": 0.0005}
#: PX4 SIH's ground truth position quantum per NED axis [m]: 1e-7° of latitude and of
#: longitude (at SIH's default home, 47.4° N) and 1 mm of altitude.
SIH_QUANTUM = (1.112e-2, 0.752e-2, 1e-3)
_HIL = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION


@dataclass(frozen=True)
class MocapSpec:
    """A parsed ``--mocap`` source (see the module doc).

    Attributes
    ----------
    kind : str
        ``sih`` or one of :data:`LAB_KINDS`.
    rate : float
        Most poses forwarded per second [Hz].
    noise, latency, dropout : float
        ``sih`` only: position noise [m], delay [s], probability of a lost frame.
    seed : int
        ``sih`` only: seed of the noise and the dropouts.
    host, body, frame : str
        Lab systems only. (Lab systems take ``noise`` too: their position noise [m], which
        the state filter assumes.)
    origin : tuple of float or None
        (lat [deg], lon [deg], alt [m]) of the mocap frame's origin, for the autopilot.
    """

    kind: str
    rate: float = 100.0
    noise: float = 0.0
    latency: float = 0.0
    dropout: float = 0.0
    seed: int = 0
    host: str = "localhost"
    body: str = ""
    frame: str = "ned"
    origin: tuple | None = None

    @classmethod
    def parse(cls, text: str) -> "MocapSpec":
        """Parse ``KIND[:key=value,...]``; ValueError with the offending part otherwise."""
        kind, _, rest = str(text).strip().partition(":")
        if kind != "sih" and kind not in LAB_KINDS:
            raise ValueError(f"--mocap {text!r}: unknown source {kind!r} (want sih or one of "
                             f"{', '.join(LAB_KINDS)})")
        values = dict(_SIH_DEFAULTS if kind == "sih" else _LAB_DEFAULTS)
        allowed = set(values) | {"origin"} | (set() if kind == "sih" else {"body"})
        for item in filter(None, (s.strip() for s in rest.split(","))):
            key, sep, value = item.partition("=")
            if not sep or key not in allowed:
                raise ValueError(f"--mocap {text!r}: {item!r} is not one of "
                                 f"{', '.join(sorted(k + '=' for k in allowed))}")
            values[key] = value
        return cls(kind, **_typed(text, kind, values))

    def position_noise(self) -> tuple[float, float, float]:
        """The poses' position noise per NED axis [m], for the state filter: a lab system's
        ``noise`` (default 0.5 mm); for ``sih`` the truth's quantisation (a uniform error of
        one quantum, :data:`SIH_QUANTUM` / √12) and the added ``noise`` together."""
        if self.kind != "sih":
            return (max(self.noise, 1e-4),) * 3
        return tuple(math.hypot(q / math.sqrt(12.0), self.noise) for q in SIH_QUANTUM)

    def describe(self) -> str:
        """One line for logs and summaries."""
        if self.kind == "sih":
            return (f"sih (rate {self.rate:g} Hz, noise {self.noise:g} m, latency "
                    f"{self.latency:g} s, dropout {self.dropout:g}, seed {self.seed})")
        return f"{self.kind} at {self.host}, body {self.body!r}, frame {self.frame}"


def _typed(text: str, kind: str, v: dict) -> dict:
    """The values of a spec, converted and range-checked."""
    def number(key, lo, hi, integer=False):
        try:
            x = int(v[key]) if integer else float(v[key])
        except (TypeError, ValueError):
            raise ValueError(f"--mocap {text!r}: {key}={v[key]!r} is not a number") from None
        if not (math.isfinite(x) and lo <= x <= hi):
            raise ValueError(f"--mocap {text!r}: {key}={x:g} is outside [{lo:g}, {hi:g}]")
        return x

    out = {"rate": number("rate", 1.0, 1000.0)}
    if kind == "sih":
        out.update(noise=number("noise", 0.0, 1.0), latency=number("latency", 0.0, 0.5),
                   dropout=number("dropout", 0.0, 0.99), seed=number("seed", 0, 2**32 - 1, True),
                   frame="ned")
    else:
        if not v.get("body"):
            raise ValueError(f"--mocap {text!r}: body=NAME is required (the rigid body to track)")
        if v["frame"] not in _FRAMES:
            raise ValueError(f"--mocap {text!r}: frame={v['frame']!r} is not one of "
                             f"{', '.join(_FRAMES)}")
        out.update(host=str(v["host"]), body=str(v["body"]), frame=str(v["frame"]),
                   noise=number("noise", 0.0, 1.0))
    if "origin" in v:
        parts = str(v["origin"]).split("/")
        try:
            lat, lon, alt = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"--mocap {text!r}: origin={v['origin']!r} is not LAT/LON/ALT") \
                from None
        if not (abs(lat) <= 90 and abs(lon) <= 180 and math.isfinite(alt)):
            raise ValueError(f"--mocap {text!r}: origin={v['origin']!r} is not a position on "
                             "Earth (|lat| <= 90, |lon| <= 180)")
        out["origin"] = (lat, lon, alt)
    return out


@dataclass(frozen=True)
class Pose:
    """One frame of the mocap: where the vehicle was at ``t``.

    Attributes
    ----------
    t : float
        Capture time on the bridge's monotonic clock (``time.monotonic``) [s].
    p : numpy.ndarray
        Position in the mocap frame, NED [m].
    q : numpy.ndarray
        Attitude (w, x, y, z): body forward-right-down to the mocap frame (NED).
    """

    t: float
    p: np.ndarray
    q: np.ndarray

    @property
    def euler(self) -> np.ndarray:
        """(roll, pitch, yaw) [rad] of ``q``."""
        w, x, y, z = self.q
        return Rotation.from_quat([x, y, z, w]).as_euler("ZYX")[::-1]


@dataclass(frozen=True)
class TruthSample:
    """SIH's ground truth at bridge time ``t`` [s]: position and velocity (NED, about the
    truth's reference point) and attitude (w, x, y, z)."""

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray


class GroundTruth:
    """PX4 SIH's ground truth from ``HIL_STATE_QUATERNION``, in a local NED frame.

    The message has no usable time (``time_usec`` reads 0 on PX4 SIH), so every sample is
    stamped on receipt (bridge time). Latitude and longitude (1e-7°) are projected about a
    reference point by the local tangent plane PX4 uses; at metres from it the projection
    error is far below the quantisation.

    Parameters
    ----------
    reference : tuple of float, optional
        (lat [deg], lon [deg], alt [m]) of the frame's origin; default: the first sample.
    """

    messages = {_HIL: 100.0}
    """The messages (id: rate [Hz]) to ask the autopilot for."""

    def __init__(self, reference: tuple | None = None):
        self.reference = reference
        self.latest: TruthSample | None = None
        self.count = 0

    def feed(self, msg, t: float) -> TruthSample | None:
        """Take one HIL_STATE_QUATERNION received at bridge time ``t``; the sample, or None
        for a message that is not finite."""
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        q = np.array(msg.attitude_quaternion, float)
        if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5):
            return None
        if self.reference is None:
            self.reference = (lat, lon, alt)
        p = np.array(local_from_geodetic(lat, lon, alt, self.reference))
        v = np.array([msg.vx, msg.vy, msg.vz], float) * 0.01
        self.latest = TruthSample(t, p, v, q / np.linalg.norm(q))
        self.count += 1
        return self.latest


#: Frames a simulated lab system may catch up after samples arrived late (:class:`SimulatedMocap`).
BURST_FRAMES = 5


class SimulatedMocap:
    """What a lab's system would deliver, made from the ground truth: decimated to ``rate``,
    delayed by ``latency``, with white position noise and lost frames (:class:`MocapSpec`).

    Parameters
    ----------
    spec : MocapSpec
        A ``sih`` spec.
    truth : GroundTruth
        The truth it is fed from (:meth:`frame` is called with each new sample).
    """

    def __init__(self, spec: MocapSpec, truth: GroundTruth):
        self.spec, self.truth = spec, truth
        self._rng = np.random.default_rng(spec.seed)
        self._queue: collections.deque = collections.deque()
        self._due = -math.inf                            # when the next frame is due
        self.frames = self.dropped = 0
        self.error: str | None = None

    @property
    def origin(self) -> tuple | None:
        """The global position of the frame's origin (the spec's, else the truth's)."""
        return self.spec.origin or self.truth.reference

    def frame(self, sample: TruthSample, wall: float) -> None:
        """One truth sample received at monotonic time ``wall``: maybe a frame, released
        ``latency`` s later."""
        period = 1.0 / self.spec.rate
        self._due = wall if self._due == -math.inf else self._due
        if wall < self._due - 0.002:
            return
        # The next frame is due one period after this one's slot, not after its receipt: a
        # burst of samples delayed by the host's scheduling keeps the lab's rate (a catch-up
        # of at most BURST_FRAMES frames).
        self._due = max(self._due, wall - BURST_FRAMES * period) + period
        if self.spec.dropout and self._rng.random() < self.spec.dropout:
            self.dropped += 1
            return
        p = sample.p + self._rng.normal(0.0, self.spec.noise, 3) if self.spec.noise else sample.p
        self._queue.append(Pose(wall, p, sample.q))

    def poll(self, wall: float) -> list[Pose]:
        """The frames whose latency has passed by monotonic time ``wall``."""
        out = []
        while self._queue and self._queue[0].t + self.spec.latency <= wall:
            out.append(self._queue.popleft())
        self.frames += len(out)
        return out

    def close(self) -> None:
        """Nothing to release."""


#: Rotations from a lab system's world frame to NED, and from its body axes to FRD.
_TO_NED = {"ned": np.eye(3), "nwu": np.diag([1.0, -1.0, -1.0]),
           "enu": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])}
_BODY_TO_FRD = {"ned": np.eye(3), "nwu": np.diag([1.0, -1.0, -1.0]),
                "enu": np.diag([1.0, -1.0, -1.0])}


def lab_pose_to_ned(frame: str, position, quaternion_wxyz) -> tuple[np.ndarray, np.ndarray]:
    """A lab system's position and body attitude (in its world ``frame``) as NED position
    and body-FRD-to-NED quaternion (w, x, y, z)."""
    M, D = _TO_NED[frame], _BODY_TO_FRD[frame]
    w, x, y, z = (float(c) for c in quaternion_wxyz)
    R = M @ Rotation.from_quat([x, y, z, w]).as_matrix() @ D.T
    qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()
    return M @ np.asarray(position, float), np.array([qw, qx, qy, qz])


class LabMocap:
    """A real motion-capture system through the ``motioncapture`` package, read in a child
    process.

    The package is C++ (libmotioncapture): some systems block while they connect, and a reader
    still blocked in ``waitForNextFrame`` when the interpreter exits aborts the whole process
    (VRPN: "terminate called without an active exception", exit 134). So the reader runs in a
    process of its own (:func:`_read_frames`), which sends each frame of the rigid body
    ``spec.body``, stamped on the monotonic clock (common to both processes), through a pipe;
    :meth:`close` terminates it, whatever state it is in. ``error`` says why there are no
    frames (the package is missing, the connection failed, the body is not in the frames).

    Parameters
    ----------
    spec : MocapSpec
        A lab spec.
    connect : str, optional
        ``"module:function"`` of a ``connect(kind, config)`` returning an object with
        ``waitForNextFrame()`` and ``rigidBodies``; default ``motioncapture.connect``.
    """

    def __init__(self, spec: MocapSpec, connect: str | None = None):
        import multiprocessing
        self.spec = spec
        self.truth = None
        self.frames = self.dropped = 0
        self.error: str | None = None
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_read_frames, args=(spec, connect, child),
                                 name="mocap", daemon=True)
        self._proc.start()
        child.close()

    @property
    def origin(self) -> tuple | None:
        """The spec's origin (None: not given)."""
        return self.spec.origin

    def frame(self, sample, wall: float) -> None:
        """Lab systems are not fed from a ground truth."""

    def poll(self, wall: float) -> list[Pose]:
        """The frames received since the last poll (at most ``rate`` per second kept)."""
        out: list[Pose] = []
        try:
            while self._conn.poll():
                kind, *item = self._conn.recv()
                if kind == "error":
                    self.error = item[0]
                    continue
                t, p, q = item
                if out and t - out[-1].t < 1.0 / self.spec.rate - 0.002:
                    continue
                out.append(Pose(t, np.asarray(p, float), np.asarray(q, float)))
        except (EOFError, OSError):
            if self.error is None and not self._proc.is_alive():
                self.error = f"{self.spec.kind} at {self.spec.host}: the reader stopped"
        self.frames += len(out)
        return out

    def close(self) -> None:
        """Stop the reader process (terminated, then killed; bounded waits)."""
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=1.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=1.0)
        self._conn.close()


def _read_frames(spec: MocapSpec, connect: str | None, conn) -> None:
    """The reader process of :class:`LabMocap`: frames of ``spec.body`` into ``conn``."""
    try:
        if connect is None:
            try:
                import motioncapture
            except ImportError as exc:
                conn.send(("error", f"the motioncapture package is not installed ({exc}); "
                                    "pip install motioncapture (see docs/sitl.md)"))
                return
            connect_fn = motioncapture.connect
        else:
            import importlib
            module, _, name = connect.partition(":")
            connect_fn = getattr(importlib.import_module(module), name)
        mc = connect_fn(spec.kind, {"hostname": spec.host})
        missing = 0
        while True:
            mc.waitForNextFrame()
            wall = time.monotonic()
            bodies = mc.rigidBodies
            body = bodies.get(spec.body)
            if body is None:
                missing += 1
                if missing == 100:
                    conn.send(("error", f"{spec.kind} at {spec.host}: no rigid body "
                                        f"{spec.body!r} in 100 frames (bodies: "
                                        f"{sorted(bodies) or 'none'})"))
                continue
            rot = body.rotation
            p, q = lab_pose_to_ned(spec.frame, body.position, (rot.w, rot.x, rot.y, rot.z))
            if np.all(np.isfinite(p)) and np.all(np.isfinite(q)):
                conn.send(("pose", wall, p.tolist(), q.tolist()))
    except (BrokenPipeError, EOFError):
        return                                      # the bridge has gone
    except Exception as exc:                        # the binding raises RuntimeError and more
        try:
            conn.send(("error", f"{spec.kind} at {spec.host}: {exc}"))
        except OSError:
            pass


def make_mocap(spec: MocapSpec, truth: GroundTruth | None = None):
    """The source of ``spec``: :class:`SimulatedMocap` over ``truth`` for ``sih`` (a new
    :class:`GroundTruth` about ``spec.origin`` if none is given), else :class:`LabMocap`."""
    if spec.kind == "sih":
        return SimulatedMocap(spec, truth or GroundTruth(spec.origin))
    return LabMocap(spec)


def odometry_message(mav, pose: Pose, reset_counter: int = 0):
    """``ODOMETRY`` for PX4's EKF2 (external vision): position and attitude in the mocap frame
    as MAV_FRAME_LOCAL_NED (its x axis is taken as north: with EKF2_MAG_TYPE none and the
    mocap's yaw fused, the lab's frame is the vehicle's; PX4 SIH's truth is NED; a
    MAV_FRAME_LOCAL_FRD pose leaves EKF2's heading unaligned and PX4 never ready), no velocity
    (a mocap measures none; NaN), covariances unknown (NaN: EKF2 uses EKF2_EVP_NOISE and
    EKF2_EVA_NOISE), estimator type VISION, stamped with the capture time [µs]."""
    nan = float("nan")
    return mav.odometry_encode(
        int(pose.t * 1e6), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        float(pose.p[0]), float(pose.p[1]), float(pose.p[2]), [float(c) for c in pose.q],
        nan, nan, nan, nan, nan, nan, [nan] * 21, [nan] * 21, reset_counter & 0xFF,
        mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)


class TiltCorrection:
    """The autopilot's attitude-estimation error, measured by the mocap, taken out of the
    setpoints.

    PX4 flies its *estimated* attitude, and EKF2's roll on PX4 SIH is off the truth by
    0.015 rad rms, mostly below 0.2 Hz: a lateral push of g times that, which the disturbance
    observer can only follow. A mocap sees the true attitude, so the bridge adds the error
    ``est - true`` (low-passed with time constant ``tau``, clipped to ``limit``) to the roll
    and pitch it sends: the vehicle's true attitude then follows the certified input. The
    design's attitude states stay those of the input (the command in the true frame).

    Parameters
    ----------
    tau : float
        Time constant of the low-pass [s].
    limit : float
        Largest correction [rad].
    """

    def __init__(self, tau: float = 0.3, limit: float = 0.05):
        self.tau, self.limit = float(tau), float(limit)
        self._err: np.ndarray | None = None
        self._t: float | None = None

    def update(self, est_roll: float, est_pitch: float, pose: Pose, t: float) -> None:
        """One comparison at monotonic time ``t``: the autopilot's newest roll and pitch
        against the newest pose's."""
        true_roll, true_pitch, _ = pose.euler
        err = np.array([_wrap(est_roll - true_roll), _wrap(est_pitch - true_pitch)])
        if not np.all(np.isfinite(err)):
            return
        if self._err is None or self._t is None:
            self._err = err
        else:
            a = min(1.0, max(0.0, t - self._t) / self.tau)
            self._err = self._err + a * (err - self._err)
        self._t = t

    @property
    def offset(self) -> np.ndarray:
        """(roll, pitch) [rad] to add to the setpoint (0 before the first comparison)."""
        if self._err is None:
            return np.zeros(2)
        return np.clip(self._err, -self.limit, self.limit)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi
