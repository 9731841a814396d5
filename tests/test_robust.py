"""Robust loss under outliers (momentary contact loss, glitches): 2 % of the samples offset by 0.2 rad."""

from __future__ import annotations

import numpy as np
import pytest

import featloc
from featloc.estimation.results import LocalizationError
from featloc.model.scenario import MeasurementSpec
from featloc.simulation.noise import add_outliers


@pytest.fixture(scope="module")
def noisy(ledge):
    trace, truth = featloc.simulate_trace(ledge, ledge.simulation.tau, noise=0.005, seed=1)
    return ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0)), trace, truth


def test_add_outliers_is_deterministic_and_sized(noisy):
    _, trace, _ = noisy
    a, b = add_outliers(trace, 0.02, 0.2, seed=4), add_outliers(trace, 0.02, 0.2, seed=4)
    assert np.array_equal(a.q, b.q)
    rows = np.any(a.q != trace.q, axis=1)
    assert rows.sum() == round(0.02 * trace.n_samples) and not rows[0] and not rows[-1]
    assert np.allclose(np.abs(a.q - trace.q)[rows], 0.2)
    with pytest.raises(ValueError, match="fraction"):
        add_outliers(trace, 1.5, 0.2)


@pytest.mark.slow
def test_huber_keeps_the_error_within_twice_the_clean_case(noisy):
    """With this seed the quadratic fit of the outlier trace fails (measured: not converged, tau2 off by 12 ms);
    the pseudo-Huber fit stays at the clean error (measured 0.58 / 1.86 ms vs 0.89 / 1.77 ms)."""
    sc, trace, truth = noisy
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    clean = featloc.localize(sc, trace, [0.27, 0.35], delta0)
    robust = featloc.localize(sc, add_outliers(trace, 0.02, 0.2, seed=1), [0.27, 0.35], delta0, loss="huber")
    assert clean.converged and robust.converged, robust.reason
    err_clean = np.max(np.abs(clean.tau - truth.tau))
    err_robust = np.max(np.abs(robust.tau - truth.tau))
    assert err_robust <= 2 * err_clean, (err_robust, err_clean)
    assert np.all(np.isfinite(robust.tau_std))


def test_bad_loss_options(noisy):
    sc, trace, _ = noisy
    with pytest.raises(LocalizationError, match="loss must be"):
        featloc.localize(sc, trace, [0.27, 0.35], loss="cauchy")
    with pytest.raises(LocalizationError, match="huber_scale"):
        featloc.localize(sc, trace, [0.27, 0.35], loss="huber", huber_scale=-1)
