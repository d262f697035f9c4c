"""Python access to a generated controller: build it with its own Makefile, load it by ctypes.

The OSQP workspaces of a generated controller are static, so one loaded library is one
controller. :class:`GeneratedController` loads a private copy of ``libapc.so`` per instance,
which gives each instance its own workspaces (the tests run several side by side).
"""

from __future__ import annotations

import ctypes
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from apc_codegen.errors import ApcError, UsageError, describe

__all__ = ["build", "GeneratedController", "BuildError", "write_trajectory"]


class BuildError(ApcError):
    """The generated C did not build (``detail``: make's whole output, shown under -v)."""

    exit_code = 4

    def __init__(self, message: str, detail: str = ""):
        super().__init__(message)
        self.detail = detail


def build(folder: str | Path) -> Path:
    """Run the generated Makefile; returns the path of ``libapc.so``."""
    folder = Path(folder)
    cmd = ["make", "-s", "-C", str(folder), "-j2"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        output = f"{res.stdout}{res.stderr}"
        lines = [ln.strip() for ln in output.splitlines() if ln.strip()]
        first = next((ln for ln in lines if "error" in ln.lower()), lines[-1] if lines else "")
        raise BuildError(f"{folder}: building the generated C failed (got make exit "
                         f"{res.returncode}: {first[:200]}; rerun with -v for make's output)",
                         output)
    return folder / "libapc.so"


def write_trajectory(path: str | Path, z0, xs, rs) -> Path:
    """The text trajectory that ``bench`` (and the allocation guard) replay: (x, r) per step."""
    xs, rs = np.atleast_2d(xs), np.atleast_2d(rs)
    lines = [f"{len(xs)} {xs.shape[1]} {rs.shape[1]} {len(z0)}",
             " ".join(repr(float(v)) for v in z0)]
    lines += [" ".join(repr(float(v)) for v in np.r_[x, r]) for x, r in zip(xs, rs)]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def _info_struct(real, nx: int, nu: int, nd: int, ny: int):
    class QpInfo(ctypes.Structure):
        _fields_ = [("solved", ctypes.c_int), ("status", ctypes.c_int),
                    ("iterations", ctypes.c_int), ("polished", ctypes.c_int)]

    class Info(ctypes.Structure):
        _fields_ = [("p_d", QpInfo), ("p_r", QpInfo), ("p_n", QpInfo),
                    ("fallback", ctypes.c_int), ("fallback_count", ctypes.c_int),
                    ("saturated", ctypes.c_int),
                    ("t_observer_us", ctypes.c_double), ("t_reference_us", ctypes.c_double),
                    ("t_controller_us", ctypes.c_double), ("t_step_us", ctypes.c_double),
                    ("d_hat", real * nd), ("d_f", real * nd), ("r_f", real * ny),
                    ("x_bar0", real * nx), ("u_bar0", real * nu), ("x_s", real * nx),
                    ("u_s", real * nu), ("u_unsat", real * nu), ("input_excess", real)]
    return Info


class GeneratedController:
    """A generated C controller of one design, with the interface of the Python reference.

    Parameters
    ----------
    folder : path
        ``generated/<design>/`` (built here if ``libapc.so`` is missing).
    z0 : array, optional
        Initial DOB state z(0).
    """

    def __init__(self, folder: str | Path, z0=None):
        folder = Path(folder)
        self.design = json.loads((folder / "design.json").read_text())
        lib_path = folder / "libapc.so"
        if not lib_path.exists():
            if not (folder / "Makefile").is_file():
                raise UsageError(describe(str(folder), "not a generated controller folder",
                                          "no libapc.so and no Makefile", "the --out folder "
                                          "of apc codegen (or --controller python)"))
            build(folder)
        self._copy = Path(tempfile.mkdtemp(prefix="apc_lib_")) / "libapc.so"
        shutil.copy(lib_path, self._copy)
        self.lib = ctypes.CDLL(str(self._copy))
        self.lib.apc_design_hash.restype = ctypes.c_char_p
        if self.lib.apc_design_hash().decode() != self.design["hash"]:
            raise UsageError(f"{lib_path} was built from another design than "
                             f"{folder}/design.json (run apc codegen again)")
        dims = self.design["dims"]
        self.nx, self.nu, self.nd, self.ny = dims["n"], dims["m"], dims["nd"], dims["p"]
        self.real = ctypes.c_double if self.lib.apc_float_size() == 8 else ctypes.c_float
        self.dtype = np.float64 if self.real is ctypes.c_double else np.float32
        self.Info = _info_struct(self.real, self.nx, self.nu, self.nd, self.ny)
        if ctypes.sizeof(self.Info) != self.lib.apc_info_size():
            raise UsageError(f"{lib_path} is a stale build (its apc_info_t differs from this "
                           "apc's): regenerate it with `apc codegen`")
        self.state = ctypes.create_string_buffer(self.lib.apc_state_size())
        self.reset(z0)

    def _vec(self, values, n):
        return (self.real * n)(*np.asarray(values, float).reshape(n))

    def reset(self, z0=None) -> None:
        z = self._vec(np.zeros(self.nd) if z0 is None else z0, self.nd)
        self.lib.apc_init(self.state, z)

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of ``"p_d"``, ``"p_r"`` or ``"p_n"`` (tests force failures)."""
        if self.lib.apc_set_max_iter(("p_d", "p_r", "p_n").index(qp), int(max_iter)) != 0:
            raise ValueError(f"bad max_iter {max_iter}")

    def step(self, x, r):
        """One control step: returns ``(u, info)`` with info a dict of arrays and numbers.

        ``u`` lies in U (saturated in C); ``info["u_unsat"]`` is the control law (12) before
        the saturation, ``info["saturated"]`` and ``info["input_excess"]`` how far it was
        outside U (see :mod:`apc_codegen.design.saturation`).
        """
        u = (self.real * self.nu)()
        info = self.Info()
        rc = self.lib.apc_step(self.state, self._vec(x, self.nx), self._vec(r, self.ny), u,
                               ctypes.byref(info))
        out = {"rc": rc, "fallback": bool(info.fallback), "fallback_count": info.fallback_count,
               "saturated": bool(info.saturated), "input_excess": float(info.input_excess)}
        for qp in ("p_d", "p_r", "p_n"):
            q = getattr(info, qp)
            out[qp] = {"solved": bool(q.solved), "status": q.status, "iterations": q.iterations,
                       "polished": bool(q.polished)}
        for key in ("t_observer_us", "t_reference_us", "t_controller_us", "t_step_us"):
            out[key] = getattr(info, key)
        for key in ("d_hat", "d_f", "r_f", "x_bar0", "u_bar0", "x_s", "u_s", "u_unsat"):
            out[key] = np.array(getattr(info, key)[:], float)
        return np.array(u[:], float), out

    def close(self) -> None:
        shutil.rmtree(self._copy.parent, ignore_errors=True)
