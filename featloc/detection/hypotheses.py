"""From relaxed controls to hypotheses: mode segments, schedules, impulse guesses, scored first guesses.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import find_peaks

from featloc.detection.relaxation import RelaxationResult
from featloc.detection.results import DetectionError, DetectionResult
from featloc.util import map_on_threads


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


def impulse_signal(relaxation: RelaxationResult, edge: float = EDGE) -> np.ndarray:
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
    s = impulse_signal(relaxation)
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
    try:
        starts["largest spikes"] = impulse_guesses(detection.relaxation, None, n_impulses=K)[0] if K else np.zeros(0)
    except DetectionError:
        pass
    starts.update(reference_starts(reference, K))
    return starts


def reference_starts(reference, n_impulses: int) -> dict[str, np.ndarray]:
    """The first guesses that need no relaxation: the reference's :func:`acceleration_peaks`, when it has
    ``n_impulses`` of them (an empty dict otherwise)."""
    try:
        return {"acceleration peaks": acceleration_peaks(reference, n_impulses) if n_impulses else np.zeros(0)}
    except DetectionError:
        return {}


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
    cost, tau, delta, _ = scored_start(scenario, reference, sequence, {"start": tau})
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
            c_cost, c_tau, c_delta, _ = scored_start(scenario, reference, sequence, trials)
        except DetectionError:
            break
        if not c_cost < cost:
            break
        cost, tau, delta = c_cost, np.asarray(c_tau, float), c_delta
        moves += 1
    return cost, tau, delta, moves > 0


def spread_guess(t0: float, tf: float, K: int) -> np.ndarray:
    return t0 + (tf - t0) * np.arange(1, K + 1) / (K + 1)


def best_start(scenario, reference, sequence, starts: dict) -> tuple[np.ndarray, np.ndarray, str]:
    """The cheapest of several first guesses of the impulse times ``starts`` (name -> tau) for ``sequence``:
    each is scored by the least-squares cost of the hybrid model with plastic impacts (one simulation each),
    which also gives its ``delta0``.  Returns ``(tau0, delta0, name)``; :class:`DetectionError` when none is
    feasible (in order, inside the horizon, not diverging)."""
    return scored_start(scenario, reference, sequence, starts)[1:]


def start_costs(scenario, reference, sequence, starts: dict) -> dict[str, tuple[float, np.ndarray, np.ndarray]]:
    """The plastic-impact cost of each feasible first guess of ``starts`` (name -> tau; one simulation each):
    name -> ``(cost, tau, delta0)``.  Infeasible guesses (out of order, outside the horizon, diverging) are left
    out."""
    from featloc.estimation.problem import build_problem
    from featloc.model.hybrid import simulate_many

    problem = build_problem(scenario, reference, tuple(sequence), substeps=1)
    K = problem.K
    taus = {name: np.asarray(tau, float).ravel() for name, tau in starts.items()}
    # one workspace per thread for all guesses: the robot is loaded into the kernels once, and the cached flow of
    # the first mode serves every guess of the same tau_1 (bit for bit); simulate's own check of the times
    # (count, order, horizon) rejects the infeasible ones
    trajs = simulate_many(problem.system, [(problem.x0, tau, None) for tau in taus.values()], problem.grid,
                          problem.reference, problem.weights)
    out = {}
    for (name, tau), traj in zip(taus.items(), trajs, strict=True):
        if not isinstance(traj, Exception) and np.isfinite(traj.cost):
            out[name] = (float(traj.cost), tau, np.asarray(traj.delta, float).reshape(K, problem.m))
    return out


def scored_start(scenario, reference, sequence, starts: dict) -> tuple[float, np.ndarray, np.ndarray, str]:
    """:func:`best_start` with its plastic-impact cost first."""
    costs = start_costs(scenario, reference, sequence, starts)
    if not costs:
        raise DetectionError(f"no feasible first guess among {sorted(starts)} for {' -> '.join(sequence)}")
    name = min(costs, key=lambda k: costs[k][0])  # the first of equal costs, in the order of ``starts``
    return (*costs[name], name)


DP_STEP = 0.005
"""Spacing (s) of the candidate switch times of :func:`dp_start`."""


def dp_start(scenario, reference, sequence, *, step: float = DP_STEP, min_segment: float = 0.015,
             edge: float = EDGE) -> tuple[float, np.ndarray]:
    """The impulse times that minimize the plastic-impact cost of :func:`best_start` over candidate times every
    ``step`` seconds, every mode lasting at least ``min_segment``, by dynamic programming over the switches:
    ``(cost, tau)``.

    Why: the other first guesses (the relaxation's, the reference's spikes) can all be wrong together where the
    model is only approximate, and :func:`refine_start` moves one time at a time, so it cannot shift a whole
    group of them (seen with only the base joint measured on the MuJoCo benchmark: both corners of a ledge
    80-220 ms off, with the cost lower at the true times).  The simulation is causal, so the cost up to
    ``tau_k`` depends only on the switches before it.  ``A_k(c)``, the least cost of ``[t0, c]`` with the k-th
    switch at candidate ``c``, follows from ``A_{k-1}``: one simulation of mode ``k-1`` from each candidate (from
    its best path's state, after the plastic impact) to the end gives its cost to every later candidate.  That
    is ``K`` times one simulation per candidate, each only as long as the rest of the trace.  It is exact but
    for one approximation: of the paths that reach a candidate, only the cheapest is continued, though another
    could reach it in another state and be cheaper later.  :class:`DetectionError` when no schedule fits."""
    from featloc.backend.select import backend_of
    from featloc.estimation.problem import build_problem
    from featloc.model.hybrid import plastic_impulse

    seq = tuple(sequence)
    problem = build_problem(scenario, reference, seq, substeps=1)
    system, grid, K = problem.system, problem.grid, problem.K
    if K == 0:
        return float(problem.cost(problem.pack(np.zeros(0), np.zeros((0, problem.m))))), np.zeros(0)
    if not (step > 0 and min_segment >= 0):
        raise DetectionError(f"dp_start: step must be > 0 and min_segment >= 0, got {step!r}, {min_segment!r}")
    t0, tf = float(grid[0]), float(grid[-1])
    ws = system.workspace()
    backend = backend_of(ws.dynamics)
    # a level's flows are independent: one workspace per thread (the kernels release the GIL)
    spaces = [ws.dynamics] + [system.workspace().dynamics for _ in range(backend.concurrency() - 1)]
    loss = problem.loss
    mids = grid[:-1] + 0.5 * np.diff(grid)
    xr_nodes, xr_mid = np.asarray(reference(grid)), np.asarray(reference(mids))
    # candidates: grid nodes nearest an even grid of `step`, with room for min_segment around every switch
    wanted = np.arange(t0 + max(edge, min_segment), tf - max(edge, min_segment) + 1e-12, step)
    cand = np.unique(np.clip(np.searchsorted(grid, wanted), 1, grid.size - 2))
    tc = grid[cand]
    if cand.size < K:
        raise DetectionError(f"dp_start: {cand.size} candidate times for {K} switches on {t0:g} .. {tf:g} s")

    def flow(i: int, a: int, x: np.ndarray, b: int, dyn=ws.dynamics):
        """Mode i from grid node a (state x) to node b: states at the nodes and the cost to each."""
        steps = np.empty(b - a)
        X, _, _ = backend_of(dyn).segment(system.modes[i], i, grid[a:b + 1], x, dyn, xr_nodes[a:b + 1], xr_mid[a:b],
                                          loss, steps)  # the workspace's own backend: its kernels' handle
        return X, np.concatenate(([0.0], np.cumsum(steps)))

    C = cand.size
    A = np.full(C, np.inf)  # A_k over the candidates
    Xm = np.full((C, system.nx), np.nan)  # the state just before switch k, on the best path
    back = []  # back[k][c]: the best candidate of switch k-1 for switch k at c (k >= 1)
    try:
        X, cum = flow(0, 0, problem.x0, int(cand[-1]))
        A, Xm = cum[cand], X[cand]
    except FloatingPointError:
        pass
    sep = min_segment - 1e-12

    def switch_flow(dyn, job):
        """Mode k from its switch at candidate c (the plastic impact first): its cost to the end when it is the
        last mode, else the states and costs at the later candidates; None when it diverged."""
        k, c, x_minus, later = job
        x = system.impulse.apply(x_minus, plastic_impulse(system.modes[k], x_minus, dyn))
        end = grid.size - 1 if later is None else int(cand[later[-1]])
        try:
            X, cum = flow(k, int(cand[c]), x, end, dyn)
        except FloatingPointError:
            return None
        if later is None:
            return None, cum[-1:]
        rows = cand[later] - cand[c]
        return X[rows], cum[rows]

    for k in range(1, K + 1):  # the mode between switch k and k+1 is mode k; k == K: the last mode to tf
        last = k == K
        A_next = np.full(C, np.inf)
        X_next = np.full((C, system.nx), np.nan)
        arg = np.full(C, -1)
        room = tf - (K - k + 1) * sep  # the switches after the k-th and the last mode need min_segment each
        jobs = []  # (k, candidate of switch k, the state just before it, the later candidates it reaches)
        for c in np.flatnonzero(np.isfinite(A) & (tc <= room)):
            later = None if last else np.flatnonzero((np.arange(C) > c) & (tc >= tc[c] + sep))
            if last or later.size:
                jobs.append((k, int(c), Xm[c], later))

        # the flows on threads, merged in the candidates' order (ties go to the earlier, as one by one)
        for (_, c, _, later), got in zip(jobs, map_on_threads(switch_flow, jobs, spaces), strict=True):
            if got is None:
                continue
            X_rows, cum = got
            if last:
                if A[c] + cum[-1] < A_next[0]:
                    A_next[0], arg[0] = A[c] + cum[-1], c
                continue
            total = A[c] + cum
            better = total < A_next[later]
            A_next[later[better]] = total[better]
            X_next[later[better]] = X_rows[better]
            arg[later[better]] = c
        back.append(arg)
        A, Xm = A_next, X_next
    if not np.isfinite(A[0]):
        raise DetectionError(f"dp_start: no schedule of {K} switches with modes of at least {min_segment:g} s "
                             f"could be simulated for {' -> '.join(seq)}")
    idx = [int(back[-1][0])]
    for k in range(K - 1, 0, -1):
        idx.append(int(back[k - 1][idx[-1]]))
    return float(A[0]), tc[np.asarray(idx[::-1])]
