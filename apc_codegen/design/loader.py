"""Every command's way in: a design file (certified now) or a design artifact (read back)."""

from __future__ import annotations

from pathlib import Path

from apc_codegen.design.artifact import Artifact, load_artifact
from apc_codegen.design.build import build_design
from apc_codegen.design.config import load_design_file

__all__ = ["load_any_design"]


def load_any_design(path: str | Path, before_build=None) -> Artifact:
    """A design file (TOML, computed now) or a design artifact (design.json or its folder).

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
    return build_design(spec).artifact()
