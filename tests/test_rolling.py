"""Convex corners crossed by a round tip (featloc.rolling): chamfer and flight models, against known truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from featloc.cli.common import with_convex
from featloc.estimation.localization import localize
from featloc.estimation.results import LocalizationError
from featloc.io.scenario_toml import load_scenario
from featloc.model.rolling import is_convex, is_roll, roll_mode, turn_angle, with_rolls
from featloc.model.scenario import MeasurementSpec, Mode, ScenarioError
from featloc.model.surface import contact_point
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parent.parent
LEDGE_FINGER = ROOT / "examples" / "scenarios" / "surfaces" / "ledge_finger3r.toml"


@pytest.fixture(scope="module")
def finger():
    return load_scenario(LEDGE_FINGER)


def test_convexity_follows_the_faces_and_the_direction_of_travel():
    flat, up = Mode("flat", 0.0), Mode("up", 30.0)
    assert not is_convex(flat, up, +1.0)  # the foot of a ledge, travelling +x
    assert is_convex(up, flat, +1.0)  # its top
    assert is_convex(flat, up, -1.0) and not is_convex(up, flat, -1.0)  # the same corners travelled back
    assert math.isclose(turn_angle(up, flat), math.radians(30.0))
    chamfer = roll_mode(up, flat)
    assert math.isclose(chamfer.angle_deg, 15.0) and chamfer.contact and is_roll(chamfer.name)
    flight = roll_mode(up, flat, "flight")
    assert not flight.contact and flight.angle_deg == 30.0 and is_roll(flight.name)
    with pytest.raises(ValueError, match="chamfer"):
        roll_mode(up, flat, "arc")


def test_with_rolls_expands_only_convex_corners(finger):
    rolled = with_rolls(finger, finger.sequence, [1.0, 1.0])
    assert rolled.sequence == ("flat", "slope", "chamfer:slope->flat", "flat")
    assert rolled.rolled == (False, True) and rolled.corner_of_switch == (0, 1, 1)
    assert "chamfer:slope->flat" in rolled.scenario.modes and "chamfer:slope->flat" not in finger.modes
    point = with_rolls(finger.replace(robot=_with_radius(finger.robot, 0.0)), finger.sequence, [1.0, 1.0])
    assert point.sequence == finger.sequence  # no round tip, no chamfer; a flight needs none
    assert with_rolls(finger, finger.sequence, [1.0, 1.0], "flight").sequence[2] == "flight:slope->flat"


def _with_radius(robot, r):
    import dataclasses

    return dataclasses.replace(robot, tip_radius=r)


def _truth_trace(scenario, kind, split):
    """A noise-free trace of featloc's own model with the convex corner of the ledge crossed as ``kind``: the
    chamfer's kinks (or the lift-off and landing) at ``tau_2 + split``, plastic impacts."""
    rolled = with_rolls(scenario, scenario.sequence, [1.0, 1.0], kind)
    tau = np.asarray(scenario.simulation.tau, float)
    tau_r = np.array([tau[0], tau[1] + split[0], tau[1] + split[1]])
    return simulate_trace(rolled.scenario, tau_r, sequence=rolled.sequence)


@pytest.mark.slow
@pytest.mark.parametrize("kind, split", [("chamfer", (-0.006, 0.006)), ("flight", (0.0, 0.015))])
def test_convex_corner_models_recover_their_own_truth(finger, kind, split):
    """From one first guess per corner (a kink's, 3 ms late), the model finds both switches of the convex
    corner, reports one feature per corner, and its corner is the faces' intersection through the contact
    points at both switches, at a time between them."""
    trace, truth = _truth_trace(finger, kind, split)
    tau0 = np.asarray(finger.simulation.tau, float) + 0.003
    res = localize(finger, trace, tau0, convex=kind, tol=1e-4, max_iter=40)
    assert res.converged, res.reason
    assert res.sequence == truth.sequence
    np.testing.assert_allclose(res.tau, truth.tau, atol=3e-4)
    assert len(res.features) == 2
    corner = res.features[1]
    assert (corner.from_mode, corner.to_mode) == ("slope", "flat") and corner.index == 1
    assert truth.tau[1] < corner.time < truth.tau[2]
    modes = finger.modes
    r = finger.robot.tip_radius
    expected = contact_point(truth.tip_positions[1], modes["slope"].normal, modes["flat"].normal, r,
                             truth.tip_positions[2])
    assert np.linalg.norm(corner.position - expected) < 2e-4
    assert np.isfinite(corner.time_std) and corner.time_std > 0
    assert abs(res.features[0].time - truth.tau[0]) < 3e-4


@pytest.mark.slow
def test_auto_keeps_the_better_model(finger):
    """``auto`` picks the flight on a flight's trace, and the kink on a noisy kink's (the corner models' extra
    parameters do not pay there, by BIC; on a noise-free trace of the kink model itself BIC has no noise to
    weigh them against, and a flight was seen to win)."""
    trace, truth = _truth_trace(finger, "flight", (0.0, 0.015))
    tau0 = np.asarray(finger.simulation.tau) + 0.003
    res = localize(finger.replace(convex="auto"), trace, tau0, tol=1e-4, max_iter=40)
    assert res.converged and res.sequence[2].startswith("flight:")
    trace, truth = simulate_trace(finger, finger.simulation.tau, noise=0.002, seed=1)
    noisy = finger.replace(convex="auto", measurement=MeasurementSpec(smoothing_sigma=5.0))
    res = localize(noisy, trace, tau0, tol=1e-4, max_iter=40)
    assert res.converged and res.sequence == finger.sequence
    np.testing.assert_allclose(res.tau, truth.tau, atol=2e-3)


def test_convex_option_is_checked(finger, ledge_trace):
    trace, _ = ledge_trace
    with pytest.raises(LocalizationError, match="convex must be"):
        localize(finger, trace, [0.2, 0.3], convex="arc")
    with pytest.raises(ScenarioError, match=r"\[features\] convex"):
        finger.replace(convex="round")
    assert with_convex(finger, type("A", (), {"convex": "flight"})()).convex == "flight"
    assert with_convex(finger, type("A", (), {"convex": None})()) is finger


def test_scenario_file_sets_the_convex_model(tmp_path):
    import shutil

    text = LEDGE_FINGER.read_text(encoding="utf-8")
    assert "convex" not in text and load_scenario(LEDGE_FINGER).convex == "kink"
    shutil.copy(LEDGE_FINGER.parent / "qd_ledge_finger3r.csv", tmp_path)
    features = 'sequence = ["flat", "slope", "flat"]'
    (tmp_path / "ok.toml").write_text(text.replace(features, features + '\nconvex = "chamfer"'), encoding="utf-8")
    assert load_scenario(tmp_path / "ok.toml").convex == "chamfer"
    (tmp_path / "bad.toml").write_text(text.replace(features, features + '\nconvex = "arc"'), encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"bad.toml: \[features\] convex: expected one of"):
        load_scenario(tmp_path / "bad.toml")


@pytest.mark.slow
def test_cli_convex_option(finger, tmp_path):
    """``featloc localize --convex chamfer``: the JSON has the chamfered sequence and one feature per corner."""
    import json

    from featloc.cli.main import main
    from featloc.io.files import write_trace

    trace, truth = _truth_trace(finger, "chamfer", (-0.006, 0.006))
    write_trace(tmp_path / "trace.csv", trace)
    out = tmp_path / "res.json"
    tau0 = ",".join(f"{t:.4f}" for t in np.asarray(finger.simulation.tau) + 0.003)
    status = main(["localize", str(LEDGE_FINGER), str(tmp_path / "trace.csv"), "--tau0", tau0, "--tol", "1e-4",
                   "--convex", "chamfer", "--json", str(out)])
    doc = json.loads(out.read_text())
    assert status == 0 and doc["converged"]
    assert doc["sequence"][2] == "chamfer:slope->flat" and len(doc["tau"]) == 3
    assert [(f["from"], f["to"]) for f in doc["features"]] == [("flat", "slope"), ("slope", "flat")]
