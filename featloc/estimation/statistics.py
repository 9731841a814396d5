"""Model-selection and noise statistics shared by localization and detection: BIC, autocorrelation time.
"""

from __future__ import annotations

import math

import numpy as np

from featloc.estimation.problem import LocalizationProblem
from featloc.model.hybrid import HybridTrajectory


def bic_terms(reference, smoothing_sigma: float, correlation_time: float = 1.0) -> tuple[int, float, float]:
    """``(n_obs, n_eff, dt)`` of the BIC of fits to ``reference``: the measured scalar residuals, their effective
    number ``n_obs / c`` and the sample step.  ``c`` is the samples per independent residual: at least the
    Gaussian smoothing's ``2 sqrt(pi) sigma_G``, and ``correlation_time`` (the fit's residuals' own,
    :func:`correlation_time`) where that is longer."""
    t = np.asarray(reference.samples.t, float)
    n_obs = int(np.count_nonzero(reference.weights)) * t.size
    c = max(1.0, 2.0 * math.sqrt(math.pi) * float(smoothing_sigma), float(correlation_time))
    return n_obs, n_obs / c, float(np.median(np.diff(t)))


def bic(cost: float, n_params: int, reference, smoothing_sigma: float, correlation_time: float = 1.0) -> float:
    """``n_eff ln(RSS / n_obs) + p ln(n_eff)`` with ``RSS = 2 J / dt`` (see :func:`bic_terms`); +inf for a fit
    without a finite cost.  The model-order selection's criterion (docs/detection.md)."""
    n_obs, n_eff, dt = bic_terms(reference, smoothing_sigma, correlation_time)
    rss = 2.0 * cost / dt
    if not np.isfinite(rss):
        return math.inf
    return n_eff * math.log(max(rss, 1e-300) / n_obs) + n_params * math.log(n_eff)


def correlation_time(r: np.ndarray, max_lag: int | None = None) -> float:
    """Integrated autocorrelation time ``1 + 2 sum_k rho_k`` (samples) of the series ``r``, summed up to the first
    non-positive autocorrelation (a standard truncation for positive correlation) and at most ``max_lag`` lags:
    the number of samples per independent one.  1 for a constant series."""
    col = np.asarray(r, float).ravel()
    col = col - col.mean()
    var = float(col @ col)
    if not var > 0:
        return 1.0
    m = col.size
    f = np.fft.rfft(col, 2 * m)
    acf = np.fft.irfft(f * np.conj(f), 2 * m)[1:m] / var  # lags 1 .. m-1
    if max_lag is not None:
        acf = acf[:max(int(max_lag), 0)]
    stop = np.flatnonzero(acf <= 0)
    cut = int(stop[0]) if stop.size else acf.size
    return max(1.0, 1.0 + 2.0 * float(acf[:cut].sum()))


def integrated_autocorrelation(traj: HybridTrajectory, problem: LocalizationProblem, t: np.ndarray) -> float:
    """Mean :func:`correlation_time` of the weighted residuals at the samples, over the weighted components."""
    r = (traj.states(t) - np.asarray(problem.reference(t))) * np.sqrt(problem.weights)
    r = r[:, problem.weights > 0]
    times = [correlation_time(col) for col in r.T if np.any(col != col.mean())]
    return float(np.mean(times)) if times else 1.0
