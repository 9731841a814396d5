"""Mode dynamics f_i(x, t) of a finger whose tip slides on a straight surface segment (paper eq. 3).

State ``x = (q, v)`` with ``n`` free joints (``nx = 2n``).  In mode ``i`` the tip slides along the segment
direction ``t_i`` (unit, world x–z plane) with normal ``n_i``.  The constrained dynamics are the KKT system

    M(q) a + h(q, v) = tau_c(q, v, t) - D v + J(q)^T w lambda        (rigid body + controller + damping)
    n_i . (J(q) a + gamma(q, v)) = -beta n_i . J(q) v                (zero normal tip acceleration)

with ``J`` the tip's linear Jacobian (LOCAL_WORLD_ALIGNED), ``gamma`` its classical-acceleration drift and
``w = n_i - mu s(v_t) t_i`` the direction of the contact force: normal reaction ``lambda`` plus Coulomb friction
``-mu lambda s(v_t) t_i`` opposing the tangential tip velocity ``v_t = t_i . J v``.  Friction is smoothed with
``s(v_t) = tanh(v_t / eps)`` so that f is C^2 (paper: f_i at least C^2 in x).  ``beta`` (Baumgarte) drives a
normal velocity left by an impulse back to zero instead of letting the tip drift off the segment.

The first derivatives ``D1 f`` and ``D2 f`` come from Pinocchio's analytic derivatives (RNEA derivatives,
point classical-acceleration derivatives, the kinematic Hessian for ``d(J^T w)/dq``) and implicit
differentiation of the KKT system.  The second derivative ``D1^2 f`` (needed by the second-order adjoint,
eq. 16) is the central finite difference of the analytic ``D1 f``, as the issue allows.

Model/data split: :class:`ModeDynamics` is an immutable description; :class:`DynamicsWorkspace` holds the
Pinocchio ``Data`` and buffers that evaluations fill.  One workspace per thread.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pinocchio as pin

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class _Desired(Protocol):
    def q(self, t: float) -> np.ndarray: ...
    def qdot(self, t: float) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class JointPD:
    """Joint-space PD controller ``tau = kp (q_d(t) - q) - kd qdot (+ g(q))``."""

    kp: np.ndarray
    kd: np.ndarray
    desired: _Desired
    gravity_compensation: bool = False

    @classmethod
    def from_spec(cls, spec) -> JointPD:
        """Build from a :class:`featloc.model.scenario.ControllerSpec`."""
        if spec.kind != "joint_pd":
            raise ValueError(f"controller kind {spec.kind!r} is not supported (only 'joint_pd')")
        return cls(np.asarray(spec.kp, float), np.asarray(spec.kd, float), spec.desired,
                   bool(spec.gravity_compensation))


@dataclass(frozen=True, eq=False)
class ModeDynamics:
    """The dynamics ``f_i`` of one surface-segment mode: an immutable description.

    Parameters
    ----------
    robot: a :class:`featloc.model.robot.Robot` (its reduced Pinocchio model, tip frame and joint damping).
    tangent, normal: unit 3-vectors of the segment in the world x–z plane.
    friction: Coulomb coefficient ``mu``.
    controller: the joint controller.
    friction_smoothing: ``eps`` in m/s of ``tanh(v_t/eps)``.
    baumgarte: ``beta`` in 1/s.
    name: the mode's name (for reports).
    """

    robot: object
    tangent: np.ndarray
    normal: np.ndarray
    friction: float
    controller: JointPD
    friction_smoothing: float = 0.01
    baumgarte: float = 20.0
    name: str = ""
    fd_step: float = 1e-6
    velocity_gain: np.ndarray = field(init=False, repr=False)  # kd + D, derived once (used 4x per RK4 step)

    def __post_init__(self) -> None:
        gain = np.asarray(self.controller.kd, float) + np.asarray(self.robot.damping, float)
        gain.flags.writeable = False
        object.__setattr__(self, "velocity_gain", gain)

    @classmethod
    def from_mode(cls, robot, mode, controller: JointPD, contact) -> ModeDynamics:
        """Build from scenario descriptions (``Mode`` and ``ContactSpec``); a :class:`FlightDynamics` for a mode
        without contact."""
        if not getattr(mode, "contact", True):
            cls = FlightDynamics
        return cls(robot, np.asarray(mode.tangent, float), np.asarray(mode.normal, float), float(mode.friction),
                   controller, float(contact.friction_smoothing), float(contact.baumgarte), mode.name)

    @property
    def nv(self) -> int:
        return self.robot.model.nv

    @property
    def nx(self) -> int:
        return 2 * self.robot.model.nv

    def workspace(self, backend: str | None = None) -> DynamicsWorkspace:
        """A fresh workspace (Pinocchio Data and buffers) for evaluating this robot's modes; ``backend``
        (``"auto"``, ``"native"``, ``"python"``; None: ``FEATLOC_NATIVE``) runs its hot path
        (:mod:`featloc.backend.select`)."""
        return DynamicsWorkspace(self.robot, backend)

    def native_params(self) -> np.ndarray | None:
        """This mode's parameters for the native kernels (``backend/cpp/kernels.cpp``), or ``None`` for a subclass
        they do not implement (its own Python ``_solve`` then runs)."""
        contact = _NATIVE_KINDS.get(type(self))
        if contact is None:
            return None
        ctrl = self.controller
        return np.concatenate(([contact], self.tangent, self.normal,
                               [self.friction, self.friction_smoothing, self.baumgarte,
                                float(ctrl.gravity_compensation)], ctrl.kp, self.velocity_gain)).astype(float)

    # -- evaluation -------------------------------------------------------------------------------------
    def _solve(self, ws: DynamicsWorkspace, q: np.ndarray, v: np.ndarray, t: float, inverse: bool = True):
        """Solve the KKT system at (q, v, t); fills ``ws`` with the quantities the derivatives reuse.

        ``inverse``: also form ``M^-1`` (the derivatives need it).  Without it, the two solves with ``M`` are
        Pinocchio's ABA (``M^-1 (tau - h)`` with the full model, ``M^-1 J^T w`` with a gravity-free one and
        zero velocity), which the forward simulation calls four times per RK4 step."""
        model, data, fid = self.robot.model, ws.data, self.robot.tip_frame_id
        ctrl = self.controller
        pin.computeJointJacobians(model, data, q)
        J = pin.getFrameJacobian(model, data, fid, LWA)[:3]
        pin.forwardKinematics(model, data, q, v, ws.zero)
        vel = pin.getFrameVelocity(model, data, fid, LWA).linear
        gamma = pin.getFrameClassicalAcceleration(model, data, fid, LWA).linear
        qd, _ = ws.desired(ctrl.desired, t)
        tau = ctrl.kp * (qd - q) - self.velocity_gain * v
        if ctrl.gravity_compensation:
            tau = tau + pin.computeGeneralizedGravity(model, data, q)
        vt = self.tangent @ vel
        s = np.tanh(vt / self.friction_smoothing)
        w = self.normal - self.friction * s * self.tangent
        Jn = self.normal @ J
        Jw = w @ J
        if inverse:
            # M^-1 from Pinocchio (upper triangle filled): the KKT system is then solved by its Schur complement
            Minv = pin.computeMinverse(model, data, q)
            Minv[ws.lower] = Minv.T[ws.lower]
            Minv = Minv.copy()
            a0 = Minv @ (tau - pin.nonLinearEffects(model, data, q, v))
            b = Minv @ Jw
            ws.Minv = Minv
        else:
            a0 = pin.aba(model, data, q, v, tau)
            b = pin.aba(ws.model_ng, ws.data_ng, q, ws.zero, Jw)
        denom = Jn @ b
        lam = -(self.normal @ gamma + self.baumgarte * (self.normal @ vel) + Jn @ a0) / denom
        a = a0 + lam * b
        ws.b, ws.denom = b, denom
        ws.J, ws.w, ws.s, ws.lam, ws.Jn, ws.Jw = J, w, s, lam, Jn, Jw
        return a, lam

    def f(self, x: np.ndarray, t: float, ws: DynamicsWorkspace) -> np.ndarray:
        """``f_i(x, t) = (v, a)``, paper eq. (3)."""
        n = self.nv
        a, _ = self._solve(ws, x[:n], x[n:], t, inverse=False)
        return np.concatenate((x[n:], a))

    def contact_force(self, x: np.ndarray, t: float, ws: DynamicsWorkspace) -> float:
        """Normal reaction ``lambda`` (N; positive when the surface pushes the tip along the normal)."""
        n = self.nv
        return float(self._solve(ws, x[:n], x[n:], t, inverse=False)[1])

    def _accel_jacobians(self, ws: DynamicsWorkspace, q, v, t):
        """(a, da/dq, da/dv, da/dt) by implicit differentiation of the KKT system."""
        model, data, fid = self.robot.model, ws.data, self.robot.tip_frame_id
        ctrl = self.controller
        n = self.nv
        a, lam = self._solve(ws, q, v, t)
        J, w = ws.J, ws.w
        s = ws.s
        # d(M a + h)/dx at fixed a
        pin.computeRNEADerivatives(model, data, q, v, a)
        dR_dq = data.dtau_dq.copy()
        dR_dv = data.dtau_dv.copy()
        # controller and damping
        dR_dv[ws.diag] += self.velocity_gain
        dR_dq[ws.diag] += ctrl.kp
        if ctrl.gravity_compensation:
            dR_dq -= pin.computeGeneralizedGravityDerivatives(model, data, q)
        # point classical acceleration and velocity derivatives of the tip
        pin.computeForwardKinematicsDerivatives(model, data, q, v, a)
        frame = model.frames[fid]
        v_dq, a_dq, a_dv, _ = pin.getPointClassicAccelerationDerivatives(
            model, data, frame.parentJoint, frame.placement, LWA)
        v_dq, a_dq, a_dv = v_dq.copy(), a_dq.copy(), a_dv.copy()
        # d(J^T w)/dq at fixed w: column j of J is dp/dq_j, so d J[:, j]/dq = d(J e_j)/dq is the point-velocity
        # derivative for the unit velocity e_j (Pinocchio's LWA kinematic Hessian is not this point quantity).
        dJTw_dq = ws.dJTw
        for j in range(n):
            pin.computeForwardKinematicsDerivatives(model, data, q, ws.eye[j], ws.zero)
            dJ_j = pin.getPointVelocityDerivatives(model, data, frame.parentJoint, frame.placement, LWA)[0]
            dJTw_dq[j] = w @ dJ_j
        # friction direction varies with the tangential velocity: dw = -mu s'(v_t) dv_t t
        ds = (1.0 - s * s) / self.friction_smoothing
        dvt_dq = self.tangent @ v_dq
        dvt_dv = self.tangent @ J
        JTt = J.T @ self.tangent
        coef = lam * self.friction * ds
        cJTt = (coef * JTt)[:, None]  # broadcasting: np.outer costs more than the product on 3-vectors
        dR_dq -= lam * dJTw_dq - cJTt * dvt_dq
        dR_dv += cJTt * dvt_dv
        # constraint row c = n.(J a + gamma) + beta n.(J v)
        dc_dq = self.normal @ (a_dq + self.baumgarte * v_dq)
        dc_dv = self.normal @ (a_dv + self.baumgarte * J)
        # implicit differentiation of [[M, -Jw], [Jn, 0]] [a; lam] = ...: with R the residual derivatives
        # (columns q, v, t), da = -M^-1 R + b (Jn M^-1 R - dc) / (Jn b) (Schur complement on lambda)
        R = ws.rhs
        R[:, :n] = dR_dq
        R[:, n:2 * n] = dR_dv
        R[:, 2 * n] = -ctrl.kp * ws.desired(ctrl.desired, t)[1]  # d tau_c / dt enters R with a minus sign
        dc = ws.dc
        dc[:n] = dc_dq
        dc[n:2 * n] = dc_dv
        dc[2 * n] = 0.0
        MinvR = ws.Minv @ R
        sol = ws.b[:, None] * ((ws.Jn @ MinvR - dc) / ws.denom) - MinvR
        return a, sol[:, :n], sol[:, n:2 * n], sol[:, 2 * n]

    def derivatives(self, x: np.ndarray, t: float, ws: DynamicsWorkspace):
        """``(f, D1f, D2f)``: the vector field, its Jacobian in x (nx, nx) and its partial in t (nx,)."""
        n = self.nv
        a, da_dq, da_dv, da_dt = self._accel_jacobians(ws, x[:n], x[n:], t)
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = da_dq
        A[n:, n:] = da_dv
        ft = np.zeros(2 * n)
        ft[n:] = da_dt
        return np.concatenate((x[n:], a)), A, ft

    def second_derivative(self, x: np.ndarray, t: float, ws: DynamicsWorkspace,
                          A: np.ndarray | None = None, central: bool = False) -> np.ndarray:
        """``D1^2 a``: tensor (n, nx, nx) with ``T[j, k, l] = d^2 a_j / dx_k dx_l``.

        Finite differences of the analytic Jacobian (the position rows of f are linear in x, so only the
        accelerations have curvature): forward differences from ``A`` (the Jacobian at x, computed if not
        given) by default, central differences when ``central``.  ``psi o D1^2 f`` of eq. (16) is
        ``einsum('j,jkl', psi[n:], T)``.
        """
        n = self.nv
        nx = 2 * n
        T = np.empty((n, nx, nx))
        scale = np.maximum(1.0, np.abs(x))
        if not central and A is None:
            A = self.derivatives(x, t, ws)[1]
        for k in range(nx):
            hk = (self.fd_step if central else self.fd_step * 0.3) * scale[k]
            xp = x.copy()
            xp[k] += hk
            _, dqp, dvp, _ = self._accel_jacobians(ws, xp[:n], xp[n:], t)
            if central:
                xm = x.copy()
                xm[k] -= hk
                _, dqm, dvm, _ = self._accel_jacobians(ws, xm[:n], xm[n:], t)
                T[:, :n, k] = (dqp - dqm) / (2 * hk)
                T[:, n:, k] = (dvp - dvm) / (2 * hk)
            else:
                T[:, :n, k] = (dqp - A[n:, :n]) / hk
                T[:, n:, k] = (dvp - A[n:, n:]) / hk
        return 0.5 * (T + T.transpose(0, 2, 1))


@dataclass(frozen=True, eq=False)
class FlightDynamics(ModeDynamics):
    """The tip off the surface (a flight after a convex corner): the unconstrained arm under its controller,
    ``a = M^-1 (tau_c - D v - h)`` by Pinocchio's ABA, ``D1 f`` from its analytic ABA derivatives.  ``tangent``
    and ``normal`` are the face the tip left (for reports and the plastic impact of a landing from it)."""

    def _solve(self, ws: DynamicsWorkspace, q: np.ndarray, v: np.ndarray, t: float, inverse: bool = True):
        model, data = self.robot.model, ws.data
        ctrl = self.controller
        qd, _ = ws.desired(ctrl.desired, t)
        tau = ctrl.kp * (qd - q) - self.velocity_gain * v
        if ctrl.gravity_compensation:
            tau = tau + pin.computeGeneralizedGravity(model, data, q)
        return pin.aba(model, data, q, v, tau), 0.0

    def _accel_jacobians(self, ws: DynamicsWorkspace, q, v, t):
        model, data = self.robot.model, ws.data
        ctrl = self.controller
        a, _ = self._solve(ws, q, v, t)
        qd, qd_dot = ws.desired(ctrl.desired, t)
        tau = ctrl.kp * (qd - q) - self.velocity_gain * v
        dtau_dq = -np.diag(ctrl.kp)
        if ctrl.gravity_compensation:
            tau = tau + pin.computeGeneralizedGravity(model, data, q)
            dtau_dq = dtau_dq + pin.computeGeneralizedGravityDerivatives(model, data, q)
        ddq_dq, ddq_dv, Minv = pin.computeABADerivatives(model, data, q, v, tau)
        Minv = Minv.copy()
        Minv[ws.lower] = Minv.T[ws.lower]
        # the controller's torque depends on (q, v, t): chain through d a / d tau = M^-1
        return (a, ddq_dq + Minv @ dtau_dq, ddq_dv - Minv * self.velocity_gain[None, :],
                Minv @ (ctrl.kp * qd_dot))


_NATIVE_KINDS = {ModeDynamics: 1.0, FlightDynamics: 0.0}  # the native kernels' contact flag per class


def desired_arrays(desired, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q_d, qdot_d) at the times ``t`` as (len(t), n) arrays (one vectorised spline call each)."""
    return desired_positions(desired, t), _sampled(desired.qdot, t)


def desired_positions(desired, t: np.ndarray) -> np.ndarray:
    """q_d at the times ``t`` as a (len(t), n) array: what the forward simulation needs (no rates)."""
    return _sampled(desired.q, t)


def _sampled(fn, t: np.ndarray) -> np.ndarray:
    """``fn`` at the times ``t`` as a C-contiguous (len(t), n) array: one vectorised call, or one per time for a
    function that only takes scalar times."""
    out = np.asarray(fn(t), float)
    if out.ndim != 2 or out.shape[0] != t.size:
        out = np.array([np.asarray(fn(float(s)), float) for s in t])
    return np.ascontiguousarray(out)


@dataclass(eq=False)
class DynamicsWorkspace:
    """Mutable buffers for evaluating mode dynamics (the 'data' of the model/data split)."""

    robot: object
    backend_name: str | None = None  # "auto" | "native" | "python"; None: FEATLOC_NATIVE
    data: pin.Data = field(init=False)
    zero: np.ndarray = field(init=False)
    rhs: np.ndarray = field(init=False)
    dc: np.ndarray = field(init=False)
    lower: tuple = field(init=False)
    model_ng: pin.Model = field(init=False)
    data_ng: pin.Data = field(init=False)
    diag: tuple = field(init=False)
    eye: np.ndarray = field(init=False)
    dJTw: np.ndarray = field(init=False)
    desired_cache: dict = field(init=False)  # (q_d, qdot_d) by time, see desired()
    backend: object = field(init=False)  # the resolved featloc.backend.base.Backend (featloc.backend.select)
    # the last KKT solve of a mode's _solve, read by its derivatives at the same state
    Minv: np.ndarray | None = field(init=False, default=None)
    b: np.ndarray | None = field(init=False, default=None)
    denom: float | None = field(init=False, default=None)
    J: np.ndarray | None = field(init=False, default=None)
    w: np.ndarray | None = field(init=False, default=None)
    s: np.ndarray | None = field(init=False, default=None)
    lam: float | None = field(init=False, default=None)
    Jn: np.ndarray | None = field(init=False, default=None)
    Jw: np.ndarray | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        n = self.robot.model.nv
        self.data = self.robot.model.createData()
        # a gravity-free copy for M^-1 J^T w by ABA at zero velocity (see ModeDynamics._solve)
        self.model_ng = self.robot.model.copy()
        self.model_ng.gravity.setZero()
        self.data_ng = self.model_ng.createData()
        self.zero = np.zeros(n)
        self.rhs = np.zeros((n, 2 * n + 1))
        self.dc = np.zeros(2 * n + 1)
        self.lower = np.tril_indices(n, -1)
        self.diag = np.diag_indices(n)
        self.eye = np.eye(n)
        self.dJTw = np.zeros((n, n))
        self.desired_cache = {}
        self.backend = None

    def desired(self, desired, t: float):
        """(q_d(t), qdot_d(t)), cached by time: the RK4 stages, the derivative sweeps and every optimizer
        iteration evaluate the spline at the same grid times, and a scalar spline call costs more than f."""
        key = (id(desired), t)
        hit = self.desired_cache.get(key)
        if hit is None or hit[2] is not desired:
            if len(self.desired_cache) > 200_000:  # bounded: grids of a few thousand nodes repeat, tau nodes don't
                self.desired_cache.clear()
            hit = (np.asarray(desired.q(t), float), np.asarray(desired.qdot(t), float), desired)
            self.desired_cache[key] = hit
        return hit[0], hit[1]
