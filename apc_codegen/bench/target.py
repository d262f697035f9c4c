"""``apc bench`` of a target folder: QEMU runs of the harness, memory, instructions, accuracy.

The trajectory is the target build's own closed loop on the linear model (its sources built
for this machine, beside the host double build on the same scenario as the host bench,
:mod:`apc_codegen.bench.host`): the harness replays it on QEMU with and without the iteration
caps, so every step on QEMU sees the state the target's controller brought the plant to, and
the same sources built for this machine replay it for the bit-identity check.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np

from apc_codegen.bench.host import machine
from apc_codegen.design.artifact import load_artifact
from apc_codegen.emit import generate
from apc_codegen.emit.binding import GeneratedController, build
from apc_codegen.emit.targets import TARGETS, Target, make, require_toolchain
from apc_codegen.errors import ToolchainError
from apc_codegen.plots.bench import target_histogram
from apc_codegen.qp.controller import MODULES
from apc_codegen.sim.scenarios import random_scenario

__all__ = ["bench_target", "write_trajectory_header"]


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
            "#ifndef TRAJECTORY_H\n#define TRAJECTORY_H\n\n#include \"apc.h\"\n\n"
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
            raise ToolchainError(f"the harness faulted: {line}")
        if parts[0] == "S":
            v = [int(p) for p in parts[1:13]]
            rows.append({"k": v[0], "ticks": v[1:5], "it": v[5:8], "ok": v[8:11],
                         "fallback": v[11], "u": parts[13:13 + nu]})
        elif parts[0] == "E":
            end = {"stack_peak": int(parts[1]), "heap": int(parts[2])}
    if end is None:
        raise ToolchainError("the harness did not finish (no end line)")
    return rows, end


def _run_qemu(folder: Path, elf: str, tgt: Target, nu: int) -> tuple[list[dict], dict]:
    cmd = ["qemu-system-arm", "-M", tgt.qemu_machine, "-nographic", "-monitor", "none",
           "-serial", "none", "-semihosting-config", "enable=on,target=native",
           "-icount", f"shift={tgt.icount_shift}", "-kernel", str(folder / elf)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if res.returncode != 0:
        raise ToolchainError(f"QEMU {tgt.qemu_machine} ran {elf} with exit {res.returncode}: "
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


def _closed_loop(art, double_folder: Path, target_folder: Path, steps: int, seed: int,
                 twin_folder: Path | None = None) -> dict:
    """Both controllers on the linear model, each in its own closed loop, the same scenario;
    the same target build in double (``twin_folder``, if given) in a third, for its fallback
    count (:func:`_double_twin`)."""
    sc = random_scenario(art, steps, seed)
    folders = {"ref": double_folder, "tgt": target_folder, "twin": twin_folder}
    ctrl = {k: GeneratedController(f, sc.z0) for k, f in folders.items() if f is not None}
    x = {k: sc.x0.astype(float).copy() for k in ctrl}
    rec = {"x": [], "r": []}
    du, viol, worst, twin_fallbacks = 0.0, 0, 0.0, 0
    fallbacks, du_before, first_fallback = 0, 0.0, None
    for k in range(steps):
        rec["x"].append(x["tgt"].copy())
        rec["r"].append(np.array(sc.r[k], float))
        steps_k = {name: c.step(x[name], sc.r[k]) for name, c in ctrl.items()}
        step, u_tgt = steps_k["tgt"], steps_k["tgt"].u
        du = max(du, float(np.max(np.abs(u_tgt - steps_k["ref"].u))))
        v = max(0.0, float(np.max(art.X.A @ x["tgt"] - art.X.b)),
                float(np.max(art.U.A @ u_tgt - art.U.b)))
        worst = max(worst, v)
        viol += v > 1e-6
        fallbacks += step.fallback
        if "twin" in steps_k:
            twin_fallbacks += steps_k["twin"].fallback
        if step.fallback and first_fallback is None:
            first_fallback = k
        if first_fallback is None:
            du_before = du
        for name, st in steps_k.items():
            x[name] = art.A @ x[name] + art.B @ st.u + art.Bd @ sc.d[k]
    for c in ctrl.values():
        c.close()
    return {"z0": sc.z0, "x": np.array(rec["x"]), "r": np.array(rec["r"]),
            "max_abs_du_vs_double": du, "violations": int(viol),
            "max_constraint_violation": worst, "fallback_steps": int(fallbacks),
            "twin_fallback_steps": int(twin_fallbacks) if twin_folder else None,
            "max_abs_du_vs_double_before_fallback": du_before,
            "first_fallback_step": first_fallback}


def _stale(folder: Path, art) -> bool:
    """Whether ``folder`` lacks a host build of ``art`` (by its design hash)."""
    lib = folder / "host" / "libapc.so" if (folder / "target.json").exists() else \
        folder / "libapc.so"
    return not lib.exists() or \
        json.loads((folder / "design.json").read_text())["hash"] != art.hash


def _double_twin(art, tgt: Target, out: Path) -> Path:
    """The host build of the same target build generated in double (same blocks and caps).

    The float build falls back where an iteration cap ends a solve as well as where its
    precision does; the twin falls back on the cap's share alone. (The closed-loop |Δu|
    against it says no more than against the host build: a step that one build caps and the
    other does not parts the two loops.)
    """
    twin = out / "target-double"
    if _stale(twin, art):
        generate(art, twin, target=tgt.name, float_type="double")
        make(twin, "host/libapc.so")
    return twin / "host"


def bench_target(folder: str | Path, steps: int = 2000, out_dir: str | Path | None = None,
                 seed: int = 1) -> dict:
    """Run a target folder's harness under QEMU; memory, instructions, identity, accuracy.

    The trajectory is the target sources' own closed loop on the linear model (built for this
    machine, beside the host double build); the harness replays it on QEMU with the iteration
    caps and without them, and ``host/replay`` (the same sources for this machine) replays it
    for the bit-identity check.
    ``max_abs_du_vs_double`` and ``violations`` come from the closed loop of the target's
    sources (built for the host: bit-identical to QEMU, which ``host_identical`` checks) beside
    the host double build.
    """
    folder = Path(folder)
    versions = require_toolchain()
    meta = json.loads((folder / "target.json").read_text())
    tgt, caps = TARGETS[meta["target"]], meta["iteration_caps"]
    art = load_artifact(folder)
    out = Path(out_dir) if out_dir else folder / "bench_out"
    out.mkdir(parents=True, exist_ok=True)
    double = out / "host-double"
    if _stale(double, art):
        generate(art, double, backend="daqp", float_type="double")
        build(double)
    make(folder, "host/libapc.so")
    twin = _double_twin(art, tgt, out) if meta["float_type"] == "float" else None
    loop = _closed_loop(art, double, folder / "host", steps, seed, twin)
    write_trajectory_header(folder / "trajectory.h", loop["z0"], loop["x"], loop["r"])
    make(folder, "all", "harness", "host/replay")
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
        "double_same_caps_fallback_steps": loop["twin_fallback_steps"],
        "violations": loop["violations"],
        "max_constraint_violation": loop["max_constraint_violation"],
        "fallback_steps": loop["fallback_steps"],
        "clock_mhz": tgt.clock_mhz, "cpi_assumed": 1.0,
        "qemu": {"machine": tgt.qemu_machine, "icount_shift": tgt.icount_shift,
                 "ticks_per_instruction": tgt.ticks_per_instruction},
        "toolchain": versions,
    }
    result["machine"] = machine()
    result["figures"] = [str(p) for p in target_histogram(rows, result, tgt, out)]
    (out / "bench.json").write_text(json.dumps(result, indent=1) + "\n")
    return result
