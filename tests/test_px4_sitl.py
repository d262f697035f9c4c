"""The bridge against real PX4 (SITL, SIH quadrotor) and the launcher that starts it.

PX4 is the shared prebuilt build (``../shared/px4-sitl`` or ``$APC_PX4_SITL``; docs/sitl.md),
started once for this module by :class:`firmware_bridge.tools.px4_sitl.Px4Sitl` (which takes the
machine-wide lock, so only one PX4 runs at a time) and stopped at the end of the module,
whatever the tests did. The flight tests are skipped when the build is absent; the launcher's
own tests run everywhere (they use a fake build and their own lock file).

One flight for the module (the ``hover`` mission, shortened), checked by one test: the offboard
sequence and safety, not tracking accuracy. A test that flies again against the same PX4 must
first make sure it is disarmed and on the ground (:func:`vehicle_state`). Without the build the
flight test is skipped with one line naming docs/sitl.md.
"""

from __future__ import annotations

import fcntl
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_bridge.bridge import Bridge, BridgeConfig, Phase
from firmware_bridge.conventions import OFFBOARD_MAIN_MODE, px4_main_mode
from firmware_bridge.tools.px4_sitl import ENV_VAR, Px4Sitl, Px4SitlError, available

OFFBOARD_PORT = "udpin:127.0.0.1:14540"
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
SCALE = 0.15                                   # hover: 60 s x 0.15 = 9 s of mission
#: A boot parameter with no effect on the flight (how many log folders PX4 keeps), to check
#: that PX4_PARAM_<NAME> reaches PX4.
BOOT_PARAM = ("SDLOG_DIRS_MAX", 7)

PX4_OK, PX4_REASON = available()


# -- fixtures -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sitl_build():
    """The build, or a skip naming docs/sitl.md (before anything expensive is done)."""
    if not PX4_OK:
        pytest.skip(PX4_REASON)


@pytest.fixture(scope="module")
def generated(sitl_build, drone_daqp):
    """The drone's C controller (DAQP), built once per session (conftest)."""
    return drone_daqp


@pytest.fixture(scope="module")
def px4(sitl_build, generated):
    """One PX4 SITL for the module (started after the controller is built); always stopped."""
    sitl = Px4Sitl(params={BOOT_PARAM[0]: BOOT_PARAM[1]}, ready_timeout_s=90.0,
                   lock_timeout_s=900.0)
    sitl.start()
    print(f"\nPX4 SITL pid {sitl.pid}: lock after {sitl.lock_wait_s:.1f} s, ready after "
          f"{sitl.boot_s:.1f} s ({sitl.workdir})")
    try:
        yield sitl
    finally:
        pid, alive = sitl.pid, sitl.running
        log = sitl.log_tail(15)
        sitl.stop()
        assert alive, f"PX4 died during the tests; the tail of its log:\n{log}"
        assert not _exists(pid), f"PX4 (pid {pid}) still exists after the stop"


@pytest.fixture(scope="module")
def hover(generated, px4, tmp_path_factory):
    """The ``hover`` mission flown once through the bridge, in this process, against PX4."""
    log = tmp_path_factory.mktemp("px4-hover") / "hover.tlog"
    cfg = BridgeConfig(connect=OFFBOARD_PORT, controller_folder=str(generated), mission="hover",
                       duration_scale=SCALE, log=str(log), max_wall_s=120.0)
    bridge = Bridge(cfg)
    t0 = time.monotonic()
    summary = bridge.run()
    wall = time.monotonic() - t0
    print(f"\nhover against PX4: {summary['result']} in {wall:.1f} s, {summary['steps']} steps, "
          f"failsafes {summary['failsafes']}, period p99 {summary['period_ms']['p99']} ms")
    return summary, bridge.steps.arrays(), log


# -- helpers ------------------------------------------------------------------------------------

def _exists(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def phases(steps: dict) -> list[str]:
    """Distinct phases in the order they were entered."""
    codes = steps["phase"].astype(int)
    keep = np.r_[True, codes[1:] != codes[:-1]]
    return [Phase(c).name for c in codes[keep]]


def diagnosis(summary: dict, steps: dict) -> str:
    """One paragraph for a failed assertion: result, failsafes, phase times, PX4's ground z."""
    t, phase = steps["t"], steps["phase"].astype(int)
    times = []
    for name in phases(steps):
        rows = t[phase == int(Phase[name])]
        times.append(f"{name} {rows[-1] - rows[0]:.1f} s")
    altitude = -steps["p_ned"][:, 2]
    ground = np.nanmedian(altitude[phase == int(Phase.ARMING)]) if np.any(
        phase == int(Phase.ARMING)) else float("nan")
    return (f"result {summary['result']!r}, failsafes {summary['failsafes']}; phases "
            f"(first to last step of each): {', '.join(times)}; PX4's local altitude on the "
            f"ground before arming {ground:+.2f} m")


def autopilot_messages(tlog: Path, kind: str) -> list:
    """The messages of type ``kind`` that PX4 (system 1, component 1) sent, from a tlog."""
    conn = mavutil.mavlink_connection(str(tlog))
    out = []
    try:
        while (msg := conn.recv_match(type=kind, blocking=False)) is not None:
            if (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1):
                out.append(msg)
    finally:
        conn.close()
    return out


def vehicle_state(timeout: float = 10.0, param: str | None = None) -> dict:
    """PX4's own view on its offboard link: armed, landed state (and one parameter).

    Binds the bridge's port (the bridge must have closed it), waits for a HEARTBEAT and an
    EXTENDED_SYS_STATE from system 1 / component 1 and, with ``param``, its PARAM_VALUE.
    """
    conn = mavutil.mavlink_connection(OFFBOARD_PORT, source_system=254, source_component=191)
    got: dict = {}
    try:
        end = time.monotonic() + timeout
        asked = 0.0
        while time.monotonic() < end:
            want = {"HEARTBEAT", "EXTENDED_SYS_STATE"} | ({"PARAM_VALUE"} if param else set())
            if want <= got.keys():
                break
            if param and conn.target_system and time.monotonic() - asked > 1.0:
                conn.mav.param_request_read_send(1, 1, param.encode(), -1)
                asked = time.monotonic()
            msg = conn.recv_match(blocking=True, timeout=0.2)
            if msg is None or (msg.get_srcSystem(), msg.get_srcComponent()) != (1, 1):
                continue
            kind = msg.get_type()
            if kind == "PARAM_VALUE" and msg.param_id != param:
                continue
            got[kind] = msg
    finally:
        conn.close()
    hb, ext, pv = got.get("HEARTBEAT"), got.get("EXTENDED_SYS_STATE"), got.get("PARAM_VALUE")
    state = {"armed": None if hb is None else bool(hb.base_mode & ARMED),
             "main_mode": None if hb is None else px4_main_mode(hb.custom_mode),
             "landed_state": None if ext is None else ext.landed_state, "param": None}
    if pv is not None:                        # PX4 sends integers bitwise in the float field
        ints = (mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32)
        state["param"] = (struct.unpack("<i", struct.pack("<f", pv.param_value))[0]
                          if pv.param_type in ints else pv.param_value)
    return state


# -- the launcher (no PX4 needed) ---------------------------------------------------------------

def test_missing_build_is_a_skip_reason_naming_the_docs(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "no-such-build"))
    ok, reason = available()
    assert not ok
    assert "docs/sitl.md" in reason and "no-such-build" in reason and ENV_VAR in reason
    assert "\n" not in reason                                 # one line in pytest's summary
    (tmp_path / "half").mkdir()
    ok, reason = available(tmp_path / "half")
    assert not ok and "lacks bin/px4, etc/" in reason and "docs/sitl.md" in reason
    fake_build(tmp_path / "stale", "true")
    (tmp_path / "stale" / "run").chmod(0o644)                 # a run that cannot be started
    ok, reason = available(tmp_path / "stale")
    assert not ok and "lacks an executable run" in reason
    with pytest.raises(Px4SitlError, match="docs/sitl.md"):
        Px4Sitl(tmp_path / "no-such-build", lock_path=tmp_path / "lock").start()


def test_the_bridge_does_not_depend_on_the_launcher():
    """The flight path (the bridge and what it imports) never loads the SITL tooling."""
    code = ("import json, sys, firmware_bridge.bridge; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('firmware_bridge.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).resolve().parents[1], check=True)
    loaded = json.loads(out.stdout)
    assert "firmware_bridge.link" in loaded                   # the closure was really walked
    tooling = [m for m in loaded if m == "firmware_bridge.tools" or
               m.startswith("firmware_bridge.tools.")]
    assert not tooling, tooling


def fake_build(root: Path, script: str) -> Path:
    """A build whose ``run`` is ``script`` (sh), with the layout :func:`available` checks."""
    (root / "bin").mkdir(parents=True)
    (root / "etc").mkdir()
    for name, text in (("run", f"#!/bin/sh\n{script}\n"), ("bin/px4", "#!/bin/sh\n")):
        (root / name).write_text(text)
        (root / name).chmod(0o755)
    (root / "bin" / "px4-param").write_text("px4")          # like the build's aliases
    (root / "bin" / "px4-alias.sh").write_text("")
    return root


def test_early_exit_and_timeout_are_clear_errors_and_leave_nothing(tmp_path):
    lock = tmp_path / "lock"
    early = fake_build(tmp_path / "early", 'echo "booting $PX4_PARAM_FOO"; '
                       'shim=$(command -v px4-param); echo "$shim"; '
                       'test ! -e "$(dirname "$shim")/px4-alias.sh" && echo alias-not-shimmed; '
                       'exit 3')
    sitl = Px4Sitl(early, params={"FOO": 1.5}, lock_path=lock, tmp_base=tmp_path,
                   socket_path=str(tmp_path / "sock"))
    with pytest.raises(Px4SitlError, match="exited with status 3") as err:
        sitl.start()
    assert "booting 1.5" in str(err.value)                   # the tail of PX4's log
    assert f"{sitl.root_tmp}/bin/px4-param" in str(err.value)   # the shim comes first
    assert "alias-not-shimmed" in str(err.value)
    assert not sitl.root_tmp.exists() and not sitl.running
    hang = fake_build(tmp_path / "hang", 'echo "$$" > "$1/pid"; echo waiting; exec sleep 600')
    sitl = Px4Sitl(hang, ready_timeout_s=1.0, lock_path=lock, tmp_base=tmp_path, keep=True,
                   socket_path=str(tmp_path / "sock"))
    with pytest.raises(Px4SitlError, match="not 'Ready for takeoff' within 1 s") as err:
        sitl.start()
    assert "waiting" in str(err.value)
    pid = int((sitl.workdir / "pid").read_text())
    assert pid == sitl.last_pid and not _exists(pid)   # stopped by PID
    assert (sitl.workdir / "px4.log").exists()               # keep=True keeps the workdir
    fd = os.open(lock, os.O_RDWR)                            # the lock is free again
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.close(fd)


def test_a_held_lock_is_waited_for_then_a_clear_error(tmp_path):
    lock = tmp_path / "lock"
    ready = fake_build(tmp_path / "ready", 'echo "Ready for takeoff!"; exec sleep 600')
    with Px4Sitl(ready, lock_path=lock, tmp_base=tmp_path,
                 socket_path=str(tmp_path / "sock")) as first:
        assert first.running and "PX4 pid" in lock.read_text()
        second = Px4Sitl(ready, lock_path=lock, lock_timeout_s=1.0, tmp_base=tmp_path,
                         socket_path=str(tmp_path / "sock"))
        t0 = time.monotonic()
        with pytest.raises(Px4SitlError, match=f"stayed locked for 1 s .*PX4 pid {first.pid}"):
            second.start()
        assert time.monotonic() - t0 >= 1.0 and second.proc is None     # it did wait
        pid = first.pid
    assert not _exists(pid) and not first.root_tmp.exists()
    with Px4Sitl(ready, lock_path=lock, lock_timeout_s=1.0, tmp_base=tmp_path,
                 socket_path=str(tmp_path / "sock")) as again:   # free after the stop
        assert again.running


# -- real PX4 -----------------------------------------------------------------------------------

def test_offboard_sequence_against_px4(hover, px4):
    """Connect, stream, OFFBOARD, arm, take off, fly APC, land, disarm: against PX4 itself.

    Sequence and safety only (tracking: tests/test_px4_missions.py). A one-step HOLD on a late
    LOCAL_POSITION_NED (stale state, recovered at once) is a working failsafe, not a failure.
    """
    summary, steps, log = hover
    why = diagnosis(summary, steps)
    assert summary["result"] == "completed", why
    kinds = [f["kind"] for f in summary["failsafes"]]
    assert set(kinds) <= {"state-lost", "state-back"}, why
    assert kinds.count("state-lost") == kinds.count("state-back"), why
    nominal = [p for p in phases(steps) if p != "HOLD"]
    nominal = [p for i, p in enumerate(nominal) if i == 0 or p != nominal[i - 1]]
    assert nominal == ["CONNECTING", "STREAMING", "OFFBOARD", "ARMING", "TAKEOFF", "MISSION",
                       "LANDING", "DISARMING"], why
    commands = [(c["command"], c["result"]) for c in summary["commands"]]
    accepted = [c for c, r in commands if r == "MAV_RESULT_ACCEPTED"]
    assert accepted == ["MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_SET_MESSAGE_INTERVAL",
                        "MAV_CMD_SET_MESSAGE_INTERVAL", "MAV_CMD_DO_SET_MODE",
                        "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_CMD_COMPONENT_ARM_DISARM"], commands
    t, phase = steps["t"], steps["phase"].astype(int)
    mission = t[phase == int(Phase.MISSION)]
    assert mission[-1] - mission[0] >= 0.95 * SCALE * 60.0, why   # the whole hold was flown
    assert summary["controller_steps"] > 0.9 * SCALE * 60.0 * 30, why
    # PX4's local z on the ground is not 0 (its EKF settles 0.2-0.6 m off either way within
    # 2 s of boot): the climb is measured from the ground before arming.
    altitude = -steps["p_ned"][:, 2]
    ground = np.nanmedian(altitude[phase == int(Phase.ARMING)])
    assert np.nanmax(altitude[phase == int(Phase.MISSION)]) - ground > 0.5, why   # airborne
    # PX4's own reports in the tlog: OFFBOARD whenever armed (no failsafe of the autopilot),
    # in the air at some point (its land detector), disarmed and on the ground at the end.
    heartbeats = autopilot_messages(log, "HEARTBEAT")
    armed = [bool(h.base_mode & ARMED) for h in heartbeats]
    assert any(armed) and not armed[-1], why
    assert {px4_main_mode(h.custom_mode) for h, a in zip(heartbeats, armed) if a} \
        == {OFFBOARD_MAIN_MODE}, why
    # (The tlog may end before PX4's next EXTENDED_SYS_STATE after the disarm: PX4 accepts an
    # unforced disarm only when its land detector says landed, and the fresh query below
    # reads the landed state it reports afterwards.)
    landed = [m.landed_state for m in autopilot_messages(log, "EXTENDED_SYS_STATE")]
    assert mavlink.MAV_LANDED_STATE_IN_AIR in landed, why
    # Asked afresh on the offboard link after the bridge has gone: still disarmed and on the
    # ground, and the boot parameter the launcher passed is set.
    assert px4.running, px4.log_tail()
    state = vehicle_state(param=BOOT_PARAM[0])
    assert state["armed"] is False and state["param"] == BOOT_PARAM[1], state
    assert state["landed_state"] == mavlink.MAV_LANDED_STATE_ON_GROUND, state
