"""Shared fixtures: the Section III ledge scenario and a simulated trace with known truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from featloc.io.scenario_toml import load_scenario
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parent.parent
LEDGE = ROOT / "examples" / "scenarios" / "ledge_finger3r.toml"


@pytest.fixture(scope="session")
def ledge():
    return load_scenario(LEDGE)


@pytest.fixture(scope="session")
def ledge_trace(ledge):
    return simulate_trace(ledge, ledge.simulation.tau)


def fd_jacobian(fun, x: np.ndarray, steps) -> np.ndarray:
    """Central finite differences of a vector function, one column per coordinate."""
    steps = np.broadcast_to(np.asarray(steps, float), x.shape)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = steps[i]
        cols.append((np.asarray(fun(x + e)) - np.asarray(fun(x - e))) / (2 * steps[i]))
    return np.stack(cols, axis=-1)
