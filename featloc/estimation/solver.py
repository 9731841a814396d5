"""The impulsive hybrid optimizer (Sec. II-B-2): steepest descent, then Newton, Armijo, order-preserving.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from featloc.estimation.problem import LocalizationProblem
from featloc.estimation.reference import NOISE_FLOOR
from featloc.estimation.results import LocalizationError
from featloc.model.hybrid import check_times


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


AUTO_SWITCH = 1.0
"""``hessian_model="auto"`` switches from the Gauss-Newton Omega to the exact Hessian once the Newton step is
shorter than this many standard errors in every impulse time and impulse (benchmarks/localize.py (g)).  A fitted
initial state does not hold the switch back: Gauss-Newton approaches it linearly, and on the Section III ledge at
sigma = 0.05 it crawled there for six iterations at 1-4 of its standard errors after tau and delta had settled
(10 seeds: 105 -> 94 iterations, the same estimates)."""


def gradient_norm(g: np.ndarray) -> float:
    """``|g|``, or ``inf`` where it overflows (a fit running away): :func:`optimize` stops on a non-finite norm
    and says so, so numpy's overflow warning would only be noise on the user's terminal."""
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.linalg.norm(g))


def _newton_step(H: np.ndarray, g: np.ndarray, J: float, dof: int, eig_threshold: float,
                 eig_replacement: float | str) -> tuple[np.ndarray, bool, np.ndarray | None]:
    """``(z, positive_definite, standard errors)`` of the (modified) Newton step on ``H``; a Hessian sweep that
    overflowed gives no Newton step (NaN, not positive definite, no standard errors): steepest descent still
    works."""
    if not np.all(np.isfinite(H)):
        return np.full_like(g, np.nan), False, None
    Hs, pd = modified_hessian(H, eig_threshold, eig_replacement)
    z = -np.linalg.solve(Hs, g)
    return z, pd, (_standard_errors(Hs, J, dof) if np.all(np.isfinite(z)) else None)


def _standard_errors(Hs: np.ndarray, J: float, dof: int) -> np.ndarray | None:
    """``sqrt(diag(Hs^-1) s^2)``, ``s^2 = 2 J / dof``: the resolution of the data in each parameter (None when
    one is not positive)."""
    se = np.sqrt(np.maximum(np.diag(np.linalg.inv(Hs)), 0.0) * 2.0 * J / dof)
    return se if np.all(se > 0) else None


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


def optimize(problem: LocalizationProblem, tau0, delta0, *, tol: float = 1e-5, max_iter: int = 60,
             steepest_descent_iterations: int | None = None, armijo_c: float = 1e-4,
             eig_threshold: float = 1e-12, eig_replacement: float | str = "abs", max_backtracks: int = 40,
             max_tau_step: float | None = None, max_delta_step: float = 1.0, min_gap: float | None = None,
             stall_iterations: int = 3, stall_rtol: float = 1e-12, step_tol: float | None = 0.01,
             callback=None, backend: str | None = None) -> tuple[np.ndarray, dict]:
    """Steepest descent then Newton (Section II-B-2) from ``(tau0, delta0)``.

    ``steepest_descent_iterations=None`` chooses automatically at every iteration: the Newton step on the
    Hessian with non-positive eigenvalues replaced (Newton where the Hessian is positive definite, the paper's
    quasi-Newton otherwise) when its Armijo line search succeeds, else a steepest-descent step; where the
    Hessian is indefinite both are tried and the lower cost wins.  An integer reproduces the paper's fixed
    count (10 in Section III).  ``eig_replacement``: the value for replaced eigenvalues, a number (the paper
    uses 1) or ``"abs"`` (default: their magnitude, floored at ``eig_threshold`` times the largest, which
    keeps the step's scale right when tau and delta curvatures differ by orders of magnitude).
    ``backend``: what runs the simulations and sweeps (``"auto"``, ``"native"``, ``"python"``; None:
    ``FEATLOC_NATIVE``; :mod:`featloc.backend.select`).  ``step_tol``: also converged when the Hessian is
    positive definite and the Newton step would move every parameter by less than this fraction of its
    standard error (``sqrt(diag(H^-1) s^2)``, ``s^2 = 2 J / dof``): what is left to gain is far below what the
    data can resolve, while the gradient may sit above ``tol`` at its integration-error floor, where the line
    search would only backtrack (seen on noisy traces: 14-31 simulations per iteration there).  The line search
    also stops halving once the trial step is below ``step_tol`` standard errors in every parameter.  ``None``:
    the gradient test only, and ``max_backtracks`` halvings.  Returns ``(p, info)`` with the history and the
    last adjoint result.
    """
    t0, tf = float(problem.grid[0]), float(problem.grid[-1])
    K = problem.K
    if step_tol is not None and not (isinstance(step_tol, (int, float)) and np.isfinite(step_tol) and step_tol > 0):
        raise LocalizationError(f"step_tol must be a fraction of a standard error > 0, or None, got {step_tol!r}")
    tau0 = check_times(tau0, t0, tf, K)
    delta0 = np.asarray(delta0, float)
    if delta0.shape != (K, problem.m):
        raise LocalizationError(f"delta0 must have shape ({K}, {problem.m}) (one impulse of {problem.m} "
                                f"components per impulse time), got {delta0.shape}")
    if not np.all(np.isfinite(delta0)):
        raise LocalizationError("delta0 contains non-finite values")
    ws = problem.system.workspace(backend)  # one per call tree: it also keeps the first segment's flow
    # "auto": the Gauss-Newton Omega while the Newton step in tau or delta is more than AUTO_SWITCH standard
    # errors long, then the exact Hessian for the last Newton steps (and the standard errors at the result)
    auto = problem.hessian_model == "auto"
    if auto:
        problem = dataclasses.replace(problem, hessian_model="gauss-newton")
    p = problem.pack(tau0, delta0)
    dt_grid = float(np.min(np.diff(problem.grid)))
    margin = min_gap if min_gap is not None else 2.0 * dt_grid
    if max_tau_step is None:
        max_tau_step = 0.02 * (tf - t0)
    hist = {"cost": [], "grad_norm": [], "step": [], "method": [], "tau": [], "substeps": [], "hessian": []}
    n_samples = np.asarray(problem.reference.samples.t).size
    dof = max(int(np.count_nonzero(problem.weights)) * n_samples - p.size, 1)
    substeps = int(round((problem.grid.size - 1) / max(n_samples - 1, 1)))
    sd_alpha = np.inf
    converged, reason = False, f"maximum number of iterations ({max_iter}) reached"
    traj, res = None, None
    it = 0
    try:
        traj, res = problem.derivatives(p, hessian=True, ws=ws)
        for it in range(max_iter + 1):
            J, g = traj.cost, res.grad
            gn = gradient_norm(g)
            hist["cost"].append(J)
            hist["grad_norm"].append(gn)
            hist["tau"].append(p[:K].tolist())
            hist["substeps"].append(substeps)
            hist["hessian"].append(problem.hessian_model)  # the model of the step taken from here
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
            z_newton, pd, se = _newton_step(res.hess, g, J, dof, eig_threshold, eig_replacement)
            # (a fit of x0 alone, with no impulse, switches on x0's step)
            if auto and problem.hessian_model == "gauss-newton" and se is not None and pd and \
                    float(np.max((np.abs(z_newton) / se)[:problem.n_tau_delta or None])) < AUTO_SWITCH:
                problem = dataclasses.replace(problem, hessian_model="exact")
                traj, res = problem.derivatives(p, hessian=True, ws=ws, traj=traj)
                z_newton, pd, se = _newton_step(res.hess, g, J, dof, eig_threshold, eig_replacement)
                hist["hessian"][-1] = "exact"
            se = se if step_tol is not None else None
            if se is not None and pd:
                ratio = float(np.max(np.abs(z_newton) / se))
                if ratio < step_tol:
                    converged = True
                    reason = (f"Newton step below {step_tol:g} standard errors (at most {ratio:.2g} of one) at "
                              f"|DJ| = {gn:.3g}")
                    hist["step"].append(0.0)
                    hist["method"].append("converged")
                    break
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
                    if se is not None and np.all(alpha * np.abs(z) < step_tol * se):
                        break  # a trial step this small cannot matter: stop halving (seen: 80 simulations a failure)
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
        if auto and converged and problem.hessian_model == "gauss-newton":
            # converged before the switch: the standard errors at the result still come from the exact Hessian
            problem = dataclasses.replace(problem, hessian_model="exact")
            traj, res = problem.derivatives(p, hessian=True, ws=ws, traj=traj)
    except FloatingPointError as exc:
        reason = f"simulation diverged: {exc}" + (divergence_hint(problem) if it == 0 else "")
    if not converged:
        reason += _collapsed(p[:K], t0, tf, margin)
    return p, {"history": hist, "converged": converged, "reason": reason, "iterations": it,
               "trajectory": traj, "adjoint": res}


def divergence_hint(problem: LocalizationProblem) -> str:
    """Why the first simulation (from the initial guess) may have diverged, and which setting fixes it."""
    sm = getattr(problem.reference, "smoothing", {}) or {}
    noise, sigma_g = sm.get("noise_estimate", float("nan")), sm.get("sigma_G", 0.0)
    x0 = problem.reference(problem.grid[0])
    n = x0.size // 2
    speed = float(np.max(np.abs(x0[n:])))
    if noise >= NOISE_FLOOR and sigma_g < 1.0:
        return (f" at the initial guess.  Likely cause: the trace is noisy (noise estimated {noise:.2g} rad) but "
                f"smoothed by only {sigma_g:g} samples, so the reference's velocity is noise (|qdot_r(t0)| = "
                f"{speed:.3g} rad/s).  Fix: [measurement] smoothing_sigma = \"auto\" (the default) or a number of "
                "samples such as 5, or --smoothing auto")
    return (f" at the initial guess (|qdot_r(t0)| = {speed:.3g} rad/s).  Check tau0 and delta0 (the velocity "
            "impulses; omit delta0 to take the measured jumps), the [controller] gains, and [contact] "
            "friction_smoothing (>= 0.05 m/s for a light finger at 1 kHz)")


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
