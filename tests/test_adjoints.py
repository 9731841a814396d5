"""Gradient (Lemmas 1-2) and Hessian (Theorems 1-3) against central finite differences of J.

The adjoints are the paper's continuous ones, integrated with RK4 on the same nodes as the state, so they
agree with the finite differences of the computed J up to the integration error, O(h^4); the gradient tests
use 4 or 8 RK4 steps per 1 ms sample, where that error is below the 1e-5 the issue asks for.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import fd_jacobian

from featloc.estimation.adjoints import sensitivities
from featloc.estimation.problem import build_problem
from featloc.estimation.reference import make_reference
from featloc.simulation.noise import add_noise

CASES = {
    1: (("flat", "slope"), [0.3]),
    2: (("flat", "slope", "flat"), [0.25, 0.333]),
    4: (("flat", "slope", "flat", "slope", "flat"), [0.1, 0.2, 0.26, 0.333]),
}


def _problem(ledge, ledge_trace, K, noisy=False, partial=False, substeps=8):
    trace, truth = ledge_trace
    sigma = 0.0
    if noisy:
        trace = add_noise(trace, 0.02, seed=11)
        sigma = 5.0
    ref = make_reference(trace, ledge.robot, smoothing_sigma=sigma)
    n = ledge.robot.nv
    weights = None
    if partial:  # only the base joint measured (paper Section IV-A)
        weights = np.zeros(2 * n)
        weights[[0, n]] = 1.0
    seq, tau = CASES[K]
    pb = build_problem(ledge, ref, seq, substeps=substeps, weights=weights)
    rng = np.random.default_rng(K)
    delta = 0.3 * rng.standard_normal((K, n))
    return pb, np.concatenate((tau, delta.ravel()))


def _steps(K, m):
    return np.concatenate((np.full(K, 1e-7), np.full(K * m, 1e-6)))


@pytest.mark.parametrize("K,noisy,partial,substeps", [(1, False, False, 8), (2, False, False, 8), (2, True, False, 4),
                                                      (2, False, True, 4), (4, True, False, 4)])
@pytest.mark.slow
def test_gradient_matches_finite_differences(ledge, ledge_trace, K, noisy, partial, substeps):
    pb, p = _problem(ledge, ledge_trace, K, noisy, partial, substeps)
    _, res = pb.derivatives(p, hessian=False)
    g_fd = fd_jacobian(lambda y: np.array([pb.cost(y)]), p, _steps(K, pb.m))[0]
    err = np.max(np.abs(res.grad - g_fd)) / np.max(np.abs(g_fd))
    assert err < 1e-5, err


@pytest.mark.parametrize("K,noisy,partial,substeps", [(1, False, False, 2), (2, True, False, 2), (2, False, True, 2),
                                                      (4, False, False, 8)])
@pytest.mark.slow
def test_hessian_matches_finite_differences_of_gradient(ledge, ledge_trace, K, noisy, partial, substeps):
    """Every Hessian entry against central differences of the adjoint gradient.

    Entries off the time-time diagonal agree to 1e-5 of the Hessian's scale (with four impulses the
    consecutive-impulse cross terms converge as h^3: 2.6e-4 at 2 RK4 steps per sample, 3e-5 at 4, hence 8
    here); the time-time diagonal carries the O(h^3) effect of the RK4 step that ends at tau moving with it,
    measured below 1e-2 at 2 RK4 steps per sample."""
    pb, p = _problem(ledge, ledge_trace, K, noisy, partial, substeps=substeps)
    traj = pb.trajectory(p)
    res = sensitivities(pb.system, traj, pb.reference, pb.weights, hessian=True, accurate=True)
    H_fd = fd_jacobian(lambda y: pb.derivatives(y, hessian=False)[1].grad, p, _steps(K, pb.m))
    H_fd = 0.5 * (H_fd + H_fd.T)
    scale = np.max(np.abs(H_fd))
    err = np.abs(res.hess - H_fd) / scale
    diag_tt = np.zeros_like(err, dtype=bool)
    diag_tt[np.arange(K), np.arange(K)] = True
    assert np.max(err[~diag_tt]) < 1e-5, np.max(err[~diag_tt])
    assert np.max(err[diag_tt]) < 1e-2, np.max(err[diag_tt])
    assert np.allclose(res.hess, res.hess.T)
    # The default the optimizer uses differs only in forward instead of central differences for D1^2 f, at the
    # same stage times: measured 6e-6 of the scale at most over these cases (midpoint values averaged from the
    # nodes, as before, were 6 % off here and 51 % on the tau_2 diagonal at the Section III start).
    fast = sensitivities(pb.system, traj, pb.reference, pb.weights, hessian=True).hess
    assert np.max(np.abs(fast - res.hess)) < 1e-4 * scale


@pytest.mark.slow
@pytest.mark.parametrize("K", [0, 2])
def test_initial_state_derivatives(ledge, ledge_trace, K):
    """With x0 among the parameters: D_x0 J = psi(t0) and the x0 blocks of the Hessian (Omega(t0),
    row(tau_i) Phi(tau_i, t0)) against finite differences."""
    import dataclasses

    if K:
        pb, p = _problem(ledge, ledge_trace, K, noisy=True, substeps=4)
    else:
        trace, _ = ledge_trace
        ref = make_reference(add_noise(trace, 0.02, seed=3), ledge.robot, smoothing_sigma=5.0)
        pb, p = build_problem(ledge, ref, ("flat",), substeps=4), np.zeros(0)
    pb = dataclasses.replace(pb, estimate_x0=True)
    p = np.concatenate((p, pb.x0 + 0.01))
    steps = np.concatenate((_steps(K, pb.m), np.full(pb.x0.size, 1e-6)))
    _, res = pb.derivatives(p, hessian=True)
    g_fd = fd_jacobian(lambda y: np.array([pb.cost(y)]), p, steps)[0]
    assert np.max(np.abs(res.grad - g_fd)) < 1e-5 * np.max(np.abs(g_fd))
    H_fd = fd_jacobian(lambda y: pb.derivatives(y, hessian=False)[1].grad, p, steps)
    H_fd = 0.5 * (H_fd + H_fd.T)
    exact = sensitivities(pb.system, pb.trajectory(p), pb.reference, pb.weights, hessian=True, accurate=True,
                          initial_state=True).hess
    err = np.abs(exact - H_fd) / np.max(np.abs(H_fd))
    err[np.arange(K), np.arange(K)] = 0.0  # the time-time diagonal is checked above
    assert np.max(err) < 1e-4, np.max(err)


@pytest.mark.parametrize("K", [1, 2])
def test_sweep_from_tau1_equals_full_sweep(ledge, ledge_trace, K):
    """Without x0 among the parameters the sweeps stop at tau_1 and the first segment is linearized at its last
    node only: the (tau, delta) gradient and Hessian are those of the sweep to t0."""
    pb, p = _problem(ledge, ledge_trace, K, noisy=True, substeps=2)
    traj = pb.trajectory(p)
    short = sensitivities(pb.system, traj, pb.reference, pb.weights, hessian=True)
    full = sensitivities(pb.system, traj, pb.reference, pb.weights, hessian=True, initial_state=True)
    P = p.size
    assert np.max(np.abs(short.grad - full.grad[:P])) <= 1e-12 * np.max(np.abs(full.grad[:P]))
    assert np.max(np.abs(short.hess - full.hess[:P, :P])) <= 1e-12 * np.max(np.abs(full.hess[:P, :P]))
    assert short.grad.size == P and short.hess.shape == (P, P)


class _CountingBackend:
    """A backend that counts the states it linearizes and the steps it sweeps back over, then delegates."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.states = self.steps = 0

    def linearize(self, mode, X, t, ws, **kw):
        self.states += len(X)
        return self.inner.linearize(mode, X, t, ws, **kw)

    def backward(self, psi, Om, h, *args):
        self.steps += len(h)
        return self.inner.backward(psi, Om, h, *args)

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("backend", ["python", "auto"])
def test_integrations_do_not_grow_with_impulses(ledge, ledge_trace, backend):
    """Section II-C: one backward sweep whatever K.  The states linearized and the steps swept back over are
    exactly the nodes from tau_1 to tf (the first segment only at its last node: nothing before tau_1 depends
    on a parameter), for K = 1 and K = 4, on either backend: the counts are of the backend's calls, which both
    backends receive.  Beyond the grid, K adds only its own nodes (one per impulse)."""
    from featloc.backend.select import backend_of

    for K in (1, 4):
        pb, p = _problem(ledge, ledge_trace, K, substeps=1)
        ws = pb.system.workspace(backend)
        counter = ws.dynamics.backend = _CountingBackend(backend_of(ws.dynamics))
        traj = pb.trajectory(p, ws)
        sensitivities(pb.system, traj, pb.reference, pb.weights, hessian=False, ws=ws)
        swept = traj.segments[1:]
        assert counter.states == 1 + sum(2 * len(s.t) - 1 for s in swept), K  # nodes and midpoints, once each
        assert counter.steps == sum(len(s.t) - 1 for s in swept), K  # one backward pass over them
        grid_after = int(np.sum(pb.grid > traj.tau[0]))
        assert counter.steps - grid_after <= K  # the impulse times' own nodes, nothing that grows faster


@pytest.mark.slow
def test_huber_gradient_and_hessian_match_finite_differences(ledge, ledge_trace):
    """The robust pseudo-Huber cost (featloc.loss): D1 l and D1^2 l enter psi and Omega; thresholds well inside
    the residuals' spread so that most of the trace is in the non-quadratic regime.  Its sharper integrand
    needs 8 RK4 steps per sample for 1e-5 on the time component (measured 3.8e-5 at 4, 1.7e-6 at 8)."""
    import dataclasses

    from featloc.estimation.loss import huber_thresholds

    K = 2
    pb, p = _problem(ledge, ledge_trace, K, noisy=True, substeps=8)
    t = np.asarray(pb.reference.samples.t)
    r = pb.trajectory(p).states(t) - pb.reference(t)
    pb = dataclasses.replace(pb, huber=huber_thresholds(r, pb.weights, scale=0.3))
    assert not pb.loss.quadratic
    traj, res = pb.derivatives(p, hessian=False)
    assert traj.cost < make_quadratic(pb).cost(p)  # the robust cost grows more slowly than the square
    g_fd = fd_jacobian(lambda y: np.array([pb.cost(y)]), p, _steps(K, pb.m))[0]
    assert np.max(np.abs(res.grad - g_fd)) < 1e-5 * np.max(np.abs(g_fd))
    exact = sensitivities(pb.system, traj, pb.reference, pb.loss, hessian=True, accurate=True).hess
    H_fd = fd_jacobian(lambda y: pb.derivatives(y, hessian=False)[1].grad, p, _steps(K, pb.m))
    H_fd = 0.5 * (H_fd + H_fd.T)
    err = np.abs(exact - H_fd) / np.max(np.abs(H_fd))
    err[np.arange(K), np.arange(K)] *= 1e-3  # the time-time diagonal's O(h^3) step effect, as above
    assert np.max(err) < 1e-4, np.max(err)


def make_quadratic(pb):
    import dataclasses

    return dataclasses.replace(pb, huber=None)


def _segment_times(bounds, n=201):
    """Simpson nodes inside each segment between consecutive ``bounds`` (the jumps themselves left out)."""
    return [np.linspace(a + 1e-9, b - 1e-9, n) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["python", "auto"])
def test_gauss_newton_hessian_is_the_gram_of_state_sensitivities(ledge, ledge_trace, backend):
    """The Gauss-Newton Omega (no psi . D1^2 f) gives H[delta, delta] = int S^T Q S dt, S = dx/ddelta, here
    from central differences of the simulated states, integrated by Simpson's rule segment by segment."""
    import dataclasses

    from scipy.integrate import simpson

    pb, p = _problem(ledge, ledge_trace, 2, substeps=4)
    pb = dataclasses.replace(pb, hessian_model="gauss-newton")
    K, m = pb.K, pb.m
    _, res = pb.derivatives(p, hessian=True, ws=pb.system.workspace(backend))
    bounds = np.concatenate(([pb.grid[0]], p[:K], [pb.grid[-1]]))
    times = _segment_times(bounds)
    h = 1e-6
    cols = []
    for j in range(K, K + K * m):
        e = np.zeros_like(p)
        e[j] = h
        up, down = pb.trajectory(p + e), pb.trajectory(p - e)
        cols.append([(up.states(t) - down.states(t)) / (2 * h) for t in times])
    gram = np.zeros((K * m, K * m))
    for s, t in enumerate(times):
        S = np.stack([c[s] for c in cols], axis=-1)  # (n_t, nx, K m)
        gram += simpson(np.einsum("tai,a,taj->tij", S, pb.weights, S), x=t, axis=0)
    H = res.hess[K:, K:]
    err = np.max(np.abs(H - gram)) / np.max(np.abs(gram))
    assert err < 1e-4, err
    # and it is not the exact Hessian's block (the psi . D1^2 f term is there, and matters)
    _, exact = dataclasses.replace(pb, hessian_model="exact").derivatives(p, hessian=True)
    assert np.max(np.abs(exact.hess[K:, K:] - gram)) / np.max(np.abs(gram)) > 10 * err


def test_hessian_model_is_checked(ledge, ledge_trace):
    from featloc.estimation.results import LocalizationError

    trace, _ = ledge_trace
    with pytest.raises(LocalizationError, match="hessian_model must be one of"):
        build_problem(ledge, make_reference(trace, ledge.robot), hessian_model="newton")


@pytest.mark.slow
def test_a_friction_changes_impulse_is_held_at_zero(ledge, ledge_trace):
    """A friction change (two modes of one angle) is crossed without an impact: its impulse is no parameter.
    The problem then has K + m (K - 1) parameters before x0; its gradient and Hessian are the rows of the full
    sweep's at delta = 0 there, and match central differences of J over the remaining parameters."""
    import dataclasses

    from featloc.model.scenario import Mode

    rough = Mode("rough", 0.0, 3 * ledge.modes["flat"].friction)
    sc = dataclasses.replace(ledge, modes={**ledge.modes, "rough": rough})
    trace, _ = ledge_trace
    ref = make_reference(trace, sc.robot, smoothing_sigma=0.0)
    seq = ("flat", "rough", "slope")
    pb = build_problem(sc, ref, seq, substeps=8)
    full = dataclasses.replace(pb, impulse_free=None)
    assert pb.impulse_free == (False, True)
    m = pb.m
    assert pb.n_params == 2 + m and full.n_params == 2 + 2 * m
    rng = np.random.default_rng(5)
    tau, delta = np.array([0.15, 0.25]), np.vstack([np.zeros(m), 0.3 * rng.standard_normal(m)])
    p = pb.pack(tau, delta)
    assert p.size == pb.n_params
    t2, d2 = pb.split(p)
    np.testing.assert_array_equal(t2, tau)
    np.testing.assert_array_equal(d2, delta)
    assert pb.cost(p) == full.cost(full.pack(tau, delta))
    _, res = pb.derivatives(p, hessian=True)
    _, res_full = full.derivatives(full.pack(tau, delta), hessian=True)
    keep = np.r_[0, 1, 2 + m + np.arange(m)]  # tau_1, tau_2 and the corner's impulse
    np.testing.assert_allclose(res.grad, res_full.grad[keep], rtol=0, atol=1e-12 * np.max(np.abs(res_full.grad)))
    np.testing.assert_allclose(res.hess, res_full.hess[np.ix_(keep, keep)], rtol=1e-12)
    g_fd = fd_jacobian(lambda y: np.array([pb.cost(y)]), p, _steps(2, m)[:p.size])[0]
    assert np.max(np.abs(res.grad - g_fd)) / np.max(np.abs(g_fd)) < 1e-5
    H_fd = fd_jacobian(lambda y: pb.derivatives(y, hessian=False)[1].grad, p, _steps(2, m)[:p.size])
    H_fd = 0.5 * (H_fd + H_fd.T)
    err = np.abs(res.hess - H_fd) / np.max(np.abs(H_fd))
    off = ~np.eye(p.size, dtype=bool)
    off[1, 1] = False  # tau_2's own diagonal carries the O(h^3) of the step ending at it (see above)
    assert np.max(err[off]) < 1e-4 and err[1, 1] < 1e-2
