"""Every setting of code generation and its default, in one place.

What the ``[codegen]`` table of a design file may set (and ``apc codegen``'s flags override),
resolved for one target: the backend, the precision (the target's unless asked), P_N's
back-off and the acceptance test's tolerance. The solver settings baked into the generated
solvers and the host's iteration limit are here too.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from apc_codegen.design.artifact import Artifact
from apc_codegen.design.config import check_codegen_table
from apc_codegen.errors import DesignFileError
from apc_codegen.qp import problems

__all__ = ["BACKENDS", "CodegenOptions", "HOST_ITER_LIMIT", "OSQP_SETTINGS",
           "STATIC_QP_SETTINGS", "STATIC_QP_SETTINGS_FLOAT", "instances_per_process"]

BACKENDS = ("osqp", "daqp")

#: OSQP settings baked into each generated workspace (embedded mode 2). P_N's pair with the
#: back-off and the polishing (see qp.EMBEDDED_OSQP_SETTINGS); the static QPs are tiny
#: projections, solved tightly with a fixed rho.
OSQP_SETTINGS = problems.EMBEDDED_OSQP_SETTINGS
STATIC_QP_SETTINGS = {**OSQP_SETTINGS, "eps_abs": 1e-8, "eps_rel": 1e-8, "rho": 1.0,
                      "adaptive_rho": 0}
#: Single precision cannot resolve 1e-8: the static QPs then stop at 1e-5.
STATIC_QP_SETTINGS_FLOAT = {**STATIC_QP_SETTINGS, "eps_abs": 1e-5, "eps_rel": 1e-5}

#: DAQP's iteration limit on the host, where no real-time budget caps it (its default).
HOST_ITER_LIMIT = 10000

#: How many controllers of one generated folder a process may run at once, per backend: OSQP's
#: generated solvers are static (one per design), DAQP's live in each workspace.
_INSTANCES = {"osqp": 1, "daqp": None}


def instances_per_process(backend: str) -> int | None:
    """Controllers of one folder a process may run at once (None: any number)."""
    return _INSTANCES[backend]


@dataclass(frozen=True)
class CodegenOptions:
    """What the ``[codegen]`` table of a design file may set, resolved (no None left)."""

    backend: str = "osqp"
    #: ``double`` or ``float``; default: the target's (double on the host and the M7, float
    #: on the M4F).
    float_type: str = "double"
    #: Rows of P_N are backed off by this much (in the units of each set's row), so an
    #: approximate solution still satisfies the certified constraints; every solution is
    #: then checked against the certified rows in C before it is used. Default: 1e-4 in
    #: single precision (smaller back-offs made DAQP report the thin rows of D_s infeasible
    #: in float); in double 6e-5 for OSQP (its primal residual at termination is at most
    #: eps_abs + eps_rel |z|_inf, about 1e-5 (1 + 5) on these designs; 1e-4 took 70 % off the
    #: width of D_s's thin rows and made ADMM slower), 1e-8 for DAQP (run with primal_tol 1e-9).
    backoff: float | None = None
    #: Largest violation of a certified row that the check in C accepts (rounding): 1e-9 in
    #: double; 1e-5 in single precision, where A z rounds to about 1e-5 (1e-6 rejected a
    #: third of DAQP's correct solutions, measured by `apc bench`'s fallbacks on the M4F).
    accept_tol: float | None = None

    @classmethod
    def from_artifact(cls, art: Artifact, default_float: str = "double",
                      **override) -> "CodegenOptions":
        """The design file's ``[codegen]`` table, ``override`` (None: not given) on top, the
        defaults for whatever is left (``default_float``: the target's precision)."""
        where = f"design {art.name}: [codegen]"
        table = {**check_codegen_table(art.extra.get("codegen", {}), where),
                 **{k: v for k, v in override.items() if v is not None}}
        check_codegen_table(table, where)
        opts = cls(**{"float_type": default_float,
                      **{k: (float(v) if k in ("backoff", "accept_tol") else v)
                         for k, v in table.items()}})
        if opts.backend not in BACKENDS:
            raise DesignFileError(f"[codegen].backend = {opts.backend!r}: expected one of "
                                  f"{list(BACKENDS)}")
        if opts.float_type not in ("double", "float"):
            raise DesignFileError(f"[codegen].float_type = {opts.float_type!r}: "
                                  "expected 'double' or 'float'")
        single = opts.float_type == "float"
        if opts.backoff is None:
            opts = replace(opts, backoff=1e-4 if single else 6e-5 if opts.backend == "osqp"
                           else 1e-8)
        if opts.accept_tol is None:
            opts = replace(opts, accept_tol=1e-5 if single else 1e-9)
        return opts
