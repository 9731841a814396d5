"""First- and second-order adjoints, gradient and Hessian of the localization cost (paper Section II-B-3).

One backward RK4 sweep from ``tf`` integrates the first-order adjoint ``psi`` (eq. 6) and, when the Hessian is
wanted, the second-order adjoint ``Omega`` (eq. 16) through all segments; a forward sweep integrates the state
transition ``Phi`` between consecutive impulse times.  The number of integrations does not depend on the number
of impulses (Section II-C): every gradient and Hessian entry is then assembled from ``psi(tau_k)``,
``Omega(tau_k)``, ``Phi(tau_i, tau_j)`` and quantities at the impulse instants.

With the additive impulse map ``x(tau^+) = x(tau^-) + E delta``, ``psi`` and ``Omega`` are continuous across
impulses.  Notation: ``f-`` and ``f+`` are the vector fields before and after impulse k at ``x(tau_k^-)`` and
``x(tau_k^+)``, ``X^k = f- - f+`` (eq. 9), ``Delta^k = E`` (eq. 14), ``D1l = (x - x_r)^T Q`` for the paper's
quadratic cost (``featloc.estimation.loss``: ``Q rho'(e)`` and ``D1^2 l = diag(Q rho''(e))`` for the robust one).

The diagonal time-time term uses ``dX/dtau = A- f- + dt f- - A+ f- - dt f+``; the paper's Theorem 1 prints the
``D2 f`` terms with the opposite sign, which the finite-difference tests rule out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from featloc.backend.select import backend_of
from featloc.estimation.loss import Loss, as_loss
from featloc.model.hybrid import HybridSystem, HybridTrajectory, HybridWorkspace

HESSIAN_MODELS = ("exact", "gauss-newton")  # of one sweep; a problem may also say "auto" (estimation.solver)


@dataclass(eq=False)
class AdjointResult:
    """What one backward sweep produced: the gradient, optionally the Hessian, and the adjoints at each tau."""

    grad: np.ndarray  # (K + K m,) ordered (tau_1..tau_K, delta_1, ..., delta_K)
    hess: np.ndarray | None
    psi: np.ndarray  # (K, nx) psi(tf, tau_k)
    Omega: np.ndarray | None  # (K, nx, nx)
    Phi: np.ndarray | None  # (K-1, nx, nx) Phi(tau_{k+1}, tau_k)


def _segment_linearizations(system: HybridSystem, traj: HybridTrajectory, ws: HybridWorkspace,
                            second_order: bool, accurate: bool = False, first_segment: bool = True):
    """A = D1f (and the tensor D1^2 a) at every node and step midpoint of every segment; D2f at segment ends.

    D1^2 f is evaluated at every RK4 stage time: midpoint values averaged from the nodes would halve the cost,
    but the smoothed friction makes D1^2 f vary within a step where the tip slides slowly (at the Section III
    start that put the tau_2 diagonal 51 % off at 2 RK4 steps per sample, 2 % with the midpoints evaluated).

    ``first_segment=False``: the first segment only at its last node, ``(A[-1:], None, None, None, None,
    [ft, ft])``: before tau_1 no parameter moves the state, so psi and Omega are needed from tau_1 on (Section
    II-B-3 uses them at the tau_k only), and the impulse terms at tau_1 read A and D2f at x(tau_1^-)."""
    backend = backend_of(ws.dynamics)
    out = []
    for seg in traj.segments:
        mode = system.modes[seg.mode]
        if seg.mode == 0 and not first_segment and len(traj.segments) > 1:
            A, ft, _ = backend.linearize(mode, seg.x[-1:], seg.t[-1:], ws.dynamics)
            out.append((A, None, None, None, None, [ft[0], ft[0]]))
            continue
        xm = seg.x_mid()
        tm = seg.t[:-1] + 0.5 * seg.h
        m = seg.t.size
        # nodes and midpoints in one call (one pass of the backend's threads)
        A, ft, T = backend.linearize(mode, np.vstack((seg.x, xm)), np.concatenate((seg.t, tm)), ws.dynamics,
                                     second=second_order, central=accurate)
        out.append((A[:m], A[m:], None if T is None else T[:m], None if T is None else T[m:], xm,
                    [ft[0], ft[m - 1]]))
    return out


def sensitivities(system: HybridSystem, traj: HybridTrajectory, reference, weights: np.ndarray | Loss | None = None,
                  hessian: bool = True, ws: HybridWorkspace | None = None,
                  accurate: bool = False, initial_state: bool = False,
                  hessian_model: str = "exact") -> AdjointResult:
    """Gradient (Lemmas 1-2) and Hessian (Theorems 1-3) of J at the trajectory ``traj``.

    ``hessian_model="gauss-newton"`` sweeps Omega without its ``psi . D1^2 f`` term (beyond the paper): the
    continuous part of the Hessian is then ``int Phi^T Q Phi``, the Gauss-Newton curvature, and D1^2 f, the
    costliest part of the sweep (a difference of D1f per state dimension at every RK4 stage), is not
    computed.  The terms at the impulse instants stay exact: they need only D1f and D2f, and carry the
    curvature of the cost in tau (``benchmarks/localize.py`` measures what each choice costs in iterations).

    ``initial_state`` appends ``x0`` to the parameters (beyond the paper): ``D_x0 J = psi(t0)`` and the
    Hessian blocks ``Omega(t0)`` and ``row(tau_i) Phi(tau_i, t0)``, as for an impulse at ``t0`` with ``E = I``.

    ``accurate`` evaluates ``D1^2 f`` by central instead of forward differences (about twice the cost)."""
    if hessian_model not in HESSIAN_MODELS:
        raise ValueError(f"hessian_model must be one of {HESSIAN_MODELS}, got {hessian_model!r}")
    ws = system.workspace() if ws is None else ws
    if not isinstance(ws, HybridWorkspace):
        raise TypeError(f"ws must be a HybridWorkspace (system.workspace()), got {type(ws).__name__}")
    backend = backend_of(ws.dynamics)
    segs = traj.segments
    K = system.n_impulses
    nx = system.nx
    E = system.impulse.E
    mdim = E.shape[1]
    loss = as_loss(np.ones(nx) if weights is None else weights)
    lin = _segment_linearizations(system, traj, ws, hessian and hessian_model == "exact", accurate,
                                  first_segment=initial_state or K == 0)
    # the sweep ends at tau_1 unless psi(t0) and Omega(t0) are wanted (the initial-state parameters)
    s_last = 0 if (initial_state or K == 0) else 1

    # ---- backward sweep: psi (eq. 6) and Omega (eq. 16) -------------------------------------------------
    psi = np.zeros(nx)
    Om = np.zeros((nx, nx))
    psi_at = np.zeros((K, nx))
    Om_at = np.zeros((K, nx, nx)) if hessian else None
    dl = loss.grad

    for s in range(len(segs) - 1, s_last - 1, -1):
        seg = segs[s]
        A_nodes, A_mid, T_nodes, T_mid, xm, _ = lin[s]
        psi, Om_s = backend.backward(psi, Om if hessian else None, seg.h, A_nodes, A_mid, T_nodes, T_mid,
                                     seg.x - seg.xr_nodes, xm - seg.xr_mid, loss)
        Om = Om_s if hessian else Om
        if s > 0:
            psi_at[s - 1] = psi
            if hessian:
                Om = 0.5 * (Om + Om.T)
                Om_at[s - 1] = Om
    psi_t0, Om_t0 = psi, (0.5 * (Om + Om.T) if hessian else None)

    # ---- quantities at the impulse instants ---------------------------------------------------------
    n_x0 = nx if initial_state else 0
    grad = np.zeros(K + K * mdim + n_x0)
    if initial_state:
        grad[K + K * mdim:] = psi_t0
    X = np.zeros((K, nx))
    for k in range(K):
        before, after = segs[k], segs[k + 1]
        e_m = before.x[-1] - before.xr_nodes[-1]
        e_p = after.x[0] - after.xr_nodes[0]
        X[k] = before.f[-1] - after.f[0]  # eq. (9)
        grad[k] = loss.value(e_m) - loss.value(e_p) + psi_at[k] @ X[k]  # eq. (5)
        grad[K + k * mdim:K + (k + 1) * mdim] = psi_at[k] @ E  # Lemma 2
    if not hessian:
        return AdjointResult(grad, None, psi_at, None, None)

    # ---- state transitions between consecutive impulses (forward RK4 on the same nodes) ------------
    def segment_transition(k: int) -> np.ndarray:
        return backend.transition(segs[k].h, lin[k][0], lin[k][1])

    Phi = np.zeros((max(K - 1, 0), nx, nx))
    for k in range(1, K):
        Phi[k - 1] = segment_transition(k)
    # Phi(tau_1, t0), only needed for the initial-state blocks
    Phi_first = segment_transition(0) if (initial_state and K > 0) else None

    def transition(i: int, j: int) -> np.ndarray:
        """Phi(tau_i, tau_j) for j <= i."""
        P = np.eye(nx)
        for k in range(j, i):
            P = Phi[k] @ P
        return P

    hess = np.zeros((grad.size, grad.size))
    xr_dot = np.asarray(reference.dot(traj.tau)).reshape(K, nx)

    ix0 = slice(K + K * mdim, K + K * mdim + n_x0)

    def it(k):
        return k

    def idl(k):
        return slice(K + k * mdim, K + (k + 1) * mdim)

    for i in range(K):
        before, after = segs[i], segs[i + 1]
        f_m, f_p = before.f[-1], after.f[0]
        A_m, A_p = lin[i][0][-1], lin[i + 1][0][0]
        ft_m, ft_p = lin[i][5][-1], lin[i + 1][5][0]
        dl_m = dl(before.x[-1] - before.xr_nodes[-1])
        dl_p = dl(after.x[0] - after.xr_nodes[0])
        p, O, Xi = psi_at[i], Om_at[i], X[i]
        # same impulse (Theorem 1 i = j, Theorem 2, Theorem 3 tau_i = tau_j)
        Xii = A_m @ f_m + A_p @ f_p - 2 * A_p @ f_m + ft_m - ft_p
        hess[it(i), it(i)] = (dl_m @ (f_m - xr_dot[i]) - dl_p @ (2 * f_m - f_p - xr_dot[i]) + p @ Xii
                              + Xi @ O @ Xi)
        row_td = (-dl_p - p @ A_p + Xi @ O) @ E
        hess[it(i), idl(i)] = row_td
        hess[idl(i), idl(i)] = E.T @ O @ E
        # earlier impulses j < i (Theorem 1 i > j, Theorem 3 tau_i > tau_j, Theorem 2)
        row_t = dl_m - dl_p + p @ (A_m - A_p) + Xi @ O
        for j in range(i):
            P = transition(i, j)
            eta_t = P @ X[j]
            eta_d = P @ E
            hess[it(i), it(j)] = row_t @ eta_t
            hess[it(i), idl(j)] = row_t @ eta_d
            hess[idl(i), it(j)] = E.T @ O @ eta_t
            hess[idl(i), idl(j)] = E.T @ O @ eta_d
        if initial_state:  # x0 acts like an impulse at t0 with E = I, earlier than every tau_i
            eta0 = transition(i, 0) @ Phi_first
            hess[it(i), ix0] = row_t @ eta0
            hess[idl(i), ix0] = E.T @ O @ eta0
    # fill the upper triangle from the lower one (the entries above were written for b no later than a)
    lower = np.zeros_like(hess, dtype=bool)
    if initial_state:
        hess[ix0, ix0] = Om_t0
        lower[ix0, ix0] = True
    for i in range(K):
        lower[it(i), it(i)] = True
        lower[idl(i), idl(i)] = True
        lower[it(i), idl(i)] = True
        for j in range(i):
            lower[it(i), it(j)] = lower[it(i), idl(j)] = True
            lower[idl(i), it(j)] = lower[idl(i), idl(j)] = True
        if initial_state:
            lower[it(i), ix0] = lower[idl(i), ix0] = True
    hess = np.where(lower, hess, hess.T)
    return AdjointResult(grad, hess, psi_at, Om_at, Phi)
