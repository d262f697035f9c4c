"""The design report of the paper example: every set named, every figure written."""

from apc_codegen.plots.report import FIGURES, write_report


def test_report_names_every_set_and_writes_every_figure(paper_design, tmp_path):
    path = write_report(paper_design, tmp_path)
    assert path == tmp_path / "report.md"
    text = path.read_text()
    for name in paper_design.sets:
        assert f"| {name} |" in text, name
    assert "template in channels of more than two dimensions: `refined`" in text
    for figure in FIGURES:
        assert f"]({figure})" in text
        assert (tmp_path / figure).stat().st_size > 0, figure
