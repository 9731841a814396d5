"""Surface geometry of a tip of radius r on straight segments: the contact point at a corner.
"""

from __future__ import annotations

import numpy as np


def contact_point(tip_xz, n_before, n_after, radius: float, tip_after_xz=None) -> np.ndarray:
    """Surface point of a tip of ``radius`` centred at ``tip_xz`` ((x, z)) between segments of unit normals
    ``n_before`` and ``n_after`` ((x, z) or (x, y, z)): the intersection of the two surface lines, each the
    tip-centre line moved by ``radius`` against its normal; for parallel segments (a friction boundary) the point
    under the tip, ``c - r n``.  ``tip_after_xz``: the centre on the second line, when it is not the same
    point (the end of a roll)."""
    c = np.asarray(tip_xz, float)[:2]
    c2 = c if tip_after_xz is None else np.asarray(tip_after_xz, float)[:2]
    n1 = np.asarray(n_before, float)[[0, -1]]
    n2 = np.asarray(n_after, float)[[0, -1]]
    N = np.vstack((n1, n2))
    if abs(np.linalg.det(N)) < 1e-9:
        return 0.5 * (c + c2) - radius * n1
    return np.linalg.solve(N, np.array([n1 @ c - radius, n2 @ c2 - radius]))
