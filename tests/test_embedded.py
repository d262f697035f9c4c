"""The controller on a Cortex-M4F under QEMU: freestanding, static, bit-identical to the host.

Both reference designs are generated for cortex-m4f (single precision), built with
arm-none-eabi-gcc, run under QEMU netduinoplus2 with an instruction-counting timer, and compared
with the same sources built for this machine and with the host double build. Without the
toolchain (a machine without root) the tests skip with one line; `.ci/run` installs it.
"""

import json
import subprocess
from collections import Counter

import pytest

from apc_codegen.bench.target import bench_target
from apc_codegen.design.artifact import load_artifact
from apc_codegen.emit import generate
from apc_codegen.emit.binding import GeneratedController
from apc_codegen.emit.targets import TARGETS, build_target, toolchain
from apc_codegen.qp import problems
from apc_codegen.sim.closed_loop import run
from apc_codegen.sim.scenarios import random_scenario

pytestmark = pytest.mark.skipif(
    toolchain() is None, reason="arm-none-eabi-gcc / qemu-system-arm not installed (apt-get "
    "install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm; .ci/run does)")

STEPS = 300
DAQP_EXIT_ITERLIMIT = -4   # DAQP's exit flag of a solve its iteration cap ended


@pytest.fixture(scope="module")
def benched(paper_design, drone_design, tmp_path_factory):
    """bench_target of each design on cortex-m4f, once per module."""
    arts = {"paper_example": paper_design.artifact(), "drone": drone_design.artifact()}
    cache = {}

    def get(name):
        if name not in cache:
            root = tmp_path_factory.mktemp("m4f")
            folder = root / name
            generate(arts[name], folder, target="cortex-m4f")
            build_target(folder)
            cache[name] = folder, bench_target(folder, steps=STEPS, out_dir=root / "bench")
        return cache[name]
    return get


def test_target_sources_are_freestanding_and_static(benched):
    folder, _ = benched("paper_example")
    c = (folder / "apc_controller.c").read_text()
    for posix in ("_POSIX_C_SOURCE", "clock_gettime", "<time.h>", "sched.h", "fopen"):
        assert posix not in c, posix
    for name in ("apc_backend.c", "harness_main.c", "minimal_main.c", "startup.c"):
        text = (folder / name).read_text()
        assert "malloc(" not in text and "fopen(" not in text, name
    assert "typedef float paper_example_apc_float;" in (folder / "apc_controller.h").read_text()
    assert "apc_set_tick_source" in (folder / "apc_controller.h").read_text()
    # Only the DAQP sources the design reaches are compiled in.
    srcs = {p.name for p in (folder / "daqp" / "src").glob("*.c")}
    assert not srcs & {"bnb.c", "avi.c", "hierarchical.c", "presolve.c", "eq_elim.c"}
    meta = json.loads((folder / "target.json").read_text())
    assert meta["target"] == "cortex-m4f" and meta["float_type"] == "float"
    # No allocator is linked into the firmware at all.
    nm = subprocess.run(["arm-none-eabi-nm", str(folder / "minimal.elf")], capture_output=True,
                        text=True, check=True).stdout.split()
    assert not {"malloc", "_malloc_r", "calloc", "free"} & set(nm)


def test_target_codegen_is_byte_identical(benched, paper_design, tmp_path):
    folder, _ = benched("paper_example")
    again = tmp_path / "again"
    generate(paper_design.artifact(), again, target="cortex-m4f")
    for path in sorted(again.rglob("*")):
        if path.is_file():
            assert path.read_bytes() == (folder / path.relative_to(again)).read_bytes(), path


@pytest.mark.parametrize("design", ["paper_example", "drone"])
def test_runs_under_qemu_bit_identical_without_heap(benched, design):
    _, r = benched(design)
    assert r["target"] == "cortex-m4f" and r["float_type"] == "float" and r["steps"] == STEPS
    assert r["host_identical"] is True
    assert r["heap_bytes"] == 0
    assert r["violations"] == 0 and r["max_constraint_violation"] <= 1e-6
    assert 0 < r["flash_bytes"] and 0 < r["ram"]["stack_peak"] < r["ram_bytes"]
    for module in ("observer", "reference", "controller", "step"):
        st = r["modules"][module]
        assert 0 < st["instructions_p50"] <= st["instructions_p99"] <= st["instructions_max"]
    assert r["capped_steps"] >= 0
    worst = r["worst_step_instructions"]
    assert worst["with_cap"] <= worst["without_cap"]
    assert r["budget_instructions"] == round(2000 * TARGETS["cortex-m4f"].clock_mhz)


def test_paper_example_float_accuracy_and_budget(benched):
    _, r = benched("paper_example")
    assert r["max_abs_du_vs_double"] <= 1e-2
    assert r["double_same_caps_fallback_steps"] == 0
    assert r["fallback_steps"] == 0 and r["capped_steps"] == 0
    assert r["modules"]["step"]["instructions_max"] <= r["budget_instructions"]
    assert r["flash_bytes"] <= 64 * 1024 and r["ram_bytes"] <= 16 * 1024


def test_drone_float_accuracy(benched):
    # One step at a time the float controller is close to the double one; in closed loop a
    # single fallback step (A.1) puts the two trajectories apart, so the bound is checked over
    # the steps before the first fallback of either (bench_target reports both).
    folder, r = benched("drone")
    assert r["max_abs_du_vs_double_before_fallback"] <= 1e-2
    # Its fallbacks are the iteration caps' (the 2 ms budget) more than the precision's: the
    # same blocks under the same caps in double fall back nearly as often (20 against 27 of
    # 2000; with no weight on the attitude states in Q, float fell back on 488).
    assert r["fallback_steps"] <= 1.5 * r["double_same_caps_fallback_steps"] + 2
    # The footprint of a Crazyflie-class MCU: P_N solved as its two channels' blocks, the
    # codegen-only H and A of the QPs out of flash, 16-bit indices.
    assert r["flash_bytes"] <= 64 * 1024 and r["ram_bytes"] <= 16 * 1024
    # The caps hold the 2 ms budget on the steps that reach them (the cost model's worst case).
    assert r["modules"]["step"]["instructions_max"] <= r["budget_instructions"]
    blocks = json.loads((folder / "target.json").read_text())["blocks"]
    pn = sorted(v for k, v in blocks.items() if k.startswith("pn"))
    assert [n for n, _ in pn] == [8, 14]            # the vertical and the lateral channel
    assert sum(m for _, m in pn) == problems.p_n(load_artifact(folder)).n_con


def test_drone_float_falls_back_only_where_the_cap_ends_a_solve(benched):
    """The bench's trajectory (2000 steps, the target's sources built for this machine, which
    are bit-identical to QEMU's): every fallback is a step whose P_N solve the iteration cap
    ended. Where DAQP's single-precision optimum is a vertex that misses a row of the fine
    tube, the controller solves the vertex in the QP's own coordinates and moves to the
    neighbouring vertex with that row (the backend's repair_vertex); without that, 146 of the
    2000 steps fell back on a row that DAQP's float LDP had judged met."""
    folder, _ = benched("drone")
    art = load_artifact(folder)
    sc = random_scenario(art, 2000, 1)
    ctl = GeneratedController(folder / "host", sc.z0)
    _, steps = run(art, sc, ctl)
    ctl.close()
    kinds = Counter("capped" if s.status["p_n"] == DAQP_EXIT_ITERLIMIT else "other"
                    for s in steps if s.fallback)
    print(f"\nfloat fallbacks over 2000 steps: {dict(kinds)}")
    assert kinds["other"] == 0, kinds
