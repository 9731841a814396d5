"""Standard errors of the localization from the measurement noise, propagated through the reference.

The least-squares cost (paper eq. 4) compares the model with a reference ``x_r`` that is not measured itself:
it is a Gaussian filter of the raw joint samples, splined, with ``qdot_r`` the spline's derivative
(:func:`featloc.estimation.reference.make_reference`).  ``x_r`` is therefore a *linear* function of the raw samples
``y`` (N samples x n joints), ``x_r(t) = S(t) y``, and white noise on ``y`` enters the cost strongly correlated
in time, with the velocity half a derivative of the noise.  The usual ``s^2 H^-1`` (times a scalar correlation
time) cannot describe that.

This module computes the linearized noise propagation ("sandwich", the M-estimator covariance of least
squares against a linearly filtered measurement).  At the optimum the gradient ``g(p, y) = dJ/dp`` vanishes;
linearizing in the noise ``eps`` of ``y``,

    p_hat - p*  ~  -H^-1 B eps,     B = d g / d y = d/dp (dJ/dy),     Cov(p) = sigma^2 H^-1 B B^T H^-1,

with ``H`` the Hessian of J (the adjoints' second-order sweep) and ``sigma^2`` the raw noise variance,
estimated from the raw residuals (raw measured q minus the model's q at the sample times, in measured
coordinates, over the measured joints; ``dof = N n_measured - n_params``).

``dJ/dy`` is, on the cost's quadrature (RK4 steps: Simpson weights ``h/6`` at the nodes and ``4h/6`` at the
step midpoints, where the adjoint sweep uses the cubic Hermite state), ``-sum_j w_j S(t_j)^T Q e_j`` with
``e_j = x(t_j) - x_r(t_j)``; :class:`ReferenceOperator` applies ``S^T`` without forming it, and ``B`` is the
Jacobian of that vector in ``p`` by central differences of the trajectory (two simulations per parameter).

When the initial state is taken from the reference (``x0 = x_r(t0)`` plus the plastic projection, the paper's
choice) it depends on the noise too: ``B`` then gains ``H_{p,x0} dx0/dy``.  When x0 was fitted (also when it
was fitted and then held for the final (tau, delta) iterations) the covariance is that of the joint
parameters (tau, delta, x0).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline
from scipy.ndimage import gaussian_filter1d

__all__ = [
    "ReferenceOperator",
    "NoiseCovariance",
    "UncertaintyError",
    "unavailable_reason",
    "quadrature",
    "reference_gradient",
    "raw_noise_variance",
    "sandwich_covariance",
    "sandwich_from",
    "gradient_noise_jacobian",
]


class UncertaintyError(ValueError):
    """The sandwich covariance cannot be computed for this problem (the message says why)."""


# --------------------------------------------------------------------------------------------------------
# The reference as a linear map of the raw samples
# --------------------------------------------------------------------------------------------------------


class ReferenceOperator:
    """``x_r(t) = S(t) y``: the reference of ``reference`` as a linear map of its raw samples ``y`` (N, n).

    Replicates :func:`featloc.estimation.reference.make_reference`: ``q_model = y C^T`` (``C = q_from_measured``), the
    Gaussian filter along time (``F``, scipy's ``mode="nearest"``, built by filtering an identity), the
    interpolating spline of the reference's degree (not-a-knot, ``make_interp_spline`` through an identity:
    its value and derivative basis ``b(t)``, ``b'(t)``).  Then ``q_r(t) = b(t) F y C^T`` and
    ``qdot_r(t) = b'(t) F y C^T``.  Raises :class:`UncertaintyError` for a reference without a
    recorded raw trace.
    """

    def __init__(self, reference) -> None:
        raw = getattr(reference, "raw", None)
        if raw is None:
            raise UncertaintyError("the reference records no raw trace (built directly from prepared samples, "
                                         "not by make_reference)")
        t = np.asarray(reference.samples.t, float)
        self.t = t
        self.N = t.size
        self.n = int(reference.n)
        self.y = np.asarray(raw.q, float)
        self.C = np.asarray(reference.q_from_measured, float)
        self.sigma_g = float(reference.smoothing_sigma)
        eye = np.eye(self.N)
        self.F = gaussian_filter1d(eye, self.sigma_g, axis=0, mode="nearest") if self.sigma_g > 0 else eye
        self.basis: BSpline = make_interp_spline(t, eye, k=int(reference.spline_degree), axis=0)
        self.dbasis: BSpline = self.basis.derivative()
        self._t0, self._tf = float(t[0]), float(t[-1])

    def _clip(self, t) -> np.ndarray:
        return np.clip(np.atleast_1d(np.asarray(t, float)), self._t0, self._tf)

    def rows(self, t) -> tuple[np.ndarray, np.ndarray]:
        """``(A_q, A_v)``, each (M, N): ``q_r(t) = A_q y C^T``, ``qdot_r(t) = A_v y C^T`` at the M times."""
        tc = self._clip(t)
        return self.basis(tc) @ self.F, self.dbasis(tc) @ self.F

    def apply(self, t, y: np.ndarray | None = None) -> np.ndarray:
        """``x_r(t)`` (M, 2n) from raw samples ``y`` (default: the recorded raw trace)."""
        y = self.y if y is None else np.asarray(y, float)
        Aq, Av = self.rows(t)
        return np.hstack((Aq @ y @ self.C.T, Av @ y @ self.C.T))

    def matrix(self, t) -> np.ndarray:
        """The dense ``S`` (M 2n, N n) with ``x_r(t).ravel() = S @ y.ravel()`` (for small problems and tests)."""
        Aq, Av = self.rows(t)
        M = Aq.shape[0]
        top = np.einsum("ms,ij->misj", Aq, self.C)
        bot = np.einsum("ms,ij->misj", Av, self.C)
        return np.concatenate((top, bot), axis=1).reshape(M * 2 * self.n, self.N * self.n)

    def transpose_apply(self, t, R: np.ndarray) -> np.ndarray:
        """``S^T R``: the gradient wrt ``y`` (N, n) of ``sum_j R_j . x_r(t_j)`` for ``R`` (M, 2n)."""
        tc = self._clip(t)
        R = np.asarray(R, float)
        n = self.n
        z = self.basis(tc).T @ R[:, :n] + self.dbasis(tc).T @ R[:, n:]
        return self.F.T @ z @ self.C


# --------------------------------------------------------------------------------------------------------
# The cost's quadrature and dJ/dy
# --------------------------------------------------------------------------------------------------------


def quadrature(traj) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, x, w)``: the times, states and weights of the cost's quadrature along ``traj`` (a
    :class:`featloc.model.hybrid.HybridTrajectory`): per RK4 step ``h/6`` at both nodes and ``4h/6`` at the
    midpoint (cubic Hermite state, as the adjoint sweep uses), segment by segment (an impulse time appears
    twice, with ``x(tau^-)`` and ``x(tau^+)``)."""
    ts, xs, ws = [], [], []
    for seg in traj.segments:
        h = seg.h
        w = np.zeros(seg.t.size)
        w[:-1] += h / 6.0
        w[1:] += h / 6.0
        ts += [seg.t, seg.t[:-1] + 0.5 * h]
        xs += [seg.x, seg.x_mid()]
        ws += [w, 4.0 * h / 6.0]
    return np.concatenate(ts), np.concatenate(xs), np.concatenate(ws)


def reference_gradient(op: ReferenceOperator, traj, weights: np.ndarray) -> np.ndarray:
    """``dJ/dy`` (N n,) at ``traj`` for the quadratic cost with ``Q = diag(weights)``:
    ``-sum_j w_j S(t_j)^T Q (x_j - x_r(t_j))`` on :func:`quadrature`'s nodes."""
    t, x, w = quadrature(traj)
    e = x - op.apply(t)
    return -op.transpose_apply(t, w[:, None] * (np.asarray(weights, float) * e)).ravel()


def _fd_steps(problem, p: np.ndarray) -> np.ndarray:
    """Central-difference steps per parameter: 1e-6 s for tau (well inside an RK4 step), 1e-5 (relative,
    at least absolute) for delta, 1e-7 rad and 1e-5 rad/s for x0's q and qdot."""
    K, nd = problem.K, problem.n_tau_delta
    steps = np.empty(p.size)
    steps[:K] = 1e-6
    steps[K:nd] = 1e-5 * np.maximum(1.0, np.abs(p[K:nd]))
    if p.size > nd:
        n = problem.x0.size // 2
        steps[nd:nd + n] = 1e-7
        steps[nd + n:] = 1e-5 * np.maximum(1.0, np.abs(p[nd + n:]))
    return steps


def gradient_noise_jacobian(problem, p: np.ndarray, op: ReferenceOperator | None = None,
                            steps: np.ndarray | None = None) -> np.ndarray:
    """``B = d/dp (dJ/dy)`` (n_p, N n) by central differences of :func:`reference_gradient` in ``p``."""
    op = op or ReferenceOperator(problem.reference)
    steps = _fd_steps(problem, p) if steps is None else np.broadcast_to(np.asarray(steps, float), p.shape)
    ws = problem.system.workspace()
    rows = []
    for i in range(p.size):
        e = np.zeros_like(p)
        e[i] = steps[i]
        gp = reference_gradient(op, problem.trajectory(p + e, ws), problem.weights)
        gm = reference_gradient(op, problem.trajectory(p - e, ws), problem.weights)
        rows.append((gp - gm) / (2.0 * steps[i]))
    return np.array(rows)


# --------------------------------------------------------------------------------------------------------
# Noise variance and the sandwich
# --------------------------------------------------------------------------------------------------------


def _measured_raw_columns(op: ReferenceOperator, weights: np.ndarray) -> np.ndarray:
    """Raw joints that feed a joint with a nonzero weight (on q or qdot)."""
    n = op.n
    w = np.asarray(weights, float)
    used = (w[:n] > 0) | (w[n:] > 0)
    return np.flatnonzero(np.abs(op.C[used]).sum(axis=0) > 0)


def raw_noise_variance(op: ReferenceOperator, traj, weights: np.ndarray, n_params: int) -> tuple[float, int]:
    """``(s^2, dof)``: the raw noise variance from the raw residuals (raw measured q minus the model's q at the
    sample times, mapped to measured coordinates) over the measured joints, ``dof = N n_measured - n_params``."""
    cols = _measured_raw_columns(op, weights)
    q_model = traj.states(op.t)[:, :op.n]
    q_meas = np.linalg.solve(op.C, q_model.T).T
    r = (op.y - q_meas)[:, cols]
    dof = max(r.size - int(n_params), 1)
    return float(np.sum(r * r) / dof), int(dof)


@dataclass(frozen=True)
class NoiseCovariance:
    """Result of :func:`sandwich_covariance`.

    ``cov`` (n_p, n_p) over the problem's parameters ``(tau, delta[, x0])`` (with x0 when it was fitted);
    ``sigma2`` the raw noise variance used, ``dof`` its degrees of freedom; ``x0`` how the initial state was
    treated: ``"estimated"`` (a parameter), ``"held"`` (fitted, then held: the joint covariance) or
    ``"reference"`` (taken from ``x_r(t0)``: its noise dependence included); ``jacobian`` the matrix ``B``
    (n_p, N n) of the joint parametrization."""

    cov: np.ndarray
    sigma2: float
    dof: int
    x0: str
    jacobian: np.ndarray

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))


def sandwich_from(H: np.ndarray, B: np.ndarray, sigma2: float) -> np.ndarray:
    """``sigma^2 H^-1 B B^T H^-1`` (symmetrized) for a positive definite ``H`` (n_p, n_p) and ``B`` (n_p, N):
    the covariance of ``-H^-1 B eps`` for ``eps ~ N(0, sigma^2 I)``.  Raises :class:`UncertaintyError` when
    ``H`` or ``B`` is not finite or ``H`` not positive definite."""
    H = np.asarray(H, float)
    B = np.asarray(B, float)
    if not np.all(np.isfinite(H)) or not np.all(np.isfinite(B)):
        raise UncertaintyError("the Hessian or the noise Jacobian is not finite")
    Hs = 0.5 * (H + H.T)
    if np.linalg.eigvalsh(Hs)[0] <= 0:
        raise UncertaintyError("the Hessian is not positive definite at the result")
    G = np.linalg.solve(Hs, B)
    cov = float(sigma2) * (G @ G.T)
    return 0.5 * (cov + cov.T)


def unavailable_reason(problem) -> str | None:
    """Why the sandwich cannot be computed for ``problem`` (``None`` when it can)."""
    if getattr(problem.reference, "raw", None) is None:
        return "the reference records no raw trace (built directly, not by make_reference)"
    if problem.huber is not None:
        return "the robust (pseudo-Huber) cost: only the quadratic cost is propagated"
    return None


def _onto_first_segment(problem, x: np.ndarray) -> np.ndarray:
    """``x`` with its velocity projected onto the first segment, as :func:`featloc.estimation.problem.build_problem`
    makes ``x0`` from ``x_r(t0)`` (no fit)."""
    from featloc.model.system import consistent_state

    n = x.size // 2
    return consistent_state(problem.system.modes[0], x[:n], x[n:])


def _reference_x0(problem) -> np.ndarray:
    """The initial state :func:`featloc.estimation.problem.build_problem` takes from the reference (no fit)."""
    return _onto_first_segment(problem, np.asarray(problem.reference(problem.grid[0]), float).ravel())


def _x0_map_jacobian(problem, xr0: np.ndarray, step: float = 1e-7) -> np.ndarray:
    """Jacobian of ``x_r(t0) -> x0`` (:func:`_onto_first_segment`) by central differences."""
    cols = []
    for i in range(xr0.size):
        e = np.zeros_like(xr0)
        e[i] = step
        cols.append((_onto_first_segment(problem, xr0 + e) - _onto_first_segment(problem, xr0 - e)) / (2 * step))
    return np.array(cols).T


def sandwich_covariance(problem, p: np.ndarray, hessian: np.ndarray | None = None, *,
                        x0_source: str | None = None, sigma2: float | None = None) -> NoiseCovariance:
    """The linearized noise-propagation covariance ``sigma^2 H^-1 B B^T H^-1`` of ``p`` (see the module).

    ``problem``: a :class:`featloc.estimation.localization.LocalizationProblem` with a quadratic cost and a reference
    from :func:`featloc.estimation.reference.make_reference`; ``p`` its parameters at the optimum; ``hessian``: the
    adjoint Hessian of J at ``p`` (recomputed when ``None`` or when the joint x0 parametrization is needed).
    ``x0_source``: ``"estimated"``, ``"held"`` or ``"reference"`` (default: estimated when the problem
    estimates x0, reference when its x0 is the reference's, held otherwise).  ``sigma2``: the raw noise
    variance (default: estimated from the raw residuals).  The returned ``cov`` is over the problem's own
    parameters, except for ``"held"``, where it is over ``(tau, delta, x0)``.
    Raises :class:`UncertaintyError` when it cannot be computed (no raw trace, robust cost, a Hessian
    that is not positive definite, a diverging simulation)."""
    why = unavailable_reason(problem)
    if why is not None:
        raise UncertaintyError(why)
    op = ReferenceOperator(problem.reference)
    p = np.asarray(p, float)
    if x0_source is None:
        if problem.estimate_x0:
            x0_source = "estimated"
        else:
            x0_source = "reference" if np.allclose(problem.x0, _reference_x0(problem), rtol=1e-12, atol=1e-12) \
                else "held"
    if x0_source not in ("estimated", "held", "reference"):
        raise ValueError(f"x0_source must be 'estimated', 'held' or 'reference', got {x0_source!r}")
    n_own = p.size
    if x0_source == "estimated":
        joint, pj = problem, p
    else:
        joint = dataclasses.replace(problem, estimate_x0=True, x0=np.array(problem.initial_state(p), float))
        tau, delta = problem.split(p)
        pj = joint.pack(tau, delta, joint.x0)
        hessian = None
    try:
        if hessian is None:
            hessian = joint.derivatives(pj, hessian=True)[1].hess
        traj = joint.trajectory(pj)
        B = gradient_noise_jacobian(joint, pj, op)
    except FloatingPointError as exc:
        raise UncertaintyError(f"a simulation diverged: {exc}") from None
    H = np.asarray(hessian, float)
    if x0_source == "reference":
        # x0 = c(x_r(t0)) depends on y: dg/dy gains H[p, x0] dc/dx dx_r(t0)/dy, and only p = (tau, delta) is fitted
        t0 = np.array([joint.grid[0]])
        Sx0 = op.matrix(t0)  # (2n, N n)
        Dc = _x0_map_jacobian(joint, op.apply(t0)[0])
        B = B[:n_own] + H[:n_own, n_own:] @ Dc @ Sx0
        H = H[:n_own, :n_own]
    n_params = B.shape[0]
    if sigma2 is None:
        sigma2, dof = raw_noise_variance(op, traj, joint.weights, n_params)
    else:
        dof = max(int(np.size(op.y)) - n_params, 1)
    return NoiseCovariance(sandwich_from(H, B, sigma2), float(sigma2), int(dof), x0_source, B)


def sandwich_at(problem, p: np.ndarray, H):
    """``(NoiseCovariance or None, note)``: the sandwich covariance at ``p`` ;
    the note says how x0 was treated, or why it could not be computed."""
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
