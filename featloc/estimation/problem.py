"""The least-squares problem of eq. (4) for one mode sequence: hybrid system, grid, reference, x0, Q.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from featloc.estimation.adjoints import HESSIAN_MODELS, AdjointResult, sensitivities
from featloc.estimation.loss import Loss, huber_thresholds
from featloc.estimation.results import LocalizationError
from featloc.model.grid import refine_grid
from featloc.model.hybrid import HybridSystem, HybridTrajectory, simulate
from featloc.model.scenario import is_friction_change

DEFAULT_SUBSTEPS = 1
"""RK4 steps per sample of the localization by default.  Measured (benchmarks/localize.py (f) and (g)): since
the step rule of :func:`featloc.estimation.solver.optimize`, one step converges as often as two (12/12 on the
sigma = 0.1 rad stress traces; 20/20 at sigma = 0.005 and 0.05) to the same times, at about half the cost; a
stall near a stationary point is still polished with twice the steps (``localize(refine_on_stall=...)``)."""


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
    # "exact" (Theorems 1-3), "gauss-newton" (Omega without psi . D1^2 f, estimation.adjoints) or "auto" (the
    # optimizer's choice, estimation.solver; a single evaluation of an "auto" problem is exact)
    hessian_model: str = "exact"
    # per transition, whether its velocity impulse is a parameter; False holds it at zero (a friction change: no
    # impact, the velocity is continuous).  None: every impulse is fitted (the paper)
    impulse_free: tuple[bool, ...] | None = None

    @property
    def loss(self) -> Loss:
        """The running cost: quadratic with Q = diag(weights), or the robust pseudo-Huber (featloc.estimation.loss)."""
        return Loss(self.weights, self.huber)

    @property
    def K(self) -> int:
        return self.system.n_impulses

    @property
    def m(self) -> int:
        return self.system.impulse.m

    @property
    def free_impulses(self) -> np.ndarray:
        """Indices of the transitions whose impulse is a parameter."""
        if self.impulse_free is None:
            return np.arange(self.K)
        return np.flatnonzero(np.asarray(self.impulse_free, bool))

    @property
    def n_tau_delta(self) -> int:
        """Parameters before x0: the K times and the free impulses' components."""
        return self.K + self.m * int(self.free_impulses.size)

    @property
    def n_params(self) -> int:
        return self.n_tau_delta + (self.x0.size if self.estimate_x0 else 0)

    @property
    def full_index(self) -> np.ndarray:
        """Where each parameter sits in the full vector (tau_1..K, delta_1..K, x0) of the adjoint sweeps."""
        K, m = self.K, self.m
        delta = (K + m * self.free_impulses[:, None] + np.arange(m)[None, :]).ravel()
        x0 = K + K * m + np.arange(self.x0.size if self.estimate_x0 else 0)
        return np.concatenate([np.arange(K), delta, x0]).astype(int)

    def pack(self, tau, delta, x0=None) -> np.ndarray:
        delta = np.asarray(delta, float).reshape(self.K, self.m)
        parts = [np.asarray(tau, float).ravel(), delta[self.free_impulses].ravel()]
        if self.estimate_x0:
            parts.append(np.asarray(self.x0 if x0 is None else x0, float).ravel())
        return np.concatenate(parts)

    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(tau, delta)``, the impulses held at zero included."""
        delta = np.zeros((self.K, self.m), dtype=np.result_type(p, float))
        delta[self.free_impulses] = p[self.K:self.n_tau_delta].reshape(-1, self.m)
        return p[:self.K], delta

    def initial_state(self, p: np.ndarray) -> np.ndarray:
        return p[self.n_tau_delta:] if self.estimate_x0 else self.x0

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
            res = sensitivities(self.system, traj, self.reference, self.loss, hessian, ws,
                                initial_state=self.estimate_x0,
                                hessian_model="exact" if self.hessian_model == "auto" else self.hessian_model)
        if self.impulse_free is not None and not all(self.impulse_free):
            i = self.full_index  # the sweeps are over every impulse: keep the parameters' rows
            res = dataclasses.replace(res, grad=res.grad[i], hess=None if res.hess is None else res.hess[np.ix_(i, i)])
        return traj, res


def build_problem(scenario, reference, sequence=None, *, substeps: int = 1,
                  weights: np.ndarray | None = None, estimate_x0: bool = False,
                  hessian_model: str = "exact") -> LocalizationProblem:
    """Assemble the hybrid system of ``scenario`` along ``sequence`` (default: the scenario's) on the
    reference's sample grid; ``x0 = x_r(t0)`` (the starting value when ``estimate_x0``).  ``hessian_model``:
    :func:`featloc.estimation.adjoints.sensitivities`."""
    if hessian_model not in (*HESSIAN_MODELS, "auto"):
        raise LocalizationError(f"hessian_model must be one of {(*HESSIAN_MODELS, 'auto')}, got {hessian_model!r}")
    if sequence is None:
        if scenario.sequence is None:
            raise LocalizationError("the scenario gives no [features] sequence: pass sequence=... or run detection")
        sequence = scenario.sequence
    from featloc.model.system import consistent_state, hybrid_system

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
    # a friction change is crossed without an impact: its impulse is no parameter (beyond the paper, which fits
    # one at every transition); the selections' BIC still charges it as a corner (featloc.detection.friction)
    free = tuple(not is_friction_change(scenario, a, b) for a, b in zip(seq[:-1], seq[1:], strict=True))
    return LocalizationProblem(system, reference, grid, x0, np.asarray(weights, float), seq, estimate_x0,
                               hessian_model=hessian_model,
                               impulse_free=None if all(free) or len(free) != system.n_impulses else free)


def initial_state_guess(system: HybridSystem, reference, window: int = 15) -> np.ndarray:
    """x0 to start the fit from: q_r(t0), and the velocity as the least-squares slope of q_r over the first
    ``window`` samples projected onto the first segment's sliding constraint.  A spline's derivative at the
    first sample of a smoothed noisy trace is its least reliable value (seen 1.5 rad/s off at 0.025 rad)."""
    from featloc.model.system import consistent_state

    t = np.asarray(reference.samples.t, float)[:window]
    n = reference.n
    q = np.asarray(reference(t), float)[:, :n]
    A = np.column_stack((np.ones_like(t), t - t[0]))
    coef = np.linalg.lstsq(A, q, rcond=None)[0]
    return consistent_state(system.modes[0], q[0], coef[1])


def initial_delta(reference, tau0: np.ndarray, window: float) -> np.ndarray:
    """delta0 from the measured velocity jump across each tau0: qdot_r(tau+w) - qdot_r(tau-w)."""
    n = reference.n
    t0, tf = reference.t0, reference.tf
    hi = np.minimum(tau0 + window, tf)
    lo = np.maximum(tau0 - window, t0)
    return np.asarray(reference(hi))[..., n:].reshape(-1, n) - np.asarray(reference(lo))[..., n:].reshape(-1, n)


def with_huber(problem: LocalizationProblem, tau0, delta0, scale: float) -> LocalizationProblem:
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
