"""Generated C you can link anywhere: two designs in one program, each with its own workspaces.

Both reference designs are generated with the DAQP backend and linked into ONE C program (each
design's lib<name>_apc.a, DAQP's sources once); the program steps three controllers side by
side, interleaved: the paper example twice (two workspaces of one design, on two different
trajectories) and the drone. Each step equals the Python reference on the same state. Every
external symbol of a design's objects carries its name, so nothing collides.
"""

import json
import subprocess

import numpy as np
import pytest

from apc_codegen.emit import generate
from apc_codegen.emit.binding import GeneratedController, build, write_trajectory
from apc_codegen.emit.options import CodegenOptions
from apc_codegen.errors import UsageError
from apc_codegen.qp.controller import ApcController
from apc_codegen.sim.scenarios import scenario

#: Per controller of the program: (name in its output, design, scenario).
CONTROLLERS = (("paper0", "paper_example", "paper-fig7"),
               ("paper1", "paper_example", "estimate-steps"),
               ("drone0", "drone", "drone-steps-short"))
#: The tolerances of tests/test_codegen.py against the Python reference (which solves with
#: OSQP): 1e-5 on the paper example (fig7), 1e-3 on the drone (drone-random).
TOL = {"paper_example": 1e-5, "drone": 1e-3}

MAIN_C = r"""
/*
 * Two designs in one program: the paper example (two controllers) and the drone, stepped
 * side by side over recorded trajectories (x, r per step, the bench's text format).
 *
 *   two_designs PAPER0_TRAJ PAPER1_TRAJ DRONE0_TRAJ
 *
 * Prints per controller and step: "name k rc fallback | u | d_hat | d_f | r_f".
 */
#include <stdio.h>
#include <stdlib.h>

#include "paper_example/apc_controller.h"
#include "paper_example/apc_hooks.h"   /* the float size, checked below */
#include "drone/apc_controller.h"
#include "drone/apc_hooks.h"

typedef struct {
    int steps, nx, ny, nd;
    double *z0, *xr;   /* z(0); then x and r of each step */
} traj_t;

static int read_doubles(FILE *f, double *v, int n)
{
    for (int i = 0; i < n; ++i)
        if (fscanf(f, "%lf", &v[i]) != 1)
            return -1;
    return 0;
}

static int load(const char *path, int nx, int ny, int nd, traj_t *t)
{
    FILE *f = fopen(path, "r");
    int ok = f && fscanf(f, "%d %d %d %d", &t->steps, &t->nx, &t->ny, &t->nd) == 4
             && t->nx == nx && t->ny == ny && t->nd == nd && t->steps > 0;
    if (ok) {
        t->z0 = malloc(sizeof(double) * (size_t)nd);
        t->xr = malloc(sizeof(double) * (size_t)t->steps * (size_t)(nx + ny));
        ok = t->z0 && t->xr && read_doubles(f, t->z0, nd) == 0
             && read_doubles(f, t->xr, t->steps * (nx + ny)) == 0;
    }
    if (f)
        fclose(f);
    if (!ok)
        fprintf(stderr, "two_designs: %s is not a trajectory of this design\n", path);
    return ok ? 0 : -1;
}

static void print_vec(const double *v, int n)
{
    printf(" |");
    for (int i = 0; i < n; ++i)
        printf(" %.17g", v[i]);
}

/* The two designs' steps, each through its own names. */
static int step_paper(paper_example_apc_workspace_t *ws, const traj_t *t, int k, const char *who)
{
    const double *x = &t->xr[k * (t->nx + t->ny)];
    double u[PAPER_EXAMPLE_APC_NU];
    paper_example_apc_info_t info;
    const int rc = paper_example_apc_step(ws, x, x + t->nx, u, &info);
    printf("%s %d %d %d", who, k, rc, info.fallback);
    print_vec(u, PAPER_EXAMPLE_APC_NU);
    print_vec(info.d_hat, PAPER_EXAMPLE_APC_ND);
    print_vec(info.d_f, PAPER_EXAMPLE_APC_ND);
    print_vec(info.r_f, PAPER_EXAMPLE_APC_NY);
    printf("\n");
    return rc;
}

static int step_drone(drone_apc_workspace_t *ws, const traj_t *t, int k, const char *who)
{
    const double *x = &t->xr[k * (t->nx + t->ny)];
    double u[DRONE_APC_NU];
    drone_apc_info_t info;
    const int rc = drone_apc_step(ws, x, x + t->nx, u, &info);
    printf("%s %d %d %d", who, k, rc, info.fallback);
    print_vec(u, DRONE_APC_NU);
    print_vec(info.d_hat, DRONE_APC_ND);
    print_vec(info.d_f, DRONE_APC_ND);
    print_vec(info.r_f, DRONE_APC_NY);
    printf("\n");
    return rc;
}

int main(int argc, char **argv)
{
    traj_t p0, p1, d0;
    if (argc != 4 || paper_example_apc_float_size() != sizeof(double)
        || drone_apc_float_size() != sizeof(double))
        return 2;
    if (load(argv[1], PAPER_EXAMPLE_APC_NX, PAPER_EXAMPLE_APC_NY, PAPER_EXAMPLE_APC_ND, &p0)
        || load(argv[2], PAPER_EXAMPLE_APC_NX, PAPER_EXAMPLE_APC_NY, PAPER_EXAMPLE_APC_ND, &p1)
        || load(argv[3], DRONE_APC_NX, DRONE_APC_NY, DRONE_APC_ND, &d0))
        return 2;
    /* The workspaces' definitions stay in the designs' folders: allocated by size. */
    paper_example_apc_workspace_t *wp0 = malloc(paper_example_apc_workspace_size());
    paper_example_apc_workspace_t *wp1 = malloc(paper_example_apc_workspace_size());
    drone_apc_workspace_t *wd0 = malloc(drone_apc_workspace_size());
    if (!wp0 || !wp1 || !wd0 || paper_example_apc_init(wp0, p0.z0) != PAPER_EXAMPLE_APC_OK
        || paper_example_apc_init(wp1, p1.z0) != PAPER_EXAMPLE_APC_OK
        || drone_apc_init(wd0, d0.z0) != DRONE_APC_OK)
        return 3;
    int longest = p0.steps > p1.steps ? p0.steps : p1.steps;
    longest = d0.steps > longest ? d0.steps : longest;
    for (int k = 0; k < longest; ++k) {
        if (k < p0.steps)
            step_paper(wp0, &p0, k, "paper0");
        if (k < d0.steps)
            step_drone(wd0, &d0, k, "drone0");
        if (k < p1.steps)
            step_paper(wp1, &p1, k, "paper1");
    }
    paper_example_apc_release(wp0);
    paper_example_apc_release(wp1);
    drone_apc_release(wd0);
    free(wp0);
    free(wp1);
    free(wd0);
    return 0;
}
"""


@pytest.fixture(scope="module")
def arts(paper_design, drone_design):
    return {"paper_example": paper_design.artifact(), "drone": drone_design.artifact()}


@pytest.fixture(scope="module")
def root(arts, tmp_path_factory):
    """Both designs generated (DAQP) and built side by side: root/paper_example, root/drone."""
    top = tmp_path_factory.mktemp("link")
    for name, art in arts.items():
        generate(art, top / name, backend="daqp")
        build(top / name)
    return top


def python_reference(art, scenario_name):
    """The Python reference in closed loop: its states, references and each step's outputs."""
    sc = scenario(scenario_name, art)
    backoff = CodegenOptions.from_artifact(art, backend="daqp").backoff
    py = ApcController(art, sc.z0, backoff=backoff)
    x = sc.x0.astype(float).copy()
    xs, steps = [], []
    for k in range(sc.steps):
        ref = py.step(x, sc.r[k])
        xs.append(x.copy())
        steps.append(ref)
        x = art.A @ x + art.B @ ref.u + art.Bd @ sc.d[k]
    return sc, np.array(xs), steps


def parse(stdout: str) -> dict:
    """name -> list of (k, rc, fallback, u, d_hat, d_f, r_f), in the program's order."""
    rows = {}
    for line in stdout.splitlines():
        head, *vecs = line.split(" | ")
        name, k, rc, fallback = head.split()
        rows.setdefault(name, []).append(
            (int(k), int(rc), bool(int(fallback)), *[np.array(v.split(), float) for v in vecs]))
    return rows


def test_design_objects_define_only_prefixed_symbols(root):
    """nm: every external symbol a design defines starts with its name; what it needs from
    outside is its own, the C library's or DAQP's (the solver library, linked once)."""
    daqp = set()
    for obj in (root / "drone" / "obj" / "daqp").rglob("*.o"):
        daqp |= set(_symbols(obj, "--defined-only"))
    for name in ("paper_example", "drone"):
        objs = sorted((root / name / "obj").glob("apc_*.o"))
        assert {o.name for o in objs} == {"apc_controller.o", "apc_data.o", "apc_backend.o"}
        for obj in objs:
            defined = _symbols(obj, "--defined-only")
            assert defined and all(s.startswith(f"{name}_") for s in defined), (obj, defined)
            foreign = {s for s in _symbols(obj, "--undefined-only")
                       if not s.startswith(f"{name}_")} - daqp
            # (the GOT is the linker's, for position-independent code)
            assert foreign <= {"memset", "memcpy", "memmove", "clock_gettime",
                               "_GLOBAL_OFFSET_TABLE_"}, (obj, foreign)
        members = subprocess.run(["ar", "t", str(root / name / f"lib{name}_apc.a")],
                                 capture_output=True, text=True, check=True).stdout.split()
        assert sorted(members) == sorted(o.name for o in objs)


def _symbols(obj, which: str) -> list[str]:
    out = subprocess.run(["nm", "-g", which, str(obj)], capture_output=True, text=True,
                         check=True).stdout
    return [line.split()[-1] for line in out.splitlines() if line.strip()]


def test_two_designs_in_one_program_equal_python_step_by_step(root, arts, tmp_path):
    refs, trajs = {}, []
    for who, design, scenario_name in CONTROLLERS:
        sc, xs, steps = python_reference(arts[design], scenario_name)
        refs[who] = (design, steps)
        trajs.append(str(write_trajectory(tmp_path / f"{who}.txt", sc.z0, xs, sc.r[:len(xs)])))
    main = tmp_path / "two_designs.c"
    main.write_text(MAIN_C)
    exe = tmp_path / "two_designs"
    # One program: both designs' archives and DAQP once (drone's copy of its sources).
    subprocess.run(["cc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{root}",
                    str(main), str(root / "paper_example" / "libpaper_example_apc.a"),
                    str(root / "drone" / "libdrone_apc.a"), str(root / "drone" / "libdaqp.a"),
                    "-lm", "-o", str(exe)], check=True)
    res = subprocess.run([str(exe), *trajs], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rows = parse(res.stdout)
    assert set(rows) == set(refs)
    for who, (design, steps) in refs.items():
        got = rows[who]
        assert [r[0] for r in got] == list(range(len(steps))), who
        tol = TOL[design]
        for (k, rc, fallback, u, d_hat, d_f, r_f), ref in zip(got, steps):
            assert fallback == ref.fallback and rc == int(ref.fallback), (who, k)
            np.testing.assert_allclose(u, ref.u, atol=tol, err_msg=f"{who} {k}")
            np.testing.assert_allclose(d_hat, ref.d_hat, atol=tol, err_msg=f"{who} {k}")
            np.testing.assert_allclose(d_f, ref.d_f, atol=tol, err_msg=f"{who} {k}")
            np.testing.assert_allclose(r_f, ref.r_f, atol=tol, err_msg=f"{who} {k}")
    # The two paper controllers flew different trajectories in one program.
    assert len(rows["paper0"]) != len(rows["paper1"]) or any(
        not np.array_equal(a[3], b[3]) for a, b in zip(rows["paper0"], rows["paper1"]))


def test_binding_has_one_library_per_folder_and_a_workspace_per_controller(root, arts):
    """Controllers of one folder share its library, not their state: two of them stepped on the
    same states, interleaved with a third on other states, agree bit for bit."""
    art = arts["paper_example"]
    sc = scenario("paper-fig7", art)
    a, b, other = (GeneratedController(root / "paper_example", sc.z0) for _ in range(3))
    assert a.lib is b.lib is other.lib
    x = sc.x0.astype(float).copy()
    for k in range(40):
        u_a = a.step(x, sc.r[k]).u
        other.step(-x, -sc.r[k])
        u_b = b.step(x, sc.r[k]).u
        np.testing.assert_array_equal(u_a, u_b)
        x = art.A @ x + art.B @ u_a + art.Bd @ sc.d[k]
    for c in (a, b, other):
        c.close()


def test_osqp_backend_is_one_controller_per_design_and_process(arts, tmp_path):
    """OSQP's generated solvers are static: a second live controller of the folder is refused
    with a clear error, and one can be made once the first is closed."""
    out = tmp_path / "paper-osqp"
    generate(arts["paper_example"], out, backend="osqp")
    build(out)
    assert json.loads((out / "codegen.json").read_text())["instances_per_process"] == 1
    first = GeneratedController(out)
    with pytest.raises(UsageError, match="one controller per design and process"):
        GeneratedController(out)
    u_first = first.step([-2.0, 1.0], [0.0, 0.5]).u
    first.close()
    second = GeneratedController(out)
    u_second = second.step([-2.0, 1.0], [0.0, 0.5]).u
    np.testing.assert_array_equal(u_first, u_second)
    second.close()
