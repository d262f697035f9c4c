"""Each class of bad input gets its exit code and a one-line message, never a traceback."""

import re

import pytest

from apc_codegen.cli import main

from .conftest import DESIGNS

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
    (edit("B  = [[0.0, 1.0], [1.0, 0.0]]", "B  = [[0.0, 1.0, 2.0]]"), r"model\.B: has 1 rows, expected 2"),
    (edit("K = [[-0.72, -0.80], [-0.44, -0.72]]", "K = [[-0.72], [-0.44]]"),
     r"gains\.K: has 1 columns, expected 2"),
    (edit("X  = { lower = [-5.0, -5.0], upper = [4.0, 4.0] }",
          "X  = { lower = [1.0, -5.0], upper = [4.0, 4.0] }"),
     r"constraints\.X: does not contain the origin: coordinate 0"),
    (edit("D2 = { lower = [-0.05, -0.05], upper = [0.05, 0.05] }",
          "D2 = { A = [[1.0, 0.0], [-1.0, 0.0]], b = [0.1, 0.1] }"),
     r"constraints\.D2: is unbounded"),
    (edit("Q  = { diag = [1.0, 1.0] }", "Q  = { diag = [1.0, -1.0] }"),
     r"weights\.Q: is not positive definite"),
    (edit("lambda = 0.99", "lambda = 1.0"), r"horizon\.lambda: out of range \(got 1, want a number in \(0, 1\)\)"),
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
    assert re.search(r"Assumption 7 fails: .*scale 0\.\d+ \(worst vertex \[.*\], short by", err), err


def test_assumption17_failure_exits_3(tmp_path, capsys):
    code, err = run(tmp_path, edit("C  = [[1.0, 0.0], [0.0, 1.0]]", "C  = [[1.0, 0.0]]")
                    .replace("Py = { diag = [1.0, 1.0] }", "Py = { diag = [1.0] }"), capsys)
    assert code == 3
    assert "Assumption 17 fails" in err and "rank" in err
