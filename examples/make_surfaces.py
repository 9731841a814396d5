"""Generate the surface scenarios of ``examples/scenarios/surfaces/``: ledge, bump, hole and friction change for
``finger3r`` and the Omni (2-DOF planar: shoulder and elbow, the other joints locked).

Each surface is designed as the **tip-centre path**, a polyline of straight segments (a feature height of about
1/20 of the arm: 6 mm for the 0.12 m finger, 8 mm for the Omni's 0.133 m links; 30 degree flanks).  The
desired joint path ``qd_<kind>_<robot>.csv`` is planned so that the joint PD controller makes the tip follow
that polyline at constant speed along +x while pressing with a constant normal force: the inverse kinematics q
of the planned path plus ``kp^-1`` times the inverse-dynamics torque (M qdd + C qd + damping, minus the planned
contact force J^T (n - mu t) lambda_0; gravity is compensated), with the contact direction switched over 10 ms
around the tip's arrival at each corner.  The plan uses the friction of the first segment (the controller
does not know about a friction change).  The velocity jump at a corner is left to the plastic impact.  The
truth impulse times ``tau`` are then found by simulation, one feature after the other: ``tau_k`` is the time
at which the simulated tip reaches the designed corner ``x_k`` (the surface of a simulated trace is implicit:
its corners are where the tip is at ``tau``); plan and tau are iterated until tau is stable.  Finally the
realism checks of ``examples/_common.realism`` are printed: the normal contact force stays positive, the tip
keeps sliding forward, and the mode Jacobians stay below ~1000 1/s (not stiff for RK4 at 1 kHz).

Run: ``python examples/make_surfaces.py [kind_robot ...]`` (rewrites the TOML and CSV files).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import tomllib

from featloc.io.scenario_toml import scenario_from_dict
from featloc.model.robot import load_robot
from featloc.simulation.simulate import ik_tip_path, simulate_trace

HERE = Path(__file__).resolve().parent / "scenarios"
OUT = HERE / "surfaces"
sys.path.insert(0, str(HERE.parent))
from _common import realism  # noqa: E402


@dataclass(frozen=True)
class RobotSetup:
    name: str
    joints: tuple[str, ...]
    locked: str  # TOML inline table
    relative: str  # [robot] measured_relative_to
    kp: tuple[float, ...]
    kd: tuple[float, ...]
    damping: tuple[float, ...]
    posture: tuple[float, ...]
    x_start: float  # tip centre at t0, m
    z_flat: float
    height: float  # feature height, m
    speed: float  # m/s along x
    force: float  # planned normal contact force, N
    blend: float  # duration of the switch of the planned contact direction at a corner, s
    tip_radius: float
    slope_deg: float  # flank angle of ledges, bumps and holes

    def robot_toml(self) -> str:
        return (f'urdf = "{self.name}"\ntip_frame = "tip"\ntip_radius = {self.tip_radius:g}\n'
                f"locked_joints = {self.locked}\ndamping = {_vec(self.damping)}\n"
                f"measured_relative_to = {self.relative}")

    def controller_toml(self) -> str:
        return (f'kind = "joint_pd"\nkp = {_vec(self.kp)}\nkd = {_vec(self.kd)}\ngravity_compensation = true')


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:g}" for x in v) + "]"


FINGER = RobotSetup(
    "finger3r", ("joint1", "joint2", "joint3"), "{}", "{}", kp=(1.0, 0.6, 0.3), kd=(0.004, 0.002, 0.001),
    damping=(0.0005, 0.0003, 0.0001), posture=(-0.8, 0.56, 0.95), x_start=-0.035, z_flat=-0.095, height=0.006,
    speed=0.16, force=0.3, blend=0.010, tip_radius=0.008, slope_deg=30.0)

# the Omni records the forearm angle relative to the base (parallelogram elbow): docs/robots.md
OMNI = RobotSetup(
    "omni", ("shoulder", "elbow"), "{waist = 0.0, yaw = 0.0, pitch = 0.0, roll = 0.0}", '{elbow = "shoulder"}',
    kp=(12.0, 8.0), kd=(0.04, 0.025), damping=(0.002, 0.002), posture=(-0.3, 0.5), x_start=0.125, z_flat=-0.06,
    height=0.008, speed=0.15, force=1.0, blend=0.010, tip_radius=0.004, slope_deg=30.0)


@dataclass(frozen=True)
class Design:
    kind: str
    modes: dict  # name -> (angle_deg, friction)
    sequence: tuple[str, ...]
    lengths: tuple[float, ...]  # x extent of every segment but the last (m)
    tf: float
    comment: str


def _tf(lengths, rb: RobotSetup) -> float:
    """Horizon: the features plus 12 mm of the last segment and 20 ms, within 0.38-0.6 s."""
    return float(np.clip(np.ceil(((sum(lengths) + 0.012) / rb.speed + 0.02) * 100) / 100, 0.38, 0.6))


def design(kind: str, rb: RobotSetup) -> Design:
    h, a = rb.height, rb.slope_deg
    run = h / np.tan(np.radians(a))  # x extent of a slope
    mu = 0.2
    if kind == "ledge":
        return Design(kind, {"flat": (0.0, mu), "slope": (a, mu)}, ("flat", "slope", "flat"),
                      (0.028, run), _tf((0.028, run), rb), f"flat -> {a:g} deg slope -> flat, {h * 1e3:g} mm higher")
    inner = (0.018, run, 0.014, run)
    if kind == "bump":
        return Design(kind, {"flat": (0.0, mu), "up": (a, mu), "top": (0.0, mu), "down": (-a, mu)},
                      ("flat", "up", "top", "down", "flat"), inner, _tf(inner, rb),
                      f"a {h * 1e3:g} mm trapezoidal bump with {a:g} deg flanks")
    if kind == "hole":
        return Design(kind, {"flat": (0.0, mu), "down": (-a, mu), "bottom": (0.0, mu), "up": (a, mu)},
                      ("flat", "down", "bottom", "up", "flat"), inner, _tf(inner, rb),
                      f"a {h * 1e3:g} mm trapezoidal hole with {a:g} deg flanks")
    if kind == "friction":
        return Design(kind, {"smooth": (0.0, 0.1), "rough": (0.0, 0.4)}, ("smooth", "rough"), (0.03,), _tf((0.03,), rb),
                      "one flat surface whose friction coefficient changes from 0.1 to 0.4 (no corner)")
    raise ValueError(kind)


def centre_polyline(d: Design, rb: RobotSetup) -> np.ndarray:
    """Corners (K+1, 2) of the designed tip-centre path: the start point, then the K corners."""
    pts = [np.array([rb.x_start, rb.z_flat])]
    for name, length in zip(d.sequence[:-1], d.lengths, strict=True):
        ang = np.radians(d.modes[name][0])
        pts.append(pts[-1] + length * np.array([1.0, np.tan(ang)]))
    return np.array(pts)


def smoothstep(s):
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def planned_path(d: Design, rb: RobotSetup, t: np.ndarray) -> np.ndarray:
    """The planned tip-centre path (N, 2): the designed polyline at x = x_start + speed t."""
    P = centre_polyline(d, rb)
    x = rb.x_start + rb.speed * t
    ang = np.radians(d.modes[d.sequence[-1]][0])
    P = np.vstack((P, P[-1] + (x.max() + 0.01 - P[-1][0]) * np.array([1.0, np.tan(ang)])))
    return np.column_stack((x, np.interp(x, P[:, 0], P[:, 1])))


def piecewise_gradient(y: np.ndarray, t: np.ndarray, breaks) -> np.ndarray:
    """d y / d t on each piece between ``breaks`` separately (no delta at a corner of the planned path: the
    velocity jump there is the plastic impact, not a planned acceleration)."""
    out = np.empty_like(y)
    edges = np.concatenate(([0], np.searchsorted(t, breaks), [t.size]))
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b - a >= 2:
            out[a:b] = np.gradient(y[a:b], t[a:b], axis=0)
        elif b > a:
            out[a:b] = out[a - 1] if a else 0.0
    return out


def desired_joint_path(d: Design, rb: RobotSetup, robot, t: np.ndarray, arrivals, q_start) -> np.ndarray:
    """q_d(t) such that the PD controller makes the tip follow the planned path with the planned normal force:
    ``q_d = q + kp^-1 (M qdd + C qd + (kd + D) qd - J^T (n - mu t) lambda_0)`` (gravity is compensated), with q
    the inverse kinematics of the planned path and (n, t, mu) those of the segment the tip is expected on,
    switched over ``blend`` seconds around the tip's expected arrival at each corner (``arrivals``).  The
    friction in the plan is that of the first segment: the controller does not know a friction change."""
    q = ik_tip_path(robot, planned_path(d, rb, t), q_start, posture=np.array(rb.posture))
    corners = (corner_x(d, rb) - rb.x_start) / rb.speed
    qd = piecewise_gradient(q, t, corners)
    qdd = piecewise_gradient(qd, t, corners)
    mu = d.modes[d.sequence[0]][1]
    angle = np.full(t.size, np.radians(d.modes[d.sequence[0]][0]))
    for k, T in enumerate(arrivals):
        w = smoothstep((t - T) / rb.blend + 0.5)
        angle = (1 - w) * angle + w * np.radians(d.modes[d.sequence[k + 1]][0])
    kp, kd, damping = np.array(rb.kp), np.array(rb.kd), np.array(rb.damping)
    data = robot.create_data()
    out = np.empty_like(q)
    for i in range(t.size):
        a = angle[i]
        w3 = np.array([-np.sin(a), 0.0, np.cos(a)]) - mu * np.array([np.cos(a), 0.0, np.sin(a)])
        M = pin.crba(robot.model, data, q[i])
        M = np.triu(M) + np.triu(M, 1).T
        c = pin.nonLinearEffects(robot.model, data, q[i], qd[i]) - pin.computeGeneralizedGravity(robot.model, data,
                                                                                                   q[i])
        tau = M @ qdd[i] + c + (kd + damping) * qd[i] - robot.tip_jacobian(q[i]).T @ w3 * rb.force
        out[i] = q[i] + tau / kp
    return out


def toml_text(d: Design, rb: RobotSetup, csv_name: str, tau, q0) -> str:
    modes = "\n".join(f"[modes.{name}]\nangle_deg = {ang:g}\nfriction = {mu:g}\n" for name, (ang, mu) in
                      d.modes.items())
    seq = ", ".join(f'"{s}"' for s in d.sequence)
    tau_s = ", ".join(f"{v:.4f}" for v in tau)
    q0_s = ", ".join(f"{v:.10g}" for v in q0)
    return f"""# {d.kind} for {rb.name}: {d.comment}.
# Generated by examples/make_surfaces.py: desired joint path planned for {rb.speed:g} m/s along +x with a
# {rb.force:g} N normal force; feature positions are reported on the surface (tip centre offset by tip_radius).
name = "{d.kind}-{rb.name}"

[robot]
{rb.robot_toml()}

[controller]
{rb.controller_toml()}
desired = "{csv_name}"

{modes}
[features]
sequence = [{seq}]
default = "{d.sequence[0]}"

[contact]
friction_smoothing = 0.05
baumgarte = 20.0

[measurement]
smoothing_sigma = "auto"  # from the noise estimated on each trace (0: none)

[simulation]
t0 = 0.0
tf = {d.tf:g}
dt = 0.001
tau = [{tau_s}]
q0 = [{q0_s}]
"""


def load_text(text: str, path: Path):
    return scenario_from_dict(tomllib.loads(text), path.parent, source=str(path), path=path)


def corner_x(d: Design, rb: RobotSetup) -> np.ndarray:
    return rb.x_start + np.cumsum(d.lengths)


def find_tau(sc, d: Design, rb: RobotSetup) -> list[float]:
    """tau_k = time at which the simulated tip (in mode k) reaches the designed corner x_k."""
    tau: list[float] = []
    for k, xc in enumerate(corner_x(d, rb)):
        trace, _ = simulate_trace(sc, tau, sequence=d.sequence[:k + 1])
        x = sc.robot.tip_positions(sc.robot.measured_to_model(trace.q))[:, 0]
        after = trace.t > (tau[-1] if tau else trace.t[0])
        i = np.flatnonzero(after & (x >= xc))
        if i.size == 0:
            raise RuntimeError(f"{d.kind}-{rb.name}: the tip never reaches x = {xc:.4f} (feature {k + 1})")
        i = i[0]
        tk = trace.t[i - 1] + (xc - x[i - 1]) / (x[i] - x[i - 1]) * (trace.t[i] - trace.t[i - 1])
        tau.append(round(float(tk), 4))
    return tau


def make(kind: str, rb: RobotSetup, iterations: int = 4, out: Path = OUT) -> Path:
    """Design, plan and write ``<kind>_<robot>.toml`` and its ``qd_<kind>_<robot>.csv`` into ``out``; returns the
    TOML path.  Another flank angle is ``dataclasses.replace(OMNI, slope_deg=...)``."""
    d = design(kind, rb)
    t = np.arange(-0.02, d.tf + 0.05 + 1e-9, 0.001)
    csv_name = f"qd_{kind}_{rb.name}.csv"
    path = out / f"{kind}_{rb.name}.toml"
    out.mkdir(parents=True, exist_ok=True)
    robot = rb_robot(rb)
    posture = np.array(rb.posture)
    q0 = ik_tip_path(robot, np.array([[rb.x_start, rb.z_flat]]), posture, posture=posture)[0]
    tau = list((corner_x(d, rb) - rb.x_start) / rb.speed)  # first guess of the arrivals
    every = 2  # the CSV keeps every 2nd ms (cubic spline in between)
    for _ in range(iterations):
        q = desired_joint_path(d, rb, robot, t, tau, q0)
        np.savetxt(out / csv_name, np.column_stack((t, q))[::every], delimiter=",",
                   header="t," + ",".join(rb.joints), comments="", fmt="%.10g")
        sc = load_text(toml_text(d, rb, csv_name, tau, q0), path)
        new_tau = find_tau(sc, d, rb)
        done = np.max(np.abs(np.subtract(new_tau, tau))) < 2e-4
        tau = new_tau
        if done:
            break
    text = toml_text(d, rb, csv_name, tau, q0)
    sc = load_text(text, path)
    path.write_text(text, encoding="utf-8")
    print(f"{path.name}: tau = {tau}; {realism(sc).summary()}", flush=True)
    return path


_ROBOTS: dict = {}


def rb_robot(rb: RobotSetup):
    """The robot model used for inverse kinematics (tip frame, free joints as in the scenario)."""
    if rb.name not in _ROBOTS:
        locked = {"waist": 0.0, "yaw": 0.0, "pitch": 0.0, "roll": 0.0} if rb.name == "omni" else {}
        _ROBOTS[rb.name] = load_robot(rb.name, locked_joints=locked, damping=list(rb.damping))
    return _ROBOTS[rb.name]


def main(argv: list[str]) -> None:
    wanted = set(argv)
    for rb in (FINGER, OMNI):
        for kind in ("ledge", "bump", "hole", "friction"):
            if not wanted or f"{kind}_{rb.name}" in wanted:
                make(kind, rb)


if __name__ == "__main__":
    main(sys.argv[1:])
