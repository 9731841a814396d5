"""Feature localization: least squares over impulse times tau and impulses delta (paper Section II-B).

The optimizer follows Section II-B-2: steepest descent first, then Newton's method on the Hessian of
Theorems 1-3, with eigenvalues of a non-positive-definite Hessian replaced (quasi-Newton), and an Armijo line
search that keeps the impulse times ordered and inside the open horizon.  The features are the tip positions
by forward kinematics at ``q(tau_k)`` (Section II).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .adjoints import AdjointResult, sensitivities
from .hybrid import HybridSystem, HybridTrajectory, check_times, simulate
from .loss import Loss, huber_thresholds


class LocalizationError(ValueError):
    """Bad optimizer input (initial guesses, options)."""


@dataclass(frozen=True)
class Feature:
    """A localized surface feature: the corner (or friction boundary) crossed at impulse time ``time``."""

    index: int
    time: float
    time_std: float
    position: np.ndarray  # (2,) [x, z] on the surface, m
    position_std: np.ndarray  # (2,) from tau's standard error and the tip velocity
    tip: np.ndarray  # (3,) tip-centre position at tau
    q: np.ndarray  # joint angles at tau
    from_mode: str
    to_mode: str

    def to_dict(self) -> dict:
        return {"index": self.index, "time": self.time, "time_std": self.time_std,
                "position": self.position.tolist(), "position_std": self.position_std.tolist(),
                "tip": self.tip.tolist(), "q": self.q.tolist(), "from": self.from_mode, "to": self.to_mode}


@dataclass
class LocalizationResult:
    """Outcome of :func:`localize`, in the spirit of scipy's ``OptimizeResult``."""

    sequence: tuple[str, ...]
    tau: np.ndarray
    delta: np.ndarray  # (K, m)
    tau0: np.ndarray
    delta0: np.ndarray
    cost: float
    grad_norm: float
    iterations: int
    converged: bool
    reason: str
    history: dict[str, list]
    features: list[Feature]
    tau_std: np.ndarray
    delta_std: np.ndarray
    residual_variance: float
    hessian: np.ndarray | None
    elapsed_s: float
    trajectory: HybridTrajectory | None = field(default=None, repr=False)
    residual_correlation_time: float = 1.0  # integrated autocorrelation time of the residuals, in samples
    x0: np.ndarray | None = None  # the initial state used (estimated when estimate_x0)
    # Standard errors by two methods; tau_std / delta_std (and the features' SDs) are the ones named by std_method:
    #   "hessian":  sqrt(diag(H^-1 s^2 tau_int)), the residual variance times their correlation time
    #   "sandwich": the raw noise propagated through the filter and spline of the reference (featloc.uncertainty);
    #               computed by localize(std="sandwich"), else on request by sandwich()
    tau_std_hessian: np.ndarray | None = None
    delta_std_hessian: np.ndarray | None = None
    tau_std_sandwich: np.ndarray | None = None  # None: not computed; NaN: not computable (sandwich_note says why)
    delta_std_sandwich: np.ndarray | None = None
    std_method: str = "hessian"
    std_note: str = ""
    sandwich_note: str = ""  # how the sandwich treated x0, or why it could not be computed
    noise_sigma: float = float("nan")  # raw noise SD estimated from the raw residuals (sandwich), rad
    covariance: np.ndarray | None = field(default=None, repr=False)  # of (tau, delta[, x0]) by std_method
    problem: LocalizationProblem | None = field(default=None, repr=False)  # the problem solved (for sandwich())
    _noise: object = field(default=None, init=False, repr=False)

    def sandwich(self):
        """The sandwich covariance (:func:`featloc.uncertainty.sandwich_covariance`) at this result, computed
        once (about two simulations per parameter) and cached; fills ``tau_std_sandwich``,
        ``delta_std_sandwich``, ``noise_sigma`` and ``sandwich_note``.  Returns the
        :class:`featloc.uncertainty.NoiseCovariance`, or ``None`` when it cannot be computed (no raw trace,
        robust cost, a Hessian that is not positive definite, ...: ``sandwich_note`` says why).  It does not
        change ``tau_std``, which stays the method named by ``std_method``."""
        if self.tau_std_sandwich is not None:  # computed already (NaN when it could not be)
            return self._noise
        K, m = self.tau.size, self.delta.shape[1] if self.delta.ndim == 2 else 0
        n_p = K * (1 + m)
        nc, note = None, "no problem, trajectory or Hessian at the result"
        if self.problem is not None and self.trajectory is not None and self.hessian is not None:
            nc, note = _sandwich(self.problem, self.problem.pack(self.tau, self.delta, self.x0), self.hessian)
        std = nc.std[:n_p] if nc is not None else np.full(n_p, np.nan)
        self.tau_std_sandwich, self.delta_std_sandwich = std[:K], std[K:].reshape(K, m)
        self.noise_sigma = math.sqrt(nc.sigma2) if nc is not None else math.nan
        self.sandwich_note = note
        self._noise = nc
        return nc

    def to_dict(self) -> dict:
        """JSON-ready summary (the trajectory itself is left out)."""
        return {
            "sequence": list(self.sequence), "tau": self.tau.tolist(), "delta": self.delta.tolist(),
            "tau0": self.tau0.tolist(), "delta0": self.delta0.tolist(),
            "tau_std": self.tau_std.tolist(), "delta_std": self.delta_std.tolist(),
            "features": [f.to_dict() for f in self.features], "cost": self.cost, "grad_norm": self.grad_norm,
            "iterations": self.iterations, "converged": self.converged, "reason": self.reason,
            "residual_variance": self.residual_variance,
            "x0": None if self.x0 is None else self.x0.tolist(),
            "residual_correlation_time": self.residual_correlation_time,
            "std_method": self.std_method, "std_note": self.std_note, "sandwich_note": self.sandwich_note,
            "tau_std_hessian": _listed(self.tau_std_hessian), "delta_std_hessian": _listed(self.delta_std_hessian),
            "tau_std_sandwich": _listed(self.tau_std_sandwich),
            "delta_std_sandwich": _listed(self.delta_std_sandwich),
            "noise_sigma": _finite_or_none(self.noise_sigma),
            "history": self.history, "elapsed_s": self.elapsed_s,
        }


def _listed(a) -> list | None:
    """``a.tolist()`` with non-finite entries as ``None`` (JSON has no NaN), ``None`` for ``None``."""
    if a is None:
        return None
    arr = np.asarray(a, float)
    return np.where(np.isfinite(arr), arr, None).tolist()


def _finite_or_none(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def refine_grid(t: np.ndarray, substeps: int) -> np.ndarray:
    """Split every sample interval into ``substeps`` equal RK4 steps."""
    if substeps <= 1:
        return np.asarray(t, float)
    frac = np.arange(substeps) / substeps
    inner = (t[:-1, None] + np.diff(t)[:, None] * frac[None, :]).ravel()
    return np.concatenate((inner, t[-1:]))


@dataclass(frozen=True, eq=False)
class LocalizationProblem:
    """The least-squares problem (eq. 4) for one mode sequence: immutable description."""

    system: HybridSystem
    reference: object  # x_r(t), vectorised, with .dot(t)
    grid: np.ndarray
    x0: np.ndarray
    weights: np.ndarray
    sequence: tuple[str, ...]
    estimate_x0: bool = False  # append x0 to the parameters (beyond the paper, which takes x0 = x_r(t0))
    huber: np.ndarray | None = None  # pseudo-Huber thresholds per state component (None: the paper's quadratic)

    @property
    def loss(self) -> Loss:
        """The running cost: quadratic with Q = diag(weights), or the robust pseudo-Huber (featloc.loss)."""
        return Loss(self.weights, self.huber)

    @property
    def K(self) -> int:
        return self.system.n_impulses

    @property
    def m(self) -> int:
        return self.system.impulse.m

    @property
    def n_params(self) -> int:
        return self.K * (1 + self.m) + (self.x0.size if self.estimate_x0 else 0)

    def pack(self, tau, delta, x0=None) -> np.ndarray:
        parts = [np.asarray(tau, float).ravel(), np.asarray(delta, float).ravel()]
        if self.estimate_x0:
            parts.append(np.asarray(self.x0 if x0 is None else x0, float).ravel())
        return np.concatenate(parts)

    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return p[:self.K], p[self.K:self.K * (1 + self.m)].reshape(self.K, self.m)

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        return p[self.K * (1 + self.m):] if self.estimate_x0 else self.x0

    def trajectory(self, p: np.ndarray, ws=None) -> HybridTrajectory:
        tau, delta = self.split(p)
        return simulate(self.system, self.initial_state(p), tau, delta, self.grid, self.reference, self.loss, ws)

    def cost(self, p: np.ndarray, ws=None) -> float:
        return self.trajectory(p, ws).cost

    def derivatives(self, p: np.ndarray, hessian: bool = True, ws=None,
                    traj: HybridTrajectory | None = None) -> tuple[HybridTrajectory, AdjointResult]:
        """The trajectory at ``p`` (``traj`` when the caller has just simulated it) and its adjoint result."""
        traj = self.trajectory(p, ws) if traj is None else traj
        with np.errstate(over="ignore", invalid="ignore"):  # an overflowing Hessian sweep is checked by optimize
            return traj, sensitivities(self.system, traj, self.reference, self.loss, hessian, ws,
                                       initial_state=self.estimate_x0)


def build_problem(scenario, reference, sequence=None, *, substeps: int = 1,
                  weights: np.ndarray | None = None, estimate_x0: bool = False) -> LocalizationProblem:
    """Assemble the hybrid system of ``scenario`` along ``sequence`` (default: the scenario's) on the
    reference's sample grid; ``x0 = x_r(t0)`` (the starting value when ``estimate_x0``)."""
    if sequence is None:
        if scenario.sequence is None:
            raise LocalizationError("the scenario gives no [features] sequence: pass sequence=... or run detection")
        sequence = scenario.sequence
    from .simulation import consistent_state, hybrid_system

    seq = tuple(sequence)
    try:
        system = hybrid_system(scenario, seq)
    except ValueError as exc:
        raise LocalizationError(str(exc)) from None
    grid = refine_grid(np.asarray(reference.samples.t, float), substeps)
    if weights is None:
        weights = np.asarray(reference.weights, float)
    x0 = np.asarray(reference(grid[0]), float).ravel()
    if estimate_x0:
        x0 = initial_state_guess(system, reference)
    else:
        # the tip is on the first segment at t0: a spline's velocity there has a normal component (its end is
        # its least reliable value) that would lift the model's tip off the data (seen 0.7 mm on the Omni)
        n = x0.size // 2
        x0 = consistent_state(system.modes[0], x0[:n], x0[n:])
    return LocalizationProblem(system, reference, grid, x0, np.asarray(weights, float), seq, estimate_x0)


def initial_state_guess(system: HybridSystem, reference, window: int = 15) -> np.ndarray:
    """x0 to start the fit from: q_r(t0), and the velocity as the least-squares slope of q_r over the first
    ``window`` samples projected onto the first segment's sliding constraint.  A spline's derivative at the
    first sample of a smoothed noisy trace is its least reliable value (seen 1.5 rad/s off at 0.025 rad)."""
    from .simulation import consistent_state

    t = np.asarray(reference.samples.t, float)[:window]
    n = reference.n
    q = np.asarray(reference(t), float)[:, :n]
    A = np.column_stack((np.ones_like(t), t - t[0]))
    coef = np.linalg.lstsq(A, q, rcond=None)[0]
    return consistent_state(system.modes[0], q[0], coef[1])


def modified_hessian(H: np.ndarray, threshold: float = 1e-12, replacement: float | str = 1.0):
    """Section II-B-2: eigenvalues close to zero or negative are replaced, ``H = P lambda* P^T``.

    ``replacement`` is the new value (the paper's 1) or ``"abs"`` for ``max(|lambda|, threshold * max|lambda|)``.
    Returns (H*, positive_definite) where the flag says no eigenvalue needed replacing."""
    lam, P = np.linalg.eigh(0.5 * (H + H.T))
    scale = max(np.max(np.abs(lam)), 1e-300)
    bad = lam <= threshold * scale
    if replacement == "abs":
        lam_star = np.where(bad, np.maximum(np.abs(lam), threshold * scale), lam)
    else:
        lam_star = np.where(bad, float(replacement), lam)
    return (P * lam_star) @ P.T, not bool(np.any(bad))


def _max_feasible_step(tau: np.ndarray, dtau: np.ndarray, t0: float, tf: float, margin: float) -> float:
    """Largest alpha keeping t0 + margin < tau_1 + alpha dtau_1 < ... < tf - margin (order preserved)."""
    alpha = np.inf
    bounds = np.concatenate(([t0 + margin], tau, [tf - margin]))
    moves = np.concatenate(([0.0], dtau, [0.0]))
    gaps = np.diff(bounds)
    closing = -np.diff(moves)  # rate at which each gap shrinks
    sel = closing > 0
    if np.any(sel):
        alpha = np.min((gaps[sel] - margin) / closing[sel])
    return max(float(alpha), 0.0)


def initial_delta(reference, tau0: np.ndarray, window: float) -> np.ndarray:
    """delta0 from the measured velocity jump across each tau0: qdot_r(tau+w) - qdot_r(tau-w)."""
    n = reference.n
    t0, tf = reference.t0, reference.tf
    hi = np.minimum(tau0 + window, tf)
    lo = np.maximum(tau0 - window, t0)
    return np.asarray(reference(hi))[..., n:].reshape(-1, n) - np.asarray(reference(lo))[..., n:].reshape(-1, n)


def optimize(problem: LocalizationProblem, tau0, delta0, *, tol: float = 1e-5, max_iter: int = 60,
             steepest_descent_iterations: int | None = None, armijo_c: float = 1e-4,
             eig_threshold: float = 1e-12, eig_replacement: float | str = "abs", max_backtracks: int = 40,
             max_tau_step: float | None = None, max_delta_step: float = 1.0, min_gap: float | None = None,
             stall_iterations: int = 3, stall_rtol: float = 1e-12, callback=None) -> tuple[np.ndarray, dict]:
    """Steepest descent then Newton (Section II-B-2) from ``(tau0, delta0)``.

    ``steepest_descent_iterations=None`` chooses automatically at every iteration: the Newton step on the
    Hessian with non-positive eigenvalues replaced (Newton where the Hessian is positive definite, the paper's
    quasi-Newton otherwise) when its Armijo line search succeeds, else a steepest-descent step; where the
    Hessian is indefinite both are tried and the lower cost wins.  An integer reproduces the paper's fixed
    count (10 in Section III).  ``eig_replacement``: the value for replaced eigenvalues, a number (the paper
    uses 1) or ``"abs"`` (default: their magnitude, floored at ``eig_threshold`` times the largest, which
    keeps the step's scale right when tau and delta curvatures differ by orders of magnitude).
    Returns ``(p, info)`` with the history and the last adjoint result.
    """
    t0, tf = float(problem.grid[0]), float(problem.grid[-1])
    K = problem.K
    tau0 = check_times(tau0, t0, tf, K)
    delta0 = np.asarray(delta0, float)
    if delta0.shape != (K, problem.m):
        raise LocalizationError(f"delta0 must have shape ({K}, {problem.m}) (one impulse of {problem.m} "
                                f"components per impulse time), got {delta0.shape}")
    if not np.all(np.isfinite(delta0)):
        raise LocalizationError("delta0 contains non-finite values")
    ws = problem.system.modes[0].workspace()
    p = problem.pack(tau0, delta0)
    dt_grid = float(np.min(np.diff(problem.grid)))
    margin = min_gap if min_gap is not None else 2.0 * dt_grid
    if max_tau_step is None:
        max_tau_step = 0.02 * (tf - t0)
    hist = {"cost": [], "grad_norm": [], "step": [], "method": [], "tau": [], "substeps": []}
    n_samples = np.asarray(problem.reference.samples.t).size
    substeps = int(round((problem.grid.size - 1) / max(n_samples - 1, 1)))
    sd_alpha = np.inf
    converged, reason = False, f"maximum number of iterations ({max_iter}) reached"
    traj, res = None, None
    it = 0
    try:
        traj, res = problem.derivatives(p, hessian=True, ws=ws)
        for it in range(max_iter + 1):
            J, g = traj.cost, res.grad
            gn = float(np.linalg.norm(g))
            hist["cost"].append(J)
            hist["grad_norm"].append(gn)
            hist["tau"].append(p[:K].tolist())
            hist["substeps"].append(substeps)
            if callback is not None:
                callback(it, p, J, gn)
            if not (np.isfinite(J) and np.isfinite(gn)):
                reason = "cost or gradient became non-finite"
                break
            if gn < tol:
                converged, reason = True, f"gradient norm {gn:.3g} < tol {tol:g}"
                hist["step"].append(0.0)
                hist["method"].append("converged")
                break
            if it == max_iter:
                hist["step"].append(0.0)
                hist["method"].append("stop")
                break
            costs = hist["cost"]
            if len(costs) > stall_iterations and \
                    costs[-stall_iterations - 1] - J <= stall_rtol * max(abs(J), 1e-300):
                # the last iterations changed J by a relative amount at the rounding level: the gradient cannot
                # get smaller at this integration step (its accuracy is O(h^4)); stop instead of crawling
                reason = (f"stalled: J changed by less than {stall_rtol:g} (relative) over {stall_iterations} "
                          f"iterations at |DJ| = {gn:.3g} > tol {tol:g}; " + (
                              "the adjoint gradient's accuracy is limited by the integration step (more substeps "
                              "make it finer)" if gn <= 100 * tol else
                              "far above the gradient's integration-error floor: J is nearly flat or constrained "
                              "along some direction of the parameters"))
                hist["step"].append(0.0)
                hist["method"].append("stalled")
                break
            if np.all(np.isfinite(res.hess)):
                Hs, pd = modified_hessian(res.hess, eig_threshold, eig_replacement)
                z_newton = -np.linalg.solve(Hs, g)
            else:  # a Hessian sweep that overflowed: no Newton step from it, steepest descent still works
                z_newton, pd = np.full_like(g, np.nan), False
            # automatic: the (modified) Newton step first, steepest descent when its line search fails
            use_newton = True if steepest_descent_iterations is None else it >= steepest_descent_iterations
            best = None  # (J_new, alpha, z, method, trajectory)
            for method in (("newton", "steepest") if use_newton else ("steepest",)):
                z = z_newton if method == "newton" else -g
                slope = float(g @ z)
                if not np.isfinite(slope) or slope >= 0:
                    continue
                a_max = _max_feasible_step(p[:K], z[:K], t0, tf, margin)
                if method == "newton":
                    alpha = 1.0
                    if not pd:
                        # a quasi-Newton step comes from a model that is not convex there: trust it no further
                        # in tau than a steepest-descent trial (seen: one such step moved tau_2 by 83 ms onto
                        # tau_1, a collapse the line search then cannot undo)
                        alpha = min(alpha, max_tau_step / max(np.max(np.abs(z[:K]), initial=0.0), 1e-300))
                else:
                    # steepest descent has no natural step length: cap the trial move of tau and delta
                    cap = max_tau_step / max(np.max(np.abs(z[:K]), initial=0.0), 1e-300)
                    cap = min(cap, max_delta_step / max(np.max(np.abs(z[K:]), initial=0.0), 1e-300))
                    alpha = min(sd_alpha, cap)
                alpha = min(alpha, 0.95 * a_max)
                for _ in range(max_backtracks):
                    try:
                        trial = problem.trajectory(p + alpha * z, ws)
                        Jn = trial.cost
                    except (FloatingPointError, ValueError):  # divergence, or times no longer valid
                        trial, Jn = None, np.inf
                    if np.isfinite(Jn) and Jn <= J + armijo_c * alpha * slope:
                        if method == "steepest":
                            sd_alpha = alpha * 4.0
                        if best is None or Jn < best[0]:
                            best = (Jn, alpha, z, method if (method == "steepest" or pd) else "quasi-newton",
                                    trial)
                        break
                    alpha *= 0.5
                if best is not None and (pd or not use_newton):
                    break  # a positive-definite Newton step is taken as is
            if best is None:
                reason = (f"line search found no decrease at |DJ| = {gn:.3g} (the adjoint gradient's accuracy "
                          "is limited by the integration step: more substeps make it finer)")
                hist["step"].append(0.0)
                hist["method"].append("failed")
                break
            _, alpha, z, method, trial = best
            hist["step"].append(float(alpha * np.linalg.norm(z)))
            hist["method"].append(method)
            p = p + alpha * z
            traj, res = problem.derivatives(p, hessian=True, ws=ws, traj=trial)  # the accepted trial's trajectory
    except FloatingPointError as exc:
        reason = f"simulation diverged: {exc}"
    if not converged:
        reason += _collapsed(p[:K], t0, tf, margin)
    return p, {"history": hist, "converged": converged, "reason": reason, "iterations": it,
               "trajectory": traj, "adjoint": res}


def _collapsed(tau: np.ndarray, t0: float, tf: float, margin: float) -> str:
    """Why a failed run stopped where it did when the line search's order constraint holds it there: impulse
    times pressed together (or against the horizon) at the minimum gap.  Empty when none is."""
    bounds = np.concatenate(([t0], tau, [tf]))
    tight = np.flatnonzero(np.diff(bounds) <= 1.5 * margin)
    if not tight.size:
        return ""
    k = int(tight[0])
    what = ("tau_1 and the start of the trace" if k == 0 else f"tau_{k} and the end of the trace" if k == tau.size
            else f"tau_{k} and tau_{k + 1}")
    return (f"; {what} are pressed together at the minimum gap ({margin * 1e3:.3g} ms): the data do not support "
            "the segment between them (a sequence with fewer features may fit)")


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


def localize(scenario, trace, tau0, delta0=None, *, reference=None, sequence=None, weights=None,
             substeps: int = 2, delta_window: float | None = None, estimate_x0: bool | None = None,
             loss: str = "squared", huber_scale: float = 1.345, refine_on_stall: int = 1,
             continuation=(), convex: str | None = None, std: str = "hessian", **options) -> LocalizationResult:
    """Localize the features of ``trace`` for the scenario's mode sequence from initial impulse times ``tau0``.

    ``delta0`` defaults to the measured velocity jump around each ``tau0``.  ``weights`` is the diagonal of Q
    over (q, qdot) (default from the scenario's measured joints).  ``estimate_x0`` also fits the initial
    state, starting from ``x_r(t0)``: the paper fixes ``x0 = x_r(t0)``, but a smoothed, splined noisy trace
    gives a poor velocity at its first sample, and the impulse times then absorb that error.  The default
    (``None``) fits x0 when the trace is smoothed (``[measurement] smoothing_sigma > 0``, i.e. noisy data), and
    keeps the paper's ``x0 = x_r(t0)`` otherwise, where fitting it only adds parameters whose adjoint gradient
    is limited by the integration error.

    ``loss="huber"`` replaces the paper's quadratic cost by the robust pseudo-Huber cost (:mod:`featloc.loss`)
    for traces with outliers (momentary contact loss, glitches): its thresholds are ``huber_scale`` robust SDs
    (1.4826 MAD) of each residual component at the initial guess.  Standard errors then still come from the
    Hessian of that cost and the residual variance, which is an approximation for a non-quadratic cost.

    ``refine_on_stall``: when the optimizer stalls (J no longer decreases while |DJ| > tol: the adjoint
    gradient has reached its O(h^4) integration-error floor) with |DJ| < 100 tol, continue from where it stopped
    with twice the RK4 steps per sample (at most 20 more iterations), up to this many times.  Other options go
    to :func:`optimize`.

    ``continuation``: Gaussian smoothing widths (samples, coarse to fine) to fit first, each from the previous
    fit, before the fit at the scenario's own smoothing (beyond the paper).  On very noisy traces the cost has
    local minima in tau near any start; a more smoothed trace has fewer (seen at sigma = 0.1 rad: from tau0 =
    (0.270, 0.350) the plain fit left tau_1 21-26 ms late, near its start, on 5 of 6 seeds, while
    ``continuation=(15,)`` gave -9.3 .. +10.0 ms on 5 of them and -20 ms on the sixth; tau_2 came out no
    better, 0 .. 21 ms off either way).  The result's history, tau0 and delta0 are the last fit's.

    ``std``: the standard errors reported as ``tau_std`` / ``delta_std`` (beyond the paper): ``"hessian"``,
    sqrt(diag(H^-1 s^2 tau_int)), or ``"sandwich"``, the raw noise propagated through the reference's filter
    and spline (:mod:`featloc.uncertainty`; about two simulations per parameter more, and closer to the Monte
    Carlo spread only with positions-only Q: ``docs/architecture.md``).  Either way ``result.sandwich()``
    computes the other on request.

    ``convex``: how a convex corner is crossed (:mod:`featloc.rolling`; beyond the paper), by default the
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
    from .measurement import scenario_reference

    start = time.perf_counter()
    if std not in ("hessian", "sandwich"):
        raise LocalizationError(f"std must be 'hessian' or 'sandwich', got {std!r}")
    convex = getattr(scenario, "convex", "kink") if convex is None else convex
    if convex != "kink":
        return _localize_convex(scenario, trace, tau0, delta0, convex, reference=reference, sequence=sequence,
                                weights=weights, substeps=substeps, delta_window=delta_window,
                                estimate_x0=estimate_x0, loss=loss, huber_scale=huber_scale,
                                refine_on_stall=refine_on_stall, continuation=continuation, std=std, **options)
    if continuation:
        tau0, delta0 = _continuation(scenario, trace, tau0, delta0, continuation, reference=reference,
                                     sequence=sequence, weights=weights, substeps=substeps,
                                     estimate_x0=estimate_x0, loss=loss, huber_scale=huber_scale, **options)
    if reference is None:
        reference = scenario_reference(scenario, trace)
    if estimate_x0 is None:
        estimate_x0 = scenario.measurement.smoothing_sigma > 0
    problem = build_problem(scenario, reference, sequence, substeps=substeps, weights=weights,
                            estimate_x0=estimate_x0)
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
        problem = _with_huber(problem, tau0, delta0, huber_scale)
    elif loss != "squared":
        raise LocalizationError(f"loss must be 'squared' or 'huber', got {loss!r}")
    p, info = optimize(problem, tau0, delta0, **options)
    tol = float(options.get("tol", 1e-5))
    for _ in range(int(refine_on_stall)):
        # only a stall near a stationary point is the integration-error floor (seen: |DJ| 2e-5 .. 1e-4 at 2
        # substeps); a stall far from one (impulses collapsing onto each other) is reported as it is
        if info["converged"] or not info["reason"].startswith("stalled") or \
                info["history"]["grad_norm"][-1] > 100 * tol:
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
    from .measurement import scenario_reference
    from .rolling import KINDS, with_rolls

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
                              kwargs.get("substeps", 2))
        try:
            return localize(rolled.scenario, trace, tau_r, delta_r, reference=reference,
                            sequence=rolled.sequence, delta_window=window, convex="kink", **kwargs)
        except LocalizationError:  # switches too close to start from (a failed kink fit's times)
            return None

    sigma_g = scenario.measurement.smoothing_sigma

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


def bic_terms(reference, smoothing_sigma: float) -> tuple[int, float, float]:
    """``(n_obs, n_eff, dt)`` of the BIC of fits to ``reference``: the measured scalar residuals, their effective
    number after a Gaussian smoothing of ``smoothing_sigma`` samples (``n_obs / (2 sqrt(pi) sigma_G)``), and the
    sample step."""
    t = np.asarray(reference.samples.t, float)
    n_obs = int(np.count_nonzero(reference.weights)) * t.size
    return n_obs, n_obs / max(1.0, 2.0 * math.sqrt(math.pi) * float(smoothing_sigma)), float(np.median(np.diff(t)))


def bic(cost: float, n_params: int, reference, smoothing_sigma: float) -> float:
    """``n_eff ln(RSS / n_obs) + p ln(n_eff)`` with ``RSS = 2 J / dt`` (see :func:`bic_terms`); +inf for a fit
    without a finite cost.  The model-order selection's criterion (docs/detection.md)."""
    n_obs, n_eff, dt = bic_terms(reference, smoothing_sigma)
    rss = 2.0 * cost / dt
    if not np.isfinite(rss):
        return math.inf
    return n_eff * math.log(max(rss, 1e-300) / n_obs) + n_params * math.log(n_eff)


def _convex_start(robot, rolled, reference, tau0, delta, speeds, gaps, dt, window, substeps) -> np.ndarray:
    """First guess of the expanded impulse times from one time per corner, ``tau0``: a chamfer's two kinks a
    quarter roll, ``r theta / (4 |u|)``, either side of it; a flight's lift-off 2 .. 15 ms before and landing
    2 .. 40 ms after it, the pair of least trajectory cost (a flight's length depends on the arm, not on the
    radius, and a kink fitted to a flight comes out late: seen +10 ms on the Omni).  ``delta``, the expanded
    first guess of the jumps, is updated in place with the chosen landing's measured jump."""
    from .rolling import split_times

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
                    cost = problem.cost(problem.pack(trial, d))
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
    import dataclasses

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
        sc = scenario.replace(measurement=dataclasses.replace(scenario.measurement, smoothing_sigma=w))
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


def _with_huber(problem: LocalizationProblem, tau0, delta0, scale: float) -> LocalizationProblem:
    """The problem with pseudo-Huber thresholds from the residuals of the initial guess at the samples."""
    import dataclasses

    if not (np.isfinite(scale) and scale > 0):
        raise LocalizationError(f"huber_scale must be a number > 0 (robust SDs), got {scale!r}")
    t = np.asarray(problem.reference.samples.t, float)
    try:
        traj = problem.trajectory(problem.pack(tau0, delta0))
    except FloatingPointError as exc:
        raise LocalizationError(f"the initial guess diverges, cannot set Huber thresholds: {exc}") from None
    residuals = traj.states(t) - np.asarray(problem.reference(t))
    try:
        c = huber_thresholds(residuals, problem.weights, scale)
    except ValueError as exc:
        raise LocalizationError(str(exc)) from None
    return dataclasses.replace(problem, huber=c)


def _features(robot, problem: LocalizationProblem, traj: HybridTrajectory, tau: np.ndarray,
              cov: np.ndarray) -> list[Feature]:
    """One feature per corner: at an impulse time, or for a chamfered or flown-over corner
    (:mod:`featloc.rolling`) from both its switches (the edge is where the two faces' lines through the contact
    points at both meet, its time the crossing of the corner's bisector, its variance that of the switches' mean
    time)."""
    from .rolling import is_roll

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
    g = np.array([(robot.tip_position(x[:robot.nv])[[0, 2]] - corner) @ m for x in X])
    j = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
    if j.size == 0:
        tc = 0.5 * (t_in + t_out)
    else:
        i = j[0]
        tc = float(t[i] - g[i] * (t[i + 1] - t[i]) / (g[i + 1] - g[i]))
    return tc, traj.states(np.array([tc]))[0]


def _integrated_autocorrelation(traj: HybridTrajectory, problem: LocalizationProblem, t: np.ndarray) -> float:
    """Mean integrated autocorrelation time ``1 + 2 sum_k rho_k`` of the weighted residuals at the samples,
    summed up to the first non-positive autocorrelation (a standard truncation for positive correlation)."""
    r = (traj.states(t) - np.asarray(problem.reference(t))) * np.sqrt(problem.weights)
    r = r[:, problem.weights > 0]
    r = r - r.mean(axis=0)
    times = []
    for col in r.T:
        var = col @ col
        if var <= 0:
            continue
        acf = np.correlate(col, col, mode="full")[col.size - 1:] / var
        cut = np.argmax(acf[1:] <= 0) + 1 if np.any(acf[1:] <= 0) else acf.size
        times.append(1.0 + 2.0 * acf[1:cut].sum())
    return float(np.mean(times)) if times else 1.0


def _result(scenario, problem: LocalizationProblem, p, tau0, delta0, info, elapsed,
            std_method: str = "hessian") -> LocalizationResult:
    K, m = problem.K, problem.m
    tau, delta = problem.split(p)
    traj, res = info["trajectory"], info["adjoint"]
    t_samples = np.asarray(problem.reference.samples.t, float)
    n_meas = int(np.count_nonzero(problem.weights)) * t_samples.size
    dof = max(n_meas - p.size, 1)
    cost = traj.cost if traj is not None else np.nan
    s2 = 2.0 * cost / dof
    # Residuals of a smoothed trace are correlated over several samples: scale the variance by their
    # integrated autocorrelation time (1 for white residuals), the usual correction for correlated errors.
    tau_int = _integrated_autocorrelation(traj, problem, t_samples) if traj is not None else 1.0
    std = np.full(p.size, np.nan)
    cov = np.full((p.size, p.size), np.nan)
    H = res.hess if res is not None else None
    if H is not None and H.size and np.all(np.isfinite(H)):
        lam = np.linalg.eigvalsh(0.5 * (H + H.T))
        if lam[0] > 0:
            cov = np.linalg.inv(H) * s2 * tau_int
            std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    gn = float(np.linalg.norm(res.grad)) if res is not None else np.nan

    def split(sd):
        return sd[:K], sd[K:K * (1 + m)].reshape(K, m)

    tau_std, delta_std = split(std)
    result = LocalizationResult(problem.sequence, tau, delta, np.asarray(tau0), np.asarray(delta0), float(cost), gn,
                                int(info["iterations"]), bool(info["converged"]), info["reason"], info["history"],
                                [], tau_std, delta_std, float(s2), H, elapsed, traj,
                                residual_correlation_time=float(tau_int), x0=np.array(problem.initial_state(p)),
                                tau_std_hessian=tau_std, delta_std_hessian=delta_std,
                                std_method="hessian", std_note=_HESSIAN_NOTE, covariance=cov, problem=problem)
    if std_method == "sandwich":
        nc = result.sandwich()
        if nc is not None:
            cov = nc.cov[:p.size, :p.size]
            result.tau_std, result.delta_std = split(np.sqrt(np.maximum(np.diag(cov), 0.0)))
            result.covariance, result.std_method = cov, "sandwich"
            result.std_note = f"sandwich: {result.sandwich_note}"
        else:
            result.std_note = f"{_HESSIAN_NOTE} (the sandwich could not be computed: {result.sandwich_note})"
    result.features = _features(scenario.robot, problem, traj, tau, result.covariance) if traj is not None else []
    return result


_HESSIAN_NOTE = ("Hessian formula: sqrt(diag(H^-1 s^2 tau_int)), s^2 = 2 J / dof, tau_int the residuals' "
                 "correlation time")


def _sandwich(problem: LocalizationProblem, p: np.ndarray, H):
    """``(NoiseCovariance or None, note)``: the sandwich covariance at ``p`` (:mod:`featloc.uncertainty`);
    the note says how x0 was treated, or why it could not be computed."""
    from .uncertainty import sandwich_covariance

    if not np.all(np.isfinite(p)):  # sandwich() calls this only with a Hessian
        return None, "non-finite parameters at the result"
    try:
        nc = sandwich_covariance(problem, p, H)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
        return None, str(exc)
    note = {"estimated": "over (tau, delta, x0), x0 fitted",
            "held": "over (tau, delta, x0): x0 was fitted, then held for the last (tau, delta) iterations",
            "reference": "over (tau, delta), with the noise of x0 = x_r(t0) propagated"}[nc.x0]
    return nc, note
