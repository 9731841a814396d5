"""The sandwich covariance (featloc.uncertainty): the reference as a linear map of the raw samples, the
noise Jacobian of the gradient against brute force, the formula on a linear least-squares toy, and the result
fields on the Section III problem."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter1d

from featloc.estimation.localization import localize
from featloc.estimation.problem import build_problem
from featloc.estimation.reference import Reference, make_reference, scenario_reference
from featloc.estimation.uncertainty import (
    ReferenceOperator,
    UncertaintyError,
    reference_gradient,
    sandwich_covariance,
    sandwich_from,
)
from featloc.io.trace import Trace
from featloc.model.scenario import MeasurementSpec
from featloc.simulation.noise import add_noise


@pytest.fixture(scope="module")
def noisy(ledge, ledge_trace):
    """The Section III ledge, sigma = 0.01 rad, smoothed (sigma_G = 5 samples), localized (x0 fitted)."""
    trace, truth = ledge_trace
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    noisy = add_noise(trace, 0.01, seed=7)
    res = localize(sc, noisy, [0.27, 0.35], truth.delta + 0.05 * np.sign(truth.delta), substeps=2)
    return sc, noisy, res


def test_operator_reproduces_the_reference(ledge, ledge_trace):
    """S y is the reference (filter sigma_G = 5, quintic spline and its derivative) to 1e-10, at samples,
    between them and at the ends; also for a cubic spline and a mixing measured-to-model map."""
    trace, _ = ledge_trace
    noisy = add_noise(trace, 0.05, seed=3)
    t = np.concatenate((np.linspace(noisy.t0, noisy.tf, 1001), noisy.t[:5], [noisy.tf]))
    ref = make_reference(noisy, ledge.robot, smoothing_sigma=5.0)
    op = ReferenceOperator(ref)
    assert np.max(np.abs(op.apply(t) - ref(t))) < 1e-10
    S = op.matrix(t[:40])
    assert np.max(np.abs(S @ np.asarray(noisy.q).ravel() - ref(t[:40]).ravel())) < 1e-10
    C = np.array([[1.0, 0.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.5, 1.0]])  # like an absolute elbow encoder
    samples = Trace(noisy.t, gaussian_filter1d(np.asarray(noisy.q) @ C.T, 2.5, axis=0, mode="nearest"),
                    noisy.joint_names)
    ref3 = Reference(samples, spline_degree=3, raw=noisy, smoothing_sigma=2.5, q_from_measured=C)
    assert np.max(np.abs(ReferenceOperator(ref3).apply(t) - ref3(t))) < 1e-10
    # the transpose: <S^T R, y> = <R, S y>
    R = np.random.default_rng(0).normal(size=(t.size, 6))
    assert np.isclose(np.sum(ReferenceOperator(ref3).transpose_apply(t, R) * noisy.q), np.sum(R * ref3(t)),
                      rtol=1e-10)


def test_no_raw_trace_is_refused(ledge_trace):
    trace, _ = ledge_trace
    with pytest.raises(UncertaintyError, match="raw trace"):
        ReferenceOperator(Reference(trace))


def test_sandwich_formula_on_linear_least_squares():
    """Linear least squares ``min |A p - S y|^2_W``: with no filter and W = I the sandwich is sigma^2 H^-1
    exactly (Gauss-Newton H = A^T A); with a Gaussian filter it matches a brute-force Monte Carlo, which
    sigma^2 H^-1 times any one scalar cannot match in both parameters."""
    rng = np.random.default_rng(1)
    N = 200
    # p = (offset, amplitude of a one-sample-wide bump): a filter leaves the offset's error as it is, but
    # averages the bump's noise over ~2 sqrt(pi) sigma_G samples (as the impulses are local features)
    A = np.column_stack((np.ones(N), np.exp(-0.5 * ((np.arange(N) - 80) / 1.0) ** 2)))
    sigma = 0.1
    H = A.T @ A
    B = -A.T  # d/dp (dJ/dy) for S = I
    np.testing.assert_allclose(sandwich_from(H, B, sigma**2), sigma**2 * np.linalg.inv(H), rtol=1e-12)
    F = gaussian_filter1d(np.eye(N), 5.0, axis=0, mode="nearest")
    B = -A.T @ F
    cov = sandwich_from(H, B, sigma**2)
    eps = rng.normal(0, sigma, size=(20000, N))
    p_hat = np.linalg.solve(H, A.T @ (F @ eps.T)).T
    mc = np.cov(p_hat.T)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(mc)), rtol=0.03)
    naive = np.sqrt(np.diag(sigma**2 * np.linalg.inv(H)))
    ratio = np.sqrt(np.diag(mc)) / naive
    assert ratio[0] > 0.9 and ratio[1] < 0.5  # no single scalar fixes sigma^2 H^-1 here


@pytest.mark.slow
def test_noise_jacobian_matches_brute_force(noisy):
    """Columns of B = d(dJ/dp)/dy against central differences of the adjoint gradient when one raw sample is
    perturbed and the reference rebuilt: the quadrature of dJ/dy is the cost's."""
    sc, trace, res = noisy
    problem = res.problem
    assert problem.estimate_x0
    p = problem.pack(res.tau, res.delta, res.x0)
    op = ReferenceOperator(problem.reference)
    ws = problem.system.workspace()
    # dJ/dy itself against a finite difference of J
    g_y = reference_gradient(op, problem.trajectory(p, ws), problem.weights)
    y = np.array(trace.q)

    def problem_at(yy):
        r = scenario_reference(sc, Trace(trace.t, yy, trace.joint_names))
        return dataclasses.replace(problem, reference=r)

    B = res.sandwich().jacobian  # gradient_noise_jacobian(problem, p), computed once per module
    n = y.shape[1]
    for s, j in ((2, 0), (246, 2), (330, 1)):  # near the start and at both impulses
        h = 1e-5
        yp, ym = y.copy(), y.copy()
        yp[s, j] += h
        ym[s, j] -= h
        dJ = (problem_at(yp).cost(p, ws) - problem_at(ym).cost(p, ws)) / (2 * h)
        assert abs(dJ - g_y[s * n + j]) < 1e-4 * max(abs(dJ), 1e-3)
        col = (problem_at(yp).derivatives(p, hessian=False, ws=ws)[1].grad
               - problem_at(ym).derivatives(p, hessian=False, ws=ws)[1].grad) / (2 * h)
        assert np.linalg.norm(B[:, s * n + j] - col) < 1e-3 * np.linalg.norm(col)


@pytest.mark.slow
def test_result_fields_on_section3(noisy):
    """By default tau_std is the Hessian formula's and the sandwich comes on request; both finite and positive,
    the noise SD estimated near the truth (0.01 rad), to_dict JSON-ready with the old keys."""
    _, _, res = noisy
    assert res.converged, res.reason
    assert res.std_method == "hessian"  # the sandwich on request (here maybe already by another test)
    np.testing.assert_array_equal(res.tau_std, res.tau_std_hessian)
    nc = res.sandwich()
    assert nc is not None and nc.x0 == "estimated", res.sandwich_note
    assert "x0 fitted" in res.sandwich_note
    for a in (res.tau_std, res.tau_std_hessian, res.tau_std_sandwich, res.delta_std_sandwich):
        assert np.all(np.isfinite(a)) and np.all(a > 0)
    assert 0.008 < res.noise_sigma < 0.012
    assert res.sandwich() is nc  # cached
    assert [f.time_std for f in res.features] == pytest.approx(res.tau_std.tolist())
    d = json.loads(json.dumps(res.to_dict()))
    for key in ("tau_std", "delta_std", "tau_std_hessian", "tau_std_sandwich", "std_method", "noise_sigma",
                "residual_variance", "residual_correlation_time"):
        assert key in d
    assert d["tau_std_sandwich"] == pytest.approx(res.tau_std_sandwich.tolist())


def test_std_method_sandwich_reports_it(noisy, monkeypatch):
    """With std="sandwich" the result's tau_std, covariance and features' SDs are the sandwich's, and the result
    says so; without a raw trace it falls back to the Hessian formula and says why; other values are refused."""
    from featloc.estimation import localization, results

    sc, trace, res = noisy
    with pytest.raises(localization.LocalizationError, match="std must be"):
        localization.localize(sc, trace, res.tau0, std="bootstrap")
    problem = res.problem
    real = results.sandwich_at
    res.sandwich()  # computed (and cached on res) before the module's function is replaced

    def cached(pb, p, H):  # the module's sandwich at this result, computed once
        return (res.sandwich(), res.sandwich_note) if pb is problem else real(pb, p, H)

    monkeypatch.setattr(results, "sandwich_at", cached)
    p = problem.pack(res.tau, res.delta, res.x0)
    traj, adj = problem.derivatives(p)
    info = {"trajectory": traj, "adjoint": adj, "iterations": 0, "converged": True, "reason": "", "history": {}}
    r2 = localization._result(sc, problem, p, res.tau0, res.delta0, info, 0.0, std_method="sandwich")
    assert r2.std_method == "sandwich" and r2.std_note.startswith("sandwich")
    np.testing.assert_array_equal(r2.tau_std, r2.tau_std_sandwich)
    assert not np.allclose(r2.tau_std, r2.tau_std_hessian, rtol=0.01)
    assert [f.time_std for f in r2.features] == pytest.approx(r2.tau_std.tolist())
    bare = dataclasses.replace(problem, reference=Reference(problem.reference.samples, problem.reference.weights))
    r3 = localization._result(sc, bare, p, res.tau0, res.delta0, info, 0.0, std_method="sandwich")
    assert r3.std_method == "hessian" and "raw trace" in r3.std_note
    np.testing.assert_array_equal(r3.tau_std, r3.tau_std_hessian)


@pytest.mark.slow
def test_sandwich_with_x0_from_the_reference(noisy):
    """x0 = x_r(t0) (not fitted): the sandwich includes the noise of x0 through H[p, x0]; the covariance is over
    (tau, delta) only."""
    sc, trace, res = noisy
    ref = scenario_reference(sc, trace)
    problem = build_problem(sc, ref, substeps=2, estimate_x0=False)
    p = problem.pack(res.tau, res.delta)
    nc = sandwich_covariance(problem, p)
    assert nc.x0 == "reference"
    assert nc.cov.shape == (p.size, p.size)
    assert np.all(np.isfinite(nc.std)) and np.all(nc.std > 0)
