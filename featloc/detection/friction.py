"""Friction with no sequence given: which friction each geometric segment has, and one friction change inside a
segment, chosen by model fits and BIC.

Geometry sees the corners but not the friction: modes of one angle and another friction coefficient are one
geometric class.  Here every candidate is a full hypothesis (mode sequence and first guesses), fitted by the
localization (Sec. II-B) and scored by the BIC of :func:`featloc.estimation.statistics.bic`, as in
:func:`featloc.detection.model_order.select_model_order`:

1. the geometric segmentation with each segment's mode among its class's friction variants (every assignment
   when there are at most ``max_assignments``, else the stage's own labels and every single-segment
   substitution);
2. from the best of those, one friction change inserted in one segment, in either direction, for every other
   variant of its class.  Its first guess is the cheapest, by the plastic-impact cost (:func:`best_start`), of an
   even grid of times inside the segment (``grid_step``), the corners at their geometric times.

A fitted change closer to the segment's ends (the trace's ends or a neighbouring impulse) than one correlation
time of the residuals has less than one independent residual on that side: the data cannot tell it from the
unexplained mechanics at that end (seen on MuJoCo traces cut before or after their friction change: 5 of 21
such windows got a spurious change within 8-25 ms of an end, docs/detection.md).  Such a candidate is not
identifiable and gets BIC = +inf.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from featloc.detection.hypotheses import best_start, start_costs
from featloc.detection.results import DetectionError
from featloc.estimation.localization import localize
from featloc.estimation.problem import initial_delta
from featloc.estimation.results import LocalizationResult
from featloc.estimation.statistics import bic, bic_terms
from featloc.model.scenario import is_friction_change


@dataclass(frozen=True)
class FrictionCandidate:
    """One fitted hypothesis of :func:`select_friction`.  ``inserted``: the index (in ``sequence``'s
    transitions) of the friction change it adds to the geometric corners, ``None`` for none."""

    sequence: tuple[str, ...]
    inserted: int | None
    cost: float
    bic: float
    converged: bool
    tau: np.ndarray
    note: str = ""
    fit: LocalizationResult | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {"sequence": list(self.sequence), "inserted": self.inserted, "cost": self.cost, "bic": self.bic,
                "converged": self.converged, "tau": self.tau.tolist(), "note": self.note}


@dataclass
class FrictionSelection:
    """Outcome of :func:`select_friction`: every fitted candidate and the choice (least BIC)."""

    candidates: list[FrictionCandidate]
    choice: FrictionCandidate
    correlation_time: float  # samples per independent residual used for every BIC (the best fit's)
    elapsed_s: float

    def to_dict(self) -> dict:
        return {"candidates": [c.to_dict() for c in self.candidates], "choice": self.choice.to_dict(),
                "correlation_time": self.correlation_time, "elapsed_s": self.elapsed_s}


def friction_variants(scenario, name: str) -> list[str]:
    """``name`` and the contact modes of its angle and another friction: the modes geometry cannot tell from it."""
    return [name, *(m for m in scenario.modes if m != name and is_friction_change(scenario, name, m))]


def has_friction_variants(scenario) -> bool:
    """Whether some contact modes of the scenario share an angle and differ in friction."""
    return any(len(friction_variants(scenario, m.name)) > 1 for m in scenario.modes.values() if m.contact)


def assignments(scenario, labels, max_assignments: int = 8) -> list[tuple[str, ...]]:
    """Sequences with each geometric segment's mode (``labels``) replaced by one of its friction variants: all
    of them when there are at most ``max_assignments``, else ``labels`` and every single-segment substitution.
    Adjacent segments are of different angles, so every sequence keeps consecutive modes distinct."""
    variants = [friction_variants(scenario, name) for name in labels]
    if math.prod(len(v) for v in variants) <= max_assignments:
        return [tuple(s) for s in itertools.product(*variants)]
    out = [tuple(labels)]
    for j, v in enumerate(variants):
        out += [tuple(labels[:j]) + (alt,) + tuple(labels[j + 1:]) for alt in v[1:]]
    return out


def insertions(scenario, sequence) -> list[tuple[tuple[str, ...], int]]:
    """``(sequence with one friction change, index of the inserted transition)`` for every segment and every
    other friction variant of its class, in either direction (``a -> b`` and ``b -> a`` for a segment of ``a``)."""
    out = []
    for j, a in enumerate(sequence):
        for b in friction_variants(scenario, a)[1:]:
            for pair in ((a, b), (b, a)):
                seq = tuple(sequence[:j]) + pair + tuple(sequence[j + 1:])
                if all(x != y for x, y in itertools.pairwise(seq)):
                    out.append((seq, j))
    return out


def select_friction(scenario, trace, labels, corner_tau, reference, *, grid_step: float = 0.005,
                    edge: float = 0.02, tol: float = 1e-4, max_iter: int = 25,
                    max_assignments: int = 8) -> FrictionSelection:
    """Choose each geometric segment's friction and at most one friction change, by BIC over localized fits.

    ``labels``: the geometric stage's mode per segment; ``corner_tau``: its corner times (finite).  Each
    candidate is fitted by :func:`~featloc.estimation.localization.localize` (``tol``, ``max_iter``, the kink
    corner model, as the model-order selection) and scored by ``bic(cost, K (1 + n), ...)`` (a friction change
    charged as a corner, although its impulse is held at zero) with one correlation time for all, the best fit's.
    See the module docstring for the candidates and the identifiability rule.
    Raises :class:`DetectionError` when no candidate could be fitted."""
    start = time.perf_counter()
    labels = tuple(labels)
    corner_tau = np.asarray(corner_tau, float).ravel()
    if corner_tau.size != len(labels) - 1 or not np.all(np.isfinite(corner_tau)):
        raise DetectionError(f"select_friction needs {len(labels) - 1} finite corner times, got {corner_tau}")
    t = np.asarray(reference.samples.t, float)
    dt = float(np.median(np.diff(t)))
    m = reference.n
    sigma = float(reference.smoothing_sigma)
    fits: list[tuple[tuple[str, ...], int | None, LocalizationResult, str]] = []

    def fit(seq, inserted, tau0, delta0, note) -> None:
        try:
            res = localize(scenario, trace, tau0, delta0, sequence=seq, reference=reference, substeps=1, tol=tol,
                           max_iter=max_iter, convex="kink")
        except ValueError:
            return
        if np.isfinite(res.cost) and res.trajectory is not None:
            fits.append((seq, inserted, res, note))

    delta_c = initial_delta(reference, corner_tau, 5 * dt) if corner_tau.size else np.zeros((0, m))
    for seq in assignments(scenario, labels, max_assignments):
        fit(seq, None, corner_tau, delta_c, "geometric corners")
    if not fits:
        raise DetectionError("no friction assignment of the geometric segments could be fitted")
    base = min(fits, key=lambda f: f[2].cost)
    bounds = np.concatenate(([t[0]], np.asarray(base[2].tau, float), [t[-1]]))
    for seq, j in insertions(scenario, base[0]):
        lo, hi = bounds[j] + edge, bounds[j + 1] - edge
        grid = np.arange(lo, hi, grid_step)
        starts = {f"{g:.3f} s": np.insert(base[2].tau, j, g) for g in grid}
        if not starts:
            continue
        try:
            tau0, delta0, label = best_start(scenario, reference, seq, starts)
        except DetectionError:
            continue
        fit(seq, j, tau0, delta0, f"friction change from the grid time {label}")
    c = float(min(fits, key=lambda f: f[2].cost)[2].residual_correlation_time)
    candidates = []
    for seq, inserted, res, note in fits:
        # each transition is charged 1 + m parameters, a friction change too although its impulse is held at
        # zero (its time alone is fitted): charged its one parameter, the selection invented a change on 10 of
        # 43 MuJoCo windows without one (2 so) for 5 more right of 36 friction traces (docs/detection.md)
        score = bic(res.cost, (len(seq) - 1) * (1 + m), reference, sigma, c)
        if inserted is not None:
            tau = np.asarray(res.tau, float)
            edges = np.concatenate(([t[0]], tau, [t[-1]]))
            gap = min(tau[inserted] - edges[inserted], edges[inserted + 2] - tau[inserted])
            if gap < c * dt:  # less than one independent residual on a side: not identifiable
                score = math.inf
                note += (f"; {gap * 1e3:.1f} ms from the segment's end, under one correlation time "
                         f"({c * dt * 1e3:.1f} ms)")
        candidates.append(FrictionCandidate(seq, inserted, float(res.cost), float(score), bool(res.converged),
                                            np.asarray(res.tau, float), note, res))
    choice = min(candidates, key=lambda cand: cand.bic)
    if not math.isfinite(choice.bic):
        choice = min((cand for cand in candidates if cand.inserted is None), key=lambda cand: cand.cost)
    return FrictionSelection(candidates, choice, c, time.perf_counter() - start)


CHI2_95 = 3.841
"""The 95 % quantile of chi-square with one degree of freedom: the likelihood-ratio interval's threshold."""


def time_profile(scenario, reference, sequence, tau, index: int, correlation_time: float, *, step: float = 0.005,
                 fine: float = 0.001, edge: float = 0.02) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Likelihood-ratio interval (95 %) of impulse ``index``'s time, the others held at ``tau``:
    ``(lo, hi, times, n_eff ln(J / J_min))`` between its neighbours (``edge`` from the trace's ends), ``J`` the
    plastic-impact cost (one simulation each, :func:`start_costs`) and ``n_eff`` the effective number of
    residuals for ``correlation_time`` (:func:`~featloc.estimation.statistics.bic_terms`).  The cost is scanned
    every ``step``, then every ``fine`` around the minimum and across each end of the interval.

    A friction change has no impulse, so the Hessian's curvature at the fit says little: where the change is
    hardly in the data the cost is nearly flat over a wide span with a local minimum at the fit (seen: MuJoCo
    traces at sigma >= 0.02, Hessian SEs of 3-6 ms under errors of 117-208 ms; the profile's interval was
    160-386 ms wide there)."""
    tau = np.asarray(tau, float).ravel()
    t = np.asarray(reference.samples.t, float)
    lo_b = tau[index - 1] if index > 0 else t[0] + edge
    hi_b = tau[index + 1] if index + 1 < tau.size else t[-1] - edge
    _, n_eff, _ = bic_terms(reference, float(reference.smoothing_sigma), correlation_time)
    scanned: dict[float, float] = {}

    def scan(times) -> None:
        new = list(dict.fromkeys(float(g) for g in times if lo_b < g < hi_b and float(g) not in scanned))
        costs = start_costs(scenario, reference, sequence,
                            {i: np.concatenate((tau[:index], [g], tau[index + 1:])) for i, g in enumerate(new)})
        for i, g in enumerate(new):
            scanned[g] = costs[i][0] if i in costs else math.inf

    def profile():
        times = np.array(sorted(scanned))
        J = np.array([scanned[g] for g in times])
        ok = np.isfinite(J)
        lr = np.full(J.shape, math.inf)
        if np.any(ok):
            lr[ok] = n_eff * np.log(np.maximum(J[ok], 1e-300) / max(J[ok].min(), 1e-300))
        return times, lr

    scan(np.arange(lo_b + step, hi_b, step))
    times, lr = profile()
    if not np.any(np.isfinite(lr)):
        return math.nan, math.nan, times, lr
    inside = np.flatnonzero(lr <= CHI2_95)
    i_min, i_lo, i_hi = int(np.argmin(lr)), int(inside.min()), int(inside.max())
    # the coarse cells next to the minimum and to each end, finely, in one batch (one problem built)
    scan(np.concatenate([np.arange(times[max(i - 1, 0)], times[min(i + 1, times.size - 1)] + 0.5 * fine, fine)
                         for i in sorted({i_min, i_lo, i_hi})]))
    times, lr = profile()
    inside = times[lr <= CHI2_95]
    return float(inside.min()), float(inside.max()), times, lr


def profile_friction_changes(scenario, reference, result: LocalizationResult, *,
                             along: str = "measured") -> list[tuple[int, float, float]]:
    """Widen each friction change's time and position standard errors to at least its profile interval's
    (:func:`profile_times`), in place; a change with no standard error gets the profile's.  Returns ``(feature
    index, lo, hi)`` for each friction change profiled."""
    seq = tuple(result.sequence)
    changes = [k for k in range(len(seq) - 1) if is_friction_change(scenario, seq[k], seq[k + 1])]
    return profile_times(scenario, reference, result, changes, fill_missing=True, along=along)


def profile_corners(scenario, reference, result: LocalizationResult, *,
                    along: str = "model") -> list[tuple[int, float, float]]:
    """:func:`profile_times` of every feature that is no friction change, where it has a standard error (a fit
    whose Hessian gave none is left without one: the profile's would be narrower than its error); the positions'
    along the fit's own tip path by default, since this is for partial kinematics.

    For partial kinematics, where no geometric time stands beside the model fit's: the cost is far from quadratic
    in a corner's time there, and the Hessian's standard errors too small.  Measured on the MuJoCo benchmark (base
    joint only, `accuracy.py --methods partial --no-detection`, seeds 0 / 1; every estimate the same): times
    within 2 SE 51 → 63 % and 59 → 78 %, positions (the model's forward kinematics) within their 95 % ellipse
    31 → 39 % and 25 → 39 % (docs/detection.md)."""
    seq = tuple(result.sequence)
    corners = [k for k in range(len(seq) - 1) if not is_friction_change(scenario, seq[k], seq[k + 1])]
    return profile_times(scenario, reference, result, corners, fill_missing=False, along=along)


def profile_times(scenario, reference, result: LocalizationResult, indices, *, fill_missing: bool,
                  along: str = "measured") -> list[tuple[int, float, float]]:
    """Widen the time and position standard errors of ``result``'s features ``indices`` to at least their
    profile intervals' (:func:`time_profile`: half its width over 1.96; the position's the tip's travel between
    the interval's ends over 2 x 1.96), in place.  ``along``: whose tip travels, ``"measured"`` (the reference's
    joints: the whole path measured) or ``"model"`` (the fit's trajectory: with partial kinematics the
    reference's unmeasured joints are no data).  ``fill_missing``: a feature with no (finite) time standard error
    gets the profile's; else it is left as it is.  Returns ``(feature index, lo, hi)`` for each feature
    profiled."""
    if along not in ("measured", "model"):
        raise ValueError(f"along must be 'measured' or 'model', got {along!r}")
    seq = tuple(result.sequence)
    if len(result.features) != len(seq) - 1 or not np.all(np.isfinite(result.tau)):
        return []
    if along == "model" and result.trajectory is None:
        return []
    robot = scenario.robot

    def q_at(x: float) -> np.ndarray:
        x = float(np.clip(x, reference.t0, reference.tf))
        if along == "model":
            return np.asarray(result.trajectory.states(np.array([x]))[0, :robot.nv], float)
        return np.asarray(reference.q(x), float)

    out = []
    feats = list(result.features)
    for k in indices:
        f = feats[k]
        if not (fill_missing or math.isfinite(f.time_std)):
            continue
        lo, hi, _, _ = time_profile(scenario, reference, seq, result.tau, k,
                                    float(result.residual_correlation_time))
        if not (math.isfinite(lo) and math.isfinite(hi)):
            continue
        # the fit's own time may lie outside the grid's interval by up to a step: the interval covers it too
        lo, hi = min(lo, f.time), max(hi, f.time)
        sd = max(float(f.time_std) if math.isfinite(f.time_std) else 0.0, (hi - lo) / (2 * 1.96))
        ends = [robot.tip_position(q_at(x)) for x in (lo, hi)]
        span = np.abs(ends[1] - ends[0])[[0, 2]] / (2 * 1.96)
        pos_sd = np.fmax(np.where(np.isfinite(f.position_std), f.position_std, 0.0), span)
        feats[k] = dataclasses.replace(f, time_std=float(sd), position_std=pos_sd)
        out.append((k, lo, hi))
    result.features = feats
    return out


def reconstructed_friction_positions(scenario, reference, result: LocalizationResult, geometry) -> list[int]:
    """Each friction change's position on the reconstructed surface, in place: the measured (smoothed) tip
    centre at its time projected onto its geometric segment's contact line (``geometry``: the
    :class:`~featloc.detection.geometric.GeometricResult` of the same trace, whose segments merge consecutive
    modes of one angle).  The standard errors: along the line the measured tip speed times the time's SE, across
    it the line offset's.  Returns the feature indices placed.

    Why (measured on the 12 seed-0 MuJoCo friction traces with the sequence given, ad hoc): the model's forward
    kinematics at q(tau) drifts off the measured path as corners' positions do (docs/detection.md); from the
    measured path the position was closer on 10 of the 12, the z error e.g. -0.69 -> -0.08 mm."""
    seq = tuple(result.sequence)
    if geometry is None or len(result.features) != len(seq) - 1:
        return []
    robot = scenario.robot
    feats, placed = list(result.features), []
    segment = 0  # the geometric segment of transition k: the corners (angle changes) before it
    for k, f in enumerate(feats):
        if not is_friction_change(scenario, seq[k], seq[k + 1]):
            segment += 1
            continue
        if segment >= len(geometry.lines) or not math.isfinite(f.time):
            continue
        line = geometry.lines[segment]
        t = float(np.clip(f.time, reference.t0, reference.tf))
        q = np.asarray(reference.q(t), float)
        tip = robot.tip_position(q)[[0, 2]]
        n, tangent = line.normal, line.tangent
        pos = tip - (n @ tip - line.offset) * n
        v = (robot.tip_jacobian(q) @ np.asarray(reference.qdot(t), float))[[0, 2]]
        sd_t = float(f.time_std) if math.isfinite(f.time_std) else 0.0
        along, across = abs(float(v @ tangent)) * sd_t, float(line.offset_std)
        std = np.sqrt((along * tangent) ** 2 + (across * n) ** 2)
        feats[k] = dataclasses.replace(f, position=pos, position_std=std)
        placed.append(k)
    result.features = feats
    return placed
