"""Robustness of the hold loop: classical margins of APC where it is linear.

Near a reachable steady state nothing in APC is active: P_d and P_r pass d̂ and r through,
and while ``x - x_s`` lies in the tube S_K, P_N puts the nominal state on the target
(``x̄(0) = x_s``, ``v = u_s``), so the applied input is ``u = u_s + K (x - x_s)`` (eq. 12)
with ``(x_s, u_s) = F d̂ + G r`` (eq. 14e) and d̂ from the disturbance observer (eq. 4). That
controller is linear time-invariant, and its loop, broken at one plant input at a time (the
other inputs closed), has gain, phase and delay margins and a peak sensitivity M_s like any
other. The certificate does not need them (it covers every plant inside D_1); they say how the
loop reacts to what D_1 does not model, e.g. an autopilot's extra lag: PX4 SIH's roll loop
lags the identified model by 4-8 degrees at 1.4-2 Hz, and the state arrives 10-20 ms old.

States the vehicle predicts from the commands it sent (``[vehicle] predicted``: the bridge
runs their rows of the model on the sent inputs) follow the controller's output, not the plant
input, so the loop sees only what the real vehicle adds to the model through the measured
states.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from apc_codegen.design.gains import steady_map, steady_matrix

__all__ = ["LoopMargins", "loop_gain", "closed_loop_matrix", "hold_loop_margins",
           "predicted_states", "sample_time"]

#: Frequencies [Hz] of the margin search: log-spaced from FMIN_HZ to just below Nyquist.
FMIN_HZ = 0.005
POINTS = 4000


@dataclass(frozen=True)
class LoopMargins:
    """Margins of the hold loop broken at one plant input (``inf``: no such crossing).

    Attributes
    ----------
    input : str
        The input's name.
    crossover_hz : float
        The gain crossover with the smallest phase margin.
    phase_margin_deg, delay_margin_s : float
        The smallest phase margin and the smallest delay margin [s] (phase margin / crossover
        frequency) over the gain crossovers.
    gain_margin_db : float
        By how much the loop gain may grow before it reaches -1 (at a phase crossover where
        ``|L| < 1``).
    gain_reduction_margin_db : float
        By how much it may shrink (a phase crossover where ``|L| > 1``, e.g. below the
        integral action of the observer; negative).
    peak_sensitivity, peak_hz : float
        ``M_s = max |1 / (1 + L)|`` and where: disturbances and noise there are amplified
        M_s times (``M_s <= 2`` guarantees a gain margin of 6 dB and a phase margin of 29°).
    late_peak_sensitivity, late_peak_hz : float
        The same with the measured states one step late (``inf`` and ``nan``, None in JSON: the
        loop is then unstable).
    """

    input: str
    crossover_hz: float
    phase_margin_deg: float
    delay_margin_s: float
    gain_margin_db: float
    gain_reduction_margin_db: float
    peak_sensitivity: float
    peak_hz: float
    late_peak_sensitivity: float
    late_peak_hz: float

    @property
    def late_stable(self) -> bool:
        """The loop stays stable with the measured states one step late."""
        return bool(np.isfinite(self.late_peak_sensitivity))

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                for k, v in asdict(self).items()}


def _controller(A, B, Bd, C, K, L):
    """The hold controller's matrices: ``u = G d̂ + K x``, DOB ``z+ = Az z + Bzx x + Bzu u``,
    ``d̂ = z + L x`` (eq. 4; the reference drops out of the loop)."""
    n = A.shape[0]
    F, _ = steady_map(A, B, Bd, C)
    F_x, F_u = F[:n], F[n:]
    Az = np.eye(Bd.shape[1]) - L @ Bd
    return F_u - K @ F_x, Az, L - L @ A - L @ Bd @ L, -L @ B


def loop_gain(A, B, Bd, C, K, L, predicted, freqs_hz, ts: float, j: int,
              late: int = 0) -> np.ndarray:
    """The hold loop's gain ``L(e^{iωt_s})`` at plant input ``j`` (negative-feedback sign).

    Parameters
    ----------
    A, B, Bd, C : numpy.ndarray
        The model (1).
    K, L : numpy.ndarray
        Ancillary gain (eq. 12) and observer gain (eq. 4).
    predicted : sequence of int
        States the vehicle predicts from its commands instead of measuring them; their rows
        of A must involve only predicted states.
    freqs_hz : numpy.ndarray
        Frequencies [Hz], below Nyquist.
    ts : float
        Sample time [s].
    j : int
        The input where the loop is broken.
    late : int
        Steps by which the measured states arrive late (0: as the model assumes).
    """
    n, m = B.shape
    nd = Bd.shape[1]
    pr = np.zeros(n, bool)
    pr[list(predicted)] = True
    G, Az, Bzx, Bzu = _controller(A, B, Bd, C, K, L)
    P_meas = np.diag((~pr).astype(float))
    P_pred = np.diag(pr.astype(float))
    open_j = np.eye(m)
    open_j[j, j] = 0.0                      # the plant input is u, except input j
    out = np.empty(len(freqs_hz), complex)
    for i, f in enumerate(freqs_hz):
        z = np.exp(2j * np.pi * f * ts)
        T = np.linalg.solve(z * np.eye(n) - A, B)            # x per plant input (or command)
        Tm = P_meas @ T * z ** -late                           # ... as measured
        Zi = np.linalg.inv(z * np.eye(nd) - Az)
        Hx = G @ (Zi @ Bzx + L) + K                            # u = Hx x + Hu u
        Hu = G @ Zi @ Bzu
        # x = Tm w + P_pred T u, w = open_j u + e_j w_j  =>  (I - Hu - Hx X_u) u = Hx Tm e_j
        X_u = Tm @ open_j + P_pred @ T
        u = np.linalg.solve(np.eye(m) - Hu - Hx @ X_u, Hx @ Tm[:, j])
        out[i] = -u[j]
    return out


def closed_loop_matrix(A, B, Bd, C, K, L, predicted, late: int = 0) -> np.ndarray:
    """The hold loop's state matrix over (x, the predicted states, the DOB's z, ``late`` steps
    of delay line for the measured states); the loop is stable iff its spectral radius < 1."""
    n = A.shape[0]
    nd = Bd.shape[1]
    pr = np.zeros(n, bool)
    pr[list(predicted)] = True
    p = np.flatnonzero(pr)
    G, Az, Bzx, Bzu = _controller(A, B, Bd, C, K, L)
    iz, ib = n + len(p), n + len(p) + nd          # where z and the delay line start
    N = ib + late * n
    x_c = np.zeros((n, N))                        # what the controller sees
    src = ib + (late - 1) * n if late else 0      # the measured states, `late` steps old
    x_c[:, src:src + n] = np.diag((~pr).astype(float))
    x_c[p, n:iz] = np.eye(len(p))
    u = (G @ L + K) @ x_c                         # u = G d̂ + K x_c, d̂ = z + L x_c
    u[:, iz:ib] += G
    M = np.zeros((N, N))
    M[:n, :n] = A
    M[:n] += B @ u
    M[n:iz, n:iz] = A[np.ix_(p, p)]
    M[n:iz] += B[p] @ u
    M[iz:ib, iz:ib] = Az
    M[iz:ib] += Bzx @ x_c + Bzu @ u
    if late:
        M[ib:ib + n, :n] = np.eye(n)              # the line holds x(k-1), ..., x(k-late)
    for k in range(1, late):
        r = ib + k * n
        M[r:r + n, r - n:r] = np.eye(n)
    return M


def _peak(f: np.ndarray, Lw: np.ndarray) -> tuple[float, float]:
    S = 1.0 / np.abs(1.0 + Lw)
    k = int(np.argmax(S))
    return float(S[k]), float(f[k])


def _margins(name: str, f: np.ndarray, Lw: np.ndarray, late: tuple) -> LoopMargins:
    mag = np.abs(Lw)
    cross = np.nonzero((mag[:-1] >= 1.0) != (mag[1:] >= 1.0))[0]
    pm = [(180.0 - abs(np.degrees(np.angle(Lw[i]))), f[i]) for i in cross]
    dm = [np.radians(p) / (2 * np.pi * fc) for p, fc in pm]
    phase = np.nonzero((np.sign(Lw.imag[:-1]) != np.sign(Lw.imag[1:])) & (Lw.real[:-1] < 0))[0]
    up = [-20 * np.log10(mag[i]) for i in phase if mag[i] < 1.0]
    down = [-20 * np.log10(mag[i]) for i in phase if mag[i] > 1.0]
    worst = min(pm) if pm else (np.inf, np.inf)
    return LoopMargins(name, float(worst[1]), float(worst[0]), float(min(dm, default=np.inf)),
                       float(min(up, default=np.inf)), float(max(down, default=-np.inf)),
                       *_peak(f, Lw), *late)


def sample_time(art) -> float:
    """The design's t_s, or 1 where it gives none (frequencies are then in cycles per step and
    the delay margin in steps)."""
    return 1.0 if art.ts is None else float(art.ts)


def predicted_states(art) -> list[int]:
    """Indices of the states the vehicle predicts from its commands (``[vehicle] predicted``)."""
    vehicle = art.extra.get("vehicle", {})
    names = vehicle.get("states", art.signals.states)
    return [names.index(s) for s in vehicle.get("predicted", [])]


def hold_loop_margins(art) -> list[LoopMargins]:
    """The margins of the hold loop at each plant input of a design (see the module doc).

    Parameters
    ----------
    art : Artifact
        The design (its model, K, L, t_s, signal names and ``[vehicle] predicted``).

    Returns
    -------
    list of LoopMargins
        One per input, in input order; none where Assumption 17 fails (no unique steady
        state, so no hold controller to speak of).
    """
    n, m, p = art.A.shape[0], art.B.shape[1], art.C.shape[0]
    if p != m or np.linalg.matrix_rank(steady_matrix(art.A, art.B, art.C)) < n + m:
        return []
    ts = sample_time(art)
    f = np.geomspace(FMIN_HZ * ts, 0.499, POINTS) / ts
    model = (art.A, art.B, art.Bd, art.C, art.K, art.L, predicted_states(art))
    late_stable = max(abs(np.linalg.eigvals(closed_loop_matrix(*model, late=1)))) < 1.0
    out = []
    for j, name in enumerate(art.signals.inputs):
        late = _peak(f, loop_gain(*model, f, ts, j, late=1)) if late_stable else (np.inf, np.nan)
        out.append(_margins(name, f, loop_gain(*model, f, ts, j), late))
    return out
