"""Measurement noise and glitches added to a trace (simulated data).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from featloc.io.trace import Trace

if TYPE_CHECKING:  # pragma: no cover
    pass


def add_noise(trace: Trace, sigma: float, seed: int | None = 0) -> Trace:
    """``trace`` with i.i.d. Gaussian noise (std ``sigma`` rad) added to every joint sample.

    Deterministic for a given ``seed`` (``numpy.random.default_rng``).  ``sigma = 0`` returns an equal copy.
    """
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"noise sigma must be a finite number >= 0, got {sigma}")
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, sigma, size=trace.q.shape) if sigma > 0 else 0.0
    return Trace(trace.t, trace.q + noise, trace.joint_names, trace.source)


def add_outliers(trace: Trace, fraction: float, magnitude: float, seed: int | None = 0) -> Trace:
    """``trace`` with a ``fraction`` of its samples (whole rows, all joints: a glitch or a momentary loss of
    contact hits every joint at once) offset by ``magnitude`` rad with a random sign per joint.

    Deterministic for a given ``seed``; the first and last samples are kept (they anchor the reference)."""
    fraction, magnitude = float(fraction), float(magnitude)
    if not (0.0 <= fraction < 1.0):
        raise ValueError(f"outlier fraction must be in [0, 1), got {fraction}")
    if not math.isfinite(magnitude):
        raise ValueError(f"outlier magnitude must be finite, got {magnitude}")
    rng = np.random.default_rng(seed)
    n = trace.n_samples
    rows = rng.choice(np.arange(1, n - 1), size=int(round(fraction * n)), replace=False)
    q = np.array(trace.q)
    q[rows] += magnitude * rng.choice([-1.0, 1.0], size=(rows.size, trace.n_joints))
    return Trace(trace.t, q, trace.joint_names, trace.source)
