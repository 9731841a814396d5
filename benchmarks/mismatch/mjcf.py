"""An independent URDF -> MJCF writer for the mismatch benchmark (no featloc, no Pinocchio).

The robot MuJoCo simulates is read from the URDF file the user is given, with the standard library's XML
parser: one MJCF body per URDF link below the root, at its joint's ``<origin>`` (rpy = fixed-axis roll, pitch,
yaw: R = Rz(y) Ry(p) Rx(r)), a hinge about the joint's ``<axis>`` for a free revolute joint, none for a fixed or
locked one (a locked joint's rotation by its value is folded into the body's orientation), the link's
``<inertial>`` (mass, centre of mass and the inertia tensor rotated by the inertial origin's rpy) and
``gravcomp="1"`` (the robot's controller compensates gravity exactly: MuJoCo's own, not featloc's, ``g(q)``).
A site ``tip`` and a sphere geom ``tip`` of the true tip radius sit at the origin of the tip link.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np


def _vec(text: str | None, default=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.array([float(v) for v in text.split()]) if text else np.array(default, float)


def rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def _f(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(v))


@dataclass(frozen=True)
class UrdfRobot:
    """The MJCF body tree of a URDF and the names of its free (simulated) joints in chain order."""

    bodies_xml: str
    free_joints: tuple[str, ...]


def urdf_bodies(urdf_path, *, tip_link: str, tip_radius: float, locked: dict[str, float],
                damping: dict[str, float]) -> UrdfRobot:
    """MJCF ``<worldbody>`` content of the URDF at ``urdf_path`` (see the module docstring)."""
    root = ET.parse(urdf_path).getroot()
    links = {ln.get("name"): ln for ln in root.findall("link")}
    joints = root.findall("joint")
    by_parent: dict[str, list] = {}
    children = set()
    for j in joints:
        by_parent.setdefault(j.find("parent").get("link"), []).append(j)
        children.add(j.find("child").get("link"))
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise ValueError(f"{urdf_path}: expected one root link, got {roots}")
    free: list[str] = []
    unknown = set(locked) - {j.get("name") for j in joints}
    if unknown:
        raise ValueError(f"{urdf_path}: no joints {sorted(unknown)}")

    def inertial(link) -> str:
        el = link.find("inertial")
        if el is None:
            return ""
        mass = float(el.find("mass").get("value"))
        if mass <= 0:
            return ""
        o = el.find("origin")
        pos = _vec(o.get("xyz") if o is not None else None)
        R = rpy_matrix(_vec(o.get("rpy") if o is not None else None))
        a = el.find("inertia").attrib
        I = np.array([[float(a["ixx"]), float(a["ixy"]), float(a["ixz"])],
                      [float(a["ixy"]), float(a["iyy"]), float(a["iyz"])],
                      [float(a["ixz"]), float(a["iyz"]), float(a["izz"])]])
        I = R @ I @ R.T
        full = [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]]
        return f'<inertial pos="{_f(pos)}" mass="{mass:.17g}" fullinertia="{_f(full)}"/>'

    def body(joint, indent: str) -> list[str]:
        name, kind = joint.get("name"), joint.get("type")
        child = joint.find("child").get("link")
        o = joint.find("origin")
        pos = _vec(o.get("xyz") if o is not None else None)
        R = rpy_matrix(_vec(o.get("rpy") if o is not None else None))
        axis_el = joint.find("axis")
        axis = _vec(axis_el.get("xyz") if axis_el is not None else None, (1.0, 0.0, 0.0))
        lines = []
        moving = kind in ("revolute", "continuous")
        if kind not in ("revolute", "continuous", "fixed"):
            raise ValueError(f"{urdf_path}: joint {name!r} of type {kind!r} is not supported")
        if moving and name in locked:
            R = R @ axis_angle(axis, locked[name])
            moving = False
        lines.append(f'{indent}<body name="{child}" pos="{_f(pos)}" quat="{_f(quat_wxyz(R))}" gravcomp="1">')
        if moving:
            free.append(name)
            lines.append(f'{indent}  <joint name="{name}" type="hinge" axis="{_f(axis)}" '
                         f'damping="{damping.get(name, 0.0):.17g}" limited="false" armature="0"/>')
        inert = inertial(links[child])
        if inert:
            lines.append(f"{indent}  {inert}")
        if child == tip_link:
            lines.append(f'{indent}  <site name="tip" size="0.001"/>')
            lines.append(f'{indent}  <geom name="tip" type="sphere" size="{tip_radius:.17g}" contype="0" '
                         'conaffinity="0" mass="0" rgba="0.85 0.15 0.15 1"/>')
        for c in by_parent.get(child, []):
            lines.extend(body(c, indent + "  "))
        lines.append(f"{indent}</body>")
        return lines

    out: list[str] = []
    for j in by_parent.get(roots[0], []):
        out.extend(body(j, "    "))
    if tip_link not in children:
        raise ValueError(f"{urdf_path}: tip link {tip_link!r} not found below the root")
    return UrdfRobot("\n".join(out), tuple(free))
