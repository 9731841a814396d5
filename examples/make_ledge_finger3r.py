"""Regenerate ``qd.csv`` and ``q0`` for ``ledge_finger3r.toml``: the desired joint path of the Section III finger.

The desired tip path runs along +x at 0.18 m/s, 2 mm below the surface it expects (the flat at z = -0.095 m),
and rises by 7 mm with a smooth ramp that leads the ledge slightly (an exploration path that roughly knows the
surface, as in paper ref. [2]); joint angles by inverse kinematics with a null-space posture pull.
Run: ``python examples/make_ledge_finger3r.py`` (prints q0 for the scenario's [simulation] table).
"""

from pathlib import Path

import numpy as np

from featloc.model.robot import load_robot
from featloc.simulation.simulate import ik_tip_path

HERE = Path(__file__).resolve().parent / "scenarios"


def smoothstep(t, a, b):
    s = np.clip((t - a) / (b - a), 0.0, 1.0)
    return s * s * (3 - 2 * s)


def main() -> None:
    robot = load_robot("finger3r")
    speed, depth, rise, x_start, z_flat = 0.18, 0.002, 0.007, -0.035, -0.095
    t = np.linspace(-0.02, 0.45, 95)
    tip = np.column_stack((x_start + speed * t, z_flat - depth + rise * smoothstep(t, 0.22, 0.30)))
    posture = np.array([-0.8, 0.56, 0.95])
    q = ik_tip_path(robot, tip, posture, posture=posture)
    np.savetxt(HERE / "qd.csv", np.column_stack((t, q)), delimiter=",", header="t,joint1,joint2,joint3",
               comments="", fmt="%.10g")
    q0 = ik_tip_path(robot, np.array([[x_start, z_flat]]), q[4], posture=q[4])[0]
    print("q0 =", [round(float(v), 10) for v in q0])


if __name__ == "__main__":
    main()
