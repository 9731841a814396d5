"""The scenario's hybrid system along a mode sequence, and states consistent with a mode's constraint.
"""

from __future__ import annotations

import numpy as np

from featloc.model.dynamics import JointPD, ModeDynamics
from featloc.model.hybrid import HybridSystem, ImpulseMap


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


def consistent_state(mode: ModeDynamics, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(q, v+)`` with ``v`` projected onto the mode's sliding constraint (mass-matrix metric)."""
    from featloc.model.hybrid import plastic_impulse

    x = np.concatenate((q, v))
    x[len(q):] += plastic_impulse(mode, x)
    return x
