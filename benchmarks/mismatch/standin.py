"""A benchmark-only stand-in of a model-free geometric fit (issue 15's recipe); *not* featloc code.

It exists so that ``benchmarks/accuracy.py`` has a geometric baseline while ``featloc.geometric`` is being
written; the method registry lists it as ``geometric-standin``.

1. FK of the (Gaussian-smoothed) measured joints gives the tip-centre path.
2. The path, at 2 ms, is fitted piecewise by lines of the scenario's mode angles with free offsets; the change
   points come from dynamic programming (exact, no initial guess).  With no sequence, the number of segments
   is chosen by a BIC over the effective number of samples; modes of equal angle are one geometric class, so
   a friction change is invisible (its time is NaN).
3. A corner is the intersection of adjacent contact lines (centre lines moved by the nominal tip radius
   against their normals); its time is when the centre path crosses the corner's bisector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

MIN_SEGMENT = 0.006  # s


@dataclass
class GeometricFit:
    sequence: tuple[str, ...]
    tau: np.ndarray
    tau_std: np.ndarray
    positions: np.ndarray
    position_std: np.ndarray


def _costs(y: np.ndarray) -> np.ndarray:
    """C[i, j] = residual sum of squares of y[i:j] about its mean (inf where j <= i)."""
    N = y.size
    S1 = np.concatenate(([0.0], np.cumsum(y)))
    S2 = np.concatenate(([0.0], np.cumsum(y * y)))
    i = np.arange(N + 1)[:, None]
    j = np.arange(N + 1)[None, :]
    length = (j - i).astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        C = (S2[j] - S2[i]) - (S1[j] - S1[i]) ** 2 / length
    C[length <= 0] = np.inf
    return np.maximum(C, 0.0)


def _segment(P: np.ndarray, classes: list[float], seq: list[int] | None, lmin: int, k_max: int, n_eff_ratio):
    """DP over the class sequence ``seq`` (given) or over all sequences up to ``k_max`` changes (BIC); returns
    the segment bounds (0, ..., N) as sample indices and the class sequence."""
    N = P.shape[0]
    C = {}
    for c, a in enumerate(classes):
        y = P @ np.array([-math.sin(a), math.cos(a)])
        Cm = _costs(y)
        i = np.arange(N + 1)[:, None]
        j = np.arange(N + 1)[None, :]
        Cm[(j - i) < lmin] = np.inf
        C[c] = Cm

    def backtrack(arg, K, end, last):
        bounds, modes = [end], [last]
        for k in range(K, 0, -1):
            i, m_prev = arg[k][bounds[-1], modes[-1]]
            bounds.append(int(i))
            modes.append(int(m_prev))
        return bounds[::-1], modes[::-1]

    M = len(classes)
    if seq is not None:
        D = C[seq[0]][0].copy()
        args = []
        for k in range(1, len(seq)):
            tot = D[:, None] + C[seq[k]]
            args.append(np.argmin(tot, axis=0))
            D = tot[args[-1], np.arange(N + 1)]
        bounds = [N]
        for k in range(len(seq) - 1, 0, -1):
            bounds.append(int(args[k - 1][bounds[-1]]))
        return [0, *bounds[::-1]], list(seq)
    # free sequence: D[k][j, m]
    D = np.stack([C[m][0] for m in range(M)], axis=1)  # (N+1, M)
    arg = [None]
    best = [(float(D[N].min()), 0, int(np.argmin(D[N])))]
    for k in range(1, k_max + 1):
        E = np.full_like(D, np.inf)
        Eprev = np.zeros((N + 1, M), int)
        for m in range(M):
            others = [mm for mm in range(M) if mm != m]
            if not others:
                continue
            sub = D[:, others]
            E[:, m] = sub.min(axis=1)
            Eprev[:, m] = np.array(others)[sub.argmin(axis=1)]
        Dn = np.full_like(D, np.inf)
        A = np.zeros((N + 1, M, 2), int)
        for m in range(M):
            tot = E[:, m][:, None] + C[m]
            i = np.argmin(tot, axis=0)
            Dn[:, m] = tot[i, np.arange(N + 1)]
            A[:, m, 0] = i
            A[:, m, 1] = Eprev[i, m]
        D = Dn
        arg.append(A)
        best.append((float(D[N].min()), k, int(np.argmin(D[N]))))
    n_eff = N * n_eff_ratio
    scores = [n_eff * math.log(max(rss, 1e-300) / N) + 2 * k * math.log(n_eff) for rss, k, _ in best]
    _, K, last = best[int(np.argmin(scores))]
    bounds, modes = backtrack(arg, K, N, last)
    return [0, *bounds], modes


def fit_geometry(scenario, trace, sequence=None, *, smoothing_sigma: float | None = None, k_max: int = 5):
    robot = scenario.robot
    sigma = float(scenario.measurement.smoothing_sigma if smoothing_sigma is None else smoothing_sigma)
    q = np.asarray(trace.q, float)
    if sigma > 0:
        q = gaussian_filter1d(q, sigma, axis=0, mode="nearest")
    t = np.asarray(trace.t, float)
    tips = robot.tip_positions(robot.measured_to_model(q))[:, [0, 2]]
    dt = float(np.median(np.diff(t)))
    step = max(1, int(round(0.002 / dt)))
    P, tp = tips[::step], t[::step]
    modes = scenario.modes
    names = list(modes)
    classes: list[float] = []
    cls_name: list[str] = []
    for nm in names:
        a = float(modes[nm].angle)
        if not any(abs(a - c) < 1e-9 for c in classes):
            classes.append(a)
            cls_name.append(nm)
    cls_of = {nm: int(np.argmin([abs(float(modes[nm].angle) - c) for c in classes])) for nm in names}
    seq = tuple(sequence) if sequence is not None else scenario.sequence
    lmin = max(2, int(round(MIN_SEGMENT / (dt * step))))
    ratio = 1.0 / max(1.0, 2 * math.sqrt(math.pi) * sigma / step)
    if seq is not None:
        collapsed = [cls_of[seq[0]]]
        where = []  # for each feature of seq: index of the class change in the collapsed sequence, or None
        for b in seq[1:]:
            if cls_of[b] != collapsed[-1]:
                collapsed.append(cls_of[b])
                where.append(len(collapsed) - 2)
            else:
                where.append(None)
        bounds, cseq = _segment(P, classes, collapsed, lmin, 0, ratio)
        out_seq = tuple(seq)
    else:
        bounds, cseq = _segment(P, classes, None, lmin, k_max, ratio)
        where = list(range(len(cseq) - 1))
        out_seq = tuple(cls_name[c] for c in cseq)
    r = float(robot.tip_radius)
    # segment lines: n . c = offset, fitted on each segment's samples
    offsets = []
    for k, c in enumerate(cseq):
        a = classes[c]
        n = np.array([-math.sin(a), math.cos(a)])
        offsets.append(float(np.mean(P[bounds[k]:bounds[k + 1]] @ n)))
    K = len(out_seq) - 1
    tau, pos = np.full(K, np.nan), np.full((K, 2), np.nan)
    for f, w in enumerate(where):
        if w is None:
            continue
        a1, a2 = classes[cseq[w]], classes[cseq[w + 1]]
        n1, n2 = np.array([-math.sin(a1), math.cos(a1)]), np.array([-math.sin(a2), math.cos(a2)])
        centre = np.linalg.solve(np.vstack((n1, n2)), np.array([offsets[w], offsets[w + 1]]))
        # the contact lines are the centre lines moved by r against their normals: their intersection is the
        # centre lines' intersection minus r (n1 + n2) / (1 + n1 . n2)
        corner = centre - r * (n1 + n2) / (1.0 + n1 @ n2)
        m = np.array([math.cos(a1) + math.cos(a2), math.sin(a1) + math.sin(a2)])
        m /= np.linalg.norm(m)
        s = (tips - centre) @ m
        guess = tp[bounds[w + 1]]
        idx = np.flatnonzero((s[:-1] <= 0) & (s[1:] > 0))
        if idx.size:
            j = idx[np.argmin(np.abs(t[idx] - guess))]
            tau[f] = t[j] + s[j] / (s[j] - s[j + 1]) * (t[j + 1] - t[j])
        else:
            tau[f] = guess
        pos[f] = corner
    return GeometricFit(out_seq, tau, np.full(K, np.nan), pos, np.full((K, 2), np.nan))
