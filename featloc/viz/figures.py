"""Figures (matplotlib, headless), after the paper's:

=========================  ====================================================================================
:func:`plot_joint_fit`     measured vs fitted joint angles (Fig. 10), one panel per joint, impulse times marked
:func:`plot_tip_path`      tip path from the measured joints, the initial guess and the fit, with the features,
                           the reconstructed surface and the truth (Fig. 11)
:func:`plot_relaxed_controls`  relaxed mode controls u and impulse controls v of detection (Figs. 4-5)
:func:`plot_convergence`   log10 |DJ| per iteration, steepest descent and Newton marked (Fig. 8)
:func:`plot_noise_study`   Monte Carlo SD of the impulse-time estimates vs noise SD (Fig. 9)
:func:`plot_angle_study`   SD of the impulse-time estimates vs slope angle (Fig. 12)
:func:`plot_localization`  the three-panel summary (Figs. 10, 11, 8) of one result
=========================  ====================================================================================

Every function takes plain arrays (SI units: s, rad, m; shown as s, rad, mm, ms) and ``path``: with a path the
figure is written atomically as PNG (or any format matplotlib knows from the suffix) and the path returned;
with ``path=None`` the open ``Figure`` is returned.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

DPI = 120
C_MEAS, C_FIT, C_INIT, C_FEAT, C_TRUTH, C_SURF = "0.45", "C0", "C1", "C3", "C2", "0.55"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path):
    plt = _plt()
    if path is None:
        return fig
    from featloc.io.atomic import atomic_write_bytes

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=(path.suffix.lstrip(".") or "png"), dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _mark_times(ax, tau, truth_tau=None, label=True):
    for k, t in enumerate(np.atleast_1d(tau if tau is not None else [])):
        ax.axvline(t, color=C_FEAT, ls="--", lw=0.9, label="estimated τ" if (label and k == 0) else None)
    if truth_tau is not None:
        for k, t in enumerate(np.atleast_1d(truth_tau)):
            ax.axvline(t, color=C_TRUTH, ls=":", lw=1.2, label="true τ" if (label and k == 0) else None)


# ------------------------------------------------------------------------------------------------------------
# Fig. 10: joint trajectories
# ------------------------------------------------------------------------------------------------------------


def plot_joint_fit(t_meas, q_meas, t_fit, q_fit, path=None, *, tau=None, truth_tau=None, joint_names=None,
                   qd_meas=None, qd_fit=None):
    """Measured (dots) and fitted (line) joint angles, one row per joint; velocities in a second column when
    ``qd_meas``/``qd_fit`` are given.  Angles in rad, times in s (Fig. 10)."""
    plt = _plt()
    q_meas, q_fit = np.atleast_2d(np.asarray(q_meas, float)), np.atleast_2d(np.asarray(q_fit, float))
    n = q_fit.shape[1]
    names = list(joint_names or [f"q{j + 1}" for j in range(n)])
    cols = 2 if (qd_fit is not None) else 1
    fig, axes = plt.subplots(n, cols, figsize=(6.2 * cols, 1.9 * n + 0.8), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t_meas, q_meas[:, j], ".", ms=2.2, color=C_MEAS, label="measured")
        ax.plot(t_fit, q_fit[:, j], "-", lw=1.6, color=C_FIT, label="fitted model")
        _mark_times(ax, tau, truth_tau, label=(j == 0))
        ax.set_ylabel(f"{names[j]} [rad]")
        ax.grid(alpha=0.3)
        if cols == 2:
            ax = axes[j, 1]
            if qd_meas is not None:
                ax.plot(t_meas, np.asarray(qd_meas)[:, j], "-", lw=1.0, color=C_MEAS, label="measured (smoothed)")
            ax.plot(t_fit, np.asarray(qd_fit)[:, j], "-", lw=1.4, color=C_FIT, label="fitted model")
            _mark_times(ax, tau, truth_tau, label=False)
            ax.set_ylabel(f"d{names[j]}/dt [rad/s]")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8, loc="best", ncol=2)
    if cols == 2:
        axes[0, 1].legend(fontsize=8, loc="best")
        axes[0, 1].set_title("joint velocities")
    axes[0, 0].set_title("joint angles: measured vs fitted")
    fig.tight_layout()
    return _finish(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Fig. 11: tip path
# ------------------------------------------------------------------------------------------------------------


def _xz_mm(P):
    P = np.asarray(P, float)
    if P.ndim == 1:
        P = P[None, :]
    return (P[:, [0, 2]] if P.shape[1] == 3 else P[:, :2]) * 1e3


def plot_tip_path(tip_meas, tip_fit, path=None, *, features=None, features_std=None, tip_init=None,
                  truth_positions=None, surface=None, truth_surface=None, initial_points=None, ax=None):
    """Tip path in the x-z plane [mm] (Fig. 11): from the measured joints (grey dots), the initial guess
    (dashed), the fit (line); estimated features (red x with 1-sigma bars), true corners (green +),
    the tip at the initial impulse times (orange o), reconstructed and true surfaces.  Tip paths are (N, 3) or
    (N, 2) [x, z] in metres."""
    plt = _plt()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(7.5, 4.6))
    else:
        fig = ax.figure
    if truth_surface is not None and len(truth_surface):
        s = _xz_mm(truth_surface)
        ax.plot(s[:, 0], s[:, 1], "-", color=C_TRUTH, lw=4, alpha=0.35, label="true surface")
    if surface is not None and len(surface):
        s = _xz_mm(surface)
        ax.plot(s[:, 0], s[:, 1], "-", color=C_SURF, lw=1.2, label="reconstructed surface")
    m = _xz_mm(tip_meas)
    ax.plot(m[:, 0], m[:, 1], ".", ms=2.0, color=C_MEAS, label="from measured joints")
    if tip_init is not None:
        i = _xz_mm(tip_init)
        ax.plot(i[:, 0], i[:, 1], "--", lw=1.2, color=C_INIT, label="initial guess (τ0, δ0)")
    f = _xz_mm(tip_fit)
    ax.plot(f[:, 0], f[:, 1], "-", lw=1.6, color=C_FIT, label="fitted model")
    if initial_points is not None and len(initial_points):
        p = _xz_mm(initial_points)
        ax.plot(p[:, 0], p[:, 1], "o", mfc="none", ms=8, color=C_INIT, label="tip at τ0")
    if truth_positions is not None and len(truth_positions):
        p = _xz_mm(truth_positions)
        ax.plot(p[:, 0], p[:, 1], "+", ms=14, mew=2, color=C_TRUTH, label="true corners")
    if features is not None and len(features):
        p = _xz_mm(features)
        err = None if features_std is None else _xz_mm(features_std).T
        ax.errorbar(p[:, 0], p[:, 1], xerr=None if err is None else err[0], yerr=None if err is None else err[1],
                    fmt="x", ms=10, mew=2, color=C_FEAT, capsize=3, label="estimated features (±1 SE)")
        for k, (x, z) in enumerate(p):
            ax.annotate(f"{k + 1}", (x, z), textcoords="offset points", xytext=(6, -14), color=C_FEAT, fontsize=9)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title("tip path and features")
    ax.legend(fontsize=8, loc="best")
    if not own:
        return ax
    fig.tight_layout()
    return _finish(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Figs. 4-5: relaxed controls
# ------------------------------------------------------------------------------------------------------------


def plot_relaxed_controls(t, u, v, path=None, *, mode_names=None, threshold=None, tau0=None):
    """The relaxed controls of detection: mode weights u (N, k) (Fig. 4) and impulse controls v (N, m)
    (Fig. 5); ``threshold`` draws the spike threshold on v, ``tau0`` the impulse times taken from it."""
    plt = _plt()
    t = np.asarray(t, float)
    u = np.asarray(u, float).reshape(t.size, -1)
    v = np.asarray(v, float).reshape(t.size, -1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5.6), sharex=True)
    names = list(mode_names or [f"mode {i + 1}" for i in range(u.shape[1])])
    for i in range(u.shape[1]):
        a1.plot(t, u[:, i], lw=1.5, label=f"u{i + 1} ({names[i]})" if i < len(names) else f"u{i + 1}")
    a1.set_ylabel("mode control u [-]")
    a1.set_ylim(-0.05, 1.05)
    a1.set_title("relaxed mode controls (which dynamics is active)")
    a1.legend(fontsize=8, loc="best")
    a1.grid(alpha=0.3)
    for i in range(v.shape[1]):
        a2.plot(t, v[:, i], lw=1.2, label=f"v{i + 1}")
    if threshold is not None:
        a2.axhline(threshold, color="k", ls=":", lw=1, label="spike threshold")
        a2.axhline(-threshold, color="k", ls=":", lw=1)
    if tau0 is not None:
        _mark_times(a2, tau0, label=False)
        for t0 in np.atleast_1d(tau0):
            a2.annotate(f"τ0 = {t0:.3f} s", (t0, a2.get_ylim()[1]), textcoords="offset points", xytext=(3, -12),
                        fontsize=8, color=C_FEAT)
    a2.set_ylabel("impulse control v [rad/s²]")
    a2.set_xlabel("time [s]")
    a2.set_title("impulse controls (spikes: candidate impulse times)")
    a2.legend(fontsize=8, loc="best", ncol=min(4, v.shape[1] + 1))
    a2.grid(alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Fig. 8: convergence
# ------------------------------------------------------------------------------------------------------------


def _convergence_ax(ax, grad_norm, methods=None, label=None, color=None):
    g = np.asarray(grad_norm, float)
    it = np.arange(g.size)
    methods = list(methods or [])
    line, = ax.plot(it, np.log10(g), "-", color=color, lw=1.2, label=label)
    c = line.get_color()
    for name, marker, lab in (("steepest", "s", "steepest descent"), ("newton", "o", "Newton")):
        sel = np.array([k < len(methods) and methods[k] == name for k in range(g.size)], bool)
        if np.any(sel):
            ax.plot(it[sel], np.log10(g[sel]), marker, ms=5, color=c, mfc="white" if name == "steepest" else c,
                    label=lab if label is None else None)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration")
    ax.set_ylabel("log10 ‖DJ‖")
    ax.grid(alpha=0.3)


def plot_convergence(history, path=None, *, tol=None):
    """log10 of the gradient norm per iteration (Fig. 8).  ``history`` is one result's ``history`` dict
    (``grad_norm``, ``method``) or a dict ``{label: history}`` of several runs (e.g. noise levels)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    runs = history if ("grad_norm" not in history) else {None: history}
    for k, (label, h) in enumerate(runs.items()):
        _convergence_ax(ax, h["grad_norm"], h.get("method"), label=label, color=f"C{k}")
    if tol is not None:
        ax.axhline(np.log10(tol), color="k", ls=":", lw=1, label=f"tolerance {tol:g}")
    ax.set_title("convergence (steepest descent, then Newton)")
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _finish(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Figs. 9 and 12: Monte Carlo studies
# ------------------------------------------------------------------------------------------------------------


def plot_noise_study(sigmas, tau_std_mc, tau_se_hessian=None, path=None):
    """SD of the estimated impulse times vs the SD of the measurement noise (Fig. 9).

    ``sigmas`` (S,) noise SD [rad]; ``tau_std_mc`` (S, K) Monte Carlo SD of each tau_k [s]; optional
    ``tau_se_hessian`` (S, K) mean standard error from the Hessian [s] (dashed).  Each impulse gets a least-
    squares trend line through the origin (the paper's check that the estimates are unbiased)."""
    plt = _plt()
    s = np.asarray(sigmas, float).ravel()
    sd = np.asarray(tau_std_mc, float).reshape(s.size, -1) * 1e3
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    xs = np.linspace(0.0, s.max() * 1.05 if s.size else 1.0, 50)
    for k in range(sd.shape[1]):
        c = f"C{k}"
        ok = np.isfinite(sd[:, k])
        ax.plot(s[ok], sd[ok, k], "o", color=c, ms=6, label=f"τ{k + 1}: Monte Carlo SD")
        if np.count_nonzero(ok) >= 1 and np.any(s[ok] > 0):
            slope = float(s[ok] @ sd[ok, k] / (s[ok] @ s[ok]))
            ax.plot(xs, slope * xs, "-", color=c, lw=1, alpha=0.7, label=f"τ{k + 1}: trend {slope:.3g} ms/rad")
        if tau_se_hessian is not None:
            se = np.asarray(tau_se_hessian, float).reshape(s.size, -1)[:, k] * 1e3
            ax.plot(s, se, "s--", color=c, mfc="white", ms=5, lw=1, label=f"τ{k + 1}: Hessian SE")
    ax.set_xlabel("measurement noise SD σ [rad]")
    ax.set_ylabel("SD of estimated τ [ms]")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    sec = ax.secondary_xaxis("top", functions=(np.degrees, np.radians))
    sec.set_xlabel("σ [deg]")
    ax.grid(alpha=0.3)
    ax.set_title("effect of measurement noise on the impulse-time estimates", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return _finish(fig, path)


def plot_angle_study(angles_deg, tau_std, path=None):
    """SD of the estimated impulse times vs the slope angle (Fig. 12): ``angles_deg`` (A,), ``tau_std``
    (A, K) in s.  Log scale on the SD when it spans more than a decade."""
    plt = _plt()
    a = np.asarray(angles_deg, float).ravel()
    sd = np.asarray(tau_std, float).reshape(a.size, -1) * 1e3
    order = np.argsort(a)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k in range(sd.shape[1]):
        ax.plot(a[order], sd[order, k], "o-", ms=6, lw=1.2, color=f"C{k}", label=f"τ{k + 1}")
    pos = sd[np.isfinite(sd) & (sd > 0)]
    if pos.size and pos.max() / pos.min() > 10:
        ax.set_yscale("log")
    ax.set_xlabel("slope angle [deg]")
    ax.set_ylabel("SD of estimated τ [ms]")
    ax.grid(alpha=0.3, which="both")
    ax.set_title("effect of the slope angle on the impulse-time estimates", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _finish(fig, path)


# ------------------------------------------------------------------------------------------------------------
# Summary of one result
# ------------------------------------------------------------------------------------------------------------


def plot_localization(result, path, truth=None, trace=None, robot=None):
    """Measured vs fitted joints (Fig. 10), tip path with features (Fig. 11) and log|DJ| (Fig. 8) side by side."""
    plt = _plt()
    traj = result.trajectory
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6))
    ax = axes[0]
    X = None
    if traj is not None:
        t, X = traj.grid_states()
        n = X.shape[1] // 2
        for j in range(n):
            line, = ax.plot(t, X[:, j], lw=1.5, label=f"fit q{j + 1}")
            if trace is not None:
                q = robot.measured_to_model(trace.q) if robot is not None else trace.q
                ax.plot(trace.t, q[:, j], ".", ms=1.5, color=line.get_color(), alpha=0.4)
    _mark_times(ax, [f.time for f in result.features], None if truth is None else truth.tau)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("joint angle [rad]")
    ax.set_title("measured (dots) and fitted joint angles")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if robot is not None and X is not None:
        n = X.shape[1] // 2
        tip_fit = robot.tip_positions(X[:, :n])
        tip_meas = robot.tip_positions(robot.measured_to_model(trace.q)) if trace is not None else tip_fit[:0]
        feats = np.array([f.position for f in result.features]).reshape(-1, 2)
        std = np.array([f.position_std for f in result.features]).reshape(-1, 2)
        plot_tip_path(tip_meas, tip_fit, features=feats, features_std=std,
                      truth_positions=None if truth is None else truth.positions, ax=axes[1])
    else:
        axes[1].set_axis_off()
    _convergence_ax(axes[2], result.history["grad_norm"], result.history.get("method"))
    axes[2].set_title("convergence")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    return _finish(fig, path)


def plot_detection(result, path):
    """Figs. 4-5: the relaxed mode weights and impulse inputs, with tau0 and the localized tau; for the
    geometric stage, the measured tip path with the reconstructed surface and its corners."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from featloc.io.atomic import atomic_write_bytes

    if result.relaxation is None and result.geometry is not None:
        geo = result.geometry
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.plot(1e3 * geo.path[:, 1], 1e3 * geo.path[:, 2], lw=1, color="0.5", label="tip centre (measured, FK)")
        for j, (a, b) in enumerate(geo.excursions):
            sel = (geo.path[:, 0] >= a) & (geo.path[:, 0] <= b)
            ax.plot(1e3 * geo.path[sel, 1], 1e3 * geo.path[sel, 2], lw=1.5, color="tab:orange",
                    label="excursion: off the face (no feature)" if j == 0 else None)
        surf = geo.surface_polyline()
        ax.plot(1e3 * surf[:, 0], 1e3 * surf[:, 1], "k-", lw=1.5, label="reconstructed surface")
        if len(geo.positions):
            ax.errorbar(1e3 * geo.positions[:, 0], 1e3 * geo.positions[:, 1], xerr=1e3 * geo.position_std[:, 0],
                        yerr=1e3 * geo.position_std[:, 1], fmt="o", color="r", ms=4, label="corners")
        chosen = getattr(result.friction, "choice", None)
        title = "geometric stage"
        if chosen is not None:
            title += " + friction selection"
            loc = result.localization
            if chosen.inserted is not None and loc is not None and len(loc.features) > chosen.inserted:
                f = loc.features[chosen.inserted]
                ax.errorbar([1e3 * f.position[0]], [1e3 * f.position[1]], xerr=[1e3 * f.position_std[0]],
                            yerr=[1e3 * f.position_std[1]], fmt="D", color="tab:blue", ms=5,
                            label=f"friction change {f.from_mode} -> {f.to_mode} (t = {f.time:.3f} s)")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("z [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{title}: {' -> '.join(result.sequence)}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        return _finish(fig, path)

    fig, (a1, a2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for j, name in enumerate(result.modes):
        a1.plot(result.t, result.u[:, j], label=name)
    a1.set_ylabel("mode weight")
    a1.legend(loc="best")
    for j in range(result.v.shape[1]):
        a2.plot(result.t, result.v[:, j], label=f"v{j + 1}")
    a2.set_ylabel("v [rad/s$^2$]")
    a2.set_xlabel("t [s]")
    for ax in (a1, a2):
        for tk in result.tau0:
            ax.axvline(tk, color="k", ls=":", lw=0.8)
        if result.localization is not None:
            for tk in result.localization.tau:
                ax.axvline(tk, color="r", ls="--", lw=0.8)
    a2.legend(loc="best")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
