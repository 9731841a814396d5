"""The relaxed problem (eqs. 1-2): exact discrete adjoint gradient, linearization consistency, weights."""

from __future__ import annotations

import numpy as np
import pytest

from featloc.measurement import Trace, make_reference
from featloc.relaxation import RelaxationError, build_relaxed_problem, default_weights, mode_separation, relax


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


def _cost_and_grad(prob, z, lin=None):
    u, v = prob.split(z)
    X, ll = prob.rollout(u, v, linearization=lin)
    return prob.cost_terms(X, u, v)[0], prob.gradient(X, ll, u, v)


@pytest.mark.parametrize("linearized", [False, True])
def test_adjoint_gradient_matches_finite_differences(short_problem, linearized):
    """The discrete adjoint is the exact gradient of the discretized cost (exact and linearized fields)."""
    prob, _ = short_problem
    u, v = _random_controls(prob)
    z = prob.join(u, v)
    lin = prob.rollout(u, v)[1] if linearized else None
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
    X, lin = prob.rollout(u, v)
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


def test_relaxation_prefers_the_true_mode_on_a_short_trace(short_problem, ledge):
    """On [0.2, 0.28] s the slope mode is active after 0.247 s: its weight must dominate there, and the
    impulse input must peak at the corner."""
    _, ref = short_problem
    res = relax(ledge, reference=ref, max_passes=2)
    t = res.t_controls
    slope = res.weight_of("slope")
    assert np.mean(slope[t < 0.24]) < 0.2
    assert np.mean(slope[(t > 0.255) & (t < 0.275)]) > 0.6
    assert np.allclose(res.weights.sum(axis=1), 1.0)
    vs = np.linalg.norm(res.v * np.sqrt(np.diag(res.R)[1:]), axis=1)
    assert abs(t[np.argmax(vs)] - 0.247) <= 0.003
    assert res.cost <= res.history["cost"][0]
