"""The relaxed hybrid optimal control problem of paper Section II-A (eqs. 1-2).

Every mode of the library (``scenario.modes``) is active at once with a weight, and free inputs on the
velocity states stand in for the impulses:

    xdot = V(t) + sum_i c_i(t) F_i(x, t),    c = (u_1, ..., u_{N-1}, 1 - sum u_i),   V = (0, v(t))      (2)
    J = int 1/2 (x - x_r)^T Q (x - x_r) + 1/2 (u - u_d)^T R_u (u - u_d) + 1/2 v^T R_v v dt               (1)

The default mode (``[features] default``) is put last, so that it carries the remainder weight
``1 - sum u_i`` and ``u_d = 0`` (the default mode's weight 1, all ``v`` 0, as in the paper's Section IV-A-1).

Discretization (discretize-then-optimize)
-----------------------------------------
Controls are piecewise constant on a control grid, the reference's sample grid taken every ``stride``
samples (default 1: one control per sample), each interval split into ``substeps`` equal steps (``relax``'s
default ``"auto"``: as few as keep the first rollout finite).  The state is integrated with Heun's method
(explicit trapezoid) on the same grid, ``x_{k+1} = Phi_k(x_k, u_k, v_k)`` (:meth:`RelaxedProblem.rollout`),
the cost (1) by the rectangle rule on the nodes, and the gradient is the *exact* discrete adjoint of that recursion
(:meth:`RelaxedProblem.gradient`), so that it agrees with finite differences of the computed J to round-off
(tests).

Solver
------
Two phases.  The mode weights are bounded to ``[0, 1]``: the relaxation needs no more (``c`` stays a convex
combination when N = 2) and it keeps the mixed vector field inside the explicit step's stability region (the
library's stiffest eigenvalue is ~ -1.6e3 1/s against the limit -2/h = -2e3 1/s at 1 kHz).  The impulse
inputs ``v`` are free.

1. *Warm start* (``max_passes`` passes, default 1): every mode's field and Jacobian are evaluated once along
   the reference ``x_r`` (the relaxed trajectory is meant to track it), and L-BFGS-B (limited-memory BFGS
   with bounds; Byrd, Lu, Nocedal & Zhu 1995) solves the problem with ``F_i(x) ~ F_i(xbar) + D1F_i(xbar)
   (x - xbar)`` (pure numpy); the new controls are rolled out exactly, halved back if the exact cost rose.
   Further passes re-linearize along that rollout.  This alone converges badly: the inner problem is
   ill-conditioned (L-BFGS-B needs thousands of iterations, and restarts its curvature memory each pass), so
   the passes used to stop at their caps with the exact cost still falling ~8 % per pass.
2. *Projected Gauss-Newton on the exact problem* (``max_iter`` iterations): at the current controls the
   exact rollout gives the fields and Jacobians, the dynamics are linearized along it,
   ``dx_{k+1} = M_k dx_k + B_k dw_k``, and the LQ problem with the exact quadratic cost (1) is solved by a
   backward Riccati sweep in O(K) (:meth:`RelaxedProblem.gauss_newton_step`).  The bounds are handled per
   step as in control-limited DDP (Tassa, Mansard & Todorov, ICRA 2014): a small box QP per step (projected
   Newton / active set, Bertsekas 1982), no feedback on a clamped weight, and the result clipped to the box.
   The step is accepted by backtracking (Armijo against the model's predicted decrease) on the exact cost;
   trial points roll out the fields only (about 4x cheaper than with Jacobians).  The Gauss-Newton model
   (Nocedal & Wright 2006, ch. 10.3) is accurate here because the residuals are small, so the iterations
   converge fast once the step is full (typically 1e-2 -> 1e-4 -> 1e-5 in the projected gradient).

Converged when the Gauss-Newton step from the current point predicts a relative decrease of J below ``tol``
(the squared Newton decrement in the Gauss-Newton metric, which vanishes exactly at a stationary point of the
bound-constrained problem), or when the exact projected gradient is at most ``gtol``.  The reported
``grad_norm`` is the infinity norm of the exact projected gradient in the scaled variables (see
:meth:`RelaxedProblem.split`).  An exact rollout with Jacobians costs ~0.07 ms per mode and Heun stage
(Pinocchio ``derivatives``), i.e. ~0.13 s for 380 steps and two modes; L-BFGS-B on the exact problem would
need hundreds of them.

Weights (defaults derived from the data's scale)
------------------------------------------------
``Q = q_weight * diag(w_j / s_j^2) / n_meas`` where ``s_j`` is the standard deviation over the trace of the
reference component ``j`` (floored), ``w_j`` the measured-state weights and ``n_meas`` their number: the tracking
term is ``q_weight`` times the mean squared error in units of the signal's own spread.  ``R_u = r_mode``
(dimensionless, per second, like the tracking term).  The impulse inputs are scaled by the size of a velocity
change spread over ``impulse_time``: ``R_v = r_impulse * diag(impulse_time^2 / s_{v,j}^2) / n``.  See
docs/detection.md for the defaults and how they were chosen.  Explicit ``Q`` and ``R`` override them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from featloc.backend.select import backend_of
from featloc.model.dynamics import JointPD, ModeDynamics
from featloc.model.grid import refine_grid


class RelaxationError(ValueError):
    """Bad relaxation input (modes, weights, options)."""


# Defaults of the data-scaled weights (see the module docstring and docs/detection.md).
DEFAULT_Q_WEIGHT = 2000.0
DEFAULT_R_MODE = 1.0
DEFAULT_R_IMPULSE = 1.0
DEFAULT_IMPULSE_TIME = 0.01  # s
DEFAULT_POSITION_WEIGHT = 0.01  # relative weight of the joint angles against the joint velocities in Q
SCALE_FLOOR = 1e-3  # relative floor of the per-component spread (fraction of the largest spread in its half)


@dataclass
class RelaxationResult:
    """The relaxed optimal controls and trajectory on the control grid.

    ``t`` (K+1,) grid nodes; controls are piecewise constant on ``[t_k, t_{k+1})``: ``weights`` (K, N) the mode
    weights ``c`` (columns in the order of ``modes``; they sum to 1), ``v`` (K, n) the velocity inputs (rad/s^2);
    ``x`` (K+1, nx) the relaxed trajectory; ``u`` (K, N-1) the free weights (all modes but the default, which is
    ``modes[-1]``).
    """

    modes: tuple[str, ...]
    default: str
    t: np.ndarray
    u: np.ndarray
    weights: np.ndarray
    v: np.ndarray
    x: np.ndarray
    cost: float
    tracking_cost: float
    grad_norm: float
    Q: np.ndarray
    R: np.ndarray
    passes: int
    evaluations: int
    field_evaluations: int
    converged: bool
    message: str
    elapsed_s: float
    history: dict[str, list] = field(default_factory=dict)
    separation: np.ndarray | None = None  # (K,) smallest Q-weighted distance between two modes' fields at x_k

    @property
    def t_controls(self) -> np.ndarray:
        """The start of each control interval (K,)."""
        return self.t[:-1]

    def weight_of(self, mode: str) -> np.ndarray:
        return self.weights[:, self.modes.index(mode)]

    def to_dict(self) -> dict:
        return {"modes": list(self.modes), "default": self.default, "t": self.t.tolist(),
                "weights": self.weights.tolist(), "v": self.v.tolist(), "cost": self.cost,
                "tracking_cost": self.tracking_cost, "grad_norm": self.grad_norm, "Q": np.diag(self.Q).tolist(),
                "R": np.diag(self.R).tolist(), "passes": self.passes, "evaluations": self.evaluations,
                "converged": self.converged, "message": self.message, "elapsed_s": self.elapsed_s}


@dataclass(frozen=True, eq=False)
class Linearization:
    """Every mode's field and Jacobian at the two Heun stages of each step: at ``X1[k]`` (time t_k) and at
    ``X2[k]`` (time t_{k+1}); arrays (K, N, nx) and (K, N, nx, nx)."""

    X1: np.ndarray
    F1: np.ndarray
    A1: np.ndarray
    X2: np.ndarray
    F2: np.ndarray
    A2: np.ndarray


@dataclass(frozen=True, eq=False)
class RelaxedProblem:
    """The discretized relaxed problem: description (modes, grid, reference samples, weights)."""

    modes: tuple[ModeDynamics, ...]  # default mode last
    names: tuple[str, ...]
    t: np.ndarray  # (K+1,) grid nodes
    xr: np.ndarray  # (K+1, nx) reference at the nodes
    x0: np.ndarray
    Q: np.ndarray  # (nx,) diagonal
    Ru: np.ndarray  # (N-1,) diagonal
    Rv: np.ndarray  # (n,) diagonal
    vscale: np.ndarray  # (n,) velocity spread of the data (scales the accumulated velocity inputs)

    @property
    def K(self) -> int:
        return self.t.size - 1

    @property
    def N(self) -> int:
        return len(self.modes)

    @property
    def n(self) -> int:
        return self.xr.shape[1] // 2

    @property
    def h(self) -> np.ndarray:
        return np.diff(self.t)

    @property
    def size(self) -> int:
        return self.K * (self.N - 1 + self.n)

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optimization variables -> controls (u (K, N-1), v (K, n)).

        ``z = (sqrt(R_u) u, y / s_v)`` where ``y_k = sum_{j<=k} h_j v_j`` is the *accumulated* velocity input (a
        velocity, scaled by the velocity spread ``s_v``): tracking is then nearly diagonal in ``y`` instead of a
        cumulative sum, which removes the K^2 ill-conditioning of the integrated input for L-BFGS."""
        K, N1 = self.K, self.N - 1
        zu = z[:K * N1].reshape(K, N1)
        y = z[K * N1:].reshape(K, self.n) * self.vscale
        v = np.diff(y, axis=0, prepend=0.0) / self.h[:, None]
        return zu / np.sqrt(self.Ru), v

    def join(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        y = np.cumsum(self.h[:, None] * v, axis=0) / self.vscale
        return np.concatenate(((u * np.sqrt(self.Ru)).ravel(), y.ravel()))

    def chain(self, gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
        """Gradient with respect to the controls -> gradient with respect to ``z`` (see :meth:`split`)."""
        gw = gv / self.h[:, None]
        gy = gw - np.concatenate((gw[1:], np.zeros((1, self.n))))
        return np.concatenate(((gu / np.sqrt(self.Ru)).ravel(), (gy * self.vscale).ravel()))

    def mix(self, u: np.ndarray) -> np.ndarray:
        """Mode weights c (K, N) from the free weights u (K, N-1)."""
        return np.column_stack((u, 1.0 - u.sum(axis=1)))

    def workspace(self, backend: str | None = None):
        """A dynamics workspace for this problem's modes (``backend``: :mod:`featloc.backend.select`)."""
        return self.modes[0].workspace(backend)

    def fields(self, X: np.ndarray, ws) -> tuple[np.ndarray, np.ndarray]:
        """Every mode's F (K+1, N, nx) and D1F (K+1, N, nx, nx) at the nodes ``X``."""
        point = backend_of(ws).point
        N, nx = self.N, self.xr.shape[1]
        F = np.empty((X.shape[0], N, nx))
        A = np.empty((X.shape[0], N, nx, nx))
        for k in range(X.shape[0]):
            for i, mode in enumerate(self.modes):
                F[k, i], A[k, i] = point(mode, X[k], self.t[k], ws)
        return F, A

    def linearization_along(self, X: np.ndarray, ws) -> Linearization:
        """Linearize every mode along the nodes ``X`` (both Heun stages use the node values: the first pass)."""
        F, A = self.fields(X, ws)
        return Linearization(X[:-1], F[:-1], A[:-1], X[1:], F[1:], A[1:])

    def rollout(self, u: np.ndarray, v: np.ndarray, ws=None, linearization: Linearization | None = None,
                derivatives: bool = True):
        """Heun rollout (explicit trapezoid, piecewise-constant controls).

        Exact fields (Pinocchio, along the rollout: at ``x_k`` and at the predictor ``xt_{k+1}``) unless a
        :class:`Linearization` is given (then the affine recursion of :meth:`linear_rollout`).  Returns
        ``(X (K+1, nx), Linearization of this rollout)``; with ``derivatives=False`` only the fields are
        evaluated (about 4x cheaper: for cost-only trial points) and the second item is ``None``."""
        if linearization is not None:
            return self.linear_rollout(u, v, linearization)
        if ws is None:
            raise ValueError("a rollout on the exact fields needs a workspace (RelaxedProblem.workspace())")
        if not derivatives:
            return self._states(u, v, ws), None
        K, N, n = self.K, self.N, self.n
        nx = 2 * n
        h, t = self.h, self.t
        c = self.mix(u)
        point = backend_of(ws).point
        X = np.empty((K + 1, nx))
        Xt = np.empty((K, nx))
        F1, A1 = np.empty((K, N, nx)), np.empty((K, N, nx, nx))
        F2, A2 = np.empty((K, N, nx)), np.empty((K, N, nx, nx))
        x = X[0] = self.x0
        for k in range(K):
            for i, mode in enumerate(self.modes):
                F1[k, i], A1[k, i] = point(mode, x, t[k], ws)
            f1 = c[k] @ F1[k]
            f1[n:] += v[k]
            xt = Xt[k] = x + h[k] * f1
            for i, mode in enumerate(self.modes):
                F2[k, i], A2[k, i] = point(mode, xt, t[k + 1], ws)
            f2 = c[k] @ F2[k]
            f2[n:] += v[k]
            x = x + 0.5 * h[k] * (f1 + f2)
            if not np.all(np.isfinite(x)):
                raise FloatingPointError(f"the relaxed trajectory diverged at t = {t[k + 1]:g} s")
            X[k + 1] = x
        return X, Linearization(X[:-1].copy(), F1, A1, Xt, F2, A2)

    def _states(self, u: np.ndarray, v: np.ndarray, ws) -> np.ndarray:
        """The exact Heun rollout's nodes only (fields, no Jacobians)."""
        K, n = self.K, self.n
        h, t = self.h, self.t
        c = self.mix(u)
        point = backend_of(ws).point
        X = np.empty((K + 1, 2 * n))
        x = X[0] = self.x0
        for k in range(K):
            f1 = sum(c[k, i] * point(mode, x, t[k], ws, False)[0] for i, mode in enumerate(self.modes))
            f1[n:] += v[k]
            xt = x + h[k] * f1
            f2 = sum(c[k, i] * point(mode, xt, t[k + 1], ws, False)[0] for i, mode in enumerate(self.modes))
            f2[n:] += v[k]
            x = x + 0.5 * h[k] * (f1 + f2)
            if not np.all(np.isfinite(x)):
                raise FloatingPointError(f"the relaxed trajectory diverged at t = {t[k + 1]:g} s")
            X[k + 1] = x
        return X

    def _step_maps(self, c: np.ndarray, lin: Linearization):
        """Mixed Jacobians of both stages and the step Jacobian ``M_k = dx_{k+1}/dx_k`` (K, nx, nx)."""
        h = self.h[:, None, None]
        A1 = np.einsum("ki,kiab->kab", c, lin.A1)
        A2 = np.einsum("ki,kiab->kab", c, lin.A2)
        eye = np.eye(A1.shape[1])
        M = eye + 0.5 * h * (A1 + A2 + h * (A2 @ A1))
        return A1, A2, M

    def linear_rollout(self, u: np.ndarray, v: np.ndarray, lin: Linearization):
        """Heun on the linearized fields ``F_i(x) = F_i(xbar) + D1F_i(xbar) (x - xbar)``: for fixed controls an
        affine recursion ``x_{k+1} = M_k x_k + d_k`` whose coefficients are computed for all steps at once."""
        K, n = self.K, self.n
        h = self.h[:, None]
        c = self.mix(u)
        A1, A2, M = self._step_maps(c, lin)
        b1 = np.einsum("ki,kia->ka", c, lin.F1) - np.einsum("kab,kb->ka", A1, lin.X1)
        b1[:, n:] += v
        b2 = np.einsum("ki,kia->ka", c, lin.F2) - np.einsum("kab,kb->ka", A2, lin.X2)
        b2[:, n:] += v
        d = 0.5 * h * (b1 + b2 + h * np.einsum("kab,kb->ka", A2, b1))
        X = np.empty((K + 1, 2 * n))
        x = X[0] = self.x0
        for k in range(K):
            x = X[k + 1] = M[k] @ x + d[k]
        if not np.all(np.isfinite(X)):
            raise FloatingPointError("the linearized relaxed trajectory diverged")
        Xk = X[:-1]
        Xt = Xk + h * (np.einsum("kab,kb->ka", A1, Xk) + b1)
        F1 = lin.F1 + np.einsum("kiab,kb->kia", lin.A1, Xk - lin.X1)
        F2 = lin.F2 + np.einsum("kiab,kb->kia", lin.A2, Xt - lin.X2)
        return X, Linearization(Xk, F1, lin.A1, Xt, F2, lin.A2)

    def cost_terms(self, X: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[float, float]:
        """(total J, tracking part) of the discretized eq. (1)."""
        h = self.h
        e = X[1:] - self.xr[1:]
        track = 0.5 * float(h @ (e * e @ self.Q))
        ctrl = 0.5 * float(h @ (u * u @ self.Ru + v * v @ self.Rv))
        return track + ctrl, track

    def gradient(self, X: np.ndarray, lin: Linearization, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Exact discrete adjoint gradient of the Heun recursion with respect to the scaled controls.

        ``lin`` holds the fields and Jacobians of the rollout that produced ``X`` (exact or linearized).  With
        ``A1 = sum c_i D1F_i(x_k)``, ``A2 = sum c_i D1F_i(xt_{k+1})``, the step Jacobian
        ``M_k = I + h/2 (A1 + A2 + h A2 A1)``, the adjoint ``p_K = h Q e_K``, ``p_k = h Q e_k + M_k^T p_{k+1}`` and
        ``a_k = A2^T p_{k+1}``: ``dJ/du_{k,i} = h/2 ((dF1_i + dF2_i) . p_{k+1} + h dF1_i . a_k)`` with
        ``dF_i = F_i - F_N``, and ``dJ/dv_k = h p_{k+1,v} + h^2/2 a_{k,v}`` (plus the penalty terms)."""
        K, n = self.K, self.n
        h = self.h
        c = self.mix(u)
        _, A2, M = self._step_maps(c, lin)
        W = h[:, None] * self.Q * (X[1:] - self.xr[1:])  # h_{k-1} Q e_k for k = 1..K
        P = np.empty((K, 2 * n))  # P[k] = p_{k+1}
        p = P[K - 1] = W[K - 1]
        for k in range(K - 1, 0, -1):
            p = P[k - 1] = W[k - 1] + M[k].T @ p
        a = np.einsum("kba,kb->ka", A2, P)
        dF1 = lin.F1[:, :-1, :] - lin.F1[:, -1:, :]  # (K, N-1, nx)
        dF2 = lin.F2[:, :-1, :] - lin.F2[:, -1:, :]
        hc = h[:, None]
        gu = 0.5 * hc * (np.einsum("kia,ka->ki", dF1 + dF2, P) + hc * np.einsum("kia,ka->ki", dF1, a))
        gv = hc * P[:, n:] + 0.5 * hc * hc * a[:, n:]
        gu += hc * self.Ru * u
        gv += hc * self.Rv * v
        return self.chain(gu, gv)

    def control_jacobians(self, u: np.ndarray, lin: Linearization) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians of one Heun step ``x_{k+1} = Phi_k(x_k, u_k, v_k)`` along ``lin``: ``M_k = dPhi/dx`` (K, nx, nx)
        and ``B_k = dPhi/d(u_k, v_k)`` (K, nx, N-1+n), ``B_u = h/2 (dF1 + dF2 + h A2 dF1)``,
        ``B_v = h E + h^2/2 A2 E`` (the same terms as :meth:`gradient`)."""
        n = self.n
        _, A2, M = self._step_maps(self.mix(u), lin)
        h = self.h[:, None, None]
        dF1 = np.swapaxes(lin.F1[:, :-1, :] - lin.F1[:, -1:, :], 1, 2)  # (K, nx, N-1)
        dF2 = np.swapaxes(lin.F2[:, :-1, :] - lin.F2[:, -1:, :], 1, 2)
        Bu = 0.5 * h * (dF1 + dF2 + h * (A2 @ dF1))
        Bv = 0.5 * h * h * A2[:, :, n:]
        Bv[:, n:, :] += h * np.eye(n)
        return M, np.concatenate((Bu, Bv), axis=2)

    def gauss_newton_step(self, X: np.ndarray, lin: Linearization, u: np.ndarray, v: np.ndarray):
        """The Gauss-Newton step of the exact discrete problem at the controls ``(u, v)`` (trajectory ``X``,
        fields and Jacobians ``lin``), with the mode weights kept in ``[0, 1]``.

        The dynamics are linearized along the rollout, ``dx_{k+1} = M_k dx_k + B_k dw_k``, and the quadratic
        cost (1) is kept: an LQ problem, solved by the backward Riccati recursion of the cost-to-go
        ``1/2 dx^T P_k dx + s_k^T dx`` (an O(K) sweep, the second-order counterpart of the adjoint).  The bounds
        are handled per step as in control-limited DDP (Tassa, Mansard & Todorov 2014): each step's small
        box QP in ``dw_k`` is solved by an active-set loop, a clamped weight gets no feedback, and the forward
        pass clips again.  Returns ``(du (K, N-1), dv (K, n), predicted change of J)`` (the LQ model's
        decrease, <= 0)."""
        K, n, nb = self.K, self.n, self.N - 1
        nx = 2 * n
        h, Q = self.h, self.Q
        M, B = self.control_jacobians(u, lin)
        R = np.concatenate((self.Ru, self.Rv))
        w = np.concatenate((u, v), axis=1)
        m = w.shape[1]
        e = X - self.xr
        P = h[K - 1] * np.diag(Q)
        s = h[K - 1] * Q * e[K]
        kff = np.empty((K, m))
        Kfb = np.zeros((K, m, nx))
        pred = 0.0
        for k in range(K - 1, -1, -1):
            Bk, Mk = B[k], M[k]
            PB = P @ Bk
            Quu = np.diag(h[k] * R) + Bk.T @ PB
            Qux = PB.T @ Mk
            Qu = h[k] * R * w[k] + Bk.T @ s
            d, free = _box_qp(Quu, Qu, w[k, :nb], nb)
            L = np.zeros((m, nx))
            if free.all():
                L = -np.linalg.solve(Quu, Qux)
            elif free.any():
                L[free] = -np.linalg.solve(Quu[np.ix_(free, free)], Qux[free])
            kff[k], Kfb[k] = d, L
            pred += d @ Qu + 0.5 * d @ Quu @ d
            LQ = L.T @ Quu
            P = Mk.T @ P @ Mk + LQ @ L + L.T @ Qux + Qux.T @ L
            s = Mk.T @ s + LQ @ d + L.T @ Qu + Qux.T @ d
            if k >= 1:
                P = P + h[k - 1] * np.diag(Q)
                s = s + h[k - 1] * Q * e[k]
            P = 0.5 * (P + P.T)
        dx = np.zeros(nx)
        dw = np.empty((K, m))
        for k in range(K):
            d = kff[k] + Kfb[k] @ dx
            d[:nb] = np.clip(w[k, :nb] + d[:nb], 0.0, 1.0) - w[k, :nb]
            dw[k] = d
            dx = M[k] @ dx + B[k] @ d
        return dw[:, :nb], dw[:, nb:], float(pred)

    def projected_gradient_norm(self, z: np.ndarray, g: np.ndarray) -> float:
        """Infinity norm of the projected gradient (the bound-constrained first-order condition)."""
        KN = self.K * (self.N - 1)
        ub = np.tile(np.sqrt(self.Ru), self.K)
        gp = g.copy()  # the accumulated-input part is unconstrained
        zu, gu = z[:KN], gp[:KN]
        gu[(zu <= 0.0) & (gu > 0)] = 0.0
        gu[(zu >= ub) & (gu < 0)] = 0.0
        return float(np.max(np.abs(gp))) if gp.size else 0.0


def _box_qp(H: np.ndarray, g: np.ndarray, u: np.ndarray, nb: int, max_iter: int = 20):
    """``min 1/2 d^T H d + g^T d`` subject to ``0 <= u + d[:nb] <= 1`` (``H`` positive definite, the other
    entries free): a primal active-set loop (projected Newton).  Returns ``(d, free mask)``."""
    m = g.size
    d = np.linalg.solve(H, -g)
    if nb == 0 or (np.all(u + d[:nb] >= 0.0) and np.all(u + d[:nb] <= 1.0)):
        return d, np.ones(m, bool)
    lo = np.zeros(m, bool)
    hi = np.zeros(m, bool)
    for _ in range(max_iter):
        ub = u + d[:nb]
        lo[:nb] |= ub < 0.0
        hi[:nb] |= ub > 1.0
        clamped = lo | hi
        free = ~clamped
        d = np.zeros(m)
        d[:nb] = np.where(hi[:nb], 1.0 - u, np.where(lo[:nb], -u, 0.0))
        if free.any():
            d[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, clamped)] @ d[clamped]))
        grad = g + H @ d  # multipliers of the clamped entries: release those pulled back inside
        release = (lo & (grad < 0.0)) | (hi & (grad > 0.0))
        ub = u + d[:nb]
        if not release.any() and np.all(ub >= -1e-12) and np.all(ub <= 1.0 + 1e-12):
            return d, free
        if release.any():
            j = np.flatnonzero(release)[np.argmax(np.abs(grad[release]))]  # one at a time
            lo[j] = hi[j] = False
    return d, ~(lo | hi)


def data_scales(xr: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per-component spread s_j of the reference (standard deviation over the trace), floored at
    ``SCALE_FLOOR`` times the largest spread of its half (positions / velocities) so that a joint that barely
    moves does not get an enormous weight."""
    n = xr.shape[1] // 2
    s = np.std(xr, axis=0)
    out = s.copy()
    for sl in (slice(0, n), slice(n, 2 * n)):
        ref = np.max(s[sl] * (weights[sl] > 0)) if np.any(weights[sl] > 0) else np.max(s[sl])
        out[sl] = np.maximum(s[sl], SCALE_FLOOR * max(ref, 1e-12))
    return out


def default_weights(xr: np.ndarray, state_weights: np.ndarray, n_free: int, *, q_weight: float = DEFAULT_Q_WEIGHT,
                    r_mode: float = DEFAULT_R_MODE, r_impulse: float = DEFAULT_R_IMPULSE,
                    impulse_time: float = DEFAULT_IMPULSE_TIME,
                    position_weight: float = DEFAULT_POSITION_WEIGHT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Q (nx,), R_u (n_free,), R_v (n,))`` diagonals derived from the data's scale (module docstring)."""
    n = xr.shape[1] // 2
    w = np.asarray(state_weights, float)
    s = data_scales(xr, w)
    n_meas = max(int(np.count_nonzero(w)), 1)
    Q = q_weight * w / s**2 / n_meas
    Q[:n] *= position_weight
    Ru = np.full(n_free, float(r_mode))
    Rv = r_impulse * impulse_time**2 / s[n:] ** 2 / n
    return Q, Ru, Rv


def mode_library(scenario, modes=None) -> tuple[tuple[str, ...], tuple[ModeDynamics, ...]]:
    """The library's mode names and dynamics, the default mode last (it carries 1 - sum u_i)."""
    names = tuple(scenario.modes) if modes is None else tuple(modes)
    for name in names:
        if name not in scenario.modes:
            raise RelaxationError(f"unknown mode {name!r}; modes: {list(scenario.modes)}")
    if len(set(names)) != len(names):
        raise RelaxationError(f"modes must be distinct, got {list(names)}")
    default = scenario.default
    if default not in names:
        raise RelaxationError(f"the default mode {default!r} must be in the library {list(names)}")
    names = tuple(m for m in names if m != default) + (default,)
    ctrl = JointPD.from_spec(scenario.controller)
    dyn = tuple(ModeDynamics.from_mode(scenario.robot, scenario.modes[m], ctrl, scenario.contact) for m in names)
    return names, dyn


def build_relaxed_problem(scenario, reference, *, modes=None, stride: int = 1, substeps: int = 1, Q=None,
                          R=None, **weight_options) -> RelaxedProblem:
    """Assemble the discretized problem on every ``stride``-th sample of ``reference``, each interval split into
    ``substeps`` Heun steps (the reference is a spline: it is evaluated at the inner nodes too).

    ``Q`` (nx,) or (nx, nx) diagonal and ``R`` (N-1+n,) or its diagonal matrix (mode weights first, then the
    velocity inputs) override the data-scaled defaults; ``weight_options`` go to :func:`default_weights`."""
    names, dyn = mode_library(scenario, modes)
    if len(names) < 1:
        raise RelaxationError("the mode library is empty")
    stride = int(stride)
    if stride < 1:
        raise RelaxationError(f"stride must be an integer >= 1, got {stride}")
    ts = np.asarray(reference.samples.t, float)
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise RelaxationError(f"substeps must be an integer >= 1 (or relax's 'auto'), got {substeps!r}")
    substeps = int(substeps)
    idx = np.arange(0, ts.size, stride)
    if idx[-1] != ts.size - 1:
        idx = np.append(idx, ts.size - 1)
    t = refine_grid(ts[idx], substeps)
    if t.size < 3:
        raise RelaxationError(f"the control grid has only {t.size} nodes; lower stride")
    xr = np.asarray(reference(t), float)
    n = reference.n
    nfree = len(names) - 1
    Qd, Ru, Rv = default_weights(xr, np.asarray(reference.weights, float), nfree, **weight_options)
    if Q is not None:
        Qd = _diag(Q, 2 * n, "Q")
    if R is not None:
        Rd = _diag(R, nfree + n, "R")
        Ru, Rv = Rd[:nfree], Rd[nfree:]
    if np.any(Ru <= 0) or np.any(Rv <= 0):
        raise RelaxationError("R must be positive definite (every diagonal entry > 0)")
    if np.any(Qd < 0) or not np.any(Qd > 0):
        raise RelaxationError("Q must be positive semi-definite and non-zero")
    vscale = data_scales(xr, np.asarray(reference.weights, float))[n:]
    return RelaxedProblem(dyn, names, t, xr, xr[0].copy(), Qd, Ru, Rv, vscale)


def _diag(M, size: int, what: str) -> np.ndarray:
    a = np.asarray(M, float)
    if a.ndim == 0:
        a = np.full(size, float(a))
    elif a.ndim == 2:
        if a.shape != (size, size) or np.any(a - np.diag(np.diag(a))):
            raise RelaxationError(f"{what} must be a diagonal ({size}, {size}) matrix")
        a = np.diag(a).copy()
    if a.shape != (size,) or not np.all(np.isfinite(a)):
        raise RelaxationError(f"{what} must have {size} finite diagonal entries, got shape {a.shape}")
    return a


MAX_AUTO_SUBSTEPS = 4
"""The finest Heun step ``relax(substeps="auto")`` tries: a quarter of the sample step."""


def _stable_problem(scenario, reference, substeps, **options) -> tuple[RelaxedProblem, object]:
    """The relaxed problem and a workspace for it, with ``substeps`` Heun steps per grid interval or, for
    ``"auto"``, the fewest (1, 2, 4) whose rollout at ``u = u_d, v = 0`` stays finite."""
    if substeps != "auto":
        prob = build_relaxed_problem(scenario, reference, substeps=substeps, **options)
        return prob, prob.workspace()
    k = 1
    while True:
        prob = build_relaxed_problem(scenario, reference, substeps=k, **options)
        ws = prob.workspace()
        try:
            prob.rollout(np.zeros((prob.K, prob.N - 1)), np.zeros((prob.K, prob.n)), ws, derivatives=False)
            return prob, ws
        except FloatingPointError as exc:
            if k >= MAX_AUTO_SUBSTEPS:
                raise RelaxationError(f"the relaxed trajectory diverges at u = u_d, v = 0 even with {k} Heun steps per "
                                      f"sample ({exc}); the relaxation cannot start from this trace") from exc
        k *= 2


def relax(scenario, trace=None, *, reference=None, modes=None, stride: int = 1, substeps: int | str = "auto",
          Q=None, R=None, max_passes: int = 1, inner_max_iter: int = 200, tol: float = 1e-6, inner_tol: float = 1e-9,
          max_iter: int = 50, gtol: float = 0.0, **weight_options) -> RelaxationResult:
    """Solve the relaxed problem (eqs. 1-2) for ``trace`` (or a prepared ``reference``).

    ``modes``: the library (default: all of ``scenario.modes``).  ``stride``: control/integration grid every
    ``stride`` samples.  ``substeps``: Heun steps per grid interval; ``"auto"`` (default): 1, doubled (up to
    :data:`MAX_AUTO_SUBSTEPS`) while the rollout at ``u = u_d, v = 0`` diverges, since explicit Heun is stable
    only for steps below about 2 / (the fastest mode's rate): a stiff controller sampled at 500 Hz (seen: a
    MuJoCo 3R arm, 2 ms steps) diverges where half the step does not.  ``Q``, ``R``: explicit weights
    (diagonals), otherwise derived from the data (``q_weight``, ``r_mode``, ``r_impulse``, ``impulse_time``; see
    :func:`default_weights`).

    Two phases (module docstring): ``max_passes`` sequential-linearization passes (L-BFGS-B on the linearized
    problem, at most ``inner_max_iter`` iterations, ``inner_tol`` its ``ftol``; 0: start from ``u = u_d``,
    ``v = 0``), then at most ``max_iter`` projected Gauss-Newton iterations on the exact problem.  Converged
    when the Gauss-Newton step from the current controls predicts a relative decrease of J below ``tol`` (the
    squared Newton decrement in the Gauss-Newton metric: zero exactly at a stationary point), or when the
    exact projected gradient (infinity norm, scaled variables; ``grad_norm``) is at most ``gtol``.
    """
    from featloc.estimation.reference import scenario_reference

    start = time.perf_counter()
    if reference is None:
        if trace is None:
            raise RelaxationError("give a trace or a reference")
        reference = scenario_reference(scenario, trace)
    for name, value in (("max_passes", max_passes), ("max_iter", max_iter)):
        if int(value) != value or value < 0:
            raise RelaxationError(f"{name} must be an integer >= 0, got {value}")
    if max_passes + max_iter < 1:
        raise RelaxationError("max_passes + max_iter must be >= 1")
    prob, ws = _stable_problem(scenario, reference, substeps, modes=modes, stride=stride, Q=Q, R=R,
                               **weight_options)
    K, N, n = prob.K, prob.N, prob.n
    bounds = [(0.0, float(np.sqrt(r))) for _ in range(K) for r in prob.Ru] + [(None, None)] * (K * n)
    hist: dict[str, list] = {"cost": [], "grad_norm": [], "inner_iterations": [], "step": [], "method": [],
                             "predicted": []}
    counts = {"eval": 0, "field": 0}

    def fun(zz, linearization):
        counts["eval"] += 1
        uu, vv = prob.split(zz)
        try:
            XX, ll = prob.rollout(uu, vv, linearization=linearization)
        except FloatingPointError:
            return np.inf, np.zeros_like(zz)
        return prob.cost_terms(XX, uu, vv)[0], prob.gradient(XX, ll, uu, vv)

    def exact(uu, vv, derivatives=True):
        counts["eval"] += 1
        counts["field"] += 2 * K * N
        try:
            XX, ll = prob.rollout(uu, vv, ws, derivatives=derivatives)
        except FloatingPointError:
            return (np.inf, np.inf), None
        return prob.cost_terms(XX, uu, vv), (uu, vv, XX, ll)

    def record(method, inner, step, predicted):
        u_, v_, X_, l_ = state
        g_ = prob.gradient(X_, l_, u_, v_)
        hist["cost"].append(J)
        hist["grad_norm"].append(prob.projected_gradient_norm(prob.join(u_, v_), g_))
        hist["inner_iterations"].append(inner)
        hist["step"].append(step)
        hist["method"].append(method)
        hist["predicted"].append(predicted)

    message, converged = "", False
    J, track, state = np.inf, np.inf, None
    # Phase 1: sequential linearization (first along the reference x_r itself: the relaxed trajectory is meant
    # to track it), L-BFGS-B on each linearized problem, exact rollout with backtracking
    z = prob.join(np.zeros((K, N - 1)), np.zeros((K, n)))  # u = u_d: the default mode only, no impulses
    if max_passes:
        lin = prob.linearization_along(prob.xr, ws)
        counts["field"] += (K + 1) * N
    for _ in range(int(max_passes)):
        sol = minimize(fun, z, args=(lin,), jac=True, method="L-BFGS-B", bounds=bounds,
                       options={"maxiter": inner_max_iter, "ftol": inner_tol, "gtol": 1e-12, "maxcor": 20})
        step = 1.0
        while True:
            zt = z + step * (sol.x - z)
            (Jt, track_t), st = exact(*prob.split(zt))
            if Jt <= J or step < 1e-3:
                break
            step *= 0.5
        if not np.isfinite(Jt) or Jt > J:
            message = "no decrease of the exact cost along the linearized solution"
            break
        z, J, track, state = zt, Jt, track_t, st
        lin = state[3]
        record("sequential linearization", int(sol.nit), step, np.nan)
    if state is None:
        (J, track), state = exact(*prob.split(z))
        if state is None:
            raise RelaxationError("the relaxed trajectory diverges at u = u_d, v = 0")
        record("initial", 0, 0.0, np.nan)
    # Phase 2: projected Gauss-Newton on the exact problem (one Riccati sweep per iteration, backtracking on
    # the exact cost)
    gn_iter = 0
    while True:
        if hist["grad_norm"][-1] <= gtol:
            converged, message = True, f"projected gradient {hist['grad_norm'][-1]:.2g} <= gtol {gtol:g}"
            break
        if gn_iter >= max_iter:
            message = f"maximum number of Gauss-Newton iterations ({max_iter}) reached"
            break
        gn_iter += 1
        u, v, X, lin = state
        try:
            with np.errstate(over="ignore", invalid="ignore"):  # checked just below
                du, dv, pred = prob.gauss_newton_step(X, lin, u, v)
            finite = math.isfinite(pred) and bool(np.all(np.isfinite(du)) and np.all(np.isfinite(dv)))
        except np.linalg.LinAlgError:
            finite = False
        if not finite:
            # the linearized relaxed dynamics grow so fast over the horizon that the cost-to-go overflows (seen:
            # 1e100 in the Riccati matrix, partial kinematics of a MuJoCo 3R finger): no step can be trusted
            message = "the Gauss-Newton step's Riccati sweep overflowed or became singular: stopped at the last iterate"
            break
        if -pred <= tol * J:
            converged, message = True, f"predicted relative decrease {-pred / J:.2g} < tol {tol:g}"
            break
        step, accepted = 1.0, None
        # the trial points need the Jacobians only if accepted: evaluate them with the first trial only when
        # the last full step was accepted (then this one usually is too), otherwise fields only (~4x cheaper)
        full_first = len(hist["step"]) > 1 and hist["step"][-1] == 1.0
        while step >= 1e-4:
            ut, vt = np.clip(u + step * du, 0.0, 1.0), v + step * dv
            (Jt, track_t), st = exact(ut, vt, derivatives=full_first and step == 1.0)
            if Jt <= J + 1e-4 * step * pred:  # sufficient decrease (Armijo) against the model's prediction
                accepted = (Jt, track_t, st)
                break
            step *= 0.5
        if accepted is None:
            message = "the Gauss-Newton line search found no decrease of the exact cost"
            break
        J, track, state = accepted
        if state[3] is None:
            (J, track), state = exact(ut, vt)
        record("gauss-newton", 0, step, pred)
    u, v, X, lin = state
    c = prob.mix(u)
    passes = len(hist["cost"])
    return RelaxationResult(prob.names, prob.names[-1], prob.t, u, c, v, X, float(J), float(track),
                            hist["grad_norm"][-1], np.diag(prob.Q), np.diag(np.concatenate((prob.Ru, prob.Rv))),
                            passes, counts["eval"], counts["field"], converged, message,
                            time.perf_counter() - start, hist, mode_separation(lin.F1, prob.Q))


def mode_separation(F: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``min_{i != j} |F_i - F_j|_Q`` per node (K,): how well the data can tell the modes apart there (small
    where, e.g., the contact force vanishes and every mode has the same free dynamics)."""
    N = F.shape[1]
    if N < 2:
        return np.full(F.shape[0], np.inf)
    d = [np.sqrt(((F[:, i] - F[:, j]) ** 2 * Q).sum(axis=1)) for i in range(N) for j in range(i + 1, N)]
    return np.min(d, axis=0)
