"""The public API's shape: scipy's result names, detection's fit/predict, the moved module names, bundled data,
the backend chosen by argument, and the warning when a mode has no native kernel."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

import featloc
from featloc.backend.python import PYTHON
from featloc.backend.select import backend_of, resolve
from featloc.detection import Detector, detect
from featloc.detection import relaxation as relaxation_module
from featloc.estimation.problem import build_problem
from featloc.estimation.reference import make_reference
from featloc.model.dynamics import ModeDynamics
from featloc.model.hybrid import HybridSystem, ImpulseMap, simulate
from featloc.resources import bundled_path, demo_scenario


@pytest.fixture(scope="module")
def fit(ledge, ledge_trace):
    trace, truth = ledge_trace
    return featloc.localize(ledge, trace, tau0=truth.tau + np.array([0.01, -0.01])), truth


@pytest.mark.slow
def test_result_answers_to_scipy_names(fit):
    res, _ = fit
    assert res.success is res.converged and res.nit == res.iterations and res.message == res.reason
    assert res.fun == res.cost
    np.testing.assert_array_equal(res.x[:2], res.tau)
    np.testing.assert_array_equal(res.x[2:], res.delta.ravel())
    assert res.jac.shape == res.x.shape and np.linalg.norm(res.jac) == pytest.approx(res.grad_norm)
    assert res.hess is res.hessian and res.hess.shape == (res.x.size, res.x.size)


@pytest.mark.slow
def test_detector_relaxes_once_and_predicts_with_several_thresholds(ledge, ledge_trace, monkeypatch):
    trace, truth = ledge_trace
    calls = []
    real = relaxation_module.relax

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr("featloc.detection.detector.relax", counting)
    det = Detector(ledge.with_sequence(None)).fit(trace)
    assert len(calls) == 1
    a = det.predict(threshold=0.5)
    b = det.predict(threshold=0.2)
    c = det.predict(sequence=("flat", "slope", "flat"))
    assert len(calls) == 1  # predictions read the one relaxation
    assert a.relaxation is b.relaxation is det.relaxation_
    assert a.sequence == c.sequence == ("flat", "slope", "flat")
    np.testing.assert_allclose(a.tau0, truth.tau, atol=0.01)
    # the same hypothesis as detect() relaxing on its own
    np.testing.assert_array_equal(
        detect(ledge.with_sequence(None), trace, localize_result=False, method="relaxation").tau0, a.tau0)
    with pytest.raises(Exception, match="before fit"):
        Detector(ledge).predict()


def test_moved_module_names_still_import():
    loc = importlib.import_module("featloc.localization")
    assert loc.localize is featloc.localize
    meas = importlib.import_module("featloc.measurement")
    assert meas.read_trace is featloc.read_trace and meas.make_reference is featloc.make_reference
    from featloc.scenario import load_scenario

    assert load_scenario is featloc.load_scenario
    with pytest.raises(AttributeError, match="moved to"):
        meas.no_such_name  # noqa: B018


def test_bundled_data_is_found():
    assert bundled_path("urdf", "finger3r.urdf").is_file()
    assert bundled_path("scenarios", "surfaces", "bump_omni.toml").is_file()
    assert featloc.load_scenario(demo_scenario()).name
    with pytest.raises(FileNotFoundError, match="nothing.toml"):
        bundled_path("scenarios", "nothing.toml")
    with pytest.raises(ValueError, match="unknown kind"):
        bundled_path("meshes", "x")


@pytest.mark.slow
def test_backend_by_argument(ledge, ledge_trace):
    trace, truth = ledge_trace
    assert resolve("python", ledge.robot) is PYTHON
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve("gpu", ledge.robot)
    pb = build_problem(ledge, make_reference(trace, ledge.robot))
    ws = pb.system.workspace("python")
    assert backend_of(ws.dynamics) is PYTHON
    p = pb.pack(truth.tau, truth.delta)
    auto = pb.trajectory(p, pb.system.workspace())
    py = pb.trajectory(p, ws)
    assert py.cost == pytest.approx(auto.cost, rel=1e-9)
    res = featloc.localize(ledge, trace, tau0=truth.tau + 0.005, backend="python", max_iter=2)
    assert res.nit <= 2


class _Subclassed(ModeDynamics):
    """A user's mode class the kernels do not implement."""


def test_a_mode_without_a_kernel_warns_and_runs_on_python(ledge, ledge_trace):
    from featloc.model.system import hybrid_system

    native = resolve(None, ledge.robot)
    if native is PYTHON:
        pytest.skip("native kernels unavailable here")
    base = hybrid_system(ledge, ("flat",)).modes[0]
    sub = _Subclassed(base.robot, base.tangent, base.normal, base.friction, base.controller,
                      base.friction_smoothing, base.baumgarte, name="user")
    system = HybridSystem((sub,), ImpulseMap.velocity(ledge.robot.nv))
    grid = ledge_trace[0].t
    x0 = ledge_trace[1].x0
    with pytest.warns(RuntimeWarning, match="_Subclassed has no native kernel"):
        a = simulate(system, x0, [], None, grid, ws=system.workspace())
    b = simulate(system, x0, [], None, grid, ws=system.workspace("python"))
    np.testing.assert_allclose(a.segments[0].x, b.segments[0].x, rtol=0, atol=0)
