"""Simulated traces with known truth: featloc's own hybrid model (``simulate``), measurement noise (``noise``),
and the independent MuJoCo check (``mujoco``, optional extra ``featloc[mujoco]``)."""

from featloc.simulation.noise import add_noise, add_outliers
from featloc.simulation.simulate import Truth, ik_tip_path, simulate_trace

__all__ = ["Truth", "add_noise", "add_outliers", "ik_tip_path", "simulate_trace"]
