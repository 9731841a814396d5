"""Feature detection (paper Section II-A): from relaxed controls to a hybrid hypothesis, then localization.

1. :func:`featloc.detection.relaxation.relax` solves the relaxed problem (eqs. 1-2) over the scenario's mode library.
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
4. :func:`featloc.estimation.localization.localize` from the cheapest (plastic-impact cost, :func:`best_start`) of that
   hypothesis, its mode switches alone, the nearest schedule, its largest spikes and the reference's
   acceleration peaks, refined per feature among those candidate times (and, for a given sequence, an even 5 ms
   grid) by the same cost (:func:`refine_start`).  A given sequence that geometry cannot see (partial
   kinematics, friction changes) is localized from the guesses that need no relaxation instead (the global
   search over the switch times of :func:`dp_start`, acceleration peaks, evenly spaced times;
   ``result.method == "starts"``), as is any given sequence where the relaxation cannot run.

:func:`select_model_order` chooses the number of features without the relaxation's arbitrary parameters: it
fits the candidate hypotheses with the localization and compares them by BIC (see docs/detection.md).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from featloc.detection.friction import (
    has_friction_variants,
    profile_corners,
    profile_friction_changes,
    reconstructed_friction_positions,
    select_friction,
)
from featloc.detection.geometric import GeometricError, fit_geometry
from featloc.detection.hypotheses import (
    EDGE,
    best_start,
    dp_start,
    equivalent_modes,
    fit_schedule,
    impulse_guesses,
    impulse_magnitudes,
    impulse_signal,
    mode_segments,
    reference_starts,
    refine_start,
    spread_guess,
    start_costs,
    start_hypotheses,
)
from featloc.detection.relaxation import RelaxationError, RelaxationResult, relax
from featloc.detection.results import DetectionError, DetectionResult
from featloc.estimation.localization import localize
from featloc.estimation.problem import DEFAULT_SUBSTEPS, initial_delta
from featloc.estimation.results import Feature, LocalizationError, LocalizationResult
from featloc.model.scenario import is_friction_change


def detection_reference(scenario, trace):
    from featloc.estimation.reference import scenario_reference

    return scenario_reference(scenario, trace)


_RELAX_KEYS = ("modes", "Q", "R", "max_passes", "max_iter", "inner_max_iter", "tol", "gtol", "inner_tol",
               "q_weight", "r_mode", "r_impulse", "impulse_time", "position_weight")


_HYPOTHESIS_DEFAULTS = {"threshold": 0.5, "match_window": 0.01, "min_segment": 0.015, "smoothing_window": 0.01,
                        "ambiguity": 0.35}


def detect(scenario, trace, *, sequence=None, localize_result: bool = True, threshold: float | None = None,
           match_window: float | None = None, impulse_window: float = 0.005, smoothing_window: float | None = None,
           min_segment: float | None = None, ambiguity: float | None = None, substeps: int = DEFAULT_SUBSTEPS,
           reference=None, localize_options: dict | None = None, refine: bool = True,
           relaxation: RelaxationResult | None = None, method: str = "auto", geometry_options: dict | None = None,
           **options) -> DetectionResult:
    """Detect the features of ``trace``: relaxation -> hypothesis (sequence, tau0, delta0) -> localization.

    ``sequence`` (or the scenario's ``[features] sequence``) fixes the mode sequence; otherwise it is detected.
    Relaxation options (``Q``, ``R``, ``q_weight``, ``r_mode``, ``r_impulse``, ``impulse_time``,
    ``position_weight``, ``max_passes``, ...) go to :func:`featloc.detection.relaxation.relax`; ``localize_options`` to
    :func:`featloc.estimation.localization.localize`.  ``refine``: refine the cheapest first guess per feature
    (:func:`refine_start`; ``result.start`` then ends in ", refined per feature").  ``relaxation``: a
    :class:`~featloc.detection.relaxation.RelaxationResult` of this trace to reuse instead of relaxing again
    (:class:`Detector` does this: relax once, predict with several thresholds).

    ``method``: what proposes the sequence and tau0.  ``"geometric"``: the model-free fit of the measured tip
    path (:func:`featloc.detection.geometric.fit_geometry`: corners where the contact lines meet, no initial
    guess, well under a second); ``"relaxation"``: the paper's relaxed hybrid problem (Sec. II-A);
    ``"friction"``: with no sequence, the geometric stage's segments, each segment's friction and at most one
    friction change chosen by model fits and BIC (:func:`featloc.detection.friction.select_friction`);
    ``"starts"``: a given sequence localized from the first guesses that need no relaxation, among them the
    global search over the switch times (:func:`dp_start`);
    ``"auto"`` (default): geometric unless geometry cannot see the features: with a given sequence that it cannot
    see (only some joints measured, or a change between modes of one angle and another friction), ``"starts"``;
    with no sequence, ``"friction"`` for a scenario with such modes and the relaxation where only some joints
    are measured.  Why ``"starts"`` rather than the relaxation for a given sequence: on the MuJoCo benchmark with
    only the base joint measured its times were better in the median and far better in the 95th percentile, in
    half the time or less, and adding the relaxation's guesses to them gained nothing (README, "On data featloc
    was not built from"; docs/detection.md).  With
    the geometric stage, a feature's position is the corner of the reconstructed surface and its time the
    geometric one, combined with the model fit's where the two agree (:func:`with_geometry`;
    ``result.choice`` says which, per feature); the model fit's own times are ``result.localization.tau``.
    ``geometry_options`` go to :func:`~featloc.detection.geometric.fit_geometry` (e.g. ``angle_std``).
    """
    start = time.perf_counter()
    if method not in ("auto", "geometric", "relaxation", "friction", "starts"):
        raise DetectionError(f"method must be 'auto', 'geometric', 'relaxation', 'friction' or 'starts', got "
                             f"{method!r}")
    given = tuple(sequence) if sequence is not None else scenario.sequence
    if method == "auto":
        if relaxation is not None:
            method = "relaxation"
        elif given is not None and geometry_blind(scenario, given):
            method = "starts"
        elif partial_kinematics(scenario):
            method = "relaxation"
        elif given is None and has_friction_variants(scenario):
            method = "friction"
        else:
            method = "geometric"
    # the scenario's [relaxation] table fills in what the call does not give (min_segment also bounds the starts' modes)
    cfg = dict(getattr(scenario, "relaxation", {}) or {})
    hyp = {k: cfg.pop(k, default) for k, default in _HYPOTHESIS_DEFAULTS.items()}
    threshold = hyp["threshold"] if threshold is None else threshold
    match_window = hyp["match_window"] if match_window is None else match_window
    min_segment = hyp["min_segment"] if min_segment is None else min_segment
    smoothing_window = hyp["smoothing_window"] if smoothing_window is None else smoothing_window
    ambiguity = hyp["ambiguity"] if ambiguity is None else ambiguity
    if method == "friction":
        if given is not None:
            raise DetectionError("method 'friction' chooses the sequence: give no sequence (the scenario's "
                                 "[features] sequence is set), or use 'relaxation' or 'geometric'")
        return _friction_detection(scenario, trace, reference, localize_result, substeps, localize_options, start,
                                   geometry_options)
    if method == "starts":
        if given is None:
            raise DetectionError("method 'starts' localizes a given sequence: give one (sequence=... or the "
                                 "scenario's [features] sequence), or use 'relaxation' to detect it")
        if reference is None:
            reference = detection_reference(scenario, trace)
        return _starts_detection(scenario, trace, tuple(given), reference, localize_result, substeps,
                                 localize_options, refine, start, None, min_segment)
    if method == "geometric":
        return _geometric_detection(scenario, trace, given, reference, localize_result, substeps,
                                    localize_options, start, geometry_options)
    options = {**cfg, **options}
    unknown = set(options) - set(_RELAX_KEYS)
    if unknown:
        raise DetectionError(f"unknown detection option(s) {sorted(unknown)}")
    if reference is None:
        reference = detection_reference(scenario, trace)
    try:
        rel = relax(scenario, reference=reference, **options) if relaxation is None else relaxation
    except RelaxationError as exc:
        if given is None:  # no sequence: nothing else proposes one where geometry is blind
            raise
        return _starts_detection(scenario, trace, tuple(given), reference, localize_result, substeps,
                                 localize_options, refine, start, str(exc), min_segment)
    t = rel.t_controls
    detected, switches = mode_segments(t, rel.weights, rel.modes, smoothing_window=smoothing_window,
                                       min_segment=min_segment, separation=rel.separation, ambiguity=ambiguity,
                                       impulse_signal=impulse_signal(rel))
    schedule = None
    if given is not None:
        seq = tuple(given)
        K = len(seq) - 1
        try:  # the given sequence's schedule nearest to the relaxed weights
            schedule = fit_schedule(t, rel.weights, rel.modes, seq, separation=rel.separation,
                                    ambiguity=ambiguity, impulse_signal=impulse_signal(rel),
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
        if given is not None:
            starts.update(_dp_starts(scenario, reference, seq, min_segment))
        # the per-feature refinement's candidates: the hypotheses, the switches and spikes, and, for a given
        # sequence, an even grid (the relaxation's times can all be far off where the model is only approximate:
        # 185 ms on a MuJoCo friction change, 6.5 ms from the grid).  A detected sequence gets no grid: on the
        # MuJoCo friction traces it was wrong on all 24 and the grid doubled the detection time
        grid = [_time_grid(reference)] if given is not None else []
        pool = np.concatenate([np.asarray(v, float).ravel() for v in starts.values()]
                              + [switches, spikes] + grid + ([] if schedule is None else [schedule]))
        result.start_tau0, result.start_delta0, result.start = _refined_start(
            scenario, reference, seq, starts, pool if refine else None)
    except (DetectionError, ValueError):
        result.start_tau0, result.start_delta0 = tau0, delta0
    if localize_result:
        fit = _fitter(scenario, trace, seq, reference, substeps, localize_options)
        _fit_starts(result, fit, scenario, reference, seq, starts, pool if refine else None)
        finish_localization(scenario, trace, result, result.localization, reference=reference,
                            geometry_options=geometry_options)
    result.elapsed_s = time.perf_counter() - start
    return result


def _starts_detection(scenario, trace, seq: tuple[str, ...], reference, localize_result: bool, substeps: int,
                      localize_options, refine: bool, start: float, why: str | None,
                      min_segment: float) -> DetectionResult:
    """:func:`detect` of a given sequence from the first guesses that need no relaxation: the global search over
    the switch times (:func:`dp_start`), the reference's acceleration peaks and evenly spaced times, the cheapest
    by the plastic-impact cost refined per feature over a grid of ``_GRID_STEP``, then the localization
    (:func:`_fit_starts`).  ``why``: the reason the relaxation did not run, when it failed (seen: its own start
    diverged on a MuJoCo friction trace); None when chosen (``method="starts"``).  ``min_segment``: the
    shortest mode of :func:`dp_start`'s schedules (s)."""
    K = len(seq) - 1
    starts = {"evenly spaced": spread_guess(reference.t0, reference.tf, K), **reference_starts(reference, K),
              **_dp_starts(scenario, reference, seq, min_segment)}
    pool = _time_grid(reference) if refine else None
    try:
        tau0, delta0, label = _refined_start(scenario, reference, seq, starts, pool)
    except DetectionError as exc:
        raise DetectionError(f"the relaxation failed ({why}) and {exc}" if why else str(exc)) from None
    result = _unrelaxed_result(scenario, reference, seq, tau0, delta0, np.zeros(0), sequence_given=True,
                               start=label, method="starts")
    if localize_result:
        fit = _fitter(scenario, trace, seq, reference, substeps, localize_options)
        _fit_starts(result, fit, scenario, reference, seq, starts, pool)
        finish_localization(scenario, trace, result, result.localization, reference=reference)
    if why:
        result.start += f" (the relaxation failed: {why})"
    result.elapsed_s = time.perf_counter() - start
    return result


def finish_localization(scenario, trace, result: DetectionResult, loc: LocalizationResult, *, reference=None,
                        geometry_options: dict | None = None) -> LocalizationResult:
    """``loc``, a localization of ``result``'s hypothesis, with its features as :func:`detect` reports them; it
    becomes ``result.localization``, and ``result.choice`` says how each feature was chosen.  The corners the
    geometric stage saw (``result.geometry``) take its reconstructed positions and, where the two agree, the
    combined time (:func:`with_geometry`).  A friction change keeps the model fit's time with a standard error at
    least its cost profile's (:func:`~featloc.detection.friction.profile_friction_changes`) and, where the whole
    tip path is measured, takes its position on the reconstructed surface
    (:func:`~featloc.detection.friction.reconstructed_friction_positions`; the geometry of ``result``, or a fit of
    its sequence with ``geometry_options``).  With partial kinematics (no geometric stage), every corner's time and
    position standard errors are at least its cost profile's too, where it has them
    (:func:`~featloc.detection.friction.profile_corners`).  :func:`featloc.viz.report.run_report` localizes a
    detection itself and finishes it here too."""
    geo = result.geometry
    seq = tuple(result.sequence)  # the hypothesis: one feature per transition (a rolled corner's two switches, one)
    changes = [k for k in range(len(seq) - 1) if is_friction_change(scenario, seq[k], seq[k + 1])]
    partial = partial_kinematics(scenario)  # no tip path measured: no reconstruction, the fit's own tip instead
    notes = []
    if geo is not None and (len(geo.tau) or not changes):
        corners = [k for k in range(len(loc.features)) if k not in changes]
        sub, how = with_geometry(dataclasses.replace(loc, features=[loc.features[k] for k in corners]), geo)
        merged = list(loc.features)
        for k, f in zip(corners, sub.features, strict=True):
            merged[k] = f
        loc.features = merged
        notes.append(f"corners: {how}" if changes else how)
    if changes and len(loc.features) == len(seq) - 1:
        if reference is None:  # only friction changes need it (the report's call passes none)
            reference = detection_reference(scenario, trace)
        notes += [f"feature {k + 1} (friction change): time from the localization" for k in changes]
        if not partial:
            if geo is None or geo.n_corners != len(seq) - 1 - len(changes):
                try:
                    geo = fit_geometry(scenario, trace, sequence=seq, **dict(geometry_options or {}))
                except GeometricError:
                    geo = None
            placed = reconstructed_friction_positions(scenario, reference, loc, geo)
            notes += [f"feature {k + 1} (friction change): position on the reconstructed surface" for k in placed]
        along = "model" if partial else "measured"  # whose tip path the positions' SE reads
        notes += [f"feature {k + 1} (friction change): time SE at least the cost profile's, 95 % interval "
                  f"[{lo:.4f}, {hi:.4f}] s" for k, lo, hi in profile_friction_changes(scenario, reference, loc,
                                                                                      along=along)]
    if partial and len(loc.features) == len(seq) - 1:
        # no geometric time stands beside the model fit's: its Hessian's standard errors are all there is
        if reference is None:
            reference = detection_reference(scenario, trace)
        profiled = profile_corners(scenario, reference, loc)
        notes.append(f"corners {', '.join(str(k + 1) for k, _, _ in profiled) or 'none'}: time and position SEs at "
                     "least the cost profile's")
    result.localization = loc
    if notes:
        result.choice = "; ".join(notes)
    return loc


def _fitter(scenario, trace, seq, reference, substeps: int, localize_options):
    """``fit(tau0, delta0)``: the localization of ``trace`` along ``seq`` from that start."""
    opts = dict(localize_options or {})

    def fit(tau, delta) -> LocalizationResult:
        return localize(scenario, trace, tau, delta, sequence=seq, reference=reference, substeps=substeps, **opts)

    return fit


def _fit_starts(result: DetectionResult, fit, scenario, reference, seq, starts: dict, pool) -> None:
    """``result.localization``: ``fit`` (tau0, delta0 -> localization) from ``result``'s start, and from the
    cheapest start of the other kind (the global search of :func:`dp_start`, or the others when that was the
    cheapest), keeping the fit of least cost; while the kept fit has not converged, the remaining starts get
    their turn in the order of their cost.  The plastic-impact cost that ranks the starts is a heuristic for
    where the fit ends: on the MuJoCo benchmark with only the base joint measured, the other kind's fit cost less
    on 20 of 60 traces, and a fit that stalled can still be the one of least cost."""
    result.localization = fit(result.start_tau0, result.start_delta0)
    first = result.start.split(",")[0]
    tried = {first}

    def attempt(candidates: dict, why: str) -> None:
        try:
            tau_s, delta_s, label = _refined_start(scenario, reference, seq, candidates, pool)
            res = fit(tau_s, delta_s)
        except (DetectionError, LocalizationError):
            return
        tried.add(label.split(",")[0])
        if res.cost < result.localization.cost or not np.isfinite(result.localization.cost):
            result.localization, result.start_tau0, result.start_delta0 = res, tau_s, delta_s
            result.start = f"{label} ({why})"

    if DP_START in starts:
        other = {DP_START: starts[DP_START]} if first != DP_START else \
            {k: v for k, v in starts.items() if k != DP_START}
        if other:
            attempt(other, f"its fit cost less than that of the {first} start")
    if not result.localization.converged:
        costs = start_costs(scenario, reference, seq, starts)  # infeasible starts are left out
        for _, name in sorted((c[0], name) for name, c in costs.items()):
            if name in tried:
                continue
            attempt({name: starts[name]}, "the cheaper start's fit did not converge")
            if result.localization.converged:
                break


DP_START = "dynamic programming"


def _dp_starts(scenario, reference, seq, min_segment: float) -> dict[str, np.ndarray]:
    """``{DP_START: tau}`` (:func:`dp_start`), or nothing when no schedule could be simulated."""
    try:
        return {DP_START: dp_start(scenario, reference, seq, min_segment=min_segment)[1]}
    except DetectionError:
        return {}


def _unrelaxed_result(scenario, reference, seq, tau0, delta0, switch_times, **fields) -> DetectionResult:
    """A :class:`DetectionResult` whose first guess ``(tau0, delta0)`` came without a relaxation: no relaxed
    signals (empty controls, weights and spikes), the start being that guess."""
    empty = np.zeros(0)
    return DetectionResult(seq, tau0, delta0, empty, np.zeros((0, len(scenario.modes))), np.zeros((0, reference.n)),
                           tuple(scenario.modes), switch_times, empty, None, start_tau0=tau0, start_delta0=delta0,
                           **fields)


_GRID_STEP = 0.005  # s: the even grid of candidate first-guess times beside the relaxation's (or instead of them)


def _time_grid(reference) -> np.ndarray:
    return np.arange(reference.t0 + EDGE, reference.tf - EDGE, _GRID_STEP)


def partial_kinematics(scenario) -> bool:
    """Whether only some of the robot's joints are measured (then the tip path is unknown)."""
    measured = scenario.measurement.measured_joints
    return bool(measured) and set(measured) != set(scenario.robot.joint_names)


def geometry_blind(scenario, sequence) -> bool:
    """Whether the geometric stage cannot see this scenario's features: only some joints measured (the tip
    path is unknown), or a sequence that changes between modes of the same angle and another friction (a
    friction change), or, with no sequence, a scenario with such modes."""
    if partial_kinematics(scenario):
        return True
    if sequence is not None:
        return _has_friction_change(scenario, sequence)
    # no sequence: modes of one angle told apart by their friction could follow each other unseen
    return has_friction_variants(scenario)


def _has_friction_change(scenario, sequence) -> bool:
    return any(is_friction_change(scenario, a, b) for a, b in zip(sequence[:-1], sequence[1:], strict=True))


def _geometric_detection(scenario, trace, given, reference, localize_result: bool, substeps: int,
                         localize_options, start: float, geometry_options: dict | None = None) -> DetectionResult:
    """:func:`detect` with the geometric stage proposing the sequence and tau0."""
    try:
        geo = fit_geometry(scenario, trace, sequence=given, **dict(geometry_options or {}))
    except GeometricError as exc:
        raise DetectionError(str(exc)) from None
    seq = tuple(geo.sequence)
    if reference is None:
        reference = detection_reference(scenario, trace)
    tau0 = _timed(geo.tau, reference)
    n = reference.n
    dt = float(np.median(np.diff(reference.samples.t)))
    delta0 = initial_delta(reference, tau0, 5 * dt) if tau0.size else np.zeros((0, n))
    result = _unrelaxed_result(scenario, reference, seq, tau0, delta0, tau0.copy(), sequence_given=given is not None,
                               start="geometric", method="geometric", geometry=geo)
    if localize_result:
        try:
            loc = localize(scenario, trace, tau0, delta0, sequence=seq, reference=reference, substeps=substeps,
                           **dict(localize_options or {}))
        except ValueError as exc:  # e.g. a corner too close to the trace's ends for the model
            raise DetectionError(f"localization from the geometric stage's tau0 failed: {exc}") from None
        if not loc.features and len(geo.tau):
            # the model fit gave no trajectory (it diverged at the geometric start, seen at sigma = 0.05 rad):
            # the features are the geometry's alone, and the result still says the fit did not converge
            loc.features = _geometric_features(scenario.robot, reference, geo)
        finish_localization(scenario, trace, result, loc, reference=reference)
    result.elapsed_s = time.perf_counter() - start
    return result


def _timed(tau, reference) -> np.ndarray:
    """The geometric corner times with each untimed one (the fit placed the corner but had too few samples on a
    side to time it) evenly between its timed neighbours (or the horizon's ends): a start for the model fit;
    the corner's position stays the reconstruction's."""
    tau = np.asarray(tau, float)
    if np.all(np.isfinite(tau)):
        return tau
    bounds = np.concatenate(([reference.t0], tau, [reference.tf]))
    idx = np.arange(bounds.size)
    ok = np.isfinite(bounds)
    return np.interp(idx, idx[ok], bounds[ok])[1:-1]


def _friction_detection(scenario, trace, reference, localize_result: bool, substeps: int, localize_options,
                        start: float, geometry_options: dict | None = None) -> DetectionResult:
    """:func:`detect` with no sequence for a scenario whose modes include friction variants of one angle: the
    geometric stage's segments, then each segment's friction and at most one friction change by
    :func:`~featloc.detection.friction.select_friction`.  The corners' positions (and times, where the model
    fit agrees) come from the reconstruction as in the geometric path; a friction change's time from the model
    fit, its position from the reconstruction (:func:`finish_localization`)."""
    try:
        geo = fit_geometry(scenario, trace, sequence=None, **dict(geometry_options or {}))
    except GeometricError as exc:
        raise DetectionError(str(exc)) from None
    if reference is None:
        reference = detection_reference(scenario, trace)
    selection = select_friction(scenario, trace, geo.sequence, _timed(geo.tau, reference), reference)
    chosen = selection.choice
    seq, tau0, delta0 = chosen.sequence, chosen.tau.copy(), np.asarray(chosen.fit.delta, float).copy()
    result = _unrelaxed_result(scenario, reference, seq, tau0, delta0, tau0.copy(), sequence_given=False,
                               start=f"friction selection: {chosen.note}", method="friction", geometry=geo)
    result.friction = selection
    if localize_result:
        finish_localization(scenario, trace, result,
                            localize(scenario, trace, tau0, delta0, sequence=seq, reference=reference,
                                     substeps=substeps, **dict(localize_options or {})), reference=reference)
    result.elapsed_s = time.perf_counter() - start
    return result


def _geometric_features(robot, reference, geo) -> list[Feature]:
    """The geometric stage's corners as features: time and position with their standard errors from the
    reconstruction, the joints and tip at that time from the measured (smoothed) reference."""
    feats = []
    for k, (tg, sg, pg, psg) in enumerate(zip(geo.tau, geo.tau_std, geo.positions, geo.position_std, strict=True)):
        q = (np.asarray(reference.q(float(np.clip(tg, reference.t0, reference.tf))), float) if np.isfinite(tg)
             else np.full(reference.n, np.nan))
        tip = robot.tip_position(q) if np.all(np.isfinite(q)) else np.full(3, np.nan)
        feats.append(Feature(index=k, time=float(tg), time_std=float(sg), position=np.asarray(pg, float),
                             position_std=np.asarray(psg, float), tip=np.asarray(tip, float), q=q,
                             from_mode=geo.sequence[k], to_mode=geo.sequence[k + 1]))
    return feats


CONSISTENCY = 3.0
"""Standard errors of their difference within which :func:`with_geometry` combines the model fit's time of a
feature with the geometric one; beyond it the two disagree (model mismatch) and the geometric time stands."""


def combined_time(t_geo: float, s_geo: float, t_model: float, s_model: float,
                  consistency: float = CONSISTENCY) -> tuple[float, float] | None:
    """The inverse-variance weighted mean of a geometric and a model-fit time and its standard error, or None
    when either has no finite positive standard error or they differ by more than ``consistency`` standard
    errors of their difference.  Both come from the same samples, so they are correlated: the standard error
    is the weighted mean of the two, the bound for any correlation, not the smaller independent-case value."""
    if not all(math.isfinite(x) for x in (t_geo, s_geo, t_model, s_model)) or s_geo <= 0 or s_model <= 0:
        return None
    if abs(t_model - t_geo) > consistency * math.hypot(s_geo, s_model):
        return None
    w = s_geo**2 / (s_geo**2 + s_model**2)  # the model's weight, 1/s_m^2 over the sum of both
    return w * t_model + (1.0 - w) * t_geo, w * s_model + (1.0 - w) * s_geo


def with_geometry(loc: LocalizationResult, geo) -> tuple[LocalizationResult, str]:
    """The localization with each feature taken from the reconstructed surface where the geometric stage saw
    it.  The position is the corner where the fitted contact lines meet.  The time is the geometric one (when
    the measured tip centre crosses the corner's bisector) combined with the model fit's
    (:func:`combined_time`) where the fit converged and the two agree within :data:`CONSISTENCY` standard
    errors, else the geometric one alone; where that is not finite the model fit's.  Every time and position
    standard error of the trace is multiplied by :func:`scale_factor` of the two sets of times (1 unless they
    disagree beyond their standard errors), all but the part from what the scenario says the user knows only so
    well (the mode angles, the tip radius, the tip's sinking: ``tau_std_shared``, ``position_cov_shared``),
    which is added back unscaled.  ``loc.tau`` stays the model fit's own times.  Returns ``(result, choice)``.

    Why, decided by measurement (``benchmarks/accuracy.py`` and ``benchmarks/combination.py``; the numbers are
    in docs/detection.md): on the MuJoCo traces drawn away from featloc's model the model fit's times alone
    lose to the geometric ones up to sigma = 0.02 rad (ledges, bumps and holes at sigma <= 0.005: median 2.7
    against 1.1 ms), so the geometry leads and the combination is about even with it there; where the model is
    right (featloc's own traces) the model fit is 2-3 times better than the geometry at sigma = 0.02-0.05 rad,
    and the combination keeps that gain (0.42x the geometric median) with smaller 95th percentiles than the
    fit alone."""
    if len(loc.features) != len(geo.tau):
        return loc, "localization (its features do not pair with the geometric corners)"
    # the mode angles' uncertainty moves both times alike: weigh by the rest, then add it back
    shared = [float(sh) if np.isfinite(sh) else 0.0 for sh in geo.tau_std_shared]
    indep = [math.sqrt(max(float(sg) ** 2 - sh**2, 0.0)) for sg, sh in zip(geo.tau_std, shared, strict=True)]
    scale = scale_factor(geo.tau, indep, [f.time for f in loc.features], [f.time_std for f in loc.features]) \
        if loc.converged else 1.0
    # the positions likewise: the scale factor widens the line fits' part, not what the user states
    pos_shared = np.diagonal(np.asarray(geo.position_cov_shared, float), axis1=1, axis2=2).reshape(-1, 2)
    pos_indep = np.sqrt(np.maximum(np.asarray(geo.position_std, float) ** 2 - pos_shared, 0.0))
    features, choice = [], []
    for f, tg, sg, sh, pg, psi, pss in zip(loc.features, geo.tau, indep, shared, geo.positions, pos_indep,
                                           pos_shared, strict=True):
        placed = bool(np.all(np.isfinite(pg)))
        time_, std = f.time, scale * f.time_std
        if not np.isfinite(tg):
            choice.append("localization")
        else:
            both = combined_time(float(tg), sg, f.time, f.time_std) if loc.converged else None
            time_, std = both if both is not None else (float(tg), sg)
            std = math.hypot(scale * std, sh)
            choice.append("combined" if both is not None else "geometric")
        features.append(dataclasses.replace(
            f, time=float(time_), time_std=float(std),
            position=np.asarray(pg, float) if placed else f.position,
            position_std=np.sqrt((scale * psi) ** 2 + pss) if placed else f.position_std))
    loc.features = features
    scaled = f"; standard errors x {scale:.2f} (the two times disagree beyond them)" if scale > 1.0 else ""
    return loc, "times: " + ", ".join(choice) + "; positions: reconstructed surface" + scaled


def scale_factor(t_geo, s_geo, t_model, s_model) -> float:
    """The factor by which the standard errors of a trace's times are too small, as their two estimates show:
    ``max(1, sqrt(mean z²))``, ``z = (t_model - t_geo) / hypot(s_geo, s_model)`` over the features where both
    are finite, and 1 where none is (the scale factor of the Particle Data Group's weighted averages, the Birge
    ratio, pooled over the trace's features).  The geometric and the model fit's times err apart where the
    model does not describe the data (soft contact, creep, a flight), and then both standard errors miss
    that error.  Measured on the MuJoCo benchmark (docs/detection.md): the reported times within 2 SE went
    from 67 to 78 % (seed 0) and from 71 to 81 % (seed 1), noise-free from 38 to 72 % and from 35 to 62 %;
    on featloc's own traces, where the model is right, from 83-97 % to 85-98 %.  :func:`with_geometry`
    widens the reconstructed corners' standard errors by it too (they come from the same line fits as the
    geometric times): positions within their 95 % ellipse 44 -> 55 %, 40 -> 44 % and 42 -> 50 % (seeds 0-2)."""
    z = [(tm - tg) / math.hypot(sg, sm) for tg, sg, tm, sm in zip(t_geo, s_geo, t_model, s_model, strict=True)
         if all(math.isfinite(x) for x in (tg, sg, tm, sm)) and math.hypot(sg, sm) > 0]
    return max(1.0, math.sqrt(sum(x * x for x in z) / len(z))) if z else 1.0


def _refined_start(scenario, reference, seq, starts: dict, pool) -> tuple[np.ndarray, np.ndarray, str]:
    """The cheapest of ``starts`` (:func:`best_start`), refined per feature among ``pool``'s times
    (:func:`refine_start`) unless ``pool`` is None: ``(tau0, delta0, label)``."""
    tau, delta, label = best_start(scenario, reference, seq, starts)
    if pool is not None and len(seq) > 1:
        _, tau_r, delta_r, changed = refine_start(scenario, reference, seq, tau, pool)
        if changed:
            return tau_r, delta_r, f"{label}, refined per feature"
    return tau, delta, label


class Detector:
    """Detection in the fit/predict shape of ``ruptures``: :meth:`fit` solves the relaxation once (the
    expensive part), :meth:`predict` reads hypotheses off it with any thresholds and localizes on request.

    >>> det = Detector(scenario).fit(trace)                    # doctest: +SKIP
    >>> [det.predict(threshold=th).tau0 for th in (0.3, 0.5)]  # doctest: +SKIP
    """

    def __init__(self, scenario, **relax_options) -> None:
        self.scenario = scenario
        self.relax_options = relax_options
        self.trace = None
        self.reference_ = None
        self.relaxation_: RelaxationResult | None = None

    def fit(self, trace, reference=None) -> Detector:
        """Relax the hybrid problem on ``trace`` (eqs. 1-2); returns self."""
        self.trace = trace
        self.reference_ = detection_reference(self.scenario, trace) if reference is None else reference
        self.relaxation_ = relax(self.scenario, reference=self.reference_, **self.relax_options)
        return self

    def predict(self, *, localize_result: bool = False, **hypothesis_options) -> DetectionResult:
        """The hypothesis (sequence, tau0, delta0) for these options (``threshold``, ``sequence``,
        ``min_segment``, ...), from the fitted relaxation; localized when ``localize_result``."""
        if self.relaxation_ is None:
            raise DetectionError("Detector.predict before fit(trace)")
        return detect(self.scenario, self.trace, reference=self.reference_, relaxation=self.relaxation_,
                      localize_result=localize_result, method="relaxation", **hypothesis_options)
