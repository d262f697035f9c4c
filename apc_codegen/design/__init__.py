"""The design stage: design file -> :class:`Design` (gains, verified sets) -> ``design.json``."""

from apc_codegen.design.artifact import Artifact, load_artifact
from apc_codegen.design.build import Design, build_design
from apc_codegen.design.config import DesignSpec, load_design_file
from apc_codegen.design.polytope import Polytope

__all__ = ["Artifact", "Design", "DesignSpec", "Polytope", "build_design", "load_artifact",
           "load_design_file"]
