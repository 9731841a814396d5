"""The TOML scenario file: robot, controller, surface modes, features and defaults (see docs/scenario.md).

A scenario is the contract every ``featloc`` command reads.  It is parsed into immutable descriptions
(frozen dataclasses, read-only arrays, a read-only mode mapping); nothing here holds mutable simulation
state (model/data split).  Every problem raises :class:`ScenarioError` whose message names the file and the
key, e.g. ``ledge.toml: [controller] kp: expected 3 numbers (one per free joint: joint1, joint2, joint3),
got 2``.

Example::

    name = "ledge-finger3r"
    [robot]
    urdf = "finger3r"
    [controller]
    kp = [0.3, 0.2, 0.1]
    kd = [0.01, 0.008, 0.005]
    desired = "qd.csv"
    [modes.flat]
    angle_deg = 0.0
    friction = 0.3
    [modes.slope]
    angle_deg = 36.9
    friction = 0.3
    [features]
    sequence = ["flat", "slope", "flat"]
    default = "flat"
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from scipy.interpolate import CubicSpline

from featloc.io.files import parse_csv
from featloc.io.trace import warn_degrees
from featloc.model.robot import Robot
from featloc.util import suggest

__all__ = [
    "ScenarioError",
    "Mode",
    "DesiredTrajectory",
    "ControllerSpec",
    "ContactSpec",
    "MeasurementSpec",
    "SimulationSpec",
    "Scenario",
    "CONTROLLER_KINDS",
    "is_friction_change",
]

CONTROLLER_KINDS = ("joint_pd",)


class ScenarioError(ValueError):
    """An invalid scenario; the message names the file and the key."""


def key_label(section: str | None, key: str | None = None) -> str:
    if section is None:
        return key or "<top level>"
    return f"[{section}]" if key is None else f"[{section}] {key}"


def is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _ro(a, dtype=float) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.flags.writeable = False
    return a


def format_names(names: Sequence[str]) -> str:
    return ", ".join(names)


# --------------------------------------------------------------------------------------------------------
# Descriptions
# --------------------------------------------------------------------------------------------------------


CONVEX_MODELS = ("kink", "chamfer", "flight", "auto")  # how a convex corner is crossed (featloc.model.rolling)


@dataclass(frozen=True)
class Mode:
    """A surface-segment type: the tip slides along a straight line at ``angle_deg`` in the world x–z plane.

    The angle is measured from +x towards +z; ``tangent = (cos a, 0, sin a)``, ``normal = (-sin a, 0, cos a)``
    (the tangent rotated by +90° in the x–z plane, pointing away from the surface for a finger above it).
    ``friction`` is the Coulomb coefficient.  ``contact = False`` is a *flight* off the surface (no constraint;
    :mod:`featloc.model.rolling` inserts one after a convex corner), the angle then being the face it left.
    ``angle_std_deg`` is how well the user knows ``angle_deg`` (SD, degrees; 0: exactly): the geometric stage
    keeps the mode's angle and carries this SD into the standard errors of the corners and their times
    (:func:`featloc.detection.geometric.fit_geometry`); no estimate depends on it.
    """

    name: str
    angle_deg: float
    friction: float = 0.0
    contact: bool = True
    angle_std_deg: float = 0.0

    def __post_init__(self):
        sec = f"modes.{self.name}"
        if not isinstance(self.name, str) or not self.name:
            raise ScenarioError(f"[modes]: mode names must be non-empty strings, got {self.name!r}")
        if not is_number(self.angle_deg) or not math.isfinite(self.angle_deg):
            raise ScenarioError(f"{key_label(sec, 'angle_deg')}: expected a finite number (degrees), "
                                f"got {self.angle_deg!r}")
        if not is_number(self.friction) or not math.isfinite(self.friction) or self.friction < 0:
            raise ScenarioError(f"{key_label(sec, 'friction')}: expected a finite number >= 0 (Coulomb "
                                f"coefficient), got {self.friction!r}")
        if not is_number(self.angle_std_deg) or not math.isfinite(self.angle_std_deg) or self.angle_std_deg < 0:
            raise ScenarioError(f"{key_label(sec, 'angle_std_deg')}: expected a finite number >= 0 (degrees: how "
                                f"well angle_deg is known), got {self.angle_std_deg!r}")
        object.__setattr__(self, "angle_deg", float(self.angle_deg))
        object.__setattr__(self, "friction", float(self.friction))
        object.__setattr__(self, "angle_std_deg", float(self.angle_std_deg))

    @property
    def angle(self) -> float:
        """Angle in radians."""
        return math.radians(self.angle_deg)

    @property
    def tangent(self) -> np.ndarray:
        a = self.angle
        return np.array([math.cos(a), 0.0, math.sin(a)])

    @property
    def normal(self) -> np.ndarray:
        a = self.angle
        return np.array([-math.sin(a), 0.0, math.cos(a)])


class DesiredTrajectory:
    """The desired joint trajectory ``q_d(t)`` of the controller: a cubic spline through samples.

    ``scipy.interpolate.CubicSpline`` with not-a-knot ends (a straight line for 2 samples, a parabola for 3).
    Outside ``[t0, tf]`` the trajectory is *clamped*: ``q`` holds the end value and ``qdot``/``qddot`` are
    zero (so ``qdot`` jumps at the ends unless the samples end at rest).  Values are model joint coordinates
    (radians), one column per free joint.  Immutable.
    """

    __slots__ = ("_t", "_q", "_names", "_spline", "_d1", "_d2", "_t0", "_tf", "_source")

    def __init__(self, t, q, joint_names: Sequence[str] | None = None, source: str | None = None):
        where = source or "desired trajectory"
        try:
            t = np.array(t, dtype=float)
            q = np.array(q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{where}: t and q must be numeric arrays ({exc})") from None
        if q.ndim == 1:
            q = q[:, None]
        if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
            raise ScenarioError(f"{where}: expected t (N,) and q (N, n), got {t.shape} and {q.shape}")
        if t.shape[0] < 2:
            raise ScenarioError(f"{where}: at least 2 samples are needed, got {t.shape[0]}")
        names = tuple(joint_names) if joint_names is not None else tuple(
            f"q{i}" for i in range(1, q.shape[1] + 1))
        if len(names) != q.shape[1]:
            raise ScenarioError(f"{where}: {len(names)} joint names for {q.shape[1]} columns")
        if not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
            raise ScenarioError(f"{where}: times must be finite and strictly increasing")
        bad = np.argwhere(~np.isfinite(q))
        if bad.size:
            i, j = (int(v) for v in bad[0])
            raise ScenarioError(f"{where}: row {i + 1}, column {names[j]!r}: non-finite value")
        self._init(t, q, names, source)

    def _init(self, t, q, names, source):
        s = object.__setattr__
        s(self, "_t", _ro(t))
        s(self, "_q", _ro(q))
        s(self, "_names", tuple(names))
        s(self, "_spline", CubicSpline(self._t, self._q, axis=0, bc_type="not-a-knot", extrapolate=True))
        s(self, "_d1", self._spline.derivative(1))
        s(self, "_d2", self._spline.derivative(2))
        s(self, "_t0", float(t[0]))
        s(self, "_tf", float(t[-1]))
        s(self, "_source", source)

    def __setattr__(self, name, value):
        raise AttributeError("DesiredTrajectory is immutable")

    @classmethod
    def from_arrays(cls, t, q, joint_names: Sequence[str] | None = None) -> DesiredTrajectory:
        return cls(t, q, joint_names)

    @classmethod
    def from_csv(cls, path: str | Path, joint_names: Sequence[str]) -> DesiredTrajectory:
        """Read ``t,q1..qn`` or ``t,<joint names>`` (any order); columns returned in ``joint_names`` order."""
        path = Path(path)
        t, q, names = parse_csv(path, ScenarioError, str(path), tuple(joint_names), 2)
        warn_degrees(q, str(path))
        return cls(t, q, names, str(path))

    # -- properties --------------------------------------------------------------------------------------
    t0 = property(lambda self: self._t0)
    tf = property(lambda self: self._tf)
    n = property(lambda self: int(self._q.shape[1]), doc="number of joints")
    joint_names = property(lambda self: self._names)
    t_samples = property(lambda self: self._t, doc="sample times (read-only)")
    q_samples = property(lambda self: self._q, doc="sample values (N, n) (read-only)")
    source = property(lambda self: self._source)

    # -- evaluation --------------------------------------------------------------------------------------
    def q(self, t) -> np.ndarray:
        """``q_d(t)``: (n,) for scalar ``t``, (N, n) for an array of N times."""
        return self._spline(np.clip(t, self._t0, self._tf))

    def _inside(self, spl, t):
        ta = np.asarray(t, dtype=float)
        if ta.ndim == 0:
            tv = float(ta)
            if self._t0 <= tv <= self._tf:
                return spl(tv)
            return np.zeros(self.n)
        out = spl(np.clip(ta, self._t0, self._tf))
        out[(ta < self._t0) | (ta > self._tf)] = 0.0
        return out

    def qdot(self, t) -> np.ndarray:
        """``dq_d/dt``; zero outside ``[t0, tf]``."""
        return self._inside(self._d1, t)

    def qddot(self, t) -> np.ndarray:
        """``d²q_d/dt²``; zero outside ``[t0, tf]``."""
        return self._inside(self._d2, t)

    def __repr__(self) -> str:
        return (f"DesiredTrajectory(n={self.n}, t=[{self._t0:g}, {self._tf:g}], samples={self._t.shape[0]}, "
                f"source={self._source!r})")


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """``tau = kp (q_d(t) - q) - kd qdot (+ g(q) when gravity_compensation)``; gains per free joint."""

    kind: str
    kp: np.ndarray
    kd: np.ndarray
    gravity_compensation: bool
    desired: DesiredTrajectory

    def __post_init__(self):
        if self.kind not in CONTROLLER_KINDS:
            raise ScenarioError(f"[controller] kind: unknown controller kind {self.kind!r}"
                                f"{suggest(str(self.kind), CONTROLLER_KINDS)}; supported: "
                                f"{format_names(CONTROLLER_KINDS)}")
        for key in ("kp", "kd"):
            a = np.array(getattr(self, key), dtype=float)
            if a.ndim != 1 or not np.all(np.isfinite(a)):
                raise ScenarioError(f"[controller] {key}: expected a list of finite numbers, got {a!r}")
            neg = np.flatnonzero(a < 0)
            if neg.size:
                raise ScenarioError(f"[controller] {key}: gains must be >= 0, got {a[neg[0]]:g} for joint "
                                    f"{neg[0] + 1}")
            object.__setattr__(self, key, _ro(a))
        if not isinstance(self.gravity_compensation, (bool, np.bool_)):
            raise ScenarioError(f"[controller] gravity_compensation: expected true or false, "
                                f"got {self.gravity_compensation!r}")
        object.__setattr__(self, "gravity_compensation", bool(self.gravity_compensation))
        if not isinstance(self.desired, DesiredTrajectory):
            raise ScenarioError("[controller] desired: expected a DesiredTrajectory")


@dataclass(frozen=True)
class ContactSpec:
    """Contact model parameters shared by all modes."""

    friction_smoothing: float = 0.01  # m/s: Coulomb friction mu*lambda*tanh(v_t/eps)
    baumgarte: float = 20.0  # 1/s: normal-velocity stabilisation
    # m: SD of how deep the tip sinks into each face, independently per face (soft contact); it enters the
    # geometric stage's standard errors only (featloc.detection.geometric.fit_geometry's penetration_std)
    penetration_std: float = 0.0

    def __post_init__(self):
        eps, beta, pen = self.friction_smoothing, self.baumgarte, self.penetration_std
        if not is_number(eps) or not math.isfinite(eps) or eps <= 0:
            raise ScenarioError(f"[contact] friction_smoothing: expected a finite number > 0 (m/s), "
                                f"got {eps!r}")
        if not is_number(beta) or not math.isfinite(beta) or beta < 0:
            raise ScenarioError(f"[contact] baumgarte: expected a finite number >= 0 (1/s), got {beta!r}")
        if not is_number(pen) or not math.isfinite(pen) or pen < 0:
            raise ScenarioError(f"[contact] penetration_std: expected a finite number >= 0 (m: the SD of how deep "
                                f"the tip sinks into each face), got {pen!r}")
        object.__setattr__(self, "friction_smoothing", float(eps))
        object.__setattr__(self, "baumgarte", float(beta))
        object.__setattr__(self, "penetration_std", float(pen))


@dataclass(frozen=True)
class MeasurementSpec:
    """How measured traces become the reference (see :func:`featloc.estimation.reference.make_reference`)."""

    # Gaussian filter sigma in samples (0 = none), or "auto": chosen from the noise estimated on each trace
    smoothing_sigma: float | str = "auto"
    measured_joints: tuple[str, ...] = ()  # empty = all joints measured
    velocity_weight: float = 1.0  # Q on qdot relative to q (the paper's Q = I: 1)

    def __post_init__(self):
        s = self.smoothing_sigma
        if s != "auto" and (not is_number(s) or not math.isfinite(s) or s < 0):
            raise ScenarioError(f"[measurement] smoothing_sigma: expected \"auto\" or a finite number >= 0 "
                                f"(samples), got {s!r}")
        if isinstance(self.measured_joints, str):
            raise ScenarioError("[measurement] measured_joints: expected a list of joint names, not a string")
        names = tuple(self.measured_joints)
        for n in names:
            if not isinstance(n, str) or not n:
                raise ScenarioError(f"[measurement] measured_joints: expected joint names, got {n!r}")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ScenarioError(f"[measurement] measured_joints: duplicate joint(s) {format_names(dup)}")
        vw = self.velocity_weight
        if not is_number(vw) or not math.isfinite(vw) or vw < 0:
            raise ScenarioError(f"[measurement] velocity_weight: expected a finite number >= 0, got {vw!r}")
        object.__setattr__(self, "smoothing_sigma", s if s == "auto" else float(s))
        object.__setattr__(self, "measured_joints", names)
        object.__setattr__(self, "velocity_weight", float(vw))


@dataclass(frozen=True, eq=False)
class SimulationSpec:
    """Defaults for ``featloc simulate``: horizon, step, true impulse times, initial state, noise."""

    t0: float = 0.0
    tf: float | None = None  # None = end of the desired trajectory
    dt: float = 0.001
    tau: tuple[float, ...] = ()
    q0: np.ndarray | None = None  # None = q_d(t0)
    noise: float = 0.0
    seed: int = 0

    def __post_init__(self):
        def finite(key, v):
            if not is_number(v) or not math.isfinite(v):
                raise ScenarioError(f"[simulation] {key}: expected a finite number, got {v!r}")
            return float(v)

        t0 = finite("t0", self.t0)
        tf = None if self.tf is None else finite("tf", self.tf)
        dt = finite("dt", self.dt)
        if dt <= 0:
            raise ScenarioError(f"[simulation] dt: must be > 0 (s), got {dt:g}")
        if tf is not None and tf <= t0:
            raise ScenarioError(f"[simulation] tf: must be greater than t0 = {t0:g}, got {tf:g}")
        tau = tuple(finite("tau", v) for v in self.tau)
        _check_tau(tau, t0, tf)
        q0 = None
        if self.q0 is not None:
            q0 = np.array(self.q0, dtype=float)
            if q0.ndim != 1 or not np.all(np.isfinite(q0)):
                raise ScenarioError(f"[simulation] q0: expected a list of finite numbers, got {self.q0!r}")
            q0 = None if q0.size == 0 else _ro(q0)
        noise = finite("noise", self.noise)
        if noise < 0:
            raise ScenarioError(f"[simulation] noise: must be >= 0 (rad), got {noise:g}")
        if not isinstance(self.seed, numbers.Integral) or isinstance(self.seed, bool) or self.seed < 0:
            raise ScenarioError(f"[simulation] seed: expected an integer >= 0, got {self.seed!r}")
        for key, v in (("t0", t0), ("tf", tf), ("dt", dt), ("tau", tau), ("q0", q0), ("noise", noise),
                       ("seed", int(self.seed))):
            object.__setattr__(self, key, v)


def _check_tau(tau: tuple[float, ...], t0: float, tf: float | None) -> None:
    for i, v in enumerate(tau):
        if v <= t0 or (tf is not None and v >= tf):
            hi = "tf" if tf is None else f"{tf:g}"
            raise ScenarioError(f"[simulation] tau: impulse time {v:g} (entry {i + 1}) is outside the open "
                                f"interval (t0, tf) = ({t0:g}, {hi})")
        if i and v <= tau[i - 1]:
            raise ScenarioError(f"[simulation] tau: impulse times must be strictly increasing, got {v:g} "
                                f"after {tau[i - 1]:g} (entry {i + 1})")


@dataclass(frozen=True, eq=False)
class Scenario:
    """A complete, validated scenario (immutable).  ``modes`` is a read-only mapping in file order."""

    name: str
    path: Path | None
    robot: Robot
    controller: ControllerSpec
    modes: Mapping[str, Mode]
    sequence: tuple[str, ...] | None
    default: str
    contact: ContactSpec = ContactSpec()
    measurement: MeasurementSpec = MeasurementSpec()
    simulation: SimulationSpec = SimulationSpec()
    source: str | None = None  # where the scenario came from, for messages (defaults to path)
    relaxation: Mapping[str, object] = dataclasses.field(default_factory=lambda: MappingProxyType({}))  # detect()
    convex: str = "kink"  # [features] convex: how the tip crosses a convex corner (featloc.model.rolling)

    def __post_init__(self):
        src = self._src()
        try:
            self._validate()
        except ScenarioError as exc:
            raise ScenarioError(f"{src}: {exc}") from None

    def _src(self) -> str:
        if self.source is not None:
            return str(self.source)
        return str(self.path) if self.path is not None else f"<scenario {self.name!r}>"

    def _validate(self) -> None:
        s = object.__setattr__
        if not isinstance(self.name, str) or not self.name.strip():
            raise ScenarioError(f"name: expected a non-empty string, got {self.name!r}")
        if self.path is not None:
            s(self, "path", Path(self.path))
        # modes
        modes = dict(self.modes)
        if not modes:
            raise ScenarioError("[modes]: at least one mode is required, e.g. [modes.flat] angle_deg = 0.0")
        for key, mode in modes.items():
            if not isinstance(mode, Mode):
                raise ScenarioError(f"[modes.{key}]: expected a Mode, got {type(mode).__name__}")
            if mode.name != key:
                raise ScenarioError(f"[modes.{key}]: the mode is named {mode.name!r}")
        s(self, "modes", MappingProxyType(modes))
        # features
        if not isinstance(self.default, str) or self.default not in modes:
            raise ScenarioError(f"[features] default: {self.default!r} is not a mode"
                                f"{suggest(str(self.default), modes)}; modes: {format_names(list(modes))}")
        if self.convex not in CONVEX_MODELS:
            raise ScenarioError(f"[features] convex: expected one of {format_names(list(CONVEX_MODELS))}, got "
                                f"{self.convex!r}")
        if self.sequence is not None:
            seq = self.sequence
            if isinstance(seq, str):
                raise ScenarioError("[features] sequence: expected a list of mode names, not a string")
            seq = tuple(m.name if isinstance(m, Mode) else m for m in seq)
            _check_sequence(seq, modes)
            s(self, "sequence", seq)
        # robot-dependent sizes
        robot = self.robot
        joints = tuple(robot.joint_names)
        nv = int(robot.nv)
        ctrl = self.controller
        if not isinstance(ctrl, ControllerSpec):
            raise ScenarioError("[controller]: expected a ControllerSpec")
        for key in ("kp", "kd"):
            a = getattr(ctrl, key)
            if a.shape != (nv,):
                raise ScenarioError(f"[controller] {key}: expected {nv} numbers (one per free joint: "
                                    f"{format_names(joints)}), got {a.size}")
        if ctrl.desired.n != nv:
            raise ScenarioError(f"[controller] desired: {ctrl.desired.n} joint column(s), expected {nv} "
                                f"(one per free joint: {format_names(joints)})")
        for key, typ in (("contact", ContactSpec), ("measurement", MeasurementSpec),
                         ("simulation", SimulationSpec)):
            if not isinstance(getattr(self, key), typ):
                raise ScenarioError(f"[{key}]: expected a {typ.__name__}")
        for name in self.measurement.measured_joints:
            if name not in joints:
                raise ScenarioError(f"[measurement] measured_joints: unknown joint {name!r}"
                                    f"{suggest(name, joints)}; free joints: {format_names(joints)}")
        sim = self.simulation
        if sim.q0 is not None and sim.q0.shape != (nv,):
            raise ScenarioError(f"[simulation] q0: expected {nv} numbers (one per free joint: "
                                f"{format_names(joints)}) or [] for q_d(t0), got {sim.q0.size}")
        if sim.tf is None:
            tf = ctrl.desired.tf
            if tf <= sim.t0:
                raise ScenarioError(f"[simulation] t0: {sim.t0:g} is not before the end of the desired "
                                    f"trajectory ({tf:g}); set [simulation] tf")
            _check_tau(sim.tau, sim.t0, tf)

    # -- helpers ---------------------------------------------------------------------------------------
    @property
    def simulation_tf(self) -> float:
        """``[simulation] tf``, or the end of the desired trajectory when it is not set."""
        tf = self.simulation.tf
        return float(self.controller.desired.tf if tf is None else tf)

    @property
    def simulation_q0(self) -> np.ndarray:
        """``[simulation] q0``, or ``q_d(t0)`` when it is not set."""
        q0 = self.simulation.q0
        return np.array(self.controller.desired.q(self.simulation.t0) if q0 is None else q0, dtype=float)

    def mode_sequence(self) -> tuple[Mode, ...]:
        """The modes of ``[features] sequence``, in order; :class:`ScenarioError` if no sequence is set."""
        if self.sequence is None:
            raise ScenarioError(f"{self._src()}: [features] sequence: not set; give the mode sequence in the "
                                "scenario or estimate it first (feature type estimation)")
        return tuple(self.modes[m] for m in self.sequence)

    def with_sequence(self, seq: Sequence[str | Mode] | None) -> Scenario:
        """A copy with another mode sequence (validated like the file's)."""
        if seq is not None and not isinstance(seq, str):
            seq = tuple(m.name if isinstance(m, Mode) else m for m in seq)
        return dataclasses.replace(self, sequence=seq)

    def with_smoothing(self, smoothing_sigma: float | str | None) -> Scenario:
        """A copy with ``[measurement] smoothing_sigma`` set (``"auto"`` or samples); ``None`` keeps it."""
        if smoothing_sigma is None:
            return self
        return dataclasses.replace(self, measurement=dataclasses.replace(self.measurement,
                                                                         smoothing_sigma=smoothing_sigma))

    def replace(self, **changes) -> Scenario:
        """``dataclasses.replace`` (the copy is validated again)."""
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        robot = getattr(self.robot, "name", "?")
        return (f"Scenario(name={self.name!r}, path={self.path!r}, robot={robot!r}, "
                f"modes={list(self.modes)}, sequence={self.sequence}, default={self.default!r})")


def is_friction_change(scenario: Scenario, a: str, b: str) -> bool:
    """Whether the transition ``a -> b`` is a friction change: two contact modes of one angle, another friction
    (a mode the scenario does not list, such as a convex corner's roll, is none).  The tip crosses it without an
    impact: the velocity is continuous there, only the friction force changes."""
    ma, mb = scenario.modes.get(a), scenario.modes.get(b)
    if ma is None or mb is None:
        return False
    return ma.contact and mb.contact and abs(ma.angle - mb.angle) < 1e-9 and ma.friction != mb.friction


def _check_sequence(seq: tuple, modes: Mapping[str, Mode]) -> None:
    if not seq:
        raise ScenarioError("[features] sequence: must name at least one mode (omit the key when unknown)")
    for i, m in enumerate(seq):
        if not isinstance(m, str) or m not in modes:
            raise ScenarioError(f"[features] sequence: entry {i + 1} {m!r} is not a mode"
                                f"{suggest(str(m), modes)}; modes: {format_names(list(modes))}")
        if i and m == seq[i - 1]:
            raise ScenarioError(f"[features] sequence: entries {i} and {i + 1} are both {m!r}; consecutive "
                                "segments must be different modes (no transition otherwise)")


# --------------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------------

ALLOWED_KEYS: dict[str | None, tuple[str, ...]] = {
    None: ("name", "robot", "controller", "modes", "features", "contact", "measurement", "simulation",
           "relaxation"),
    "relaxation": ("q_weight", "position_weight", "r_mode", "r_impulse", "impulse_time", "Q", "R", "max_passes",
                   "max_iter", "inner_max_iter", "tol", "gtol", "threshold", "match_window", "min_segment",
                   "smoothing_window", "ambiguity"),
    "robot": ("urdf", "tip_frame", "tip_radius", "tip_radius_std", "locked_joints", "damping",
              "measured_relative_to"),
    "controller": ("kind", "kp", "kd", "gravity_compensation", "desired"),
    "mode": ("angle_deg", "friction", "angle_std_deg"),
    "features": ("sequence", "default", "convex"),
    "contact": ("friction_smoothing", "baumgarte", "penetration_std"),
    "measurement": ("smoothing_sigma", "measured_joints", "velocity_weight"),
    "simulation": ("t0", "tf", "dt", "tau", "q0", "noise", "seed"),
}
