"""Feature detection (paper Section II-A): from relaxed controls to a hybrid hypothesis, then localization.

1. :func:`featloc.relaxation.relax` solves the relaxed problem (eqs. 1-2) over the scenario's mode library.
2. The mode sequence is where each mode weight dominates (Fig. 4): the weights are averaged over
   ``smoothing_window`` seconds, the argmax taken per control interval, stretches where the modes cannot be
   told apart (their fields closer than ``ambiguity`` times the median separation) filled from their
   neighbours, and runs shorter than ``min_segment`` seconds merged into their neighbours.  A scenario that
   gives ``[features] sequence`` keeps it.
3. Impulse times are the spikes of the (R_v-scaled) impulse input |v|: local maxima above ``threshold`` (1/2,
   Fig. 5) of the maximum, matched to the mode changes within ``match_window`` seconds; a mode change with no
   spike above the threshold keeps its switch time (a convex corner's impulse is ~10x weaker than a concave
   one's and its spike drowns in noise).  With a given sequence that the detected one differs from, the
   switches of the given sequence's schedule nearest to the weights (:func:`fit_schedule`) are matched instead.
   ``delta0`` is the integral of v over +-``impulse_window`` seconds around each impulse time.
4. :func:`featloc.localization.localize` from the cheapest (plastic-impact cost, :func:`best_start`) of that
   hypothesis, its mode switches alone, the nearest schedule, its largest spikes and the reference's
   acceleration peaks, refined per feature among those candidate times by the same cost (:func:`refine_start`).

:func:`select_model_order` chooses the number of features without the relaxation's arbitrary parameters: it
fits the candidate hypotheses with the localization and compares them by BIC (see docs/detection.md).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import find_peaks

from .localization import LocalizationResult, bic, bic_terms, localize
from .relaxation import RelaxationResult, relax


class DetectionError(ValueError):
    """Bad detection input."""


@dataclass
class DetectionResult:
    """Outcome of :func:`detect`: the hypothesis, the relaxed signals and the final localization."""

    sequence: tuple[str, ...]
    tau0: np.ndarray
    delta0: np.ndarray  # (K, n)
    t: np.ndarray  # (K_grid,) start of each control interval
    u: np.ndarray  # (K_grid, N) mode weights, columns in the order of ``modes``
    v: np.ndarray  # (K_grid, n) velocity inputs
    modes: tuple[str, ...]
    switch_times: np.ndarray
    spikes: np.ndarray  # times of the spikes of |v| above the threshold
    relaxation: RelaxationResult = field(repr=False)
    localization: LocalizationResult | None = field(repr=False, default=None)
    sequence_given: bool = False
    elapsed_s: float = 0.0
    start: str = "relaxation"  # which hypothesis localization starts from (see start_hypotheses)
    start_tau0: np.ndarray | None = None
    start_delta0: np.ndarray | None = None
    schedule_times: np.ndarray | None = None  # switch times of the given sequence's nearest schedule (fit_schedule)

    @property
    def converged(self) -> bool:
        return self.localization is not None and self.localization.converged

    def to_dict(self) -> dict:
        out = {"sequence": list(self.sequence), "tau0": self.tau0.tolist(), "delta0": self.delta0.tolist(),
               "sequence_given": self.sequence_given, "switch_times": self.switch_times.tolist(),
               "spikes": self.spikes.tolist(), "detection_elapsed_s": self.elapsed_s, "start": self.start,
               "start_tau0": None if self.start_tau0 is None else self.start_tau0.tolist(),
               "schedule_times": None if self.schedule_times is None else self.schedule_times.tolist(),
               "relaxation": {k: v for k, v in self.relaxation.to_dict().items() if k not in ("t", "weights", "v")}}
        if self.localization is not None:
            loc = self.localization.to_dict()
            loc.pop("sequence")
            loc.pop("tau0")
            loc.pop("delta0")
            out.update(loc)
        return out


def mode_segments(t: np.ndarray, weights: np.ndarray, modes, *, smoothing_window: float = 0.01,
                  min_segment: float = 0.015, separation: np.ndarray | None = None, ambiguity: float = 0.35,
                  impulse_signal: np.ndarray | None = None) -> tuple[tuple[str, ...], np.ndarray]:
    """Dominant mode per control interval -> (sequence of mode names, switch times (K,)).

    Intervals where the modes' fields are closer than ``ambiguity`` times their median ``separation`` carry no
    information on the mode (the weights there only follow the pull of u_d towards the default): such a
    stretch takes its neighbours' mode (the majority over ``min_segment`` on each side) when both agree, and
    otherwise switches at the largest ``impulse_signal`` spike inside it (its midpoint without one), since a
    mode change comes with an impulse.
    """
    t = np.asarray(t, float)
    W = np.asarray(weights, float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    m = max(int(round(smoothing_window / dt)), 1)
    if m > 1:
        kernel = np.ones(m) / m
        W = np.column_stack([np.convolve(np.pad(w, (m // 2, m - 1 - m // 2), mode="edge"), kernel, "valid")
                             for w in W.T])
    lab = np.argmax(W, axis=1)
    if separation is not None and np.all(np.isfinite(separation)):
        amb = np.asarray(separation) < ambiguity * np.median(separation)
        if np.all(amb):
            amb[:] = False
        starts = np.flatnonzero(np.diff(amb.astype(int), prepend=0) == 1)
        ends = np.flatnonzero(np.diff(amb.astype(int), append=0) == -1) + 1
        ctx = max(int(round(min_segment / dt)), 1)  # the neighbours' mode: majority over min_segment

        def majority(x):
            return int(np.bincount(x).argmax()) if x.size else None

        for a, b in zip(starts, ends, strict=True):
            left = majority(lab[max(a - ctx, 0):a])
            right = majority(lab[b:b + ctx])
            if left is None or right is None or left == right:
                lab[a:b] = right if left is None else left
                continue
            if impulse_signal is not None:
                cut = a + int(np.argmax(impulse_signal[a:b]))
            else:
                cut = (a + b) // 2
            lab[a:cut] = left
            lab[cut:b] = right
    min_len = max(int(round(min_segment / dt)), 1)
    while True:  # merge the shortest too-short run into its longer neighbour until none is left
        starts = np.flatnonzero(np.diff(lab, prepend=-1))
        lengths = np.diff(np.append(starts, lab.size))
        if starts.size <= 1 or lengths.min() >= min_len:
            break
        j = int(np.argmin(lengths))
        a, b = starts[j], starts[j] + lengths[j]
        left = lab[a - 1] if a > 0 else None
        right = lab[b] if b < lab.size else None
        if left is None or (right is not None and lengths[j + 1] > lengths[j - 1]):
            lab[a:b] = right
        else:
            lab[a:b] = left
    starts = np.flatnonzero(np.diff(lab, prepend=-1))
    seq = tuple(modes[i] for i in lab[starts])
    return seq, t[starts[1:]]


def fit_schedule(t: np.ndarray, weights: np.ndarray, modes, sequence, *, separation: np.ndarray | None = None,
                 ambiguity: float = 0.35, impulse_signal: np.ndarray | None = None, equivalent=None,
                 min_segment: float = 0.015) -> np.ndarray:
    """Switch times (K,) of the mode schedule with the given ``sequence`` (K + 1 modes, in that order) nearest to
    the relaxed weights: the binary weights ``e(t)`` (one-hot on the active mode) that minimize
    ``int |c(t) - e(t)|^2 dt``, i.e. that maximize ``int c_{active}(t) dt`` since ``|c|`` does not depend on
    the schedule.  Solved exactly by dynamic programming over the control intervals, O(K x intervals).

    Every mode lasts at least ``min_segment`` seconds (as the runs of :func:`mode_segments`; one interval when
    the horizon is too short for that), so that a mode without evidence does not shrink to nothing.  Unlike
    :func:`mode_segments` this needs no smoothing and no majority: the integral weighs the evidence, so where a
    converged relaxation mixes the modes (weights hovering around 1/2 on a surface that the model fits only
    approximately, e.g. a friction change) short excursions cost little and do not add switches.  Intervals
    where the modes cannot be told apart (``separation`` below ``ambiguity`` times its median, as in
    :func:`mode_segments`) carry no evidence; ties are broken towards the largest ``impulse_signal`` (a mode
    change comes with an impulse).  ``equivalent``: mode name -> names of the library's modes with the same
    dynamics (e.g. a hole's bottom and the flat), whose weights are pooled, since the relaxation splits the
    weight of identical fields arbitrarily (all to the one that ``u_d`` favours).
    """
    t = np.asarray(t, float)
    W = np.asarray(weights, float)
    n_int = W.shape[0]
    seq = tuple(sequence)
    K = len(seq) - 1
    if K < 0:
        raise DetectionError("empty sequence")
    if K == 0:
        return np.zeros(0)
    if n_int < K + 1:
        raise DetectionError(f"{n_int} control intervals cannot hold {K + 1} modes")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    m = max(int(round(min_segment / dt)), 1)
    if n_int < (K + 1) * m:
        m = 1
    index = {m: i for i, m in enumerate(modes)}
    equivalent = equivalent or {}
    evidence = np.zeros((n_int, K + 1))
    for j, name in enumerate(seq):
        cols = [index[q] for q in sorted({name, *equivalent.get(name, ())}) if q in index]
        if cols:
            evidence[:, j] = W[:, cols].sum(axis=1)
    if separation is not None and np.all(np.isfinite(separation)):
        amb = np.asarray(separation) < ambiguity * np.median(separation)
        if not np.all(amb):
            evidence[amb] = 0.0
    h = np.diff(np.append(t, t[-1] + (t[-1] - t[-2] if t.size > 1 else 1.0)))[:n_int]
    P = np.vstack((np.zeros(K + 1), np.cumsum(evidence * h[:, None], axis=0)))  # (n_int + 1, K + 1)
    # tie-breaker, far below any evidence: prefer a boundary at a large impulse spike
    bonus = np.zeros(n_int + 1)
    if impulse_signal is not None and np.max(impulse_signal) > 0:
        bonus[:n_int] = 1e-9 * float(np.min(h)) * np.asarray(impulse_signal) / np.max(impulse_signal)
    # V[j][b]: best score of modes 0..j on intervals [0, b) with mode j ending at b; arg[j][b] its start
    V = np.full((K + 1, n_int + 1), -np.inf)
    arg = np.zeros((K + 1, n_int + 1), int)
    V[0, m:] = P[m:, 0]
    for j in range(1, K + 1):
        # V[j][b] = max_{a <= b - m} V[j-1][a] + bonus[a] - P[a, j] + P[b, j]
        cand = V[j - 1] + bonus - P[:, j]
        best, best_a = -np.inf, 0
        for b in range(m, n_int + 1):
            a = b - m
            if cand[a] > best:
                best, best_a = cand[a], a
            V[j, b] = best + P[b, j]
            arg[j, b] = best_a
    cuts, b = [], n_int
    for j in range(K, 0, -1):
        b = arg[j, b]
        cuts.append(b)
    cuts = np.asarray(cuts[::-1], int)
    if np.any(cuts <= 0) or np.any(np.diff(cuts) <= 0):
        raise DetectionError("no schedule with one interval per mode at least")
    return t[cuts]


def equivalent_modes(scenario, names) -> dict[str, tuple[str, ...]]:
    """Mode name -> the other modes of ``names`` with the same dynamics (same angle and friction)."""
    spec = {m: (float(scenario.modes[m].angle_deg), float(scenario.modes[m].friction))
            for m in set(names) | set(scenario.modes) if m in scenario.modes}
    return {m: tuple(q for q in names if q != m and q in spec and spec[q] == spec[m]) for m in spec}


EDGE = 0.01  # s: spikes this close to the ends are the initial-state mismatch, not impulses


def _impulse_signal(relaxation: RelaxationResult, edge: float = EDGE) -> np.ndarray:
    """|sqrt(R_v) v| per control interval, zero within ``edge`` seconds of the ends (there v absorbs the
    mismatch between x_r(t0) and the model's initial transient; localization needs tau inside the horizon)."""
    Rv = np.diag(relaxation.R)[len(relaxation.modes) - 1:]
    s = np.linalg.norm(relaxation.v * np.sqrt(Rv), axis=1)
    t = relaxation.t_controls
    s[(t < t[0] + edge) | (t > relaxation.t[-1] - edge)] = 0.0
    return s


def impulse_guesses(relaxation: RelaxationResult, switch_times, *, threshold: float = 0.5,
                    match_window: float = 0.01, n_impulses: int | None = None,
                    min_separation: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Impulse times matched to ``switch_times`` (or the ``n_impulses`` largest spikes when
    ``switch_times`` is None) and the spikes above the threshold."""
    t = relaxation.t_controls
    s = _impulse_signal(relaxation)
    dt = float(np.median(np.diff(t)))
    peaks, _ = find_peaks(s, distance=max(int(round(min_separation / dt)), 1))
    high = peaks[s[peaks] >= threshold * s.max()] if s.max() > 0 else peaks[:0]
    if switch_times is None:
        best = peaks[np.argsort(s[peaks])[::-1][:n_impulses]]
        if best.size < n_impulses:
            raise DetectionError(f"the relaxed impulse input has only {best.size} spikes for {n_impulses} impulses")
        return np.sort(t[best]), t[high]
    tau = []
    for ts in switch_times:
        cand = high[np.abs(t[high] - ts) <= match_window]
        if cand.size:
            tau.append(float(t[cand[np.argmax(s[cand])]]))
        else:
            tau.append(float(ts))
    tau = np.asarray(tau)
    # keep the times strictly increasing and inside the horizon
    for k in range(1, tau.size):
        if tau[k] <= tau[k - 1]:
            tau[k] = tau[k - 1] + dt
    return tau, t[high]


def impulse_magnitudes(relaxation: RelaxationResult, tau, window: float = 0.005) -> np.ndarray:
    """delta0_k = integral of v over [tau_k - window, tau_k + window] (K, n)."""
    t = relaxation.t
    h = np.diff(t)[:, None]
    out = []
    for tk in np.atleast_1d(tau):
        sel = (t[:-1] >= tk - window) & (t[:-1] <= tk + window)
        out.append(np.sum(h[sel] * relaxation.v[sel], axis=0))
    return np.asarray(out).reshape(-1, relaxation.v.shape[1])


def acceleration_peaks(reference, n_impulses: int, *, min_separation: float = 0.01,
                       edge: float = EDGE) -> np.ndarray:
    """The ``n_impulses`` largest well-separated peaks of the reference's joint accelerations, each joint scaled
    by its robust spread: a velocity jump of the data is an acceleration spike of the (smoothed) spline, so this
    is a change-point guess that needs neither the relaxation nor a threshold.  :class:`DetectionError` when
    there are fewer peaks."""
    t = np.asarray(reference.samples.t, float)
    n = reference.n
    w = np.asarray(reference.weights, float)[n:] > 0
    a = np.asarray(reference.dot(t))[:, n:][:, w]
    scale = 1.4826 * np.median(np.abs(a - np.median(a, axis=0)), axis=0)
    s = np.linalg.norm(a / np.where(scale > 0, scale, 1.0), axis=1)
    s[(t < t[0] + edge) | (t > t[-1] - edge)] = 0.0
    dt = float(np.median(np.diff(t)))
    peaks, _ = find_peaks(s, distance=max(int(round(min_separation / dt)), 1))
    best = peaks[np.argsort(s[peaks])[::-1][:n_impulses]]
    if best.size < n_impulses:
        raise DetectionError(f"the reference has only {best.size} acceleration peaks for {n_impulses} impulses")
    return np.sort(t[best])


def start_hypotheses(detection: DetectionResult, reference, n_impulses: int) -> dict[str, np.ndarray]:
    """First guesses of ``n_impulses`` impulse times: the relaxation's own hypothesis (when it has that many),
    its mode switches alone, its largest impulse spikes, and the reference's acceleration peaks.  For a weak
    corner the mode weights may switch far from the spike, and a friction change has no spike at all: no one
    of them is right on every surface, so :func:`best_start` scores them."""
    K = n_impulses
    starts = {}
    if len(detection.tau0) == K:
        starts["relaxation"] = np.asarray(detection.tau0, float)
    if len(detection.switch_times) == K:
        starts["mode switches"] = np.asarray(detection.switch_times, float)
    if detection.schedule_times is not None and len(detection.schedule_times) == K:
        starts["mode schedule"] = np.asarray(detection.schedule_times, float)
    for name, guess in (("largest spikes", lambda: impulse_guesses(detection.relaxation, None, n_impulses=K)[0]),
                        ("acceleration peaks", lambda: acceleration_peaks(reference, K))):
        try:
            starts[name] = guess() if K else np.zeros(0)
        except DetectionError:
            pass
    return starts


def refine_start(scenario, reference, sequence, tau, candidates, *, max_moves: int | None = None):
    """Per-feature choice among the candidate times: a local search of the plastic-impact cost of
    :func:`best_start` from ``tau``.  A move replaces one impulse time by a candidate time between its
    neighbours; every move is scored (one simulation each) and the cheapest taken if it lowers the cost (steepest
    descent in that neighbourhood, not the first improvement: moving one wrong time onto another can be cheaper
    than the start yet worse than fixing the wrong time), until none does or after ``max_moves`` (default
    2 K) moves.  Returns ``(cost, tau, delta0, changed)``.

    The hypotheses of :func:`start_hypotheses` differ in which evidence they read each feature from (mode
    weights or impulse spikes), and no one is right on every feature of a surface: a friction change has no
    spike, a convex corner's spike is weak, and where the model fits the data only approximately the converged
    weights hover near 1/2 and put a switch far from the impulse.  Choosing per feature among the same
    candidate times, by the same cost, removes that all-or-nothing choice."""
    cost, tau, delta, _ = _scored_start(scenario, reference, sequence, {"start": tau})
    pool = np.unique(np.round(np.asarray(candidates, float).ravel(), 9))
    # a move keeps half a sample from the neighbours: the same grid time from two hypotheses can differ in its
    # last bit, and two impulses 1e-17 s apart are a valid order yet no start (seen on the Omni bump)
    gap = 0.5 * float(np.median(np.diff(np.asarray(reference.samples.t, float))))
    moves = 0
    for _ in range(2 * tau.size if max_moves is None else max_moves):
        trials = {}
        for j in range(tau.size):
            lo = tau[j - 1] if j else -np.inf
            hi = tau[j + 1] if j + 1 < tau.size else np.inf
            for c in pool[(pool > lo + gap) & (pool < hi - gap) & (np.abs(pool - tau[j]) > gap)]:
                trial = tau.copy()
                trial[j] = c
                trials[(j, float(c))] = trial
        if not trials:
            break
        try:
            c_cost, c_tau, c_delta, _ = _scored_start(scenario, reference, sequence, trials)
        except DetectionError:
            break
        if not c_cost < cost:
            break
        cost, tau, delta = c_cost, np.asarray(c_tau, float), c_delta
        moves += 1
    return cost, tau, delta, moves > 0


def _reference(scenario, trace):
    from .measurement import scenario_reference

    return scenario_reference(scenario, trace)


_RELAX_KEYS = ("modes", "Q", "R", "max_passes", "max_iter", "inner_max_iter", "tol", "gtol", "inner_tol",
               "q_weight", "r_mode", "r_impulse", "impulse_time", "position_weight")


_HYPOTHESIS_DEFAULTS = {"threshold": 0.5, "match_window": 0.01, "min_segment": 0.015, "smoothing_window": 0.01,
                        "ambiguity": 0.35}


def detect(scenario, trace, *, sequence=None, localize_result: bool = True, threshold: float | None = None,
           match_window: float | None = None, impulse_window: float = 0.005, smoothing_window: float | None = None,
           min_segment: float | None = None, ambiguity: float | None = None, substeps: int = 2, reference=None,
           localize_options: dict | None = None, refine: bool = True,
           **options) -> DetectionResult:
    """Detect the features of ``trace``: relaxation -> hypothesis (sequence, tau0, delta0) -> localization.

    ``sequence`` (or the scenario's ``[features] sequence``) fixes the mode sequence; otherwise it is detected.
    Relaxation options (``Q``, ``R``, ``q_weight``, ``r_mode``, ``r_impulse``, ``impulse_time``,
    ``position_weight``, ``max_passes``, ...) go to :func:`featloc.relaxation.relax`; ``localize_options`` to
    :func:`featloc.localization.localize`.  ``refine``: refine the cheapest first guess per feature
    (:func:`refine_start`; ``result.start`` then ends in ", refined per feature").
    """
    start = time.perf_counter()
    # the scenario's [relaxation] table fills in what the call does not give
    cfg = dict(getattr(scenario, "relaxation", {}) or {})
    hyp = {k: cfg.pop(k, default) for k, default in _HYPOTHESIS_DEFAULTS.items()}
    threshold = hyp["threshold"] if threshold is None else threshold
    match_window = hyp["match_window"] if match_window is None else match_window
    min_segment = hyp["min_segment"] if min_segment is None else min_segment
    smoothing_window = hyp["smoothing_window"] if smoothing_window is None else smoothing_window
    ambiguity = hyp["ambiguity"] if ambiguity is None else ambiguity
    options = {**cfg, **options}
    unknown = set(options) - set(_RELAX_KEYS)
    if unknown:
        raise DetectionError(f"unknown detection option(s) {sorted(unknown)}")
    if reference is None:
        reference = _reference(scenario, trace)
    rel = relax(scenario, reference=reference, **options)
    t = rel.t_controls
    detected, switches = mode_segments(t, rel.weights, rel.modes, smoothing_window=smoothing_window,
                                       min_segment=min_segment, separation=rel.separation, ambiguity=ambiguity,
                                       impulse_signal=_impulse_signal(rel))
    given = tuple(sequence) if sequence is not None else scenario.sequence
    schedule = None
    if given is not None:
        seq = tuple(given)
        K = len(seq) - 1
        try:  # the given sequence's schedule nearest to the relaxed weights
            schedule = fit_schedule(t, rel.weights, rel.modes, seq, separation=rel.separation,
                                    ambiguity=ambiguity, impulse_signal=_impulse_signal(rel),
                                    equivalent=equivalent_modes(scenario, rel.modes), min_segment=min_segment)
        except (DetectionError, KeyError):
            schedule = None
        if detected == seq:
            tau0, spikes = impulse_guesses(rel, switches, threshold=threshold, match_window=match_window)
        elif K and schedule is not None:
            tau0, spikes = impulse_guesses(rel, schedule, threshold=threshold, match_window=match_window)
        elif K:
            tau0, spikes = impulse_guesses(rel, None, threshold=threshold, n_impulses=K)
        else:
            tau0, spikes = np.zeros(0), impulse_guesses(rel, [], threshold=threshold)[1]
    else:
        seq = detected
        tau0, spikes = impulse_guesses(rel, switches, threshold=threshold, match_window=match_window)
    delta0 = impulse_magnitudes(rel, tau0, impulse_window)
    result = DetectionResult(seq, tau0, delta0, t, rel.weights, rel.v, rel.modes, switches, spikes, rel,
                             sequence_given=given is not None, schedule_times=schedule)
    starts = {}
    try:
        starts = start_hypotheses(result, reference, len(seq) - 1)
        pool = np.concatenate([np.asarray(v, float).ravel() for v in starts.values()]
                              + [switches, spikes] + ([] if schedule is None else [schedule]))
        result.start_tau0, result.start_delta0, result.start = _refined_start(
            scenario, reference, seq, starts, pool if refine else None)
    except (DetectionError, ValueError):
        result.start_tau0, result.start_delta0 = tau0, delta0
    if localize_result:
        opts = dict(localize_options or {})

        def fit(tau, delta):
            return localize(scenario, trace, tau, delta, sequence=seq, reference=reference, substeps=substeps,
                            **opts)

        result.localization = fit(result.start_tau0, result.start_delta0)
        if not result.localization.converged and len(starts) > 1:
            # the cost-scored start is a heuristic: when its fit fails, the other hypotheses get their turn, in
            # the order of their cost (seen: the Omni bump's cheapest start led to a stall, the next converged)
            ranked = []
            for name, tau in starts.items():
                try:
                    ranked.append((_scored_start(scenario, reference, seq, {name: tau})[0], name))
                except DetectionError:
                    continue
            for _, name in sorted(ranked):
                if name == result.start.split(",")[0]:
                    continue
                tau_s, delta_s, label = _refined_start(scenario, reference, seq, {name: starts[name]},
                                                       pool if refine else None)
                res = fit(tau_s, delta_s)
                if res.converged or res.cost < result.localization.cost:
                    result.localization = res
                    result.start_tau0, result.start_delta0 = tau_s, delta_s
                    result.start = f"{label} (the cheaper start's fit did not converge)"
                if res.converged:
                    break
    result.elapsed_s = time.perf_counter() - start
    return result


def _refined_start(scenario, reference, seq, starts: dict, pool) -> tuple[np.ndarray, np.ndarray, str]:
    """The cheapest of ``starts`` (:func:`best_start`), refined per feature among ``pool``'s times
    (:func:`refine_start`) unless ``pool`` is None: ``(tau0, delta0, label)``."""
    tau, delta, label = best_start(scenario, reference, seq, starts)
    if pool is not None and len(seq) > 1:
        _, tau_r, delta_r, changed = refine_start(scenario, reference, seq, tau, pool)
        if changed:
            return tau_r, delta_r, f"{label}, refined per feature"
    return tau, delta, label


# --------------------------------------------------------------------------------------------------------
# Model-order selection
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Candidate:
    """One fitted hypothesis of :func:`select_model_order`."""

    sequence: tuple[str, ...]
    K: int
    cost: float
    rss: float
    n_params: int
    bic: float
    converged: bool
    tau: np.ndarray

    def to_dict(self) -> dict:
        return {"sequence": list(self.sequence), "K": self.K, "cost": self.cost, "rss": self.rss,
                "n_params": self.n_params, "bic": self.bic, "converged": self.converged, "tau": self.tau.tolist()}


@dataclass
class ModelOrderResult:
    table: list[Candidate]
    choice: Candidate
    n_eff: float

    def to_dict(self) -> dict:
        return {"table": [c.to_dict() for c in self.table], "choice": self.choice.to_dict(), "n_eff": self.n_eff}


def candidate_sequences(modes, first: str, max_impulses: int) -> list[tuple[str, ...]]:
    """Sequences starting with ``first``, consecutive modes distinct, 0..max_impulses changes."""
    out = []
    for K in range(max_impulses + 1):
        for rest in itertools.product(modes, repeat=K):
            seq = (first, *rest)
            if all(a != b for a, b in itertools.pairwise(seq)):
                out.append(seq)
    return out


def _spread_guess(t0: float, tf: float, K: int) -> np.ndarray:
    return t0 + (tf - t0) * np.arange(1, K + 1) / (K + 1)


def best_start(scenario, reference, sequence, starts: dict) -> tuple[np.ndarray, np.ndarray, str]:
    """The cheapest of several first guesses of the impulse times ``starts`` (name -> tau) for ``sequence``:
    each is scored by the least-squares cost of the hybrid model with plastic impacts (one simulation each),
    which also gives its ``delta0``.  Returns ``(tau0, delta0, name)``; :class:`DetectionError` when none is
    feasible (in order, inside the horizon, not diverging)."""
    return _scored_start(scenario, reference, sequence, starts)[1:]


def _scored_start(scenario, reference, sequence, starts: dict) -> tuple[float, np.ndarray, np.ndarray, str]:
    """:func:`best_start` with its plastic-impact cost first."""
    from .hybrid import simulate
    from .localization import build_problem

    problem = build_problem(scenario, reference, tuple(sequence), substeps=1)
    K, (t0, tf) = problem.K, (problem.grid[0], problem.grid[-1])
    best = None
    for name, tau in starts.items():
        tau = np.asarray(tau, float).ravel()
        if tau.size != K or np.any(np.diff(tau) <= 0) or (K and (tau[0] <= t0 or tau[-1] >= tf)):
            continue
        try:
            traj = simulate(problem.system, problem.x0, tau, None, problem.grid, problem.reference,
                            problem.weights)
        except (ValueError, FloatingPointError):
            continue
        if np.isfinite(traj.cost) and (best is None or traj.cost < best[0]):
            best = (float(traj.cost), tau, np.asarray(traj.delta, float).reshape(K, problem.m), name)
    if best is None:
        raise DetectionError(f"no feasible first guess among {sorted(starts)} for {' -> '.join(sequence)}")
    return best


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
    impulses) and ``n_eff = n_obs / (2 sqrt(pi) sigma_G)`` the effective number of independent residuals after a
    Gaussian smoothing of ``sigma_G`` samples (1 when unsmoothed).  Gaussian residuals of unknown variance
    (profiled out by its maximum-likelihood estimate RSS/n): Schwarz (1978).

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
    reference = _reference(scenario, trace)
    if detection is None:
        # its own start is not used here (each candidate is scored from start_hypotheses), so no refine search
        detection = detect(scenario.with_sequence(None), trace, reference=reference, localize_result=False,
                           **{"refine": False, **detect_options})
    if candidates is None:
        candidates = candidate_sequences(list(scenario.modes), detection.sequence[0], max_impulses)
    t_grid = np.asarray(reference.samples.t, float)
    sigma = float(scenario.measurement.smoothing_sigma)
    _, n_eff, dt = bic_terms(reference, sigma)
    m = reference.n
    seqs = sorted((tuple(c) for c in candidates), key=len)
    rows: dict[tuple[str, ...], Candidate] = {}
    fits: dict[tuple[str, ...], LocalizationResult] = {}

    def fit(seq, tau0, delta0) -> None:
        K = len(seq) - 1
        # the order is chosen on the paper's kink model (one time per corner, as the starts it seeds); a convex
        # corner model ([features] convex) refines the chosen hypothesis afterwards
        res = localize(scenario, trace, tau0, delta0, sequence=seq, reference=reference, substeps=substeps,
                       tol=tol, max_iter=max_iter, convex="kink")
        if seq in fits and not res.cost < fits[seq].cost:
            return  # a refit that found nothing better keeps the earlier fit
        rss = 2.0 * res.cost / dt
        p = K * (1 + m)
        # a fit that diverged has no cost: it cannot be chosen (BIC +inf), and says so in its row
        rows[seq] = Candidate(seq, K, float(res.cost), float(rss), p, bic(res.cost, p, reference, sigma),
                              bool(res.converged), np.asarray(res.tau))
        if np.isfinite(res.cost) and res.trajectory is not None:
            fits[seq] = res

    def best_fit(K: int) -> LocalizationResult | None:
        same = [f for s, f in fits.items() if len(s) - 1 == K]
        return min(same, key=lambda f: f.cost) if same else None

    # forward: each order from the relaxation's guesses and the previous order plus its residual peak
    fitted = []
    for seq in seqs:
        K = len(seq) - 1
        if patience is not None and fitted and K > len(fitted[-1]) - 1:
            if stop_growing([rows[s] for s in fitted], patience):
                break
        fitted.append(seq)
        starts = {"spread": _spread_guess(t_grid[0], t_grid[-1], K), **start_hypotheses(detection, reference, K)}
        prev = best_fit(K - 1) if K else None
        if prev is not None:
            starts["previous order + residual peak"] = np.sort(np.append(prev.tau, residual_peak(prev, reference)))
        try:
            tau0, delta0, _ = best_start(scenario, reference, seq, starts)
        except DetectionError:
            tau0 = _spread_guess(t_grid[0], t_grid[-1], K)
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
            score, tau0, delta0, _ = _scored_start(scenario, reference, seq, starts)
        except DetectionError:
            continue
        if seq not in fits or score < fits[seq].cost:
            fit(seq, tau0, delta0)
    table = [rows[s] for s in fitted]  # every fitted sequence has a row (its first fit always writes one)
    choice = min(table, key=lambda c: c.bic)
    return ModelOrderResult(table, choice, float(n_eff))


# --------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------


def cmd_detect(args) -> int:
    from .cli import _write_result, exit_status, print_summary, with_convex
    from .measurement import read_trace
    from .scenario import load_scenario

    sc = with_convex(load_scenario(args.scenario), args)
    trace = read_trace(args.trace, sc.robot, topic=args.topic)
    res = detect(sc, trace, substeps=args.substeps, max_passes=args.max_passes)
    rel = res.relaxation
    print(f"relaxation: {rel.passes} passes, {rel.evaluations} L-BFGS-B evaluations ({rel.elapsed_s:.1f} s): "
          f"{rel.message}")
    print(f"hypothesis: sequence {' -> '.join(res.sequence)}{' (given)' if res.sequence_given else ''}, "
          f"tau0 = {[round(float(x), 4) for x in res.tau0]}")
    loc = res.localization
    print_summary(loc, "localization: ")
    if args.json:
        _write_result(res, args.json)
        print(f"wrote {args.json}")
    if args.plot:
        plot_detection(res, args.plot)
        print(f"wrote {args.plot}")
    return exit_status(loc, "detect")


def plot_detection(result: DetectionResult, path):
    """Figs. 4-5: the relaxed mode weights and impulse inputs, with tau0 and the localized tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._io import atomic_write_bytes

    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for j, name in enumerate(result.modes):
        a1.plot(result.t, result.u[:, j], label=name)
    a1.set_ylabel("mode weight")
    a1.legend(loc="best")
    for j in range(result.v.shape[1]):
        a2.plot(result.t, result.v[:, j], label=f"v{j + 1}")
    a2.set_ylabel("v [rad/s$^2$]")
    a2.set_xlabel("t [s]")
    for ax in (a1, a2):
        for tk in result.tau0:
            ax.axvline(tk, color="k", ls=":", lw=0.8)
        if result.localization is not None:
            for tk in result.localization.tau:
                ax.axvline(tk, color="r", ls="--", lw=0.8)
    a2.legend(loc="best")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def register_cli(subparsers) -> None:
    from .cli import add_convex_argument, add_trace_arguments

    d = subparsers.add_parser("detect", help="detect features by the relaxation (Sec. II-A), then localize them")
    d.add_argument("scenario")
    add_trace_arguments(d)
    add_convex_argument(d)
    d.add_argument("--substeps", type=int, default=2, help="RK4 steps per sample of the localization")
    d.add_argument("--max-passes", type=int, default=1,
                   help="warm-start linearization passes of the relaxation (before its Gauss-Newton phase)")
    d.add_argument("--json", default=None)
    d.add_argument("--plot", default=None)
    d.set_defaults(func=cmd_detect)
