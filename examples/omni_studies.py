"""Monte Carlo studies of the Omni experiments (paper Section IV) in simulation, on the Omni surface scenarios.

Four studies, each a set of independent trials (simulate a trace, add noise, localize):

* ``slope``   -- Fig. 12: a ledge (8 mm step) with flanks of 8 slope angles from 11.5 to 53.1 deg, 40 trials
  each, noise sigma = 0.005 rad: bias and SD of each tau against the angle.  The per-angle scenarios are
  designed by ``scenarios/make_surfaces.py`` (its ``make`` with ``OMNI`` at another ``slope_deg``) into
  ``<out>/scenarios/``.
* ``repeat``  -- Tables I and II: 10 trials per surface (friction change, ledge, bump, hole) with trial-to-trial
  variation of the set-up: the simulated robot's link inertias and joint damping each off by up to +-10 %
  (uniform), the start of the tip moved by up to +-2 mm along the flat, noise 0.005 rad; the estimator keeps
  the nominal model.  The surface stays the same: the true tau of each trial are found by simulation as in
  ``make_surfaces.find_tau`` (when the tip reaches the designed corners).  Mean and SD of every tau and delta.
* ``partial`` -- Fig. 13: the 36.9 deg ledge, 20 trials; every trace is localized with all joints measured and
  with only the base (shoulder) joint (``[measurement] measured_joints``): tau errors and SD.
* ``model``   -- Section IV-A, model uncertainty: traces of the nominal ledge (noise 0.005 rad), localized
  with an estimator model whose link inertias, joint damping or controller gains (kp and kd) are off by -20,
  -10, +10, +20 %; 5 trials per case with the same noisy traces for every case.  (All three off by the same
  factor changes nothing: the equations of motion scale as a whole.)

Localization starts from tau0 = (true tau for ``slope``, ``partial``, ``model``; the nominal design's tau for
``repeat``) + a uniform offset of up to +-5 ms per impulse, delta0 = the measured velocity jump, x0 fitted;
``_common.LOCALIZE`` options.  Every trial is one JSON in ``<out>/<study>/trials/`` and is skipped when present,
so an interrupted run continues where it stopped.  Tables (markdown) and figures go to ``<out>/``.

    python examples/omni_studies.py [slope repeat partial model] [--trials N] [--out omni-studies]
                                    [--summary-only] [--quiet]
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np

import featloc
from featloc.io.atomic import atomic_write_bytes, atomic_write_text
from featloc.model.robot import scaled_robot
from featloc.model.scenario import MeasurementSpec
from featloc.simulation.simulate import ik_tip_path
from featloc.viz.figures import plot_angle_study
from featloc.viz.report import progress

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "scenarios"))
import make_surfaces as ms  # noqa: E402
from _common import LOCALIZE, scenario_path  # noqa: E402

STUDIES = ("slope", "repeat", "partial", "model")
NOISE = 0.005  # rad (0.29 deg), the paper's Section IV
SMOOTHING = 5.0  # Gaussian filter sigma in samples (Section III)
GUESS_SPREAD = 0.005  # s: tau0 = centre + U(-5, 5) ms
ANGLES = tuple(float(a) for a in np.round(np.linspace(11.5, 53.1, 8), 1))  # deg, the paper's range
PARTIAL_ANGLE = 36.9  # deg, the paper's Fig. 13
SURFACES = ("friction", "ledge", "bump", "hole")  # the column order of the paper's Tables I and II
SETUP_SPREAD = 0.10  # repeatability: inertias and damping of the simulated robot within +-10 %
START_SPREAD = 0.002  # m: repeatability: start of the tip along the flat within +-2 mm
# Not "all together": with gravity compensated, scaling inertias, damping and both gains by the same factor
# scales every term of M qdd + C qd = kp (qd - q) - (kd + D) qd + J^T lambda alike (lambda follows), so the
# motion, and the estimate, is exactly the same (seen: identical to 1e-12 s).
MODEL_GROUPS = ("inertia", "damping", "gains")
MODEL_FACTORS = (0.8, 0.9, 1.1, 1.2)
DEFAULT_TRIALS = {"slope": 40, "repeat": 10, "partial": 20, "model": 5}


# ------------------------------------------------------------------------------------------------------------
# Trials: one JSON each, skipped when present
# ------------------------------------------------------------------------------------------------------------


def run_trials(study: str, jobs: list[tuple[str, Callable[[], dict]]], out: Path, quiet: bool) -> list[dict]:
    """Run ``jobs`` (file stem, function) not done yet, writing ``<out>/<study>/trials/<stem>.json`` atomically
    after each; returns all rows (done before or now) in job order."""
    folder = out / study / "trials"
    rows = []
    todo = [(stem, fn) for stem, fn in jobs if not (folder / f"{stem}.json").exists()]
    if len(todo) < len(jobs) and not quiet:
        print(f"{study}: {len(jobs) - len(todo)} of {len(jobs)} trials already done", file=sys.stderr)
    with progress(total=len(todo), desc=study, quiet=quiet, unit="trial") as bar:
        for stem, fn in todo:
            start = time.perf_counter()
            try:
                row = fn()
            except Exception as exc:  # noqa: BLE001 - a failed trial is a result too (counted as not converged)
                row = {"converged": False, "reason": "error", "error": f"{type(exc).__name__}: {exc}"}
            row["trial"] = stem
            row["wall_s"] = time.perf_counter() - start
            atomic_write_text(folder / f"{stem}.json", json.dumps(row, indent=1))
            bar.update()
    for stem, _ in jobs:
        rows.append(json.loads((folder / f"{stem}.json").read_text(encoding="utf-8")))
    return rows


def load_done(study: str, stems: Iterable[str], out: Path) -> list[dict]:
    """The rows of the trials already written (for ``--summary-only``)."""
    folder = out / study / "trials"
    return [json.loads((folder / f"{s}.json").read_text(encoding="utf-8")) for s in stems
            if (folder / f"{s}.json").exists()]


def fit(sc_est, trace, truth, tau0, **kw) -> dict:
    """Localize ``trace`` with the estimator's scenario from ``tau0`` (delta0: the measured velocity jump) and
    return the estimates next to the truth."""
    res = featloc.localize(sc_est, trace, tau0, None, **LOCALIZE, **kw)
    return {"converged": bool(res.converged), "reason": res.reason, "iterations": int(res.iterations),
            "tau0": np.asarray(tau0, float).tolist(), "tau": res.tau.tolist(), "tau_std": res.tau_std.tolist(),
            "delta": res.delta.tolist(), "delta_std": res.delta_std.tolist(),
            "positions": [f.position.tolist() for f in res.features], "cost": float(res.cost),
            "elapsed_s": float(res.elapsed_s), "truth_tau": truth.tau.tolist(), "truth_delta": truth.delta.tolist(),
            "truth_positions": truth.positions.tolist()}, res


def guess(centre, rng) -> np.ndarray:
    centre = np.asarray(centre, float)
    return centre + rng.uniform(-GUESS_SPREAD, GUESS_SPREAD, centre.size)


def estimator(sc, **measurement):
    """The estimator's scenario for noisy traces: smoothed reference (sigma_G = 5 samples)."""
    return sc.replace(measurement=MeasurementSpec(smoothing_sigma=SMOOTHING, **measurement))


# ------------------------------------------------------------------------------------------------------------
# Scenarios
# ------------------------------------------------------------------------------------------------------------


def ledge_scenario(angle: float, out: Path) -> Path:
    """``<out>/scenarios/ledge_omni_<angle>/ledge_omni.toml``: the Omni ledge of ``make_surfaces`` with another
    flank angle, designed once (into a temporary folder renamed into place, so a half-written design is never
    used)."""
    final = out / "scenarios" / f"ledge_omni_{angle:.1f}"
    path = final / "ledge_omni.toml"
    if path.exists():
        return path
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        log = io.StringIO()
        with redirect_stdout(log):
            ms.make("ledge", dataclasses.replace(ms.OMNI, slope_deg=angle), out=tmp)
        (tmp / "make_surfaces.log").write_text(log.getvalue(), encoding="utf-8")
        os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


# ------------------------------------------------------------------------------------------------------------
# Statistics and tables
# ------------------------------------------------------------------------------------------------------------


def stats(rows: list[dict], key: str, truth_key: str | None = None):
    """(mean, SD) over the converged rows of ``row[key]`` (minus ``row[truth_key]`` when given); (nan, nan)
    arrays when there are too few."""
    ok = [r for r in rows if r.get("converged")]
    if not ok:
        return None, None, 0
    a = np.array([np.asarray(r[key], float) - (np.asarray(r[truth_key], float) if truth_key else 0.0) for r in ok])
    mean = a.mean(axis=0)
    sd = a.std(axis=0, ddof=1) if len(ok) > 1 else np.full_like(mean, np.nan)
    return mean, sd, len(ok)


def mean_se(rows: list[dict]):
    """Mean Hessian standard error of tau over the converged rows that have one (NaN when the Hessian at the
    optimum is not positive definite), and the number of rows without."""
    ok = [np.asarray(r["tau_std"], float) for r in rows if r.get("converged")]
    if not ok:
        return None, 0
    a = np.array(ok)
    finite = np.all(np.isfinite(a), axis=1)
    return (a[finite].mean(axis=0) if finite.any() else None), int(np.count_nonzero(~finite))


def median_abs_error(rows: list[dict]):
    """Median |tau - truth| over the converged rows (robust to the odd trial caught in another minimum)."""
    ok = [r for r in rows if r.get("converged")]
    return np.median(np.abs([np.subtract(r["tau"], r["truth_tau"]) for r in ok]), axis=0) if ok else None


def position_errors(r: dict) -> np.ndarray:
    return np.linalg.norm(np.asarray(r["positions"], float) - np.asarray(r["truth_positions"], float), axis=1)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def ms_(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x * 1e3:.2f}"


def save_fig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=150, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def write_outputs(out: Path, name: str, markdown: str, summary: dict) -> None:
    atomic_write_text(out / f"{name}.md", markdown + "\n")
    atomic_write_text(out / name / "summary.json", json.dumps(summary, indent=1))
    print(markdown + "\n")


# ------------------------------------------------------------------------------------------------------------
# Study 1: slope angle (Fig. 12)
# ------------------------------------------------------------------------------------------------------------


def slope_jobs(n: int, out: Path, angles=ANGLES):
    def job(path, seed):
        def run():
            sc = featloc.load_scenario(path)
            trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=NOISE, seed=seed)
            row, _ = fit(estimator(sc), trace, truth, guess(truth.tau, np.random.default_rng([seed, 1])))
            return row
        return run

    paths = {a: ledge_scenario(a, out) for a in angles}
    # trial-major order: an interrupted run has the same number of trials at every angle
    return [(f"a{a:.1f}_t{k:02d}", job(paths[a], 120000 + 100 * i + k)) for k in range(n)
            for i, a in enumerate(angles)]


def slope_summary(rows: list[dict], out: Path, angles=ANGLES) -> None:
    lines, table, sd_all, med_all, bias_all, bias_sd, nan_se = [], [], [], [], [], [], 0
    for a in angles:
        sel = [r for r in rows if r["trial"].startswith(f"a{a:.1f}_")]
        bias, sd, n_ok = stats(sel, "tau", "truth_tau")
        se, n_nan = mean_se(sel)
        nan_se += n_nan
        med = median_abs_error(sel)
        med = np.full(2, np.nan) if med is None else med
        perr = [position_errors(r) for r in sel if r.get("converged")]
        perr = np.mean(perr, axis=0) if perr else np.full(2, np.nan)
        bias = np.full(2, np.nan) if bias is None else bias
        sd = np.full(2, np.nan) if sd is None else sd
        se = np.full(2, np.nan) if se is None else se
        sd_all.append(sd)
        med_all.append(med)
        bias_all.append(bias)
        bias_sd.append(sd / np.sqrt(max(n_ok, 1)))
        table.append([f"{a:.1f}", f"{n_ok}/{len(sel)}"]
                     + [ms_(bias[k]) for k in range(2)] + [ms_(sd[k]) for k in range(2)]
                     + [ms_(med[k]) for k in range(2)] + [ms_(se[k]) for k in range(2)]
                     + [f"{perr[k] * 1e3:.2f}" for k in range(2)])
    head = ["slope [deg]", "converged", "τ1 bias [ms]", "τ2 bias [ms]", "τ1 SD [ms]", "τ2 SD [ms]",
            "τ1 median abs. err [ms]", "τ2 median abs. err [ms]", "τ1 Hessian SE [ms]", "τ2 Hessian SE [ms]",
            "corner 1 mean pos. err [mm]", "corner 2 mean pos. err [mm]"]
    lines.append(f"### Slope-angle sensitivity (Fig. 12): ledge on the Omni, noise σ = {NOISE} rad\n")
    lines.append(md_table(head, table))
    if nan_se:
        lines.append(f"\n(Hessian SE: mean over the trials that have one; {nan_se} converged trial(s) without, where "
                     "the Hessian at the optimum is not positive definite.)")
    sd_all, bias_all, bias_sd = np.array(sd_all), np.array(bias_all), np.array(bias_sd)
    figs = out / "figures"
    fig = plot_angle_study(np.array(angles), sd_all)
    ax = fig.axes[0]
    med_all = np.array(med_all)
    for k in range(2):  # robust companion of the SD: a few trials stop in another local minimum
        ax.plot(angles, med_all[:, k] * 1e3, "s--", ms=4, lw=1, color=f"C{k}", mfc="white",
                label=f"τ{k + 1}: median |error|")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(f"effect of the slope angle on the impulse-time estimates (σ = {NOISE} rad, "
                 f"{len(rows) // len(angles)} trials per angle)", fontsize=10)
    save_fig(fig, figs / "omni_fig12_slope_sd.png")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for k in range(2):
        ax.errorbar(np.array(angles) + 0.4 * (k - 0.5), bias_all[:, k] * 1e3, yerr=bias_sd[:, k] * 1e3, fmt="o-",
                    ms=5, lw=1.2, capsize=3, color=f"C{k}", label=f"τ{k + 1} (± SD/√n)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("slope angle [deg]")
    ax.set_ylabel("bias of estimated τ [ms]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"bias of the impulse-time estimates (σ = {NOISE} rad)", fontsize=10)
    fig.tight_layout()
    save_fig(fig, figs / "omni_fig12_slope_bias.png")
    write_outputs(out, "slope", "\n".join(lines), {
        "angles_deg": list(angles), "noise": NOISE, "tau_bias": bias_all.tolist(), "tau_sd": sd_all.tolist(),
        "trials": len(rows)})


# ------------------------------------------------------------------------------------------------------------
# Study 2: repeatability (Tables I and II)
# ------------------------------------------------------------------------------------------------------------


def perturbed_setup(sc, kind: str, rng):
    """The data-generating scenario of one repeatability trial and its true tau: link inertias and damping
    scaled by U(0.9, 1.1) each, the tip starting up to 2 mm off along the flat; tau_k = arrival at the designed
    corner x_k (``make_surfaces.find_tau``), so the surface is the same in every trial."""
    nv = sc.robot.nv
    f_inertia = rng.uniform(1 - SETUP_SPREAD, 1 + SETUP_SPREAD, nv)
    f_damping = rng.uniform(1 - SETUP_SPREAD, 1 + SETUP_SPREAD, nv)
    dx = rng.uniform(-START_SPREAD, START_SPREAD)
    robot = scaled_robot(sc.robot, inertia=f_inertia, damping=f_damping)
    rb = ms.OMNI
    q0 = ik_tip_path(robot, np.array([[rb.x_start + dx, rb.z_flat]]), sc.simulation_q0,
                     posture=np.array(rb.posture))[0]
    sc_data = sc.replace(robot=robot, simulation=dataclasses.replace(sc.simulation, q0=q0, tau=()))
    tau = ms.find_tau(sc_data, ms.design(kind, rb), rb)
    return sc_data, tau, {"inertia_factors": f_inertia.tolist(), "damping_factors": f_damping.tolist(),
                          "start_offset_m": float(dx)}


def repeat_jobs(n: int, out: Path):
    def job(kind, i, k):
        def run():
            seed = 200000 + 100 * i + k
            rng = np.random.default_rng([seed, 2])
            sc = featloc.load_scenario(scenario_path(kind, "omni"))
            sc_data, tau, setup = perturbed_setup(sc, kind, rng)
            trace, truth = featloc.simulate_trace(sc_data, tau, noise=NOISE, seed=seed)
            row, _ = fit(estimator(sc), trace, truth, guess(sc.simulation.tau, rng))
            return {**row, "setup": setup, "surface": kind}
        return run

    return [(f"{kind}_t{k:02d}", job(kind, i, k)) for k in range(n) for i, kind in enumerate(SURFACES)]


def repeat_summary(rows: list[dict], out: Path) -> None:
    per = {kind: [r for r in rows if r["trial"].startswith(kind + "_")] for kind in SURFACES}
    K = {"friction": 1, "ledge": 2, "bump": 4, "hole": 4}
    res = {}
    for kind, sel in per.items():
        res[kind] = {key: stats(sel, key) for key in ("tau", "delta")}
        res[kind]["tau_err"] = stats(sel, "tau", "truth_tau")
        res[kind]["delta_err"] = stats(sel, "delta", "truth_delta")
        res[kind]["truth_delta"] = stats(sel, "truth_delta")
        res[kind]["tau_se"] = mean_se(sel)
        res[kind]["truth_tau"] = stats(sel, "truth_tau")
        res[kind]["n"] = (res[kind]["tau"][2], len(sel))
        ok = [r for r in sel if r.get("converged")]
        res[kind]["pos_err"] = np.mean([position_errors(r) for r in ok], axis=0) if ok else None

    def cell(kind, key, idx, scale=1.0, fmt="{:.5f}"):
        mean, sd, _ = res[kind][key]
        if mean is None or idx[0] >= K[kind]:
            return ["–", "–"]
        m, s = mean[idx], sd[idx]
        return [fmt.format(m * scale), "n/a" if not np.isfinite(s) else fmt.format(s * scale)]

    lines = [f"### Repeatability (Tables I and II): 10 trials per surface on the Omni, set-up variation, "
             f"σ = {NOISE} rad\n", "Converged: " + ", ".join(f"{k} {res[k]['n'][0]}/{res[k]['n'][1]}"
                                                             for k in SURFACES) + "\n",
             "**Table I** -- mean and SD of the time estimates\n"]
    head = [""] + [f"{k} {c}" for k in SURFACES for c in ("mean (s)", "SD (s)")]
    lines.append(md_table(head, [[f"τ{i + 1}"] + sum((cell(k, "tau", (i,)) for k in SURFACES), [])
                                 for i in range(4)]))
    lines.append("\n**Table II** -- mean and SD of the impulse estimates δ_{i,j} (velocity jump of joint j at τ_i, "
                 "model coordinates: j = 1 shoulder, 2 elbow relative to the upper arm), rad/s\n")
    head = [""] + [f"{k} {c}" for k in SURFACES for c in ("mean", "SD")]
    lines.append(md_table(head, [[f"δ{i + 1},{j + 1}"] + sum((cell(k, "delta", (i, j)) for k in SURFACES), [])
                                 for i in range(4) for j in range(2)]))
    lines.append("\n**Errors** -- estimate minus the trial's true τ (the true τ themselves vary from trial to "
                 "trial with the set-up: their SD is given), and the mean distance of the localized feature from "
                 "the true one on the surface\n")
    head = ["", "surface", "true τ SD [ms]", "error mean [ms]", "error SD [ms]", "mean Hessian SE [ms]",
            "mean pos. err [mm]"]
    body = []
    for k in SURFACES:
        for i in range(K[k]):
            tm, tsd, _ = res[k]["truth_tau"]
            em, esd, _ = res[k]["tau_err"]
            se = res[k]["tau_se"][0]
            pe = res[k]["pos_err"]
            body.append([f"τ{i + 1}", k, ms_(None if tsd is None else tsd[i]), ms_(None if em is None else em[i]),
                         ms_(None if esd is None else esd[i]), ms_(None if se is None else se[i]),
                         "n/a" if pe is None else f"{pe[i] * 1e3:.2f}"])
    lines.append(md_table(head, body))
    lines.append("\n**Impulse errors** -- the true δ (plastic impacts of the simulated robot; mean over the trials) "
                 "and the estimate minus the trial's true δ, rad/s\n")
    head = ["", "surface", "true δ mean", "error mean", "error SD"]
    body = []
    for k in SURFACES:
        tm, _, _ = res[k]["truth_delta"]
        em, esd, _ = res[k]["delta_err"]
        for i in range(K[k]):
            for j in range(2):
                body.append([f"δ{i + 1},{j + 1}", k]
                            + ["n/a" if v is None else f"{v[i, j]:.3f}" for v in (tm, em, esd)])
    lines.append(md_table(head, body))

    def js(v):
        return None if v is None else np.asarray(v).tolist()

    write_outputs(out, "repeat", "\n".join(lines), {
        k: {"n_converged": res[k]["n"][0], "n": res[k]["n"][1],
            **{f"{key}_{w}": js(res[k][key][j])
               for key in ("tau", "delta", "tau_err", "truth_tau", "delta_err", "truth_delta")
               for j, w in ((0, "mean"), (1, "sd"))}, "position_error_mean": js(res[k]["pos_err"])}
        for k in SURFACES})


# ------------------------------------------------------------------------------------------------------------
# Study 3: partial kinematics (Fig. 13)
# ------------------------------------------------------------------------------------------------------------


def tip_path(robot, X) -> list:
    return (robot.tip_positions(np.asarray(X)[:, :robot.nv])[:, [0, 2]]).tolist()


def partial_jobs(n: int, out: Path):
    path = ledge_scenario(PARTIAL_ANGLE, out)

    def job(k):
        def run():
            seed = 300000 + k
            sc = featloc.load_scenario(path)
            trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=NOISE, seed=seed)
            tau0 = guess(truth.tau, np.random.default_rng([seed, 3]))
            row = {}
            base = estimator(sc, measured_joints=(sc.robot.joint_names[0],))  # the shoulder
            for name, est in (("all", estimator(sc)), ("base", base)):
                r, res = fit(est, trace, truth, tau0)
                if k == 0:  # the paths of the first trial for the figure
                    r["tip_fit"] = tip_path(sc.robot, res.trajectory.states(trace.t))
                row[name] = r
            if k == 0:
                row["tip_measured"] = tip_path(sc.robot, sc.robot.measured_to_model(trace.q))
            row["converged"] = row["all"]["converged"] and row["base"]["converged"]
            return row
        return run

    return [(f"t{k:02d}", job(k)) for k in range(n)]


def partial_summary(rows: list[dict], out: Path) -> None:
    import matplotlib.pyplot as plt

    body, summ = [], {}
    for name, label in (("all", "all joints"), ("base", "base joint only")):
        sel = [{**r[name], "trial": r["trial"]} for r in rows if name in r]
        bias, sd, n_ok = stats(sel, "tau", "truth_tau")
        se, _ = mean_se(sel)
        ok = [r for r in sel if r.get("converged")]
        rms = np.sqrt(np.mean([(np.subtract(r["tau"], r["truth_tau"])) ** 2 for r in ok], axis=0)) if ok else None
        pe = np.mean([position_errors(r) for r in ok], axis=0) if ok else None
        med = median_abs_error(sel)
        summ[name] = {"n_converged": n_ok, "n": len(sel), "bias": None if bias is None else bias.tolist(),
                      "median_abs_error": None if med is None else med.tolist(),
                      "sd": None if sd is None else sd.tolist(), "rms": None if rms is None else rms.tolist(),
                      "position_error_mean": None if pe is None else pe.tolist()}
        for k in range(2):
            body.append([label, f"τ{k + 1}", f"{n_ok}/{len(sel)}", ms_(None if bias is None else bias[k]),
                         ms_(None if sd is None else sd[k]), ms_(None if rms is None else rms[k]),
                         ms_(None if med is None else med[k]), ms_(None if se is None else se[k]),
                         "n/a" if pe is None else f"{pe[k] * 1e3:.2f}"])
    lines = [f"### Partial kinematics (Fig. 13): {PARTIAL_ANGLE} deg ledge on the Omni, σ = {NOISE} rad\n",
             md_table(["measured", "", "converged", "bias [ms]", "SD [ms]", "RMS error [ms]", "median abs. error [ms]",
                       "Hessian SE [ms]", "mean pos. err [mm]"], body)]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [1.6, 1]})
    first = next((r for r in rows if r["trial"] == "t00" and "tip_measured" in r), None)
    if first is not None:
        m = np.array(first["tip_measured"]) * 1e3
        ax1.plot(m[:, 0], m[:, 1], color="0.6", lw=1, label="measured (noisy joints, FK)")
        ax1.plot(*(np.array(first["all"]["tip_fit"]) * 1e3).T, "--", color="C0", lw=1.4, label="fit, all joints")
        ax1.plot(*(np.array(first["base"]["tip_fit"]) * 1e3).T, color="k", lw=1.2, label="fit, base joint only")
        tp = np.array(first["all"]["truth_positions"]) * 1e3
        surface = np.vstack(([m[:, 0].min(), tp[0, 1]], tp, [m[:, 0].max(), tp[-1, 1]]))
        ax1.plot(surface[:, 0], surface[:, 1], color="0.3", lw=0.8, label="true surface")
        ax1.plot(tp[:, 0], tp[:, 1], "kx", ms=8, label="true corners")
        for name, mk, c in (("all", "o", "C0"), ("base", "s", "k")):
            p = np.array(first[name]["positions"]) * 1e3
            ax1.plot(p[:, 0], p[:, 1], mk, mfc="none", color=c, ms=8,
                     label=f"corners, {'all joints' if name == 'all' else 'base joint'} fit")
        ax1.set_xlabel("x [mm]")
        ax1.set_ylabel("z [mm]")
        ax1.set_aspect("equal", adjustable="datalim")
        ax1.grid(alpha=0.3)
        ax1.legend(fontsize=8, loc="upper left")
        ax1.set_title(f"trial 0: tip-centre paths ({ms.OMNI.tip_radius * 1e3:g} mm above the surface) and corners",
                      fontsize=10)
    for j, (name, c) in enumerate((("all", "C0"), ("base", "k"))):
        ok = [r[name] for r in rows if name in r and r[name].get("converged")]
        if not ok:
            continue
        err = np.array([np.subtract(r["tau"], r["truth_tau"]) for r in ok]) * 1e3
        for k in range(2):
            x = 2 * k + j * 0.7 + np.random.default_rng(k).uniform(-0.12, 0.12, len(err))
            ax2.plot(x, err[:, k], "o", color=c, ms=4, alpha=0.7,
                     label=("all joints" if name == "all" else "base joint only") if k == 0 else None)
            ax2.errorbar(2 * k + j * 0.7 + 0.3, err[:, k].mean(), yerr=err[:, k].std(ddof=1) if len(err) > 1 else 0,
                         fmt="_", color=c, ms=12, capsize=4)
    ax2.axhline(0, color="k", lw=0.8)
    ax2.set_xticks([0.35, 2.35], ["τ1", "τ2"])
    ax2.set_ylabel("τ error [ms] (mean ± SD at right)")
    ax2.grid(alpha=0.3, axis="y")
    ax2.legend(fontsize=8)
    ax2.set_title(f"impulse-time errors, {len(rows)} trials", fontsize=10)
    fig.tight_layout()
    save_fig(fig, out / "figures" / "omni_fig13_partial.png")
    write_outputs(out, "partial", "\n".join(lines), summ)


# ------------------------------------------------------------------------------------------------------------
# Study 4: model uncertainty (Section IV-A)
# ------------------------------------------------------------------------------------------------------------


def model_cases() -> list[tuple[str, float]]:
    return [("nominal", 1.0)] + [(g, f) for g in MODEL_GROUPS for f in MODEL_FACTORS]


def wrong_model(sc, group: str, f: float):
    """The estimator's scenario with its model off by the factor ``f``: link inertias, joint damping or controller
    gains (kp and kd)."""
    if group == "nominal":
        return sc
    robot = scaled_robot(sc.robot, inertia=f if group == "inertia" else 1.0, damping=f if group == "damping" else 1.0)
    ctrl = sc.controller
    if group == "gains":
        ctrl = dataclasses.replace(ctrl, kp=ctrl.kp * f, kd=ctrl.kd * f)
    return sc.replace(robot=robot, controller=ctrl)


def model_jobs(n: int, out: Path):
    cache: dict = {}

    def data(k):
        if k not in cache:
            cache.clear()
            sc = featloc.load_scenario(scenario_path("ledge", "omni"))
            seed = 400000 + k
            trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=NOISE, seed=seed)
            cache[k] = (sc, trace, truth, guess(truth.tau, np.random.default_rng([seed, 4])))
        return cache[k]

    def job(group, f, k):
        def run():
            sc, trace, truth, tau0 = data(k)
            row, _ = fit(estimator(wrong_model(sc, group, f)), trace, truth, tau0)
            return {**row, "group": group, "factor": f}
        return run

    return [(f"{g}_{f:.2f}_t{k:02d}", job(g, f, k)) for k in range(n) for g, f in model_cases()]


def model_summary(rows: list[dict], out: Path) -> None:
    import matplotlib.pyplot as plt

    body, summ = [], {}
    nominal = [r for r in rows if r.get("group") == "nominal" or r["trial"].startswith("nominal_")]
    for g, f in model_cases():
        sel = [r for r in rows if r["trial"].startswith(f"{g}_{f:.2f}_")]
        bias, sd, n_ok = stats(sel, "tau", "truth_tau")
        ok = [r for r in sel if r.get("converged")]
        rms = np.sqrt(np.mean([np.subtract(r["tau"], r["truth_tau"]) ** 2 for r in ok], axis=0)) if ok else None
        pe = np.mean([position_errors(r) for r in ok], axis=0) if ok else None
        # the change against the nominal estimator on the same traces (common random numbers)
        nom = {r["trial"].split("_t")[-1]: r for r in nominal if r.get("converged")}
        shift = [np.subtract(r["tau"], nom[r["trial"].split("_t")[-1]]["tau"]) for r in ok
                 if r["trial"].split("_t")[-1] in nom]
        shift_sd = np.std(shift, axis=0, ddof=1) if len(shift) > 1 else None
        shift = np.mean(shift, axis=0) if shift else None
        pct = f"{(f - 1) * 100:+.0f} %" if g != "nominal" else "0"
        summ[f"{g} {pct}"] = {"group": g, "factor": f, "n_converged": n_ok, "n": len(sel),
                              **{k: None if v is None else np.asarray(v).tolist() for k, v in
                                 (("bias", bias), ("sd", sd), ("rms", rms), ("position_error_mean", pe),
                                  ("shift_vs_nominal", shift), ("shift_vs_nominal_sd", shift_sd))}}
        body.append([g, pct, f"{n_ok}/{len(sel)}"]
                    + [ms_(None if bias is None else bias[k]) for k in range(2)]
                    + [ms_(None if sd is None else sd[k]) for k in range(2)]
                    + [ms_(None if shift is None else shift[k]) for k in range(2)]
                    + ["n/a" if pe is None else f"{pe[k] * 1e3:.2f}" for k in range(2)])
    head = ["estimator model", "off by", "converged", "τ1 bias [ms]", "τ2 bias [ms]", "τ1 SD [ms]", "τ2 SD [ms]",
            "τ1 shift vs nominal [ms]", "τ2 shift vs nominal [ms]", "corner 1 pos. err [mm]", "corner 2 pos. err [mm]"]
    lines = [f"### Model uncertainty (Section IV-A): nominal ledge on the Omni (30 deg), σ = {NOISE} rad, the "
             "estimator's model off\n", md_table(head, body)]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for gi, g in enumerate(MODEL_GROUPS):
        pts = [(0.0, summ["nominal 0"])] + [((f - 1) * 100, summ[f"{g} {(f - 1) * 100:+.0f} %"])
                                            for f in MODEL_FACTORS]
        pts.sort(key=lambda p: p[0])
        x = np.array([p[0] for p in pts]) + 0.6 * (gi - 1)
        for k in range(2):
            b = np.array([np.nan if p[1]["shift_vs_nominal"] is None else p[1]["shift_vs_nominal"][k]
                          for p in pts]) * 1e3
            s = np.array([0.0 if p[1]["shift_vs_nominal_sd"] is None else p[1]["shift_vs_nominal_sd"][k]
                          for p in pts]) * 1e3
            axes[k].errorbar(x, b, yerr=s, fmt="o-", ms=4, lw=1.2, capsize=3, color=f"C{gi}", label=g)
        pe = np.array([np.nan if p[1]["position_error_mean"] is None else np.mean(p[1]["position_error_mean"])
                       for p in pts]) * 1e3
        axes[2].plot(x, pe, "o-", ms=4, lw=1.2, color=f"C{gi}", label=g)
    for k in range(2):
        axes[k].axhline(0, color="k", lw=0.8)
        axes[k].set_ylabel(f"τ{k + 1} shift vs nominal model [ms]")
    axes[2].set_ylabel("mean corner position error [mm]")
    axes[2].set_ylim(bottom=0)
    for ax in axes:
        ax.set_xlabel("estimator's model parameter error [%]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, title="parameters off", title_fontsize=8)
    fig.suptitle("a wrong estimator model: change of the τ estimates against the nominal model on the same traces "
                 "(mean ± SD over the trials), and the corner position error", fontsize=10)
    fig.tight_layout()
    save_fig(fig, out / "figures" / "omni_model_uncertainty.png")
    write_outputs(out, "model", "\n".join(lines), summ)


# ------------------------------------------------------------------------------------------------------------
# Main
# ------------------------------------------------------------------------------------------------------------

JOBS = {"slope": slope_jobs, "repeat": repeat_jobs, "partial": partial_jobs, "model": model_jobs}
SUMMARIES = {"slope": slope_summary, "repeat": repeat_summary, "partial": partial_summary, "model": model_summary}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("studies", nargs="*", metavar="study",
                    help=f"any of {', '.join(STUDIES)} (default all, in the order repeat partial model slope)")
    ap.add_argument("--trials", type=int, default=None,
                    help="trials per case instead of the defaults " + ", ".join(f"{k} {v}" for k, v in
                                                                                 DEFAULT_TRIALS.items()))
    ap.add_argument("--out", default="omni-studies", help="output folder (default omni-studies/)")
    ap.add_argument("--summary-only", action="store_true", help="tables and figures from the trials done so far")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args()
    studies = args.studies or ["repeat", "partial", "model", "slope"]
    unknown = [s for s in studies if s not in STUDIES]
    if unknown:
        ap.error(f"unknown study {unknown[0]!r}; choose from {', '.join(STUDIES)}")
    out = Path(args.out)
    for study in studies:
        n = args.trials if args.trials is not None else DEFAULT_TRIALS[study]
        jobs = JOBS[study](n, out)
        if args.summary_only:
            rows = load_done(study, [stem for stem, _ in jobs], out)
        else:
            rows = run_trials(study, jobs, out, args.quiet)
        failed = [r for r in rows if not r.get("converged")]
        print(f"{study}: {len(rows)} of {len(jobs)} trials done, {len(failed)} not converged"
              + (f" ({', '.join(sorted({str(r.get('reason')) for r in failed}))})" if failed else ""))
        if rows:
            SUMMARIES[study](rows, out)
    print(f"wrote {out}/ (*.md tables, figures/, <study>/summary.json, <study>/trials/)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
