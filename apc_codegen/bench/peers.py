"""Peer solvers timed in C on the same QPs and trajectory as the generated controller.

``apc bench --peers`` records one closed loop; :func:`c_peers` writes every step's QP data
(P_d, P_r, P_N: q, l, u; P_N's θ) to a file and builds one program per peer from
``templates/bench_peers.c.j2``: DAQP's C API as its users call it (set up once, then per step
``daqp_update_ldp`` and ``daqp_solve``: its own update), OSQP's generated code for each QP
(embedded mode 2, the backend's settings, without apc's polish), and the solver CVXPYgen
generates for P_N (when cvxpygen is installed; otherwise that peer is skipped with the reason).
The programs run in turn, each pinned to CPU 0, several rounds, alternating with the
generated controller's own bench harness (:mod:`apc_codegen.bench.host`), so that the drift of
a shared machine's speed touches every figure alike.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

from apc_codegen.emit.context import PREFIXES, c_array
from apc_codegen.emit.sources import DAQP_VERSION, daqp_sources
from apc_codegen.emit.writer import render_file
from apc_codegen.errors import ToolchainError
from apc_codegen.qp import problems

__all__ = ["PEERS", "write_qp_data", "build_peers", "run_peer"]

#: The C peers, in the order they run.
PEERS = ("daqp", "osqp-codegen", "cvxpygen")
CFLAGS = ["-std=c99", "-O2"]


def write_qp_data(path: Path, qps: dict, thetas: dict) -> Path:
    """Every step's q, l, u of P_d, P_r, P_N and P_N's θ, as text (round-trip exact)."""
    steps = len(thetas["p_n"])
    lines = [str(steps)]
    for k in range(steps):
        vals = []
        for name, _ in PREFIXES:
            q, l, u = qps[name].vectors(thetas[name][k])
            vals += [q, np.maximum(l, -problems.INF), np.minimum(u, problems.INF)]
        vals.append(np.asarray(thetas["p_n"][k], float))
        lines.append(" ".join(repr(float(v)) for v in np.concatenate(vals)))
    path.write_text("\n".join(lines) + "\n")
    return path


def _render(art, qps: dict, out: Path) -> Path:
    qp_list = [{"key": key, "n": qps[name].n_var, "m": qps[name].n_con, "nt": qps[name].n_theta,
                "H": c_array(qps[name].P.toarray()), "A": c_array(qps[name].A.toarray())}
               for name, key in PREFIXES]
    context = {"name": art.name, "hash": art.hash, "daqp_version": DAQP_VERSION, "qps": qp_list,
               "max_n": max(q["n"] for q in qp_list), "max_m": max(q["m"] for q in qp_list)}
    return render_file("bench_peers.c.j2", out / "bench_peers.c", context)


def _cc(out: Path, exe: str, sources, includes, define: str) -> Path:
    cmd = ["cc", *CFLAGS, f"-D{define}", *[f"-I{i}" for i in includes], *map(str, sources),
           "-lm", "-o", str(out / exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise ToolchainError(f"{out / exe}: the peer did not build: "
                             f"{res.stderr.strip().splitlines()[-1][:200]}")
    return out / exe


def _osqp_peer(art, qps: dict, out: Path, main_c: Path) -> Path:
    """OSQP's codegen of each QP (set up at a typical θ, as the backend's) and the program."""
    folder = out / "osqp"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, key in PREFIXES:
            qp = qps[name]
            q, l, u = qp.vectors(problems.typical_theta(art, qp))
            solver = osqp.OSQP()
            solver.setup(sp.triu(qp.P, format="csc"), q, qp.A, np.maximum(l, -problems.INF),
                         np.minimum(u, problems.INF), **problems.EMBEDDED_OSQP_SETTINGS)
            gen = Path(tmp) / key
            solver.codegen(str(gen), parameters="matrices", prefix=f"peer_{key}_",
                           force_rewrite=True, compile=False, include_codegen_src=True)
            for ext in ("c", "h"):
                shutil.copyfile(gen / f"peer_{key}_workspace.{ext}",
                                folder / f"{key}_workspace.{ext}")
        first = Path(tmp) / PREFIXES[0][1]
        for sub in ("src", "inc"):
            shutil.copytree(first / sub, folder / sub)
        shutil.copyfile(first / "osqp_configure.h", folder / "osqp_configure.h")
    sources = [main_c, *sorted((folder / "src").rglob("*.c")),
               *[folder / f"{key}_workspace.c" for _, key in PREFIXES]]
    includes = [folder, folder / "inc" / "public", folder / "inc" / "private"]
    return _cc(out, "peer_osqp", sources, includes, "PEER_OSQP")


def _cvxpygen_peer(qps: dict, out: Path, main_c: Path) -> Path:
    """CVXPYgen's solver of P_N with its parameter θ (the code generator's default solver)."""
    import cvxpy as cp
    from cvxpygen import cpg
    qp = qps["p_n"]
    A, lower = qp.A.toarray(), qp.l0 > -problems.INF / 2
    theta = cp.Parameter(qp.n_theta, name="theta")
    z = cp.Variable(qp.n_var, name="z")
    cost = 0.5 * cp.quad_form(z, cp.psd_wrap(qp.P.toarray())) + (qp.q0 + qp.Gq @ theta) @ z
    rows = [A @ z <= qp.u0 + qp.Gu @ theta,
            A[lower] @ z >= qp.l0[lower] + qp.Gl[lower] @ theta]
    folder = out / "cvxpygen"
    shutil.rmtree(folder, ignore_errors=True)
    with contextlib.redirect_stdout(io.StringIO()):   # (it prints its problem's summary)
        cpg.generate_code(cp.Problem(cp.Minimize(cost), rows), code_dir=str(folder),
                          prefix="peer", wrapper=False)
    c = folder / "c"
    solver = c / "solver_code"
    sources = [main_c, c / "src" / "cpg_workspace.c", c / "src" / "cpg_solve.c",
               *sorted((solver / "src").glob("*.c")),
               *[p for p in sorted(solver.glob("*.c")) if p.name != "emosqp.c"]]
    includes = [c / "include", solver, solver / "include", solver / "inc" / "public",
                solver / "inc" / "private"]
    return _cc(out, "peer_cvxpygen", sources, includes, "PEER_CVXPYGEN")


def build_peers(art, qps: dict, out: Path) -> tuple[dict, dict]:
    """Build every peer into ``out``: ``({peer: program}, {peer: why it was skipped})``."""
    out.mkdir(parents=True, exist_ok=True)
    main_c = _render(art, qps, out)
    csrc = daqp_sources()
    programs, skipped = {}, {}
    programs["daqp"] = _cc(out, "peer_daqp", [main_c, *sorted((csrc / "src").glob("*.c"))],
                           [csrc / "include"], "PEER_DAQP")
    programs["osqp-codegen"] = _osqp_peer(art, qps, out, main_c)
    try:
        import cvxpygen  # noqa: F401
    except ImportError as exc:
        skipped["cvxpygen"] = f"cvxpygen is not installed ({exc})"
    else:
        try:
            programs["cvxpygen"] = _cvxpygen_peer(qps, out, main_c)
        except ToolchainError as exc:
            skipped["cvxpygen"] = str(exc)
    return programs, skipped


def run_peer(program: Path, data: Path, repeats: int = 2) -> dict:
    """One run of a peer: per timed step its time [µs], whether it solved, P_N's solution."""
    cmd = [str(program), str(data), "-c", "0", "-r", str(repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    rows = np.array([[float(v) for v in line.split()] for line in res.stdout.splitlines()])
    last = rows[rows[:, 0] == rows[:, 0].max()]
    return {"us": rows[:, 2], "solved": last[:, 3].astype(bool), "z_pn": last[:, 4:]}
