"""Gains of Algorithm 1 and their checks: DARE terminal cost, spectral radii, rank (Ass. 17)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from apc_codegen.design.config import DesignSpec
from apc_codegen.design.invariance import spectral_radius
from apc_codegen.errors import CertificationError

__all__ = ["Gains", "dare_gain", "riccati_residual", "steady_matrix", "steady_map",
           "compute_gains"]


def dare_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Solution ``P`` of the DARE and the gain ``K̄`` of ``u = K̄ x`` (sign as in eq. 17)."""
    P = sla.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K


def riccati_residual(A, B, Q, R, P, K) -> float:
    """Largest eigenvalue of ``A_K̄ᵀ P A_K̄ - P + Q + K̄ᵀ R K̄``; inequality (23) needs ``<= 0``."""
    AK = A + B @ K
    M = AK.T @ P @ AK - P + Q + K.T @ R @ K
    return float(np.max(np.linalg.eigvalsh(0.5 * (M + M.T))))


def steady_matrix(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``[[A - I, B], [C, 0]]`` of eq. (14e); Assumption 17 asks it to be nonsingular."""
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    return np.block([[A - np.eye(n), B], [C, np.zeros((p, m))]])


def steady_map(A, B, Bd, C) -> tuple[np.ndarray, np.ndarray]:
    """``(F, G)`` with ``(x_s, u_s) = F d_s + G y_s`` (Remark 19, from eq. 14e)."""
    n = A.shape[0]
    Minv = np.linalg.inv(steady_matrix(A, B, C))
    return Minv[:, :n] @ (-Bd), Minv[:, n:]


@dataclass(frozen=True, eq=False)
class Gains:
    """P, K̄ (given or from the DARE) and the facts checked about the gains."""

    P: np.ndarray
    K_bar: np.ndarray
    P_source: str
    rho: dict
    riccati_residual: float
    steady_rank: int
    steady_size: tuple
    steady_condition: float

    @property
    def assumption17(self) -> bool:
        r, c = self.steady_size
        return r == c and self.steady_rank == r


def compute_gains(spec: DesignSpec) -> Gains:
    """Compute P and K̄ if asked, and check ρ(A_K), ρ(A_L), ρ(A_K̄) < 1 (fatal) and (23)."""
    if spec.P is None:
        try:
            P, K_bar = dare_gain(spec.A, spec.B, spec.Q, spec.R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise CertificationError(
                f'design {spec.name}: gains.P = "dare": the DARE of (A, B, Q, R) has no '
                f'stabilising solution (got '
                f'"{str(exc).strip()}", want (A, B) stabilisable and no mode of A that Q does not '
                'see on the unit circle; or give P and K_bar)', check="gains.P") from None
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(K_bar))):
            raise CertificationError(f'design {spec.name}: gains.P = "dare": the DARE of (A, B, '
                                     'Q, R) has no finite solution (want (A, B) stabilisable; '
                                     'or give P and K_bar)', check="gains.P")
        source = "dare"
    else:
        P, K_bar, source = spec.P, spec.K_bar, "given"
    rho = {
        "A_K": spectral_radius(spec.A + spec.B @ spec.K),
        "A_L": spectral_radius(np.eye(spec.nd) - spec.L @ spec.Bd),
        "A_Kbar": spectral_radius(spec.A + spec.B @ K_bar),
    }
    for name, value in rho.items():
        if value >= 1.0:
            raise CertificationError(
                f"ρ({name}) = {value:.6f} >= 1: the "
                f"{'observer' if name == 'A_L' else 'closed loop'} is not stable "
                f"(margin {1.0 - value:.3g})", check=f"rho({name})", margin=1.0 - value)
    M = steady_matrix(spec.A, spec.B, spec.C)
    sv = np.linalg.svd(M, compute_uv=False)
    rank = int(np.sum(sv > 1e-10 * sv[0]))
    cond = float(sv[0] / sv[-1]) if M.shape[0] == M.shape[1] and sv[-1] > 0 else float("inf")
    return Gains(P=P, K_bar=K_bar, P_source=source, rho=rho,
                 riccati_residual=riccati_residual(spec.A, spec.B, spec.Q, spec.R, P, K_bar),
                 steady_rank=rank, steady_size=M.shape, steady_condition=cond)
