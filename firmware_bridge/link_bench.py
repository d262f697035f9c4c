"""How the bridge's 30 Hz loop holds up under a datagram flood, as JSON.

``python -m firmware_bridge.link_bench --controller-folder generated/drone`` flies the hover
mission in real time against ``apc mock-vehicle`` (its own process) and, in mid-mission, floods the
bridge's port from a third process over loopback: 10⁴ random 1400-byte datagrams at 20 k/s
or more, and a mixed flood (random lengths, half of them starting like a MAVLink frame) at
the highest rate the flooder reaches. Per flood it prints the loop period (p50/p99/max over the
steps of the flood window and over the flight), the failsafes, the link's rejections by reason,
whether the tlog holds only CRC-valid records, and whether ``apc replay`` reproduces the flight.

Timing is measured, never asserted: the suite checks the same flood for its safety properties
(no failsafe, a clean tlog) in lockstep (tests/test_bridge.py).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware_bridge.bridge_config import add_controller_folder

__all__ = ["FLOODS", "fly_flooded", "tlog_bad_records", "main"]

#: name -> (datagrams, target rate [1/s], kind)
FLOODS = {"random-1400": (10_000, 20_000, "random-1400"),
          "mixed": (40_000, 64_000, "mixed")}

_FLOODER = r"""
import os, random, socket, sys, time
port, count, rate, kind = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
rng = random.Random(7)
prefixes = [b"", b"\xfd", b"\xfe", b"\xfd\x09\x00\x00\x00\x01\x01"]
blobs = [os.urandom(1400) if kind == "random-1400" else
         prefixes[i % 4] + os.urandom(rng.randint(1, 1400)) for i in range(512)]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.perf_counter()
for i in range(count):
    if i % 64 == 0:                     # paced in bursts of 64: the flooder sleeps between
        time.sleep(max(0.0, t0 + i / rate - time.perf_counter()))
    try:
        s.sendto(blobs[i % 512], ("127.0.0.1", port))
    except OSError:
        pass
print(count / (time.perf_counter() - t0))
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tlog_bad_records(path: Path) -> tuple[int, int]:
    """(records, records that fail pymavlink's CRC/parse) of a tlog."""
    from pymavlink import mavutil
    conn = mavutil.mavlink_connection(str(path))
    good = bad = 0
    while (msg := conn.recv_match(blocking=False)) is not None:
        if msg.get_type() == "BAD_DATA" or msg.get_type().startswith("UNKNOWN"):
            bad += 1
        else:
            good += 1
    conn.close()
    return good + bad, bad


def _window(steps: dict, t0: float, t1: float) -> dict:
    wall = steps["wall"]
    period = np.diff(wall) * 1e3
    inside = (wall[1:] >= t0) & (wall[1:] <= t1 + 0.1)
    def stats(p):
        return {"p50": float(np.percentile(p, 50)), "p99": float(np.percentile(p, 99)),
                "max": float(np.max(p)), "steps": int(p.size)} if p.size else None
    return {"during_flood": stats(period[inside]), "flight": stats(period)}


def fly_flooded(design: str, flood: str, out: Path, scale: float = 0.5) -> dict:
    """One real-time hover flight against the mock, flooded mid-mission; the figures."""
    from firmware_bridge.bridge import Bridge, BridgeConfig
    from firmware_bridge.replay import replay
    count, rate, kind = FLOODS[flood]
    bridge_port, mock_port = _free_port(), _free_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    mock = subprocess.Popen([sys.executable, "-m", "firmware_bridge.mock.vehicle",
                             "--listen", f"127.0.0.1:{mock_port}",
                             "--target", f"127.0.0.1:{bridge_port}", "--duration", "120"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / f"{flood}.tlog"
    flooder: dict = {}

    def on_step(b) -> None:
        if "proc" not in flooder and b.phase.name == "MISSION" and b.k > 0 and \
                b.clock.now() - b.engagement.handover.mission_t0 > 4.0:
            flooder["t0"] = time.monotonic()
            flooder["proc"] = subprocess.Popen(
                [sys.executable, "-c", _FLOODER, str(bridge_port), str(count), str(rate), kind],
                stdout=subprocess.PIPE, text=True)
        proc = flooder.get("proc")
        if proc is not None and "t1" not in flooder and proc.poll() is not None:
            flooder["t1"] = time.monotonic()
    try:
        bridge = Bridge(BridgeConfig(connect=f"udpin:127.0.0.1:{bridge_port}",
                                     controller_folder=design,
                                     mission="hover", duration_scale=scale, log=str(log),
                                     max_wall_s=120.0), on_step=on_step)
        summary = bridge.run()
    finally:
        mock.terminate()
        mock.wait(timeout=10)
        if "proc" in flooder:
            flooder["proc"].wait(timeout=30)
    achieved = float(flooder["proc"].stdout.read() or "nan") if "proc" in flooder else None
    records, bad = tlog_bad_records(log)
    reg = replay(log, design)["regression"]
    steps = bridge.steps.arrays()
    t1 = flooder.get("t1", flooder.get("t0", 0.0) + count / rate)
    return {"flood": flood, "datagrams": count, "rate_target": rate, "rate_achieved": achieved,
            "result": summary["result"], "failsafes": summary["failsafes"],
            "period_ms": _window(steps, flooder.get("t0", np.inf), t1),
            "overruns": summary["overruns"],
            "rejected_datagrams": summary["rejected_datagrams"],
            "tlog_records": records, "tlog_bad_records": bad,
            "replay_reproduced": bool(reg["reproduced"]),
            "replay_compared_steps": reg["compared_steps"]}


def main(argv=None) -> int:
    """Run every flood; print (and with ``--out`` write) the JSON."""
    p = argparse.ArgumentParser(prog="python -m firmware_bridge.link_bench",
                                description=__doc__.splitlines()[0])
    add_controller_folder(p)
    p.add_argument("--out", default=None, help="folder for the tlogs and link-bench.json")
    p.add_argument("--flood", choices=sorted(FLOODS), action="append",
                   help="only this flood (repeatable)")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="apc-link-bench-"))
    out.mkdir(parents=True, exist_ok=True)
    report = [fly_flooded(args.controller_folder, f, out) for f in (args.flood or sorted(FLOODS))]
    text = json.dumps(report, indent=1)
    (out / "link-bench.json").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
