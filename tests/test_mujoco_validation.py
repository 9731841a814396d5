"""MuJoCo validation: the converted robots agree with Pinocchio, and featloc localizes a MuJoCo ledge trace."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import featloc

pytest.importorskip("mujoco")
from featloc.simulation import mujoco as mv  # noqa: E402

pytestmark = [pytest.mark.mujoco, pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent
SURFACES = ROOT / "examples" / "scenarios" / "surfaces"
sys.path.insert(0, str(ROOT / "examples"))


def _robot(name: str):
    return featloc.load_scenario(SURFACES / f"ledge_{name}.toml").robot


@pytest.mark.parametrize("name", ["finger3r", "omni"])
def test_forward_kinematics_and_mass_matrix_agree(name):
    robot = _robot(name)
    mr = mv.MujocoRobot.from_xml(robot, mv.build_mjcf(robot))
    data = robot.create_data()
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, robot.nv)
        np.testing.assert_allclose(mv.tip_position(robot, q, mr), robot.tip_position(q), rtol=0, atol=1e-12)
        M = pin.crba(robot.model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(mv.mass_matrix(robot, q, mr), M, rtol=1e-10, atol=1e-14 * np.abs(M).max())


def test_gravity_agrees():
    # the controller compensates gravity with Pinocchio's g(q): it must be MuJoCo's bias force at rest
    import mujoco

    robot = _robot("omni")
    mr = mv.MujocoRobot.from_xml(robot, mv.build_mjcf(robot))
    q = np.array([0.3, -0.7])
    mr.set_state(q)
    mujoco.mj_forward(mr.model, mr.data)
    g = pin.computeGeneralizedGravity(robot.model, robot.create_data(), q)
    np.testing.assert_allclose(mr.data.qfrc_bias[mr.joint_dof], g, rtol=1e-10, atol=1e-14)


def test_surface_chains_are_convex():
    sc = featloc.load_scenario(SURFACES / "hole_finger3r.toml")
    surf = mv.scenario_surface(sc)
    chains = surf.convex_chains()
    assert len(chains) == 3  # cut at the two concave corners of the hole (down->bottom, bottom->up)
    for ch in chains:
        slopes = np.diff(ch[:, 1]) / np.diff(ch[:, 0])
        assert np.all(np.diff(slopes) <= 1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("robot, model", [("finger3r", "chamfer"), ("omni", "flight")])
def test_ledge_regression(robot, model):
    """MuJoCo ledge trace (noise-free) -> featloc detection + localization with ``convex="auto"`` within the
    issue's 3 ms / 1 mm of MuJoCo's truth at both corners.  At the convex top the finger's 8 mm sphere rolls over
    the edge (fitted as a chamfer) and the Omni's tip flies off it (fitted as a flight); with the paper's kink
    the errors there were -3.2 ms (finger) and +10.3 ms / 2.2 mm (Omni), see docs/mujoco.md."""
    from _common import LOCALIZE, scenario_path

    from featloc.detection.detector import detect

    sc = featloc.load_scenario(scenario_path("ledge", robot))
    run = mv.simulate_mujoco(sc)
    d = run.diagnostics()
    assert d["max_penetration_mm"] < 0.1
    assert np.all(np.isfinite(run.truth.tau))
    assert run.normal_force.shape == run.trace.t.shape
    if robot == "finger3r":  # the finger presses with ~0.2-0.5 N while sliding (planned 0.3 N)
        assert 0.1 < np.median(run.normal_force[run.trace.t > 0.005]) < 1.0
    res = detect(sc, run.trace, localize_options={**LOCALIZE, "convex": "auto"}).localization
    assert res.converged, res.reason
    assert res.sequence[2].startswith(model + ":")
    assert len(res.features) == 2 and res.tau.size == 3
    tau_err = np.array([f.time for f in res.features]) - run.truth.tau
    pos_err = np.array([np.linalg.norm(f.position - p) for f, p in zip(res.features, run.truth.positions,
                                                                          strict=True)])
    assert np.all(np.abs(tau_err) <= 3e-3), tau_err
    assert np.all(pos_err <= 1e-3), pos_err


@pytest.mark.slow
def test_bump_omni_from_detection():
    """The Omni's bump from detection alone: its tip flies off both convex corners, and the cost-scored first
    guess alone does not lead to convergence there (seen: a stall; detection then fits its next hypothesis).
    Every corner within 3 ms and 1 mm of MuJoCo's truth (docs/mujoco.md)."""
    from _common import LOCALIZE, scenario_path

    from featloc.detection.detector import detect

    sc = featloc.load_scenario(scenario_path("bump", "omni"))
    run = mv.simulate_mujoco(sc)
    det = detect(sc, run.trace, localize_options={**LOCALIZE, "convex": "auto"})
    res = det.localization
    assert res.converged, (det.start, res.reason)
    assert len(res.features) == 4
    tau_err = np.array([f.time for f in res.features]) - run.truth.tau
    pos_err = np.array([np.linalg.norm(f.position - p) for f, p in zip(res.features, run.truth.positions,
                                                                          strict=True)])
    assert np.all(np.abs(tau_err) <= 3e-3), tau_err
    assert np.all(pos_err <= 1e-3), pos_err
