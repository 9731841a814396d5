"""The scenario TOML reader: every key checked, errors name the file, table and key (docs/scenario.md).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType

import numpy as np

from featloc.model.robot import Robot, RobotError, load_robot
from featloc.model.scenario import (
    ALLOWED_KEYS,
    CONTROLLER_KINDS,
    ContactSpec,
    ControllerSpec,
    DesiredTrajectory,
    MeasurementSpec,
    Mode,
    Scenario,
    ScenarioError,
    SimulationSpec,
    format_names,
    is_number,
    key_label,
)
from featloc.util import suggest

_MISSING = object()

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["load_scenario", "scenario_from_dict"]



class _Reader:
    """Typed access to the parsed TOML with file + key in every message."""

    def __init__(self, source: str):
        self.source = source

    def error(self, section: str | None, key: str | None, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key_label(section, key)}: {msg}")

    def keys(self, d: Mapping, section: str | None, allowed_for: str | None = None) -> None:
        allowed = ALLOWED_KEYS[section if allowed_for is None else allowed_for]
        for k in d:
            if k not in allowed:
                where = "top level" if section is None else f"[{section}]"
                raise self.error(section, str(k), f"unknown key{suggest(str(k), allowed)}; allowed keys "
                                 f"in {where}: {format_names(allowed)}")

    def table(self, d: Mapping, key: str, required: bool = False) -> dict:
        v = d.get(key, _MISSING)
        if v is _MISSING:
            if required:
                raise self.error(key, None, "missing required table")
            return {}
        if not isinstance(v, Mapping):
            raise self.error(key, None, f"expected a table, got {type(v).__name__} {v!r}")
        return dict(v)

    def _get(self, d, section, key, default):
        v = d.get(key, _MISSING)
        if v is _MISSING:
            if default is _MISSING:
                raise self.error(section, key, "missing required key")
            return default, False
        return v, True

    def number(self, d, section, key, default=_MISSING, unit=""):
        v, given = self._get(d, section, key, default)
        if not given:
            return v
        if not is_number(v) or not math.isfinite(v):
            raise self.error(section, key, f"expected a finite number{unit}, got {v!r}")
        return float(v)

    def integer(self, d, section, key, default=_MISSING):
        v, given = self._get(d, section, key, default)
        if given and (not isinstance(v, int) or isinstance(v, bool)):
            raise self.error(section, key, f"expected an integer, got {v!r}")
        return v

    def string(self, d, section, key, default=_MISSING):
        v, given = self._get(d, section, key, default)
        if given and (not isinstance(v, str) or not v.strip()):
            raise self.error(section, key, f"expected a non-empty string, got {v!r}")
        return v

    def boolean(self, d, section, key, default=_MISSING):
        v, given = self._get(d, section, key, default)
        if given and not isinstance(v, bool):
            raise self.error(section, key, f"expected true or false, got {v!r}")
        return v

    def numbers(self, d, section, key, default=_MISSING, what="numbers"):
        v, given = self._get(d, section, key, default)
        if not given:
            return v
        if not isinstance(v, list):
            raise self.error(section, key, f"expected a list of {what}, got {type(v).__name__} {v!r}")
        for i, x in enumerate(v):
            if not is_number(x) or not math.isfinite(x):
                raise self.error(section, key, f"entry {i + 1}: expected a finite number, got {x!r}")
        return [float(x) for x in v]

    def strings(self, d, section, key, default=_MISSING):
        v, given = self._get(d, section, key, default)
        if not given:
            return v
        if not isinstance(v, list):
            raise self.error(section, key, f"expected a list of strings, got {type(v).__name__} {v!r}")
        for i, x in enumerate(v):
            if not isinstance(x, str) or not x:
                raise self.error(section, key, f"entry {i + 1}: expected a non-empty string, got {x!r}")
        return list(v)

    def mapping(self, d, section, key, value_kind: str):
        v, given = self._get(d, section, key, {})
        if not given:
            return {}
        if not isinstance(v, Mapping):
            raise self.error(section, key, f"expected a table of joint name -> {value_kind}, got {v!r}")
        out = {}
        for k, x in v.items():
            if value_kind == "number":
                if not is_number(x) or not math.isfinite(x):
                    raise self.error(section, key, f"{k}: expected a finite number (rad), got {x!r}")
                out[k] = float(x)
            else:
                if not isinstance(x, str) or not x:
                    raise self.error(section, key, f"{k}: expected a joint name, got {x!r}")
                out[k] = x
        return out

    def wrap(self, exc: ScenarioError) -> ScenarioError:
        return ScenarioError(f"{self.source}: {exc}")


_ROBOT_ERROR_KEYS = (
    ("tip frame", "tip_frame"),
    ("tip_radius_std", "tip_radius_std"),
    ("tip_radius", "tip_radius"),
    ("locked joint", "locked_joints"),
    ("after locking", "locked_joints"),
    ("measured_relative_to", "measured_relative_to"),
    ("damping", "damping"),
)


def _robot_key(message: str) -> str:
    """The [robot] key a RobotError message is about (``urdf`` for problems with the file itself)."""
    low = message.lower()
    for needle, key in _ROBOT_ERROR_KEYS:
        if needle in low:
            return key
    return "urdf"


def _load_robot(r: _Reader, d: dict, base_dir: Path) -> Robot:
    sec = "robot"
    r.keys(d, sec)
    urdf = r.string(d, sec, "urdf")
    kw = dict(
        tip_frame=r.string(d, sec, "tip_frame", "tip"),
        tip_radius=r.number(d, sec, "tip_radius", 0.0, " (m)"),
        tip_radius_std=r.number(d, sec, "tip_radius_std", 0.0, " (m)"),
        locked_joints=r.mapping(d, sec, "locked_joints", "number"),
        measured_relative_to=r.mapping(d, sec, "measured_relative_to", "joint name"),
    )
    if kw["tip_radius"] < 0:
        raise r.error(sec, "tip_radius", f"must be >= 0 (m), got {kw['tip_radius']:g}")
    if kw["tip_radius_std"] < 0:
        raise r.error(sec, "tip_radius_std", f"must be >= 0 (m: how well tip_radius is known), got "
                      f"{kw['tip_radius_std']:g}")
    damping = r.numbers(d, sec, "damping", None)

    def load(damp):
        try:
            return load_robot(urdf, damping=damp, base_dir=base_dir, **kw)
        except RobotError as exc:
            raise r.error(sec, _robot_key(str(exc)), f"{exc} (urdf = {urdf!r})") from exc

    robot = load(None)
    if damping is not None:
        joints = tuple(robot.joint_names)
        if len(damping) != robot.nv:
            raise r.error(sec, "damping", f"expected {robot.nv} numbers (one per free joint: "
                          f"{format_names(joints)}), got {len(damping)}")
        neg = [i for i, x in enumerate(damping) if x < 0]
        if neg:
            raise r.error(sec, "damping", f"must be >= 0 (N·m·s/rad), got {damping[neg[0]]:g} for joint "
                          f"{joints[neg[0]]}")
        if dataclasses.is_dataclass(robot):  # cheaper than parsing the URDF again
            try:
                robot = dataclasses.replace(robot, damping=np.array(damping))
            except RobotError as exc:
                raise r.error(sec, "damping", str(exc)) from exc
        else:  # pragma: no cover - Robot is a dataclass
            robot = load(damping)
    return robot


def scenario_from_dict(d: Mapping, base_dir: str | Path, source: str = "<dict>",
                       path: str | Path | None = None) -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML document (same validation as :func:`load_scenario`).

    Relative paths (``robot.urdf``, ``controller.desired``) are resolved against ``base_dir``.
    """
    r = _Reader(source)
    base_dir = Path(base_dir)
    if not isinstance(d, Mapping):
        raise ScenarioError(f"{source}: expected a table at the top level, got {type(d).__name__}")
    r.keys(d, None)
    name = r.string(d, None, "name")

    robot = _load_robot(r, r.table(d, "robot", required=True), base_dir)
    joints = tuple(robot.joint_names)

    # [controller]
    sec = "controller"
    c = r.table(d, sec, required=True)
    r.keys(c, sec)
    kind = r.string(c, sec, "kind", "joint_pd")
    if kind not in CONTROLLER_KINDS:
        raise r.error(sec, "kind", f"unknown controller kind {kind!r}{suggest(kind, CONTROLLER_KINDS)}; "
                      f"supported: {format_names(CONTROLLER_KINDS)}")
    kp = r.numbers(c, sec, "kp", what=f"gains (one per free joint: {format_names(joints)})")
    kd = r.numbers(c, sec, "kd", what=f"gains (one per free joint: {format_names(joints)})")
    for key, gains in (("kp", kp), ("kd", kd)):
        if len(gains) != robot.nv:
            raise r.error(sec, key, f"expected {robot.nv} numbers (one per free joint: "
                          f"{format_names(joints)}), got {len(gains)}")
    grav = r.boolean(c, sec, "gravity_compensation", False)
    desired_rel = r.string(c, sec, "desired")
    desired_path = Path(desired_rel)
    if not desired_path.is_absolute():
        desired_path = base_dir / desired_path
    try:
        desired = DesiredTrajectory.from_csv(desired_path, joints)
    except ScenarioError as exc:
        raise r.error(sec, "desired", str(exc)) from None

    # [modes]
    m = r.table(d, "modes", required=True)
    modes: dict[str, Mode] = {}
    for mode_name, md in m.items():
        sec = f"modes.{mode_name}"
        if not isinstance(md, Mapping):
            raise r.error(sec, None, f"expected a table with angle_deg and friction, got {md!r}")
        r.keys(md, sec, allowed_for="mode")
        angle = r.number(md, sec, "angle_deg", unit=" (degrees)")
        friction = r.number(md, sec, "friction", 0.0)
        if friction < 0:
            raise r.error(sec, "friction", f"must be >= 0 (Coulomb coefficient), got {friction:g}")
        angle_std = r.number(md, sec, "angle_std_deg", 0.0, unit=" (degrees)")
        if angle_std < 0:
            raise r.error(sec, "angle_std_deg", f"must be >= 0 (degrees: how well angle_deg is known), got "
                                                f"{angle_std:g}")
        modes[mode_name] = Mode(mode_name, angle, friction, angle_std_deg=angle_std)
    if not modes:
        raise r.error("modes", None, "at least one mode is required, e.g. [modes.flat] angle_deg = 0.0")

    # [features]
    sec = "features"
    f = r.table(d, sec, required=True)
    r.keys(f, sec)
    sequence = r.strings(f, sec, "sequence", None)
    default = r.string(f, sec, "default")
    convex = r.string(f, sec, "convex", "kink")

    # optional tables
    try:
        sec = "contact"
        ct = r.table(d, sec)
        r.keys(ct, sec)
        contact = ContactSpec(r.number(ct, sec, "friction_smoothing", 0.01, " (m/s)"),
                              r.number(ct, sec, "baumgarte", 20.0, " (1/s)"),
                              r.number(ct, sec, "penetration_std", 0.0, " (m)"))
        sec = "measurement"
        ms = r.table(d, sec)
        r.keys(ms, sec)
        smoothing = ms.get("smoothing_sigma", "auto")
        if smoothing != "auto":
            smoothing = r.number(ms, sec, "smoothing_sigma", "auto", ' (samples) or "auto"')
        measurement = MeasurementSpec(smoothing,
                                      tuple(r.strings(ms, sec, "measured_joints", [])),
                                      r.number(ms, sec, "velocity_weight", 1.0))
        sec = "simulation"
        sm = r.table(d, sec)
        r.keys(sm, sec)
        tf = r.number(sm, sec, "tf", None, " (s)")
        tau = tuple(r.numbers(sm, sec, "tau", [], what="impulse times (s)"))
        simulation = SimulationSpec(
            t0=r.number(sm, sec, "t0", 0.0, " (s)"),
            tf=tf,
            dt=r.number(sm, sec, "dt", 0.001, " (s)"),
            tau=tau,
            q0=r.numbers(sm, sec, "q0", [], what="joint angles (rad)") or None,
            noise=r.number(sm, sec, "noise", 0.0, " (rad)"),
            seed=r.integer(sm, sec, "seed", 0),
        )
        sec = "relaxation"
        rx = r.table(d, sec)
        r.keys(rx, sec)
        relaxation = {}
        for key in rx:
            if key in ("Q", "R"):
                relaxation[key] = tuple(r.numbers(rx, sec, key, what="diagonal weights"))
            elif key in ("max_passes", "max_iter", "inner_max_iter"):
                relaxation[key] = r.integer(rx, sec, key)
            else:
                relaxation[key] = r.number(rx, sec, key)
            if np.any(np.asarray(relaxation[key], float) < 0):
                raise r.error(sec, key, "must be >= 0")
        controller = ControllerSpec(kind, np.array(kp), np.array(kd), grav, desired)
    except ScenarioError as exc:
        raise r.wrap(exc) from None

    if sequence is not None and tau and len(tau) != len(sequence) - 1:
        raise r.error("simulation", "tau", f"{len(tau)} impulse time(s) for a sequence of {len(sequence)} "
                      f"modes ({format_names(sequence)}); expected {len(sequence) - 1} (one per transition)")

    return Scenario(name=name, path=None if path is None else Path(path), robot=robot, controller=controller,
                    modes=modes, sequence=None if sequence is None else tuple(sequence), default=default,
                    contact=contact, measurement=measurement, simulation=simulation, source=source,
                    relaxation=MappingProxyType(relaxation), convex=convex)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file; relative paths in it are relative to the file."""
    path = Path(path)
    src = str(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ScenarioError(f"{src}: scenario file not found") from None
    except IsADirectoryError:
        raise ScenarioError(f"{src}: is a directory, not a scenario file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: TOML syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{src}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ScenarioError(f"{src}: cannot read scenario file: {exc.strerror or exc}") from None
    return scenario_from_dict(doc, path.parent, source=src, path=path)
