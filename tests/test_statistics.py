"""featloc.estimation.statistics.correlation_time: the samples per independent one, on series whose value is known."""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter1d

from featloc.estimation.statistics import correlation_time


def test_white_noise_counts_once():
    rng = np.random.default_rng(0)
    c = [correlation_time(rng.standard_normal(4000)) for _ in range(20)]
    assert 0.9 < np.mean(c) < 1.2


def test_smoothed_noise_counts_the_filter_width():
    """Gaussian smoothing of SD s samples: rho(k) = exp(-k^2 / 4 s^2), whose sum over all lags is 2 sqrt(pi) s,
    the 1 / sum(w^2) that featloc.detection.geometric uses for the smoothing alone."""
    rng = np.random.default_rng(1)
    for s in (3.0, 5.0, 10.0):
        c = np.mean([correlation_time(gaussian_filter1d(rng.standard_normal(20000), s)) for _ in range(10)])
        assert abs(c / (2.0 * math.sqrt(math.pi) * s) - 1.0) < 0.15, (s, c)  # +11 % at s = 10: the truncation


def test_slow_wobble_counts_many_samples_and_max_lag_caps_it():
    x = np.sin(2 * np.pi * np.arange(400) / 200.0)  # positive correlation up to lag 50
    c = correlation_time(x)
    assert c > 40
    assert correlation_time(x, max_lag=10) < 22  # 1 + 2 * 10 at most
    assert correlation_time(np.full(50, 3.0)) == 1.0


def test_bic_counts_residuals_by_their_correlation_time():
    """n_eff = n_obs / c, c the largest of 1, the smoothing's 2 sqrt(pi) sigma_G and the residuals' own time; a
    longer correlation time makes the same cost reduction worth less against the same extra parameters."""
    from types import SimpleNamespace

    from featloc.estimation.statistics import bic, bic_terms

    ref = SimpleNamespace(samples=SimpleNamespace(t=np.arange(500) * 1e-3), weights=np.array([1.0, 1.0, 0.0]))
    n_obs, n_eff, dt = bic_terms(ref, 0.0)
    assert n_obs == 1000 and n_eff == 1000 and abs(dt - 1e-3) < 1e-12
    assert bic_terms(ref, 5.0)[1] == 1000 / (2 * math.sqrt(math.pi) * 5.0)
    assert bic_terms(ref, 5.0, correlation_time=40.0)[1] == 1000 / 40.0
    assert bic_terms(ref, 5.0, correlation_time=3.0)[1] == bic_terms(ref, 5.0)[1]  # the smoothing's is longer
    # halving the cost with 4 more parameters pays with independent residuals, not with c = 100
    gain = [bic(1.0, 0, ref, 0.0, c) - bic(0.5, 4, ref, 0.0, c) for c in (1.0, 100.0)]
    assert gain[0] > 0 > gain[1]
