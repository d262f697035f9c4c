"""Where a generated controller runs: the host (:data:`HOST`) or a Cortex-M MCU
(:data:`TARGETS`), freestanding and static.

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

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from apc_codegen.emit.binding import BuildError
from apc_codegen.errors import ToolchainError, UsageError

__all__ = ["Target", "HOST", "TARGETS", "target_named", "build_target", "is_target_folder",
           "toolchain", "iteration_caps", "make"]

#: DAQP's sources that a design with a positive definite Hessian and plain inequality rows
#: reaches; templates/target/daqp_unused.c stands in for the rest.
DAQP_CORE = ("api.c", "auxiliary.c", "daqp.c", "factorization.c", "utils.c")


@dataclass(frozen=True)
class Target:
    """Where the generated controller runs: the host (this machine, with its C compiler and
    an allocator) or one MCU class and the QEMU machine that stands in for it."""

    name: str
    cpu_flags: str = ""
    float_type: str = "double"
    qemu_machine: str = ""
    #: The clock at which instructions are turned into time (CPI 1 assumed).
    clock_mhz: float = 0.0
    flash_origin: str = ""
    flash_kb: int = 0
    ram_origin: str = ""
    ram_kb: int = 0
    timer: str = ""          # "stm32" (TIM2) or "cmsdk" (MPS2 timer 0)
    icount_shift: int = 0
    ticks_per_instruction: float = 1.0
    #: Real-time budget of one step; the iteration caps are chosen from it.
    budget_us: float = 2000.0
    mcu: str = ""
    #: ``host`` or ``mcu`` (freestanding, static, built with arm-none-eabi-gcc).
    kind: str = "mcu"
    #: DAQP's sources compiled in (all of them on the host).
    daqp_sources: tuple[str, ...] = DAQP_CORE


#: This machine: any backend, DAQP's iteration limit, its whole library.
HOST = Target("host", kind="host", daqp_sources=())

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


def target_named(name: str) -> Target:
    """``host`` or an MCU of :data:`TARGETS`, or a :class:`UsageError` naming them."""
    if name == "host":
        return HOST
    if name not in TARGETS:
        raise UsageError(f"--target {name!r}: expected one of {['host', *TARGETS]}")
    return TARGETS[name]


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
