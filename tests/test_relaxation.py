"""The relaxed problem (eqs. 1-2): exact discrete adjoint gradient, linearization consistency, weights."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from featloc.detection.relaxation import (
    RelaxationError,
    RelaxedProblem,
    _box_qp,
    build_relaxed_problem,
    default_weights,
    mode_separation,
    relax,
)
from featloc.estimation.reference import make_reference
from featloc.io.trace import Trace


@pytest.fixture(scope="module")
def short_problem(ledge, ledge_trace):
    """The ledge trace cut to [0.2, 0.28] s (it contains the first corner at 0.247 s): 80 control intervals."""
    trace = ledge_trace[0]
    sel = (trace.t >= 0.2) & (trace.t <= 0.28)
    short = Trace(trace.t[sel], trace.q[sel], trace.joint_names)
    ref = make_reference(short, ledge.robot)
    return build_relaxed_problem(ledge, ref), ref


def _random_controls(prob, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.2, 0.8, (prob.K, prob.N - 1)), rng.normal(0.0, 20.0, (prob.K, prob.n))


def _cost_and_grad(prob, z, lin=None, ws=None):
    u, v = prob.split(z)
    X, ll = prob.rollout(u, v, ws or prob.workspace(), linearization=lin)
    return prob.cost_terms(X, u, v)[0], prob.gradient(X, ll, u, v)


@pytest.mark.parametrize("linearized", [False, True])
def test_adjoint_gradient_matches_finite_differences(short_problem, linearized):
    """The discrete adjoint is the exact gradient of the discretized cost (exact and linearized fields)."""
    prob, _ = short_problem
    u, v = _random_controls(prob)
    z = prob.join(u, v)
    lin = prob.rollout(u, v, prob.workspace())[1] if linearized else None
    _, g = _cost_and_grad(prob, z, lin)
    rng = np.random.default_rng(1)
    KN = prob.K * (prob.N - 1)
    idx = np.concatenate((rng.choice(KN, 4, replace=False), KN + rng.choice(z.size - KN, 6, replace=False)))
    for i in idx:
        e = np.zeros_like(z)
        e[i] = 1e-6 * max(1.0, abs(z[i]))
        fd = (_cost_and_grad(prob, z + e, lin)[0] - _cost_and_grad(prob, z - e, lin)[0]) / (2 * e[i])
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-7 * np.max(np.abs(g))), i


def test_linearized_rollout_is_exact_at_its_linearization_point(short_problem):
    """Linearized along a rollout, the model reproduces that rollout: the sequential-linearization fixed point."""
    prob, _ = short_problem
    u, v = _random_controls(prob, seed=2)
    X, lin = prob.rollout(u, v, prob.workspace())
    Xl, _ = prob.rollout(u, v, linearization=lin)
    assert np.allclose(Xl, X, rtol=0, atol=1e-10 * np.max(np.abs(X)))
    # and differs from it for other controls (the test can fail)
    Xo, _ = prob.rollout(0.5 * u, v, linearization=lin)
    assert not np.allclose(Xo, X)


def test_split_join_roundtrip(short_problem):
    prob, _ = short_problem
    u, v = _random_controls(prob, seed=3)
    u2, v2 = prob.split(prob.join(u, v))
    assert np.allclose(u2, u) and np.allclose(v2, v)


def test_default_mode_is_last_and_weights_follow_data_scale(short_problem):
    prob, ref = short_problem
    assert prob.names == ("slope", "flat")  # the default mode carries 1 - sum u
    xr = prob.xr
    Q1, Ru1, Rv1 = default_weights(xr, ref.weights, 1)
    Q2, Ru2, Rv2 = default_weights(3.0 * xr, ref.weights, 1)
    assert np.allclose(Q2, Q1 / 9.0) and np.allclose(Rv2, Rv1 / 9.0) and np.allclose(Ru2, Ru1)


def test_explicit_weights_and_validation(ledge, ledge_trace):
    ref = make_reference(ledge_trace[0], ledge.robot)
    prob = build_relaxed_problem(ledge, ref, Q=400.0, R=np.diag([500.0, 1.0, 1.0, 1.0]))
    assert np.all(prob.Q == 400.0) and prob.Ru.tolist() == [500.0] and prob.Rv.tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(RelaxationError, match="R must be positive definite"):
        build_relaxed_problem(ledge, ref, R=[1.0, 0.0, 1.0, 1.0])
    with pytest.raises(RelaxationError, match="4 finite diagonal"):
        build_relaxed_problem(ledge, ref, R=[1.0, 1.0])
    with pytest.raises(RelaxationError, match="unknown mode"):
        build_relaxed_problem(ledge, ref, modes=("flat", "ramp"))


def test_mode_separation():
    F = np.zeros((2, 2, 4))
    F[1, 0, 3] = 2.0
    assert mode_separation(F, np.ones(4)).tolist() == [0.0, 2.0]
    assert np.all(np.isinf(mode_separation(F[:, :1], np.ones(4))))


@pytest.mark.slow
def test_relaxation_prefers_the_true_mode_on_a_short_trace(short_problem, ledge):
    """On [0.2, 0.28] s the slope mode is active after 0.247 s: its weight must rise there, and the impulse input
    must peak at the corner.  (At the optimum the weight stays near 0.3: just after the corner the two modes'
    fields differ little, so r_mode keeps it small; an unconverged 2-pass iterate had 0.75.)"""
    _, ref = short_problem
    res = relax(ledge, reference=ref)
    assert res.converged, res.message
    t = res.t_controls
    slope = res.weight_of("slope")
    assert np.mean(slope[t < 0.24]) < 0.02
    assert np.mean(slope[(t > 0.255) & (t < 0.275)]) > 0.2
    assert np.allclose(res.weights.sum(axis=1), 1.0)
    vs = np.linalg.norm(res.v * np.sqrt(np.diag(res.R)[1:]), axis=1)
    assert abs(t[np.argmax(vs)] - 0.247) <= 0.003
    assert res.cost <= res.history["cost"][0]


def test_step_jacobians_match_finite_differences(short_problem):
    """``M_k``, ``B_k`` (the Gauss-Newton model's dynamics) predict the exact rollout's response to a control
    perturbation to first order: the linear forward sweep equals central differences of the rollout."""
    prob, _ = short_problem
    u, v = _random_controls(prob, seed=4)
    X, lin = prob.rollout(u, v, prob.workspace())
    M, B = prob.control_jacobians(u, lin)
    rng = np.random.default_rng(5)
    du, dv = rng.normal(0.0, 0.1, u.shape), rng.normal(0.0, 5.0, v.shape)
    dw = np.concatenate((du, dv), axis=1)
    dX = np.zeros_like(X)
    for k in range(prob.K):
        dX[k + 1] = M[k] @ dX[k] + B[k] @ dw[k]
    eps = 1e-5
    ws = prob.workspace()
    fd = (prob.rollout(u + eps * du, v + eps * dv, ws)[0] - prob.rollout(u - eps * du, v - eps * dv, ws)[0]) / (2 * eps)
    assert np.allclose(dX, fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)))
    # the states-only rollout (line-search trial points) is the same trajectory
    assert np.allclose(prob.rollout(u, v, prob.workspace(), derivatives=False)[0], X, rtol=1e-12, atol=1e-12)


def test_gauss_newton_step_solves_the_dense_lq_problem(short_problem):
    """Away from the bounds the Riccati sweep gives the dense Gauss-Newton step ``-H^{-1} g`` (H = S^T W S + hR,
    S the state sensitivities), its first-order change is ``g . d`` (g the adjoint gradient) and its predicted
    decrease is the LQ model's."""
    prob, _ = short_problem
    K, nb, nx = prob.K, prob.N - 1, 2 * prob.n
    rng = np.random.default_rng(6)
    u, v = rng.uniform(0.45, 0.55, (K, nb)), rng.normal(0.0, 20.0, (K, prob.n))
    X, lin = prob.rollout(u, v, prob.workspace())
    # a reference near this rollout and a weak mode penalty keep the step inside the bounds
    prob = dataclasses.replace(prob, xr=X + rng.normal(0.0, 1e-3, X.shape), Ru=1e-3 * prob.Ru)
    X, lin = prob.rollout(u, v, prob.workspace())
    du, dv, pred = prob.gauss_newton_step(X, lin, u, v)
    assert np.all((u + du > 0) & (u + du < 1)), "the test needs an interior step"
    M, B = prob.control_jacobians(u, lin)
    m = nb + prob.n
    S = np.zeros((K + 1, nx, K * m))  # S[k] = dX_k / dw
    for k in range(K):
        S[k + 1] = M[k] @ S[k]
        S[k + 1][:, k * m:(k + 1) * m] += B[k]
    h = prob.h
    W = (h[:, None] * prob.Q)[:, :, None]
    Sx = S[1:]
    e = X[1:] - prob.xr[1:]
    Rw = np.tile(np.concatenate((prob.Ru, prob.Rv)), K) * np.repeat(h, m)
    w = np.concatenate((u, v), axis=1).ravel()
    H = np.einsum("kai,kaj->ij", Sx, W * Sx) + np.diag(Rw)
    g = np.einsum("kai,ka->i", Sx, (W[:, :, 0] * e)) + Rw * w
    d = np.linalg.solve(H, -g)
    step = np.concatenate((du, dv), axis=1).ravel()
    assert np.allclose(step, d, rtol=1e-6, atol=1e-8 * np.max(np.abs(d)))
    assert pred == pytest.approx(g @ d + 0.5 * d @ H @ d, rel=1e-8)
    # g is the adjoint gradient in the physical controls (the chain rule of the scaled variables undone)
    gz = prob.gradient(X, lin, u, v)
    assert gz @ (prob.join(u + du, v + dv) - prob.join(u, v)) == pytest.approx(g @ d, rel=1e-8)


def test_box_qp_matches_enumeration():
    """The per-step box QP of the clamped Riccati sweep against all 9 active sets of two bounded entries."""
    rng = np.random.default_rng(7)
    for _ in range(50):
        A = rng.normal(size=(4, 4))
        H = A @ A.T + 0.1 * np.eye(4)
        g = rng.normal(0.0, 2.0, 4)
        u = rng.uniform(0.0, 1.0, 2)
        d, free = _box_qp(H, g, u, 2)
        best = np.inf
        for lo0 in (None, 0.0, 1.0):
            for lo1 in (None, 0.0, 1.0):
                fix = {i: b for i, b in enumerate((lo0, lo1)) if b is not None}
                f = np.array([i not in fix for i in range(4)])
                dd = np.zeros(4)
                for i, b in fix.items():
                    dd[i] = b - u[i]
                dd[f] = np.linalg.solve(H[np.ix_(f, f)], -(g[f] + H[np.ix_(f, ~f)] @ dd[~f]))
                if np.all(u + dd[:2] >= -1e-12) and np.all(u + dd[:2] <= 1 + 1e-12):
                    best = min(best, 0.5 * dd @ H @ dd + g @ dd)
        assert 0.5 * d @ H @ d + g @ d == pytest.approx(best, rel=1e-9, abs=1e-12)
        assert np.all(u + d[:2] >= -1e-12) and np.all(u + d[:2] <= 1 + 1e-12)


@pytest.fixture(scope="module")
def noisy_ledge(ledge):
    """The shipped ledge at sigma = 0.005 rad (seed 1), smoothed with sigma_G = 5 samples, as in the examples."""
    from featloc.model.scenario import MeasurementSpec
    from featloc.simulation.simulate import simulate_trace

    trace, truth = simulate_trace(ledge, ledge.simulation.tau, noise=0.005, seed=1)
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    return sc, trace, truth


@pytest.mark.slow
def test_relax_converges_on_the_noisy_ledge_trace(noisy_ledge):
    """The issue's case: the 0.38 s trace (380 intervals) reaches a stationary point of the exact discrete
    problem: the Gauss-Newton model predicts < 1e-6 relative decrease, the exact projected gradient fell by more
    than 1e3 from the first exact evaluation, and the cost is far below the 3-pass sequential linearization's
    (2.57, not converged).  Starting from u = u_d, v = 0 (no warm start) gives the same point."""
    sc, trace, _ = noisy_ledge
    res = relax(sc, trace)
    assert res.converged and "predicted relative decrease" in res.message, res.message
    assert res.passes <= 15
    assert res.grad_norm < 1e-3 * res.history["grad_norm"][0]
    assert np.all(np.diff(res.history["cost"]) <= 0)
    old = relax(sc, trace, max_passes=3, max_iter=0)
    assert not old.converged and res.cost < 0.2 * old.cost
    cold = relax(sc, trace, max_passes=0)
    assert cold.converged and cold.cost == pytest.approx(res.cost, rel=1e-4)
    assert np.max(np.abs(cold.weights - res.weights)) < 0.05


@pytest.mark.slow
def test_relax_options_are_validated(short_problem, ledge):
    _, ref = short_problem
    with pytest.raises(RelaxationError, match="max_iter"):
        relax(ledge, reference=ref, max_iter=-1)
    with pytest.raises(RelaxationError, match=">= 1"):
        relax(ledge, reference=ref, max_passes=0, max_iter=0)
    res = relax(ledge, reference=ref, max_passes=1, max_iter=0)  # the sequential-linearization pass only
    assert res.passes == 1 and not res.converged and res.history["method"] == ["sequential linearization"]


def test_a_stiff_controller_at_500_hz_relaxes_with_half_the_heun_step():
    """MuJoCo mismatch trace seed 1 mm024 (``python -m benchmarks.mismatch.generate --seed 1``: a 3R arm at 500 Hz,
    noise-free, here with only the base joint measured).  Explicit Heun at the 2 ms sample step diverged at
    u = u_d, v = 0 (t = 0.318 s), and detection with no sequence raised.  ``substeps="auto"`` halves the step."""
    import featloc
    from featloc.estimation.reference import scenario_reference

    d = Path(__file__).parent / "data" / "mismatch_seed1_mm024"
    sc = featloc.load_scenario(d / "scenario.toml")
    blind = sc.replace(sequence=None, measurement=dataclasses.replace(
        sc.measurement, measured_joints=(sc.robot.joint_names[0],)))
    ref = scenario_reference(blind, featloc.read_trace(d / "trace.csv"))
    one, two = build_relaxed_problem(blind, ref), build_relaxed_problem(blind, ref, substeps=2)
    assert two.K == 2 * one.K and np.array_equal(two.t[::2], one.t)
    assert np.allclose(two.xr[::2], one.xr)

    def zeros(p):  # u = u_d, v = 0
        return np.zeros((p.K, p.N - 1)), np.zeros((p.K, p.n))

    with pytest.raises(FloatingPointError, match="diverged"):
        one.rollout(*zeros(one), one.workspace(), derivatives=False)
    assert np.all(np.isfinite(two.rollout(*zeros(two), two.workspace(), derivatives=False)[0]))
    with pytest.raises(RelaxationError, match="diverges at u = u_d"):
        relax(blind, reference=ref, substeps=1, max_passes=0, max_iter=1)
    res = relax(blind, reference=ref, max_passes=0, max_iter=2)
    assert res.t.size == two.t.size and np.isfinite(res.cost) and res.cost <= res.history["cost"][0]
    for bad in (0, 1.5, "2", "automatic"):
        with pytest.raises(RelaxationError, match="substeps must be an integer >= 1"):
            relax(blind, reference=ref, substeps=bad)


@pytest.mark.parametrize("failure", ["singular", "overflow"])
def test_a_failed_riccati_sweep_ends_the_gauss_newton_phase_honestly(short_problem, ledge, monkeypatch, failure):
    """Seen on a MuJoCo 3R finger with only the base joint measured (seed 1 mm013): the linearized relaxed
    dynamics grew so fast that the Riccati matrix reached 1e100, and numpy's solve raised "Singular matrix" out of
    ``detect``.  The relaxation must stop at its last iterate, not converged, and say why."""
    _, ref = short_problem

    def broken(self, X, lin, u, v):
        if failure == "singular":
            raise np.linalg.LinAlgError("Singular matrix")
        return np.zeros_like(u), np.full_like(v, np.inf), np.nan

    monkeypatch.setattr(RelaxedProblem, "gauss_newton_step", broken)
    res = relax(ledge, reference=ref, max_passes=1, max_iter=5)
    assert not res.converged and "Riccati sweep overflowed or became singular" in res.message
    assert res.history["method"] == ["sequential linearization"] and np.isfinite(res.cost)
