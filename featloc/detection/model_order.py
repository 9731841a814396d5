"""The number of features chosen by BIC (forward then backward over model orders).
"""

from __future__ import annotations

import itertools

import numpy as np

from featloc.detection.detector import detect, detection_reference
from featloc.detection.hypotheses import best_start, impulse_magnitudes, scored_start, spread_guess, start_hypotheses
from featloc.detection.results import Candidate, DetectionError, ModelOrderResult
from featloc.estimation.localization import localize
from featloc.estimation.results import LocalizationResult
from featloc.estimation.statistics import bic, bic_terms

# --------------------------------------------------------------------------------------------------------
# Model-order selection
# --------------------------------------------------------------------------------------------------------


def candidate_sequences(modes, first: str, max_impulses: int) -> list[tuple[str, ...]]:
    """Sequences starting with ``first``, consecutive modes distinct, 0..max_impulses changes."""
    out = []
    for K in range(max_impulses + 1):
        for rest in itertools.product(modes, repeat=K):
            seq = (first, *rest)
            if all(a != b for a, b in itertools.pairwise(seq)):
                out.append(seq)
    return out


def reduced_starts(fit: LocalizationResult, sequence, max_removed: int = 2) -> dict[str, np.ndarray]:
    """First guesses for ``sequence`` from a fit with more impulses: its impulse times with one or two removed,
    wherever what remains is ``sequence`` (removing impulse j drops the mode after it, so two adjacent ones keep
    alternating modes alternating).  A larger model that found every true corner plus spurious ones then
    seeds the true model with the true corners (backward elimination)."""
    seq, big = tuple(sequence), tuple(fit.sequence)
    K_big = len(big) - 1
    out = {}
    for r in range(1, max_removed + 1):
        if K_big - r != len(seq) - 1:
            continue
        for drop in itertools.combinations(range(K_big), r):
            modes = tuple(m for i, m in enumerate(big) if i - 1 not in drop)
            if modes == seq:
                out[f"{' -> '.join(big)} without impulse(s) {[d + 1 for d in drop]}"] = np.delete(fit.tau, drop)
    return out


def residual_peak(result: LocalizationResult, reference, *, guard: float = 0.005, smoothing: float = 0.003) -> float:
    """Where a fit leaves the most unexplained: the time of the largest weighted squared residual (smoothed over
    ``smoothing`` s), at least ``guard`` s from the fit's impulse times and the ends.  A corner that a fit with
    one impulse too few misses shows up there, so the next model order starts from it (matching pursuit)."""
    from scipy.ndimage import gaussian_filter1d

    t = np.asarray(reference.samples.t, float)
    dt = float(np.median(np.diff(t)))
    r = (result.trajectory.states(t) - np.asarray(reference(t))) ** 2 @ np.asarray(reference.weights, float)
    energy = gaussian_filter1d(r, max(smoothing / dt, 1e-9), mode="nearest")
    keep = (t > t[0] + guard) & (t < t[-1] - guard)
    for tk in result.tau:
        keep &= np.abs(t - tk) > guard
    if not np.any(keep):
        return float(0.5 * (t[0] + t[-1]))
    return float(t[keep][np.argmax(energy[keep])])


def stop_growing(table: list[Candidate], patience: int) -> bool:
    """The forward pass's stopping rule: ``patience`` orders above the best-BIC candidate have fitted the data
    better (lower RSS) yet lost on BIC, the sign of over-fitting.  An order whose fit is worse than the best's
    (a failed fit: a larger model nests the smaller one closely) says nothing about the orders above it, so it
    does not count."""
    best = min(table, key=lambda c: c.bic)
    return len({c.K for c in table if c.K > best.K and c.rss < best.rss}) >= patience


def select_model_order(scenario, trace, candidates=None, max_impulses: int = 2, *, detection=None,
                       substeps: int = 1, tol: float = 1e-4, max_iter: int = 25, patience: int | None = 2,
                       **detect_options) -> ModelOrderResult:
    """Fit every candidate hypothesis with the localization and choose the one of least BIC.

    ``BIC = n_eff ln(RSS / n_obs) + p ln(n_eff)`` with ``RSS = 2 J / dt`` the residual sum of squares of the
    fit, ``n_obs`` the number of measured scalar residuals, ``p = K (1 + m)`` free parameters (times and
    impulses) and ``n_eff = n_obs / c`` the effective number of independent residuals: ``c`` is the residuals'
    own correlation time (:func:`featloc.estimation.statistics.correlation_time`, that of the best fit so far,
    the same for every candidate), at least the ``2 sqrt(pi) sigma_G`` of a Gaussian smoothing of ``sigma_G``
    samples.  Gaussian residuals of unknown variance (profiled out by its maximum-likelihood estimate RSS/n):
    Schwarz (1978).  With the smoothing alone, the unexplained contact mechanics of an independent trace (MuJoCo,
    residuals correlated over 27-57 samples) counted as independent residuals, and noise-free friction traces
    got three changes instead of one (docs/detection.md).

    ``candidates``: sequences to compare (default: :func:`candidate_sequences` starting with the mode that
    the relaxation finds at t0, up to ``max_impulses`` changes), fitted in order of K.  Each starts from the
    cheapest (:func:`best_start`) of :func:`start_hypotheses`, times spread evenly, and the best fit with K - 1
    impulses plus one at that fit's :func:`residual_peak` (so a corner the smaller model misses seeds the
    larger one).  A backward pass, from the largest K down, then refits a candidate from the fits with one or
    two impulses more, those removed (:func:`reduced_starts`), when that start already costs less than the
    candidate's fit: a larger model that found the true corners plus spurious ones seeds the true model.
    ``patience``: the forward pass stops once that many orders above the best-BIC one have fitted the data
    better but lost on BIC (stepwise selection's stopping rule; fits worse than the best one, i.e. failed, do
    not count; the larger orders are then not fitted and not in the table); ``None`` fits every candidate.
    ``detection``: a :class:`DetectionResult` to reuse (its relaxation); otherwise one is computed without
    localization.
    """
    reference = detection_reference(scenario, trace)
    if detection is None:
        # its own start is not used here (each candidate is scored from start_hypotheses), so no refine search
        detection = detect(scenario.with_sequence(None), trace, reference=reference, localize_result=False,
                           method="relaxation", **{"refine": False, **detect_options})
    if candidates is None:
        candidates = candidate_sequences(list(scenario.modes), detection.sequence[0], max_impulses)
    t_grid = np.asarray(reference.samples.t, float)
    sigma = float(reference.smoothing_sigma)
    _, _, dt = bic_terms(reference, sigma)
    m = reference.n
    seqs = sorted((tuple(c) for c in candidates), key=len)
    rows: dict[tuple[str, ...], LocalizationResult] = {}  # each sequence's kept fit, converged or not
    fits: dict[tuple[str, ...], LocalizationResult] = {}  # those with a finite cost and a trajectory

    def fit(seq, tau0, delta0) -> None:
        # the order is chosen on the paper's kink model (one time per corner, as the starts it seeds); a convex
        # corner model ([features] convex) refines the chosen hypothesis afterwards
        res = localize(scenario, trace, tau0, delta0, sequence=seq, reference=reference, substeps=substeps,
                       tol=tol, max_iter=max_iter, convex="kink")
        if seq in fits and not res.cost < fits[seq].cost:
            return  # a refit that found nothing better keeps the earlier fit
        rows[seq] = res
        if np.isfinite(res.cost) and res.trajectory is not None:
            fits[seq] = res

    def correlation() -> float:
        # samples per independent residual, from the best fit so far: on a real trace what the model does not
        # explain (contact mechanics) is correlated far beyond the smoothing, and counting those residuals as
        # independent made every extra impulse pay (docs/detection.md)
        best = min(fits.values(), key=lambda f: f.cost, default=None)
        return 1.0 if best is None else float(best.residual_correlation_time)

    def table(seqs) -> list[Candidate]:
        # every row is scored with the same correlation time, the best fit's so far; a fit that diverged has no
        # cost, so its BIC is +inf: it cannot be chosen, and its row says so
        c = correlation()
        out = []
        for s in seqs:
            # a friction change is charged as a corner, although its impulse is held at zero (as the friction
            # selection charges it, featloc.detection.friction)
            res, p = rows[s], (len(s) - 1) * (1 + m)
            out.append(Candidate(s, len(s) - 1, float(res.cost), float(2.0 * res.cost / dt), p,
                                 bic(res.cost, p, reference, sigma, c), bool(res.converged), np.asarray(res.tau)))
        return out

    def best_fit(K: int) -> LocalizationResult | None:
        same = [f for s, f in fits.items() if len(s) - 1 == K]
        return min(same, key=lambda f: f.cost) if same else None

    # forward: each order from the relaxation's guesses and the previous order plus its residual peak
    fitted = []
    for seq in seqs:
        K = len(seq) - 1
        if patience is not None and fitted and K > len(fitted[-1]) - 1:
            if stop_growing(table(fitted), patience):
                break
        fitted.append(seq)
        starts = {"spread": spread_guess(t_grid[0], t_grid[-1], K), **start_hypotheses(detection, reference, K)}
        prev = best_fit(K - 1) if K else None
        if prev is not None:
            starts["previous order + residual peak"] = np.sort(np.append(prev.tau, residual_peak(prev, reference)))
        try:
            tau0, delta0, _ = best_start(scenario, reference, seq, starts)
        except DetectionError:
            tau0 = spread_guess(t_grid[0], t_grid[-1], K)
            delta0 = impulse_magnitudes(detection.relaxation, tau0)
        fit(seq, tau0, delta0)
    # backward: each order again from the larger fits with one or two impulses removed, when such a start is
    # already cheaper than the fit it would replace (the forward fit then stopped in a poor local minimum)
    for seq in reversed(fitted):
        starts = {}
        for big in [f for s, f in fits.items() if len(seq) < len(s) <= len(seq) + 2]:
            starts.update(reduced_starts(big, seq))
        if not starts:
            continue
        try:
            score, tau0, delta0, _ = scored_start(scenario, reference, seq, starts)
        except DetectionError:
            continue
        if seq not in fits or score < fits[seq].cost:
            fit(seq, tau0, delta0)
    rows_out = table(fitted)  # every fitted sequence has a row (its first fit always writes one)
    choice = min(rows_out, key=lambda c: c.bic)
    return ModelOrderResult(rows_out, choice, float(bic_terms(reference, sigma, correlation())[1]))
