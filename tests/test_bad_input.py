"""Each class of bad input gets its exit code and a one-line message, never a traceback."""

import contextlib
import copy
import json
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from apc_codegen.cli import main
from apc_codegen.design.artifact import content_hash
from apc_codegen.design.config import NAME_PATTERN, load_design_file
from apc_codegen.errors import DesignFileError
from tests.conftest import DESIGNS, ROOT, free_udp_port

PAPER = (DESIGNS / "paper_example.toml").read_text()


def run(tmp_path, text, capsys):
    path = tmp_path / "design.toml"
    path.write_text(text)
    code = main(["design", str(path)])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err.strip()


def edit(old, new):
    assert old in PAPER, old
    return PAPER.replace(old, new)


@pytest.mark.parametrize("text, pattern", [
    (PAPER.replace("N = 3", "N = = 3"), r"malformed TOML.*line \d+"),
    (edit('B  = [[0.0, 1.0], [1.0, 0.0]]\n', ""), r"model\.B: missing key"),
    (edit("B  = [[0.0, 1.0], [1.0, 0.0]]", "B  = [[0.0, 1.0, 2.0]]"),
     r"model\.B: has 1 rows, expected 2"),
    (edit("K = [[-0.72, -0.80], [-0.44, -0.72]]", "K = [[-0.72], [-0.44]]"),
     r"gains\.K: has 1 columns, expected 2"),
    (edit("X  = { lower = [-5.0, -5.0], upper = [4.0, 4.0] }",
          "X  = { lower = [1.0, -5.0], upper = [4.0, 4.0] }"),
     r"constraints\.X: does not contain the origin: coordinate 0"),
    (edit("D2 = { lower = [-0.05, -0.05], upper = [0.05, 0.05] }",
          "D2 = { A = [[1.0, 0.0], [-1.0, 0.0]], b = [0.1, 0.1] }"),
     r"constraints\.D2: is unbounded"),
    (edit("Q  = { diag = [1.0, 1.0] }", "Q  = { diag = [1.0, -1.0] }"),
     r"weights\.Q: is not positive semidefinite \(got smallest eigenvalue -1, want >= 0\)"),
    (edit("lambda = 0.99", "lambda = 1.0"),
     r"horizon\.lambda: out of range \(got 1, want a number in \(0, 1\)\)"),
    (edit('P = "dare"', 'P = "riccati"'), r'gains\.P: expected a matrix or "dare"'),
    (edit("\nN = 3\n", "\nN = 3\nlamda = 0.9\n"), r"horizon: unknown key 'lamda'"),
    (edit("D1 = { lower = [-0.4, -0.4], upper = [0.8, 0.8] }",
          "D1 = { lower = [-0.4, -0.4], upper = [0.8, 0.8], b = [1.0] }"),
     r"constraints\.D1: unknown key 'b'"),
])
def test_malformed_design_exits_2(tmp_path, capsys, text, pattern):
    code, err = run(tmp_path, text, capsys)
    assert code == 2
    assert len(err.splitlines()) == 1
    assert re.search(pattern, err), err


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["design", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read the design file" in capsys.readouterr().err


def test_unstable_gain_exits_3_with_margin(tmp_path, capsys):
    code, err = run(tmp_path, edit("K = [[-0.72, -0.80], [-0.44, -0.72]]",
                                   "K = [[0.5, 0.0], [0.0, 0.5]]"), capsys)
    assert code == 3
    assert re.search(r"ρ\(A_K\) = \d+\.\d+ >= 1.*margin -", err), err


def test_unstable_observer_exits_3(tmp_path, capsys):
    code, err = run(tmp_path, edit("L = [[0.5, -0.5], [0.0, 0.5]]",
                                   "L = [[2.5, -2.5], [0.0, 2.5]]"), capsys)
    assert code == 3 and "ρ(A_L)" in err


def test_empty_tightened_set_exits_3(tmp_path, capsys):
    code, err = run(tmp_path, edit("D1 = { lower = [-0.4, -0.4], upper = [0.8, 0.8] }",
                                   "D1 = { lower = [-1.5, -1.5], upper = [1.5, 1.5] }"), capsys)
    assert code == 3
    assert re.search(r"X̄ = X ⊖ S_K is empty.*Chebyshev radius -\d", err), err


def test_assumption7_failure_exits_3_with_vertex_and_margin(tmp_path, capsys):
    # A narrow input range keeps every set non-empty but cannot balance D_s.
    code, err = run(tmp_path, edit("U  = { lower = [-6.0, -6.0], upper = [8.0, 8.0] }",
                                   "U  = { lower = [-5.0, -4.0], upper = [5.0, 5.0] }"), capsys)
    assert code == 3
    assert re.search(r"Assumption 7 fails: .*scale 0\.\d+ \(worst vertex \[.*\], short by",
                     err), err


def test_assumption17_failure_exits_3(tmp_path, capsys):
    code, err = run(tmp_path, edit("C  = [[1.0, 0.0], [0.0, 1.0]]", "C  = [[1.0, 0.0]]")
                    .replace("Py = { diag = [1.0, 1.0] }", "Py = { diag = [1.0] }"), capsys)
    assert code == 3
    assert "Assumption 17 fails" in err and "rank" in err


# ---------------------------------------------------------------------------------------------
# Every defect found by probing the commands from outside, one test each.
# The CLI runs in-process (``main(argv)``); each case asserts the exit code, one line on
# stderr, no traceback and the words of the message.

READ_ONLY = Path("/proc/apc-test-out")       # a read-only file system, whoever runs the test


def cli(argv, capsys):
    """``apc ARGV`` in-process: (exit code, the one line on stderr)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:           # argparse
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    if code != 0:
        assert len(err.splitlines()) == 1, err
    return code, err


def design_case(tmp_path, capsys, text, *argv):
    path = tmp_path / "case.toml"
    path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
    return cli(["design", path, *argv], capsys)


@pytest.fixture(scope="module")
def paper_body(paper_design):
    return paper_design.to_dict()


def write_artifact(folder: Path, body, rehash=True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if isinstance(body, dict) and rehash:
        body = dict(body)
        body["hash"] = content_hash(body)
    (folder / "design.json").write_text(json.dumps(body))
    return folder


def modified(body, fn):
    body = copy.deepcopy(body)
    fn(body)
    return body


@pytest.fixture
def paper_art(tmp_path, paper_body):
    return write_artifact(tmp_path / "paper", paper_body)


@pytest.fixture
def paper_ts_art(tmp_path, paper_body):
    """The paper's design with a sample time: flyable by the bridge's checks, not a vehicle."""
    return write_artifact(tmp_path / "paper_ts",
                          modified(paper_body, lambda b: b["model"].__setitem__("ts", 0.1)))


def files_under(root: Path) -> set:
    return {p.relative_to(root) for p in root.rglob("*")}


# -- 1. the design name ------------------------------------------------------------------------
@pytest.mark.parametrize("name", [
    'x\\nall:\\n\\ttouch pwned\\nfoo',        # a make rule
    "a */ int injected; /* b",               # C injected into a comment
    'a\\" \\nint x; //',                      # out of the C string
    "../../x", "/abs/dir", "", "a b", "1abc", "a" * 33, "ünï",
])
def test_design_name_must_be_a_c_identifier(tmp_path, capsys, name):
    code, err = design_case(tmp_path, capsys,
                            edit('name = "paper_example"', f'name = "{name}"'))
    assert code == 2
    assert "name: not a C identifier" in err and "want [A-Za-z_]" in err


def test_design_name_that_is_not_a_string(tmp_path, capsys):
    code, err = design_case(tmp_path, capsys, edit('name = "paper_example"', "name = 5"))
    assert code == 2 and "name: not a C identifier (got 5" in err


def test_reference_design_names_are_identifiers():
    for path in sorted((ROOT / "designs").glob("*.toml")):
        text = path.read_text()
        if "[model]" in text:
            assert NAME_PATTERN.fullmatch(load_design_file(path).name)


def test_codegen_of_a_crafted_artifact_name_writes_nothing(tmp_path, capsys, paper_body):
    """A re-hashed design.json whose name carries a make rule: rejected, no file written."""
    evil = modified(paper_body, lambda b: b.__setitem__("name", "x\nall:\n\ttouch pwned"))
    art = write_artifact(tmp_path / "evil", evil)
    out = tmp_path / "out"
    code, err = cli(["codegen", art, "--out", out], capsys)
    assert code == 2 and "name: not a C identifier" in err
    assert not out.exists() and not (tmp_path / "pwned").exists()


def test_generate_refuses_a_bad_name_before_writing(tmp_path, paper_design):
    from apc_codegen.emit import generate
    art = replace(paper_design.artifact(), name="a*/x/*")
    with pytest.raises(DesignFileError, match="not a C identifier"):
        generate(art, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_codegen_default_out_is_generated_name(tmp_path, capsys, paper_art, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "generated").write_text("a file where the folder should be")
    code, err = cli(["codegen", paper_art, "--no-build"], capsys)
    assert code == 2 and "the default --out generated/<name>" in err


# -- 2. model.ts -------------------------------------------------------------------------------
@pytest.mark.parametrize("ts, words", [
    ("nan", "model.ts: not a finite number (got nan"), ("inf", "model.ts: not a finite number"),
    ("0", "model.ts: out of range (got 0, want a number in (0, 3600))"),
    ("-0.03", "model.ts: out of range (got -0.03"), ('"fast"', "model.ts: expected a number"),
    ("true", "model.ts: expected a number (got True"),
])
def test_model_ts_is_finite_and_positive(tmp_path, capsys, ts, words):
    code, err = design_case(tmp_path, capsys, edit("[model]\n", f"[model]\nts = {ts}\n"))
    assert code == 2 and words in err, err


def test_bridge_on_a_design_without_ts(capsys, paper_art):
    code, err = cli(["bridge", "--controller-folder", paper_art], capsys)
    assert code == 2 and "model.ts: missing: apc bridge needs the sample time" in err


@pytest.mark.parametrize("ts, words", [(None, "model.ts: missing key"),
                                       (float("nan"), "model.ts: not a finite number"),
                                       (0.0, "model.ts: out of range"),
                                       (-1.0, "model.ts: out of range")])
def test_artifact_ts_is_checked(tmp_path, capsys, paper_body, ts, words):
    def set_ts(b):
        if ts is None:
            del b["model"]["ts"]
        else:
            b["model"]["ts"] = ts
    art = write_artifact(tmp_path / "a", modified(paper_body, set_ts))
    for argv in (["codegen", art, "--no-build", "--out", tmp_path / "o"],
                 ["bridge", "--controller-folder", art]):
        code, err = cli(argv, capsys)
        assert code == 2 and words in err, err


# -- 3. tracebacks where exit 2, 3 or 4 was promised -------------------------------------------
def test_non_utf8_design_file(tmp_path, capsys):
    code, err = design_case(tmp_path, capsys, PAPER.encode() + b"\n# \xff\n")
    assert code == 2 and "not UTF-8 text (got 'byte 0xff on line" in err
    code, err = design_case(tmp_path, capsys, "# Sécti".encode("latin-1") + PAPER.encode())
    assert code == 2 and "not UTF-8 text (got 'byte 0xe9 on line 1'" in err


def test_array_nested_20000_deep(tmp_path, capsys):
    deep = "[" * 20000 + "]" * 20000
    code, err = design_case(tmp_path, capsys, f"x = {deep}\n" + PAPER)
    assert code == 2 and "nested too deeply" in err
    code, err = design_case(tmp_path, capsys, edit("N = 3", f"N = {deep}"))
    assert code == 2


@pytest.mark.parametrize("old, new, words", [
    ("lambda = 0.99", "lambda = nan", "horizon.lambda: not a finite number (got nan, want a "
     "number in (0, 1))"),
    ("N = 3", "N = inf", "horizon.N: not a finite number (got inf, want an integer in [1, 200])"),
    ("N = 3", "N = nan", "horizon.N: not a finite number (got nan"),
    ("N = 3", "N = true", "horizon.N: expected an integer (got True"),
    ("N = 3", "N = 3.5", "horizon.N: expected an integer (got 3.5"),
    ("N = 3", "N = 1e300", "horizon.N: out of range"),
    ("template_facets = 24", "template_facets = inf", "sets.template_facets: not a finite"),
    ("template_facets = 24", "template_facets = nan", "sets.template_facets: not a finite"),
    ("template_facets = 24", 'template_facets = 24\ntube_template = "tight"',
     "sets.tube_template: unknown template (got 'tight', want one of ['refined', 'compact'])"),
    ("A  = [[0.5, 1.0], [1.0, 1.0]]", "A  = [[0.5, 1e300], [1.0, 1.0]]",
     "model.A[0][1]: out of range (got 1e+300, want |value| <= 1e+08)"),
    ("Q  = { diag = [1.0, 1.0] }", "Q  = { diag = [1e300, 1.0] }",
     "weights.Q.diag[0]: out of range (got 1e+300"),
    ("A  = [[0.5, 1.0], [1.0, 1.0]]", "A  = [[0.5, true], [1.0, 1.0]]",
     "model.A[0][1]: expected a number (got True"),
    ("K = [[-0.72, -0.80], [-0.44, -0.72]]", "K = [[-0.72, false], [-0.44, -0.72]]",
     "gains.K[0][1]: expected a number (got False"),
    ("X  = { lower = [-5.0, -5.0], upper = [4.0, 4.0] }",
     "X  = { lower = [-5.0, true], upper = [4.0, 4.0] }", "constraints.X.lower[1]: expected a "
     "number"),
    ("A  = [[0.5, 1.0], [1.0, 1.0]]", 'A  = [[0.5, "1.0"], [1.0, 1.0]]',
     "model.A[0][1]: expected a number (got '1.0'"),
    ("A  = [[0.5, 1.0], [1.0, 1.0]]", "A  = [[0.5, 1.0], [1.0]]", "model.A: rows of unequal"),
    ("A  = [[0.5, 1.0], [1.0, 1.0]]", "A  = [[[0.5], 1.0], [1.0, 1.0]]",
     "model.A[0][0]: expected a number"),
    ("[model]\n", "model = 5\n[modelx]\n", "model: expected a table (got 5"),
    ('backend = "daqp"', 'backend = "daqp"\nbackoff = "abc"',
     "[codegen].backoff: expected a number (got 'abc', want a number in [0, 0.01])"),
    ('backend = "daqp"', 'backend = "cvxgen"', "[codegen].backend: unknown value"),
    ('backend = "daqp"', 'backend = "daqp"\nfloat_type = 4', "[codegen].float_type: unknown"),
    ('backend = "daqp"', 'backend = "daqp"\nbackof = 1e-6', "[codegen]: unknown key 'backof'"),
])
def test_numbers_and_tables_exit_2(tmp_path, capsys, old, new, words):
    code, err = design_case(tmp_path, capsys, edit(old, new))
    assert code == 2, err
    assert words in err, err


def test_codegen_that_is_not_a_table(tmp_path, capsys):
    text = edit('name = "paper_example"\n', 'name = "paper_example"\ncodegen = 5\n').replace(
        "[codegen]\n", "[codegen_notes]\n")
    code, err = design_case(tmp_path, capsys, text)
    assert code == 2 and "[codegen]: expected a table (got 5" in err, err


def test_unstabilizable_dare_exits_3(tmp_path, capsys):
    # x1 unstable (2.0) and reached by no input: (A, B) is not stabilizable.
    text = edit("A  = [[0.5, 1.0], [1.0, 1.0]]", "A  = [[2.0, 0.0], [0.0, 0.5]]").replace(
        "B  = [[0.0, 1.0], [1.0, 0.0]]", "B  = [[0.0, 0.0], [1.0, 0.0]]")
    code, err = design_case(tmp_path, capsys, text)
    assert code == 3
    assert 'gains.P = "dare": the DARE of (A, B, Q, R) has no stabilising solution' in err


@pytest.mark.parametrize("case, words", [
    ("list", "not a design artifact (got 'list', want a JSON object"),
    ("non-utf8", "the design artifact is not UTF-8 text (got 'byte 0xff"),
    ("no-sets", "sets: missing key"),
    ("N-three", "horizon.N: expected an integer (got 'three'"),
    ("no-theta", "sets.Theta: missing key"),
    ("theta-shape", "sets.Theta: wrong shape"),
    ("dims", "dims.n: does not match the matrices"),
    ("codegen", "[codegen]: expected a table"),
    ("verified", "verified: expected true or false"),
    ("deep", "nested too deeply"),
    ("not-json", "malformed JSON"),
    ("edited", "content hash mismatch"),
    ("lambda-nan", "horizon.lambda: not a finite number"),
])
def test_crafted_design_artifact_exits_2(tmp_path, capsys, paper_body, case, words):
    art = tmp_path / "a"
    raw = {"non-utf8": b'{"format": "apc-design/1", "name": "\xff"}',
           "deep": b'{"x": ' + b"[" * 100000 + b"]" * 100000 + b"}",
           "not-json": b'{"format": '}.get(case)
    if raw is not None:
        art.mkdir()
        (art / "design.json").write_bytes(raw)
    elif case == "list":
        write_artifact(art, [1, 2, 3])
    elif case == "edited":
        write_artifact(art, modified(paper_body, lambda b: b.__setitem__("lambda", 0.5)),
                       rehash=False)
    else:
        edits = {"no-sets": lambda b: b.pop("sets"),
                 "N-three": lambda b: b["dims"].__setitem__("N", "three"),
                 "no-theta": lambda b: b["sets"].pop("Theta"),
                 "theta-shape": lambda b: b["sets"]["Theta"].__setitem__("A", [[1.0]]),
                 "dims": lambda b: b["dims"].__setitem__("n", 3),
                 "codegen": lambda b: b["extra"].__setitem__("codegen", 5),
                 "verified": lambda b: b.__setitem__("verified", "yes"),
                 "lambda-nan": lambda b: b.__setitem__("lambda", float("nan"))}
        write_artifact(art, modified(paper_body, edits[case]))
    out = tmp_path / "out"
    for argv in (["codegen", art, "--no-build", "--out", out],
                 ["sim", art, "--scenario", "paper-fig7"]):
        code, err = cli(argv, capsys)
        assert code == 2 and words in err, err
    assert not out.exists()


def test_sim_drone_steps_on_the_paper_example(capsys, paper_art):
    code, err = cli(["sim", paper_art, "--scenario", "drone-steps"], capsys)
    assert code == 2
    assert "--scenario: 'drone-steps' is written for the drone design, not for " in err


def test_sim_paper_scenario_on_a_design_file_of_other_dimensions(tmp_path, capsys):
    text = edit("C  = [[1.0, 0.0], [0.0, 1.0]]", "C  = [[1.0, 0.0]]").replace(
        "Py = { diag = [1.0, 1.0] }", "Py = { diag = [1.0] }")
    path = tmp_path / "p1.toml"
    path.write_text(text)
    t0 = time.perf_counter()
    code, err = cli(["sim", path, "--scenario", "paper-fig7"], capsys)
    assert code == 2 and "'paper-fig7' is written for the paper_example design" in err
    assert time.perf_counter() - t0 < 5, "checked before the sets are computed"


@pytest.mark.parametrize("command", ["design", "codegen", "sim"])
@pytest.mark.parametrize("where", ["file", "under-file", "read-only"])
def test_out_is_checked_before_any_work(tmp_path, capsys, paper_art, command, where):
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = {"file": afile, "under-file": afile / "sub", "read-only": READ_ONLY}[where]
    words = {"file": "--out: is an existing file, not a folder",
             "under-file": "--out: lies under the file", "read-only": "is not writable"}[where]
    source = DESIGNS / "paper_example.toml" if command == "design" else paper_art
    argv = {"design": ["design", source], "codegen": ["codegen", source, "--no-build"],
            "sim": ["sim", source, "--scenario", "paper-fig7"]}[command]
    t0 = time.perf_counter()
    code, err = cli([*argv, "--out", out], capsys)
    assert code == 2 and words in err, err
    assert time.perf_counter() - t0 < 5, "the output path is checked first"
    assert afile.read_text() == "x"


def test_mock_record_to_a_read_only_path(capsys):
    code, err = cli(["mock-vehicle", "--record", READ_ONLY / "run.npz", "--duration", "0.1"],
                    capsys)
    assert code == 2 and "--record: the folder /proc is not writable" in err


@pytest.mark.parametrize("body, words", [
    ("[1, 2]", "expected a table with name and holds (got 'list'"),
    ('{"holds": [{"p_y": 1e300, "altitude": 1.0, "duration": 5}]}',
     "holds[0].p_y: out of range (got 1e+300, want a number in [-1000, 1000])"),
    ('{"holds": [{"p_y": 0, "altitude": "1.5", "duration": 5}]}',
     "holds[0].altitude: expected a number (got '1.5'"),
    ('{"holds": [{"p_y": 0, "altitude": 1.5, "duration": true}]}',
     "holds[0].duration: expected a number (got True"),
    ('{"holds": [{"p_y": 0, "altitude": 1.5, "duration": 1e300}]}',
     "holds[0].duration: out of range"),
    ('{"holds": [3]}', "holds[0]: expected a table"),
    ('{"holds": []}', "needs a non-empty [[holds]] list"),
    ('{"name": 5, "holds": [{"p_y": 0, "altitude": 1.5, "duration": 5}]}',
     "name: expected a short printable string"),
    ('{"holds": ', "malformed mission file"),
])
def test_mission_file_exits_2(tmp_path, capsys, paper_ts_art, body, words):
    path = tmp_path / "mission.json"
    path.write_text(body)
    code, err = cli(["bridge", "--controller-folder", paper_ts_art, "--mission", path], capsys)
    assert code == 2 and words in err, err


def test_mission_file_not_utf8(tmp_path):
    from firmware_bridge.missions import MissionError, load_mission
    path = tmp_path / "m.toml"
    path.write_bytes(b'name = "\xe9"\n')
    with pytest.raises(MissionError, match="not UTF-8"):
        load_mission(str(path))


@pytest.mark.parametrize("argv, words", [
    (["bridge", "--target-system", "300"],
     "--target-system: out of range (got 300, want [1, 255])"),
    (["bridge", "--target-component", "-1"], "--target-component: out of range"),
    (["bridge", "--duration-scale", "nan"], "--duration-scale: not a finite number (got nan"),
    (["bridge", "--duration-scale", "0"], "--duration-scale: out of range"),
    (["bridge", "--hover-thrust", "1.5"], "--hover-thrust: out of range"),
    (["bridge", "--max-fallback-steps", "0"], "--max-fallback-steps: out of range"),
    (["replay", "x.tlog", "--target-system", "300"], "--target-system: out of range"),
    (["replay", "x.tlog", "--reference", "nan", "1"], "--reference: not a finite number"),
    (["bench", "generated/none", "--steps", "0"], "--steps: out of range"),
    (["bench", "generated/none", "--repeats", "1"], "--repeats: out of range"),
    (["mock-vehicle", "--speed-factor", "inf"], "--speed-factor: not a finite number"),
    (["mock-vehicle", "--speed-factor", "-2"], "--speed-factor: out of range"),
    (["mock-vehicle", "--duration", "nan"], "--duration: not a finite number"),
    (["mock-vehicle", "--position", "nan", "nan", "nan"], "--position: not a finite number"),
    (["mock-vehicle", "--noise", "nan"], "--noise: not POS[,VEL[,ATT]] (got 'nan'"),
    (["mock-vehicle", "--noise", "-1"], "--noise: not POS[,VEL[,ATT]]"),
    (["mock-vehicle", "--hover-throttle", "0"], "--hover-throttle: out of range"),
    (["campaign", "x.toml", "--seed", "-1"], "--seed: out of range"),
    (["identify", "--tlog", "x", "--max-delay", "inf"], "--max-delay: not a finite number"),
    (["sweep", "x.toml", "--param", "lambda=0.9:0.99:100000000"], "COUNT out of range"),
    (["design"], "the following arguments are required: design_file"),
    (["sim", "x.toml", "--scenario", "nope"], "argument --scenario: invalid choice"),
])
def test_flags_exit_2_on_one_line(tmp_path, capsys, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    code, err = cli(argv, capsys)
    assert code == 2 and words in err, err


def test_mock_vehicle_module_checks_its_flags(capsys):
    from firmware_bridge.mock.vehicle import main as mock_main
    assert mock_main(["--position", "nan", "0", "0"]) == 2
    assert "--position: out of range (got nan" in capsys.readouterr().err


# -- 4. replay -------------------------------------------------------------------------------
def write_tlog(path: Path, seconds=2.0, rate=30.0) -> Path:
    """A tlog of a vehicle hovering still: LOCAL_POSITION_NED and ATTITUDE of system 1."""
    from pymavlink.dialects.v20 import common as mavlink
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    for k in range(int(seconds * rate)):
        t_ms = 1000 + int(k * 1000 / rate)
        for msg in (mavlink.MAVLink_local_position_ned_message(t_ms, 0, 0, -1.6, 0, 0, 0),
                    mavlink.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0)):
            out += struct.pack(">Q", t_ms * 1000) + msg.pack(mav)
    path.write_bytes(bytes(out))
    return path


@pytest.mark.parametrize("content", [b"", b"1234567", np.random.default_rng(4096).bytes(4096),
                                     b"\xfe" * 300, "truncated"])
def test_replay_of_a_log_without_a_flight_exits_2(tmp_path, capsys, paper_ts_art, content):
    log = tmp_path / "flight.tlog"
    if content == "truncated":
        full = write_tlog(tmp_path / "full.tlog").read_bytes()
        content = full[:40]                 # less than two samples, cut mid-packet
    log.write_bytes(content)
    code, err = cli(["replay", log, "--controller-folder", paper_ts_art, "--controller", "python"],
                    capsys)
    assert code == 2
    assert "no flight to replay: the log holds no LOCAL_POSITION_NED and ATTITUDE" in err


def test_replay_with_the_wrong_design(tmp_path, capsys, paper_ts_art, paper_art):
    log = write_tlog(tmp_path / "flight.tlog")
    code, err = cli(["replay", log, "--controller-folder", paper_ts_art, "--controller",
                     "python"], capsys)
    assert code == 2 and "not a vehicle design the log can be replayed on" in err
    code, err = cli(["replay", log, "--controller-folder", paper_art, "--controller", "python"],
                    capsys)
    assert code == 2 and "model.ts: missing: apc replay needs the sample time" in err
    code, err = cli(["replay", log, "--controller-folder", tmp_path / "nothing"], capsys)
    assert code == 2 and "cannot read the design artifact" in err


@pytest.mark.parametrize("steps, words", [
    (b"", "unreadable step log (got \"EOFError"),
    (b"PK\x03\x04\x14\x00", "unreadable step log (got \"BadZipFile"),
    ("truncated", "unreadable step log"),
    ("columns", "step log without the columns the regression reads"),
])
def test_replay_with_a_damaged_steps_npz(tmp_path, capsys, paper_ts_art, steps, words):
    log = write_tlog(tmp_path / "flight.tlog")
    npz = tmp_path / "flight.steps.npz"
    if steps in ("truncated", "columns"):
        np.savez(npz, phase_names=np.array(["a"]), meta=json.dumps({"config": {}}),
                 k=np.arange(100.0), **({"x": np.zeros((100, 2))} if steps == "columns" else
                                        {c: np.zeros(100) for c in ("sent", "x", "r")}))
        if steps == "truncated":
            npz.write_bytes(npz.read_bytes()[:300])
    else:
        npz.write_bytes(steps)
    code, err = cli(["replay", log, "--controller-folder", paper_ts_art], capsys)
    assert code == 2 and words in err, err


def test_replay_module_reports_design_errors(tmp_path, capsys):
    from firmware_bridge.replay import main as replay_main
    log = write_tlog(tmp_path / "flight.tlog")
    assert replay_main([str(log), "--controller-folder", str(tmp_path / "none"), "--controller",
                        "python"]) == 2
    assert "cannot read the design artifact" in capsys.readouterr().err


# -- 5. the mocked vehicle ------------------------------------------------------------------
def test_mock_record_reports_the_file_it_wrote(tmp_path, capsys):
    record = tmp_path / "run"
    code, err = cli(["mock-vehicle", "--listen", "127.0.0.1:0", "--duration", "0.2",
                     "--record", record], capsys)
    assert code == 0
    assert (tmp_path / "run.npz").is_file() and not record.exists()
    assert f"trajectory saved to {tmp_path / 'run.npz'}" in err


@contextlib.contextmanager
def _mock(record: Path, *argv: str):
    """``apc mock-vehicle`` at a huge speed factor in its own process, sending to a socket
    of the test's: (its process, that socket); killed at the end if it is still running."""
    inbox = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    inbox.bind(("127.0.0.1", 0))
    inbox.settimeout(20.0)
    proc = subprocess.Popen([sys.executable, "-m", "firmware_bridge.mock.vehicle",
                             "--listen", "127.0.0.1:0", "--target",
                             f"127.0.0.1:{inbox.getsockname()[1]}", "--speed-factor", "1e9",
                             "--record", str(record), *argv], cwd=ROOT,
                            stderr=subprocess.DEVNULL)
    try:
        yield proc, inbox
    finally:
        inbox.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_mock_huge_speed_factor_honours_duration(tmp_path):
    """--duration 1 at a speed factor of 1e9: the mock stops by itself (the wait is bounded:
    a catch-up loop that never looked at the clock again would not return)."""
    with _mock(tmp_path / "fast.npz", "--duration", "1") as (proc, _):
        assert proc.wait(timeout=60) == 0
    with np.load(tmp_path / "fast.npz") as f:
        assert len(f["t"]) > 10


def test_mock_huge_speed_factor_stops_on_sigint(tmp_path):
    """SIGINT once the mock is serving (its first datagram has arrived): it stops, saves its
    record and exits 0."""
    record = tmp_path / "sig.npz"
    with _mock(record) as (proc, inbox):
        inbox.recv(2048)                   # the loop runs: it has sent its first message
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    assert record.is_file()

# -- 8. two endpoints claiming the vehicle ----------------------------------------------------
LOOPBACK = "127.0.0.1"


def _wait_bound(port: int, deadline: float) -> None:
    """Until someone (the bridge) has bound ``port``."""
    while time.monotonic() < deadline:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind((LOOPBACK, port))
        except OSError:
            return
        finally:
            probe.close()
        time.sleep(0.02)


def _race(port: int, key: bytes | None, seen: dict, stop: threading.Event) -> None:
    """The attack: 15 HEARTBEATs of system 1/1 at 5 Hz at the bridge's port from another
    socket, then the real (mocked) vehicle starts and serves until ``stop``."""
    from pymavlink.dialects.v20 import common as mavlink

    from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
    _wait_bound(port, time.monotonic() + 60)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind((LOOPBACK, 0))
    seen["attacker"] = attacker.getsockname()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for _ in range(15):
        hb = mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16,
                                  mavlink.MAV_STATE_STANDBY)
        attacker.sendto(hb.pack(mav), (LOOPBACK, port))
        time.sleep(0.2)
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=(LOOPBACK, port),
                                     signing_key=key, record_period_s=0.05))
    seen["vehicle"], seen["vehicle_address"] = vehicle, vehicle.address
    try:
        vehicle.serve_forever(stop)
    finally:
        vehicle.close()
        attacker.setblocking(False)
        seen["sent_to_attacker"] = 0
        while True:
            try:
                attacker.recvfrom(65535)
            except OSError:
                break
            seen["sent_to_attacker"] += 1
        attacker.close()


def _race_flight(folder, capsys, *argv, key=None) -> tuple[int, str, dict]:
    port, seen, stop = free_udp_port(), {}, threading.Event()
    thread = threading.Thread(target=_race, args=(port, key, seen, stop), daemon=True)
    thread.start()
    try:
        code, err = cli(["bridge", "--connect", f"udpin:{LOOPBACK}:{port}",
                         "--controller-folder", folder, "--controller", "python", "--no-plots",
                         *argv], capsys)
    finally:
        stop.set()
        thread.join(timeout=30)
    return code, err, seen


@pytest.fixture(scope="module")
def drone_folder(drone_design, tmp_path_factory):
    folder = tmp_path_factory.mktemp("race") / "drone"
    drone_design.save(folder)
    return folder


def test_an_attacker_who_speaks_first_cannot_have_the_vehicle_armed(drone_folder, capsys):
    """The race for the pinned endpoint: an attacker's HEARTBEATs with the vehicle's ids
    reach the bridge before the vehicle does. The bridge sees two endpoints claim system
    1/1 before anything is armed and refuses, on one line naming both, with exit 6."""
    code, err, seen = _race_flight(drone_folder, capsys)
    lines = [line for line in err.splitlines() if line.startswith("apc bridge:")]
    assert code == 6, err
    assert len(lines) == 1 and "two-endpoints" in lines[0], err
    a_host, a_port = seen["attacker"]
    v_host, v_port = seen["vehicle_address"]
    assert f"{a_host}:{a_port}" in lines[0] and f"{v_host}:{v_port}" in lines[0], lines[0]
    assert "refused" not in lines[0] and "COMMAND_ACK" not in lines[0]
    assert not seen["vehicle"].trajectory()["armed"].any()          # nothing was armed


def test_with_signing_the_attacker_is_dropped_and_the_flight_completes(drone_folder, capsys,
                                                                       tmp_path):
    """The same race on a signed link: the attacker's unsigned HEARTBEATs are rejected
    (``rejected_signature``), the vehicle is pinned, and the mission completes."""
    key = "c0ffee" * 10 + "0123"
    code, err, seen = _race_flight(drone_folder, capsys, "--signing-key", key,
                                   "--duration-scale", "0.1", "--log", tmp_path / "f.tlog",
                                   key=bytes.fromhex(key))
    assert code == 0, err
    summary = json.loads((tmp_path / "f.summary.json").read_text())
    assert summary["result"] == "completed"
    assert summary["rejected_datagrams"]["rejected_signature"] >= 15
    assert summary["link"]["unpinned"] == 0 and seen["sent_to_attacker"] == 0


# -- 9. cross-references between the fields of a design file -----------------------------------
DRONE = (DESIGNS / "drone.toml").read_text()
DRONE_PREDICTED = 'predicted = ["roll", "roll_rate", "roll_cmd_prev"]'
DRONE_STATES = 'states = ["p_y", "p_z", "v_y", "v_z", "roll", "roll_rate", "roll_cmd_prev"]'
ALLOWED = "['p_y', 'p_z', 'v_y', 'v_z', 'roll', 'roll_rate', 'roll_cmd_prev']"


def drone_edit(old, new, count=-1):
    assert old in DRONE, old
    return DRONE.replace(old, new, count)


@pytest.mark.parametrize("text, words", [
    (drone_edit(DRONE_PREDICTED, 'predicted = ["roll", "nosuchstate"]'),
     f"vehicle.predicted: names no state of the design (got 'nosuchstate', want one of "
     f"{ALLOWED})"),
    (drone_edit(DRONE_PREDICTED, 'predicted = ["roll", "roll_rate", "roll"]'),
     "vehicle.predicted: names repeat"),
    (drone_edit(DRONE_PREDICTED, 'predicted = ["roll", "roll_rate"]'),
     "vehicle.predicted: the model row of 'roll' involves the measured state 'roll_cmd_prev'"),
    (drone_edit(DRONE_STATES, 'states = ["p_y", "p_z", "v_y", "v_z", "roll", "roll_rate"]'),
     "vehicle.states: expected 7 names, one per row of model.A"),
    (drone_edit(DRONE_STATES, 'states = ["p_y", "p_z", "v_y", "v_z", "roll", "roll", "x"]'),
     "vehicle.states: names repeat"),
    (drone_edit('"roll_cmd_prev"]\ninputs', '"roll_cmd"]\ninputs'),
     "signals.states: differs from [vehicle] states"),
    (drone_edit('outputs = ["p_y", "p_z"]', 'outputs = ["p_y"]'),
     "signals.outputs: expected 2 names"),
])
def test_a_cross_reference_between_fields_exits_2_before_any_work(tmp_path, capsys, monkeypatch,
                                                                  text, words):
    """A field naming what another field does not have is bad input (exit 2), reported with
    the field and the names it may use, before any design work (``certify`` is never
    reached): no longer an internal error after the sets were computed."""
    import apc_codegen.cli as cli_module

    def no_work(spec):
        raise AssertionError("the design was worked on before its fields were checked")
    monkeypatch.setattr(cli_module, "certify", no_work)
    shutil.copy(DESIGNS / "drone.sets.toml", tmp_path)       # the file it reads D_1 from
    code, err = design_case(tmp_path, capsys, text)
    assert code == 2, err
    assert words in err, err


def test_an_artifact_whose_predicted_state_names_nothing_exits_2_for_the_bridge(
        tmp_path, capsys, drone_design):
    body = modified(drone_design.to_dict(),      # (a copy: the design is the session's)
                    lambda b: b["extra"]["vehicle"].__setitem__("predicted", ["nosuchstate"]))
    art = write_artifact(tmp_path / "a", body)
    code, err = cli(["bridge", "--controller-folder", art], capsys)
    assert code == 2 and "vehicle.predicted: names no state of the design" in err, err


# -- 10. messages that name what they are about -------------------------------------------------
@pytest.fixture
def held_port():
    """A UDP port on loopback that another program holds."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    yield sock.getsockname()[1]
    sock.close()


def test_a_bridge_port_in_use_is_named(capsys, drone_folder, held_port):
    code, err = cli(["bridge", "--connect", f"udpin:{LOOPBACK}:{held_port}", "--controller-folder",
                     drone_folder, "--controller", "python"], capsys)
    assert code == 2 and "[Errno" not in err, err
    assert (f"--connect udpin:{LOOPBACK}:{held_port}: cannot bind UDP {LOOPBACK}:{held_port} "
            "(got Address already in use") in err, err


def test_a_mock_port_in_use_is_named(capsys, held_port):
    code, err = cli(["mock-vehicle", "--listen", f"{LOOPBACK}:{held_port}", "--duration", "0.1"],
                    capsys)
    assert code == 2 and "[Errno" not in err, err
    assert f"--listen: cannot bind UDP {LOOPBACK}:{held_port} (got Address already in use" in err


@pytest.fixture(scope="module")
def hover_log(drone_folder, tmp_path_factory) -> Path:
    """A short hover of the bridge (Python controller) against the lockstep mock: its tlog,
    with the step log beside it."""
    from firmware_bridge.bridge import Bridge, BridgeConfig
    from firmware_bridge.mock.vehicle import MockConfig, MockVehicle
    log = tmp_path_factory.mktemp("hover") / "hover.tlog"
    bridge = Bridge(BridgeConfig(connect=f"udpin:{LOOPBACK}:0", controller_folder=str(drone_folder),
                                 controller="python", duration_scale=0.1, lockstep=True,
                                 log=str(log), max_wall_s=120.0))
    vehicle = MockVehicle(MockConfig(listen=(LOOPBACK, 0), target=bridge.address, lockstep=True))
    stop = threading.Event()
    thread = threading.Thread(target=vehicle.serve_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        assert bridge.run()["result"] == "completed"
    finally:
        stop.set()
        thread.join(timeout=10)
        vehicle.close()
    return log


def _middle_setpoint(data: bytes) -> int:
    """Offset of the middle of a SET_ATTITUDE_TARGET packet near the middle of a tlog (records:
    an 8-byte time, then one MAVLink 2 packet)."""
    i = 0
    while i < len(data):
        size = 12 + data[i + 9] + (13 if data[i + 10] & 0x01 else 0)
        msg_id = data[i + 15] | data[i + 16] << 8 | data[i + 17] << 16
        if msg_id == 82 and i > len(data) // 2:
            return i + 8 + size // 2
        i += 8 + size
    raise AssertionError("no SET_ATTITUDE_TARGET in the second half of the log")


def _copy_flight(log: Path, folder: Path, garbage: bytes = b"") -> Path:
    """The flight's tlog (with ``garbage`` inside a setpoint near its middle) and step log in
    ``folder``."""
    folder.mkdir()
    data = log.read_bytes()
    cut = _middle_setpoint(data)
    (folder / log.name).write_bytes(data[:cut] + garbage + data[cut:])
    steps = log.with_name(log.stem + ".steps.npz")
    (folder / steps.name).write_bytes(steps.read_bytes())
    return folder / log.name


def test_a_replay_of_a_tlog_with_garbage_inside_names_the_damage(tmp_path, capsys, hover_log,
                                                                 drone_folder):
    """20 KB of garbage inside a bridge's tlog (in a setpoint's packet): the replay does not
    reproduce the flight (exit 1) and says why on one line: the log is damaged, by how much."""
    log = _copy_flight(hover_log, tmp_path / "bad", np.random.default_rng(1).bytes(20000))
    code, err = cli(["replay", log, "--controller-folder", drone_folder], capsys)
    assert code == 1
    assert len(err.splitlines()) == 1 and "not reproduced: the tlog is damaged: 20" in err, err
    assert "are in no MAVLink record" in err and "(BAD_DATA)" in err, err
    assert main(["replay", str(log), "--controller-folder", str(drone_folder), "--json"]) == 1
    damage = json.loads(capsys.readouterr().out)["damage"]
    assert damage["bytes"] >= 19000 and damage["bad_records"] >= 1


def test_the_human_replay_summary_prints_no_raw_dict_or_unrounded_number(tmp_path, capsys,
                                                                          hover_log, drone_folder):
    log = _copy_flight(hover_log, tmp_path / "good")
    assert main(["replay", str(log), "--controller-folder", str(drone_folder)]) == 0
    out = capsys.readouterr().out
    assert "{" not in out and "'" not in out, out
    assert re.search(r"step p50 \d+\.\d µs", out), out
    assert not re.search(r"\d\.\d{6,}", out), out
    assert "regression: reproduced: " in out, out
