"""Start and stop the shared prebuilt PX4 SITL (SIH quadrotor, headless) for tests.

Test infrastructure, not part of the bridge: :mod:`firmware_bridge.bridge` never imports it.
The build is a read-only folder (default ``<repo>/../shared/px4-sitl``, or the environment
variable ``APC_PX4_SITL``) with ``run WORKDIR``, ``bin/px4`` and ``etc/`` (see its README and
``docs/sitl.md``). One instance per machine (PX4's client socket ``/tmp/px4-sock-0``), so every
start takes an exclusive :func:`fcntl.flock` on a lock file first, then waits while a PX4
started without it still serves that socket.

What :class:`Px4Sitl` does around the build's ``run`` script:

- the ``bin/px4-<module>`` aliases of the build are 3-byte text files, not symlinks, so PX4's
  startup script cannot execute them; a temporary folder of symlinks ``px4-<module> -> bin/px4``
  is put first on ``PATH`` instead (``px4-alias.sh`` is left to the build's own folder);
- a fresh temporary WORKDIR per start (PX4 writes parameters, dataman and ULogs into it) and
  PX4's output in ``WORKDIR/px4.log``;
- boot parameters as ``PX4_PARAM_<NAME>=<value>`` (inherited ``PX4_PARAM_*`` are dropped);
- started in its own session, under ``setpriv --pdeathsig TERM`` where available (PX4 gets
  SIGTERM if this process dies); the lock's file descriptor is inherited by PX4, so the lock
  stays held for as long as PX4 lives, even if this process was killed;
- ready when PX4 prints ``Ready for takeoff`` (bounded wait; on a timeout or an early exit a
  :class:`Px4SitlError` carries the tail of PX4's log);
- stopped by PID: SIGTERM, a bounded wait, SIGKILL; then any leftover process of its session
  is killed by PID, the lock released and the temporary folders removed (unless ``keep``);
  instances still running when the interpreter exits are stopped too (:mod:`atexit`).

Example::

    with Px4Sitl(params={"SIH_MASS": 1.1}) as px4:
        ...                      # fly against udpin:127.0.0.1:14540
        print(px4.log_path)
"""

from __future__ import annotations

import atexit
import fcntl
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["Px4Sitl", "Px4SitlError", "available", "find_build", "load_params", "DEFAULT_LOCK",
           "ENV_VAR", "READY_TEXT", "STARTED_TEXT", "PX4_SOCKET", "MOCAP_RIG_PARAMS"]

#: Environment variable that overrides the location of the build.
ENV_VAR = "APC_PX4_SITL"
#: A user's PX4-Autopilot checkout: its SITL build ``build/px4_sitl_default`` is used (``make
#: px4_sitl_default`` there first), started the way the shared build's ``run`` starts SIH.
PX4_DIR_VAR = "PX4_DIR"
#: The environment PX4's SITL needs to fly its built-in simulator headless.
SIH_ENV = {"HEADLESS": "1", "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
#: Lock file every start holds (exclusive ``flock``) while its PX4 runs.
DEFAULT_LOCK = "/tmp/apc-px4-sitl.lock"
#: What PX4 prints when it can be armed.
READY_TEXT = "Ready for takeoff"
#: What PX4 prints when its startup script is done (its MAVLink links are up). A PX4 that
#: navigates on external vision is ready for takeoff only once poses arrive, so a start for
#: the mocap rig waits for this instead.
STARTED_TEXT = "Startup script returned successfully"
#: The parameters of the motion-capture rig (EKF2 on external vision).
MOCAP_RIG_PARAMS = Path(__file__).resolve().parents[2] / "designs" / "px4-mocap-rig.params"
#: PX4's client/server socket of instance 0 (one instance per machine).
PX4_SOCKET = "/tmp/px4-sock-0"
_FOREIGN_TEXT = b"PX4 server already running"

_DOCS = "docs/sitl.md"
_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
_RUNNING: "set[Px4Sitl]" = set()                    # started and not stopped yet


class Px4SitlError(RuntimeError):
    """PX4 SITL could not be started (or the lock could not be taken)."""


class _ForeignServer(Exception):
    """Our PX4 exited because another PX4 server (instance 0) was already running."""


def _default_build() -> Path:
    return Path(__file__).resolve().parents[2].parent / "shared" / "px4-sitl"


def find_build(root: str | os.PathLike | None = None) -> Path:
    """The PX4 SITL build folder.

    Parameters
    ----------
    root : path-like, optional
        Explicit folder; else ``$APC_PX4_SITL``; else ``$PX4_DIR/build/px4_sitl_default`` (a
        PX4-Autopilot checkout); else ``<repo>/../shared/px4-sitl``.

    Returns
    -------
    Path
        The folder (not checked; see :func:`available`).
    """
    if root is not None:
        return Path(root)
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR])
    if os.environ.get(PX4_DIR_VAR):
        return Path(os.environ[PX4_DIR_VAR]) / "build" / "px4_sitl_default"
    return _default_build()


def available(root: str | os.PathLike | None = None) -> tuple[bool, str]:
    """Whether a PX4 SITL build can be started here.

    Parameters
    ----------
    root : path-like, optional
        As for :func:`find_build`.

    Returns
    -------
    ok : bool
        True if the build folder has an executable ``bin/px4`` and an ``etc/`` (and, if it
        has one, an executable ``run``, which is then what starts it).
    reason : str
        Why not (naming ``docs/sitl.md`` and ``APC_PX4_SITL``), or where the build is.
    """
    build = find_build(root)
    missing = [name for name, ok in (("bin/px4", os.access(build / "bin" / "px4", os.X_OK)),
                                     ("etc/", (build / "etc").is_dir())) if not ok]
    if (build / "run").exists() and not os.access(build / "run", os.X_OK):
        missing.append("an executable run")
    if not build.is_dir():
        return False, (f"no PX4 SITL build at {build} (set {ENV_VAR} to the folder; "
                       f"see {_DOCS})")
    if missing:
        return False, (f"PX4 SITL build at {build} lacks {', '.join(missing)} "
                       f"(set {ENV_VAR} to a complete build; see {_DOCS})")
    if not hasattr(os, "setsid"):
        return False, f"PX4 SITL needs a POSIX system (see {_DOCS})"
    return True, f"PX4 SITL build at {build}"


def load_params(path: str | os.PathLike) -> dict:
    """A PX4 parameter file: one ``NAME VALUE`` per line, ``#`` comments, blank lines.

    Raises
    ------
    ValueError
        Naming the file and line of a malformed entry (a bad name, no value, a value that is
        not a number, a name given twice).
    """
    out: dict = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        parts = text.split()
        where = f"{path}:{n}"
        if len(parts) != 2 or not _PARAM_NAME.match(parts[0]):
            raise ValueError(f"{where}: expected 'NAME VALUE' with a PX4 parameter name "
                             f"(got {text!r})")
        name, value = parts
        try:
            number = int(value) if re.fullmatch(r"[-+]?\d+", value) else float(value)
        except ValueError:
            raise ValueError(f"{where}: {name}'s value {value!r} is not a number") from None
        if name in out:
            raise ValueError(f"{where}: {name} is given twice")
        out[name] = number
    return out


def _socket_live(path: str = PX4_SOCKET) -> bool:
    """True if some PX4 server accepts connections on ``path`` (a stale file is not live)."""
    if not os.path.exists(path):
        return False
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(path)
        return True
    except OSError:
        return False
    finally:
        s.close()


def _session_members(sid: int) -> list[int]:
    """PIDs of the processes in session ``sid`` (Linux ``/proc``; empty elsewhere)."""
    pids = []
    for entry in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = entry.read_text()
        except OSError:
            continue
        fields = text[text.rfind(")") + 2:].split()      # after "pid (comm) "
        if len(fields) > 3 and int(fields[3]) == sid:
            pids.append(int(entry.parent.name))
    return pids


class Px4Sitl:
    """One PX4 SITL instance (a context manager): lock, start, wait for ready, stop.

    Parameters
    ----------
    root : path-like, optional
        The build folder (:func:`find_build`).
    params : dict, optional
        Boot parameters ``{NAME: value}``, passed as ``PX4_PARAM_<NAME>=<value>``.
    ready_timeout_s : float
        Longest wait for ``Ready for takeoff`` after the start.
    lock_timeout_s : float
        Longest wait for the lock (another instance running); then :class:`Px4SitlError`.
    stop_timeout_s : float
        Wait after SIGTERM before SIGKILL.
    lock_path : path-like
        The lock file (default :data:`DEFAULT_LOCK`).
    keep : bool
        Keep the temporary folders (WORKDIR with ``px4.log`` and the ULogs) after the stop.
    tmp_base : path-like, optional
        Where the temporary folders are made (default: the system's temporary folder).
    socket_path : str
        PX4's server socket, probed for a PX4 started without the lock (default
        :data:`PX4_SOCKET`).
    ready_text : str
        What PX4 prints when the start is done (default :data:`READY_TEXT`;
        :data:`STARTED_TEXT` for a PX4 that waits for external vision).

    Attributes
    ----------
    workdir : Path or None
        PX4's WORKDIR of the current (or last) start.
    log_path : Path or None
        ``workdir / "px4.log"``: PX4's stdout and stderr.
    proc : subprocess.Popen or None
        PX4's process while started (``run`` execs ``bin/px4``, so its PID is PX4's).
    last_pid : int or None
        PX4's PID of the current or last start (kept after the stop).
    lock_wait_s : float or None
        Seconds waited for the lock (and for a foreign PX4 to stop).
    boot_s : float or None
        Seconds from the start to ``Ready for takeoff``.
    """

    def __init__(self, root=None, params: dict | None = None, ready_timeout_s: float = 90.0,
                 lock_timeout_s: float = 900.0, stop_timeout_s: float = 15.0,
                 lock_path=DEFAULT_LOCK, keep: bool = False, tmp_base=None,
                 socket_path: str = PX4_SOCKET, ready_text: str = READY_TEXT):
        self.build = find_build(root)
        self.params = {}
        for name, value in (params or {}).items():
            if not _PARAM_NAME.match(str(name)):
                raise ValueError(f"not a PX4 parameter name: {name!r}")
            self.params[str(name)] = value if isinstance(value, str) else repr(value)
        self.ready_timeout_s, self.lock_timeout_s = float(ready_timeout_s), float(lock_timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.lock_path, self.keep, self.tmp_base = Path(lock_path), keep, tmp_base
        self.socket_path = socket_path
        self.ready_text = ready_text
        self.proc: subprocess.Popen | None = None
        self.last_pid: int | None = None
        self.root_tmp: Path | None = None
        self.workdir: Path | None = None
        self.log_path: Path | None = None
        self.lock_wait_s: float | None = None
        self.boot_s: float | None = None
        self._lock_fd: int | None = None
        self._log_file = None

    # -- public ---------------------------------------------------------------------------------
    @property
    def pid(self) -> int | None:
        """PX4's PID while started."""
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        """True while PX4's process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> "Px4Sitl":
        """Take the lock, start PX4 and wait until it is ready for takeoff.

        Returns
        -------
        Px4Sitl
            ``self``.

        Raises
        ------
        Px4SitlError
            The build is unusable, the lock (or the PX4 socket) stayed busy for
            ``lock_timeout_s``, or PX4 exited or was not ready within ``ready_timeout_s``
            (the message has the tail of its log). Everything is cleaned up first.
        """
        if self.proc is not None:
            raise Px4SitlError("this Px4Sitl is already started")
        ok, reason = available(self.build)
        if not ok:
            raise Px4SitlError(reason)
        try:
            deadline = self._acquire_lock()
            while True:
                self._make_dirs()
                self._spawn()
                try:
                    self._wait_ready()
                    return self
                except _ForeignServer:
                    # A PX4 started without the lock between the probe and our start.
                    self._discard()
                    self._wait_foreign(deadline)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> int | None:
        """Stop PX4 (SIGTERM, bounded wait, SIGKILL), release the lock, clean up. Idempotent.

        Returns
        -------
        int or None
            PX4's exit status (None if it was not started).
        """
        code = self._discard()
        self._release_lock()
        return code

    def _discard(self) -> int | None:
        """Stop the process and remove the temporary folders (not the lock)."""
        code = None
        proc, self.proc = self.proc, None
        if proc is not None:
            _RUNNING.discard(self)
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=self.stop_timeout_s)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=30)
            code = proc.returncode
            for pid in _session_members(proc.pid):        # startup-script children, if any
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        if self.root_tmp is not None and not self.keep:
            shutil.rmtree(self.root_tmp, ignore_errors=True)
        return code

    def log_tail(self, lines: int = 40) -> str:
        """The last ``lines`` lines of PX4's log (empty before a start)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        text = self.log_path.read_text(errors="replace")
        return "\n".join(text.splitlines()[-lines:])

    def __enter__(self) -> "Px4Sitl":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- steps ----------------------------------------------------------------------------------
    def _acquire_lock(self) -> float:
        """Take the lock, then wait for a PX4 started without it; returns the deadline."""
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        t0 = time.monotonic()
        deadline, waited = t0 + self.lock_timeout_s, False
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if not waited:
                        log.info("waiting up to %.0f s for another PX4 SITL to stop (%s)",
                                 self.lock_timeout_s, self.lock_path)
                        waited = True
                    if time.monotonic() > deadline:
                        holder = os.pread(fd, 200, 0).decode(errors="replace").strip()
                        raise Px4SitlError(
                            f"{self.lock_path} stayed locked for {self.lock_timeout_s:.0f} s "
                            f"(another PX4 SITL is running: {holder or 'holder unknown'})")
                    time.sleep(0.5)
        except BaseException:
            os.close(fd)
            raise
        self._lock_fd = fd
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                  .encode(), 0)
        self._wait_foreign(deadline)
        self.lock_wait_s = time.monotonic() - t0
        return deadline

    def _wait_foreign(self, deadline: float) -> None:
        """Wait while a PX4 that was not started through the lock serves its socket."""
        while _socket_live(self.socket_path):
            if time.monotonic() > deadline:
                raise Px4SitlError(
                    f"a PX4 server is running on {self.socket_path} (not started through "
                    f"{self.lock_path}); it did not stop within {self.lock_timeout_s:.0f} s")
            time.sleep(1.0)

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            try:
                os.ftruncate(self._lock_fd, 0)
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            finally:
                os.close(self._lock_fd)
                self._lock_fd = None

    def _make_dirs(self) -> None:
        self.root_tmp = Path(tempfile.mkdtemp(prefix="apc-px4-", dir=self.tmp_base))
        shim = self.root_tmp / "bin"
        shim.mkdir()
        px4 = self.build / "bin" / "px4"
        for alias in sorted((self.build / "bin").glob("px4-*")):
            if alias.name != "px4-alias.sh":
                (shim / alias.name).symlink_to(px4)
        self.workdir = self.root_tmp / "work"
        self.workdir.mkdir()
        self.log_path = self.workdir / "px4.log"

    def _spawn(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_PARAM_")}
        env["PATH"] = f"{self.root_tmp / 'bin'}{os.pathsep}{env.get('PATH', os.defpath)}"
        env.update({f"PX4_PARAM_{k}": v for k, v in self.params.items()})
        if (self.build / "run").exists():
            cmd = [str(self.build / "run"), str(self.workdir)]
        else:                               # a PX4 build tree: what the shared run script does
            env = {**SIH_ENV, **env}
            cmd = [str(self.build / "bin" / "px4"), "-d", str(self.build / "etc")]
        setpriv = shutil.which("setpriv")
        if setpriv is not None:
            cmd = [setpriv, "--pdeathsig", "TERM"] + cmd
        self._log_file = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, cwd=self.workdir, env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._log_file, stderr=subprocess.STDOUT,
                                     start_new_session=True, pass_fds=(self._lock_fd,))
        _RUNNING.add(self)
        self.last_pid = self.proc.pid
        os.pwrite(self._lock_fd, f"pid {os.getpid()}, PX4 pid {self.proc.pid}, since "
                  f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)

    def _wait_ready(self) -> None:
        t0 = time.monotonic()
        ready = self.ready_text.encode()
        while True:
            if ready in self.log_path.read_bytes():
                self.boot_s = time.monotonic() - t0
                return
            code = self.proc.poll()
            if code is not None and _FOREIGN_TEXT in self.log_path.read_bytes():
                raise _ForeignServer()
            if code is not None:
                raise Px4SitlError(f"PX4 SITL exited with status {code} before "
                                   f"'{self.ready_text}'; {self.log_path}:\n{self.log_tail()}")
            if time.monotonic() - t0 > self.ready_timeout_s:
                raise Px4SitlError(f"PX4 SITL not '{self.ready_text}' within "
                                   f"{self.ready_timeout_s:.0f} s; {self.log_path}:\n"
                                   f"{self.log_tail()}")
            time.sleep(0.1)


@atexit.register
def _stop_all() -> None:
    """Stop any instance still running when the interpreter exits."""
    for sitl in list(_RUNNING):
        sitl.stop()


# -- make sitl -----------------------------------------------------------------------------------

def _run_bridge(args: list[str]) -> int:
    """``apc bridge ARGS`` as a child process, its exit code. A Ctrl-C reaches the bridge (the
    terminal's whole process group) and is its to answer: it lands first, so PX4 is not
    stopped under it; a SIGTERM to this process is passed on."""
    import sys as _sys
    run = "import sys; from apc_codegen.cli import main; sys.exit(main(['bridge', *sys.argv[1:]]))"
    proc = subprocess.Popen([_sys.executable, "-c", run, *args])
    previous = (signal.signal(signal.SIGINT, signal.SIG_IGN),
                signal.signal(signal.SIGTERM, lambda *_: proc.send_signal(signal.SIGTERM)))
    try:
        return proc.wait()
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])

def fly_main(argv=None) -> int:
    """``python -m firmware_bridge.tools.px4_sitl fly [--rig mocap|gps] -- BRIDGE ARGS``: start PX4
    SITL (the shared build, ``$APC_PX4_SITL`` or ``$PX4_DIR``; the mocap rig's parameters with
    ``--rig mocap``, PX4 SIH's defaults with ``gps``), fly ``apc bridge`` against it (with
    ``--mocap sih`` on the rig, ``--truth`` on GPS), stop PX4 by its PID; exits with the
    bridge's code, or 10 when PX4 cannot be started."""
    import argparse
    import sys as _sys

    p = argparse.ArgumentParser(prog="python -m firmware_bridge.tools.px4_sitl fly")
    p.add_argument("--rig", choices=("mocap", "gps"), default="mocap")
    p.add_argument("--mocap", default="sih", help="the mocap source on the rig (default sih)")
    p.add_argument("--keep", action="store_true", help="keep PX4's work folder (its ULog)")
    p.add_argument("--wait", type=float, default=120.0, metavar="S",
                   help="wait this long for another PX4 SITL of this machine to stop (120 s)")
    p.add_argument("bridge", nargs=argparse.REMAINDER, help="-- then apc bridge's arguments")
    a = p.parse_args(argv)
    bridge = [x for x in a.bridge if x != "--"]
    logging.basicConfig(level=logging.INFO, format="make sitl: %(message)s")
    ok, why = available()
    if not ok:
        print(f"make sitl: error: {why}", file=_sys.stderr)
        return 10
    rig = a.rig == "mocap"
    sitl = Px4Sitl(params=load_params(MOCAP_RIG_PARAMS) if rig else None, keep=a.keep,
                   ready_text=STARTED_TEXT if rig else READY_TEXT, lock_timeout_s=a.wait)
    try:
        sitl.start()
    except Px4SitlError as exc:
        print(f"make sitl: error: PX4 SITL did not start: {str(exc).splitlines()[0]}",
              file=_sys.stderr)
        return 10
    try:
        print(f"make sitl: PX4 SITL (pid {sitl.pid}) from {sitl.build}, "
              f"{'the mocap rig' if rig else 'GPS'}; its log {sitl.log_path}", flush=True)
        extra = ["--mocap", a.mocap] if rig else ["--truth"]
        return _run_bridge([*bridge, *extra])
    finally:
        sitl.stop()
        print(f"make sitl: PX4 SITL (pid {sitl.last_pid}) stopped"
              + (f"; its work folder {sitl.workdir}" if a.keep else ""))


if __name__ == "__main__":
    import sys as _sys
    if _sys.argv[1:2] != ["fly"]:
        print("usage: python -m firmware_bridge.tools.px4_sitl fly [--rig mocap|gps] -- "
              "BRIDGE ARGS", file=_sys.stderr)
        _sys.exit(2)
    _sys.exit(fly_main(_sys.argv[2:]))
