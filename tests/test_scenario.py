"""Tests of featloc.scenario: the TOML scenario contract and its validation messages."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from featloc.io.scenario_toml import load_scenario, scenario_from_dict
from featloc.model.robot import bundled_urdf
from featloc.model.scenario import (
    ContactSpec,
    ControllerSpec,
    DesiredTrajectory,
    MeasurementSpec,
    Mode,
    Scenario,
    ScenarioError,
    SimulationSpec,
)

JOINTS = ("joint1", "joint2", "joint3")


# --------------------------------------------------------------------------------------------------------
# Helpers: a tiny TOML writer and a valid base scenario
# --------------------------------------------------------------------------------------------------------


def _val(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)  # nan / inf are valid TOML floats
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_val(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_val(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def dump_toml(d: dict) -> str:
    """Top-level dicts become [tables], dicts under 'modes' become [modes.x]; deeper dicts are inline."""
    lines = [f"{k} = {_val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if not isinstance(v, dict):
            continue
        if k == "modes":
            scalars = {kk: vv for kk, vv in v.items() if not isinstance(vv, dict)}
            if scalars or not v:
                lines.append("[modes]")
                lines += [f"{json.dumps(kk)} = {_val(vv)}" for kk, vv in scalars.items()]
            for name, mode in v.items():
                if isinstance(mode, dict):
                    lines.append(f"[modes.{json.dumps(name)}]")
                    lines += [f"{json.dumps(kk)} = {_val(vv)}" for kk, vv in mode.items()]
            continue
        lines.append(f"[{k}]")
        lines += [f"{json.dumps(kk)} = {_val(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def write_qd(path: Path, header="t,q1,q2,q3", n=21, tf=0.4, rows=None) -> Path:
    if rows is None:
        t = np.linspace(0.0, tf, n)
        rows = [f"{ti!r},{0.3 + ti!r},{0.5 - 2 * ti!r},{0.2 * ti * ti!r}" for ti in t.tolist()]
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


BASE = {
    "name": "ledge-finger3r",
    "robot": {
        "urdf": "finger3r",
        "tip_frame": "tip",
        "tip_radius": 0.0,
        "locked_joints": {},
        "damping": [0.002, 0.002, 0.002],
        "measured_relative_to": {},
    },
    "controller": {
        "kind": "joint_pd",
        "kp": [0.3, 0.2, 0.1],
        "kd": [0.01, 0.008, 0.005],
        "gravity_compensation": False,
        "desired": "qd.csv",
    },
    "modes": {
        "flat": {"angle_deg": 0.0, "friction": 0.3},
        "slope": {"angle_deg": 36.9, "friction": 0.3},
    },
    "features": {"sequence": ["flat", "slope", "flat"], "default": "flat"},
    "contact": {"friction_smoothing": 0.01, "baumgarte": 20.0},
    "measurement": {"smoothing_sigma": 0.0, "measured_joints": []},
    "simulation": {"t0": 0.0, "tf": 0.38, "dt": 0.001, "tau": [0.247, 0.329], "q0": [], "noise": 0.0,
                   "seed": 0},
}


def base() -> dict:
    return copy.deepcopy(BASE)


@pytest.fixture
def folder(tmp_path) -> Path:
    write_qd(tmp_path / "qd.csv")
    return tmp_path


def write_scenario(folder: Path, d: dict, name="ledge.toml") -> Path:
    p = folder / name
    p.write_text(dump_toml(d))
    return p


def load_err(folder: Path, d: dict) -> str:
    p = write_scenario(folder, d)
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert "ledge.toml" in msg, msg  # every message names the file
    return msg


def assert_words(msg: str, *words: str) -> None:
    for w in words:
        assert w in msg, f"{w!r} not in message: {msg}"


# --------------------------------------------------------------------------------------------------------
# Round trip
# --------------------------------------------------------------------------------------------------------


def test_round_trip_full_file(folder):
    p = write_scenario(folder, base())
    s = load_scenario(p)
    assert s.name == "ledge-finger3r"
    assert s.path == p
    assert s.robot.joint_names == JOINTS
    np.testing.assert_allclose(s.robot.damping, [0.002, 0.002, 0.002])
    assert s.controller.kind == "joint_pd"
    np.testing.assert_allclose(s.controller.kp, [0.3, 0.2, 0.1])
    np.testing.assert_allclose(s.controller.kd, [0.01, 0.008, 0.005])
    assert s.controller.gravity_compensation is False
    d = s.controller.desired
    assert d.t0 == 0.0 and d.tf == pytest.approx(0.4)
    np.testing.assert_allclose(d.q(0.2), [0.5, 0.1, 0.008], atol=1e-12)
    assert list(s.modes) == ["flat", "slope"]  # file order
    assert s.modes["slope"] == Mode("slope", 36.9, 0.3)
    assert s.sequence == ("flat", "slope", "flat")
    assert s.default == "flat"
    assert [m.name for m in s.mode_sequence()] == ["flat", "slope", "flat"]
    assert s.contact == ContactSpec(0.01, 20.0)
    assert s.measurement == MeasurementSpec(0.0, ())
    sim = s.simulation
    assert (sim.t0, sim.tf, sim.dt, sim.tau, sim.q0, sim.noise, sim.seed) == (
        0.0, 0.38, 0.001, (0.247, 0.329), None, 0.0, 0)
    assert s.simulation_tf == 0.38
    np.testing.assert_allclose(s.simulation_q0, d.q(0.0))


def test_minimal_file_uses_defaults(folder):
    d = {"name": "min", "robot": {"urdf": "finger3r"},
         "controller": {"kp": [1, 1, 1], "kd": [0, 0, 0], "desired": "qd.csv"},
         "modes": {"flat": {"angle_deg": 0}}, "features": {"default": "flat"}}
    s = load_scenario(write_scenario(folder, d))
    assert s.controller.kind == "joint_pd" and s.controller.gravity_compensation is False
    assert s.modes["flat"].friction == 0.0
    assert s.sequence is None
    assert s.contact == ContactSpec()
    assert s.measurement == MeasurementSpec()
    assert s.simulation.tf is None and s.simulation.dt == 0.001 and s.simulation.tau == ()
    assert s.simulation_tf == pytest.approx(0.4)  # end of the desired trajectory
    np.testing.assert_allclose(s.robot.damping, 0.0)
    with pytest.raises(ScenarioError, match=r"ledge\.toml: \[features\] sequence: not set"):
        s.mode_sequence()


def test_immutability(folder):
    s = load_scenario(write_scenario(folder, base()))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "x"
    with pytest.raises(TypeError):
        s.modes["new"] = Mode("new", 1.0)
    with pytest.raises(ValueError):
        s.controller.kp[0] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.modes["flat"].friction = 1.0
    with pytest.raises(AttributeError):
        s.controller.desired.foo = 1
    with pytest.raises(ValueError):
        s.controller.desired.q_samples[0, 0] = 1.0


def test_relative_urdf_path_and_options(folder):
    sub = folder / "robots"
    sub.mkdir()
    shutil.copy(bundled_urdf("finger3r"), sub / "f.urdf")
    d = base()
    d["robot"].update(urdf="robots/f.urdf", locked_joints={"joint3": 0.1}, damping=[0.1, 0.2],
                      measured_relative_to={"joint2": "joint1"})
    d["controller"].update(kp=[1.0, 2.0], kd=[0.1, 0.2])
    write_qd(folder / "qd2.csv", header="t,joint2,joint1",
             rows=[f"{t},{2 * t},{t}" for t in (0.0, 0.1, 0.2, 0.3, 0.4)])
    d["controller"]["desired"] = "qd2.csv"
    s = load_scenario(write_scenario(folder, d))
    assert s.robot.joint_names == ("joint1", "joint2")
    assert s.robot.urdf_path == (sub / "f.urdf").resolve()
    np.testing.assert_allclose(s.robot.damping, [0.1, 0.2])
    np.testing.assert_allclose(s.robot.q_from_measured, [[1, 0], [-1, 1]])
    np.testing.assert_allclose(s.controller.desired.q(0.2), [0.2, 0.4])  # reordered by joint name


def test_scenario_from_dict_names_source(folder):
    d = base()
    s = scenario_from_dict(d, folder)
    assert s.path is None and s.name == "ledge-finger3r"
    d["controller"]["kp"] = [1.0]
    with pytest.raises(ScenarioError, match=r"^<dict>: \[controller\] kp: expected 3 numbers"):
        scenario_from_dict(d, folder)
    with pytest.raises(ScenarioError, match=r"^mine: "):
        scenario_from_dict(d, folder, source="mine")


def test_with_sequence_and_replace(folder):
    s = load_scenario(write_scenario(folder, base()))
    s2 = s.with_sequence(["slope", "flat"])
    assert s2.sequence == ("slope", "flat") and s.sequence == ("flat", "slope", "flat")
    assert s2.with_sequence(None).sequence is None
    assert s.with_sequence([s.modes["slope"]]).sequence == ("slope",)
    with pytest.raises(ScenarioError, match=r"ledge\.toml: \[features\] sequence: .*'bump' is not a mode"):
        s.with_sequence(["flat", "bump"])
    with pytest.raises(ScenarioError, match="consecutive"):
        s.with_sequence(["flat", "flat"])
    s3 = s.replace(default="slope")
    assert s3.default == "slope" and s3.modes is not None
    with pytest.raises(ScenarioError, match=r"\[features\] default"):
        s.replace(default="nope")
    with pytest.raises(ScenarioError, match=r"\[measurement\] measured_joints: unknown joint 'joint9'"):
        s.replace(measurement=MeasurementSpec(0.0, ("joint9",)))
    with pytest.raises(ScenarioError, match=r"\[controller\] kp: expected 3 numbers"):
        s.replace(controller=dataclasses.replace(s.controller, kp=np.ones(2)))


# --------------------------------------------------------------------------------------------------------
# File-level errors
# --------------------------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"nope\.toml: scenario file not found"):
        load_scenario(tmp_path / "nope.toml")


def test_toml_syntax_error_names_line(folder):
    p = folder / "ledge.toml"
    p.write_text('name = "x"\n[robot]\nurdf = finger3r\n')
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    assert_words(str(ei.value), "ledge.toml", "TOML syntax error", "line 3")


# --------------------------------------------------------------------------------------------------------
# Unknown / missing keys
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "section, key, suggestion",
    [
        (None, "nmae", "name"),
        ("robot", "tip_fame", "tip_frame"),
        ("controller", "kpp", "kp"),
        ("features", "defaults", "default"),
        ("contact", "baumgart", "baumgarte"),
        ("measurement", "smoothing", "smoothing_sigma"),
        ("simulation", "tff", "tf"),
        ("simulation", "zzz", None),
    ],
)
def test_unknown_keys(folder, section, key, suggestion):
    d = base()
    (d if section is None else d[section])[key] = 1
    msg = load_err(folder, d)
    assert_words(msg, "unknown key", repr(key)[1:-1], "allowed keys")
    if section is not None:
        assert f"[{section}]" in msg
    if suggestion:
        assert_words(msg, f"did you mean '{suggestion}'")


def test_unknown_mode_key(folder):
    d = base()
    d["modes"]["slope"]["frition"] = 0.1
    assert_words(load_err(folder, d), "[modes.slope] frition", "unknown key", "did you mean 'friction'",
                 "angle_deg, friction")


@pytest.mark.parametrize(
    "path, words",
    [
        (("name",), ("name", "missing required key")),
        (("robot",), ("[robot]", "missing required table")),
        (("robot", "urdf"), ("[robot] urdf", "missing required key")),
        (("controller",), ("[controller]", "missing required table")),
        (("controller", "kp"), ("[controller] kp", "missing required key")),
        (("controller", "kd"), ("[controller] kd", "missing required key")),
        (("controller", "desired"), ("[controller] desired", "missing required key")),
        (("modes",), ("[modes]", "missing required table")),
        (("modes", "slope", "angle_deg"), ("[modes.slope] angle_deg", "missing required key")),
        (("features",), ("[features]", "missing required table")),
        (("features", "default"), ("[features] default", "missing required key")),
    ],
)
def test_missing_required(folder, path, words):
    d = base()
    node = d
    for k in path[:-1]:
        node = node[k]
    del node[path[-1]]
    assert_words(load_err(folder, d), *words)


def test_empty_modes(folder):
    d = base()
    d["modes"] = {}
    assert_words(load_err(folder, d), "[modes]", "at least one mode")


# --------------------------------------------------------------------------------------------------------
# Types and values
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path, value, words",
    [
        (("name",), 3, ("name", "expected a non-empty string")),
        (("robot",), "finger3r", ("[robot]", "expected a table")),
        (("robot", "urdf"), 1, ("[robot] urdf", "expected a non-empty string")),
        (("robot", "tip_radius"), True, ("[robot] tip_radius", "expected a finite number")),
        (("robot", "tip_radius"), -0.1, ("[robot] tip_radius", ">= 0")),
        (("robot", "tip_radius_std"), -1e-4, ("[robot] tip_radius_std", ">= 0", "how well tip_radius is known")),
        (("robot", "tip_radius_std"), "a", ("[robot] tip_radius_std", "expected a finite number")),
        (("robot", "locked_joints"), {"joint3": "a"}, ("[robot] locked_joints", "joint3", "number")),
        (("robot", "locked_joints"), [1], ("[robot] locked_joints", "table")),
        (("robot", "measured_relative_to"), {"joint2": 1}, ("[robot] measured_relative_to", "joint name")),
        (("robot", "damping"), 0.1, ("[robot] damping", "expected a list")),
        (("controller", "kp"), "abc",
         ("[controller] kp", "expected a list of gains", "joint1, joint2, joint3")),
        (("controller", "kp"), [1, "a", 2], ("[controller] kp", "entry 2", "expected a finite number")),
        (("controller", "kd"), [1, math.nan, 2], ("[controller] kd", "entry 2", "finite")),
        (("controller", "gravity_compensation"), "yes",
         ("[controller] gravity_compensation", "true or false")),
        (("controller", "kind"), 5, ("[controller] kind", "string")),
        (("modes", "slope", "friction"), "x", ("[modes.slope] friction", "finite number")),
        (("modes", "slope"), 3.0, ("[modes.slope]", "expected a table")),
        (("features", "sequence"), "flat", ("[features] sequence", "list of strings")),
        (("features", "sequence"), ["flat", 1], ("[features] sequence", "entry 2")),
        (("features", "default"), 1, ("[features] default", "string")),
        (("contact", "baumgarte"), "x", ("[contact] baumgarte", "finite number")),
        (("contact", "penetration_std"), -1e-4, ("[contact] penetration_std", ">= 0", "sinks into each face")),
        (("measurement", "measured_joints"), "joint1", ("[measurement] measured_joints", "list of strings")),
        (("measurement", "velocity_weight"), -1.0, ("[measurement] velocity_weight", "finite number >= 0")),
        (("measurement", "velocity_weight"), "x", ("[measurement] velocity_weight", "finite number")),
        (("features", "convex"), "round", ("[features] convex", "expected one of", "chamfer", "flight")),
        (("features", "convex"), 3, ("[features] convex", "string")),
        (("simulation", "seed"), 1.5, ("[simulation] seed", "integer")),
        (("simulation", "tau"), 0.3, ("[simulation] tau", "expected a list")),
        (("simulation", "q0"), ["a"], ("[simulation] q0", "entry 1")),
        (("simulation",), [], ("[simulation]", "expected a table")),
    ],
)
def test_wrong_types(folder, path, value, words):
    d = base()
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    assert_words(load_err(folder, d), *words)


@pytest.mark.parametrize("key", ["kp", "kd"])
def test_gain_length(folder, key):
    d = base()
    d["controller"][key] = [0.1, 0.2]
    msg = load_err(folder, d)
    expected = (f"ledge.toml: [controller] {key}: expected 3 numbers (one per free joint: joint1, joint2, "
                "joint3), got 2")
    assert expected in msg


def test_damping_length_and_sign(folder):
    d = base()
    d["robot"]["damping"] = [0.1, 0.2, 0.3, 0.4]
    assert_words(load_err(folder, d), "[robot] damping", "expected 3 numbers", "joint1, joint2, joint3",
                 "got 4")
    d["robot"]["damping"] = [0.1, -0.2, 0.3]
    assert_words(load_err(folder, d), "[robot] damping", ">= 0", "joint2")


def test_q0_length(folder):
    d = base()
    d["simulation"]["q0"] = [0.1, 0.2]
    assert_words(load_err(folder, d), "[simulation] q0", "expected 3 numbers", "joint1, joint2, joint3")
    d["simulation"]["q0"] = [0.1, 0.2, 0.3]
    s = load_scenario(write_scenario(folder, d))
    np.testing.assert_allclose(s.simulation.q0, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(s.simulation_q0, [0.1, 0.2, 0.3])


@pytest.mark.parametrize("key", ["kp", "kd"])
def test_negative_gains(folder, key):
    d = base()
    d["controller"][key] = [0.1, -0.2, 0.3]
    assert_words(load_err(folder, d), f"[controller] {key}", "must be >= 0", "joint 2")


def test_unknown_controller_kind(folder):
    d = base()
    d["controller"]["kind"] = "joint_pid"
    assert_words(load_err(folder, d), "[controller] kind", "unknown controller kind 'joint_pid'", "joint_pd")


# --------------------------------------------------------------------------------------------------------
# Desired trajectory CSV
# --------------------------------------------------------------------------------------------------------


def test_desired_missing(folder):
    d = base()
    d["controller"]["desired"] = "nope.csv"
    assert_words(load_err(folder, d), "[controller] desired", "nope.csv", "file not found")


@pytest.mark.parametrize(
    "header, rows, words",
    [
        ("time_s,q1,q2,q3", None, ("bad header", "first column must be 't'")),
        ("t,q1,q2", ["0,1,2", "1,1,2"], ("expected 3 joint columns", "joint1, joint2, joint3", "got 2")),
        ("t,q1,q2,q3,q4", ["0,1,2,3,4", "1,1,2,3,4"], ("expected 3 joint columns", "got 4")),
        ("t,joint1,joint2,jiont3", ["0,1,2,3", "1,1,2,3"],
         ("unknown joint column 'jiont3'", "did you mean 'joint3'")),
        ("t,joint1,joint2", ["0,1,2", "1,1,2"], ("missing column", "joint3")),
        ("t,q1,q2,q3", ["0,1,2,3", "0.2,1,2,3", "0.1,1,2,3"], ("row 3", "column 't'", "strictly increasing")),
        ("t,q1,q2,q3", ["0,1,2,3", "0,1,2,3"], ("row 2", "duplicate time")),
        ("t,q1,q2,q3", ["0,1,2,3", "0.1,1,nan,3"], ("row 2", "column 'q2'", "non-finite")),
        ("t,q1,q2,q3", ["0,1,2,3", "0.1,1,abc,3"], ("row 2", "column 'q2'", "cannot parse 'abc'")),
        ("t,q1,q2,q3", ["0,1,2,3", "0.1,1,3"], ("row 2", "expected 4 values", "got 3")),
        ("t,q1,q2,q3", ["0,1,2,3"], ("only 1 sample",)),
    ],
)
def test_desired_csv_errors(folder, header, rows, words):
    write_qd(folder / "qd.csv", header=header, rows=rows)
    msg = load_err(folder, base())
    assert_words(msg, "[controller] desired", "qd.csv", *words)


def test_desired_trajectory_interpolates_and_differentiates():
    t = np.linspace(0.0, 1.0, 26)
    q = np.column_stack([np.sin(3 * t), np.cos(2 * t), t ** 3])
    d = DesiredTrajectory.from_arrays(t, q, JOINTS)
    np.testing.assert_allclose(d.q(t), q, atol=1e-14)  # passes through the samples
    for ti, qi in zip(t, q, strict=True):
        np.testing.assert_allclose(d.q(ti), qi, atol=1e-14)
    ts = np.linspace(0.013, 0.987, 40)
    h = 1e-6
    fd = (d.q(ts + h) - d.q(ts - h)) / (2 * h)
    np.testing.assert_allclose(d.qdot(ts), fd, atol=1e-6)
    fd2 = (d.qdot(ts + h) - d.qdot(ts - h)) / (2 * h)
    np.testing.assert_allclose(d.qddot(ts), fd2, atol=1e-4)
    # close to the true derivative too
    np.testing.assert_allclose(d.qdot(ts)[:, 0], 3 * np.cos(3 * ts), atol=2e-3)
    assert d.q(0.5).shape == (3,) and d.qdot(0.5).shape == (3,) and d.q(ts).shape == (40, 3)
    assert d.joint_names == JOINTS and d.n == 3


def test_desired_trajectory_clamps_beyond_ends():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    q = np.column_stack([t, 2 * t])
    d = DesiredTrajectory.from_arrays(t, q)
    np.testing.assert_allclose(d.q(-1.0), [0.0, 0.0])
    np.testing.assert_allclose(d.q(5.0), [0.3, 0.6])
    np.testing.assert_allclose(d.qdot(5.0), [0.0, 0.0])
    np.testing.assert_allclose(d.qddot(-1.0), [0.0, 0.0])
    np.testing.assert_allclose(d.qdot(np.array([-1.0, 0.15, 0.3, 0.31])), [[0, 0], [1, 2], [1, 2], [0, 0]],
                               atol=1e-12)
    two = DesiredTrajectory.from_arrays([0.0, 1.0], [[0.0], [2.0]])
    np.testing.assert_allclose(two.q(0.25), [0.5])
    with pytest.raises(ScenarioError, match="strictly increasing"):
        DesiredTrajectory.from_arrays([0.0, 0.0, 1.0], [[0.0], [1.0], [2.0]])
    with pytest.raises(ScenarioError, match="at least 2 samples"):
        DesiredTrajectory.from_arrays([0.0], [[0.0]])


# --------------------------------------------------------------------------------------------------------
# Modes and features
# --------------------------------------------------------------------------------------------------------


def test_mode_angle_convention():
    up = Mode("wall", 90.0, 0.0)
    np.testing.assert_allclose(up.tangent, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(up.normal, [-1, 0, 0], atol=1e-15)
    flat = Mode("flat", 0.0)
    np.testing.assert_allclose(flat.tangent, [1, 0, 0])
    np.testing.assert_allclose(flat.normal, [0, 0, 1])
    assert Mode("s", 180.0).angle == pytest.approx(math.pi)
    np.testing.assert_allclose(Mode("s", 45.0).tangent, [math.sqrt(0.5), 0, math.sqrt(0.5)])


@given(st.floats(-720.0, 720.0, allow_nan=False))
@settings(max_examples=50, deadline=None)
def test_mode_tangent_normal_orthonormal(angle):
    m = Mode("m", angle, 0.2)
    tng, nrm = m.tangent, m.normal
    assert tng.shape == (3,) and nrm.shape == (3,)
    assert tng[1] == 0.0 and nrm[1] == 0.0
    assert np.linalg.norm(tng) == pytest.approx(1.0) and np.linalg.norm(nrm) == pytest.approx(1.0)
    assert abs(tng @ nrm) < 1e-15
    # normal = tangent rotated +90 degrees in the x-z plane (right-handed about -y)
    assert np.cross(tng, nrm) @ np.array([0.0, -1.0, 0.0]) == pytest.approx(1.0)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_mode_non_finite_angle(folder, value):
    d = base()
    d["modes"]["slope"]["angle_deg"] = value
    assert_words(load_err(folder, d), "[modes.slope] angle_deg", "finite")


def test_mode_negative_friction(folder):
    d = base()
    d["modes"]["slope"]["friction"] = -0.1
    assert_words(load_err(folder, d), "[modes.slope] friction", ">= 0")
    with pytest.raises(ScenarioError, match="friction"):
        Mode("x", 0.0, -1.0)
    with pytest.raises(ScenarioError, match="angle_deg"):
        Mode("x", math.nan)


def test_mode_angle_std(folder):
    """[modes.X] angle_std_deg: how well the user knows the slope (0 unless given); a clear error when not a
    number >= 0."""
    d = base()
    d["modes"]["slope"]["angle_std_deg"] = 1.5
    sc = load_scenario(write_scenario(folder, d))
    assert sc.modes["slope"].angle_std_deg == 1.5 and sc.modes["flat"].angle_std_deg == 0.0
    for bad, words in ((-0.5, ">= 0"), ("one", "finite number"), (math.inf, "finite number")):
        d["modes"]["slope"]["angle_std_deg"] = bad
        assert_words(load_err(folder, d), "[modes.slope] angle_std_deg", words)
    with pytest.raises(ScenarioError, match="angle_std_deg"):
        Mode("x", 0.0, angle_std_deg=-1.0)


def test_sequence_unknown_mode(folder):
    d = base()
    d["features"]["sequence"] = ["flat", "slop", "flat"]
    assert_words(load_err(folder, d), "[features] sequence", "'slop' is not a mode", "did you mean 'slope'",
                 "modes: flat, slope")


def test_default_not_a_mode(folder):
    d = base()
    d["features"]["default"] = "bump"
    assert_words(load_err(folder, d), "[features] default", "'bump' is not a mode", "flat, slope")


def test_sequence_consecutive_duplicates(folder):
    d = base()
    d["features"]["sequence"] = ["flat", "slope", "slope"]
    d["simulation"]["tau"] = [0.2, 0.3]
    assert_words(load_err(folder, d), "[features] sequence", "entries 2 and 3", "'slope'", "consecutive")


def test_sequence_empty(folder):
    d = base()
    d["features"]["sequence"] = []
    d["simulation"]["tau"] = []
    assert_words(load_err(folder, d), "[features] sequence", "at least one mode")


def test_tau_count_must_match_sequence(folder):
    d = base()
    d["simulation"]["tau"] = [0.2]
    assert_words(load_err(folder, d), "[simulation] tau", "1 impulse time", "sequence of 3 modes",
                 "expected 2")


# --------------------------------------------------------------------------------------------------------
# Optional tables
# --------------------------------------------------------------------------------------------------------


def test_measured_joints(folder):
    d = base()
    d["measurement"]["measured_joints"] = ["joint1", "joint3"]
    s = load_scenario(write_scenario(folder, d))
    assert s.measurement.measured_joints == ("joint1", "joint3")
    d["measurement"]["measured_joints"] = ["joint1", "jiont2"]
    assert_words(load_err(folder, d), "[measurement] measured_joints", "unknown joint 'jiont2'",
                 "did you mean 'joint2'", "joint1, joint2, joint3")
    d["measurement"]["measured_joints"] = ["joint1", "joint1"]
    assert_words(load_err(folder, d), "[measurement] measured_joints", "duplicate")


@pytest.mark.parametrize(
    "section, key, value, words",
    [
        ("contact", "friction_smoothing", 0.0, ("> 0",)),
        ("contact", "friction_smoothing", -0.01, ("> 0",)),
        ("contact", "baumgarte", -1.0, (">= 0",)),
        ("measurement", "smoothing_sigma", -1.0, (">= 0",)),
        ("simulation", "dt", 0.0, ("must be > 0",)),
        ("simulation", "dt", -0.001, ("must be > 0",)),
        ("simulation", "tf", 0.0, ("greater than t0",)),
        ("simulation", "tf", -1.0, ("greater than t0",)),
        ("simulation", "noise", -0.1, (">= 0",)),
        ("simulation", "seed", -1, ("integer >= 0",)),
        ("simulation", "tau", [0.3, 0.2], ("strictly increasing",)),
        ("simulation", "tau", [0.3, 0.3], ("strictly increasing",)),
        ("simulation", "tau", [0.0, 0.2], ("outside", "(t0, tf)")),
        ("simulation", "tau", [0.2, 0.38], ("outside", "(t0, tf)")),
        ("simulation", "tau", [0.2, 0.5], ("outside",)),
    ],
)
def test_optional_table_values(folder, section, key, value, words):
    d = base()
    d[section][key] = value
    assert_words(load_err(folder, d), f"[{section}] {key}", *words)


def test_tau_checked_against_desired_end_when_tf_omitted(folder):
    d = base()
    del d["simulation"]["tf"]
    d["simulation"]["tau"] = [0.2, 0.45]  # desired trajectory ends at 0.4
    assert_words(load_err(folder, d), "[simulation] tau", "outside", "0.4")
    d["simulation"]["tau"] = [0.2, 0.35]
    assert load_scenario(write_scenario(folder, d)).simulation_tf == pytest.approx(0.4)


def test_spec_constructors_validate():
    with pytest.raises(ScenarioError, match="friction_smoothing"):
        ContactSpec(friction_smoothing=0.0)
    with pytest.raises(ScenarioError, match="dt"):
        SimulationSpec(dt=0.0)
    with pytest.raises(ScenarioError, match="tau"):
        SimulationSpec(tf=1.0, tau=(0.5, 1.5))
    with pytest.raises(ScenarioError, match="kind"):
        ControllerSpec("pid", np.ones(3), np.ones(3), False,
                       DesiredTrajectory.from_arrays([0, 1], [[0, 0, 0], [1, 1, 1]]))


# --------------------------------------------------------------------------------------------------------
# Robot errors are wrapped
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("urdf", "no_such_robot", ("not found", "finger3r")),
        ("urdf", "missing/robot.urdf", ("not found",)),
        ("tip_frame", "nail", ("tip frame 'nail' not found",)),
        ("locked_joints", {"joint9": 0.0}, ("unknown locked joint", "joint9")),
        ("locked_joints", {"joint1": 0.0, "joint2": 0.0, "joint3": 0.0}, ("no free joint",)),
        ("measured_relative_to", {"joint2": "joint9"}, ("measured_relative_to", "joint9")),
    ],
)
def test_robot_errors_wrapped(folder, key, value, words):
    d = base()
    d["robot"][key] = value
    msg = load_err(folder, d)
    assert_words(msg, f"ledge.toml: [robot] {key}: ", *words)


def test_scenario_direct_construction_validates(folder):
    s = load_scenario(write_scenario(folder, base()))
    with pytest.raises(ScenarioError, match=r"<scenario 'x'>: \[modes\]: at least one mode"):
        Scenario("x", None, s.robot, s.controller, {}, None, "flat")


def test_relaxation_table_is_parsed_and_checked(tmp_path):
    """[relaxation] options reach detection; unknown keys and negative weights are rejected by name."""
    import shutil

    from featloc.io.scenario_toml import load_scenario
    from featloc.model.scenario import ScenarioError

    src = Path(__file__).resolve().parent.parent / "examples" / "scenarios"
    shutil.copy(src / "qd.csv", tmp_path / "qd.csv")
    text = (src / "ledge_finger3r.toml").read_text()
    good = tmp_path / "good.toml"
    good.write_text(text + "\n[relaxation]\nthreshold = 0.4\nQ = [1, 1, 1, 0.1, 0.1, 0.1]\nmax_passes = 2\n")
    sc = load_scenario(good)
    assert sc.relaxation["threshold"] == 0.4 and sc.relaxation["Q"] == (1, 1, 1, 0.1, 0.1, 0.1)
    assert sc.relaxation["max_passes"] == 2
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\n[relaxation]\nthreshhold = 0.4\n")
    with pytest.raises(ScenarioError, match=r"\[relaxation\] threshhold: unknown key"):
        load_scenario(bad)
    bad.write_text(text + "\n[relaxation]\nr_mode = -1\n")
    with pytest.raises(ScenarioError, match=r"\[relaxation\] r_mode: must be >= 0"):
        load_scenario(bad)
