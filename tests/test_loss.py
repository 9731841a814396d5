"""The running-cost functions (featloc.loss) against finite differences and their limits."""

from __future__ import annotations

import numpy as np
import pytest

from featloc.estimation.loss import Loss, as_loss, huber_thresholds


def test_pseudo_huber_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    loss = Loss(np.array([1.0, 2.0, 0.5]), huber=np.array([0.1, 0.5, 2.0]))
    e = rng.standard_normal((50, 3))
    h = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        g_fd = (loss.value(e + d) - loss.value(e - d)) / (2 * h)
        assert np.allclose(loss.grad(e)[:, i], g_fd, rtol=1e-7, atol=1e-9)
        c_fd = (loss.grad(e + d)[:, i] - loss.grad(e - d)[:, i]) / (2 * h)
        assert np.allclose(loss.curvature(e)[:, i], c_fd, rtol=1e-6, atol=1e-8)


def test_pseudo_huber_limits():
    loss = Loss(np.ones(2), huber=np.array([1.0, 1.0]))
    small = np.array([1e-4, -1e-4])
    assert np.isclose(loss.value(small), as_loss(np.ones(2)).value(small), rtol=1e-6)  # quadratic near zero
    big = np.array([1e4, 0.0])
    assert np.isclose(loss.grad(big)[0], 1.0, rtol=1e-6)  # influence bounded by c: the point of it
    assert loss.value(big) < 1e-3 * as_loss(np.ones(2)).value(big)


def test_huber_thresholds_are_robust_to_outliers():
    rng = np.random.default_rng(1)
    r = 0.01 * rng.standard_normal((2000, 2))
    r[::50] = 5.0  # 2 % gross outliers barely move a MAD-based scale
    c = huber_thresholds(r, np.ones(2))
    assert np.allclose(c, 1.345 * 0.01, rtol=0.1)
    with pytest.raises(ValueError, match="no spread"):
        huber_thresholds(np.zeros((10, 2)), np.ones(2))
    with pytest.raises(ValueError, match="thresholds"):
        Loss(np.ones(2), huber=np.array([1.0, -1.0]))
