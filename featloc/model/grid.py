"""The integration grid: RK4 steps on the sample grid.
"""

from __future__ import annotations

import numpy as np


def refine_grid(t: np.ndarray, substeps: int) -> np.ndarray:
    """Split every sample interval into ``substeps`` equal RK4 steps."""
    if substeps <= 1:
        return np.asarray(t, float)
    frac = np.arange(substeps) / substeps
    inner = (t[:-1, None] + np.diff(t)[:, None] * frac[None, :]).ravel()
    return np.concatenate((inner, t[-1:]))
