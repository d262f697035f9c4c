"""The offline pipeline's way in: a design file certified now, or a design artifact read back.

``design file -> Design (gains, sets, checks) -> P_N's kept rows`` is :func:`certify`; the
rows are the one result of the QP stage that costs LPs (about 1 s on the drone), so they are
recorded in ``design.json`` and no later stage (codegen, sim, bench, campaign, the bridge)
computes them again. :func:`artifact_of` is what every command reads a design with.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from apc_codegen.design.artifact import Artifact, load_artifact
from apc_codegen.design.build import Design, build_design
from apc_codegen.design.config import DesignSpec, load_design_file
from apc_codegen.qp import problems

__all__ = ["certify", "artifact_of"]


def certify(spec: DesignSpec) -> Design:
    """:func:`~apc_codegen.design.build.build_design`, with P_N's kept rows recorded (a design
    that does not certify has no controller to build, and none are recorded)."""
    design = build_design(spec)
    if not design.verified:
        return design
    rows = problems.p_n_rows(design.artifact())
    return replace(design, p_n_rows=tuple(int(i) for i in rows))


def artifact_of(path: str | Path, before_build=None) -> Artifact:
    """A design file (TOML, certified now) or a design artifact (design.json or its folder).

    ``before_build(spec)`` runs once the file is read and validated (``spec`` has the name and
    the dimensions), before the (slow) sets are computed: the commands check their output
    paths and flags against the design there.
    """
    p = Path(path)
    if p.is_dir() or p.suffix == ".json":
        art = load_artifact(p)
        if before_build is not None:
            before_build(art)
        return art
    spec = load_design_file(p)
    if before_build is not None:
        before_build(spec)
    return certify(spec).artifact()
