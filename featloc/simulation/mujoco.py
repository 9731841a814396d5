"""Validation against an independent physics engine: the scenario's robot and surface simulated in MuJoCo.

featloc's estimator and its simulator (:func:`featloc.simulate_trace`) share one model (rigid contact, plastic
impacts, smoothed Coulomb friction), so a fit to its own traces proves little.  This module builds the same
experiment in MuJoCo and returns a :class:`featloc.Trace` of joint angles sampled at the scenario's rate with a
ground truth measured in MuJoCo's state:

* **robot**: the MJCF is built from the *reduced* Pinocchio model of :class:`featloc.model.robot.Robot` (its
  kinematic tree, joint placements and axes, link masses, centres of mass and inertias, joint damping), so
  locked joints (the Omni's waist and gimbal) are already merged into their parents exactly as featloc sees
  them.  :func:`tip_position` and :func:`mass_matrix` expose MuJoCo's forward kinematics and joint-space
  inertia for the agreement tests.
* **tip**: a sphere of the scenario's ``[robot] tip_radius`` centred on the tip frame.
* **surface**: the scenario's polyline (:func:`scenario_surface`) as rigid prisms extruded along y; the
  polyline is cut at its concave corners into convex chains, each one convex mesh, so a convex corner (ledge
  top, bump top, hole rim) is a single edge of one body (no duplicate contacts there) and a concave corner is
  where two bodies meet (the sphere touches both, as a real one does).
* **contact**: MuJoCo's soft contact (explicit tip-surface ``<pair>`` s, elliptic cone, condim 3) with a
  stiff ``solref``/``solimp`` (:class:`ContactParams`): penetration ~0.02-0.1 mm under the scenario's forces.
  A friction change (no corner) is one flat body whose pair friction is switched, before every step, by which
  side of the boundary the tip is on (same rule as the ground truth below), because MuJoCo's friction is a
  per-geom (or per-pair) constant and two abutting boxes would share the contact over ~1 mm around the seam.
* **control**: the scenario's joint PD law ``kp (q_d(t) - q) - kd qdot`` plus, when
  ``gravity_compensation``, Pinocchio's ``g(q)`` of featloc's model (the controller's own model of the robot),
  applied as ``qfrc_applied`` at every MuJoCo step; joint damping is MuJoCo's implicit joint damping.

Ground truth (:class:`MujocoTruth`).  featloc reports a feature at the surface corner ``p_k`` and its impulse
time is when the model's tip centre reaches the corner of the centre path, which lies on the bisector line of
the corner (through ``p_k`` along ``n_1 + n_2``).  A real sphere rolls around a convex edge on an arc of radius
r (the contact point stays on the edge) and touches both faces of a concave corner at one instant; in both
cases the arc's/contact transfer's midpoint is on that bisector line.  So the MuJoCo truth is: ``tau_k`` = the
time at which MuJoCo's tip centre crosses the bisector line of corner k (linear interpolation between MuJoCo
steps), and the position is the corner ``p_k`` itself.  For a friction boundary (``n_1 = n_2``) the bisector
is the normal through the boundary point: the time at which the contact point ``c - r n`` passes it.

``mujoco`` is imported lazily: install the ``featloc[mujoco]`` extra.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np
import pinocchio as pin

__all__ = [
    "ContactParams",
    "MujocoRobot",
    "MujocoRun",
    "MujocoTruth",
    "Surface",
    "build_mjcf",
    "mass_matrix",
    "robot_mjcf",
    "scenario_surface",
    "simulate_mujoco",
    "tip_position",
]


def _mujoco() -> ModuleType:
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("featloc.simulation.mujoco needs MuJoCo: pip install 'featloc[mujoco]' "
                          f"(the mujoco extra; import failed: {exc})") from exc
    return mujoco


# --------------------------------------------------------------------------------------------------------
# Robot: MJCF from the reduced Pinocchio model
# --------------------------------------------------------------------------------------------------------


def _fmt(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(v))


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = pin.Quaternion(np.asarray(R, float))
    return np.array([q.w, q.x, q.y, q.z])


def _joint_axis(model: pin.Model, data: pin.Data, jid: int) -> tuple[str, np.ndarray]:
    """(MuJoCo joint type, axis in the joint frame) of a one-dof Pinocchio joint, from its motion subspace."""
    S = np.asarray(data.joints[jid].S).reshape(6)
    lin, ang = S[:3], S[3:]
    if np.linalg.norm(ang) > 1e-12 and np.linalg.norm(lin) < 1e-12:
        return "hinge", ang / np.linalg.norm(ang)
    if np.linalg.norm(lin) > 1e-12 and np.linalg.norm(ang) < 1e-12:
        return "slide", lin / np.linalg.norm(lin)
    raise ValueError(f"joint {model.names[jid]!r}: motion subspace {S} is neither a rotation nor a translation")


def robot_mjcf(robot, *, tip_geom: bool = True, body_prefix: str = "") -> str:
    """The ``<worldbody>`` content of ``robot``'s reduced Pinocchio model as MJCF bodies.

    One body per free joint at Pinocchio's joint placement (``model.jointPlacements``), with the joint's axis,
    its mass, centre of mass and full inertia matrix (``model.inertias``: locked children are already merged by
    ``pin.buildReducedModel``), the robot's viscous joint damping, no limits and no armature.  A site
    ``tip`` (and, if ``tip_geom``, a sphere geom ``tip`` of the robot's ``tip_radius``) sits at the tip frame.
    """
    model = robot.model
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(int(model.parents[j]), []).append(j)
    tip = model.frames[robot.tip_frame_id]
    damping = np.asarray(robot.damping, float)

    def body(jid: int, indent: str) -> list[str]:
        M = model.jointPlacements[jid]
        inertia = model.inertias[jid]
        kind, axis = _joint_axis(model, data, jid)
        idx = model.joints[jid].idx_v
        I = np.asarray(inertia.inertia)  # about the COM, in the body frame
        lines = [f'{indent}<body name="{body_prefix}{model.names[jid]}" pos="{_fmt(M.translation)}" '
                 f'quat="{_fmt(_quat_wxyz(M.rotation))}">',
                 f'{indent}  <joint name="{model.names[jid]}" type="{kind}" axis="{_fmt(axis)}" '
                 f'damping="{damping[idx]:.17g}" limited="false" armature="0"/>']
        mass = float(inertia.mass)
        if mass > 0:
            full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
            lines.append(f'{indent}  <inertial pos="{_fmt(inertia.lever)}" mass="{mass:.17g}" '
                         f'fullinertia="{_fmt(full)}"/>')
        if int(tip.parentJoint) == jid:
            p = tip.placement.translation
            lines.append(f'{indent}  <site name="tip" pos="{_fmt(p)}" size="0.001"/>')
            if tip_geom:
                r = max(float(robot.tip_radius), 1e-4)
                lines.append(f'{indent}  <geom name="tip" type="sphere" size="{r:.17g}" pos="{_fmt(p)}" '
                             'contype="0" conaffinity="0" mass="0" rgba="0.85 0.15 0.15 1"/>')
        for c in children.get(jid, []):
            lines.extend(body(c, indent + "  "))
        lines.append(f"{indent}</body>")
        return lines

    if int(model.frames[robot.tip_frame_id].parentJoint) == 0:
        raise ValueError(f"robot {robot.name!r}: the tip frame is fixed to the base; nothing to simulate")
    out: list[str] = []
    for c in children.get(0, []):
        out.extend(body(c, "    "))
    return "\n".join(out)


@dataclass
class MujocoRobot:
    """A compiled MuJoCo model of a featloc robot (and possibly a surface), with its data.

    ``joint_qpos`` / ``joint_dof`` map featloc's joint order (``robot.joint_names``) to MuJoCo's ``qpos``
    and ``qvel`` addresses; ``tip_site`` is the id of the tip site.
    """

    robot: object
    model: object
    data: object
    joint_qpos: np.ndarray
    joint_dof: np.ndarray
    tip_site: int

    @classmethod
    def from_xml(cls, robot, xml: str) -> MujocoRobot:
        """Compile ``xml`` (from :func:`build_mjcf`) for ``robot``."""
        mj = _mujoco()
        model = mj.MjModel.from_xml_string(xml)
        data = mj.MjData(model)
        qadr, dadr = [], []
        for name in robot.joint_names:
            jid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"MuJoCo model has no joint {name!r}")
            qadr.append(model.jnt_qposadr[jid])
            dadr.append(model.jnt_dofadr[jid])
        site = mj.mj_name2id(model, mj.mjtObj.mjOBJ_SITE, "tip")
        return cls(robot, model, data, np.array(qadr), np.array(dadr), int(site))

    def set_state(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Set MuJoCo's joint positions (and velocities) from featloc model coordinates; runs ``mj_forward``."""
        mj = _mujoco()
        self.data.qpos[:] = 0.0
        self.data.qvel[:] = 0.0
        self.data.qpos[self.joint_qpos] = np.asarray(q, float)
        if v is not None:
            self.data.qvel[self.joint_dof] = np.asarray(v, float)
        mj.mj_forward(self.model, self.data)

    def q(self) -> np.ndarray:
        """Current joint positions in featloc's order (model coordinates)."""
        return self.data.qpos[self.joint_qpos].copy()

    def v(self) -> np.ndarray:
        """Current joint velocities in featloc's order."""
        return self.data.qvel[self.joint_dof].copy()

    def tip(self) -> np.ndarray:
        """World position (3,) of the tip site (the tip sphere's centre)."""
        return self.data.site_xpos[self.tip_site].copy()


def _robot_only_xml(robot) -> str:
    return (f'<mujoco model="{robot.name}">\n  <compiler angle="radian" autolimits="true"/>\n'
            f'  <option gravity="0 0 -9.81"/>\n  <worldbody>\n{robot_mjcf(robot)}\n  </worldbody>\n</mujoco>')


def tip_position(robot, q: np.ndarray, mj_robot: MujocoRobot | None = None) -> np.ndarray:
    """MuJoCo's forward kinematics of the tip centre (3,) at featloc model configuration ``q``."""
    mr = mj_robot or MujocoRobot.from_xml(robot, _robot_only_xml(robot))
    mr.set_state(q)
    return mr.tip()


def mass_matrix(robot, q: np.ndarray, mj_robot: MujocoRobot | None = None) -> np.ndarray:
    """MuJoCo's joint-space inertia matrix (nv, nv) at ``q``, in featloc's joint order."""
    mj = _mujoco()
    mr = mj_robot or MujocoRobot.from_xml(robot, _robot_only_xml(robot))
    mr.set_state(q)
    M = np.zeros((mr.model.nv, mr.model.nv))
    if hasattr(mr.data, "qM"):  # mujoco 3.x: mj_fullM(m, dst, qM)
        mj.mj_fullM(mr.model, M, mr.data.qM)
    else:  # mujoco >= 4: mj_fullM(m, d, dst)
        mj.mj_fullM(mr.model, mr.data, M)
    return M[np.ix_(mr.joint_dof, mr.joint_dof)]


# --------------------------------------------------------------------------------------------------------
# Surface
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Surface:
    """A polyline surface in the world x-z plane: ``K`` breakpoints between ``K + 1`` straight segments.

    ``corners`` (K, 2) are the breakpoints on the surface (a corner, or a friction boundary where two
    consecutive segments have the same angle), ``angles`` (K+1,) the segment angles (rad, from +x towards +z,
    as :class:`featloc.model.scenario.Mode`), ``friction`` (K+1,) the Coulomb coefficients, ``names`` the modes.
    ``x_range`` is the x extent of the modelled surface (the first and last segments are extended to it).
    """

    corners: np.ndarray
    angles: np.ndarray
    friction: np.ndarray
    names: tuple[str, ...]
    x_range: tuple[float, float]

    @property
    def K(self) -> int:
        """Number of breakpoints (features)."""
        return int(self.corners.shape[0])

    def tangent(self, i: int) -> np.ndarray:
        """Unit tangent (x, z) of segment ``i``."""
        return np.array([math.cos(self.angles[i]), math.sin(self.angles[i])])

    def normal(self, i: int) -> np.ndarray:
        """Unit outward normal (x, z) of segment ``i`` (the tangent rotated by +90 degrees)."""
        return np.array([-math.sin(self.angles[i]), math.cos(self.angles[i])])

    def crossing_direction(self, k: int) -> np.ndarray:
        """Unit vector ``m_k`` across the bisector line of breakpoint ``k`` (the mean tangent): the tip centre
        ``c`` has passed breakpoint k when ``(c - p_k) . m_k > 0``."""
        m = self.tangent(k) + self.tangent(k + 1)
        return m / np.linalg.norm(m)

    def vertices(self) -> np.ndarray:
        """The polyline's points (K + 2, 2): the start at ``x_range[0]``, the breakpoints, the end."""
        p0 = self.corners[0] + (self.x_range[0] - self.corners[0][0]) * np.array([1.0, math.tan(self.angles[0])])
        pe = self.corners[-1] + (self.x_range[1] - self.corners[-1][0]) * np.array([1.0, math.tan(self.angles[-1])])
        return np.vstack((p0, self.corners, pe))

    def convex_chains(self) -> list[np.ndarray]:
        """The polyline cut at its concave corners (angle increasing: the surface turns up) into chains of
        points whose turns are all convex or straight; each chain is the top of one convex prism."""
        pts = self.vertices()
        chains, start = [], 0
        for k in range(self.K):
            if self.angles[k + 1] > self.angles[k] + 1e-12:  # concave corner at pts[k + 1]
                chains.append(pts[start:k + 2])
                start = k + 1
        chains.append(pts[start:])
        return chains

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (N,) of each (x, z) point of ``points`` (N, 2) from the polyline."""
        P = np.atleast_2d(np.asarray(points, float))
        V = self.vertices()
        best = np.full(P.shape[0], np.inf)
        for a, b in zip(V[:-1], V[1:], strict=True):
            ab = b - a
            s = np.clip((P - a) @ ab / (ab @ ab), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(P - (a + s[:, None] * ab), axis=1))
        return best

    def segment_at(self, c: np.ndarray) -> int:
        """Index of the segment the tip centre ``c`` (x, z) is on: the number of breakpoints passed."""
        c = np.asarray(c, float)[:2]
        i = 0
        for k in range(self.K):
            if (c - self.corners[k]) @ self.crossing_direction(k) > 0:
                i = k + 1
            else:
                break
        return i


def scenario_surface(scenario, *, margin: float = 0.04) -> Surface:
    """The surface of ``scenario`` along its mode sequence.

    A scenario defines its surface implicitly: the corners are where its hybrid model's tip is at
    ``[simulation] tau`` (``examples/make_surfaces.py`` chose tau so that the tip reaches the designed
    corners).  So the breakpoints are featloc's truth positions of the noise-free plastic-impact simulation
    (:func:`featloc.simulate_trace`, on the surface: the tip centre offset by the tip radius), and the segment
    angles and friction are the modes'.  This is the experiment's *geometry*; the times and everything MuJoCo
    does on it are independent of featloc's model.  The first and last segments are extended ``margin`` beyond
    the tip's x range.
    """
    from featloc.simulation.simulate import simulate_trace

    trace, truth = simulate_trace(scenario, scenario.simulation.tau)
    robot = scenario.robot
    tips = robot.tip_positions(robot.measured_to_model(trace.q))
    modes = [scenario.modes[s] for s in scenario.sequence]
    return Surface(np.asarray(truth.positions, float), np.array([m.angle for m in modes]),
                   np.array([m.friction for m in modes]), tuple(scenario.sequence),
                   (float(tips[:, 0].min() - margin), float(tips[:, 0].max() + margin)))


# --------------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContactParams:
    """MuJoCo contact and integration settings.

    ``solref = (timeconst, dampratio)``: a 1 ms, critically damped contact is ~10 MuJoCo steps of 0.1 ms (MuJoCo
    wants timeconst >= 2 timesteps) and gives penetrations of a few hundredths of a millimetre under these
    fingers' 0.1-1 N; ``solimp`` near 1 makes the impedance almost constant (stiff from the first micron).  The
    impacts are then over within ~2 ms, against featloc's instantaneous plastic impact.
    """

    timestep: float = 1e-4
    solref: tuple[float, float] = (0.001, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.0005, 0.5, 2.0)
    cone: str = "elliptic"
    condim: int = 3
    half_width: float = 0.02  # y half extent of the surface prisms, m
    depth: float = 0.02  # how far the prisms reach below the lowest surface point, m


def build_mjcf(robot, surface: Surface | None = None, contact: ContactParams | None = None) -> str:
    """The MJCF document of ``robot`` (:func:`robot_mjcf`) and, if given, the ``surface`` as convex prisms with
    explicit tip-surface contact pairs of the first segment's friction (switched at run time by
    :func:`simulate_mujoco` for friction changes)."""
    c = contact or ContactParams()
    assets, geoms, pairs = [], [], []
    if surface is not None:
        zb = float(surface.vertices()[:, 1].min()) - c.depth
        w = c.half_width
        for i, chain in enumerate(surface.convex_chains()):
            top = [(x, z) for x, z in chain]
            poly = top + [(chain[-1][0], zb), (chain[0][0], zb)]
            verts = [(x, y, z) for x, z in poly for y in (-w, w)]
            assets.append(f'    <mesh name="surface{i}" vertex="{_fmt(verts)}"/>')
            geoms.append(f'    <geom name="surface{i}" type="mesh" mesh="surface{i}" contype="0" conaffinity="0" '
                         'rgba="0.6 0.6 0.6 1"/>')
            mu = float(surface.friction[0])
            pairs.append(f'    <pair geom1="tip" geom2="surface{i}" condim="{c.condim}" '
                         f'friction="{mu:.17g} {mu:.17g} 0.005 0.0001 0.0001" solref="{_fmt(c.solref)}" '
                         f'solimp="{_fmt(c.solimp)}"/>')
    asset = "  <asset>\n" + "\n".join(assets) + "\n  </asset>\n" if assets else ""
    contact_xml = "  <contact>\n" + "\n".join(pairs) + "\n  </contact>\n" if pairs else ""
    return (f'<mujoco model="{robot.name}-validation">\n'
            '  <compiler angle="radian" autolimits="true"/>\n'
            f'  <option timestep="{c.timestep:.17g}" gravity="0 0 -9.81" integrator="implicitfast" '
            f'cone="{c.cone}" solver="Newton" iterations="100" tolerance="1e-12"/>\n'
            f"{asset}"
            "  <worldbody>\n" + "\n".join(geoms) + "\n" + robot_mjcf(robot) + "\n  </worldbody>\n"
            f"{contact_xml}</mujoco>\n")


# --------------------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MujocoTruth:
    """Ground truth of a MuJoCo trace (see the module docstring for the definition).

    ``tau`` (K,) s: when MuJoCo's tip centre crosses each breakpoint's bisector line; ``positions`` (K, 2): the
    breakpoints on the surface (x, z), m; ``tip_positions`` (K, 2): MuJoCo's tip centre at ``tau``.
    """

    sequence: tuple[str, ...]
    tau: np.ndarray
    positions: np.ndarray
    tip_positions: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return {"sequence": list(self.sequence), "tau": self.tau.tolist(), "positions": self.positions.tolist(),
                "tip_positions": self.tip_positions.tolist()}


@dataclass
class MujocoRun:
    """Result of :func:`simulate_mujoco`: the sampled trace, the ground truth and contact diagnostics.

    After the first ``settle`` seconds: ``max_penetration`` (m), ``min_force`` / ``max_force`` (N, total
    normal force on the tip), ``max_separation`` (m, the largest distance between the sphere and the surface:
    a lift-off; from the tip centre's distance to the polyline at the samples) and ``separated_s``, the time
    during which the sphere is more than 10 um off the surface (MuJoCo's frictional soft contact also makes
    micron-sized hops while sliding, which this ignores).
    ``tip`` (N, 3) is the tip centre at the trace's samples and ``normal_force`` (N,) the total normal contact
    force on the tip, averaged over the MuJoCo steps of the sample interval before each sample (N; the force of
    single steps chatters between 0 and a multiple of its mean while sliding, the micron hops above, which also
    make ``min_force`` 0; 0 at the first sample).
    """

    trace: object
    truth: MujocoTruth
    surface: Surface
    max_penetration: float
    min_force: float
    max_force: float
    max_separation: float
    separated_s: float
    tip: np.ndarray = field(repr=False)
    xml: str = field(repr=False, default="")
    normal_force: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    def diagnostics(self) -> dict:
        """Contact diagnostics as a JSON-ready dict (mm, N, ms)."""
        return {"max_penetration_mm": self.max_penetration * 1e3, "min_normal_force_N": self.min_force,
                "max_normal_force_N": self.max_force, "max_separation_mm": self.max_separation * 1e3,
                "separated_ms": self.separated_s * 1e3}


def simulate_mujoco(scenario, *, contact: ContactParams | None = None, surface: Surface | None = None,
                    noise: float = 0.0, seed: int = 0, settle: float = 0.005) -> MujocoRun:
    """Simulate ``scenario`` in MuJoCo; return the joint-angle trace at the scenario's samples and the truth.

    The robot starts at ``[simulation] q0`` (tip sphere touching the first segment) with the desired velocity
    ``qdot_d(t0)`` projected onto that segment (as :func:`featloc.simulate_trace` does), and is driven by the
    scenario's PD law with its desired path ``q_d(t)``.  Joint angles are sampled every ``[simulation] dt`` from
    ``t0`` to ``tf`` and recorded in the scenario's measured coordinates (``Robot.model_to_measured``: the
    Omni's absolute elbow).  ``noise`` adds Gaussian noise (rad, ``seed``) to the recorded angles.
    """
    mj = _mujoco()
    from featloc.io.trace import Trace
    from featloc.model.system import consistent_state, hybrid_system
    from featloc.simulation.noise import add_noise

    c = contact or ContactParams()
    robot = scenario.robot
    surf = surface or scenario_surface(scenario)
    xml = build_mjcf(robot, surf, c)
    mr = MujocoRobot.from_xml(robot, xml)
    model, data = mr.model, mr.data
    ctrl = scenario.controller
    kp, kd = np.asarray(ctrl.kp, float), np.asarray(ctrl.kd, float)
    pdata = robot.create_data()
    sim = scenario.simulation
    t0, tf, dt = float(sim.t0), float(scenario.simulation_tf), float(sim.dt)
    n_samples = int(round((tf - t0) / dt)) + 1
    per_sample = int(round(dt / c.timestep))
    if abs(per_sample * c.timestep - dt) > 1e-12:
        raise ValueError(f"the sample interval {dt} s is not a multiple of the MuJoCo timestep {c.timestep} s")
    system = hybrid_system(scenario, scenario.sequence)
    x0 = consistent_state(system.modes[0], np.asarray(scenario.simulation_q0, float),
                          np.asarray(ctrl.desired.qdot(t0), float))
    n = robot.nv
    mr.set_state(x0[:n], x0[n:])
    data.time = t0
    pair_mu = surf.friction[0]
    npair = model.npair

    def set_friction(i: int) -> None:
        nonlocal pair_mu
        mu = surf.friction[i]
        if mu != pair_mu:
            model.pair_friction[:npair, 0] = mu
            model.pair_friction[:npair, 1] = mu
            pair_mu = mu

    Q = np.empty((n_samples, n))
    tips = np.empty((n_samples, 3))
    forces = np.zeros(n_samples)
    K = surf.K
    tau = np.full(K, np.nan)
    tip_at = np.full((K, 2), np.nan)
    dirs = [surf.crossing_direction(k) for k in range(K)]
    prev_tip = mr.tip()[[0, 2]]
    prev_s = np.array([(prev_tip - surf.corners[k]) @ dirs[k] for k in range(K)])
    max_pen, fmin, fmax = 0.0, np.inf, 0.0
    force6 = np.zeros(6)
    f_sum = 0.0
    n_steps = (n_samples - 1) * per_sample
    for step in range(n_steps + 1):
        if step % per_sample == 0:
            i = step // per_sample
            Q[i] = mr.q()
            tips[i] = mr.tip()
            forces[i] = f_sum / per_sample
            f_sum = 0.0
        if step == n_steps:
            break
        t = data.time
        q, v = mr.q(), mr.v()
        tau_c = kp * (ctrl.desired.q(t) - q) - kd * v
        if ctrl.gravity_compensation:
            tau_c = tau_c + pin.computeGeneralizedGravity(robot.model, pdata, q)
        data.qfrc_applied[mr.joint_dof] = tau_c
        set_friction(surf.segment_at(prev_tip))
        mj.mj_step(model, data)
        tip = mr.tip()[[0, 2]]
        for k in range(K):
            s = (tip - surf.corners[k]) @ dirs[k]
            if np.isnan(tau[k]) and prev_s[k] <= 0 < s:
                a = prev_s[k] / (prev_s[k] - s)  # linear interpolation within the step
                tau[k] = data.time - c.timestep * (1 - a)
                tip_at[k] = prev_tip + a * (tip - prev_tip)
            prev_s[k] = s
        prev_tip = tip
        fn = 0.0
        for j in range(data.ncon):
            mj.mj_contactForce(model, data, j, force6)
            fn += force6[0]
        f_sum += fn
        if data.time >= t0 + settle:
            for j in range(data.ncon):
                max_pen = max(max_pen, -float(data.contact[j].dist))
            fmin, fmax = min(fmin, fn), max(fmax, fn)
    t = t0 + dt * np.arange(n_samples)
    keep = t >= t0 + settle
    gaps = surf.distance(tips[keep][:, [0, 2]]) - float(robot.tip_radius)
    max_sep = float(max(gaps.max(), 0.0)) if gaps.size else 0.0
    separated = float(np.count_nonzero(gaps > 1e-5) * dt)
    trace = Trace(t, robot.model_to_measured(Q), tuple(robot.joint_names), source=f"MuJoCo {mj.__version__}")
    if noise > 0:
        trace = add_noise(trace, noise, seed)
    truth = MujocoTruth(tuple(scenario.sequence), tau, surf.corners.copy(), tip_at)
    return MujocoRun(trace, truth, surf, max_pen, float(fmin), float(fmax), max_sep, separated, tips, xml, forces)
