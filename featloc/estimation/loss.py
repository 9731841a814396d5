"""The running cost of localization, ``l(x, t) = sum_i Q_i rho_i(x_i - x_r,i(t))`` (paper eq. 4).

The paper's cost is quadratic, ``rho(e) = e^2 / 2``.  A trace with outliers (momentary contact loss, encoder
glitches) pulls a quadratic fit towards them; the robust option is the pseudo-Huber function

    rho_c(e) = c^2 (sqrt(1 + (e / c)^2) - 1)                         (quadratic for |e| << c, linear beyond)

with a threshold ``c_i`` per state component.  It is used instead of the classical Huber function because it is
C-infinity: the second-order adjoint (eq. 16) needs ``D1^2 l``, and Newton's quadratic convergence and the
finite-difference tests need it continuous.  ``D1 l = Q rho'(e)`` enters the first-order adjoint (eq. 6) and
``D1^2 l = diag(Q rho''(e))`` the second-order one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Loss:
    """Quadratic (``huber is None``) or pseudo-Huber running cost with diagonal weights ``Q``: a description."""

    weights: np.ndarray  # (nx,) Q
    huber: np.ndarray | None = None  # (nx,) thresholds c_i > 0 in the state's units

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, float)
        object.__setattr__(self, "weights", w)
        if self.huber is not None:
            c = np.asarray(self.huber, float)
            if c.shape != w.shape or not np.all(np.isfinite(c)) or np.any(c <= 0):
                raise ValueError(f"Huber thresholds must be {w.size} finite numbers > 0, got {c.tolist()}")
            object.__setattr__(self, "huber", c)

    @property
    def quadratic(self) -> bool:
        return self.huber is None

    def value(self, e: np.ndarray) -> np.ndarray:
        """``l`` for residuals ``e`` (..., nx) -> (...)."""
        if self.huber is None:
            return 0.5 * ((e * e) @ self.weights)
        c = self.huber
        return (c * c * (np.sqrt(1.0 + (e / c) ** 2) - 1.0)) @ self.weights

    def grad(self, e: np.ndarray) -> np.ndarray:
        """``D1 l = Q rho'(e)``, same shape as ``e``."""
        if self.huber is None:
            return self.weights * e
        return self.weights * e / np.sqrt(1.0 + (e / self.huber) ** 2)

    def curvature(self, e: np.ndarray) -> np.ndarray:
        """The diagonal of ``D1^2 l = Q rho''(e)``, same shape as ``e``."""
        if self.huber is None:
            return np.broadcast_to(self.weights, np.shape(e))
        return self.weights * (1.0 + (e / self.huber) ** 2) ** -1.5


def as_loss(weights) -> Loss:
    """A :class:`Loss` from a Loss, a weight vector (quadratic) or ``None`` (quadratic, weights set later)."""
    if isinstance(weights, Loss):
        return weights
    return Loss(np.asarray(weights, float))


def huber_thresholds(residuals: np.ndarray, weights: np.ndarray, scale: float = 1.345) -> np.ndarray:
    """Thresholds ``c_i = scale * sigma_i`` from a robust SD (1.4826 MAD) of each residual component.

    1.345 is the usual choice (95 % efficiency for Gaussian residuals).  Components with zero weight or zero
    spread get the largest threshold of the others (their loss does not matter or is quadratic anyway)."""
    r = np.asarray(residuals, float)
    med = np.median(r, axis=0)
    sigma = 1.4826 * np.median(np.abs(r - med), axis=0)
    ok = (np.asarray(weights) > 0) & (sigma > 0) & np.isfinite(sigma)
    if not np.any(ok):
        raise ValueError("cannot set Huber thresholds: the residuals have no spread")
    sigma = np.where(ok, sigma, np.max(sigma[ok]))
    return scale * sigma
