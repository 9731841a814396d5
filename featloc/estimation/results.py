"""Results of a localization: plain dataclasses with the history needed for plots (like scipy's ``OptimizeResult``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from featloc.estimation.uncertainty import sandwich_at
from featloc.model.hybrid import HybridTrajectory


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
    #   "sandwich": the raw noise propagated through the filter and spline of the reference (estimation.uncertainty);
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
    problem: object | None = field(default=None, repr=False)  # the LocalizationProblem solved (for sandwich())
    grad: np.ndarray | None = field(default=None, repr=False)  # DJ at the result, ordered as x
    # how the trace was smoothed: {"setting": "auto" or samples, "noise_estimate": rad, "sigma_G": samples,
    # "times": "stamps" or "even grid fitted to the stamps" (estimation.reference.sample_times)}
    smoothing: dict = field(default_factory=dict)
    _noise: object = field(default=None, init=False, repr=False)

    # scipy.optimize.OptimizeResult's names, for readers who know them
    @property
    def x(self) -> np.ndarray:
        """The parameters: ``(tau_1..tau_K, delta_1, ..., delta_K)``, then ``x0`` when it was fitted."""
        parts = [np.asarray(self.tau, float).ravel(), np.asarray(self.delta, float).ravel()]
        if self.problem is not None and getattr(self.problem, "estimate_x0", False) and self.x0 is not None:
            parts.append(np.asarray(self.x0, float).ravel())
        return np.concatenate(parts)

    @property
    def fun(self) -> float:
        """J at the result (eq. 4): :attr:`cost`."""
        return self.cost

    @property
    def jac(self) -> np.ndarray | None:
        """DJ at the result, ordered as :attr:`x`."""
        return self.grad

    @property
    def hess(self) -> np.ndarray | None:
        """The Hessian at the result (Theorems 1-3), ordered as :attr:`x`: :attr:`hessian`."""
        return self.hessian

    @property
    def nit(self) -> int:
        """Iterations: :attr:`iterations`."""
        return self.iterations

    @property
    def success(self) -> bool:
        """Whether the optimizer converged: :attr:`converged`."""
        return self.converged

    @property
    def message(self) -> str:
        """Why it stopped: :attr:`reason`."""
        return self.reason

    def sandwich(self):
        """The sandwich covariance (:func:`featloc.estimation.uncertainty.sandwich_covariance`) at this result, computed
        once (about two simulations per parameter) and cached; fills ``tau_std_sandwich``,
        ``delta_std_sandwich``, ``noise_sigma`` and ``sandwich_note``.  Returns the
        :class:`featloc.estimation.uncertainty.NoiseCovariance`, or ``None`` when it cannot be computed (no raw trace,
        robust cost, a Hessian that is not positive definite, ...: ``sandwich_note`` says why).  It does not
        change ``tau_std``, which stays the method named by ``std_method``."""
        if self.tau_std_sandwich is not None:  # computed already (NaN when it could not be)
            return self._noise
        K, m = self.tau.size, self.delta.shape[1] if self.delta.ndim == 2 else 0
        nc, note = None, "no problem, trajectory or Hessian at the result"
        if self.problem is not None and self.trajectory is not None and self.hessian is not None:
            nc, note = sandwich_at(self.problem, self.problem.pack(self.tau, self.delta, self.x0), self.hessian)
        if nc is not None:  # an impulse held at zero (a friction change) has standard error 0
            self.tau_std_sandwich, self.delta_std_sandwich = self.problem.split(nc.std)
        else:
            self.tau_std_sandwich, self.delta_std_sandwich = np.full(K, np.nan), np.full((K, m), np.nan)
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
            "smoothing": {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in self.smoothing.items()},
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
