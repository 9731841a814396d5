"""Feature localization: least squares over impulse times tau and impulses delta (paper Section II-B).

The optimizer follows Section II-B-2: steepest descent first, then Newton's method on the Hessian of
Theorems 1-3, with eigenvalues of a non-positive-definite Hessian replaced (quasi-Newton), and an Armijo line
search that keeps the impulse times ordered and inside the open horizon.  The features are the tip positions
by forward kinematics at ``q(tau_k)`` (Section II).
"""

from __future__ import annotations

import time

import numpy as np

from featloc.estimation.problem import (
    DEFAULT_SUBSTEPS,
    LocalizationProblem,
    build_problem,
    initial_delta,
    with_huber,
)
from featloc.estimation.results import Feature, LocalizationError, LocalizationResult
from featloc.estimation.solver import gradient_norm, optimize
from featloc.estimation.statistics import bic, integrated_autocorrelation
from featloc.model.grid import refine_grid
from featloc.model.hybrid import HybridTrajectory, check_times
from featloc.model.surface import contact_point


def localize(scenario, trace, tau0, delta0=None, *, reference=None, sequence=None, weights=None,
             substeps: int = DEFAULT_SUBSTEPS, delta_window: float | None = None, estimate_x0: bool | None = None,
             loss: str = "squared", huber_scale: float = 1.345, refine_on_stall: int = 1,
             continuation=(), convex: str | None = None, std: str = "hessian", hessian_model: str = "auto",
             **options) -> LocalizationResult:
    """Localize the features of ``trace`` for the scenario's mode sequence from initial impulse times ``tau0``.

    ``delta0`` defaults to the measured velocity jump around each ``tau0``.  ``weights`` is the diagonal of Q
    over (q, qdot) (default from the scenario's measured joints).  ``estimate_x0`` also fits the initial
    state, starting from ``x_r(t0)``: the paper fixes ``x0 = x_r(t0)``, but a smoothed, splined noisy trace
    gives a poor velocity at its first sample, and the impulse times then absorb that error.  The default
    (``None``) fits x0 when the trace is smoothed (``[measurement] smoothing_sigma > 0``, i.e. noisy data), and
    keeps the paper's ``x0 = x_r(t0)`` otherwise, where fitting it only adds parameters whose adjoint gradient
    is limited by the integration error.

    ``loss="huber"`` swaps the paper's quadratic cost by the robust pseudo-Huber cost (:mod:`~featloc.estimation.loss`)
    for traces with outliers (momentary contact loss, glitches): its thresholds are ``huber_scale`` robust SDs
    (1.4826 MAD) of each residual component at the initial guess.  Standard errors then still come from the
    Hessian of that cost and the residual variance, which is an approximation for a non-quadratic cost.

    ``refine_on_stall``: when the optimizer stalls (J no longer decreases while |DJ| > tol: the adjoint
    gradient has reached its O(h^4) integration-error floor) with |DJ| < 100 tol, or its line search finds no
    decrease at all (no step of 0.01 standard errors or more lowers J along the Newton or the gradient direction:
    the computed gradient is not that of the computed J; seen at one RK4 step per sample on noise-free traces at
    |DJ| = 4.5e-3 .. 0.14), continue from where it stopped with twice the RK4 steps per sample (at most 20 more
    iterations), up to this many times.  Other options go to :func:`optimize`.

    ``continuation``: Gaussian smoothing widths (samples, coarse to fine) to fit first, each from the previous
    fit, before the fit at the scenario's own smoothing (beyond the paper).  On very noisy traces the cost has
    local minima in tau near any start; a more smoothed trace has fewer (seen at sigma = 0.1 rad: from tau0 =
    (0.270, 0.350) the plain fit left tau_1 21-26 ms late, near its start, on 5 of 6 seeds, while
    ``continuation=(15,)`` gave -9.3 .. +10.0 ms on 5 of them and -20 ms on the sixth; tau_2 came out no
    better, 0 .. 21 ms off either way).  The result's history, tau0 and delta0 are the last fit's.

    ``std``: the standard errors reported as ``tau_std`` / ``delta_std`` (beyond the paper): ``"hessian"``,
    sqrt(diag(H^-1 s^2 tau_int)), or ``"sandwich"``, the raw noise propagated through the reference's filter
    and spline (:mod:`featloc.estimation.uncertainty`; about two simulations per parameter more, and closer to the Monte
    Carlo spread only with positions-only Q: ``docs/architecture.md``).  Either way ``result.sandwich()``
    computes the other on request.

    ``hessian_model``: ``"exact"`` (Theorems 1-3), ``"gauss-newton"`` (Omega without its ``psi . D1^2 f``
    term, :func:`featloc.estimation.adjoints.sensitivities`: cheaper iterations, more of them, and standard
    errors from that Hessian, the usual least-squares approximation) or ``"auto"`` (default): Gauss-Newton
    while the Newton step in an impulse time or impulse is longer than one standard error (a fitted x0 does
    not count: :data:`featloc.estimation.solver.AUTO_SWITCH`), then exact for the last steps and the standard
    errors.  Measured on 54 traces (9 shipped scenarios, noise 0 / 0.005 / 0.02 rad, 2 seeds, tau0 = truth +
    5 ms): 37 % less CPU than "exact", the same iterations (490 against 497), the same errors (median 1.81 ms,
    p95 17.7 against 17.6 ms), converged 52/54 against 48/54.

    ``convex``: how a convex corner is crossed (:mod:`featloc.model.rolling`; beyond the paper), by default the
    scenario's ``[features] convex``.  ``"kink"`` (the default there): as the paper.  Otherwise the kink model
    is fitted first from ``tau0`` (one time per corner of ``sequence``), and each convex corner of that fit is
    then crossed as ``"chamfer"``: a round tip (``[robot] tip_radius > 0``) rolling over it, as two kinks of
    half the turn, ``r theta / (4 |u|)`` either side of the kink's time, each starting with half its jump; or
    ``"flight"``: the tip leaving the surface there and landing on the next face (the pair of times scored by
    cost, see :func:`_convex_start`); or ``"auto"``: both, then with two or more convex corners each one's other
    model in turn (greedy), keeping among these and the kink fit a converged one of least BIC (:func:`bic`).  The
    result's sequence, tau and delta are the expanded ones, its features one per corner (such a corner's time
    is when the tip centre crosses its bisector); with no convex corner it is the kink fit.
    """
    from featloc.estimation.reference import scenario_reference

    start = time.perf_counter()
    if std not in ("hessian", "sandwich"):
        raise LocalizationError(f"std must be 'hessian' or 'sandwich', got {std!r}")
    convex = getattr(scenario, "convex", "kink") if convex is None else convex
    if convex != "kink":
        return _localize_convex(scenario, trace, tau0, delta0, convex, reference=reference, sequence=sequence,
                                weights=weights, substeps=substeps, delta_window=delta_window,
                                estimate_x0=estimate_x0, loss=loss, huber_scale=huber_scale,
                                refine_on_stall=refine_on_stall, continuation=continuation, std=std,
                                hessian_model=hessian_model, **options)
    if continuation:
        tau0, delta0 = _continuation(scenario, trace, tau0, delta0, continuation, reference=reference,
                                     sequence=sequence, weights=weights, substeps=substeps,
                                     estimate_x0=estimate_x0, loss=loss, huber_scale=huber_scale,
                                     hessian_model=hessian_model, **options)
    if reference is None:
        reference = scenario_reference(scenario, trace)
    if estimate_x0 is None:
        estimate_x0 = reference.smoothing_sigma > 0
    problem = build_problem(scenario, reference, sequence, substeps=substeps, weights=weights,
                            estimate_x0=estimate_x0, hessian_model=hessian_model)
    K = problem.K
    tau0 = _checked_tau0(tau0, problem.grid[0], problem.grid[-1], problem.sequence)
    if delta0 is None:
        dt = float(np.median(np.diff(reference.samples.t)))
        delta0 = initial_delta(reference, tau0, delta_window or 5 * dt)
    delta0 = np.asarray(delta0, float)
    if delta0.ndim == 1 and K == 1 and delta0.size == problem.m:
        delta0 = delta0.reshape(1, problem.m)  # one impulse may be given as a flat vector
    if delta0.shape != (K, problem.m):
        raise LocalizationError(f"delta0 must have shape ({K}, {problem.m}) (one impulse of {problem.m} "
                                f"components per impulse time), got {delta0.shape}")
    if loss == "huber":
        problem = with_huber(problem, tau0, delta0, huber_scale)
    elif loss != "squared":
        raise LocalizationError(f"loss must be 'squared' or 'huber', got {loss!r}")
    p, info = optimize(problem, tau0, delta0, **options)
    tol = float(options.get("tol", 1e-5))
    for _ in range(int(refine_on_stall)):
        # only a stall near a stationary point is the integration-error floor (seen: |DJ| 2e-5 .. 1e-4 at 2
        # substeps); a stall far from one (impulses collapsing onto each other) is reported as it is
        reason, norms = info["reason"], info["history"]["grad_norm"]
        gn = norms[-1] if norms else np.inf  # no gradient at all: the first simulation diverged
        floor = (reason.startswith("stalled") and gn <= 100 * tol) or reason.startswith("line search found no decrease")
        if info["converged"] or not floor:
            break
        substeps *= 2
        problem, p, info = _polish(problem, p, info, substeps, options)
    if problem.estimate_x0 and K and not info["converged"] and not info["reason"].startswith("simulation diverged"):
        problem, p, info = _hold_x0(problem, p, info, options)
    elapsed = time.perf_counter() - start
    return _result(scenario, problem, p, tau0, delta0, info, elapsed, std)


def _checked_tau0(tau0, t0: float, tf: float, sequence) -> np.ndarray:
    """``tau0`` checked for ``sequence`` on the horizon ``(t0, tf)``; a :class:`LocalizationError` naming both."""
    try:
        return check_times(tau0, t0, tf, len(sequence) - 1)
    except ValueError as exc:
        raise LocalizationError(f"tau0: {exc} (sequence {' -> '.join(sequence)}, horizon of the trace "
                                f"{t0:g} .. {tf:g} s)") from None


def _localize_convex(scenario, trace, tau0, delta0, convex, *, reference, sequence, delta_window, **kwargs):
    """:func:`localize` with a chamfer or a flight at each convex corner (see its ``convex``)."""
    from featloc.estimation.reference import scenario_reference
    from featloc.model.rolling import KINDS, with_rolls

    start = time.perf_counter()
    if convex not in (*KINDS, "auto"):
        raise LocalizationError(f"convex must be 'kink', 'auto' or one of {KINDS}, got {convex!r}")

    robot = scenario.robot
    if reference is None:
        reference = scenario_reference(scenario, trace)
    seq = tuple(sequence if sequence is not None else (scenario.sequence or ()))
    tau0 = _checked_tau0(tau0, reference.t0, reference.tf, seq)
    dt = float(np.median(np.diff(reference.samples.t)))
    window = delta_window or 5 * dt
    # the kink model first: its fit is the start of the corner models (one time and one jump per corner, where
    # detection's first guesses may be much rougher), and the answer when no corner is convex
    kink = localize(scenario, trace, tau0, delta0, reference=reference, sequence=seq, delta_window=window,
                    convex="kink", **kwargs)
    bounds = np.concatenate(([reference.t0], kink.tau, [reference.tf]))
    if kink.trajectory is not None and np.all(np.isfinite(kink.tau)) and np.all(np.isfinite(kink.delta)) \
            and np.all(np.diff(bounds) > 4 * dt):
        tau_c, delta_c = np.asarray(kink.tau, float), np.asarray(kink.delta, float)
    else:
        tau_c = tau0
        delta_c = (initial_delta(reference, tau0, window) if delta0 is None
                   else np.asarray(delta0, float).reshape(len(tau0), -1))
    n = robot.nv
    directions, speeds = [], []
    for k, t in enumerate(tau_c):
        x = np.asarray(reference(t), float)
        u = robot.tip_jacobian(x[:n]) @ x[n:]
        directions.append(float(scenario.modes[seq[k]].tangent @ u))
        speeds.append(float(np.hypot(u[0], u[2])))
    gaps = np.diff(np.concatenate(([reference.t0], tau_c, [reference.tf])))

    def fit(kinds):
        rolled = with_rolls(scenario, seq, directions, kinds)
        if not any(rolled.rolled):
            return None
        delta_r = []
        for k, is_convex in enumerate(rolled.rolled):
            # a chamfer's kinks each turn half; a flight leaves tangentially and lands with the corner's jump
            pair = [0.5 * delta_c[k]] * 2 if kinds[k] == "chamfer" else [0 * delta_c[k], delta_c[k]]
            delta_r += pair if is_convex else [delta_c[k]]
        delta_r = np.array(delta_r)
        tau_r = _convex_start(robot, rolled, reference, tau_c, delta_r, speeds, gaps, dt, window,
                              kwargs.get("substeps", DEFAULT_SUBSTEPS))
        try:
            return localize(rolled.scenario, trace, tau_r, delta_r, reference=reference,
                            sequence=rolled.sequence, delta_window=window, convex="kink", **kwargs)
        except LocalizationError:  # switches too close to start from (a failed kink fit's times)
            return None

    sigma_g = reference.smoothing_sigma

    def better(a, b) -> bool:
        # converged first, then BIC: a corner model has two more switches' parameters than the kink, and a
        # converged fit of higher cost than the kink's is a worse local fit (seen: a flight over a 0.5 mm tip's
        # roll, +6.4 ms, at 6x the kink's cost)
        def key(r):
            return (r.converged, -bic(r.cost, r.tau.size + r.delta.size, reference, sigma_g))
        return b is None or (a is not None and key(a) > key(b))

    K = len(tau_c)
    best, best_kinds = None, None
    for kind in (KINDS if convex == "auto" else (convex,)):
        res = fit([kind] * K)
        if better(res, best):
            best, best_kinds = res, [kind] * K
    if convex == "auto" and best is not None:
        # corners of one surface need not be crossed alike (seen: the Omni rolls into a hole and flies out of
        # it): from the better uniform choice, each convex corner's other model is tried in turn (greedy)
        convex_corners = [k for k, c in enumerate(with_rolls(scenario, seq, directions, "flight").rolled) if c]
        for k in convex_corners if len(convex_corners) > 1 else ():
            kinds = list(best_kinds)
            kinds[k] = "flight" if kinds[k] == "chamfer" else "chamfer"
            res = fit(kinds)
            if better(res, best):
                best, best_kinds = res, kinds
    if convex == "auto" and better(kink, best):
        best = kink
    best = kink if best is None else best
    best.elapsed_s = time.perf_counter() - start
    return best


def _convex_start(robot, rolled, reference, tau0, delta, speeds, gaps, dt, window, substeps) -> np.ndarray:
    """First guess of the expanded impulse times from one time per corner, ``tau0``: a chamfer's two kinks a
    quarter roll, ``r theta / (4 |u|)``, either side of it; a flight's lift-off 2 .. 15 ms before and landing
    2 .. 40 ms after it, the pair of least trajectory cost (a flight's length depends on the arm, not on the
    radius, and a kink fitted to a flight comes out late: seen +10 ms on the Omni).  ``delta``, the expanded
    first guess of the jumps, is updated in place with the chosen landing's measured jump."""
    from featloc.model.rolling import split_times

    seq = rolled.sequence
    half = np.zeros(len(tau0))
    for k, is_convex in enumerate(rolled.rolled):
        if is_convex:
            arc = robot.tip_radius * rolled.turn(k) / max(speeds[k], 1e-6)
            half[k] = min(max(arc / 4, 2 * dt), 0.4 * gaps[k], 0.4 * gaps[k + 1])
    tau_r = split_times(rolled, tau0, half)
    flights = [j for j, name in enumerate(seq[1:-1]) if name.startswith("flight:")]
    if not flights:
        return tau_r
    problem = build_problem(rolled.scenario, reference, seq, substeps=substeps)
    ws = problem.system.workspace()  # the trials' one workspace: the robot loaded into the kernels once
    for j in flights:  # j: index of the lift-off in tau_r; the landing is j + 1
        k = rolled.corner_of_switch[j]
        best = (np.inf,)
        for before in (0.002, 0.005, 0.01, 0.015):
            for later in (0.002, 0.005, 0.01, 0.02, 0.03, 0.04):
                trial = tau_r.copy()
                trial[j] = tau0[k] - min(before, 0.8 * gaps[k])
                trial[j + 1] = tau0[k] + min(later, 0.8 * gaps[k + 1])
                d = delta.copy()
                d[j + 1] = initial_delta(reference, trial[j + 1:j + 2], window)[0]  # the landing's own jump
                try:
                    cost = problem.cost(problem.pack(trial, d), ws)
                except (FloatingPointError, ValueError):  # diverged, or times out of order
                    continue
                if cost < best[0]:
                    best = (cost, trial[j], trial[j + 1], d[j + 1])
        if np.isfinite(best[0]):
            tau_r[j], tau_r[j + 1], delta[j + 1] = best[1:]
    return tau_r


def _continuation(scenario, trace, tau0, delta0, widths, *, reference, **kwargs):
    """Fit at each smoothing width of ``widths`` in turn, each from the previous fit; returns the last fit's
    ``(tau, delta)`` (a stage that diverged passes its start on)."""

    if trace is None or reference is not None:
        raise LocalizationError("continuation re-smooths the trace: pass the trace, not a prepared reference")
    try:
        widths = [float(w) for w in widths]
    except (TypeError, ValueError):
        raise LocalizationError(f"continuation must be smoothing widths in samples, got {widths!r}") from None
    if not all(np.isfinite(w) and w > 0 for w in widths):
        raise LocalizationError(f"continuation widths must be numbers > 0 (samples), got {widths}")
    tau, delta = tau0, delta0
    for w in widths:
        sc = scenario.with_smoothing(w)
        res = localize(sc, trace, tau, delta, refine_on_stall=0, convex="kink", **kwargs)
        if res.trajectory is not None and np.all(np.isfinite(res.tau)) and np.all(np.isfinite(res.delta)):
            tau, delta = res.tau, res.delta
    return tau, delta


def _polish(problem: LocalizationProblem, p: np.ndarray, info: dict, substeps: int, options: dict):
    """Continue a stalled optimization on a grid of ``substeps`` RK4 steps per sample from where it stopped;
    the history runs on (its ``substeps`` entries tell the polishing iterations apart)."""
    import dataclasses

    fine = dataclasses.replace(problem, grid=refine_grid(np.asarray(problem.reference.samples.t, float), substeps),
                               x0=np.array(problem.initial_state(p), float))
    tau, delta = problem.split(p)
    p2, info2 = optimize(fine, tau, delta, **_follow_up_options(options))
    return fine, p2, _follow_up(info, info2, f"{info2['reason']} (after refining to {substeps} RK4 steps per "
                                             "sample on a stall)")


def _follow_up_options(options: dict) -> dict:
    """Options of a short follow-up run from where an optimization stopped (a polish or the x0-held finish):
    the fixed first-order phase is over, and it is a finish, not a second run (at most 20 iterations)."""
    opts = dict(options)
    if opts.get("steepest_descent_iterations") is not None:
        opts["steepest_descent_iterations"] = 0
    opts["max_iter"] = min(int(opts.get("max_iter", 60)), 20)
    return opts


def _follow_up(info: dict, info2: dict, reason: str) -> dict:
    """``info2`` of a follow-up run continuing ``info``'s history: the point where the first run stopped opens
    the follow-up's history (re-evaluated there), so the first history drops it."""
    n_first = len(info["history"]["cost"]) - 1
    hist = {k: info["history"][k][:n_first] + list(v) for k, v in info2["history"].items()}
    return {**info2, "history": hist, "iterations": info["iterations"] + info2["iterations"], "reason": reason}


def _hold_x0(problem: LocalizationProblem, p: np.ndarray, info: dict, options: dict):
    """Finish (tau, delta) with the initial state held at its fit, after a joint fit that did not converge.

    The fitted x0 has a direction of extreme sensitivity (seen at sigma = 0.1 rad: curvature 1e8 against
    1e-3 .. 1e4 for tau and delta, the joint gradient 1 .. 500 along it while J changed by 1e-6 relative per
    iteration for 40 iterations): Newton crawls there, yet with x0 held the impulse parameters converge in two
    or three iterations.  The result is then stationary in the paper's parameters (tau, delta) at that x0, and
    its reason says so; a failure of this stage keeps the joint fit's own outcome."""
    import dataclasses

    held = dataclasses.replace(problem, estimate_x0=False, x0=np.array(problem.initial_state(p), float))
    tau, delta = problem.split(p)
    try:
        p2, info2 = optimize(held, tau, delta, **_follow_up_options(options))
    except (LocalizationError, ValueError):
        return problem, p, info
    if not info2["converged"]:
        return problem, p, info
    reason = (f"{info2['reason']} in (tau, delta) with x0 held at its fit, after the joint fit with x0 stopped "
              f"({info['reason']}) at |DJ| = {info['history']['grad_norm'][-1]:.3g} along x0")
    return held, p2, _follow_up(info, info2, reason)


def _features(robot, problem: LocalizationProblem, traj: HybridTrajectory, tau: np.ndarray,
              cov: np.ndarray) -> list[Feature]:
    """One feature per corner: at an impulse time, or for a chamfered or flown-over corner
    (:mod:`featloc.model.rolling`) from both its switches (the edge is where the two faces' lines through the contact
    points at both meet, its time the crossing of the corner's bisector, its variance that of the switches' mean
    time)."""
    from featloc.model.rolling import is_roll

    modes, seq, nv = problem.system.modes, problem.sequence, robot.nv
    r = float(robot.tip_radius)
    feats = []
    k = 0
    while k < problem.K:
        if is_roll(seq[k + 1]) and k + 1 < problem.K:
            c_in = robot.tip_position(traj.x_minus[k][:nv])[[0, 2]]
            c_out = robot.tip_position(traj.x_minus[k + 1][:nv])[[0, 2]]
            pos = contact_point(c_in, modes[k].normal, modes[k + 2].normal, r, c_out)
            t, x = _bisector_crossing(robot, traj, tau[k], tau[k + 1], pos, modes[k].tangent + modes[k + 2].tangent)
            var = 0.25 * (cov[k, k] + 2 * cov[k, k + 1] + cov[k + 1, k + 1])
            sd, to, span = float(np.sqrt(var)) if var >= 0 else np.nan, seq[k + 2], 2
        else:
            t, x = float(tau[k]), np.concatenate((traj.x_minus[k][:nv], traj.x_plus[k][nv:]))
            pos = None
            sd, to, span = float(np.sqrt(cov[k, k])) if cov[k, k] >= 0 else np.nan, seq[k + 1], 1
        q = x[:nv].copy()
        tip = robot.tip_position(q)
        if pos is None:
            pos = contact_point(tip[[0, 2]], modes[k].normal, modes[k + 1].normal, r)
        v_tip = robot.tip_jacobian(q) @ x[nv:]
        feats.append(Feature(len(feats), t, sd, pos, np.abs(v_tip[[0, 2]]) * sd, tip, q, seq[k], to))
        k += span
    return feats


def _bisector_crossing(robot, traj: HybridTrajectory, t_in: float, t_out: float, corner: np.ndarray,
                       across: np.ndarray, n_points: int = 201) -> tuple[float, np.ndarray]:
    """(t, x(t)) where the tip centre crosses the line through ``corner`` normal to ``across`` (x, y, z),
    between ``t_in`` and ``t_out`` (the middle of the span when it does not cross)."""
    t = np.linspace(t_in, t_out, n_points)[1:-1]
    X = traj.states(t)
    m = np.asarray(across, float)[[0, 2]]
    data = robot.create_data()  # one Pinocchio Data for the whole scan
    g = np.array([(robot.tip_position(x[:robot.nv], data)[[0, 2]] - corner) @ m for x in X])
    j = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
    if j.size == 0:
        tc = 0.5 * (t_in + t_out)
    else:
        i = j[0]
        tc = float(t[i] - g[i] * (t[i + 1] - t[i]) / (g[i + 1] - g[i]))
    return tc, traj.states(np.array([tc]))[0]


def _result(scenario, problem: LocalizationProblem, p, tau0, delta0, info, elapsed,
            std_method: str = "hessian") -> LocalizationResult:
    tau, delta = problem.split(p)
    traj, res = info["trajectory"], info["adjoint"]
    t_samples = np.asarray(problem.reference.samples.t, float)
    n_meas = int(np.count_nonzero(problem.weights)) * t_samples.size
    dof = max(n_meas - p.size, 1)
    cost = traj.cost if traj is not None else np.nan
    s2 = 2.0 * cost / dof
    # Residuals of a smoothed trace are correlated over several samples: scale the variance by their
    # integrated autocorrelation time (1 for white residuals), the usual correction for correlated errors.
    tau_int = integrated_autocorrelation(traj, problem, t_samples) if traj is not None else 1.0
    std = np.full(p.size, np.nan)
    cov = np.full((p.size, p.size), np.nan)
    H = res.hess if res is not None else None
    if H is not None and H.size and np.all(np.isfinite(H)):
        lam = np.linalg.eigvalsh(0.5 * (H + H.T))
        if lam[0] > 0:
            cov = np.linalg.inv(H) * s2 * tau_int
            std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    gn = gradient_norm(res.grad) if res is not None else np.nan

    tau_std, delta_std = problem.split(std)  # an impulse held at zero has standard error 0
    result = LocalizationResult(problem.sequence, tau, delta, np.asarray(tau0), np.asarray(delta0), float(cost), gn,
                                int(info["iterations"]), bool(info["converged"]), info["reason"], info["history"],
                                [], tau_std, delta_std, float(s2), H, elapsed, traj,
                                residual_correlation_time=float(tau_int), x0=np.array(problem.initial_state(p)),
                                tau_std_hessian=tau_std, delta_std_hessian=delta_std,
                                std_method="hessian", std_note=_HESSIAN_NOTE, covariance=cov, problem=problem,
                                grad=None if res is None else np.array(res.grad),
                                smoothing=dict(getattr(problem.reference, "smoothing", {}) or {}))
    if std_method == "sandwich":
        nc = result.sandwich()
        if nc is not None:
            cov = nc.cov[:p.size, :p.size]
            result.tau_std, result.delta_std = problem.split(np.sqrt(np.maximum(np.diag(cov), 0.0)))
            result.covariance, result.std_method = cov, "sandwich"
            result.std_note = f"sandwich: {result.sandwich_note}"
        else:
            result.std_note = f"{_HESSIAN_NOTE} (the sandwich could not be computed: {result.sandwich_note})"
    result.features = _features(scenario.robot, problem, traj, tau, result.covariance) if traj is not None else []
    return result


_HESSIAN_NOTE = ("Hessian formula: sqrt(diag(H^-1 s^2 tau_int)), s^2 = 2 J / dof, tau_int the residuals' "
                 "correlation time")
