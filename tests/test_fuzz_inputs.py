"""Property-based tests (Hypothesis) of every entry point that reads user input.

Each target gets at least 300 examples (``EXAMPLES``):

* random TOML documents, random mutations of both reference designs and random bytes, through
  ``apc design`` and ``apc codegen``: the exit code is in {0, 2, 3, 4}, no traceback, at most
  one line on stderr, and nothing is written outside ``--out``;
* random bytes and truncated logs through ``apc replay``: exit 2 with a message;
* random flag values for every command: exit 0 or 2, one line, no traceback.

Most mutations are caught by the loader; the few that pass validation would each cost the
full set computation (seconds for the paper's design, a minute for the drone's), so only the
first ``FULL_BUILDS`` of them are built for real and the rest stop right after validation
(:class:`Validated`, exit 0). The examples are derandomised (profile ``apc-ci``) so that CI
runs the same ones every time; ``APC_HYPOTHESIS_PROFILE=apc-explore`` draws new ones.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import struct
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import apc_codegen.cli as cli_module
import apc_codegen.pipeline as pipeline_module
from apc_codegen.cli import main
from apc_codegen.design.build import build_design as real_build_design
from apc_codegen.errors import ApcError
from tests.conftest import DESIGNS

EXAMPLES = 300
settings.register_profile("apc-ci", max_examples=EXAMPLES, deadline=None, derandomize=True,
                          database=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow,
                                                 HealthCheck.function_scoped_fixture,
                                                 HealthCheck.data_too_large])
settings.register_profile("apc-explore", parent=settings.get_profile("apc-ci"),
                          derandomize=False)
PROFILE = settings.get_profile(os.environ.get("APC_HYPOTHESIS_PROFILE", "apc-ci"))

REFERENCE = {name: (DESIGNS / f"{name}.toml").read_text() for name in ("paper_example", "drone")}
#: Real builds per reference design among the mutations that pass validation.
FULL_BUILDS = {"paper_example": 2, "drone": 0}


class Validated(ApcError):
    """Stands in for a build that the tests skip: the input passed every check."""

    exit_code = 0


# ---------------------------------------------------------------------------- helpers
def toml_string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = []
    for c in text:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii() else \
        toml_string(k)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    """A TOML document of ``doc``: scalars and arrays first, then one [table] per dict."""
    lines, tables = [], []
    for k, v in doc.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{toml_key(k)} = {toml_value(v)}" for k, v in lines]
    for k, v in tables:
        out.append(f"[{toml_key(k)}]")
        out += [f"{toml_key(kk)} = {toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(out) + "\n"


@contextlib.contextmanager
def workdir():
    """A fresh folder, and the current directory while the example runs."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        try:
            yield Path(tmp)
        finally:
            os.chdir(old)


def run_cli(argv, capsys) -> tuple[int, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:                  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    if code != 0 or "error" in err:
        assert len(err.splitlines()) == 1, err
    return code, err


def written_outside(root: Path, allowed: set, out_dirs: list) -> list:
    bad = []
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if rel in allowed or p.is_dir():
            continue
        if not any(p.is_relative_to(root / o) for o in out_dirs):
            bad.append(str(rel))
    return bad


@pytest.fixture
def stub_builds(monkeypatch):
    """``build_design`` (as the pipeline calls it) stops right after validation, except for
    the budget of real builds a test grants with ``stub_builds["budget"]`` (once, before its
    first example)."""
    budget = {}
    built = {"real": 0, "validated": 0, "budget": budget}

    def build(spec):
        kind = "drone" if spec.n > 2 else "paper_example"
        if budget.get(kind, 0) > 0:
            budget[kind] -= 1
            built["real"] += 1
            return real_build_design(spec)
        built["validated"] += 1
        raise Validated("validated; the set computation is skipped by the test")
    monkeypatch.setattr(pipeline_module, "build_design", build)
    return built


@pytest.fixture
def one_parser(monkeypatch):
    """Build the argparse tree once per test (it is most of the time of a failing command);
    the stubs of a test are installed before it is requested."""
    parser = cli_module.build_parser()
    monkeypatch.setattr(cli_module, "build_parser", lambda: parser)


def design_and_codegen(root: Path, source: Path, capsys) -> list[int]:
    """``apc design`` and ``apc codegen --no-build`` of one file; the properties of both."""
    codes = []
    for argv, out in ((["design", source, "--out", "out_design"], "out_design"),
                      (["codegen", source, "--no-build", "--out", "out_gen"], "out_gen")):
        code, err = run_cli(argv, capsys)
        assert code in (0, 2, 3, 4), (code, err)
        codes.append(code)
    bad = written_outside(root, {source.relative_to(root)}, ["out_design", "out_gen"])
    assert not bad, bad
    return codes


# ---------------------------------------------------------------------------- strategies
KEYS = st.sampled_from(["name", "model", "A", "B", "Bd", "C", "ts", "constraints", "X", "U",
                        "D1", "D2", "lower", "upper", "b", "weights", "Q", "R", "Py", "Pd",
                        "diag", "gains", "K", "L", "P", "K_bar", "horizon", "N", "lambda",
                        "sets", "template_facets", "codegen", "backend", "backoff",
                        "accept_tol", "vehicle", "states"]) | st.text(
    st.characters(exclude_categories=("Cs",)), max_size=8)
TEXT = st.text(st.characters(exclude_categories=("Cs",)), max_size=12)
SCALARS = (st.booleans() | st.integers(-2**66, 2**66) | st.floats() | TEXT
           | st.sampled_from([0.0, -0.0, 1e300, -1e300, 5e-324, 1e8, 1e9, "dare", "daqp",
                              "paper_example", "../../x", "a\nb"]))
VALUES = st.recursive(SCALARS, lambda c: st.lists(c, max_size=3)
                      | st.dictionaries(KEYS, c, max_size=3), max_leaves=6)
DOCUMENTS = st.dictionaries(KEYS, VALUES | st.dictionaries(KEYS, VALUES, max_size=4),
                            max_size=5)


def paths_of(node, prefix=()):
    """Every (path, value) of a TOML tree, lists included."""
    yield prefix, node
    items = node.items() if isinstance(node, dict) else enumerate(node) \
        if isinstance(node, list) else ()
    for k, v in items:
        yield from paths_of(v, prefix + (k,))


def mutate(data, tree):
    """One to three random edits of ``tree`` (in place): replace, delete, resize, scale, add."""
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        paths = [p for p, _ in paths_of(tree) if p]
        if not paths:
            break
        path = data.draw(st.sampled_from(paths), label="path")
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        key, old = path[-1], parent[path[-1]]
        kind = data.draw(st.sampled_from(["replace", "delete", "scale", "grow", "shrink",
                                          "add"]), label="kind")
        if kind == "replace":
            parent[key] = data.draw(VALUES, label="value")
        elif kind == "delete":
            if isinstance(parent, dict):
                del parent[key]
            elif len(parent) > 1:
                parent.pop(key)
        elif kind == "scale" and isinstance(old, (int, float)) and not isinstance(old, bool):
            factor = data.draw(st.sampled_from([0.0, -1.0, 0.5, 1.0001, 2.0, 1e6, 1e-6,
                                                float("nan"), float("inf")]), label="factor")
            parent[key] = old * factor
        elif kind == "grow" and isinstance(old, list) and old:
            old.append(old[-1] if not isinstance(old[-1], list) else list(old[-1]))
        elif kind == "shrink" and isinstance(old, list) and old:
            old.pop()
        elif kind == "add" and isinstance(old, dict):
            old[data.draw(KEYS, label="new key")] = data.draw(VALUES, label="new value")
    return tree


# ---------------------------------------------------------------------------- design files
@PROFILE
@given(doc=DOCUMENTS)
def test_random_toml_documents(doc, capsys, stub_builds, one_parser):
    with workdir() as root:
        source = root / "design.toml"
        source.write_text(to_toml(doc))
        assert tomllib.loads(source.read_text()) is not None     # the writer is sound
        codes = design_and_codegen(root, source, capsys)
        assert codes == [2, 2]


@pytest.mark.parametrize("reference", sorted(REFERENCE))
@PROFILE
@given(data=st.data())
def test_mutated_reference_designs(reference, data, capsys, stub_builds, one_parser):
    if not stub_builds["real"] and not stub_builds["budget"]:
        stub_builds["budget"].update({reference: FULL_BUILDS[reference]})
    tree = mutate(data, tomllib.loads(REFERENCE[reference]))
    with workdir() as root:
        source = root / "design.toml"
        source.write_text(to_toml(tree))
        design_and_codegen(root, source, capsys)


@PROFILE
@given(raw=st.binary(max_size=3000) | st.builds(
    lambda head, cut, noise: head[:cut] + noise,
    st.sampled_from([t.encode() for t in REFERENCE.values()]), st.integers(0, 6000),
    st.binary(max_size=40)))
def test_random_bytes_as_design_file_and_artifact(raw, capsys, stub_builds, one_parser):
    with workdir() as root:
        source = root / "design.toml"
        source.write_bytes(raw)
        design_and_codegen(root, source, capsys)      # bytes can spell a valid design
        art = root / "art"
        art.mkdir()
        (art / "design.json").write_bytes(raw)
        for argv in (["codegen", art, "--no-build", "--out", "out_gen"],
                     ["sim", art, "--scenario", "paper-fig7", "--out", "out_sim"]):
            code, err = run_cli(argv, capsys)
            assert code == 2 and err, (code, err)
        assert not written_outside(root, {Path("design.toml"), Path("art/design.json")},
                                   ["out_design", "out_gen", "out_sim"])


# ---------------------------------------------------------------------------- replay
def tlog_bytes(samples: int) -> bytes:
    from pymavlink.dialects.v20 import common as mavlink
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    for k in range(samples):
        t_ms = 1000 + 33 * k
        for msg in (mavlink.MAVLink_local_position_ned_message(t_ms, 0, 0, -1.6, 0, 0, 0),
                    mavlink.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0)):
            out += struct.pack(">Q", t_ms * 1000) + msg.pack(mav)
    return bytes(out)


TLOG = tlog_bytes(6)
RECORD = len(TLOG) // 12                  # 12 records of the same length (6 x 2 messages)


@pytest.fixture(scope="module")
def paper_ts_artifact(paper_design, tmp_path_factory):
    """The paper's design with a sample time: the replay gets past the log to the design."""
    from apc_codegen.design.artifact import content_hash
    body = paper_design.to_dict()
    body["model"]["ts"] = 1 / 30
    body["hash"] = content_hash(body)
    folder = tmp_path_factory.mktemp("paper_ts")
    (folder / "design.json").write_text(json.dumps(body))
    return folder


@PROFILE
@given(raw=st.binary(max_size=4096) | st.builds(lambda a, b: a + b, st.just(TLOG[:RECORD]),
                                                 st.binary(max_size=200)))
def test_random_bytes_through_replay(raw, capsys, paper_ts_artifact, one_parser):
    with workdir() as root:
        (root / "f.tlog").write_bytes(raw)
        code, err = run_cli(["replay", "f.tlog", "--controller-folder", paper_ts_artifact], capsys)
        assert code == 2 and NO_FLIGHT(err), err


NO_FLIGHT = lambda err: "no flight to replay" in err or "not a readable tlog" in err  # noqa


@PROFILE
@given(cut=st.integers(0, len(TLOG)), noise=st.binary(max_size=16),
       steps=st.none() | st.binary(max_size=64))
def test_truncated_logs_through_replay(cut, noise, steps, capsys, paper_ts_artifact,
                                      one_parser):
    """A log cut anywhere (and garbage after the cut): exit 2 and the reason. With two
    complete samples it gets past the log to the design (not a vehicle: exit 2 too)."""
    whole = cut // RECORD                      # complete records before the cut
    positions, attitudes = (whole + 1) // 2, whole // 2
    with workdir() as root:
        (root / "f.tlog").write_bytes(TLOG[:cut] + noise)
        if steps is not None:
            (root / "f.steps.npz").write_bytes(steps)
        code, err = run_cli(["replay", "f.tlog", "--controller-folder", paper_ts_artifact,
                             "--controller", "python"], capsys)
        assert code == 2, err
        if steps is not None:
            assert "unreadable step log" in err, err
        elif positions >= 2 and attitudes >= 2:
            assert NO_FLIGHT(err) or "not a vehicle design" in err, err
        else:
            assert NO_FLIGHT(err), err


# ---------------------------------------------------------------------------- flags
def _subparsers():
    import argparse
    parser = cli_module.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices


COMMANDS = sorted(_subparsers())
NUMBER_TEXT = (st.floats().map(repr) | st.integers(-2**40, 2**40).map(str)
               | st.sampled_from(["nan", "inf", "-inf", "1e300", "-1", "0", "abc", "",
                                  "0x10", "1_000", " 3"]))


def flag_values(data, action, root: Path, paths: dict) -> list[str]:
    """A random value for one argparse action (valid, out of range or not a number)."""
    nargs = action.nargs if isinstance(action.nargs, int) else 1
    if action.nargs == 0:
        return []
    if action.choices:
        pool = st.sampled_from([*map(str, action.choices), "bogus"])
    elif action.type in (int, float) or getattr(action.type, "__name__", "") in (
            "positive_int", "_noise"):
        pool = NUMBER_TEXT | st.just("0.1,0.2,0.3")
    elif getattr(action.type, "__name__", "") == "_address":    # never a port in use
        pool = st.sampled_from(["127.0.0.1:0", "127.0.0.1:99999", "10.0.0.1:0", "x", ""])
    else:
        pool = st.sampled_from(list(paths.values())) | st.text(max_size=10)
    return [data.draw(pool, label=action.dest) for _ in range(nargs)]


@pytest.fixture
def stub_commands(monkeypatch, stub_builds):
    """The long-running or networked work of every command stops after its checks."""
    import apc_codegen.bench.host
    import apc_codegen.emit
    import apc_codegen.scale.campaign
    import apc_codegen.scale.sweep
    import apc_codegen.sim.closed_loop
    import firmware_bridge.bridge_cli
    import firmware_bridge.identify
    import firmware_bridge.mock.vehicle
    import firmware_bridge.replay

    def stop(*args, **kwargs):
        raise Validated("checks passed; the work is skipped by the test")

    def stop_cmd(args):
        return 0
    for module, name in ((apc_codegen.bench.host, "bench"),
                         (apc_codegen.scale.campaign, "campaign"),
                         (apc_codegen.emit, "generate"),
                         (apc_codegen.sim.closed_loop, "simulate"),
                         (apc_codegen.scale.sweep, "sweep"), (firmware_bridge.replay, "replay")):
        monkeypatch.setattr(module, name, stop)
    monkeypatch.setattr(firmware_bridge.bridge_cli, "cmd_bridge", stop_cmd)
    monkeypatch.setattr(firmware_bridge.identify, "cmd_identify", stop_cmd)
    monkeypatch.setattr(firmware_bridge.mock.vehicle.MockVehicle, "serve_forever",
                        lambda self, *a, **k: None)


@pytest.mark.parametrize("command", COMMANDS)
@settings(PROFILE, max_examples=EXAMPLES)
@given(data=st.data())
def test_random_flag_values(command, data, capsys, stub_commands, paper_ts_artifact,
                            one_parser):
    parser = _subparsers()[command]
    # The documented flags (an old name kept as a hidden alias warns on stderr by design).
    actions = [a for a in parser._actions if a.dest not in ("help", "verbose")
               and a.help != argparse.SUPPRESS]
    with workdir() as root:
        (root / "afile").write_text("x")
        (root / "paper.toml").write_text(REFERENCE["paper_example"])   # never a repo path
        (root / "art").mkdir()
        (root / "art" / "design.json").write_bytes((paper_ts_artifact / "design.json")
                                                   .read_bytes())
        paths = {"paper": "paper.toml", "art": "art",
                 "out": "out", "file": "afile", "under": "afile/sub", "ro": "/proc/apc-x",
                 "missing": "no/such/thing", "empty": ""}
        argv = [command]
        for action in actions:
            if not action.option_strings:                    # positional: always given
                argv += flag_values(data, action, root, paths)
            elif data.draw(st.booleans(), label=f"use {action.dest}"):
                argv += [action.option_strings[-1], *flag_values(data, action, root, paths)]
        if command == "mock-vehicle" and "--listen" not in argv:
            argv += ["--listen", "127.0.0.1:0"]          # not the default port of a real mock
        code, err = run_cli(argv, capsys)
        assert code in (0, 2), (argv, code, err)
        # what the flags name is theirs to write: out/, out.npz, no/such/thing.npz
        named = {Path(a) for a in argv} | {Path(a + ".npz") for a in argv}
        given = {Path("afile"), Path("paper.toml"), Path("art/design.json")}
        stray = [p for p in written_outside(root, given, ["out"])
                 if not any(Path(p) == n or Path(p).is_relative_to(n) for n in named)]
        assert stray == [], argv
