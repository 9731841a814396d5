"""The surface scenarios of examples/scenarios/surfaces/ (ledge, bump, hole, friction change; finger3r and Omni):
they load, their simulated traces are physically plausible, and two of them localize from a nearby guess."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import featloc

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "examples"))
from _common import LOCALIZE, realism, scenario_path  # noqa: E402

from featloc.model.surface import contact_point as surface_point  # noqa: E402

KINDS = {"ledge": 2, "bump": 4, "hole": 4, "friction": 1}
CASES = [(k, r) for r in ("finger3r", "omni") for k in KINDS]


@pytest.mark.slow
@pytest.mark.parametrize("kind,robot", CASES)
def test_scenario_is_realistic(kind, robot):
    sc = featloc.load_scenario(scenario_path(kind, robot))
    assert len(sc.sequence) - 1 == KINDS[kind] == len(sc.simulation.tau)
    assert sc.contact.friction_smoothing == 0.05 and sc.simulation.dt == 0.001
    assert 0.38 <= sc.simulation_tf <= 0.6
    r = realism(sc, eig_every=16)
    assert np.all(r.min_force > 0), r  # the tip never leaves the surface
    assert np.all(r.min_speed > 0.05), r  # it keeps sliding forward (no stall, no back-sliding)
    assert np.all(r.max_eig < 1000), r  # not stiff for RK4 at 1 kHz


def test_feature_heights():
    for robot, lo, hi in (("finger3r", 0.005, 0.007), ("omni", 0.005, 0.010)):
        for kind in ("ledge", "bump", "hole"):
            sc = featloc.load_scenario(scenario_path(kind, robot))
            _, truth = featloc.simulate_trace(sc, sc.simulation.tau)
            z = truth.tip_positions[:, 1]  # tip-centre heights, comparable with the tip at q0
            height = np.ptp(np.concatenate(([sc.robot.tip_position(sc.simulation_q0)[2]], z)))
            assert lo < height < hi, (kind, robot, height)


def test_surface_point_offsets_by_the_tip_radius():
    flat, up = np.array([0.0, 1.0]), np.array([-np.sin(0.5), np.cos(0.5)])
    np.testing.assert_allclose(surface_point([0.01, 0.02], flat, flat, 0.008), [0.01, 0.012])
    p = surface_point([0.0, 0.0], flat, up, 0.008)
    assert p @ flat == pytest.approx(-0.008) and p @ up == pytest.approx(-0.008)


@pytest.mark.slow
@pytest.mark.parametrize("kind,robot", [("bump", "finger3r"), ("friction", "omni")])
def test_noise_free_localization(kind, robot):
    sc = featloc.load_scenario(scenario_path(kind, robot))
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau)
    res = featloc.localize(sc, trace, truth.tau + 0.005, **LOCALIZE)
    assert res.converged, res.reason
    assert np.max(np.abs(res.tau - truth.tau)) < 0.002
    points = truth.positions  # on the surface, offset from the tip centres by the tip radius
    assert np.max(np.abs(truth.tip_positions - points)) > 0.5 * sc.robot.tip_radius
    assert np.max(np.linalg.norm([f.position for f in res.features] - points, axis=1)) < 0.001
