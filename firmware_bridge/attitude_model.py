"""The vehicle's attitude loop and the prediction models built from it.

:class:`AttitudeLoop` is the identified loop from the roll *command* φ_c to the roll φ, a
second-order loop with a dead time, ``φ'' = ω_n² (k φ_c(t - τ) - φ) - 2 ζ ω_n φ'``
(:mod:`.identify` fits it to a flight); :func:`attitude_model`, :func:`lateral_model`,
:func:`vertical_model` and :func:`drone_model` turn it into the exact zero-order-hold models of a
sampling period that the drone's design embeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.signal import lfilter, ss2tf

from apc_codegen.errors import UsageError

__all__ = ["IdentifyError", "AttitudeLoop", "attitude_model", "lateral_model", "vertical_model",
           "drone_model", "DRONE_STATES", "response"]


class IdentifyError(UsageError):
    """A log without the data an identification needs, or a fit that failed (exit 2)."""


@dataclass(frozen=True)
class AttitudeLoop:
    """The roll loop ``φ'' = ω_n² (φ_c(t - delay) - φ) - 2 ζ ω_n φ'``.

    Its static gain is 1: PX4's attitude loop (a P loop around a rate PID with an integrator)
    has no steady roll error; a trim offset shows up as a lateral acceleration, which the
    disturbance observer estimates.

    Attributes
    ----------
    omega_n : float
        Natural frequency [rad/s].
    zeta : float
        Damping ratio.
    delay : float
        Dead time [s] from sending φ_c to its effect (link, estimator, mixer, motors).
    """

    omega_n: float
    zeta: float
    delay: float

    def step_times(self, fractions=(0.1, 0.5, 0.632, 0.9), dt: float = 1e-4) -> list[float]:
        """Times [s] at which the unit-step response of φ reaches ``fractions`` of its end."""
        t = np.arange(0.0, 3.0, dt)
        phi = _simulate_step(self, t)
        return [float(np.interp(f, phi, t)) for f in fractions]


def _continuous(loop: AttitudeLoop) -> tuple[np.ndarray, np.ndarray]:
    w, z = loop.omega_n, loop.zeta
    A = np.array([[0.0, 1.0], [-w * w, -2.0 * z * w]])
    B = np.array([[0.0], [w * w]])
    return A, B


def _zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation over ``h`` of ``x' = A x + B u`` with u held."""
    n, m = B.shape
    M = expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
    return M[:n, :n], M[:n, n:]


def response(loop: AttitudeLoop, dt: float, u: np.ndarray, x0=(0.0, 0.0)) -> np.ndarray:
    """Roll and roll rate of the loop every ``dt`` from ``x0`` under ``u`` (held over each
    ``dt``): row k is the state before ``u[k]`` acts.

    ``x(k) = Ad^k x0 + sum_{j<k} Ad^(k-1-j) Bd u(j)``; both terms run through
    ``scipy.signal.lfilter`` (the free response as the impulse response of a system whose
    input matrix is x0), which is exact for this LTI system and a C loop, not a Python one.
    """
    A, B = _continuous(loop)
    Ad, Bd = _zoh(A, B, dt)
    eye, zero = np.eye(2), np.zeros((2, 1))
    forced, den = ss2tf(Ad, Bd, eye, zero)
    free, _ = ss2tf(Ad, np.asarray(x0, float).reshape(2, 1), eye, zero)
    impulse = np.zeros(len(u) + 1)
    impulse[0] = 1.0
    return np.column_stack([lfilter(forced[i], den, u) + lfilter(free[i], den, impulse)[1:]
                            for i in range(2)])


def _simulate_step(loop: AttitudeLoop, t: np.ndarray) -> np.ndarray:
    return response(loop, float(t[1] - t[0]), (t >= loop.delay).astype(float))[:, 0]


def attitude_model(loop: AttitudeLoop, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """The loop sampled every ``ts`` with the command held: states (φ, φ', φ_c(k-1)).

    For a dead time ``0 <= delay <= ts`` the command of step k acts from ``k ts + delay``, so
    over one period the previous command acts for ``delay`` and the new one for the rest::

        [φ, φ'](k+1) = Φ [φ, φ'](k) + Γ_1 φ_c(k-1) + Γ_0 φ_c(k),   φ_c(k-1)(k+1) = φ_c(k)

    Returns ``(A, B)`` of that three-state model.
    """
    A, B = lateral_model(loop, ts, 0.0)
    return A[2:, 2:], B[2:]


def lateral_model(loop: AttitudeLoop, ts: float, g: float,
                  drag: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The lateral channel ``(p, v, φ, φ', φ_c(k-1))`` sampled every ``ts`` (exact ZOH).

    ``p' = v``, ``v' = g φ - c v`` (``c = drag``, a linear drag [1/s]) and the attitude loop
    of ``loop``, whose command acts after its dead time (see :func:`attitude_model`).
    Returns ``(A, B)`` (5 x 5, 5 x 1).
    """
    if not 0.0 <= loop.delay <= ts:
        raise IdentifyError(f"the dead time {loop.delay:.4f} s must lie in [0, t_s = {ts:.4f}] s "
                            "for the one-step input memory of the design model")
    Ac_att, Bc_att = _continuous(loop)
    Ac = np.zeros((4, 4))
    Ac[0, 1], Ac[1, 1], Ac[1, 2] = 1.0, -drag, g
    Ac[2:, 2:] = Ac_att
    Bc = np.vstack([np.zeros((2, 1)), Bc_att])
    Phi, _ = _zoh(Ac, Bc, ts)
    Phi_rest, G_rest = _zoh(Ac, Bc, ts - loop.delay)
    _, G_delay = _zoh(Ac, Bc, loop.delay)
    A = np.zeros((5, 5))
    A[:4, :4] = Phi
    A[:4, 4] = (Phi_rest @ G_delay)[:, 0]      # previous command, acting during [0, delay)
    B = np.zeros((5, 1))
    B[:4, 0] = G_rest[:, 0]                    # new command, acting during [delay, ts)
    B[4, 0] = 1.0
    return A, B


#: State order of the drone design with its attitude loop (``designs/drone.toml``).
DRONE_STATES = ("p_y", "p_z", "v_y", "v_z", "roll", "roll_rate", "roll_cmd_prev")


def vertical_model(ts: float, g: float, drag: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The vertical channel ``(p_z, v_z)`` (z down) sampled every ``ts`` (exact ZOH):
    ``p' = v``, ``v' = g (1 - T/(m g)) - c v`` with input ``1 - T/(m g)`` and a linear drag
    ``c = drag`` [1/s]; with no drag, the paper's double integrator with its ``t_s² g / 2``."""
    return _zoh(np.array([[0.0, 1.0], [0.0, -drag]]), np.array([[0.0], [g]]), ts)


def drone_model(loop: AttitudeLoop, ts: float, g: float, drag: float = 0.0):
    """``(A, B, C)`` of the drone design: the lateral channel of :func:`lateral_model` and the
    vertical one of :func:`vertical_model` (input ``1 - T/(m g)``, z down), both with the
    linear drag ``drag`` [1/s], states :data:`DRONE_STATES`."""
    Ay, By = lateral_model(loop, ts, g, drag)
    y = [0, 2, 4, 5, 6]
    z = [1, 3]
    A, B = np.zeros((7, 7)), np.zeros((7, 2))
    A[np.ix_(y, y)], B[y, 0] = Ay, By[:, 0]
    A[np.ix_(z, z)], B[z, 1:] = vertical_model(ts, g, drag)
    C = np.zeros((2, 7))
    C[0, 0] = C[1, 1] = 1.0
    return A, B, C
