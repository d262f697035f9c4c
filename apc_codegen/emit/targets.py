"""Embedded targets: the generated controller for a Cortex-M MCU, freestanding and static.

``apc codegen DESIGN --target cortex-m4f`` (or ``cortex-m7``) emits a folder whose Makefile
builds ``libapc.a`` with arm-none-eabi-gcc: no POSIX (time comes through the firmware's tick
hook, :c:func:`<name>_apc_set_tick_source`), no heap (DAQP's workspace is the one DAQP's own setup
computes at codegen, its constant matrices in flash, its iterates static arrays), only the DAQP
sources the design reaches, and an iteration cap per QP chosen from the target's time budget
(beyond it the certified shifted solution (A.1) is applied). The same folder builds a QEMU
harness that replays the recorded bench trajectory as constant data with an
instruction-counting timer, and the same sources for the host (the bit-identity check).

:func:`apc_codegen.bench.target.bench_target` is what ``apc bench`` does with such a folder.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from apc_codegen.emit.binding import BuildError
from apc_codegen.emit.codegen import (
    CodegenOptions,
    build_qps,
    daqp_context,
    render_templates,
    template_context,
    write_artifact,
    write_codegen_info,
)
from apc_codegen.emit.sources import daqp_sources
from apc_codegen.errors import ToolchainError, UsageError
from apc_codegen.qp.blocks import qp_blocks

__all__ = ["Target", "TARGETS", "generate_target", "build_target", "is_target_folder",
           "toolchain", "iteration_caps", "make"]

#: DAQP's sources that a design with a positive definite Hessian and plain inequality rows
#: reaches; templates/target/daqp_unused.c stands in for the rest.
DAQP_CORE = ("api.c", "auxiliary.c", "daqp.c", "factorization.c", "utils.c")

#: Files rendered for a target: (template, output, backends). Those under target/ are
#: target-only.
TARGET_TEMPLATES = (
    ("apc_controller.h.j2", "apc_controller.h", ("daqp",)),
    ("apc_workspace.h.j2", "apc_workspace.h", ("daqp",)),
    ("apc.h.j2", "apc.h", ("daqp",)),
    ("apc_controller.c.j2", "apc_controller.c", ("daqp",)),
    ("apc_backend.h.j2", "apc_backend.h", ("daqp",)),
    ("apc_data.h.j2", "apc_data.h", ("daqp",)),
    ("apc_data.c.j2", "apc_data.c", ("daqp",)),
    ("backend_daqp.c.j2", "apc_backend.c", ("daqp",)),
    ("daqp_workspace.h.j2", "apc_daqp_workspace.h", ("daqp",)),
    ("target/daqp_unused.c.j2", "daqp_unused.c", ("daqp",)),
    ("target/startup.c.j2", "startup.c", ("daqp",)),
    ("target/link.ld.j2", "link.ld", ("daqp",)),
    ("target/harness.h.j2", "harness.h", ("daqp",)),
    ("target/host_io.c.j2", "host_io.c", ("daqp",)),
    ("target/harness_main.c.j2", "harness_main.c", ("daqp",)),
    ("target/minimal_main.c.j2", "minimal_main.c", ("daqp",)),
    ("target/Makefile.j2", "Makefile", ("daqp",)),
    ("target/README.md.j2", "README.md", ("daqp",)),
)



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
#: design's QPs): a QP block of n variables and m rows costs about a0 + b0 n m (its LDP's
#: bounds at θ, DAQP's first iteration, the map back and the acceptance test) plus up to
#: a + b n m per further iteration; the rest of a step (observer, control law) costs about
#: `rest`. The iteration term is the *worst* one seen, not the median (5.4 n m on the M4F): an
#: iteration on a large working set also updates its factorization; the drone's lateral block
#: (14 x 106) took up to 12.4 k instructions per iteration on the M4F (float), 9.6 k on the M7
#: (double). The caps count each iteration `margin` times on top (the worst capped steps
#: under QEMU then stay within the budget).
COST = {"cortex-m4f": {"solve": (1500.0, 10.5), "iter": (1000.0, 7.8), "rest": 4000.0},
        "cortex-m7": {"solve": (1200.0, 8.5), "iter": (1000.0, 5.8), "rest": 4000.0},
        "margin": 1.25}


def iteration_caps(qps, blocks, target: Target) -> list[int]:
    """Per QP the largest iteration count that keeps a step within the target's budget.

    The static QPs P_d and P_r get n + m iterations each (more than an active set of these
    small projections ever needs); P_N gets what is left of the budget
    (``target.budget_us`` at ``target.clock_mhz``, CPI 1) after the fixed costs of
    :data:`COST`. ``blocks`` are each QP's blocks (:func:`~apc_codegen.qp.blocks.qp_blocks`),
    which share its cap,
    so a capped solve costs every block's fixed part and at most the cap's iterations of its
    most expensive block.
    """
    cost = COST[target.name]
    (a0, b0), (a, b) = cost["solve"], cost["iter"]
    small = [q.n_var + q.n_con for q in qps[:2]]
    left = target.budget_us * target.clock_mhz - cost["rest"]
    per_iter = []
    for k, q in enumerate(qps):
        works = [blk.work for blk in blocks[k]]
        per_iter.append(max(a + b * w for w in works))
        left -= sum(a0 + b0 * w for w in works) + (small[k] * per_iter[k] if k < 2 else 0.0)
    return small + [max(1, int(left // (COST["margin"] * per_iter[2])))]


def generate_target(art, out_dir, target: str, **override) -> list[Path]:
    """Emit the controller of ``art`` for ``target`` into ``out_dir``; returns the files."""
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
        raise UsageError(f"--target {target}: only the daqp backend runs without a heap "
                              f"(the design asks for {opts.backend!r}; pass --backend daqp)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("osqp", "daqp", "obj", "host"):
        shutil.rmtree(out / stale, ignore_errors=True)
    for stale in ("bench_main.c", "libapc.so", "bench"):
        (out / stale).unlink(missing_ok=True)
    qps = build_qps(art, opts)
    qp_list = [qps[k] for k in ("p_d", "p_r", "p_n")]
    blocks = [qp_blocks(q) for q in qp_list]
    context = {**template_context(art, qps, opts), "target": target,
               "cpu_flags": tgt.cpu_flags, "qemu_machine": tgt.qemu_machine,
               "clock_mhz": tgt.clock_mhz, "budget_us": tgt.budget_us,
               "flash_origin": tgt.flash_origin, "flash_kb": tgt.flash_kb,
               "ram_origin": tgt.ram_origin, "ram_kb": tgt.ram_kb, "timer": tgt.timer,
               "icount_shift": tgt.icount_shift,
               "ticks_per_instruction": tgt.ticks_per_instruction, "mcu": tgt.mcu,
               "daqp_sources": DAQP_CORE, "caps": iteration_caps(qp_list, blocks, tgt)}
    context.update(daqp_context(context, qps, opts, out))
    written = [out / "daqp_render.c", *render_templates(context, out, TARGET_TEMPLATES)]
    csrc = daqp_sources()
    for sub, names in (("src", DAQP_CORE), ("include", None)):
        files = ([csrc / sub / n for n in names] if names
                 else sorted((csrc / sub).glob("*.h")))
        for src in files:
            dst = out / "daqp" / sub / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
            written.append(dst)
    written.append(write_artifact(art, out))
    written.append(write_codegen_info(context, out))
    (out / "target.json").write_text(json.dumps(
        {"target": target, "float_type": opts.float_type, "clock_mhz": tgt.clock_mhz,
         "budget_us": tgt.budget_us, "iteration_caps": context["caps"],
         "blocks": {b["key"]: [b["n"], b["m"]] for b in context["blocks"]},
         "qemu_machine": tgt.qemu_machine, "icount_shift": tgt.icount_shift,
         "ticks_per_instruction": tgt.ticks_per_instruction}, indent=1) + "\n")
    written.append(out / "target.json")
    return sorted(written)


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


def require_toolchain() -> dict:
    """:func:`toolchain`, or a :class:`ToolchainError` that says how to install it."""
    versions = toolchain()
    if versions is None:
        raise ToolchainError("arm-none-eabi-gcc or qemu-system-arm is not installed (Debian: "
                             "apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi "
                             "qemu-system-arm)")
    return versions


def make(folder: Path, *goals: str) -> None:
    res = subprocess.run(["make", "-s", "-C", str(folder), "-j2", *goals],
                         capture_output=True, text=True)
    if res.returncode != 0:
        out = f"{res.stdout}{res.stderr}"
        first = next((ln for ln in out.splitlines() if "error" in ln.lower()), out[-200:])
        raise BuildError(f"{folder}: make {' '.join(goals)} failed: {first.strip()[:200]}", out)


def build_target(folder: str | Path) -> Path:
    """``make`` in a target folder: libapc.a and minimal.elf; returns libapc.a."""
    require_toolchain()
    make(Path(folder))
    return Path(folder) / "libapc.a"
