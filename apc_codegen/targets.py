"""Embedded targets: the generated controller for a Cortex-M MCU, freestanding and static.

``apc codegen DESIGN --target cortex-m4f`` (or ``cortex-m7``) emits a folder whose Makefile
builds ``libapc.a`` with arm-none-eabi-gcc: no POSIX (time comes through the firmware's tick
hook, :c:func:`apc_set_tick_source`), no heap (DAQP's workspace is the one DAQP's own setup
computes at codegen, its constant matrices in flash, its iterates static arrays), only the DAQP
sources the design reaches, and an iteration cap per QP chosen from the target's time budget
(beyond it the certified shifted solution (A.1) is applied). The same folder builds a QEMU
harness that replays the recorded bench trajectory as constant data with an
instruction-counting timer, and the same sources for the host (the bit-identity check).

:func:`bench_target` is what ``apc bench`` does with such a folder.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jinja2
import numpy as np

from .errors import ApcError, DesignFileError

__all__ = ["Target", "TARGETS", "generate_target", "build_target", "is_target_folder",
           "toolchain", "bench_target", "iteration_caps"]

#: DAQP's sources that a design with a positive definite Hessian and plain inequality rows
#: reaches; templates/target/daqp_unused.c stands in for the rest.
DAQP_CORE = ("api.c", "auxiliary.c", "daqp.c", "factorization.c", "utils.c")

#: DAQP features that a design may reach (daqp_render.c reports them) and their source.
FEATURE_SOURCES = {"prox": "daqp_prox.c"}

#: Files rendered for a target: (template, output). Those under target/ are target-only.
TARGET_TEMPLATES = (
    ("apc_controller.h.j2", "apc_controller.h"),
    ("apc_controller.c.j2", "apc_controller.c"),
    ("apc_backend.h.j2", "apc_backend.h"),
    ("apc_data.h.j2", "apc_data.h"),
    ("target/backend_daqp_static.c.j2", "apc_backend.c"),
    ("target/daqp_unused.c.j2", "daqp_unused.c"),
    ("target/daqp_render.c.j2", "daqp_render.c"),
    ("target/startup.c.j2", "startup.c"),
    ("target/link.ld.j2", "link.ld"),
    ("target/harness.h.j2", "harness.h"),
    ("target/host_io.c.j2", "host_io.c"),
    ("target/harness_main.c.j2", "harness_main.c"),
    ("target/minimal_main.c.j2", "minimal_main.c"),
    ("target/Makefile.j2", "Makefile"),
    ("target/README.md.j2", "README.md"),
)

MODULES = ("observer", "reference", "controller", "step")


@dataclass(frozen=True)
class Target:
    """One MCU class and the QEMU machine that stands in for it."""

    name: str
    cpu_flags: str
    float_type: str
    qemu_machine: str
    #: The clock at which instructions are turned into time (CPI 1 assumed).
    clock_mhz: float
    flash_origin: str
    flash_kb: int
    ram_origin: str
    ram_kb: int
    timer: str               # "stm32" (TIM2) or "cmsdk" (MPS2 timer 0)
    icount_shift: int
    ticks_per_instruction: float
    #: Real-time budget of one step; the iteration caps are chosen from it.
    budget_us: float = 2000.0
    mcu: str = ""


TARGETS = {
    "cortex-m4f": Target(
        "cortex-m4f", "-mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard", "float",
        "netduinoplus2", 168.0, "0x08000000", 1024, "0x20000000", 128, "stm32", 0, 1.0,
        mcu="STM32F405 (Crazyflie 2.1, Pixhawk FMUv2-v4)"),
    "cortex-m7": Target(
        "cortex-m7", "-mcpu=cortex-m7 -mthumb -mfpu=fpv5-d16 -mfloat-abi=hard", "double",
        "mps2-an500", 216.0, "0x00000000", 4096, "0x20000000", 256, "cmsdk", 6, 1.6,
        mcu="STM32F7/H7 (Pixhawk FMUv5/v6)"),
}

#: Cost of a DAQP solve in instructions, fitted to `apc bench` runs under QEMU (the drone
#: design's three QPs, without caps): a QP of n variables and m rows costs about
#: a0 + b0 n m (the update of the LDP's vectors and the check) plus a + b n m per iteration
#: (the feasibility scan over the rows dominates); the rest of a step (observer, control law)
#: costs about `rest`. These are averages; an iteration that removes constraints or refines
#: costs more, so the caps count each iteration `margin` times (the worst capped steps under
#: QEMU then stay within the budget).
COST = {"cortex-m4f": {"solve": (2200.0, 18.1), "iter": (480.0, 5.1), "rest": 4000.0},
        "cortex-m7": {"solve": (1600.0, 16.0), "iter": (510.0, 3.9), "rest": 4000.0},
        "margin": 1.25}


def iteration_caps(qps, target: Target) -> list[int]:
    """Per QP the largest iteration count that keeps a step within the target's budget.

    The static QPs P_d and P_r get n + m iterations each (more than an active set of these
    small projections ever needs); P_N gets what is left of the budget
    (``target.budget_us`` at ``target.clock_mhz``, CPI 1) after the fixed costs of
    :data:`COST`.
    """
    cost = COST[target.name]
    (a0, b0), (a, b) = cost["solve"], cost["iter"]
    small = [q.n_var + q.n_con for q in qps[:2]]
    left = target.budget_us * target.clock_mhz - cost["rest"]
    for k, q in enumerate(qps):
        nm = q.n_var * q.n_con
        left -= a0 + b0 * nm + (small[k] * (a + b * nm) if k < 2 else 0.0)
    pn = qps[2]
    per_iter = COST["margin"] * (a + b * pn.n_var * pn.n_con)
    return small + [max(1, int(left // per_iter))]


def generate_target(art, out_dir, target: str, **override) -> list[Path]:
    """Emit the controller of ``art`` for ``target`` into ``out_dir``; returns the files."""
    from .codegen import (CodegenOptions, build_qps, daqp_sources, template_context,
                          template_dir, write_artifact)
    tgt = TARGETS[target]
    if override.get("float_type") is None:
        override["float_type"] = tgt.float_type
    if override["float_type"] == "float" and override.get("accept_tol") is None:
        # Set and verified for float (apc bench's violations and fallbacks): the certified rows
        # can be checked in single precision only to about 1e-5 (rounding of A z), so 1e-6
        # rejected a third of DAQP's correct solutions; P_N's back-off stays 1e-4 (smaller
        # back-offs made DAQP report the thin rows of D_s infeasible in float).
        override["accept_tol"] = 1e-5
    opts = CodegenOptions.from_artifact(art, **override)
    if opts.backend != "daqp":
        raise DesignFileError(f"--target {target}: only the daqp backend runs without a heap "
                              f"(the design asks for {opts.backend!r}; pass --backend daqp)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("osqp", "daqp", "obj", "host"):
        shutil.rmtree(out / stale, ignore_errors=True)
    for stale in ("bench_main.c", "libapc.so", "bench"):
        (out / stale).unlink(missing_ok=True)
    qps = build_qps(art, opts)
    single = opts.float_type == "float"
    qp_list = [qps[k] for k in ("p_d", "p_r", "p_n")]
    context = {**template_context(art, qps, opts), "target": target,
               "cpu_flags": tgt.cpu_flags, "qemu_machine": tgt.qemu_machine,
               "clock_mhz": tgt.clock_mhz, "budget_us": tgt.budget_us,
               "flash_origin": tgt.flash_origin, "flash_kb": tgt.flash_kb,
               "ram_origin": tgt.ram_origin, "ram_kb": tgt.ram_kb, "timer": tgt.timer,
               "icount_shift": tgt.icount_shift,
               "ticks_per_instruction": tgt.ticks_per_instruction, "mcu": tgt.mcu,
               "daqp_sources": DAQP_CORE, "daqp_features": (),
               "primal_tol": "(c_float)1e-6" if single else "1e-9",
               "caps": iteration_caps(qp_list, tgt)}
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(template_dir())),
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True, keep_trailing_newline=True)

    def render() -> list[Path]:
        paths = []
        for template, output in TARGET_TEMPLATES:
            path = out / output
            path.write_text(env.get_template(template).render(template=template, **context))
            paths.append(path)
        return paths

    # DAQP's setup (at codegen, in the target's precision) tells which of its features the
    # design reaches; only their sources are compiled in.
    render()
    workspace = render_workspace(out)
    features = tuple(sorted(set(re.findall(r"/\* feature: (\w+) \*/", workspace.read_text()))))
    context["daqp_features"] = features
    context["daqp_sources"] = DAQP_CORE + tuple(FEATURE_SOURCES[f] for f in features)
    written = render() + [workspace]
    csrc = daqp_sources()
    for sub, names in (("src", context["daqp_sources"]), ("include", None)):
        files = ([csrc / sub / n for n in names] if names
                 else sorted((csrc / sub).glob("*.h")))
        for src in files:
            dst = out / "daqp" / sub / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            written.append(dst)
    written.append(write_artifact(art, out))
    (out / "target.json").write_text(json.dumps(
        {"target": target, "float_type": opts.float_type, "clock_mhz": tgt.clock_mhz,
         "budget_us": tgt.budget_us, "iteration_caps": context["caps"],
         "daqp_features": list(features),
         "qemu_machine": tgt.qemu_machine, "icount_shift": tgt.icount_shift,
         "ticks_per_instruction": tgt.ticks_per_instruction}, indent=1) + "\n")
    written.append(out / "target.json")
    return sorted(written)


def render_workspace(out: Path) -> Path:
    """Run daqp_render.c on the host (all of DAQP, in double) into apc_daqp_workspace.h."""
    from .codegen import daqp_sources
    csrc = daqp_sources()
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "daqp_render"
        # Double precision whatever the target's (see daqp_render.c).
        cmd = ["cc", "-std=c99", "-O2", "-ffp-contract=off", f"-I{out}", f"-I{csrc / 'include'}", str(out / "daqp_render.c"),
               *map(str, sorted((csrc / "src").glob("*.c"))), "-lm", "-o", str(exe)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise ApcError(f"{out}: compiling daqp_render.c failed: {res.stderr.strip()[-300:]}")
        res = subprocess.run([str(exe)], capture_output=True, text=True)
        if res.returncode != 0:
            raise ApcError(f"{out}: {res.stderr.strip()[-300:]}")
    path = out / "apc_daqp_workspace.h"
    path.write_text(res.stdout)
    return path


def is_target_folder(folder: Path) -> bool:
    return (Path(folder) / "target.json").is_file()


def toolchain() -> dict | None:
    """Versions of arm-none-eabi-gcc and qemu-system-arm, or None if either is missing."""
    versions = {}
    for tool in ("arm-none-eabi-gcc", "qemu-system-arm"):
        if shutil.which(tool) is None:
            return None
        res = subprocess.run([tool, "--version"], capture_output=True, text=True)
        versions[tool] = res.stdout.splitlines()[0].strip() if res.stdout else "?"
    return versions


def _make(folder: Path, *goals: str) -> None:
    res = subprocess.run(["make", "-s", "-C", str(folder), "-j2", *goals],
                         capture_output=True, text=True)
    if res.returncode != 0:
        from .binding import BuildError
        out = f"{res.stdout}{res.stderr}"
        first = next((ln for ln in out.splitlines() if "error" in ln.lower()), out[-200:])
        raise BuildError(f"{folder}: make {' '.join(goals)} failed: {first.strip()[:200]}", out)


def build_target(folder: str | Path) -> Path:
    """``make`` in a target folder: libapc.a and minimal.elf; returns libapc.a."""
    if toolchain() is None:
        raise ApcError("arm-none-eabi-gcc or qemu-system-arm is not installed (Debian: apt-get "
                       "install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
    _make(Path(folder))
    return Path(folder) / "libapc.a"


def _section_sizes(elf: Path) -> dict:
    res = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True, text=True,
                         check=True)
    sizes = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


def _has_allocator(elf: Path) -> bool:
    res = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                         check=True)
    names = {ln.split()[-1] for ln in res.stdout.splitlines() if ln.strip()}
    return bool(names & {"malloc", "_malloc_r", "calloc", "_calloc_r", "realloc"})


def write_trajectory_header(path: Path, z0, xs, rs) -> Path:
    """The recorded trajectory as constant data of the harness (decimal, round-trip exact)."""
    xs, rs = np.atleast_2d(xs), np.atleast_2d(rs)
    rows = [", ".join(repr(float(v)) for v in np.r_[x, r]) for x, r in zip(xs, rs)]
    text = ("/* Do not edit: the bench trajectory of apc bench (x, r per step). */\n"
            "#ifndef TRAJECTORY_H\n#define TRAJECTORY_H\n\n#include \"apc_controller.h\"\n\n"
            f"#define TRAJ_STEPS {len(xs)}\n"
            "static const apc_float TRAJ_Z0[APC_ND] = {"
            + ", ".join(repr(float(v)) for v in z0) + "};\n"
            "static const apc_float TRAJ_XR[TRAJ_STEPS * (APC_NX + APC_NY)] = {\n    "
            + ",\n    ".join(rows) + "\n};\n\n#endif /* TRAJECTORY_H */\n")
    path.write_text(text)
    return path


def _parse(text: str, nu: int) -> tuple[list[dict], dict]:
    rows, end = [], None
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "F":
            raise ApcError(f"the harness faulted: {line}")
        if parts[0] == "S":
            v = [int(p) for p in parts[1:13]]
            rows.append({"k": v[0], "ticks": v[1:5], "it": v[5:8], "ok": v[8:11],
                         "fallback": v[11], "u": parts[13:13 + nu]})
        elif parts[0] == "E":
            end = {"stack_peak": int(parts[1]), "heap": int(parts[2])}
    if end is None:
        raise ApcError("the harness did not finish (no end line)")
    return rows, end


def _run_qemu(folder: Path, elf: str, tgt: Target, nu: int) -> tuple[list[dict], dict]:
    cmd = ["qemu-system-arm", "-M", tgt.qemu_machine, "-nographic", "-monitor", "none",
           "-serial", "none", "-semihosting-config", "enable=on,target=native",
           "-icount", f"shift={tgt.icount_shift}", "-kernel", str(folder / elf)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        raise ApcError(f"QEMU {tgt.qemu_machine} ran {elf} with exit {res.returncode}: "
                       f"{(res.stdout + res.stderr).strip()[-200:]}")
    return _parse(res.stdout + res.stderr, nu)   # QEMU's semihosting console is stderr


def _stats(values) -> dict:
    v = np.asarray(values, float)
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def _module_stats(rows: list[dict], tgt: Target, caps: list[int]) -> dict:
    out = {}
    for i, module in enumerate(MODULES):
        instr = [r["ticks"][i] / tgt.ticks_per_instruction for r in rows]
        st = _stats(instr)
        entry = {f"instructions_{k}": round(v) for k, v in st.items()}
        entry.update({f"{k}_us": v / tgt.clock_mhz for k, v in st.items()})
        if i < 3:
            it = [r["it"][i] for r in rows]
            entry.update(iters_p50=float(np.percentile(it, 50)),
                         iters_p99=float(np.percentile(it, 99)), iters_max=float(max(it)),
                         unsolved=int(sum(r["ok"][i] != 1 for r in rows)),
                         capped=int(sum(r["it"][i] >= caps[i] for r in rows)))
        else:
            entry.update(iters_p50=None, iters_p99=None, iters_max=None,
                         unsolved=int(sum(r["fallback"] for r in rows)))
        out[module] = entry
    return out


def _closed_loop(art, double_folder: Path, target_folder: Path, steps: int, seed: int) -> dict:
    """Both controllers on the linear model, each in its own closed loop, the same scenario."""
    from .binding import GeneratedController
    from .sim import random_scenario
    sc = random_scenario(art, steps, seed)
    ref = GeneratedController(double_folder, sc.z0)
    tgt = GeneratedController(target_folder, sc.z0)
    x_ref, x_tgt = sc.x0.astype(float).copy(), sc.x0.astype(float).copy()
    rec = {"x": [], "r": []}
    du, viol, worst, fallbacks = 0.0, 0, 0.0, 0
    du_before, first_fallback = 0.0, None
    for k in range(steps):
        u_ref, _ = ref.step(x_ref, sc.r[k])
        u_tgt, info = tgt.step(x_tgt, sc.r[k])
        rec["x"].append(x_ref.copy())
        rec["r"].append(np.array(sc.r[k], float))
        du = max(du, float(np.max(np.abs(u_tgt - u_ref))))
        v = max(0.0, float(np.max(art.X.A @ x_tgt - art.X.b)),
                float(np.max(art.U.A @ u_tgt - art.U.b)))
        worst = max(worst, v)
        viol += v > 1e-6
        fallbacks += info["fallback"]
        if info["fallback"] and first_fallback is None:
            first_fallback = k
        if first_fallback is None:
            du_before = du
        x_ref = art.A @ x_ref + art.B @ u_ref + art.Bd @ sc.d[k]
        x_tgt = art.A @ x_tgt + art.B @ u_tgt + art.Bd @ sc.d[k]
    ref.close()
    tgt.close()
    return {"z0": sc.z0, "x": np.array(rec["x"]), "r": np.array(rec["r"]),
            "max_abs_du_vs_double": du, "violations": int(viol),
            "max_constraint_violation": worst, "fallback_steps": int(fallbacks),
            "max_abs_du_vs_double_before_fallback": du_before, "first_fallback_step": first_fallback}


def bench_target(folder: str | Path, steps: int = 2000, out_dir: str | Path | None = None,
                 seed: int = 1) -> dict:
    """Run a target folder's harness under QEMU; memory, instructions, identity, accuracy.

    The trajectory is the host double build's closed loop on the linear model (as for the
    host bench); the harness replays it on QEMU with the iteration caps and without them, and
    ``host/replay`` (the same sources for this machine) replays it for the bit-identity check.
    ``max_abs_du_vs_double`` and ``violations`` come from the closed loop of the target's
    sources (built for the host: bit-identical to QEMU, which ``host_identical`` checks) beside
    the host double build.
    """
    from .binding import build
    from .codegen import generate
    from .design import load_artifact
    folder = Path(folder)
    versions = toolchain()
    if versions is None:
        raise ApcError("arm-none-eabi-gcc or qemu-system-arm is not installed (Debian: apt-get "
                       "install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
    meta = json.loads((folder / "target.json").read_text())
    tgt, caps = TARGETS[meta["target"]], meta["iteration_caps"]
    art = load_artifact(folder)
    out = Path(out_dir) if out_dir else folder / "bench_out"
    out.mkdir(parents=True, exist_ok=True)
    double = out / "host-double"
    if not (double / "libapc.so").exists() or \
            json.loads((double / "design.json").read_text())["hash"] != art.hash:
        generate(art, double, backend="daqp", float_type="double")
        build(double)
    _make(folder, "host/libapc.so")
    loop = _closed_loop(art, double, folder / "host", steps, seed)
    write_trajectory_header(folder / "trajectory.h", loop["z0"], loop["x"], loop["r"])
    _make(folder, "all", "harness", "host/replay")
    nu = art.m
    rows, end = _run_qemu(folder, "harness.elf", tgt, nu)
    rows_nocap, _ = _run_qemu(folder, "harness_nocap.elf", tgt, nu)
    res = subprocess.run([str(folder / "host" / "replay")], capture_output=True, text=True,
                         check=True)
    host_rows, _ = _parse(res.stdout, nu)
    identical = len(host_rows) == len(rows) == steps and all(
        a["u"] == b["u"] and a["it"] == b["it"] for a, b in zip(rows, host_rows))
    sizes = _section_sizes(folder / "minimal.elf")
    flash = sum(sizes.get(s, 0) for s in (".text", ".ARM.exidx", ".data"))
    static_ram = sizes.get(".data", 0) + sizes.get(".bss", 0)
    modules = _module_stats(rows, tgt, caps)
    nocap = _module_stats(rows_nocap, tgt, [10 ** 9] * 3)
    capped = int(sum(any(r["it"][i] >= caps[i] for i in range(3)) for r in rows))
    result = {
        "design": art.name, "backend": "daqp", "target": tgt.name, "mcu": tgt.mcu,
        "float_type": meta["float_type"], "steps": steps, "repeats_timed": 1,
        "modules": modules, "peers": [],
        "flash_bytes": flash, "ram_bytes": static_ram + end["stack_peak"],
        "ram": {"data": sizes.get(".data", 0), "bss": sizes.get(".bss", 0),
                "stack_peak": end["stack_peak"]},
        "heap_bytes": end["heap"] + (1 if _has_allocator(folder / "harness.elf") else 0),
        "iteration_caps": dict(zip(("p_d", "p_r", "p_n"), caps)),
        "capped_steps": capped,
        "worst_step_instructions": {"with_cap": modules["step"]["instructions_max"],
                                    "without_cap": nocap["step"]["instructions_max"]},
        "without_cap": {m: {k: v for k, v in st.items() if k.startswith("instr")}
                        for m, st in nocap.items()},
        "budget_instructions": round(tgt.budget_us * tgt.clock_mhz),
        "host_identical": bool(identical),
        "max_abs_du_vs_double": loop["max_abs_du_vs_double"],
        # Until the first fallback (A.1) of the target's loop: afterwards the two closed loops
        # follow different, both certified, trajectories.
        "max_abs_du_vs_double_before_fallback": loop["max_abs_du_vs_double_before_fallback"],
        "first_fallback_step": loop["first_fallback_step"],
        "violations": loop["violations"],
        "max_constraint_violation": loop["max_constraint_violation"],
        "fallback_steps": loop["fallback_steps"],
        "clock_mhz": tgt.clock_mhz, "cpi_assumed": 1.0,
        "qemu": {"machine": tgt.qemu_machine, "icount_shift": tgt.icount_shift,
                 "ticks_per_instruction": tgt.ticks_per_instruction},
        "toolchain": versions,
    }
    from .bench import machine
    result["machine"] = machine()
    result["figures"] = [str(p) for p in _histogram(rows, result, tgt, out)]
    (out / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def _histogram(rows: list[dict], result: dict, tgt: Target, out: Path) -> list[Path]:
    """Per-module histograms in instructions, with µs at the target's clock (CPI 1) on top."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(MODULES), 1, figsize=(7, 8), sharex=True)
    data = {m: np.array([r["ticks"][i] / tgt.ticks_per_instruction for r in rows])
            for i, m in enumerate(MODULES)}
    lo = max(10.0, min(float(v.min()) for v in data.values()))
    hi = max(float(data["step"].max()), result["budget_instructions"]) * 1.3
    bins = np.logspace(math.log10(lo), math.log10(hi), 80)
    for i, (ax, (module, v)) in enumerate(zip(axes, data.items())):
        ax.hist(np.maximum(v, lo), bins=bins, color="0.5" if module == "step" else "C0")
        ax.axvline(result["budget_instructions"], color="C3", ls="--", lw=1)
        st = result["modules"][module]
        ax.set_title(f"{module}: p50 {st['instructions_p50']:,} / p99 {st['instructions_p99']:,}"
                     f" / max {st['instructions_max']:,} instructions", fontsize=9)
        ax.set_ylabel("steps")
        ax.set_xscale("log")
        if i == 0:
            top = ax.secondary_xaxis("top", functions=(lambda x: x / tgt.clock_mhz,
                                                       lambda t: t * tgt.clock_mhz))
            top.set_xlabel(f"µs at {tgt.clock_mhz:g} MHz, CPI 1.0 assumed", fontsize=8)
    axes[-1].set_xlabel(f"instructions per step under QEMU {tgt.qemu_machine} (dashed: the "
                        f"budget, {tgt.budget_us:g} µs)")
    fig.suptitle(f"{result['design']} on {tgt.name} ({result['float_type']}) — "
                 f"{len(rows)} steps", fontsize=10)
    fig.tight_layout()
    path = out / "histogram.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
