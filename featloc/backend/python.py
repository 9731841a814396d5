"""The Python backend: the reference implementation of the hot path, on :mod:`featloc.model.dynamics`.

Every algorithm that integrates (the hybrid simulation, the linearization along a trajectory, the backward
psi/Omega sweep, the state transitions) calls one :class:`featloc.backend.base.Backend`; this is the one that
runs anywhere, with any :class:`~featloc.model.dynamics.ModeDynamics` subclass and any loss.  The native
backend (:mod:`featloc.backend.native`) ports it formula by formula and is held to it by ``tests/test_native.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PythonBackend", "PYTHON"]


def _at(T: np.ndarray | None, k: int) -> np.ndarray | None:
    """``T[k]``, or None for the Gauss-Newton Omega (no D1^2 f)."""
    return None if T is None else T[k]


class PythonBackend:
    """RK4 segments, linearizations and adjoint sweeps with the modes' Python vector fields."""

    name = "python"

    def concurrency(self) -> int:
        """1: the Python path holds the GIL, so threads would only take turns."""
        return 1

    def point(self, mode, x: np.ndarray, t: float, ws, derivatives: bool = True):
        """``(f, A)`` at one state: the vector field and, when ``derivatives``, D1f (else None)."""
        if not derivatives:
            return mode.f(x, t, ws), None
        f, A, _ = mode.derivatives(x, t, ws)
        return f, A

    def segment(self, mode, i: int, nodes: np.ndarray, x: np.ndarray, ws, xr_nodes=None, xr_mid=None, loss=None,
                step_costs: np.ndarray | None = None):
        """RK4 through segment ``i`` of ``mode`` on ``nodes`` from ``x``: ``(X, F, J)``.

        With a reference (``xr_nodes``, ``xr_mid``, ``loss``) J is the cost's RK4 quadrature (eq. 4) and
        ``step_costs`` (m - 1,) receives each step's share, in the order J sums them; without, J = 0.  Raises
        FloatingPointError when the trajectory diverged."""
        m, nx = nodes.size, x.size
        h = np.diff(nodes)
        Q = loss.weights if (loss is not None and loss.quadratic) else None  # inline: 4 evaluations a step
        X = np.empty((m, nx))
        F = np.empty((m, nx))
        X[0] = x
        J = 0.0
        with np.errstate(over="ignore", invalid="ignore"):  # divergence is detected and reported below
            for k in range(m - 1):
                hk, tk = h[k], nodes[k]
                k1 = mode.f(x, tk, ws)
                x2 = x + 0.5 * hk * k1
                k2 = mode.f(x2, tk + 0.5 * hk, ws)
                x3 = x + 0.5 * hk * k2
                k3 = mode.f(x3, tk + 0.5 * hk, ws)
                x4 = x + hk * k3
                k4 = mode.f(x4, tk + hk, ws)
                if xr_nodes is not None:
                    e1, e2, e3, e4 = x - xr_nodes[k], x2 - xr_mid[k], x3 - xr_mid[k], x4 - xr_nodes[k + 1]
                    if Q is not None:
                        c = hk / 12.0 * (Q @ (e1 * e1) + 2 * Q @ (e2 * e2) + 2 * Q @ (e3 * e3) + Q @ (e4 * e4))
                    else:
                        c = hk / 6.0 * (loss.value(e1) + 2 * loss.value(e2) + 2 * loss.value(e3) + loss.value(e4))
                    J += c
                    if step_costs is not None:
                        step_costs[k] = c
                F[k] = k1
                x = x + hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                X[k + 1] = x
            if not (np.all(np.isfinite(X)) and np.isfinite(J)):
                raise FloatingPointError(f"the trajectory diverged in segment {i} ({mode.name or 'mode'})")
            F[m - 1] = mode.f(x, nodes[-1], ws)
        return X, F, float(J)

    def linearize(self, mode, X: np.ndarray, t: np.ndarray, ws, *, second: bool = False, central: bool = False,
                  want_ft: bool = True):
        """``(A, ft, T)`` at every row of ``X`` (times ``t``): D1f (k, nx, nx), D2f (k, nx) (None unless
        ``want_ft``) and D1^2 f's acceleration rows (k, n, nx, nx) (None unless ``second``).

        D1^2 f comes from forward differences of the analytic D1f (``central``: central differences)."""
        k, nx = X.shape
        A = np.empty((k, nx, nx))
        ft = np.empty((k, nx)) if want_ft else None
        for j in range(k):
            _, A[j], ftj = mode.derivatives(X[j], t[j], ws)
            if want_ft:
                ft[j] = ftj
        T = None
        if second:
            T = np.empty((k, nx // 2, nx, nx))
            for j in range(k):
                T[j] = mode.second_derivative(X[j], t[j], ws, A=A[j], central=central)
        return A, ft, T

    def backward(self, psi: np.ndarray, Om: np.ndarray | None, h, A_nodes, A_mid, T_nodes, T_mid, e_nodes, e_mid,
                 loss) -> tuple[np.ndarray, np.ndarray | None]:
        """One segment of the backward sweep of psi (eq. 6) and, when ``Om`` is given, Omega (eq. 16), by RK4 on
        the segment's nodes from its end: ``(psi, Om)`` at the segment's start."""
        n = psi.size // 2
        Qm = np.diag(loss.weights) if loss.quadratic else None
        dl = loss.grad

        def g_psi(p, A, e):
            return -dl(e) - p @ A

        def g_Om(p, O, A, T, e):
            L = Qm if Qm is not None else np.diag(loss.curvature(e))
            curvature = 0.0 if T is None else np.einsum("j,jkl->kl", p[n:], T)  # None: Gauss-Newton Omega
            return -L - curvature - A.T @ O - O @ A

        for k in range(len(h) - 1, -1, -1):
            hk = h[k]
            if Om is not None:
                k1 = g_psi(psi, A_nodes[k + 1], e_nodes[k + 1])
                K1 = g_Om(psi, Om, A_nodes[k + 1], _at(T_nodes, k + 1), e_nodes[k + 1])
                p2, O2 = psi - 0.5 * hk * k1, Om - 0.5 * hk * K1
                k2 = g_psi(p2, A_mid[k], e_mid[k])
                K2 = g_Om(p2, O2, A_mid[k], _at(T_mid, k), e_mid[k])
                p3, O3 = psi - 0.5 * hk * k2, Om - 0.5 * hk * K2
                k3 = g_psi(p3, A_mid[k], e_mid[k])
                K3 = g_Om(p3, O3, A_mid[k], _at(T_mid, k), e_mid[k])
                p4, O4 = psi - hk * k3, Om - hk * K3
                k4 = g_psi(p4, A_nodes[k], e_nodes[k])
                K4 = g_Om(p4, O4, A_nodes[k], _at(T_nodes, k), e_nodes[k])
                Om = Om - hk / 6.0 * (K1 + 2 * K2 + 2 * K3 + K4)
            else:
                k1 = g_psi(psi, A_nodes[k + 1], e_nodes[k + 1])
                k2 = g_psi(psi - 0.5 * hk * k1, A_mid[k], e_mid[k])
                k3 = g_psi(psi - 0.5 * hk * k2, A_mid[k], e_mid[k])
                k4 = g_psi(psi - hk * k3, A_nodes[k], e_nodes[k])
            psi = psi - hk / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return psi, Om

    def transition(self, h, A_nodes, A_mid) -> np.ndarray:
        """Phi over one segment: the variational equation dP/dt = A P by RK4 on the segment's nodes."""
        nx = A_nodes.shape[1]
        P = np.eye(nx)
        for j, hj in enumerate(h):
            k1 = A_nodes[j] @ P
            k2 = A_mid[j] @ (P + 0.5 * hj * k1)
            k3 = A_mid[j] @ (P + 0.5 * hj * k2)
            k4 = A_nodes[j + 1] @ (P + hj * k3)
            P = P + hj / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return P


PYTHON = PythonBackend()
