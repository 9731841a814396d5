"""Impulsive hybrid trajectories (paper eq. 3): integrate x over [t0, tf] through a mode sequence.

Between impulse times ``tau_1 < ... < tau_K`` the state follows mode ``i``'s vector field; at ``tau_k`` the
impulse map sends ``x(tau_k^-)`` to ``x(tau_k^+)``.  Integration is classical RK4 with fixed steps on the
measurement grid, stepping exactly to each ``tau_k`` (tau need not lie on the grid), so the cost is a smooth
function of tau.  The cost ``J = int l(x, t) dt`` (eq. 4) is integrated as an extra RK4 state so that it
carries the same 4th-order accuracy as the trajectory and the adjoint derivatives match it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from featloc.backend.select import backend_of
from featloc.estimation.loss import Loss, as_loss
from featloc.model.dynamics import DynamicsWorkspace, ModeDynamics
from featloc.util import map_on_threads


@dataclass(frozen=True, eq=False)
class ImpulseMap:
    """Linear impulse map ``x(tau^+) = x(tau^-) + E delta`` (paper Lemma 2: ``Delta^i = E``).

    The default puts ``delta`` on all velocity states (``M = n`` impulse components, paper Section II-B-1).
    Any constant ``E`` lets delta live in another space (e.g. a subset of joints); ``Delta^{i,j} = 0``.
    """

    E: np.ndarray

    @classmethod
    def velocity(cls, n: int) -> ImpulseMap:
        """Impulses on the ``n`` joint velocities."""
        E = np.zeros((2 * n, n))
        E[n:] = np.eye(n)
        E.flags.writeable = False
        return cls(E)

    @property
    def m(self) -> int:
        return self.E.shape[1]

    def apply(self, x: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return x + self.E @ delta


def plastic_impulse(mode: ModeDynamics, x: np.ndarray, ws: DynamicsWorkspace) -> np.ndarray:
    """Velocity jump of a plastic impact onto ``mode``'s segment: ``v+`` is the projection of ``v-`` onto the
    constraint ``n . J v = 0`` in the mass-matrix metric, ``v+ = v- - M^-1 Jn^T (Jn M^-1 Jn^T)^-1 Jn v-``.
    Returns ``delta = v+ - v-`` (n,)."""
    import pinocchio as pin

    robot = mode.robot
    n = robot.model.nv
    q, v = x[:n], x[n:]
    pin.computeJointJacobians(robot.model, ws.data, q)
    J = pin.getFrameJacobian(robot.model, ws.data, robot.tip_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
    M = pin.crba(robot.model, ws.data, q)
    M = np.triu(M) + np.triu(M, 1).T
    Jn = mode.normal @ J
    MinvJn = np.linalg.solve(M, Jn)
    return -MinvJn * (Jn @ v) / (Jn @ MinvJn)


@dataclass(frozen=True, eq=False)
class HybridSystem:
    """A mode sequence (one :class:`ModeDynamics` per segment) with its impulse map: a description."""

    modes: tuple[ModeDynamics, ...]
    impulse: ImpulseMap

    @property
    def n_impulses(self) -> int:
        return len(self.modes) - 1

    @property
    def nx(self) -> int:
        return self.modes[0].nx

    def workspace(self, backend: str | None = None) -> HybridWorkspace:
        """The data of :func:`simulate` and the adjoint sweeps on this system (``backend``: see
        :mod:`featloc.backend.select`)."""
        return HybridWorkspace(self.modes[0].workspace(backend))


@dataclass(eq=False)
class Segment:
    """One mode's stretch of a hybrid trajectory: RK4 nodes, states and vector field at the nodes."""

    mode: int
    t: np.ndarray  # (m,) nodes, first and last are the segment's ends
    x: np.ndarray  # (m, nx)
    f: np.ndarray  # (m, nx) the mode's vector field at the nodes
    xr_nodes: np.ndarray  # (m, nx) reference at the nodes
    xr_mid: np.ndarray  # (m-1, nx) reference at the step midpoints

    @property
    def h(self) -> np.ndarray:
        return np.diff(self.t)

    def x_mid(self) -> np.ndarray:
        """States at step midpoints by cubic Hermite interpolation (4th-order, consistent with RK4)."""
        h = self.h[:, None]
        return 0.5 * (self.x[:-1] + self.x[1:]) + h / 8.0 * (self.f[:-1] - self.f[1:])


@dataclass(eq=False)
class HybridTrajectory:
    """Result of :func:`simulate`: the segments, the states around each impulse and the cost (eq. 4)."""

    tau: np.ndarray
    delta: np.ndarray
    segments: list[Segment]
    cost: float
    x_minus: np.ndarray = field(default=None)  # (K, nx) x(tau_k^-)
    x_plus: np.ndarray = field(default=None)  # (K, nx) x(tau_k^+)

    def states(self, t: np.ndarray) -> np.ndarray:
        """x(t) at arbitrary times by Hermite interpolation between RK4 nodes (right-continuous at tau)."""
        t = np.atleast_1d(np.asarray(t, float))
        out = np.empty((t.size, self.segments[0].x.shape[1]))
        ends = np.array([s.t[-1] for s in self.segments[:-1]])
        seg_of = np.searchsorted(ends, t, side="right")
        for k, seg in enumerate(self.segments):
            sel = seg_of == k
            if not np.any(sel):
                continue
            tt = np.clip(t[sel], seg.t[0], seg.t[-1])
            j = np.clip(np.searchsorted(seg.t, tt, side="right") - 1, 0, len(seg.t) - 2)
            h = seg.t[j + 1] - seg.t[j]
            s = ((tt - seg.t[j]) / np.where(h > 0, h, 1.0))[:, None]
            h = h[:, None]
            h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
            h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
            out[sel] = h00 * seg.x[j] + h10 * h * seg.f[j] + h01 * seg.x[j + 1] + h11 * h * seg.f[j + 1]
        return out

    def grid_states(self) -> tuple[np.ndarray, np.ndarray]:
        """All nodes concatenated (times, states), impulse instants appearing twice (minus then plus)."""
        return (np.concatenate([s.t for s in self.segments]), np.concatenate([s.x for s in self.segments]))


def segment_nodes(grid: np.ndarray, start: float, end: float, min_step: float = 1e-12) -> np.ndarray:
    """Grid points strictly inside (start, end), with the exact ends added."""
    inner = grid[(grid > start + min_step) & (grid < end - min_step)]
    return np.concatenate(([start], inner, [end]))


def check_times(tau: np.ndarray, t0: float, tf: float, n_impulses: int) -> np.ndarray:
    """Validate impulse times: the right count, strictly increasing, inside the open horizon (t0, tf)."""
    tau = np.atleast_1d(np.asarray(tau, float))
    if tau.shape != (n_impulses,):
        raise ValueError(f"expected {n_impulses} impulse times for this mode sequence, got {tau.size}")
    if not np.all(np.isfinite(tau)):
        raise ValueError(f"impulse times must be finite, got {tau.tolist()}")
    if np.any(np.diff(tau) <= 0):
        raise ValueError(f"impulse times must be strictly increasing, got {tau.tolist()}")
    if n_impulses and (tau[0] <= t0 or tau[-1] >= tf):
        raise ValueError(f"impulse times must lie inside the horizon ({t0:g}, {tf:g}), got {tau.tolist()}")
    return tau


def simulate(system: HybridSystem, x0: np.ndarray, tau, delta, grid: np.ndarray, reference=None,
             weights: np.ndarray | Loss | None = None, ws: HybridWorkspace | None = None) -> HybridTrajectory:
    """Integrate the impulsive hybrid system over ``[grid[0], grid[-1]]``.

    ``tau`` (K,) impulse times, ``delta`` (K, m) impulse magnitudes (or ``None`` for plastic impacts onto the
    next mode, used to simulate realistic truth).  When ``reference`` (callable x_r(t), vectorised) is given,
    the cost ``J = int 1/2 (x - x_r)^T Q (x - x_r) dt`` with ``Q = diag(weights)`` is integrated with RK4;
    ``weights`` may also be a :class:`featloc.estimation.loss.Loss` (e.g. the robust pseudo-Huber cost).
    """
    grid = np.asarray(grid, float)
    t0, tf = float(grid[0]), float(grid[-1])
    K = system.n_impulses
    tau = check_times(tau, t0, tf, K)
    plastic = delta is None
    if not plastic:
        delta = np.asarray(delta, float).reshape(K, system.impulse.m)
    ws = system.workspace() if ws is None else ws
    if not isinstance(ws, HybridWorkspace):
        raise TypeError(f"ws must be a HybridWorkspace (system.workspace()), got {type(ws).__name__}")
    nx = system.nx
    loss = as_loss(np.ones(nx) if weights is None else weights)
    bounds = np.concatenate(([t0], tau, [tf]))
    x = np.asarray(x0, float).copy()
    segments: list[Segment] = []
    x_minus = np.empty((K, nx))
    x_plus = np.empty((K, nx))
    deltas = np.empty((K, system.impulse.m)) if plastic else delta
    J = _integrate(system, x, bounds, grid, reference, loss, plastic, deltas, x_minus, x_plus, segments, ws)
    return HybridTrajectory(tau, deltas, segments, float(J), x_minus, x_plus)


def simulate_many(system: HybridSystem, cases, grid: np.ndarray, reference=None,
                  weights: np.ndarray | Loss | None = None, backend: str | None = None
                  ) -> list[HybridTrajectory | ValueError | FloatingPointError]:
    """:func:`simulate` of independent ``cases``, each an ``(x0, tau, delta)`` triple (``delta`` None: plastic
    impacts), spread over the backend's threads (:meth:`~featloc.backend.base.Backend.concurrency`), each with a
    workspace of its own.  The results are in the order of ``cases`` and each is what a lone :func:`simulate`
    gives, bit for bit; a case it rejects gives that exception in its place (``ValueError``: times out of order
    or outside the horizon; ``FloatingPointError``: it diverged).

    Why: detection scores its first guesses by one simulation each, dozens to hundreds per trace, and the kernels
    run a simulation with the GIL released.  (Not the line search's trials: from the cached first-segment flow a
    trial is short, its Python part then takes turns for the GIL, and a pair of trials took longer than two in
    turn.)"""
    cases = list(cases)
    first = system.workspace(backend)
    n = max(1, min(backend_of(first.dynamics).concurrency(), len(cases)))

    def run(ws: HybridWorkspace, case):
        x0, tau, delta = case
        try:
            return simulate(system, x0, tau, delta, grid, reference, weights, ws)
        except (ValueError, FloatingPointError) as exc:
            return exc

    return map_on_threads(run, cases, [first] + [system.workspace(backend) for _ in range(n - 1)])


def _integrate(system, x, bounds, grid, reference, loss, plastic, deltas, x_minus, x_plus, segments,
               ws: HybridWorkspace) -> float:
    """RK4 through every segment (fills ``segments``, ``x_minus``, ``x_plus``); returns J."""
    backend = backend_of(ws.dynamics)
    J = 0.0
    for i, mode in enumerate(system.modes):
        if i > 0:
            x_minus[i - 1] = x
            if plastic:
                deltas[i - 1] = plastic_impulse(mode, x, ws.dynamics)
            x = system.impulse.apply(x, deltas[i - 1])
            x_plus[i - 1] = x
        nodes = segment_nodes(grid, bounds[i], bounds[i + 1])
        if i == 0 and reference is not None and len(system.modes) > 1:
            seg, J_seg = _head_segment(backend, mode, x, nodes, grid, reference, loss, ws)
        else:
            if reference is not None:
                xr_nodes, xr_mid = _reference_at(reference, nodes)
                X, F, J_seg = backend.segment(mode, i, nodes, x, ws.dynamics, xr_nodes, xr_mid, loss)
            else:
                X, F, J_seg = backend.segment(mode, i, nodes, x, ws.dynamics)
                xr_nodes, xr_mid = np.zeros_like(X), np.zeros((len(X) - 1, X.shape[1]))
            seg = Segment(i, nodes, X, F, xr_nodes, xr_mid)
        J += J_seg
        x = seg.x[-1].copy()
        segments.append(seg)
    return J


def _reference_at(reference, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x_r`` at a segment's nodes and at its RK4 steps' midpoints, from one call of the reference."""
    m = nodes.size
    both = np.asarray(reference(np.concatenate((nodes, nodes[:-1] + 0.5 * np.diff(nodes)))))
    return both[:m], both[m:]


@dataclass(eq=False)
class HeadFlow:
    """The first mode's flow from x0 on the grid's nodes, as far as a simulation has needed it.

    No parameter moves the state before tau_1 (x0 is fixed unless estimated), and RK4 on the same nodes from
    the same x0 repeats itself bit for bit, so each trial of the line search only has to integrate the step
    into tau_1.  ``Jcum[j]`` is the cost of the steps before node j, summed in the backend's order."""

    mode: object
    reference: object
    grid: np.ndarray
    key: bytes  # x0 and the loss
    X: np.ndarray  # (G, nx) valid for rows < n
    F: np.ndarray
    xr: np.ndarray
    xr_mid: np.ndarray  # (G - 1, nx) valid for rows < n - 1
    Jcum: np.ndarray  # (G,)
    n: int = 1


@dataclass(eq=False)
class HybridWorkspace:
    """The data of :func:`simulate` and :func:`featloc.estimation.adjoints.sensitivities` on one hybrid
    system: the dynamics workspace (whose backend runs the hot path) and the first segment's cached flow."""

    dynamics: DynamicsWorkspace
    head: HeadFlow | None = None


def _head_segment(backend, mode, x0, nodes, grid, reference, loss, ws: HybridWorkspace) -> tuple[Segment, float]:
    """Segment 0 from the workspace's cached head: the grid steps up to the last node before tau_1 (integrated
    once, extended when tau_1 moves later), then the step into tau_1."""
    key = x0.tobytes() + loss.weights.tobytes() + (b"" if loss.huber is None else loss.huber.tobytes())
    head = ws.head
    if head is None or head.mode is not mode or head.reference is not reference or head.grid is not grid \
            or head.key != key:
        G, nx = grid.size, x0.size
        head = HeadFlow(mode, reference, grid, key, np.empty((G, nx)), np.empty((G, nx)), np.empty((G, nx)),
                        np.empty((G - 1, nx)), np.zeros(G))
        head.X[0] = x0
        head.xr[0] = reference(grid[0])
        ws.head = head
    last = nodes.size - 2  # index of the last grid node before tau_1: nodes[:-1] is grid[:last + 1]
    if head.n <= last:
        a = head.n - 1
        ext = grid[a:last + 1]
        xr_n, xr_m = _reference_at(reference, ext)
        steps = np.empty(ext.size - 1)
        X, F, _ = backend.segment(mode, 0, ext, head.X[a], ws.dynamics, xr_n, xr_m, loss, steps)
        head.X[a:last + 1], head.F[a:last + 1], head.xr[a:last + 1] = X, F, xr_n
        head.xr_mid[a:last] = xr_m
        for j in range(steps.size):  # the backend's summation order, so J is what one pass would give
            head.Jcum[a + j + 1] = head.Jcum[a + j] + steps[j]
        head.n = last + 1
    end = nodes[-2:]
    xr_pair, xr_mid_end = _reference_at(reference, end)  # its first node is the head's own (head.xr[last])
    xr_end = xr_pair[1:]
    step = np.empty(1)
    X2, F2, _ = backend.segment(mode, 0, end, head.X[last], ws.dynamics, np.vstack((head.xr[last], xr_end[0])),
                                xr_mid_end, loss, step)
    seg = Segment(0, nodes, np.vstack((head.X[:last + 1], X2[1:])), np.vstack((head.F[:last], F2)),
                  np.vstack((head.xr[:last + 1], xr_end)), np.vstack((head.xr_mid[:last], xr_mid_end)))
    return seg, float(head.Jcum[last] + step[0])
