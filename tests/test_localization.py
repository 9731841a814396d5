"""The optimizer against known truth on simulated data, its honesty about failure, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import LEDGE

from featloc.cli.main import main
from featloc.estimation.localization import localize
from featloc.estimation.results import LocalizationError
from featloc.estimation.solver import modified_hessian
from featloc.io.files import read_trace
from featloc.model.scenario import MeasurementSpec


@pytest.fixture(scope="module")
def noise_free_result(ledge, ledge_trace):
    trace, truth = ledge_trace
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    # step_tol=None: the paper's gradient test only, so that the Newton phase's quadratic convergence shows
    return localize(ledge, trace, [0.27, 0.35], delta0, substeps=2, step_tol=None), truth


def test_noise_free_positions_only_reach_the_truth_within_0_1_ms(ledge, ledge_trace):
    """With Q on the positions only ([measurement] velocity_weight = 0) both impulse times are within the issue's
    1e-4 s of the truth: with Q = I the spline's velocity across the jump (off by about the jump) leaves tau_2
    0.19 ms early (test below), the positions' spline error is dt times smaller.  Without the velocity terms J
    and its gradient are ~1000x smaller too: at tol 1e-6 the run stopped with tau_2 0.69 ms off (J is flat there
    and Newton crosses the 0.5 ms RK4 cells), so tol is 1e-7 (seen: +0.010 / +0.002 ms in 13 iterations)."""
    trace, truth = ledge_trace
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=0.0, velocity_weight=0.0))
    res = localize(sc, trace, [0.27, 0.35], truth.delta + 0.05 * np.sign(truth.delta), substeps=2, tol=1e-7)
    assert res.converged, res.reason
    assert res.iterations <= 16
    assert np.all(np.abs(res.tau - truth.tau) < 1e-4), res.tau - truth.tau
    assert res.history["method"][-2] == "newton"
    assert np.all(np.isfinite(res.tau_std)) and np.all(res.tau_std > 0)


def test_noise_free_converges_to_truth(noise_free_result):
    """Section III: from tau0 = (0.270, 0.350) to the truth (0.247, 0.329), ending in Newton steps."""
    res, truth = noise_free_result
    assert res.converged, res.reason
    assert res.grad_norm < 1e-5
    assert res.iterations <= 20
    assert abs(res.tau[0] - truth.tau[0]) < 1e-4
    # the second (convex) corner carries a ~20x weaker impulse; its estimate is less sharp
    assert abs(res.tau[1] - truth.tau[1]) < 5e-4
    assert res.history["method"][-2] == "newton"
    # quadratic convergence in the Newton phase: the last steps square the gradient norm (roughly)
    g = np.asarray(res.history["grad_norm"])
    assert g[-1] < 1e-3 * g[-3]
    for f, pos in zip(res.features, truth.positions, strict=True):
        assert np.linalg.norm(f.position - pos) < 1e-3  # within 1 mm
    assert [(f.from_mode, f.to_mode) for f in res.features] == [("flat", "slope"), ("slope", "flat")]


def test_the_step_rule_stops_where_the_gradient_rule_would(ledge, ledge_trace, noise_free_result):
    """The default also stops on a Newton step below 0.01 standard errors: no later, at a point within a
    thousandth of a standard error of the gradient rule's (whichever rule stops it here)."""
    plain, truth = noise_free_result
    trace, _ = ledge_trace
    res = localize(ledge, trace, [0.27, 0.35], truth.delta + 0.05 * np.sign(truth.delta), substeps=2)
    assert res.converged, res.reason
    assert res.iterations <= plain.iterations
    assert np.all(np.abs(res.tau - plain.tau) < 1e-3 * res.tau_std)


@pytest.mark.slow
def test_noisy_trace_converges(ledge, ledge_trace):
    """sigma = 0.005 rad, smoothed (sigma_G = 5 samples) and splined: converges, within 10 ms of the truth
    (seed 4 gives 7 ms on the first corner: the noisy accuracy is worse than the paper's, see issue 3)."""
    from featloc.model.scenario import MeasurementSpec
    from featloc.simulation.noise import add_noise

    trace, truth = ledge_trace
    noisy = add_noise(trace, 0.005, seed=4)
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)  # as in the paper; see test_default_delta0 below
    res = localize(sc, noisy, [0.27, 0.35], delta0, substeps=2)
    assert res.converged, res.reason
    assert np.all(np.abs(res.tau - truth.tau) < 1e-2)
    assert np.all(np.isfinite(res.tau_std)) and np.all(res.tau_std > 0)


def test_non_convergence_is_reported(ledge, ledge_trace):
    trace, truth = ledge_trace
    res = localize(ledge, trace, [0.27, 0.35], max_iter=2)
    assert not res.converged
    assert "maximum number of iterations" in res.reason
    assert np.all(np.isfinite(res.tau)) and 0 < res.tau[0] < res.tau[1] < 0.38


@pytest.mark.parametrize("tau0,msg", [([0.35, 0.27], "strictly increasing"), ([0.27, 0.27], "strictly increasing"),
                                      ([0.27, 0.5], "inside the horizon"), ([0.27], "expected 2 impulse times")])
def test_bad_initial_times(ledge, ledge_trace, tau0, msg):
    with pytest.raises(ValueError, match=msg):
        localize(ledge, ledge_trace[0], tau0)


def test_bad_delta0_shape(ledge, ledge_trace):
    with pytest.raises(LocalizationError, match="delta0 must have shape"):
        localize(ledge, ledge_trace[0], [0.27, 0.35], np.zeros((2, 2)))


def test_modified_hessian_replaces_non_positive_eigenvalues():
    H = np.diag([4.0, -2.0, 1e-20])
    Hs, pd = modified_hessian(H)
    assert not pd
    assert np.allclose(np.linalg.eigvalsh(Hs), [1.0, 1.0, 4.0])
    assert modified_hessian(np.diag([3.0, 2.0]))[1]


def test_cli_simulate_and_localize(tmp_path, capsys):
    trace_csv, truth_json, out_json = tmp_path / "t.csv", tmp_path / "truth.json", tmp_path / "r.json"
    assert main(["simulate", str(LEDGE), "--tau", "0.247,0.329", "--out", str(trace_csv),
                 "--truth", str(truth_json)]) == 0
    truth = json.loads(truth_json.read_text())
    assert truth["tau"] == [0.247, 0.329]
    before = trace_csv.read_bytes()
    code = main(["localize", str(LEDGE), str(trace_csv), "--tau0", "0.27,0.35", "--json", str(out_json)])
    assert code == 0
    assert trace_csv.read_bytes() == before  # inputs are never modified
    res = json.loads(out_json.read_text())
    for key in ("sequence", "tau", "delta", "tau_std", "features", "cost", "grad_norm", "iterations",
                "converged", "history", "elapsed_s"):
        assert key in res
    assert res["converged"] is True
    assert abs(res["features"][0]["time"] - 0.247) < 1e-3
    assert set(res["features"][0]) >= {"time", "position", "from", "to"}
    assert len(read_trace(trace_csv).t) == 381


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["localize", str(LEDGE), str(tmp_path / "missing.csv"), "--tau0", "0.27,0.35"]) == 2
    err = capsys.readouterr().err
    assert "missing.csv" in err and "Traceback" not in err
    code = main(["localize", str(LEDGE), str(tmp_path / "missing.csv"), "--tau0", "0.27,0.35", "--max-iter", "1"])
    assert code == 2


def test_cli_non_convergence_exit_status(tmp_path, capsys):
    trace_csv, out_json = tmp_path / "t.csv", tmp_path / "r.json"
    main(["simulate", str(LEDGE), "--out", str(trace_csv)])
    code = main(["localize", str(LEDGE), str(trace_csv), "--tau0", "0.27,0.35", "--max-iter", "1",
                 "--json", str(out_json)])
    assert code == 1
    assert "not converged" in capsys.readouterr().err
    assert json.loads(out_json.read_text())["converged"] is False


def test_no_impulse_hypothesis(ledge):
    """A flat-only trace with the one-mode sequence: nothing to optimize, a converged result, no feature."""
    from featloc.simulation.simulate import simulate_trace

    trace, _ = simulate_trace(ledge, [], sequence=("flat",))
    res = localize(ledge, trace, [], sequence=("flat",))
    assert res.converged and res.features == [] and res.tau.size == 0
    assert res.cost < 1e-3


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    """The README's main job: detection + localization of the noisy ledge, files written."""
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "detected (geometric) sequence flat -> slope -> flat" in out
    res = json.loads((tmp_path / "demo" / "result.json").read_text())
    truth = json.loads((tmp_path / "demo" / "truth.json").read_text())
    assert res["converged"] and np.all(np.abs(np.array(res["tau"]) - truth["tau"]) < 5e-3)
    times = np.array([f["time"] for f in res["features"]])
    positions = np.array([f["position"] for f in res["features"]])
    assert np.all(np.abs(times - truth["tau"]) < 0.015), times - truth["tau"]
    assert np.all(np.linalg.norm(positions - np.array(truth["positions"]), axis=1) < 5e-4)
    assert (tmp_path / "demo" / "localization.png").stat().st_size > 10_000
    # how the times were obtained is printed and kept with the result
    assert res["detection"]["method"] == "geometric"
    assert res["detection"]["choice"].startswith("times: ") and f"features: {res['detection']['choice']}" in out


def test_a_stall_is_polished_on_a_finer_grid(ledge, ledge_trace):
    """A stall continues from where it stopped with twice the RK4 steps per sample; the history runs on.
    The stall is forced here (any relative change below 1 counts as no progress); the polish converges."""
    trace, truth = ledge_trace
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    # the exact Hessian from the start: its Newton steps bring |DJ| under 100 tol before the forced stall
    res = localize(ledge, trace, [0.25, 0.332], delta0, substeps=1, stall_rtol=1.0, stall_iterations=2,
                   tol=1e-4, hessian_model="exact")  # a polish needs |DJ| < 100 tol
    assert res.converged and "after refining to 2 RK4 steps per sample on a stall" in res.reason
    sub = res.history["substeps"]
    assert sub[0] == 1 and sub[-1] == 2 and sorted(sub) == sub
    assert all(len(v) == len(sub) for v in res.history.values())
    assert res.iterations == len(sub) - 1
    never = localize(ledge, trace, [0.25, 0.332], delta0, substeps=1, stall_rtol=1.0, stall_iterations=2,
                     tol=1e-4, refine_on_stall=0, hessian_model="exact")
    assert not never.converged and never.reason.startswith("stalled")
    assert set(never.history["substeps"]) == {1} and "refining" not in never.reason


def test_a_failure_says_when_impulse_times_collapse():
    """At sigma = 0.1 rad a few runs press two impulse times together at the line search's minimum gap (seen:
    0.2666 and 0.2676 s); the reason says so instead of blaming the integration step."""
    from featloc.estimation.solver import _collapsed

    assert "tau_1 and tau_2 are pressed together at the minimum gap (1 ms)" in _collapsed(
        np.array([0.2666, 0.2676]), 0.0, 0.38, 0.001)
    assert "tau_2 and the end of the trace" in _collapsed(np.array([0.2, 0.3795]), 0.0, 0.38, 0.001)
    assert _collapsed(np.array([0.247, 0.329]), 0.0, 0.38, 0.001) == ""


def test_no_feature_hypothesis_takes_steepest_descent_steps(ledge, ledge_trace):
    """K = 0 with x0 fitted (a smoothed trace): the parameters are x0 alone, and a steepest-descent step must
    not look for impulse times to cap (found by the model-order study: it raised on an empty array)."""
    from featloc.model.scenario import MeasurementSpec
    from featloc.simulation.noise import add_noise

    trace, _ = ledge_trace
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    res = localize(sc, add_noise(trace, 0.005, seed=2), [], np.zeros((0, 3)), sequence=("flat",),
                   steepest_descent_iterations=3, max_iter=3)
    assert res.tau.size == 0 and np.isfinite(res.cost)
    assert res.history["method"][:3] == ["steepest"] * 3


def test_a_hessian_that_overflowed_falls_back_to_steepest_descent(ledge, ledge_trace, monkeypatch):
    """Found by the model-order study: a non-finite Hessian made a NaN Newton step and the cost check raised
    'impulse times must be finite'.  The optimizer must take a steepest-descent step instead."""
    from featloc.estimation.problem import LocalizationProblem, build_problem
    from featloc.estimation.reference import make_reference
    from featloc.estimation.solver import optimize

    trace, truth = ledge_trace
    pb = build_problem(ledge, make_reference(trace, ledge.robot), substeps=1)
    real = LocalizationProblem.derivatives

    def broken(self, p, hessian=True, ws=None, traj=None):
        traj, res = real(self, p, hessian, ws, traj)
        if res.hess is not None:
            res.hess = np.full_like(res.hess, np.nan)
        return traj, res

    monkeypatch.setattr(LocalizationProblem, "derivatives", broken)
    p, info = optimize(pb, [0.25, 0.332], truth.delta, max_iter=2)
    assert info["history"]["method"][:2] == ["steepest", "steepest"]
    assert np.all(np.isfinite(p)) and info["history"]["cost"][-1] < info["history"]["cost"][0]


def test_a_gradient_that_overflows_stops_the_fit_without_a_numpy_warning(ledge, ledge_trace, monkeypatch):
    """Seen on a partial-kinematics window fit (MuJoCo mismatch seed 0 mm033, at twice the steps): the gradient's
    norm overflowed, and numpy printed "overflow encountered in dot" before optimize stopped on it.  The stop is
    the right outcome (a fit running away), reported as such; the warning was noise."""
    import warnings

    from featloc.estimation.problem import LocalizationProblem, build_problem
    from featloc.estimation.reference import make_reference
    from featloc.estimation.solver import optimize

    trace, truth = ledge_trace
    pb = build_problem(ledge, make_reference(trace, ledge.robot), substeps=1)
    real = LocalizationProblem.derivatives

    def huge(self, p, hessian=True, ws=None, traj=None):
        traj, res = real(self, p, hessian, ws, traj)
        res.grad = np.full_like(res.grad, 1e300)  # finite entries whose squares overflow
        return traj, res

    monkeypatch.setattr(LocalizationProblem, "derivatives", huge)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        p, info = optimize(pb, [0.25, 0.332], truth.delta, max_iter=2)
    assert not info["converged"] and info["reason"] == "cost or gradient became non-finite"
    assert info["history"]["grad_norm"] == [np.inf]


def _stress_case(ledge, seed: int):
    """A trace of the stress study (examples/stress_study.py): sigma = 0.1 rad, smoothed with sigma_G = 5."""
    from featloc.model.scenario import MeasurementSpec
    from featloc.simulation.simulate import simulate_trace

    trace, truth = simulate_trace(ledge, ledge.simulation.tau, noise=0.1, seed=seed)
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    return sc, trace, truth.delta + 0.05 * np.sign(truth.delta)


@pytest.mark.slow
def test_quasi_newton_steps_do_not_jump_in_tau(ledge):
    """Stress study, seed 1035: one quasi-Newton step (indefinite Hessian) moved tau_2 by 83 ms onto tau_1 and
    the run ended with the two pressed together.  Such steps are now capped in tau like a steepest-descent
    trial (``max_tau_step``, 2 % of the horizon), and the run converges with the impulses apart."""
    sc, trace, delta0 = _stress_case(ledge, 1035)
    res = localize(sc, trace, [0.270, 0.350], delta0)
    assert res.converged and res.tau[1] - res.tau[0] > 0.03
    moves = np.abs(np.diff(np.array(res.history["tau"]), axis=0)).max(axis=1)
    quasi = [i for i, m in enumerate(res.history["method"][:-1]) if m == "quasi-newton"]
    assert quasi and all(moves[i] <= 0.02 * 0.38 * (1 + 1e-9) for i in quasi)


@pytest.mark.slow
def test_a_fit_crawling_along_x0_finishes_tau_and_delta_with_x0_held(ledge):
    """Stress study, seed 1060: the joint fit of (tau, delta, x0) crawls along a stiff direction of x0 (its
    gradient stays at 1 .. 500 while J changes by 1e-6 per iteration) and does not converge.  The
    impulse parameters are then finished with x0 held at its fit; the result must be a stationary point of J in
    tau at that x0, checked here on the cost itself, independently of the adjoints."""
    import dataclasses

    from featloc.estimation.problem import build_problem
    from featloc.estimation.reference import make_reference

    sc, trace, delta0 = _stress_case(ledge, 1060)
    # (at 30 iterations, since D1^2 f is evaluated at the RK4 midpoints, the held-x0 finish from where the joint
    # fit stopped does not converge in its 20 iterations; at the default 60 it does, in 2)
    res = localize(sc, trace, [0.270, 0.350], delta0)
    assert res.converged and "with x0 held at its fit" in res.reason
    # converged by the gradient rule or the step rule (a Newton step below 0.01 standard errors)
    assert ("gradient norm" in res.reason or "standard errors" in res.reason) and res.hessian.shape == (8, 8)
    assert np.all(np.isfinite(res.tau_std)) and np.all(res.tau_std > 0)
    ref = make_reference(trace, sc.robot, smoothing_sigma=5.0, measured_joints=sc.measurement.measured_joints)
    pb = dataclasses.replace(build_problem(sc, ref, substeps=2), x0=res.x0)
    p = pb.pack(res.tau, res.delta)
    J = pb.cost(p)
    for k in range(2):  # a minimum in each tau at the 10 us scale (the adjoint gradient's own error is ~1e-4)
        e = np.zeros_like(p)
        e[k] = 1e-5
        up, down = pb.cost(p + e), pb.cost(p - e)
        assert up > J and down > J
        # the Newton step of the cost's own differences is far below the standard error
        g, h = (up - down) / 2e-5, (up - 2 * J + down) / 1e-10
        assert abs(g / h) < 0.01 * res.tau_std[k], (g, h, res.tau_std[k])


@pytest.mark.slow
def test_continuation_in_the_smoothing_escapes_the_start(ledge):
    """Stress study, seed 1003 (sigma = 0.1 rad): the plain fit from tau0 = (0.270, 0.350) leaves tau_1 at
    +25.9 ms, near its start; fitting the trace smoothed with sigma_G = 15 samples first brings it within 5 ms."""
    sc, trace, delta0 = _stress_case(ledge, 1003)
    res = localize(sc, trace, [0.270, 0.350], delta0, continuation=(15,))
    assert res.converged and abs(res.tau[0] - 0.247) < 5e-3
    assert not np.allclose(res.tau0, [0.270, 0.350])  # the final fit started from the smoothed fit
    with pytest.raises(LocalizationError, match="continuation widths must be numbers > 0"):
        localize(sc, trace, [0.270, 0.350], delta0, continuation=(0,))


@pytest.mark.slow
def test_a_newton_step_far_below_the_standard_errors_is_convergence(ledge, ledge_trace):
    """At sigma = 0.05 rad the gradient sits above tol at its integration-error floor, where the line search
    only backtracks; the step rule stops there instead, at the point the gradient-only run reaches later."""
    from featloc.model.scenario import MeasurementSpec
    from featloc.simulation.noise import add_noise

    trace, truth = ledge_trace
    sc = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    noisy = add_noise(trace, 0.05, seed=0)
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    ruled = localize(sc, noisy, [0.27, 0.35], delta0, substeps=2)
    plain = localize(sc, noisy, [0.27, 0.35], delta0, substeps=2, step_tol=None)
    assert ruled.converged and "standard errors" in ruled.reason, ruled.reason
    assert "standard errors" not in plain.reason
    assert ruled.iterations < plain.iterations
    assert np.all(np.abs(ruled.tau - plain.tau) < 0.05 * ruled.tau_std)
    with pytest.raises(LocalizationError, match="step_tol must be"):
        localize(sc, noisy, [0.27, 0.35], delta0, step_tol=-1.0)


@pytest.mark.slow
def test_gauss_newton_reaches_the_exact_hessians_minimum(ledge, ledge_trace):
    trace, truth = ledge_trace
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    exact = localize(ledge, trace, [0.27, 0.35], delta0, substeps=2)
    gn = localize(ledge, trace, [0.27, 0.35], delta0, substeps=2, hessian_model="gauss-newton")
    assert exact.converged and gn.converged, (exact.reason, gn.reason)
    np.testing.assert_allclose(gn.tau, exact.tau, atol=1e-6)
    np.testing.assert_allclose(gn.tau_std, exact.tau_std, rtol=0.2)
    with pytest.raises(LocalizationError, match="hessian_model"):
        localize(ledge, trace, [0.27, 0.35], delta0, hessian_model="bfgs")


def test_auto_hessian_ends_on_the_exact_hessian(ledge, ledge_trace):
    """hessian_model="auto" (the default) sweeps Gauss-Newton first and the exact Omega at the end, so that the
    Hessian at the result (the standard errors) is the exact one whichever rule stopped it."""
    from featloc.estimation.adjoints import sensitivities

    trace, truth = ledge_trace
    res = localize(ledge, trace, truth.tau + 0.003)
    assert res.converged, res.reason
    assert res.history["hessian"][0] == "gauss-newton" and len(res.history["hessian"]) == len(res.history["cost"])
    pb = res.problem
    exact = sensitivities(pb.system, res.trajectory, pb.reference, pb.loss, True, initial_state=pb.estimate_x0)
    np.testing.assert_allclose(res.hessian, exact.hess, rtol=1e-10, atol=0)


def test_auto_hessian_switches_when_tau_and_delta_settle_whatever_x0(ledge, monkeypatch):
    """"auto" takes the exact Hessian at the first iteration whose Newton step is under AUTO_SWITCH standard
    errors in every impulse time and impulse, even while a fitted x0 still moves by more: Gauss-Newton approaches
    x0 linearly (the Section III ledge at sigma = 0.05, seed 0: x0 then still moves by about 4 standard errors)."""
    import featloc.estimation.solver as solver
    from featloc.detection.geometric import fit_geometry
    from featloc.simulation.simulate import simulate_trace

    scn = ledge.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    trace, _ = simulate_trace(scn, scn.simulation.tau, noise=0.05, seed=0)
    steps = []  # (|z| / se per parameter, positive definite) of each Newton step computed
    newton_step = solver._newton_step

    def recording(H, g, J, dof, threshold, replacement):
        z, pd, se = newton_step(H, g, J, dof, threshold, replacement)
        steps.append((np.abs(z) / se if se is not None else np.full(z.size, np.inf), pd))
        return z, pd, se

    monkeypatch.setattr(solver, "_newton_step", recording)
    res = localize(scn, trace, fit_geometry(scn, trace, sequence="scenario").tau)
    assert res.converged, res.reason
    n_td = res.problem.n_tau_delta
    assert res.problem.estimate_x0 and n_td < res.problem.n_params
    i = res.history["hessian"].index("exact")  # the iteration whose step was the first exact one
    assert all(np.max(r[:n_td]) >= solver.AUTO_SWITCH or not pd for r, pd in steps[:i]), steps[:i]
    r, pd = steps[i]  # the Gauss-Newton step that triggered the switch (steps[i + 1] is its exact redo)
    td, x0 = np.max(r[:n_td]), np.max(r[n_td:])
    assert pd and td < solver.AUTO_SWITCH
    assert x0 > solver.AUTO_SWITCH, "this trace no longer exercises the rule: x0 had settled too"
