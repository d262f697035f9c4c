"""The QP stage: the three parametric QPs of Algorithm 1 and the Python reference controllers."""

from apc_codegen.qp.controller import (
    CONTROLLERS,
    ApcController,
    ConventionalController,
    make_controller,
)
from apc_codegen.qp.problems import ParametricQP, p_d, p_n, p_r

__all__ = ["CONTROLLERS", "ApcController", "ConventionalController", "ParametricQP",
           "make_controller", "p_d", "p_n", "p_r"]
