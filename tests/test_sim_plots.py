"""The closed-loop figures of the paper example: Fig. 7 trajectories and Fig. 6(b) DEOA sets."""

import pytest

from apc_codegen.plots.sim import write_sim_plots
from apc_codegen.sim.closed_loop import simulate
from apc_codegen.sim.scenarios import scenario


@pytest.fixture(scope="module")
def paper_run(paper_design):
    art = paper_design.artifact()
    return art, simulate(art, scenario("paper-fig7", art), "apc")


def test_sim_plots_writes_both_figures(paper_run, tmp_path):
    art, result = paper_run
    paths = write_sim_plots(art, result, tmp_path)
    assert paths == [tmp_path / "trajectories.png", tmp_path / "deoa.png"]
    for path in paths:
        assert path.stat().st_size > 0, path
