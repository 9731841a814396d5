"""Mode dynamics: the KKT solution and every derivative against finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from conftest import fd_jacobian

from featloc.model.dynamics import JointPD, ModeDynamics
from featloc.model.hybrid import plastic_impulse
from featloc.model.system import hybrid_system


def _modes(scenario):
    return hybrid_system(scenario, tuple(scenario.modes)).modes


def _states(scenario, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    q0 = scenario.simulation_q0
    n = q0.size
    return [np.concatenate((q0 + 0.05 * rng.standard_normal(n), 0.5 * rng.standard_normal(n))) for _ in range(k)]


@pytest.mark.parametrize("gravity", [True, False])
def test_first_derivatives_match_finite_differences(ledge, gravity):
    ctrl = JointPD.from_spec(ledge.controller)
    ctrl = JointPD(ctrl.kp, ctrl.kd, ctrl.desired, gravity)
    for mode in ledge.modes.values():
        md = ModeDynamics.from_mode(ledge.robot, mode, ctrl, ledge.contact)
        ws = md.workspace()
        for x in _states(ledge, 3):
            t = 0.13
            f, A, ft = md.derivatives(x, t, ws)
            assert np.allclose(f, md.f(x, t, ws), rtol=1e-12, atol=1e-12)  # two solves of one system
            A_fd = fd_jacobian(lambda y, md=md, t=t, ws=ws: md.f(y, t, ws), x, 1e-6)
            assert np.max(np.abs(A - A_fd)) < 1e-6 * np.max(np.abs(A))
            ft_fd = (md.f(x, t + 1e-6, ws) - md.f(x, t - 1e-6, ws)) / 2e-6
            assert np.max(np.abs(ft - ft_fd)) < 1e-6 * max(np.max(np.abs(ft)), 1.0)


def test_second_derivative_matches_finite_differences(ledge):
    md = _modes(ledge)[1]
    ws = md.workspace()
    x = _states(ledge, 1, seed=2)[0]
    t = 0.2
    n = md.nv
    T_fd = fd_jacobian(lambda y: md.derivatives(y, t, ws)[1][n:], x, 1e-5)
    scale = np.max(np.abs(T_fd))
    T = md.second_derivative(x, t, ws, central=True)
    assert np.max(np.abs(T - T_fd)) < 1e-6 * scale
    T_fwd = md.second_derivative(x, t, ws)
    assert np.max(np.abs(T_fwd - T_fd)) < 1e-4 * scale
    assert np.allclose(T, T.transpose(0, 2, 1))


def test_constraint_and_contact_force(ledge):
    """The tip's normal acceleration obeys the Baumgarte-stabilised constraint; lambda is the KKT multiplier."""
    robot = ledge.robot
    for md in _modes(ledge):
        ws = md.workspace()
        x = _states(ledge, 1, seed=5)[0]
        n = md.nv
        a = md.f(x, 0.1, ws)[n:]
        data = robot.model.createData()
        pin.forwardKinematics(robot.model, data, x[:n], x[n:], a)
        acc = pin.getFrameClassicalAcceleration(robot.model, data, robot.tip_frame_id,
                                                pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).linear
        vel = robot.tip_jacobian(x[:n]) @ x[n:]
        assert abs(md.normal @ acc + md.baumgarte * (md.normal @ vel)) < 1e-9
        # the contact force balances the equations of motion
        lam = md.contact_force(x, 0.1, ws)
        tau = md.controller.kp * (md.controller.desired.q(0.1) - x[:n]) - md.controller.kd * x[n:]
        tau = tau - robot.damping * x[n:]
        if md.controller.gravity_compensation:
            tau = tau + pin.computeGeneralizedGravity(robot.model, data, x[:n])
        vt = md.tangent @ vel
        w = md.normal - md.friction * np.tanh(vt / md.friction_smoothing) * md.tangent
        rnea = pin.rnea(robot.model, data, x[:n], x[n:], a)
        assert np.allclose(rnea, tau + robot.tip_jacobian(x[:n]).T @ (w * lam), atol=1e-10)


def test_plastic_impulse_removes_normal_velocity(ledge):
    robot = ledge.robot
    for md in _modes(ledge):
        x = _states(ledge, 1, seed=7)[0]
        n = md.nv
        d = plastic_impulse(md, x, md.workspace())
        J = robot.tip_jacobian(x[:n])
        assert abs(md.normal @ J @ (x[n:] + d)) < 1e-12
        # the tangential part is what remains of the velocity projected in the mass metric: no energy gain
        M = pin.crba(robot.model, robot.model.createData(), x[:n])
        M = np.triu(M) + np.triu(M, 1).T
        v, vp = x[n:], x[n:] + d
        assert vp @ M @ vp <= v @ M @ v + 1e-12


@pytest.mark.parametrize("gravity", [True, False])
def test_flight_mode_is_the_free_arm_and_its_derivatives_match(ledge, gravity):
    """Off the surface the arm moves under its controller alone (rnea balances the torque, no contact force),
    and D1f, D2f and D1^2 f match finite differences."""
    from featloc.model.dynamics import FlightDynamics
    from featloc.model.scenario import Mode

    ctrl = JointPD.from_spec(ledge.controller)
    ctrl = JointPD(ctrl.kp, ctrl.kd, ctrl.desired, gravity)
    md = ModeDynamics.from_mode(ledge.robot, Mode("off", 20.0, 0.3, contact=False), ctrl, ledge.contact)
    assert isinstance(md, FlightDynamics)
    ws = md.workspace()
    robot = ledge.robot
    n = md.nv
    for x in _states(ledge, 3, seed=13):
        t = 0.15
        a = md.f(x, t, ws)[n:]
        tau = ctrl.kp * (ctrl.desired.q(t) - x[:n]) - md.velocity_gain * x[n:]
        if gravity:
            tau = tau + pin.computeGeneralizedGravity(robot.model, robot.model.createData(), x[:n])
        assert np.allclose(pin.rnea(robot.model, robot.model.createData(), x[:n], x[n:], a), tau, atol=1e-10)
        assert md.contact_force(x, t, ws) == 0.0
        f, A, ft = md.derivatives(x, t, ws)
        A_fd = fd_jacobian(lambda y, t=t: md.f(y, t, ws), x, 1e-6)
        assert np.max(np.abs(A - A_fd)) < 1e-6 * np.max(np.abs(A))
        ft_fd = (md.f(x, t + 1e-6, ws) - md.f(x, t - 1e-6, ws)) / 2e-6
        assert np.max(np.abs(ft - ft_fd)) < 1e-6 * max(np.max(np.abs(ft)), 1.0)
    T_fd = fd_jacobian(lambda y: md.derivatives(y, t, ws)[1][n:], x, 1e-5)
    T = md.second_derivative(x, t, ws, central=True)
    assert np.max(np.abs(T - T_fd)) < 1e-6 * np.max(np.abs(T_fd))
