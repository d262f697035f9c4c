"""The largest accepted design parameters: `apc design` shows its progress on a terminal and
stops on Ctrl-C at once, even inside one HiGHS LP of a minute (its work runs in a worker
thread; HiGHS releases the GIL while it solves).

Each case runs ``apc design`` in a pseudo-terminal (so that the progress bar is drawn, as for
a user), waits until the bar names a long stage, sends SIGINT and expects exit 130 before that
stage has ended. The timeouts only stop a test whose process does not end.
"""

from __future__ import annotations

import fcntl
import os
import pty
import select
import shutil
import signal
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from tests.conftest import DESIGNS, ROOT

APC = str(Path(sys.executable).with_name("apc"))


def _read(master: int, buf: bytearray, timeout: float) -> None:
    ready, _, _ = select.select([master], [], [], timeout)
    if ready:
        try:
            buf += os.read(master, 65536)
        except OSError:                       # the child closed the terminal
            pass


def _stuck(pid: int, buf: bytearray) -> str:
    """What a process that outlived its SIGINT shows: its signal state, threads, last output."""
    try:
        status = Path(f"/proc/{pid}/status").read_text().splitlines()
        state = [line for line in status if line.split(":")[0] in
                 ("State", "Threads", "SigBlk", "SigIgn", "SigCgt", "SigPnd", "ShdPnd")]
        stacks = [Path(f"/proc/{pid}/task/{t}/wchan").read_text()
                  for t in os.listdir(f"/proc/{pid}/task")]
    except OSError as exc:
        state, stacks = [str(exc)], []
    return (f"alive 20 s after SIGINT: {state}, threads waiting in {stacks}; "
            f"last output {bytes(buf[-300:])!r}")


def _interrupt_at(design: Path, stage: str, later: str) -> tuple[int, str]:
    """``apc design DESIGN`` on a terminal; SIGINT once the progress names ``stage``. Returns
    the exit status and what the terminal showed; ``later`` (the next stage) must not show."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 160, 0, 0))
    proc = subprocess.Popen([APC, "design", str(design)], cwd=ROOT, stdin=slave, stdout=slave,
                            stderr=slave, close_fds=True)
    os.close(slave)
    buf = bytearray()
    try:
        deadline = time.monotonic() + 300               # only to stop a test that hangs
        while stage.encode() not in buf and proc.poll() is None and time.monotonic() < deadline:
            _read(master, buf, 0.2)
        assert stage.encode() in buf, bytes(buf[-400:])
        _read(master, buf, 2.0)                          # well inside the stage's LP
        proc.send_signal(signal.SIGINT)
        # The terminal is read while the process ends, as a user's terminal is (its last
        # lines must not wait on a full buffer); a process still alive after 20 s is reported
        # with its signal state (an ignored SIGINT inherited from a background shell was one).
        deadline = time.monotonic() + 20
        while proc.poll() is None and time.monotonic() < deadline:
            _read(master, buf, 0.1)
        assert proc.poll() is not None, _stuck(proc.pid, buf)
        code = proc.wait(timeout=1)
        _read(master, buf, 0.5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
    shown = buf.decode(errors="replace")
    assert later not in shown, "the stage ended before the interrupt"
    return code, shown


@pytest.mark.parametrize("name, old, new, stage, later", [
    ("drone", "template_facets = 24", "template_facets = 256", "S_K channel 1/2",
     "S_K's excess channel 1/2"),
    # (N's longest stage is P_N's rows, a minute on either design; the paper example's sets
    # take a second where the drone's take most of a minute, so it gets there sooner.)
    ("paper_example", "\nN = 3\n", "\nN = 200\n", "P_N's implied rows", "verified:"),
], ids=["template_facets-256", "N-200"])
def test_the_largest_accepted_design_shows_progress_and_stops_on_ctrl_c(tmp_path, name, old,
                                                                          new, stage, later):
    text = (DESIGNS / f"{name}.toml").read_text()
    assert old in text
    design = tmp_path / f"{name}.toml"
    design.write_text(text.replace(old, new))
    shutil.copy(DESIGNS / "drone.sets.toml", tmp_path)          # the file the drone reads D_1 from
    code, shown = _interrupt_at(design, stage, later)
    assert code == 130, shown[-400:]
    assert "apc design: interrupted" in shown
    assert f"apc design {name}:" in shown and "stage" in shown      # the progress bar
