"""Tests for featloc.robot: bundled URDFs, validation errors, kinematics and coordinate maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy

from featloc.model.robot import BUNDLED_ROBOTS, BUNDLED_TIP_FRAMES, Robot, RobotError, bundled_urdf, load_robot

L1 = L2 = 0.13335
OMNI_STYLUS_TIP = 0.03
OMNI_WAIST_HEIGHT = 0.1
OMNI_PLANAR_LOCK = {"waist": 0.0, "yaw": 0.0, "pitch": 0.0, "roll": 0.0}

EXPECTED_JOINTS = {
    "finger3r": ("joint1", "joint2", "joint3"),
    "omni": ("waist", "shoulder", "elbow", "yaw", "pitch", "roll"),
    "finger_edu": (
        "finger_base_to_upper_joint",
        "finger_upper_to_middle_joint",
        "finger_middle_to_lower_joint",
    ),
}


def random_configs(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    """Random configurations inside the joint limits (clipped to [-pi, pi])."""
    rng = np.random.default_rng(seed)
    lo = np.maximum(robot.model.lowerPositionLimit, -np.pi)
    hi = np.minimum(robot.model.upperPositionLimit, np.pi)
    return rng.uniform(lo, hi, size=(n, robot.nq))


# ------------------------------------------------------------------------------------------ helpers

_LINK = '<link name="{name}"/>'
_JOINT = """<joint name="{name}" type="{type}">
  <parent link="{parent}"/><child link="{child}"/>
  <origin xyz="0 0 -0.1" rpy="0 0 0"/>{extra}
</joint>"""
_LIMIT = '\n  <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>'


def write_chain(tmp_path: Path, types=("revolute", "revolute"), *, tip=True, name="chain.urdf") -> Path:
    """Write a serial chain base -> l1 -> l2 ... (-> tip) with the given joint types."""
    links = ["base"] + [f"l{i + 1}" for i in range(len(types))]
    parts = [_LINK.format(name=n) for n in links]
    for i, t in enumerate(types):
        extra = _LIMIT if t in ("revolute", "prismatic") else '\n  <axis xyz="0 1 0"/>'
        if t == "fixed":
            extra = ""
        joint = _JOINT.format(name=f"j{i + 1}", type=t, parent=links[i], child=links[i + 1], extra=extra)
        parts.append(joint)
    if tip:
        parts.append(_LINK.format(name="tip"))
        parts.append(_JOINT.format(name="tip_joint", type="fixed", parent=links[-1], child="tip", extra=""))
    path = tmp_path / name
    path.write_text('<?xml version="1.0"?>\n<robot name="chain">\n' + "\n".join(parts) + "\n</robot>\n")
    return path


def assert_raises_with(words, fn, *args, **kwargs) -> str:
    with pytest.raises(RobotError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in error message: {msg}"
    return msg


# ------------------------------------------------------------------------------------------ bundled


def test_bundled_names_and_paths():
    assert BUNDLED_ROBOTS == ("finger3r", "omni", "finger_edu")
    for name in BUNDLED_ROBOTS:
        p = bundled_urdf(name)
        assert p.is_file() and p.suffix == ".urdf"
    root = Path(__file__).resolve().parent.parent
    assert bundled_urdf("finger3r") == root / "urdf" / "finger3r.urdf"
    assert bundled_urdf("omni") == root / "urdf" / "omni.urdf"
    assert bundled_urdf("finger_edu").name == "finger_edu.urdf"


def test_unknown_bundled_name_lists_choices():
    msg = assert_raises_with(["nope"], bundled_urdf, "nope")
    for name in BUNDLED_ROBOTS:
        assert name in msg
    assert isinstance(RobotError("x"), ValueError)


@pytest.mark.parametrize("name", BUNDLED_ROBOTS)
def test_load_each_bundled(name):
    robot = load_robot(name)
    assert robot.name == name
    assert robot.urdf_path == bundled_urdf(name).resolve()
    assert robot.joint_names == EXPECTED_JOINTS[name]
    assert robot.nq == robot.nv == len(EXPECTED_JOINTS[name])
    assert robot.tip_frame == BUNDLED_TIP_FRAMES[name]
    assert robot.model.frames[robot.tip_frame_id].name == robot.tip_frame
    np.testing.assert_allclose(robot.model.gravity.linear, [0.0, 0.0, -9.81])
    np.testing.assert_array_equal(robot.damping, np.zeros(robot.nv))
    np.testing.assert_array_equal(robot.q_from_measured, np.eye(robot.nv))
    assert dict(robot.locked_joints) == {}
    p = robot.tip_position(np.zeros(robot.nq))
    assert p.shape == (3,) and np.all(np.isfinite(p))


def test_robot_is_immutable():
    robot = load_robot("finger3r", damping=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError):
        robot.damping[0] = 1.0
    with pytest.raises(ValueError):
        robot.q_from_measured[0, 0] = 2.0
    with pytest.raises(AttributeError):
        robot.tip_radius = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        robot.locked_joints["joint1"] = 0.0  # type: ignore[index]


# ------------------------------------------------------------------------------------------ geometry


def test_finger3r_zero_pose_reach_and_plane():
    robot = load_robot("finger3r")
    np.testing.assert_allclose(robot.tip_position(np.zeros(3)), [0.0, 0.0, -0.12], atol=1e-12)
    Q = random_configs(robot, 200, seed=1)
    P = robot.tip_positions(Q)
    np.testing.assert_allclose(P[:, 1], 0.0, atol=1e-12)
    assert np.all(np.linalg.norm(P, axis=1) <= 0.12 + 1e-12)
    assert np.ptp(P[:, 0]) > 0.1 and np.ptp(P[:, 2]) > 0.1  # really moves in x and z
    # Straight finger at any joint1 angle reaches exactly 0.12 m.
    for a in (-2.0, -0.3, 0.7, 3.0):
        assert np.linalg.norm(robot.tip_position([a, 0.0, 0.0])) == pytest.approx(0.12, abs=1e-12)
    # Link lengths 0.05, 0.04, 0.03: folding joint3 by pi leaves 0.05 + 0.04 - 0.03.
    assert np.linalg.norm(robot.tip_position([0.0, 0.0, np.pi])) == pytest.approx(0.06, abs=1e-12)
    assert np.linalg.norm(robot.tip_position([0.0, np.pi, 0.0])) == pytest.approx(0.02, abs=1e-12)


def test_finger3r_sign_convention():
    robot = load_robot("finger3r")
    p = robot.tip_position([0.1, 0.0, 0.0])
    assert p[0] > 0.0  # positive angle swings the downward finger towards +x
    np.testing.assert_allclose(p, [0.12 * np.sin(0.1), 0.0, -0.12 * np.cos(0.1)], atol=1e-12)


def test_omni_zero_pose_and_sign_convention():
    robot = load_robot("omni")
    np.testing.assert_allclose(
        robot.tip_position(np.zeros(6)), [L1 + OMNI_STYLUS_TIP, 0.0, OMNI_WAIST_HEIGHT - L2], atol=1e-12
    )
    J = robot.tip_jacobian(np.zeros(6))
    assert J[2, 1] > 0  # shoulder > 0 lifts the arm
    assert J[0, 2] > 0  # elbow > 0 swings the forearm forward (+x)
    assert J[1, 0] > 0  # waist > 0 turns the forward-pointing arm towards +y


def test_omni_reduced_is_planar():
    robot = load_robot("omni", locked_joints=OMNI_PLANAR_LOCK)
    assert robot.nv == robot.nq == 2
    assert robot.joint_names == ("shoulder", "elbow")
    assert dict(robot.locked_joints) == OMNI_PLANAR_LOCK
    Q = random_configs(robot, 300, seed=2)
    P = robot.tip_positions(Q)
    np.testing.assert_allclose(P[:, 1], 0.0, atol=1e-12)
    assert np.ptp(P[:, 0]) > 0.05 and np.ptp(P[:, 2]) > 0.05
    # Reach: never farther from the shoulder than L1 + sqrt(L2^2 + tip^2).
    shoulder = np.array([0.0, 0.0, OMNI_WAIST_HEIGHT])
    assert np.all(np.linalg.norm(P - shoulder, axis=1) <= L1 + np.hypot(L2, OMNI_STYLUS_TIP) + 1e-12)
    # The test can fail: a non-zero waist lock takes the tip out of the plane.
    turned = load_robot("omni", locked_joints={**OMNI_PLANAR_LOCK, "waist": 0.4})
    y_turned = turned.tip_positions(Q)[:, 1]
    assert np.max(np.abs(y_turned)) > 0.05
    np.testing.assert_allclose(y_turned, np.tan(0.4) * turned.tip_positions(Q)[:, 0], atol=1e-12)


def test_omni_matches_silva_kinematics_with_measured_angles():
    """Silva et al. (2009) planar FK in measured (absolute forearm) angles, z-up frame."""
    robot = load_robot("omni", locked_joints=OMNI_PLANAR_LOCK, measured_relative_to={"elbow": "shoulder"})
    rng = np.random.default_rng(3)
    for _ in range(50):
        th2, th3 = rng.uniform(-0.5, 1.5), rng.uniform(-0.8, 1.2)
        q = robot.measured_to_model(np.array([th2, th3]))
        expected = np.array(
            [
                L1 * np.cos(th2) + L2 * np.sin(th3) + OMNI_STYLUS_TIP * np.cos(th3),
                0.0,
                OMNI_WAIST_HEIGHT + L1 * np.sin(th2) - L2 * np.cos(th3) + OMNI_STYLUS_TIP * np.sin(th3),
            ]
        )
        np.testing.assert_allclose(robot.tip_position(q), expected, atol=1e-12)


# ------------------------------------------------------------------------------------------ FK / Jacobian


def _yourdfpy_tip(urdf: yourdfpy.URDF, robot: Robot, cfg: dict[str, float]) -> np.ndarray:
    urdf.update_cfg(cfg)
    return urdf.get_transform(robot.tip_frame, urdf.base_link)[:3, 3]


@pytest.mark.parametrize("name", BUNDLED_ROBOTS)
def test_pinocchio_fk_matches_yourdfpy(name):
    robot = load_robot(name)
    urdf = yourdfpy.URDF.load(str(robot.urdf_path), build_scene_graph=True, load_meshes=False)
    assert set(urdf.actuated_joint_names) == set(robot.joint_names)
    data = robot.create_data()
    for q in random_configs(robot, 25, seed=4):
        p_pin = robot.tip_position(q, data)
        p_ref = _yourdfpy_tip(urdf, robot, dict(zip(robot.joint_names, q, strict=True)))
        np.testing.assert_allclose(p_pin, p_ref, atol=1e-9, rtol=0)


def test_reduced_fk_matches_yourdfpy_with_nonzero_locks():
    locks = {"waist": 0.3, "yaw": -0.7, "pitch": 0.4, "roll": 1.1}
    robot = load_robot("omni", locked_joints=locks)
    urdf = yourdfpy.URDF.load(str(robot.urdf_path), build_scene_graph=True, load_meshes=False)
    for q in random_configs(robot, 25, seed=5):
        cfg = {**locks, **dict(zip(robot.joint_names, q, strict=True))}
        np.testing.assert_allclose(robot.tip_position(q), _yourdfpy_tip(urdf, robot, cfg), atol=1e-9, rtol=0)


@pytest.mark.parametrize(
    "name,locks",
    [("finger3r", None), ("omni", None), ("omni", OMNI_PLANAR_LOCK), ("finger_edu", None)],
)
def test_tip_jacobian_matches_finite_differences(name, locks):
    robot = load_robot(name, locked_joints=locks)
    h = 1e-6
    for q in random_configs(robot, 5, seed=6):
        J = robot.tip_jacobian(q)
        assert J.shape == (3, robot.nv)
        Jfd = np.empty_like(J)
        for k in range(robot.nv):
            e = np.zeros(robot.nv)
            e[k] = h
            Jfd[:, k] = (robot.tip_position(q + e) - robot.tip_position(q - e)) / (2 * h)
        np.testing.assert_allclose(J, Jfd, atol=1e-8, rtol=0)


def test_tip_positions_matches_tip_position_and_checks_shapes():
    robot = load_robot("finger3r")
    Q = random_configs(robot, 7, seed=7)
    np.testing.assert_array_equal(robot.tip_positions(Q), np.array([robot.tip_position(q) for q in Q]))
    with pytest.raises(ValueError, match="expected"):
        robot.tip_position(np.zeros(2))
    with pytest.raises(ValueError, match="expected"):
        robot.tip_positions(np.zeros(3))
    with pytest.raises(ValueError, match="expected"):
        robot.measured_to_model(np.zeros(4))


def test_shared_data_is_updated_and_model_untouched():
    robot = load_robot("omni")
    data = robot.create_data()
    q = random_configs(robot, 1, seed=8)[0]
    p = robot.tip_position(q, data)
    np.testing.assert_allclose(data.oMf[robot.tip_frame_id].translation, p)
    assert isinstance(robot.model, pin.Model) and robot.model.nq == 6


# ------------------------------------------------------------------------------------------ measured map


def test_q_from_measured_coupling_round_trip():
    robot = load_robot("omni", measured_relative_to={"elbow": "shoulder"})
    i_s, i_e = robot.joint_names.index("shoulder"), robot.joint_names.index("elbow")
    expected = np.eye(6)
    expected[i_e, i_s] = -1.0
    np.testing.assert_array_equal(robot.q_from_measured, expected)
    m = np.array([0.1, 0.5, 0.8, -0.2, 0.3, 0.4])
    q = robot.measured_to_model(m)
    assert q[i_e] == pytest.approx(m[i_e] - m[i_s])
    np.testing.assert_allclose(np.delete(q, i_e), np.delete(m, i_e))
    np.testing.assert_allclose(robot.model_to_measured(q), m, atol=1e-15)
    M = np.random.default_rng(9).normal(size=(20, 6))
    Qm = robot.measured_to_model(M)
    assert Qm.shape == (20, 6)
    np.testing.assert_allclose(Qm, M @ expected.T)
    np.testing.assert_allclose(robot.model_to_measured(Qm), M, atol=1e-14)
    # Default: identity, not applied.
    np.testing.assert_array_equal(load_robot("omni").measured_to_model(m), m)


def test_measured_relative_to_chain_and_errors():
    robot = load_robot("finger3r", measured_relative_to={"joint2": "joint1", "joint3": "joint2"})
    m = np.array([0.2, 0.5, 0.9])  # absolute link angles
    np.testing.assert_allclose(robot.measured_to_model(m), [0.2, 0.3, 0.4])
    np.testing.assert_allclose(robot.model_to_measured([0.2, 0.3, 0.4]), m)
    assert_raises_with(["knee", "joint1"], load_robot, "finger3r", measured_relative_to={"knee": "joint1"})
    assert_raises_with(["bogus"], load_robot, "finger3r", measured_relative_to={"joint2": "bogus"})
    assert_raises_with(
        ["waist", "locked"],
        load_robot,
        "omni",
        locked_joints={"waist": 0.0},
        measured_relative_to={"shoulder": "waist"},
    )
    assert_raises_with(["itself"], load_robot, "finger3r", measured_relative_to={"joint2": "joint2"})
    assert_raises_with(
        ["cyclic"], load_robot, "finger3r", measured_relative_to={"joint2": "joint1", "joint1": "joint2"}
    )


# ------------------------------------------------------------------------------------------ options


def test_damping_tip_radius_and_relative_path(tmp_path):
    path = write_chain(tmp_path)
    robot = load_robot("chain.urdf", base_dir=tmp_path, damping=[0.01, 0.02], tip_radius=0.005)
    assert robot.urdf_path == path.resolve()
    assert robot.name == "chain"
    np.testing.assert_array_equal(robot.damping, [0.01, 0.02])
    assert robot.tip_radius == 0.005
    np.testing.assert_allclose(robot.tip_position([0.0, 0.0]), [0.0, 0.0, -0.3], atol=1e-12)
    # Prismatic and fixed joints are fine.
    robot = load_robot(write_chain(tmp_path, ("prismatic", "fixed", "revolute"), name="mixed.urdf"))
    assert robot.nv == 2 and robot.joint_names == ("j1", "j3")


def test_locked_joint_values_are_used():
    robot = load_robot("finger3r", locked_joints={"joint2": np.pi / 2})
    assert robot.joint_names == ("joint1", "joint3")
    # joint1 = joint3 = 0: link1 down, links 2+3 bent forward by 90 degrees.
    np.testing.assert_allclose(robot.tip_position([0.0, 0.0]), [0.07, 0.0, -0.05], atol=1e-12)


# ------------------------------------------------------------------------------------------ errors


def test_error_missing_file(tmp_path):
    missing = tmp_path / "nope.urdf"
    assert_raises_with([str(missing), "not found"], load_robot, missing)
    assert_raises_with(["nope.urdf", "not found"], load_robot, "nope.urdf", base_dir=tmp_path)
    msg = assert_raises_with(["omnii", "bundled"], load_robot, "omnii")
    assert "finger3r" in msg


def test_error_malformed_xml(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x"><link name="a"></robot>')
    assert_raises_with([str(bad), "malformed XML", "mismatched tag"], load_robot, bad)


def test_error_not_a_urdf(tmp_path):
    bad = tmp_path / "notrobot.urdf"
    bad.write_text("<model><link name='a'/></model>")
    assert_raises_with([str(bad), "<model>", "<robot"], load_robot, bad)
    bad.write_text("<robot><link name='a'/></robot>")
    assert_raises_with([str(bad), "name"], load_robot, bad)


def test_error_broken_structure(tmp_path):
    path = write_chain(tmp_path)
    text = path.read_text()
    p1 = tmp_path / "nochild.urdf"
    p1.write_text(text.replace('<child link="l2"/>', '<child link="ghost"/>'))
    assert_raises_with(["j2", "ghost", "not"], load_robot, p1)
    p2 = tmp_path / "nolimit.urdf"
    p2.write_text(text.replace('<limit lower="-3" upper="3" effort="1" velocity="1"/>', "", 1))
    assert_raises_with(["j1", "<limit>"], load_robot, p2)
    p3 = tmp_path / "twoRoots.urdf"
    p3.write_text(text.replace("</robot>", '<link name="orphan"/></robot>'))
    assert_raises_with(["root", "orphan"], load_robot, p3)


def test_error_missing_tip_frame(tmp_path):
    path = write_chain(tmp_path, tip=False)
    msg = assert_raises_with([str(path), "'tip'", "not found", "base", "l1", "l2"], load_robot, path)
    assert "j1" in msg
    assert_raises_with(["'hand'", "tip", "link1"], load_robot, "finger3r", tip_frame="hand")
    # Any existing link works as a tip.
    robot = load_robot(path, tip_frame="l2")
    np.testing.assert_allclose(robot.tip_position([0.0, 0.0]), [0.0, 0.0, -0.2], atol=1e-12)


@pytest.mark.parametrize("jtype", ["continuous", "floating", "planar"])
def test_error_unsupported_joint_types(tmp_path, jtype):
    path = write_chain(tmp_path, ("revolute", jtype))
    assert_raises_with([str(path), "'j2'", jtype, "nq == nv"], load_robot, path)


def test_error_unknown_locked_joint():
    msg = assert_raises_with(
        ["knee", "joint1", "joint2", "joint3"], load_robot, "finger3r", locked_joints={"knee": 0}
    )
    assert "finger3r.urdf" in msg
    # Fixed joints cannot be locked either.
    assert_raises_with(["tip_joint"], load_robot, "finger3r", locked_joints={"tip_joint": 0.0})
    all_locked = dict.fromkeys(EXPECTED_JOINTS["finger3r"], 0.0)
    assert_raises_with(["no free joint"], load_robot, "finger3r", locked_joints=all_locked)


def test_error_damping_length():
    assert_raises_with(
        ["damping", "length 3", "number of free joints", "joint1", "joint2", "joint3"],
        load_robot,
        "finger3r",
        damping=[0.1, 0.2],
    )
    assert_raises_with(
        ["length 2", "shoulder", "elbow"],
        load_robot,
        "omni",
        locked_joints=OMNI_PLANAR_LOCK,
        damping=[0.1] * 6,
    )
    assert_raises_with([">= 0"], load_robot, "finger3r", damping=[0.1, -0.2, 0.0])


def test_error_negative_tip_radius():
    assert_raises_with(["tip_radius", ">= 0", "finger3r.urdf"], load_robot, "finger3r", tip_radius=-0.001)


def test_error_example_robot_data_not_found(tmp_path, monkeypatch):
    import featloc.model.robot as robot_mod

    monkeypatch.setattr(robot_mod, "_example_robot_data_candidates", lambda: [tmp_path])
    assert_raises_with(["finger_edu", "example-robot-data", str(tmp_path)], bundled_urdf, "finger_edu")
    # EXAMPLE_ROBOT_DATA_MODEL_DIR is honoured first.
    monkeypatch.undo()
    robots = tmp_path / "robots"
    (robots / "finger_edu_description" / "robots").mkdir(parents=True)
    target = robots / "finger_edu_description" / "robots" / "finger_edu.urdf"
    target.write_text(bundled_urdf("finger_edu").read_text())
    monkeypatch.setenv("EXAMPLE_ROBOT_DATA_MODEL_DIR", str(robots))
    assert bundled_urdf("finger_edu") == target


def test_scaled_robot():
    from featloc.model.robot import scaled_robot

    robot = load_robot("omni", locked_joints=OMNI_PLANAR_LOCK, damping=[0.002, 0.003])
    q = np.array([-0.2, 0.4])
    v = np.array([0.5, -0.3])
    data = robot.create_data()
    M = pin.crba(robot.model, data, q).copy()
    g = pin.computeGeneralizedGravity(robot.model, data, q).copy()

    same = scaled_robot(robot, inertia=1.2, damping=0.9)
    np.testing.assert_allclose(pin.crba(same.model, same.create_data(), q), 1.2 * M, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pin.computeGeneralizedGravity(same.model, same.create_data(), q), 1.2 * g,
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(same.damping, [0.0018, 0.0027])
    np.testing.assert_allclose(same.tip_position(q), robot.tip_position(q))  # kinematics unchanged
    np.testing.assert_allclose(pin.crba(robot.model, data, q), M)  # the original is untouched

    per_joint = scaled_robot(robot, inertia=[1.1, 0.9])
    d2 = per_joint.create_data()
    h = pin.nonLinearEffects(per_joint.model, d2, q, v)
    assert h.shape == (2,)
    for jid, f in ((1, 1.1), (2, 0.9)):
        assert per_joint.model.inertias[jid].mass == pytest.approx(f * robot.model.inertias[jid].mass)
        np.testing.assert_allclose(per_joint.model.inertias[jid].lever, robot.model.inertias[jid].lever)
    np.testing.assert_allclose(per_joint.damping, robot.damping)
    assert per_joint.joint_names == robot.joint_names

    for bad in (0.0, -1.0, [1.0], [1.0, np.nan]):
        with pytest.raises(RobotError, match="inertia"):
            scaled_robot(robot, inertia=bad)
