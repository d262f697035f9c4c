"""``apc identify --sets``: D_1, D_2 and the estimation error E identified from recorded flights.

The certificate needs the disturbance that the controller's state shows to lie in D_1 (and its
change in D_2). That disturbance is the one-step residual of the state the controller saw,
``B_d d(k) = x(k+1) - A x(k) - B u(k)`` (:func:`residuals`; the design's own model, so an
estimator's corrections and what the model misses both count), over every pair of consecutive
APC steps of the flights' step logs (``*.steps.npz``). From those samples, per row of the
design's D_1 template ``H d <= h`` (and per coordinate of D_2's box):

- the offset is the row's ``coverage`` quantile (:func:`row_offsets`), never below 0 (a C-set);
- the steps outside any row are the *discarded* ones, and the scenario approach with discarding
  (Campi & Garatti 2011, "A sampling-and-discarding approach to chance-constrained
  optimization", JOTA 148) bounds the probability that a new step falls outside the set
  (:func:`scenario_bound`): with ``d`` offsets chosen (support constraints), ``N`` samples and
  ``k`` discarded, ``P(violation > ε) <= C(k + d - 1, k) B(k + d - 1; N, ε)`` with ``B`` the
  binomial distribution function; ``ε`` is solved for at confidence ``1 - β``. The theorem
  takes the samples as independent; consecutive steps are not, so the bound is also given for
  the samples thinned to one per decorrelation time (:func:`decorrelation_steps`), which is
  the figure to quote.

Where the flights have a ground truth (``truth_p``, PX4 SIH's), the estimation error
``e = x - x_true`` of the kinematic states is identified the same way, as a box E: the design
tightens X by it (``X ⊖ E``), so that its state constraints hold on the true state, as in
robust output-feedback tube MPC (Mayne et al. 2006).

:func:`write_sets_file` writes the result as TOML, which a design file reads with
``[constraints] identified = "FILE"`` (:mod:`apc_codegen.design.config`): its D_1 is then its
declared D_1 (the external disturbances it must survive: wind, a bungee) plus the identified
one, row by row, its D_2 the identified one and its X tightened by E; the design records the
file's provenance (flights, coverage, bound).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import betainc, gammaln

from firmware_bridge.records import load_steps, truth_path

__all__ = ["Residuals", "IdentifiedSets", "residuals", "row_offsets", "scenario_bound",
           "decorrelation_steps", "identify_sets", "write_sets_file", "KINEMATIC"]

#: The states E is identified on (the kinematic ones a ground truth measures), by name.
KINEMATIC = ("p_y", "p_z", "v_y", "v_z")


@dataclass(frozen=True)
class Residuals:
    """The samples of a set of flights.

    Attributes
    ----------
    d : numpy.ndarray
        (N, n_d) disturbance of each pair of consecutive APC steps.
    dd : numpy.ndarray
        (M, n_d) its change between consecutive pairs.
    e : numpy.ndarray
        (K, n) estimation error x - x_true on the steps with a truth (NaN where a state has
        no truth: the predicted ones); (0, n) without any truth.
    lag : int
        Decorrelation time of ``d`` in steps (:func:`decorrelation_steps`).
    flights : list of dict
        Per flight: path, sha256, pairs.
    """

    d: np.ndarray
    dd: np.ndarray
    e: np.ndarray
    lag: int
    flights: list


def _pairs(a: dict) -> np.ndarray:
    """Consecutive APC steps with a controller step on both ends and no reset between."""
    s = (a["stepped"] == 1) & (a["apc"] == 1)
    return s[:-1] & s[1:] & (np.diff(a["k"]) == 1) & (a["reset"][1:] != 1)


def _truth_error(a: dict, meta: dict, names: list[str]) -> np.ndarray:
    """x - x_true on the APC steps with a truth, in the design's state coordinates."""
    ty, talt = truth_path(a)
    hover = float(meta.get("hover_altitude", 0.0))
    tv = a.get("truth_v")
    if tv is None:
        return np.zeros((0, len(names)))
    yaw = np.nan_to_num(a["att"][:, 2])
    truth = {"p_y": ty, "p_z": -(talt - hover),
             "v_y": -np.sin(yaw) * tv[:, 0] + np.cos(yaw) * tv[:, 1], "v_z": tv[:, 2]}
    e = np.full((len(a["k"]), len(names)), np.nan)
    for i, name in enumerate(names):
        if name in truth:
            e[:, i] = a["x"][:, i] - truth[name]
    keep = (a["apc"] == 1) & np.isfinite(ty)
    return e[keep]


def residuals(paths, A: np.ndarray, B: np.ndarray, Bd: np.ndarray,
              state_names: list[str]) -> Residuals:
    """The disturbance samples of the step logs ``paths`` under the model (A, B, B_d).

    Raises
    ------
    ValueError
        A step log that cannot be read, whose state dimension is not the model's, or that
        has no pair of consecutive APC steps.
    """
    d_all, dd_all, e_all, flights = [], [], [], []
    for path in paths:
        path = Path(path)
        try:
            a, _, meta = load_steps(path)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: not a step log of the bridge ({exc})") from None
        if a["x"].shape[1] != A.shape[0]:
            raise ValueError(f"{path}: its state has {a['x'].shape[1]} components, the design "
                             f"{A.shape[0]}")
        pair = _pairs(a)
        w = (a["x"][1:] - a["x"][:-1] @ A.T - a["u"][:-1] @ B.T)[pair]
        good = np.all(np.isfinite(w), axis=1)
        if not good.any():
            raise ValueError(f"{path}: no pair of consecutive APC steps to take a residual "
                             "from (was APC flown?)")
        d = np.linalg.lstsq(Bd, w[good].T, rcond=None)[0].T
        # The change of d between consecutive pairs: only where the two pairs are adjacent.
        k = a["k"][:-1][pair][good]
        adjacent = np.diff(k) == 1
        d_all.append(d)
        dd_all.append(np.diff(d, axis=0)[adjacent])
        e_all.append(_truth_error(a, meta, state_names))
        flights.append({"path": str(path), "sha256": _sha256(path), "pairs": int(len(d))})
    d = np.vstack(d_all)
    return Residuals(d, np.vstack(dd_all), np.vstack(e_all), decorrelation_steps(d_all),
                     flights)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def decorrelation_steps(series: list[np.ndarray], threshold: float = 0.2,
                        max_lag: int = 300) -> int:
    """The first lag at which every component's autocorrelation (pooled over the flights'
    series) has fallen below ``threshold``; at least 1."""
    worst = 1
    for j in range(series[0].shape[1]):
        parts = [s[:, j] - s[:, j].mean() for s in series if len(s) > 2]
        var = sum(float(p @ p) for p in parts)
        if var <= 0:
            continue
        for lag in range(1, max_lag):
            c = sum(float(p[:-lag] @ p[lag:]) for p in parts if len(p) > lag) / var
            if c < threshold:
                worst = max(worst, lag)
                break
        else:
            worst = max(worst, max_lag)
    return worst


def row_offsets(values: np.ndarray, coverage: float) -> tuple[np.ndarray, np.ndarray]:
    """Per column of ``values`` (N, r): the ``coverage`` quantile, at least 0; and which
    samples lie outside some column's offset (the discarded ones)."""
    offsets = np.quantile(values, coverage, axis=0, method="higher")
    offsets = np.where(offsets > 1e-12, offsets, 0.0)      # below: the model rows' rounding
    outside = np.any(values > offsets + 1e-12, axis=1)
    return offsets, outside


def scenario_bound(n: int, k: int, d: int, beta: float) -> float:
    """Campi & Garatti's (2011) violation bound ε: the smallest ε with
    ``C(k + d - 1, k) * B(k + d - 1; n, ε) <= β`` (``B`` the binomial CDF), for ``n``
    samples, ``k`` discarded and ``d`` support constraints; 1.0 when none is below 1."""
    if n <= k + d:
        return 1.0
    j = k + d - 1
    log_c = gammaln(j + 1) - gammaln(k + 1) - gammaln(d)

    def excess(eps: float) -> float:
        # binomial CDF P(X <= j) for X ~ Bin(n, eps) = I_{1-eps}(n - j, j + 1)
        cdf = betainc(n - j, j + 1, 1.0 - eps)
        return (log_c + math.log(cdf) if cdf > 0 else -math.inf) - math.log(beta)

    lo, hi = 0.0, 1.0
    if excess(1.0 - 1e-15) > 0:
        return 1.0
    for _ in range(200):
        mid = (lo + hi) / 2
        if excess(mid) > 0:
            lo = mid
        else:
            hi = mid
    return hi


@dataclass(frozen=True)
class IdentifiedSets:
    """The identification's result (see the module doc)."""

    H: np.ndarray               # D_1's template rows
    d1: np.ndarray              # the identified offsets of those rows
    d2_lower: np.ndarray
    d2_upper: np.ndarray
    e_half: np.ndarray          # E's half-widths per state (0 where there is no truth)
    coverage: float
    beta: float
    samples: int
    discarded: int
    support: int
    bound: float
    lag: int
    bound_decorrelated: float
    truth_samples: int
    flights: list
    stats: dict


def identify_sets(res: Residuals, H: np.ndarray, coverage: float = 0.999,
                  beta: float = 1e-6) -> IdentifiedSets:
    """D_1's offsets on the template ``H`` (one per row), D_2's box and E from ``res``."""
    if not 0.5 < coverage < 1.0:
        raise ValueError(f"coverage must lie in (0.5, 1) (got {coverage})")
    if not 0.0 < beta < 1.0:
        raise ValueError(f"the confidence parameter beta must lie in (0, 1) (got {beta})")
    values = res.d @ H.T
    d1, outside = row_offsets(values, coverage)
    support = int(np.count_nonzero(np.ptp(values, axis=0) > 1e-12))  # offsets the data chose
    k = int(outside.sum())
    n = len(values)
    lag = res.lag
    upper, _ = row_offsets(res.dd, coverage)
    lower, _ = row_offsets(-res.dd, coverage)
    e = res.e
    has = np.isfinite(e).all(axis=0) if len(e) else np.zeros(e.shape[1], bool)
    e_half = np.zeros(e.shape[1])
    if len(e):
        e_half[has] = np.quantile(np.abs(e[:, has]), coverage, axis=0, method="higher")
    stats = {"rows_max": values.max(axis=0).tolist(),
             "rows_p50": np.median(values, axis=0).tolist(),
             "rows_outside": (values > d1 + 1e-12).sum(axis=0).tolist(),
             "joint_coverage": 1.0 - k / n,
             "e_rms": (np.sqrt(np.mean(e[:, has] ** 2, axis=0)).tolist() if len(e) else []),
             "e_max_abs": (np.abs(e[:, has]).max(axis=0).tolist() if len(e) else [])}
    return IdentifiedSets(H, d1, -lower, upper, e_half, coverage, beta, n, k, support,
                          scenario_bound(n, k, max(support, 1), beta), lag,
                          scenario_bound(n // lag, math.ceil(k / lag), max(support, 1), beta),
                          int(len(e)), res.flights, stats)


def _toml_list(v) -> str:
    return "[" + ", ".join(repr(float(x)) for x in np.asarray(v, float).ravel()) + "]"


def write_sets_file(path: str | Path, ident: IdentifiedSets, design_name: str,
                    command: str) -> Path:
    """The TOML a design file reads with ``[constraints] identified`` (module doc)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    i = ident
    lines = [
        f"# D_1, D_2 and the estimation error E for design {design_name!r}, identified from",
        "# recorded flights. Written by:",
        f"#   {command}",
        "# A design file reads it with [constraints] identified = \"<this file>\": its D_1 becomes",
        "# its declared D_1 plus [D1] row by row, its D_2 this [D2], its X is tightened by [E].",
        "# The numbers are the flights'; fly and identify again rather than edit them.",
        "",
        "[identification]",
        f"flights = [{', '.join(repr(Path(f['path']).name) for f in i.flights)}]",
        f"flight_sha256 = [{', '.join(repr(f['sha256']) for f in i.flights)}]",
        f"steps = {i.samples}",
        f"coverage = {i.coverage!r}",
        f"joint_coverage = {i.stats['joint_coverage']!r}",
        f"discarded = {i.discarded}",
        f"support_constraints = {i.support}",
        f"beta = {i.beta!r}",
        "# P(a new step lies outside D_1) <= violation_bound with confidence 1 - beta, for",
        "# independent steps (Campi & Garatti 2011); consecutive steps are correlated, so the",
        "# bound for the steps thinned to one per decorrelation time is the one to quote.",
        f"violation_bound = {i.bound!r}",
        f"decorrelation_steps = {i.lag}",
        f"violation_bound_decorrelated = {i.bound_decorrelated!r}",
        f"truth_steps = {i.truth_samples}",
        "",
        "[D1]",
        "# The rows of the design's D_1 template, and the identified offsets added to its own.",
        f"A = [{', '.join(_toml_list(row) for row in i.H)}]",
        f"b = {_toml_list(i.d1)}",
        f"rows_max = {_toml_list(i.stats['rows_max'])}",
        "",
        "[D2]",
        f"lower = {_toml_list(i.d2_lower)}",
        f"upper = {_toml_list(i.d2_upper)}",
        "",
        "[E]",
        "# Half-widths of the box E of x - x_true, per state (0: no truth, a predicted state).",
        f"half_width = {_toml_list(i.e_half)}",
        "",
    ]
    path.write_text("\n".join(lines))
    return path
