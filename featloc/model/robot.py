"""Robot models: URDF loading, validation, joint locking and tip kinematics.

A :class:`Robot` wraps a (reduced) Pinocchio model of a fixed-base serial robot whose free joints
are all one-dof (revolute or prismatic), so that ``nq == nv`` and a configuration vector is a
plain vector of joint angles/positions. Use :func:`load_robot` to build one from a bundled name
(see :data:`BUNDLED_ROBOTS`) or a URDF path.

Model/data split: the ``pin.Model`` held by a :class:`Robot` is shared and must be treated as
read-only (Pinocchio cannot freeze it; do not modify it in place). All computations write into a
separate ``pin.Data`` (:meth:`Robot.create_data`), one per thread/worker.

Measured vs. model joint coordinates: some devices report joint angles that are not the serial,
parent-relative angles of the URDF model. The PHANToM Omni's elbow is driven through a
parallelogram, so its encoder reads the forearm angle relative to the base (absolute), i.e.
``m_elbow = q_shoulder + q_elbow``. Such couplings are handled by a constant linear map,
``q_model = robot.q_from_measured @ q_measured``, built from ``measured_relative_to`` in
:func:`load_robot` (identity by default). See ``docs/robots.md``.
"""

from __future__ import annotations

import math
import os
import site
import sys
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pinocchio as pin

from featloc.resources import bundled_path
from featloc.util import readonly

__all__ = [
    "BUNDLED_ROBOTS",
    "BUNDLED_TIP_FRAMES",
    "GRAVITY",
    "Robot",
    "RobotError",
    "bundled_urdf",
    "load_robot",
    "scaled_robot",
]

BUNDLED_ROBOTS: tuple[str, ...] = ("finger3r", "omni", "finger_edu")
"""Names accepted by :func:`bundled_urdf` and :func:`load_robot`."""

BUNDLED_TIP_FRAMES: Mapping[str, str] = MappingProxyType(
    {"finger3r": "tip", "omni": "tip", "finger_edu": "finger_tip_link"}
)
"""Tip frame of each bundled robot. ``load_robot(name)`` with the default ``tip_frame="tip"`` uses
this frame (example-robot-data's finger_edu has no frame called ``tip``)."""

GRAVITY: np.ndarray = np.array([0.0, 0.0, -9.81])
"""World gravity (m/s^2) set on every loaded model."""

_ERD_RELPATH = Path("finger_edu_description") / "robots" / "finger_edu.urdf"
_SUPPORTED_JOINT_TYPES = ("revolute", "prismatic", "fixed")
_REJECTED_JOINT_REASONS = {
    "continuous": "Pinocchio represents it by (cos, sin), so nq=2 but nv=1; "
    "use type='revolute' with wide limits instead",
    "floating": "it has nq=7, nv=6",
    "planar": "it has nq=4, nv=3",
}


class RobotError(ValueError):
    """Invalid robot description or loading option. Messages name the file and what was expected."""


# --------------------------------------------------------------------------------------------------
# Locating URDF files
# --------------------------------------------------------------------------------------------------


def _example_robot_data_candidates() -> list[Path]:
    """Candidate ``.../example-robot-data/robots`` directories, most specific first."""
    cands: list[Path] = []
    env_dir = os.environ.get("EXAMPLE_ROBOT_DATA_MODEL_DIR")
    if env_dir:
        cands.append(Path(env_dir))
    try:  # older example-robot-data releases ship a python module
        from example_robot_data.robots_loader import (  # type: ignore[import-not-found]
            EXAMPLE_ROBOT_DATA_MODEL_DIR,
        )

        cands.append(Path(EXAMPLE_ROBOT_DATA_MODEL_DIR))
    except Exception:  # noqa: BLE001 - module absent or differently laid out: fall back to prefixes
        pass
    share = Path("share") / "example-robot-data" / "robots"
    prefixes: list[Path] = []
    # Pinocchio's install prefix (e.g. .../site-packages/cmeel.prefix/lib/python3.X/site-packages/pinocchio).
    prefixes.extend(Path(pin.__file__).resolve().parents)
    # cmeel wheels install under <site-packages>/cmeel.prefix (cmeel.consts.CMEEL_PREFIX). The name is
    # hard-coded: importing the cmeel package has side effects (it creates a temporary directory).
    cmeel_prefix = "cmeel.prefix"
    site_dirs: list[str] = []
    try:
        site_dirs.extend(site.getsitepackages())
    except AttributeError:  # some virtualenv layouts
        pass
    try:
        site_dirs.append(site.getusersitepackages())
    except AttributeError:
        pass
    site_dirs.extend(p for p in sys.path if p.endswith("site-packages"))
    prefixes.extend(Path(d) / cmeel_prefix for d in site_dirs)
    prefixes.extend(Path(p) for p in (sys.prefix, sys.base_prefix))
    for var in ("CONDA_PREFIX", "AMENT_PREFIX_PATH", "CMAKE_PREFIX_PATH"):
        prefixes.extend(Path(p) for p in os.environ.get(var, "").split(os.pathsep) if p)
    prefixes.append(Path("/opt/openrobots"))
    prefixes.append(Path("/usr/local"))
    prefixes.append(Path("/usr"))
    cands.extend(p / share for p in prefixes)
    for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if p:
            cands.append(Path(p) / "example-robot-data" / "robots")
    seen: set[Path] = set()
    unique = []
    for c in cands:
        if c not in seen:
            seen.add(c)
            unique.append(c)
    return unique


def _find_finger_edu() -> Path:
    cands = _example_robot_data_candidates()
    for c in cands:
        f = c / _ERD_RELPATH
        if f.is_file():
            return f
    shown = "\n  ".join(str(c) for c in cands)
    raise RobotError(
        f"bundled robot 'finger_edu' comes from the example-robot-data package, but "
        f"{_ERD_RELPATH} was not found in any of:\n  {shown}\n"
        "Install it (pip install example-robot-data) or set EXAMPLE_ROBOT_DATA_MODEL_DIR to its "
        "'robots' directory."
    )


def bundled_urdf(name: str) -> Path:
    """Path of a bundled robot's URDF file.

    ``finger3r`` and ``omni`` ship with featloc (the repository's ``urdf/`` folder, ``featloc/urdf`` when
    installed); ``finger_edu`` is taken from the installed example-robot-data package (located via
    ``EXAMPLE_ROBOT_DATA_MODEL_DIR``, the package's python module if any, or Pinocchio's/cmeel's install prefix).

    Raises:
        RobotError: unknown name (the message lists the choices) or file not found.
    """
    if name not in BUNDLED_ROBOTS:
        raise RobotError(f"unknown bundled robot {name!r}; choices are: {', '.join(BUNDLED_ROBOTS)}")
    if name == "finger_edu":
        return _find_finger_edu()
    try:
        return bundled_path("urdf", f"{name}.urdf")
    except FileNotFoundError as exc:
        raise RobotError(f"bundled robot {name!r}: {exc} (the featloc install is incomplete)") from None


def _resolve_urdf(urdf: str | Path, base_dir: Path | None) -> tuple[Path, str | None]:
    """Return (path, bundled name or None)."""
    if isinstance(urdf, str) and urdf in BUNDLED_ROBOTS:
        return bundled_urdf(urdf), urdf
    path = Path(urdf).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir).expanduser() / path
    if not path.is_file():
        hint = ""
        if isinstance(urdf, str) and os.sep not in urdf and "/" not in urdf and not path.suffix:
            hint = f"; it is not a bundled robot name either (choices: {', '.join(BUNDLED_ROBOTS)})"
        what = "is a directory, expected a URDF file" if path.is_dir() else "not found"
        raise RobotError(f"URDF file {path}: {what}{hint}")
    return path, None


# --------------------------------------------------------------------------------------------------
# Validation (yourdfpy, before Pinocchio)
# --------------------------------------------------------------------------------------------------


def _validate_urdf(path: Path):
    """Parse and check ``path`` with yourdfpy; return the ``yourdfpy.URDF`` (no scene graph/meshes)."""
    import yourdfpy

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise RobotError(f"URDF file {path}: malformed XML: {exc}") from exc
    except OSError as exc:
        raise RobotError(f"URDF file {path}: cannot be read: {exc}") from exc
    if root.tag != "robot":
        raise RobotError(f"URDF file {path}: root element is <{root.tag}>, expected <robot name=...>")
    if not root.get("name"):
        raise RobotError(f"URDF file {path}: the <robot> element has no 'name' attribute")
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # noqa: BLE001 - yourdfpy raises many types (KeyError, ValueError, ...)
        raise RobotError(f"URDF file {path}: invalid URDF (yourdfpy: {type(exc).__name__}: {exc})") from exc

    links = [lk.name for lk in urdf.robot.links]
    joints = urdf.robot.joints
    if not links:
        raise RobotError(f"URDF file {path}: no <link> elements, expected at least one")
    for kind, names in (("link", links), ("joint", [j.name for j in joints])):
        if any(not n for n in names):
            raise RobotError(f"URDF file {path}: a <{kind}> element has no 'name' attribute")
        dups = sorted({n for n in names if names.count(n) > 1})
        if dups:
            raise RobotError(f"URDF file {path}: duplicate {kind} names {dups}; {kind} names must be unique")
    link_set = set(links)
    children: dict[str, str] = {}
    for j in joints:
        if j.type in _REJECTED_JOINT_REASONS:
            raise RobotError(
                f"URDF file {path}: joint {j.name!r} has type {j.type!r}, which featloc does not support: "
                f"featloc needs nq == nv, one-dof joints (revolute or prismatic) or fixed joints, and "
                f"a {j.type} joint breaks that ({_REJECTED_JOINT_REASONS[j.type]})"
            )
        if j.type not in _SUPPORTED_JOINT_TYPES:
            raise RobotError(
                f"URDF file {path}: joint {j.name!r} has unknown type {j.type!r}; expected one of "
                f"{', '.join(_SUPPORTED_JOINT_TYPES)}"
            )
        for role, ln in (("parent", j.parent), ("child", j.child)):
            if not ln:
                raise RobotError(f"URDF file {path}: joint {j.name!r} has no <{role} link=...>")
            if ln not in link_set:
                raise RobotError(
                    f"URDF file {path}: joint {j.name!r} refers to {role} link {ln!r}, which is not "
                    f"defined; links are: {', '.join(links)}"
                )
        if j.child in children:
            raise RobotError(
                f"URDF file {path}: link {j.child!r} is the child of two joints ({children[j.child]!r} "
                f"and {j.name!r}); a URDF must be a tree"
            )
        children[j.child] = j.name
        if j.mimic is not None:
            raise RobotError(
                f"URDF file {path}: joint {j.name!r} is a mimic joint; mimic joints are not supported "
                "(featloc treats every movable joint as independent)"
            )
        if j.type != "fixed":
            if j.limit is None:
                raise RobotError(
                    f"URDF file {path}: {j.type} joint {j.name!r} has no <limit>; expected "
                    "<limit lower=... upper=... effort=... velocity=.../>"
                )
            missing = [a for a in ("effort", "velocity") if getattr(j.limit, a, None) is None]
            if missing:
                raise RobotError(
                    f"URDF file {path}: <limit> of joint {j.name!r} lacks attribute(s) {missing}; "
                    "effort and velocity are required by the URDF standard"
                )
            axis = np.asarray([1.0, 0.0, 0.0] if j.axis is None else j.axis, dtype=float)  # URDF default
            if axis.shape != (3,) or not (np.all(np.isfinite(axis)) and np.linalg.norm(axis) > 0):
                raise RobotError(f"URDF file {path}: joint {j.name!r} has a zero or invalid <axis xyz=...>")
    roots = [ln for ln in links if ln not in children]
    if len(roots) != 1:
        raise RobotError(
            f"URDF file {path}: expected exactly one root link (a link that is no joint's child), "
            f"found {len(roots)}: {roots}"
        )
    # Every link must be reachable from the root (no cycles / disconnected parts).
    parent_of = {j.child: j.parent for j in joints}
    for ln in links:
        seen = {ln}
        cur = ln
        while cur in parent_of:
            cur = parent_of[cur]
            if cur in seen:
                raise RobotError(f"URDF file {path}: the joints form a cycle through link {cur!r}")
            seen.add(cur)
    return urdf


# --------------------------------------------------------------------------------------------------
# Robot
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Robot:
    """A loaded robot: reduced Pinocchio model plus featloc metadata. Build it with :func:`load_robot`.

    Attributes:
        name: bundled robot name, or the URDF ``<robot name>`` for other files.
        urdf_path: absolute path of the URDF file.
        model: the REDUCED ``pin.Model`` (locked joints removed with ``pin.buildReducedModel``),
            gravity ``(0, 0, -9.81)``. Shared: treat it as read-only and compute into your own
            ``pin.Data`` (:meth:`create_data`).
        tip_frame: name of the tip frame (frame origin = tip point; for a spherical tip this is the
            sphere centre, the contact surface lies ``tip_radius`` further out).
        tip_frame_id: frame index of ``tip_frame`` in ``model``.
        tip_radius: tip sphere radius in metres (>= 0).
        tip_radius_std: how well ``tip_radius`` is known (SD, metres; 0: exactly).  It enters the standard errors
            of the reconstructed surface's positions (:func:`featloc.detection.geometric.fit_geometry`).
        joint_names: free joints, in the reduced model's configuration/velocity order
            (Pinocchio's depth-first order of the URDF tree, not necessarily file order).
        locked_joints: locked joint name -> value (model coordinates, rad or m).
        damping: ``(nv,)`` viscous joint damping in N·m·s/rad (N·s/m for prismatic joints).
        q_from_measured: ``(nv, nv)`` map with ``q_model = q_from_measured @ q_measured``; identity
            unless ``measured_relative_to`` was given to :func:`load_robot`.
    """

    name: str
    urdf_path: Path
    model: pin.Model = field(repr=False)
    tip_frame: str
    tip_frame_id: int
    tip_radius: float
    joint_names: tuple[str, ...]
    locked_joints: Mapping[str, float]
    damping: np.ndarray
    q_from_measured: np.ndarray
    tip_radius_std: float = 0.0
    _measured_from_model: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        nv = self.model.nv
        if self.model.nq != nv:
            raise RobotError(f"{self.urdf_path}: model has nq={self.model.nq} != nv={nv}")
        if len(self.joint_names) != nv:
            raise RobotError(f"{self.urdf_path}: {len(self.joint_names)} joint names for nv={nv}")
        damping = readonly(self.damping)
        if damping.shape != (nv,):
            raise RobotError(f"{self.urdf_path}: damping has shape {damping.shape}, expected ({nv},)")
        qfm = readonly(self.q_from_measured)
        if qfm.shape != (nv, nv):
            raise RobotError(
                f"{self.urdf_path}: q_from_measured has shape {qfm.shape}, expected ({nv}, {nv})"
            )
        if not np.all(np.isfinite(qfm)) or np.linalg.matrix_rank(qfm) < nv:
            raise RobotError(f"{self.urdf_path}: q_from_measured must be a finite invertible matrix")
        r_std = float(self.tip_radius_std)
        if not math.isfinite(r_std) or r_std < 0:
            raise RobotError(f"{self.urdf_path}: tip_radius_std must be a finite value >= 0 (metres: how well "
                             f"tip_radius is known), got {self.tip_radius_std}")
        object.__setattr__(self, "tip_radius_std", r_std)
        object.__setattr__(self, "damping", damping)
        object.__setattr__(self, "q_from_measured", qfm)
        object.__setattr__(self, "_measured_from_model", readonly(np.linalg.inv(qfm)))
        object.__setattr__(self, "locked_joints", MappingProxyType(dict(self.locked_joints)))
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    # ---------------------------------------------------------------------------------- sizes
    @property
    def nq(self) -> int:
        """Configuration dimension of the reduced model (equals :attr:`nv`)."""
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        """Number of free joints."""
        return int(self.model.nv)

    # ---------------------------------------------------------------------------------- kinematics
    def create_data(self) -> pin.Data:
        """A fresh ``pin.Data`` for :attr:`model` (one per thread/worker)."""
        return self.model.createData()

    def _q(self, q: np.ndarray) -> np.ndarray:
        qa = np.asarray(q, dtype=float)
        if qa.shape != (self.nq,):
            raise ValueError(
                f"robot {self.name!r}: configuration has shape {qa.shape}, expected ({self.nq},) "
                f"for joints {list(self.joint_names)}"
            )
        return qa

    def tip_position(self, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """World position ``(3,)`` of the tip frame origin at configuration ``q`` (model coordinates).

        ``data`` is updated (joint and tip frame placements); a temporary one is used if omitted.
        """
        qa = self._q(q)
        if data is None:
            data = self.create_data()
        pin.forwardKinematics(self.model, data, qa)
        return pin.updateFramePlacement(self.model, data, self.tip_frame_id).translation.copy()

    def tip_positions(self, Q: np.ndarray) -> np.ndarray:
        """Tip positions ``(N, 3)`` for configurations ``Q`` of shape ``(N, nq)``."""
        Qa = np.asarray(Q, dtype=float)
        if Qa.ndim != 2 or Qa.shape[1] != self.nq:
            raise ValueError(
                f"robot {self.name!r}: configurations have shape {Qa.shape}, expected (N, {self.nq})"
            )
        data = self.create_data()
        out = np.empty((Qa.shape[0], 3))
        for i, qi in enumerate(Qa):
            pin.forwardKinematics(self.model, data, qi)
            out[i] = pin.updateFramePlacement(self.model, data, self.tip_frame_id).translation
        return out

    def tip_jacobian(self, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
        """Linear tip Jacobian ``(3, nv)`` in the LOCAL_WORLD_ALIGNED frame: ``d p_tip = J dq``."""
        qa = self._q(q)
        if data is None:
            data = self.create_data()
        J = pin.computeFrameJacobian(self.model, data, qa, self.tip_frame_id, pin.LOCAL_WORLD_ALIGNED)
        return np.array(J[:3, :], copy=True)

    # ---------------------------------------------------------------------------------- coordinates
    def _check_last_dim(self, a: np.ndarray, what: str) -> np.ndarray:
        arr = np.asarray(a, dtype=float)
        if arr.ndim not in (1, 2) or arr.shape[-1] != self.nv:
            raise ValueError(
                f"robot {self.name!r}: {what} joint array has shape {arr.shape}, expected ({self.nv},) "
                f"or (N, {self.nv}) for joints {list(self.joint_names)}"
            )
        return arr

    def measured_to_model(self, q_meas: np.ndarray) -> np.ndarray:
        """Map recorded joint values to model coordinates: ``q = q_from_measured @ q_meas``.

        Accepts ``(nv,)`` or ``(N, nv)`` arrays (rows are samples); returns a new array.
        """
        arr = self._check_last_dim(q_meas, "measured")
        return arr @ self.q_from_measured.T

    def model_to_measured(self, q: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`measured_to_model`; accepts ``(nv,)`` or ``(N, nv)`` arrays."""
        arr = self._check_last_dim(q, "model")
        return arr @ self._measured_from_model.T


# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------


def load_robot(
    urdf: str | Path,
    *,
    tip_frame: str = "tip",
    locked_joints: Mapping[str, float] | None = None,
    damping: Sequence[float] | None = None,
    tip_radius: float = 0.0,
    measured_relative_to: Mapping[str, str] | None = None,
    base_dir: Path | None = None,
    tip_radius_std: float = 0.0,
) -> Robot:
    """Load, validate and reduce a robot model.

    Args:
        urdf: a bundled robot name (:data:`BUNDLED_ROBOTS`; takes precedence over a file of the same
            name) or a URDF path. Relative paths are resolved against ``base_dir`` if given (e.g.
            the scenario file's folder), else against the current directory.
        tip_frame: link (or joint/frame) name of the tip. For bundled robots the default ``"tip"``
            maps to :data:`BUNDLED_TIP_FRAMES` (``finger_tip_link`` for finger_edu).
        locked_joints: joint name -> value (model coordinates, rad or m). These joints are removed
            with ``pin.buildReducedModel`` at that value.
        damping: viscous damping per free joint, in :attr:`Robot.joint_names` order (default zeros).
        tip_radius: radius of the spherical tip, metres, >= 0.
        tip_radius_std: how well ``tip_radius`` is known (SD, metres, >= 0; :attr:`Robot.tip_radius_std`).
        measured_relative_to: ``{joint: reference}`` declares that the recorded value of ``joint``
            already contains the recorded value of ``reference`` (e.g. an absolute angle measured
            from the base instead of from the joint's parent link), so the model (serial, relative)
            value is ``q_joint = m_joint - m_reference``. For the PHANToM Omni use
            ``{"elbow": "shoulder"}`` (parallelogram drive: the elbow encoder gives the absolute
            forearm angle). Both joints must be free. Not applied by default for any robot.
        base_dir: folder for resolving a relative ``urdf`` path.

    Returns:
        The :class:`Robot`.

    Raises:
        RobotError: missing file, malformed XML/URDF, missing tip frame, unsupported joint types
            (continuous/floating/planar), unknown locked joint, wrong damping length, negative
            tip radius, bad ``measured_relative_to``.
    """
    path, bundled = _resolve_urdf(urdf, base_dir)
    path = path.resolve()
    if bundled is not None and tip_frame == "tip":
        tip_frame = BUNDLED_TIP_FRAMES[bundled]
    urdf_model = _validate_urdf(path)

    link_names = [lk.name for lk in urdf_model.robot.links]
    joint_names_all = [j.name for j in urdf_model.robot.joints]
    movable = [j.name for j in urdf_model.robot.joints if j.type != "fixed"]
    if tip_frame not in link_names and tip_frame not in joint_names_all:
        raise RobotError(
            f"URDF file {path}: tip frame {tip_frame!r} not found; expected a link or frame name. "
            f"Links: {', '.join(link_names)}; joints/frames: {', '.join(joint_names_all) or '(none)'}"
        )

    tip_radius = float(tip_radius)
    if not math.isfinite(tip_radius) or tip_radius < 0:
        raise RobotError(
            f"URDF file {path}: tip_radius must be a finite value >= 0 (metres), got {tip_radius}"
        )

    locked = dict(locked_joints or {})
    unknown = [n for n in locked if n not in movable]
    if unknown:
        raise RobotError(
            f"URDF file {path}: unknown locked joint(s) {unknown}; free (movable) joints are: "
            f"{', '.join(movable) or '(none)'}"
        )
    for n, v in locked.items():
        try:
            locked[n] = float(v)
        except (TypeError, ValueError) as exc:
            raise RobotError(f"URDF file {path}: locked joint {n!r} value {v!r} is not a number") from exc
        if not math.isfinite(locked[n]):
            raise RobotError(f"URDF file {path}: locked joint {n!r} value must be finite, got {v!r}")

    try:
        full = pin.buildModelFromUrdf(str(path))
    except Exception as exc:  # noqa: BLE001 - Pinocchio raises ValueError/RuntimeError
        raise RobotError(f"URDF file {path}: Pinocchio could not build the model: {exc}") from exc
    for jid in range(1, full.njoints):
        jm = full.joints[jid]
        if jm.nq != 1 or jm.nv != 1:
            raise RobotError(
                f"URDF file {path}: joint {full.names[jid]!r} has nq={jm.nq}, nv={jm.nv}; featloc needs "
                "one-dof joints with nq == nv"
            )

    q_ref = pin.neutral(full)
    lock_ids = []
    for n, v in locked.items():
        jid = full.getJointId(n)
        idx = full.joints[jid].idx_q
        lo, hi = full.lowerPositionLimit[idx], full.upperPositionLimit[idx]
        if not lo <= v <= hi:
            warnings.warn(
                f"{path}: locked joint {n!r} value {v} is outside its limits [{lo}, {hi}]",
                stacklevel=2,
            )
        q_ref[idx] = v
        lock_ids.append(jid)
    model = pin.buildReducedModel(full, sorted(lock_ids), q_ref) if lock_ids else pin.Model(full)
    model.gravity = pin.Motion(np.concatenate([GRAVITY, np.zeros(3)]))
    nv = model.nv
    if nv == 0:
        raise RobotError(f"URDF file {path}: no free joint left after locking {sorted(locked)}")
    free = tuple(
        name for _, name in sorted((model.joints[j].idx_v, model.names[j]) for j in range(1, model.njoints))
    )

    # Tip frame id (prefer the link/body frame when a link and a joint share the name).
    if tip_frame in link_names and model.existFrame(tip_frame, pin.FrameType.BODY):
        tip_id = model.getFrameId(tip_frame, pin.FrameType.BODY)
    elif model.existFrame(tip_frame):
        tip_id = model.getFrameId(tip_frame)
    else:  # pragma: no cover - Pinocchio keeps all links and joints as frames
        raise RobotError(f"URDF file {path}: tip frame {tip_frame!r} missing from the Pinocchio model")

    if damping is None:
        damp = np.zeros(nv)
    else:
        try:
            damp = np.asarray(damping, dtype=float)
        except (TypeError, ValueError) as exc:
            raise RobotError(f"URDF file {path}: damping must be a sequence of numbers: {exc}") from exc
        if damp.shape != (nv,):
            raise RobotError(
                f"URDF file {path}: damping has length {damp.size if damp.ndim else 'scalar'}, expected "
                f"length {nv} = number of free joints ({', '.join(free)})"
            )
        if not np.all(np.isfinite(damp)) or np.any(damp < 0):
            raise RobotError(f"URDF file {path}: damping values must be finite and >= 0, got {damp.tolist()}")

    qfm = np.eye(nv)
    for child, ref in (measured_relative_to or {}).items():
        for role, n in (("joint", child), ("reference joint", ref)):
            if n not in free:
                state = "is locked" if n in locked else "is not a movable joint"
                raise RobotError(
                    f"URDF file {path}: measured_relative_to {role} {n!r} {state}; expected one of the "
                    f"free joints: {', '.join(free)}"
                )
        if child == ref:
            raise RobotError(f"URDF file {path}: measured_relative_to maps joint {child!r} to itself")
        qfm[free.index(child), free.index(ref)] -= 1.0
    if np.linalg.matrix_rank(qfm) < nv:
        raise RobotError(
            f"URDF file {path}: measured_relative_to {dict(measured_relative_to or {})} is cyclic; "
            "the measured->model map is not invertible"
        )

    return Robot(
        name=bundled if bundled is not None else str(urdf_model.robot.name or path.stem),
        urdf_path=path,
        model=model,
        tip_frame=tip_frame,
        tip_frame_id=int(tip_id),
        tip_radius=tip_radius,
        tip_radius_std=tip_radius_std,
        joint_names=free,
        locked_joints=locked,
        damping=damp,
        q_from_measured=qfm,
    )


def scaled_robot(robot: Robot, *, inertia: float | Sequence[float] = 1.0,
                 damping: float | Sequence[float] = 1.0) -> Robot:
    """A copy of ``robot`` with scaled dynamic parameters, e.g. a model that is off by some percent.

    ``inertia`` scales the whole spatial inertia (mass and rotational inertia; the centre of mass is kept) of
    the body moved by each free joint (in the reduced model, locked bodies are merged into it); ``damping``
    scales :attr:`Robot.damping`.  Each is a scalar or one factor per free joint (:attr:`Robot.joint_names`
    order), all > 0.  The kinematics (geometry, tip frame, coordinate map) are unchanged; the Pinocchio model
    is a copy, so ``robot`` is not modified.
    """
    nv = robot.nv

    def factors(value, what: str) -> np.ndarray:
        f = np.asarray(value, dtype=float)
        f = np.full(nv, float(f)) if f.ndim == 0 else f
        if f.shape != (nv,) or not np.all(np.isfinite(f)) or np.any(f <= 0):
            raise RobotError(f"robot {robot.name!r}: {what} factors must be a number or {nv} finite numbers > 0 "
                             f"(one per free joint: {', '.join(robot.joint_names)}), got {np.asarray(value).tolist()}")
        return f

    s_inertia = factors(inertia, "inertia")
    s_damping = factors(damping, "damping")
    model = pin.Model(robot.model)
    for jid in range(1, model.njoints):
        i = model.joints[jid].idx_v
        body = model.inertias[jid]
        model.inertias[jid] = pin.Inertia(body.mass * s_inertia[i], body.lever, body.inertia * s_inertia[i])
    return Robot(name=robot.name, urdf_path=robot.urdf_path, model=model, tip_frame=robot.tip_frame,
                 tip_frame_id=robot.tip_frame_id, tip_radius=robot.tip_radius, joint_names=robot.joint_names,
                 locked_joints=dict(robot.locked_joints), damping=robot.damping * s_damping,
                 q_from_measured=robot.q_from_measured, tip_radius_std=robot.tip_radius_std)
