"""The scenario's hybrid system along a mode sequence, and states consistent with a mode's constraint.
"""

from __future__ import annotations

import numpy as np

from featloc.model.dynamics import DynamicsWorkspace, JointPD, ModeDynamics
from featloc.model.hybrid import HybridSystem, ImpulseMap, plastic_impulse


def hybrid_system(scenario, sequence) -> HybridSystem:
    """The scenario's modes along ``sequence`` (names), sharing one controller description."""
    ctrl = JointPD.from_spec(scenario.controller)
    cache: dict[str, ModeDynamics] = {}
    for name in sequence:
        if name not in scenario.modes:
            raise ValueError(f"sequence names an unknown mode {name!r}; modes: {list(scenario.modes)}")
        if name not in cache:
            cache[name] = ModeDynamics.from_mode(scenario.robot, scenario.modes[name], ctrl, scenario.contact)
    return HybridSystem(tuple(cache[s] for s in sequence), ImpulseMap.velocity(scenario.robot.nv))


def consistent_state(mode: ModeDynamics, q: np.ndarray, v: np.ndarray, ws: DynamicsWorkspace | None = None
                     ) -> np.ndarray:
    """``(q, v+)`` with ``v`` projected onto the mode's sliding constraint (mass-matrix metric).  ``ws``: a
    workspace to evaluate in (default: one made for this call)."""
    x = np.concatenate((q, v))
    x[len(q):] += plastic_impulse(mode, x, mode.workspace() if ws is None else ws)
    return x
