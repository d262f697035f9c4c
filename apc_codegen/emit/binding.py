"""Python access to a generated controller: build it with its own Makefile, load it by ctypes.

Every external symbol of a generated controller carries its design's name (``drone_apc_step``)
and its state lives in a workspace that the caller passes, so one loaded library serves any
number of controllers: :class:`GeneratedController` loads ``libapc.so`` once per folder and
gives each instance its own workspace. With the OSQP backend the solvers are OSQP's generated
static workspaces, one per design and process: a second live instance of the same folder is
refused (close the first one), the DAQP backend has no such limit.

:data:`QP_INFO_FIELDS` and :data:`INFO_FIELDS` are the fields of the C structs
``<name>_apc_qp_info_t`` and ``<name>_apc_info_t``: the header template renders the structs
from them and the ctypes structures here are built from them, so the two cannot drift apart.
"""

from __future__ import annotations

import ctypes
import json
import subprocess
from pathlib import Path

import numpy as np

from apc_codegen.errors import NumericalError, ToolchainError, UsageError, describe
from apc_codegen.qp.controller import MODULES, StepResult

__all__ = ["build", "GeneratedController", "BuildError", "write_trajectory", "QP_INFO_FIELDS",
           "INFO_FIELDS", "INIT_CODES", "C_TYPES", "ctypes_struct", "codegen_info"]

#: Fields of the C struct ``<name>_apc_qp_info_t``: (name, C type, count, comment). A count
#: is a dimension of the design (``"NX"``, ``"NU"``, ``"ND"``, ``"NY"``) or None (a scalar).
QP_INFO_FIELDS = (
    ("solved", "int", None, "1: solved to the solver's tolerance, or polished"),
    ("status", "int", None, "the solver's own status code of its last call"),
    ("iterations", "int", None, "iterations in all"),
    ("polished", "int", None, "1: the verified exact solution on the solver's active set"),
)

#: Fields of the C struct ``<name>_apc_info_t``, as :data:`QP_INFO_FIELDS`.
INFO_FIELDS = (
    ("p_d", "qp_info", None, "P_d (7)"),
    ("p_r", "qp_info", None, "P_r (10)"),
    ("p_n", "qp_info", None, "P_N (14)"),
    ("fallback", "int", None, "1: P_N's solution was not usable, the shifted one (A.1) was"),
    ("fallback_count", "int", None, "consecutive steps on the shifted solution"),
    ("saturated", "int", None, "1: the control law's u lay outside U and was saturated to U"),
    ("t_observer_us", "double", None, "DOB (4) + P_d"),
    ("t_reference_us", "double", None, "P_r"),
    ("t_controller_us", "double", None, "P_N + control law (12)"),
    ("t_step_us", "double", None, "the whole step"),
    ("d_hat", "float", "ND", "disturbance estimate (4b)"),
    ("d_f", "float", "ND", "filtered estimate d_f^0 from P_d"),
    ("r_f", "float", "NY", "reachable reference r_f^0 from P_r"),
    ("x_bar0", "float", "NX", "nominal state x̄(0) of P_N"),
    ("u_bar0", "float", "NU", "nominal input ū(0) of P_N"),
    ("x_s", "float", "NX", "steady state of P_N"),
    ("u_s", "float", "NU", "steady input of P_N"),
    ("u_unsat", "float", "NU", "the control law (12) before the saturation to U"),
    ("input_excess", "float", None, "how far u_unsat lay outside U (0 inside)"),
)

#: Return codes of ``<name>_apc_init`` besides 0 (rendered into the header from here).
INIT_CODES = {"BUSY": -2, "SETUP_FAILED": -3}

#: The C type of each field type above; "float" is the design's precision.
C_TYPES = {"int": "int", "double": "double", "float": "{prefix}apc_float",
           "qp_info": "{prefix}apc_qp_info_t"}


def ctypes_struct(name: str, fields, real, dims: dict, structs: dict | None = None):
    """A ctypes structure from one of the field lists (``real``: c_double or c_float)."""
    base = {"int": ctypes.c_int, "double": ctypes.c_double, "float": real, **(structs or {})}
    members = [(f, base[kind] * dims[count] if count else base[kind])
               for f, kind, count, _ in fields]
    return type(name, (ctypes.Structure,), {"_fields_": members})


class BuildError(ToolchainError):
    """The generated C did not build (``detail``: make's whole output, shown under -v)."""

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


#: One library per folder and build (a rebuilt libapc.so is a new file): loading the same path
#: again would hand back the same handle anyway.
_LIBRARIES: dict[tuple, ctypes.CDLL] = {}


def _load(lib_path: Path) -> ctypes.CDLL:
    st = lib_path.stat()
    key = (str(lib_path.resolve()), st.st_ino, st.st_mtime_ns)
    if key not in _LIBRARIES:
        _LIBRARIES[key] = ctypes.CDLL(str(lib_path))
    return _LIBRARIES[key]


def codegen_info(folder: str | Path) -> dict:
    """What ``apc codegen`` wrote about a folder's C (codegen.json): prefix, backend, precision."""
    path = Path(folder) / "codegen.json"
    if not path.is_file():
        raise UsageError(f"{folder}: no codegen.json (a build of an older apc): regenerate it "
                         "with `apc codegen`")
    return json.loads(path.read_text())


def _result(u: np.ndarray, info: dict) -> StepResult:
    """The C info struct (as a dict, with the return code ``rc``) as the controllers' result."""
    qps = ("p_d", "p_r", "p_n")
    return StepResult(u=u, d_hat=info["d_hat"], d_f=info["d_f"], r_f=info["r_f"],
                      fallback=info["fallback"], no_solution=info["rc"] < 0,
                      fallback_count=info["fallback_count"], x_s=info["x_s"], u_s=info["u_s"],
                      iters={q: info[q]["iterations"] for q in qps},
                      status={q: info[q]["status"] for q in qps},
                      modules_us={m: info[f"t_{m}_us"] for m in MODULES},
                      u_unsat=info["u_unsat"], saturated=info["saturated"],
                      input_excess=info["input_excess"], detail=info)


class GeneratedController:
    """A generated C controller of one design, with the interface of the Python reference.

    Each instance has its own workspace in the folder's one loaded library; :meth:`close`
    releases it (DAQP's solver memory, or the OSQP backend's claim on the design's solvers).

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
        meta = codegen_info(folder)
        self.prefix, self.backend = meta["prefix"], meta["backend"]
        self.lib = _load(lib_path)
        self._ws = None
        try:
            design_hash = self.fn("apc_design_hash", restype=ctypes.c_char_p)()
        except AttributeError:
            raise UsageError(f"{lib_path} has no {self.prefix}apc_design_hash: a stale build "
                             "(regenerate it with `apc codegen`)") from None
        if design_hash.decode() != self.design["hash"]:
            raise UsageError(f"{lib_path} was built from another design than "
                             f"{folder}/design.json (run apc codegen again)")
        dims = self.design["dims"]
        self.nx, self.nu, self.nd, self.ny = dims["n"], dims["m"], dims["nd"], dims["p"]
        self.real = ctypes.c_double if self.fn("apc_float_size")() == 8 else ctypes.c_float
        self.dtype = np.float64 if self.real is ctypes.c_double else np.float32
        sizes = {"NX": self.nx, "NU": self.nu, "ND": self.nd, "NY": self.ny}
        qp_info = ctypes_struct("QpInfo", QP_INFO_FIELDS, self.real, sizes)
        self.Info = ctypes_struct("Info", INFO_FIELDS, self.real, sizes, {"qp_info": qp_info})
        if ctypes.sizeof(self.Info) != self.fn("apc_info_size")():
            raise UsageError(f"{lib_path} is a stale build (its apc_info_t differs from this "
                             "apc's): regenerate it with `apc codegen`")
        self._step = self.fn("apc_step")      # looked up once: step() runs at 30 Hz
        self._init(lib_path, z0)

    def fn(self, name: str, restype=ctypes.c_int):
        """The library's function ``<prefix><name>``, e.g. ``fn("apc_float_size")``."""
        f = getattr(self.lib, self.prefix + name)
        f.restype = restype
        return f

    def _init(self, lib_path: Path, z0) -> None:
        words = -(-self.fn("apc_workspace_size", ctypes.c_size_t)() // 8)
        ws = (ctypes.c_uint64 * words)()     # 8-byte aligned: doubles and pointers
        rc = self.fn("apc_init")(ws, self._z(z0))
        if rc == INIT_CODES["BUSY"]:
            raise UsageError(f"{lib_path}: the OSQP backend has one controller per design and "
                             "process (its solvers are OSQP's static workspaces) and another "
                             "one is live: close() it first, or generate with --backend daqp")
        if rc != 0:
            raise NumericalError(f"{lib_path}: {self.prefix}apc_init failed ({rc}): the solver "
                           "could not set a QP up")
        self._ws = ws

    def _vec(self, values, n):
        return (self.real * n)(*np.asarray(values, float).reshape(n))

    def _z(self, z0):
        return self._vec(np.zeros(self.nd) if z0 is None else z0, self.nd)

    def _workspace(self):
        if self._ws is None:
            raise RuntimeError("the controller is closed")
        return self._ws

    def reset(self, z0=None) -> None:
        """Restart Algorithm 1 from z(0) = ``z0`` (iteration caps are kept)."""
        self.fn("apc_reset", None)(self._workspace(), self._z(z0))

    def set_max_iter(self, qp: str, max_iter: int) -> None:
        """Cap the iterations of ``"p_d"``, ``"p_r"`` or ``"p_n"`` (tests force failures)."""
        k = ("p_d", "p_r", "p_n").index(qp)   # the order of <NAME>_APC_QP_D, _R, _N
        if self.fn("apc_set_max_iter")(self._workspace(), k, int(max_iter)) != 0:
            raise ValueError(f"bad max_iter {max_iter}")

    def step(self, x, r) -> StepResult:
        """One control step of the generated C, as a :class:`StepResult`.

        ``u`` lies in U (saturated in C). ``detail`` is the C info struct as a dict of arrays
        and numbers (``rc``, one dict per QP, the module times, ...).
        """
        u = (self.real * self.nu)()
        info = self.Info()
        rc = self._step(self._workspace(), self._vec(x, self.nx), self._vec(r, self.ny), u,
                        ctypes.byref(info))
        out = {"rc": rc}
        for name, kind, count, _ in INFO_FIELDS:
            value = getattr(info, name)
            if kind == "qp_info":
                out[name] = {f: bool(getattr(value, f)) if f in ("solved", "polished")
                             else getattr(value, f) for f, *_ in QP_INFO_FIELDS}
            elif count:
                out[name] = np.array(value[:], float)
            elif name in ("fallback", "saturated"):
                out[name] = bool(value)
            else:
                out[name] = float(value) if kind != "int" else value
        return _result(np.array(u[:], float), out)

    def close(self) -> None:
        """Release this instance's workspace (idempotent)."""
        if self._ws is not None:
            self.fn("apc_release", None)(self._ws)
            self._ws = None

    def __del__(self):
        try:
            self.close()
        except Exception:   # interpreter shutdown: the library may be gone
            pass
