"""Figures (matplotlib, headless): the fitted joint trajectories, the tip path with the features, convergence."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_localization(result, path, truth=None, trace=None, robot=None) -> Path:
    """Measured vs fitted joints (paper Fig. 10), tip path with features (Fig. 11) and log|DJ| (Fig. 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ._io import atomic_write_bytes

    traj = result.trajectory
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    if traj is not None:
        t, X = traj.grid_states()
        n = X.shape[1] // 2
        for j in range(n):
            line, = ax.plot(t, X[:, j], lw=1.5, label=f"fit q{j + 1}")
            if trace is not None:
                ax.plot(trace.t, trace.q[:, j], ".", ms=1.5, color=line.get_color(), alpha=0.4)
    for f in result.features:
        ax.axvline(f.time, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("joint angle [rad]")
    ax.set_title("measured (dots) and fitted joint angles")
    ax.legend(fontsize=7)
    ax = axes[1]
    if robot is not None and traj is not None:
        tip_fit = robot.tip_positions(X[:, :n]) * 1e3
        ax.plot(tip_fit[:, 0], tip_fit[:, 2], "-", color="C0", lw=1.5, label="fitted tip path")
        if trace is not None:
            tip_meas = robot.tip_positions(robot.measured_to_model(trace.q)) * 1e3
            ax.plot(tip_meas[:, 0], tip_meas[:, 2], ".", ms=1.5, color="0.5", label="measured tip path")
    ax.set_title("tip path and features")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    if result.features:
        pos = np.array([f.position for f in result.features]) * 1e3
        tips = np.array([f.tip[[0, 2]] for f in result.features]) * 1e3
        ax.plot(tips[:, 0], tips[:, 1], "o", mfc="none", color="C1", label="tip centre at tau")
        ax.plot(pos[:, 0], pos[:, 1], "x", color="C3", ms=9, mew=2, label="estimated features")
    if truth is not None:
        tp = np.asarray(truth.positions) * 1e3
        ax.plot(tp[:, 0], tp[:, 1], "+", color="k", ms=12, label="truth")
    ax.legend(fontsize=7)
    ax = axes[2]
    g = np.asarray(result.history["grad_norm"])
    methods = result.history["method"]
    it = np.arange(g.size)
    ax.semilogy(it, g, "-", color="0.6")
    for name, marker in (("steepest", "s"), ("newton", "o")):
        sel = np.array([m == name for m in methods[:g.size]] + [False] * max(0, g.size - len(methods)))
        ax.semilogy(it[sel], g[sel], marker, label=name, ms=5)
    ax.set_xlabel("iteration")
    ax.set_ylabel("|DJ|")
    ax.set_title("convergence")
    ax.legend(fontsize=7)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
