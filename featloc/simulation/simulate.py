"""Simulated traces with known truth: the hybrid model with plastic impacts, plus measurement noise.

This is how featloc makes realistic test data (paper Section III): a scenario, impulse times ``tau`` and the
mode sequence define the surface implicitly (the corners are where the tip is at ``tau``); the velocity jumps
are plastic impacts onto each new segment unless given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from featloc.model.hybrid import simulate
from featloc.model.system import consistent_state, hybrid_system


@dataclass(frozen=True)
class Truth:
    """Ground truth of a simulated trace."""

    sequence: tuple[str, ...]
    tau: np.ndarray
    delta: np.ndarray  # (K, n)
    positions: np.ndarray  # (K, 2) x, z of each corner on the surface (tip centre offset by the tip radius)
    x0: np.ndarray
    tip_positions: np.ndarray | None = None  # (K, 2) tip-centre x, z at each tau

    def to_dict(self) -> dict:
        return {"sequence": list(self.sequence), "tau": self.tau.tolist(), "delta": self.delta.tolist(),
                "positions": self.positions.tolist(), "x0": self.x0.tolist(),
                "tip_positions": None if self.tip_positions is None else self.tip_positions.tolist()}


def simulate_trace(scenario, tau, delta=None, *, sequence=None, t0: float | None = None,
                   tf: float | None = None, dt: float | None = None, q0=None, noise: float = 0.0,
                   seed: int = 0, substeps: int = 4):
    """Simulate a trace of the scenario's hybrid system.  Returns ``(Trace, Truth)``.

    The initial state is ``q0`` (default: the scenario's ``[simulation] q0``, else ``q_d(t0)``) with the desired
    velocity ``qdot_d(t0)`` projected onto the first segment.  The truth is integrated with ``substeps`` RK4
    steps per sample, finer than the estimator's, so the estimator is not fitted to its own discretization.
    """
    from featloc.io.trace import Trace
    from featloc.model.grid import refine_grid
    from featloc.simulation.noise import add_noise

    sim = scenario.simulation
    seq = tuple(sequence if sequence is not None else scenario.sequence)
    t0 = sim.t0 if t0 is None else t0
    tf = scenario.simulation_tf if tf is None else tf
    dt = sim.dt if dt is None else dt
    n_samples = int(round((tf - t0) / dt)) + 1
    t = t0 + dt * np.arange(n_samples)
    system = hybrid_system(scenario, seq)
    desired = scenario.controller.desired
    if q0 is None:
        q0 = scenario.simulation_q0
    q0 = np.asarray(q0, float)
    x0 = consistent_state(system.modes[0], q0, np.asarray(desired.qdot(t0), float))
    grid = refine_grid(t, substeps)
    traj = simulate(system, x0, tau, delta, grid)
    robot = scenario.robot
    nv = robot.nv
    X = traj.states(t)
    q_meas = robot.model_to_measured(X[:, :nv])
    trace = Trace(t, q_meas, tuple(robot.joint_names), source="featloc simulate")
    if noise > 0:
        trace = add_noise(trace, noise, seed)
    from featloc.model.surface import contact_point

    tips = np.array([robot.tip_position(x[:nv])[[0, 2]] for x in traj.x_minus]).reshape(-1, 2)
    modes = system.modes
    positions = np.array([contact_point(c, modes[k].normal, modes[k + 1].normal, float(robot.tip_radius))
                          for k, c in enumerate(tips)]).reshape(-1, 2)
    truth = Truth(seq, np.asarray(traj.tau, float), np.asarray(traj.delta, float), positions, x0, tips)
    return trace, truth


def ik_tip_path(robot, tip_xz: np.ndarray, q_init: np.ndarray, *, posture: np.ndarray | None = None,
                posture_gain: float = 0.2, iterations: int = 100, tol: float = 1e-10) -> np.ndarray:
    """Joint angles placing the tip at each (x, z) of ``tip_xz`` (N, 2): Gauss-Newton on the tip task with a
    null-space pull towards ``posture`` for redundant robots, warm-started along the path."""
    q = np.asarray(q_init, float).copy()
    posture = q.copy() if posture is None else np.asarray(posture, float)
    out = np.empty((len(tip_xz), robot.nv))
    eye = np.eye(robot.nv)
    for i, target in enumerate(np.asarray(tip_xz, float)):
        for _ in range(iterations):
            err = target - robot.tip_position(q)[[0, 2]]
            J = robot.tip_jacobian(q)[[0, 2]]
            Jp = np.linalg.pinv(J, rcond=1e-6)
            q = q + Jp @ err + (eye - Jp @ J) @ (posture_gain * (posture - q))
            if np.linalg.norm(err) < tol:
                break
        out[i] = q
    return out
