"""A mocked PX4 vehicle: speaks MAVLink 2 over UDP like PX4 SITL and flies :mod:`.physics`.

The mock is the embedded default peer of the bridge. It binds ``127.0.0.1:14580`` and sends to
``127.0.0.1:14540`` (PX4 SITL's offboard ports; both configurable, loopback only), and also
replies to whoever sends it valid MAVLink. It is system 1, component 1 (AUTOPILOT1), reports
PX4's custom-mode encoding and behaves like PX4 where the bridge can see it:

- HEARTBEAT, SYS_STATUS (with ``MAV_SYS_STATUS_PREARM_CHECK`` healthy once ready),
  EXTENDED_SYS_STATE and, once ready, HOME_POSITION at 1 Hz, CURRENT_MODE at 2 Hz and at once
  on a mode change, LOCAL_POSITION_NED at 30 Hz, ATTITUDE at 100 Hz; rates change with
  ``MAV_CMD_SET_MESSAGE_INTERVAL``, MAV_CMD_REQUEST_MESSAGE sends one now.
- A COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to it (PX4's result codes:
  refused transitions are ``TEMPORARILY_REJECTED``, malformed requests ``DENIED``, unknown
  commands ``UNSUPPORTED``). A NaN in a parameter the command does not need means "unused"
  (MAVLink allows it, MAVSDK sends it, PX4 accepts it); a NaN in one it needs, or an infinity
  anywhere, is ``DENIED`` (:data:`.receiving._NEEDED_PARAMS`).
- OFFBOARD needs a setpoint (SET_ATTITUDE_TARGET) within the last ``offboard_loss_s`` (1 s),
  as PX4 SIH does (it accepted OFFBOARD right after MAVSDK's first setpoint); in OFFBOARD
  and armed the setpoint's attitude (quaternion) and throttle drive the attitude loop and the
  thrust curve. Offboard loss (no setpoint for 1 s) holds position (AUTO.LOITER), then lands
  (AUTO.LAND, 0.5 m/s) 2 s later and disarms on the ground.
- Disarming in the air is refused unless forced (param2 = 21196).

Time is simulated. In the default real-time mode simulated time runs ``speed_factor`` times
wall-clock time (like ``PX4_SIM_SPEED_FACTOR``). In ``lockstep`` mode simulated time advances
by exactly ``lockstep_dt`` (1/30 s) per valid SET_ATTITUDE_TARGET received, after which the
messages due in that interval are sent at once (LOCAL_POSITION_NED at least once per step);
while no setpoint arrives, the mock announces itself (HEARTBEAT and state) once per wall-clock
second so a client can find it. Commands are handled immediately in both modes.

Example::

    python -m firmware_bridge.mock.vehicle --wind large --lockstep --record run.npz
"""


from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import select
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import development as mavlink  # common + CURRENT_MODE

from firmware_bridge.conventions import (
    Mode,
    enable_signing,
)
from firmware_bridge.mock.autopilot import TIME_EPS, AutopilotModes
from firmware_bridge.mock.config import MockConfig, parse_address
from firmware_bridge.mock.physics import (
    WIND_LEVELS,
    Quadrotor,
    Sensor,
)
from firmware_bridge.mock.receiving import Receiving
from firmware_bridge.mock.sending import Sending
from firmware_bridge.mock.udp import Stream, UdpLink, interval

__all__ = [
    "MockConfig",
    "MockVehicle",
    "parse_address",
    "add_parsers",
    "cmd_mock_vehicle",
    "main",
]


#: Most simulated time [s] integrated in one pass of the real-time loop.
_MAX_SIM_STEP = 0.25
#: Wall-clock lag [s] beyond which the real-time clock stops catching up.
_MAX_LAG_S = 1.0


#: CURRENT_MODE's rate [Hz] besides the report at once on a change: PX4 SIH sends it with each
#: publication of its vehicle status, about twice a second, whatever rate is asked.
CURRENT_MODE_HZ = 2.0


# -- the vehicle --------------------------------------------------------------------------------

class MockVehicle(AutopilotModes, Receiving, Sending):
    """The mocked PX4 vehicle: MAVLink endpoint, autopilot state machine and physics.

    Parameters
    ----------
    config : MockConfig
        Configuration; the socket is bound at construction.

    Notes
    -----
    Use it from a test in a thread::

        vehicle = MockVehicle(MockConfig(listen=("127.0.0.1", 0), target=client_addr))
        stop = threading.Event()
        threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True).start()
        ...
        stop.set(); vehicle.close()

    or drive it by hand with :meth:`poll` (handle pending datagrams) and :meth:`step`
    (advance simulated time). All public methods are thread-safe.
    """

    def __init__(self, config: MockConfig | None = None):
        self.config = cfg = config or MockConfig()
        self.quad = Quadrotor(cfg.vehicle_params(), cfg.disturbance(), cfg.initial_position,
                              cfg.physics_dt)
        self.sensor = Sensor(cfg.noise_pos_std, cfg.noise_vel_std, cfg.noise_att_std, cfg.seed)
        self._lock = threading.RLock()
        self._link = UdpLink(cfg.listen, cfg.target, cfg.reply_to_sender)
        self.mav = mavlink.MAVLink(self._link, srcSystem=cfg.system_id,
                                   srcComponent=cfg.component_id)
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            enable_signing(self.mav, cfg.signing_key)
        self.stats = dict(datagrams=0, messages=0, garbage=0, rejected_signature=0, ignored=0,
                          setpoints=0, invalid_setpoints=0, commands=0, handler_errors=0)
        status = interval(cfg.status_rate_hz)
        self._streams = {s.msg_id: s for s in (
            Stream(mavlink.MAVLINK_MSG_ID_HEARTBEAT, status),
            Stream(mavlink.MAVLINK_MSG_ID_SYS_STATUS, status),
            Stream(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, status),
            Stream(mavlink.MAVLINK_MSG_ID_HOME_POSITION, status),
            Stream(mavlink.MAVLINK_MSG_ID_CURRENT_MODE, interval(CURRENT_MODE_HZ)),
            Stream(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval(cfg.position_rate_hz)),
            Stream(mavlink.MAVLINK_MSG_ID_ATTITUDE, interval(cfg.attitude_rate_hz)),
            Stream(mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, None),     # off until asked
        )}
        self._senders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._send_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._send_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._send_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._send_home_position,
            mavlink.MAVLINK_MSG_ID_CURRENT_MODE: self._send_current_mode,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._send_local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._send_attitude,
            mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: self._send_ground_truth,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._send_autopilot_version,
        }
        # autopilot state
        self.mode = Mode.AUTO_LOITER                  # PX4 SIH boots in HOLD (AUTO.LOITER)
        self.armed = False
        self.failsafe = False
        self._failsafe_since = 0.0
        self._hold_target = self.quad.p.copy()
        self._hold_yaw = 0.0
        self._landed_timer = 1.0 if self.quad.contact else 0.0
        self.landed = self.quad.contact
        self._taken_off = False
        # offboard setpoint stream
        self._sp_att = np.zeros(3)
        self._sp_throttle = 0.0
        self._sp_last: float | None = None
        self._sp_wall_last = -math.inf
        # clocks and recording
        self._wall0 = time.monotonic()
        self._sim0 = 0.0
        self._closed = False
        self._record: list[tuple] = []
        self._next_record = 0.0

    # -- public API ---------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) of the mock."""
        return self._link.sock.getsockname()

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.quad.t

    @property
    def ready(self) -> bool:
        """True once the prearm checks pass."""
        return self.t >= self.config.ready_after_s - TIME_EPS

    def snapshot(self) -> dict:
        """A consistent copy of the ground truth and the autopilot state."""
        with self._lock:
            q = self.quad
            return dict(t=q.t, p=q.p.copy(), v=q.v.copy(), att=q.att.copy(), throttle=q.throttle,
                        a_dist=q.disturbance_acceleration(), mode=self.mode.name,
                        custom_mode=self.mode.custom_mode, armed=self.armed, landed=self.landed,
                        contact=q.contact, failsafe=self.failsafe, last_setpoint=self._sp_last,
                        stats=dict(self.stats, sent=self._link.sent))

    def poll(self, timeout: float = 0.0) -> int:
        """Handle the datagrams that are pending, waiting up to ``timeout`` s for the first.

        Returns
        -------
        int
            Number of datagrams handled.
        """
        if self._closed:
            return 0
        try:
            readable, _, _ = select.select([self._link.sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return 0
        if not readable:
            return 0
        handled = 0
        while handled < 256:
            try:
                data, addr = self._link.sock.recvfrom(65535)
            except OSError:                               # none left (or the socket closed)
                break
            with self._lock:
                if not self.config.lockstep:
                    self._advance_to(self._sim_now())
                self._on_datagram(data, addr)
            handled += 1
        return handled

    def step(self, dt: float | None = None) -> None:
        """Advance simulated time by ``dt`` (default ``lockstep_dt``), sending what falls due.

        In lockstep LOCAL_POSITION_NED is sent at least once per step (unless its rate was
        set below the step rate or it is disabled).
        """
        dt = self.config.lockstep_dt if dt is None else float(dt)
        with self._lock:
            t_end = self.t + dt
            sent = self._advance_to(t_end)
            lpn = self._streams[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED]
            if (lpn.msg_id not in sent and lpn.interval is not None
                    and lpn.interval <= dt + TIME_EPS):
                self._send_local_position()
                lpn.next_due = self.t + lpn.interval

    def serve_forever(self, stop_event: threading.Event | None = None,
                      duration: float | None = None) -> None:
        """Run until ``stop_event`` is set (or ``duration`` wall-clock seconds have passed).

        Parameters
        ----------
        stop_event : threading.Event, optional
            Set it from another thread (or a signal handler) to stop; it is looked at every
            50 ms at most (each socket wait and each catch-up of the clock is that short).
        duration : float, optional
            Stop after this many wall-clock seconds.
        """
        stop_event = stop_event or threading.Event()
        start = time.monotonic()
        with self._lock:
            self._wall0, self._sim0 = start, self.t
        last_announce = -math.inf
        while not stop_event.is_set() and not self._closed:
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if self.config.lockstep:
                if now - self._sp_wall_last >= 1.0 and now - last_announce >= 1.0:
                    with self._lock:
                        self._announce()
                    last_announce = now
                self.poll(0.05)
            else:
                with self._lock:
                    # Behind by more than _MAX_SIM_STEP: catch up in chunks for at most
                    # 50 ms of wall time per pass, so the socket is still polled and
                    # --duration and the stop event are honoured. More than _MAX_LAG_S of
                    # wall time behind (a speed factor beyond what the machine integrates),
                    # the clock gives up catching up and goes on from the present state.
                    target = self._sim_now()
                    if target - self.t <= _MAX_SIM_STEP:
                        self._advance_to(target)
                        wait = (self._next_due() - self.t) / self.config.speed_factor
                    else:
                        budget = time.monotonic() + 0.05
                        while self.t < target - TIME_EPS and time.monotonic() < budget:
                            self._advance_to(min(target, self.t + _MAX_SIM_STEP))
                        if (target - self.t) / self.config.speed_factor > _MAX_LAG_S:
                            self._sim0, self._wall0 = self.t, time.monotonic()
                        wait = 0.0
                self.poll(min(max(wait, 0.0), 0.02))

    def close(self) -> None:
        """Close the socket (idempotent)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._link.close()

    def __enter__(self) -> "MockVehicle":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def trajectory(self) -> dict[str, np.ndarray]:
        """The recorded ground truth as arrays (one row per record tick)."""
        with self._lock:
            rows = list(self._record)
        if not rows:
            rows = [self._record_row()]
        cols = list(zip(*rows))
        out = {k: np.asarray(c) for k, c in zip(
            ("t", "p", "v", "att", "att_cmd", "throttle", "a_dist", "custom_mode", "armed",
             "landed"), cols)}
        out["mode"] = np.array([Mode.of_custom_mode(c).name for c in out["custom_mode"]])
        return out

    def save_record(self, path) -> None:
        """Save :meth:`trajectory` and the configuration to an ``.npz`` file."""
        np.savez(path, config=json.dumps(self.config.describe()), **self.trajectory())

    # -- clock and scheduling -----------------------------------------------------------------
    def _sim_now(self) -> float:
        return self._sim0 + (time.monotonic() - self._wall0) * self.config.speed_factor

    def _next_due(self) -> float:
        dues = [s.next_due for s in self._streams.values() if s.interval is not None]
        return min(dues, default=self.t + 0.02)

    def _advance_to(self, t_end: float) -> set[int]:
        """Integrate to ``t_end``, sending each stream at its due times; returns ids sent."""
        sent: set[int] = set()
        while True:
            due = self._next_due()
            if due > t_end + TIME_EPS:
                break
            self._integrate_to(max(due, self.t))
            for s in self._streams.values():
                if s.interval is not None and s.next_due <= self.t + TIME_EPS:
                    self._senders[s.msg_id]()
                    sent.add(s.msg_id)
                    s.next_due += s.interval
                    if s.next_due <= self.t + TIME_EPS:
                        s.next_due = self.t + s.interval
        self._integrate_to(t_end)
        return sent

    def _integrate_to(self, t_end: float) -> None:
        while self.t < t_end - TIME_EPS:
            self._tick(min(self.config.control_dt, t_end - self.t))
        if t_end > self.quad.t:
            self.quad.t = t_end

    def _tick(self, h: float) -> None:
        """One autopilot period: mode logic, commands, physics, land detector, recording."""
        self._update_modes()
        self.quad.set_command(*self._commands())
        self.quad.step(h)
        self._update_landed(h)
        if self.t >= self._next_record - TIME_EPS:
            self._record.append(self._record_row())
            self._next_record = self.t + self.config.record_period_s

    def _record_row(self) -> tuple:
        q = self.quad
        return (q.t, q.p.copy(), q.v.copy(), q.att.copy(), q.att_cmd.copy(), q.throttle,
                q.disturbance_acceleration(), self.mode.custom_mode, self.armed, self.landed)


# -- command line -------------------------------------------------------------------------------

def _noise(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        parts = []
    if not 1 <= len(parts) <= 3 or not all(math.isfinite(v) and 0 <= v <= 100 for v in parts):
        raise argparse.ArgumentTypeError(f"not POS[,VEL[,ATT]] (got {text!r}, want "
                                         "1 to 3 finite std devs in [0, 100], e.g. 0.01,0.02)")
    pos = parts[0]
    vel = parts[1] if len(parts) > 1 else pos
    att = parts[2] if len(parts) > 2 else pos / 10.0
    return pos, vel, att


def _address(text: str) -> tuple[str, int]:
    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_DESCRIPTION = "Mocked PX4 quadrotor speaking MAVLink 2 over UDP (loopback only)."


def _parser() -> argparse.ArgumentParser:
    from apc_codegen.validate import OneLineArgumentParser
    p = OneLineArgumentParser(prog="python -m firmware_bridge.mock.vehicle",
                              description=_DESCRIPTION)
    _add_arguments(p)
    return p


def add_parsers(subparsers) -> argparse.ArgumentParser:
    """Add the ``mock-vehicle`` subcommand to an ``argparse`` subparsers object."""
    p = subparsers.add_parser("mock-vehicle", help="run the mocked PX4-like vehicle on UDP",
                              description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=cmd_mock_vehicle)
    return p


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--wind", choices=sorted(WIND_LEVELS, key=WIND_LEVELS.get), default="none",
                   help="desk-fan setting of the wind test (default: none)")
    p.add_argument("--bungee", action="store_true", help="attach the bungee (anchor at the origin)")
    p.add_argument("--bungee-k", type=float, default=MockConfig.bungee_k, help="k_c [N/m]")
    p.add_argument("--bungee-l", type=float, default=MockConfig.bungee_l, help="l_c [m]")
    p.add_argument("--hover-throttle", type=float, default=MockConfig.hover_throttle)
    p.add_argument("--listen", type=_address, default="127.0.0.1:14580", help="bind address")
    p.add_argument("--target", type=_address, default="127.0.0.1:14540", help="send address")
    p.add_argument("--speed-factor", type=float, default=1.0,
                   help="simulated seconds per wall-clock second (real-time mode)")
    p.add_argument("--lockstep", action="store_true",
                   help="advance 1/30 s per SET_ATTITUDE_TARGET instead of by the clock")
    p.add_argument("--noise", type=_noise, default=(0.0, 0.0, 0.0), metavar="POS[,VEL[,ATT]]",
                   help="sensor noise std devs [m, m/s, rad] (VEL defaults to POS, ATT to POS/10)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--signing-key", default=None,
                   help="MAVLink 2 signing key: 64 hex digits or a passphrase (sha256)")
    p.add_argument("--position", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="initial NED position [m]")
    p.add_argument("--record", default=None, metavar="FILE.npz",
                   help="save the ground-truth trajectory here on exit")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many wall-clock seconds")
    p.add_argument("-v", "--verbose", action="store_true", help="log mode changes")


def main(argv=None) -> int:
    """Run the mocked vehicle until Ctrl-C / SIGTERM (or ``--duration``).

    Returns
    -------
    int
        Process exit status.
    """
    return cmd_mock_vehicle(_parser().parse_args(argv))


def _check_args(args) -> Path | None:
    """Flags the configuration does not check itself; returns the file --record writes.

    Raises ValueError with a one-line ``--flag: what (got X, want Y)``.
    """
    def finite(flag, values, lo=None, hi=None, lo_open=False):
        for v in values:
            if not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) \
                    or (hi is not None and v > hi):
                rng = f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, " \
                      f"{hi if hi is not None else 'inf'}]"
                raise ValueError(f"{flag}: out of range (got {v:g}, want a finite number in "
                                 f"{rng})")
    finite("--position", args.position, -1e4, 1e4)
    finite("--speed-factor", [args.speed_factor], 0.0, None, lo_open=True)
    finite("--bungee-k", [args.bungee_k], 0.0, 1e4)
    finite("--bungee-l", [args.bungee_l], 0.0, 1e3)
    finite("--hover-throttle", [args.hover_throttle], 0.0, 1.0, lo_open=True)
    if args.duration is not None:
        finite("--duration", [args.duration], 0.0, None, lo_open=True)
    if not 0 <= args.seed < 2**63:
        raise ValueError(f"--seed: out of range (got {args.seed}, want 0 <= seed < 2**63)")
    if not args.record:
        return None
    from apc_codegen.errors import ApcError
    from apc_codegen.validate import check_out_file
    try:                               # numpy appends .npz to a name without it
        return check_out_file(args.record, "--record", ".npz")
    except ApcError as exc:
        raise ValueError(str(exc)) from None


def _on_signals(handler) -> dict:
    """Route SIGINT and SIGTERM to ``handler``; returns the handlers they had (none outside
    the main thread). SIGINT is set explicitly: a shell starts a background job with SIGINT
    ignored, and Python keeps an ignored SIGINT, so Ctrl-C (or ``kill -INT``) would do nothing.
    The serving loop checks the stop event at least every 50 ms."""
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:                               # not in the main thread
            break
    return previous


def cmd_mock_vehicle(args) -> int:
    """``apc mock-vehicle``: run until Ctrl-C / SIGTERM (or ``--duration``); exit status."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s mock_vehicle %(message)s")
    try:
        record = _check_args(args)
        listen = args.listen if isinstance(args.listen, tuple) else parse_address(args.listen)
        target = args.target if isinstance(args.target, tuple) else parse_address(args.target)
        pos_std, vel_std, att_std = args.noise
        config = MockConfig(wind=args.wind, bungee=args.bungee, bungee_k=args.bungee_k,
                            bungee_l=args.bungee_l, hover_throttle=args.hover_throttle,
                            listen=listen, target=target, speed_factor=args.speed_factor,
                            lockstep=args.lockstep, noise_pos_std=pos_std, noise_vel_std=vel_std,
                            noise_att_std=att_std, seed=args.seed, signing_key=args.signing_key,
                            initial_position=tuple(args.position))
        vehicle = MockVehicle(config)
    except (ValueError, OSError) as exc:
        print(f"mock vehicle: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _stop(signum, frame):
        stop.set()

    previous = _on_signals(_stop)
    print(f"mock vehicle: listening on {vehicle.address[0]}:{vehicle.address[1]}, sending to "
          f"{config.target[0]}:{config.target[1]} ({'lockstep' if config.lockstep else 'real time'}"
          f", wind {config.wind}, bungee {'on' if config.bungee else 'off'})", file=sys.stderr)
    try:
        # As the bridge does: what exists before serving is out of the collector's walk, so
        # a full collection cannot hold the vehicle's streams back mid-flight.
        gc.collect()
        gc.freeze()
        vehicle.serve_forever(stop, duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        vehicle.close()
        if record is not None:
            try:
                record.parent.mkdir(parents=True, exist_ok=True)
                vehicle.save_record(record)
            except OSError as exc:
                print(f"mock vehicle: error: --record: cannot write {record} "
                      f"({exc.strerror or exc})", file=sys.stderr)
                return 2
            print(f"mock vehicle: trajectory saved to {record}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
