"""Model-mismatch accuracy benchmark: featloc's methods on MuJoCo traces it was not built from.

    python -m benchmarks.mismatch.generate --n 60 --seed 0          # the traces (benchmarks/mismatch/out/)
    python benchmarks/accuracy.py [--quick] [--methods pipeline geometric] [--workers 1] [--n 60] [--seed 0]

Each trace directory (``benchmarks/mismatch/generate.py``) holds what a user brings: ``robot.urdf``,
``trace.csv``, ``qd.csv``, ``scenario.toml``, and the MuJoCo ``truth.json``.  For every trace and method this
script localizes the features with the scenario's sequence, and detects them with no sequence given, and prints,
by surface type and noise level, the median and 95th percentile of |tau error| (ms) and of the position error
(mm, the distance between the estimated and the true corner in x-z), the detection accuracy (the right number
and types of features, with no sequence given; a type is the mode's angle and friction, so ``top`` and
``flat`` are the same type), and the time per trace.  Estimated and true features are matched by order when
the counts agree; otherwise the trace is a detection failure, counted in the table, not hidden.  All
per-trace results go to a JSON file (``--json``).

Methods are a registry (``METHODS``): a function ``(scenario, trace, with_sequence) -> Estimate``.  A method
whose import fails is skipped with a message.  The settings featloc is run with are in ``SETTINGS`` (one place).
Traces missing from ``--traces`` are generated first (seeded, ``--seed``).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: one BLAS thread per worker process

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import multiprocessing as mp  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import tomllib  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.append(str(REPO))  # benchmarks.mismatch; featloc itself comes from the environment
DEFAULT_TRACES = HERE / "mismatch" / "out"

# The settings featloc runs with, in one place (defaults of featloc may change; these are explicit).
SETTINGS = {
    # [measurement] smoothing_sigma on traces with noise > 0 and on noise-free ones: featloc's default "auto"
    # (None keeps what the user's scenario says: 5 samples on a noisy sensor)
    "smoothing_sigma_noisy": "auto",
    "smoothing_sigma_clean": "auto",
    "convex": None,  # localize/detect convex-corner model: None = the scenario's [features] convex (default kink)
    "detect_options": {},  # extra keyword arguments of featloc.detection.detect
    "model_order_max_impulses": 4,  # select_model_order's largest K (only with --methods model-order)
    "window_options": {},  # keyword arguments of featloc.estimation.windows.localize_windows (its defaults)
    "geometric_options": {},  # keyword arguments of featloc.detection.geometric.fit_geometry (its defaults: its own
    #                           smoothing "auto", the scenario's mode angles, BIC penalty)
    # what-ifs, off by default: MuJoCo's true values instead of what the user wrote ("friction": each mode's
    # coefficient, "angles": each face's angle), and [contact] friction_smoothing (m/s; None: featloc's default)
    "true_parameters": [],
    "friction_smoothing": None,
    "tip_radius_std": None,  # what-if: [robot] tip_radius_std (m) of every scenario; None: the scenario's (none)
    "penetration_std": None,  # what-if: [contact] penetration_std (m) of every scenario; None: the scenario's (none)
}
QUICK = 12  # traces of --quick: the first 12 (every surface type and noise level; generate.design)


# --------------------------------------------------------------------------------------------------------
# Scenarios as the user wrote them, with the benchmark's settings
# --------------------------------------------------------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _dump_toml(doc: dict) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for k, v in doc.items():
        if isinstance(v, dict):
            subtables = {s: x for s, x in v.items() if isinstance(x, dict) and k == "modes"}
            if subtables:
                for s, x in subtables.items():
                    lines.append(f"\n[{k}.{s}]")
                    lines.extend(f"{a} = {_toml_value(b)}" for a, b in x.items())
                continue
            lines.append(f"\n[{k}]")
            lines.extend(f"{a} = {_toml_value(b)}" for a, b in v.items())
    return "\n".join(lines) + "\n"


def load_case(trace_dir: Path, with_sequence: bool):
    """(scenario, trace, truth) of a trace directory: the user's scenario.toml with the benchmark's SETTINGS
    (and without its sequence when ``with_sequence`` is false), loaded through ``featloc.load_scenario``."""
    import featloc

    truth = json.loads((trace_dir / "truth.json").read_text())
    doc = tomllib.loads((trace_dir / "scenario.toml").read_text())
    doc["robot"]["urdf"] = str((trace_dir / doc["robot"]["urdf"]).resolve())
    doc["controller"]["desired"] = str((trace_dir / doc["controller"]["desired"]).resolve())
    smoothing = SETTINGS["smoothing_sigma_noisy"] if truth["noise_rad"] > 0 else SETTINGS["smoothing_sigma_clean"]
    if smoothing is not None:
        doc.setdefault("measurement", {})["smoothing_sigma"] = smoothing
    if not with_sequence:
        doc["features"].pop("sequence", None)
    realized = truth.get("diagnostics", {}).get("friction_ratio") or [None] * len(truth["sequence"])
    for name, mu, angle, ratio in zip(truth["sequence"], truth["friction"], truth["angles_deg"], realized,
                                      strict=True):
        if "friction" in SETTINGS["true_parameters"]:
            doc["modes"][name]["friction"] = float(mu)
        if "realized-friction" in SETTINGS["true_parameters"] and ratio is not None:
            # MuJoCo's own |F_t| / F_n on that side of a friction boundary: soft friction creeps below the cone
            doc["modes"][name]["friction"] = float(ratio)
        if "angles" in SETTINGS["true_parameters"]:
            doc["modes"][name]["angle_deg"] = float(angle)
    if "radius" in SETTINGS["true_parameters"]:  # the sphere MuJoCo simulated, not the user's 0.5 mm reading
        doc["robot"]["tip_radius"] = float(truth["tip_radius"])
    if SETTINGS["tip_radius_std"] is not None:
        doc["robot"]["tip_radius_std"] = float(SETTINGS["tip_radius_std"])
    if SETTINGS["friction_smoothing"] is not None:
        doc.setdefault("contact", {})["friction_smoothing"] = float(SETTINGS["friction_smoothing"])
    if SETTINGS["penetration_std"] is not None:
        doc.setdefault("contact", {})["penetration_std"] = float(SETTINGS["penetration_std"])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(_dump_toml(doc))
        scenario = featloc.load_scenario(path)
    trace = featloc.read_trace(trace_dir / "trace.csv")
    return scenario, trace, truth


# --------------------------------------------------------------------------------------------------------
# Methods
# --------------------------------------------------------------------------------------------------------


@dataclass
class Estimate:
    sequence: tuple[str, ...]
    tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tau_std: np.ndarray | None = None
    converged: bool | None = None
    position_std: np.ndarray | None = None  # (K, 2) m, x and z
    note: str = ""
    extra: dict = field(default_factory=dict)  # recorded as is: what a method's stages gave on their own


def _pipeline(scenario, trace, with_sequence: bool) -> Estimate:
    from featloc.detection import detect

    opts = dict(SETTINGS["detect_options"])
    loc_opts = {} if SETTINGS["convex"] is None else {"convex": SETTINGS["convex"]}
    if not with_sequence:
        res = detect(scenario, trace, localize_result=False, **opts)
        # the detection's own times (scored when the sequence is right): the geometric corners, the friction
        # selection's fit, or the relaxation's first guess
        tau = res.start_tau0 if res.start_tau0 is not None else res.tau0
        return Estimate(tuple(res.sequence), np.asarray(tau, float), note=f"{res.method}: start {res.start}")
    res = detect(scenario, trace, localize_options=loc_opts, **opts)
    loc = res.localization
    feats = list(loc.features)
    extra = {"model_tau": np.asarray(loc.tau, float).tolist(), "model_tau_std": np.asarray(loc.tau_std, float).tolist()}
    if res.geometry is not None:
        extra.update(geo_tau=np.asarray(res.geometry.tau, float).tolist(),
                     geo_tau_std=np.asarray(res.geometry.tau_std, float).tolist())
    return Estimate(tuple(res.sequence), np.array([f.time for f in feats]),
                    np.array([np.asarray(f.position, float)[:2] for f in feats]).reshape(-1, 2),
                    np.array([f.time_std for f in feats]), bool(loc.converged),
                    np.array([np.asarray(f.position_std, float)[:2] for f in feats]).reshape(-1, 2),
                    note=f"start {res.start}", extra=extra)


def _partial(scenario, trace, with_sequence: bool) -> Estimate:
    """Partial kinematics: only the base joint measured, so the tip path is unknown and geometry is blind;
    ``detect`` then takes the relaxation and the model fit (positions from the model's forward kinematics)."""
    return _pipeline(_blind(scenario), trace, with_sequence)


def _blind(scenario):
    """``scenario`` with only the base joint measured."""
    base = scenario.robot.joint_names[0]
    return scenario.replace(measurement=dataclasses.replace(scenario.measurement, measured_joints=(base,)))


def _windows(scenario, trace, with_sequence: bool) -> Estimate:
    """The geometric stage's sequence and times, then one model fit per feature on its own window
    (featloc.estimation.windows): times and positions from the window fits."""
    from featloc.detection import detect

    if not with_sequence:
        raise NotImplementedError("localization only (detection is the geometric stage's)")
    det = detect(scenario, trace, localize_result=False, method="geometric")
    return _window_fits(scenario, trace, det.tau0, det.sequence)


def _partial_windows(scenario, trace, with_sequence: bool) -> Estimate:
    """Partial kinematics (as ``partial``), then one model fit per feature on its own window from the whole-trace
    fit's times, so that the model's drift over the trace cannot accumulate into them."""
    if not with_sequence:
        raise NotImplementedError("localization only (detection is the partial method's)")
    whole = _partial(scenario, trace, True)
    return _window_fits(_blind(scenario), trace, np.asarray(whole.extra["model_tau"], float), whole.sequence)


def _window_fits(scenario, trace, tau0, sequence) -> Estimate:
    from featloc.estimation.windows import localize_windows

    loc_opts = {} if SETTINGS["convex"] is None else {"convex": SETTINGS["convex"]}
    res = localize_windows(scenario, trace, tau0, sequence=sequence, **loc_opts, **SETTINGS["window_options"])
    pos, pos_std = np.full((res.tau.size, 2), np.nan), np.full((res.tau.size, 2), np.nan)
    for f in res.features:
        pos[f.index], pos_std[f.index] = np.asarray(f.position, float)[:2], np.asarray(f.position_std, float)[:2]
    return Estimate(tuple(res.sequence), np.asarray(res.tau, float), pos, np.asarray(res.tau_std, float),
                    res.converged, pos_std, note=res.reason[:200])


def _model_order(scenario, trace, with_sequence: bool) -> Estimate:
    """Detection only: featloc.detection.select_model_order (every candidate fitted; slow)."""
    from featloc.detection import select_model_order

    if with_sequence:
        raise NotImplementedError("detection only")
    res = select_model_order(scenario, trace, max_impulses=SETTINGS["model_order_max_impulses"])
    return Estimate(tuple(res.choice.sequence), np.asarray(res.choice.tau), converged=bool(res.choice.converged))


def _from_geometric(g) -> Estimate:
    def std(name, shape):
        v = getattr(g, name, None)
        return None if v is None else np.asarray(v, float).reshape(shape)

    return Estimate(tuple(g.sequence), np.asarray(g.tau, float).ravel(),
                    np.asarray(g.positions, float).reshape(-1, 2), std("tau_std", -1),
                    position_std=std("position_std", (-1, 2)))


def _geometric(scenario, trace, with_sequence: bool) -> Estimate:
    from featloc.detection.geometric import fit_geometry

    # its sequence=None means "find the segments" (detection); the scenario's sequence is passed explicitly
    seq = {"sequence": list(scenario.sequence)} if with_sequence else {}
    return _from_geometric(fit_geometry(scenario, trace, **seq, **SETTINGS["geometric_options"]))


def _geometric_standin(scenario, trace, with_sequence: bool) -> Estimate:
    from benchmarks.mismatch.standin import fit_geometry  # benchmark-only stand-in, not featloc code

    return _from_geometric(fit_geometry(scenario, trace))


def _check_geometric() -> None:
    from featloc.detection.geometric import fit_geometry  # noqa: F401


def _check_pipeline() -> None:
    from featloc.detection import detect, select_model_order  # noqa: F401


@dataclass(frozen=True)
class Method:
    name: str
    run: Callable
    check: Callable[[], None]  # raises ImportError when the method is unavailable
    localizes: bool = True  # runs with the scenario's sequence
    detects: bool = True  # runs without a sequence


METHODS: dict[str, Method] = {
    "pipeline": Method("pipeline", _pipeline, _check_pipeline),
    "geometric": Method("geometric", _geometric, _check_geometric),
    "geometric-standin": Method("geometric-standin", _geometric_standin, lambda: None),
    "windows": Method("windows", _windows, _check_pipeline, detects=False),
    "partial": Method("partial", _partial, _check_pipeline),
    "partial-windows": Method("partial-windows", _partial_windows, _check_pipeline, detects=False),
    "model-order": Method("model-order", _model_order, _check_pipeline, localizes=False),
}


# --------------------------------------------------------------------------------------------------------
# Running and scoring
# --------------------------------------------------------------------------------------------------------


def _angle_friction(scenario_modes: dict, name: str) -> tuple[float, float]:
    a, mu = scenario_modes[name]
    return round(float(a), 6), round(float(mu), 6)


def score(est: Estimate, truth: dict, modes: dict, with_sequence: bool) -> dict:
    """Errors of ``est`` against ``truth`` (features matched by order when the counts agree)."""
    K = len(truth["tau"])
    out = {"sequence": list(est.sequence), "note": est.note, "converged": est.converged}
    types = [_angle_friction(modes, s) for s in est.sequence]
    true_types = [_angle_friction(modes, s) for s in truth["sequence"]]
    out["count_ok"] = len(est.sequence) - 1 == K
    out["types_ok"] = types == true_types
    if not with_sequence:
        tau = np.asarray(est.tau, float).ravel()
        if out["types_ok"] and tau.size == K:  # detection's own times, where its sequence is right
            out["det_tau_err_ms"] = ((tau - np.asarray(truth["tau"])) * 1e3).tolist()
        return out
    tau = np.asarray(est.tau, float)
    out["tau"] = tau.tolist()
    out["positions"] = np.asarray(est.positions, float).tolist()
    if est.tau_std is not None:
        out["tau_std"] = np.asarray(est.tau_std, float).tolist()
    if est.position_std is not None:
        out["position_std"] = np.asarray(est.position_std, float).tolist()
    if tau.size != K or np.asarray(est.positions).shape[0] != K:
        out["matched"] = False
        return out
    out["matched"] = True
    out["tau_err_ms"] = ((tau - np.asarray(truth["tau"])) * 1e3).tolist()
    err = (np.asarray(est.positions, float) - np.asarray(truth["positions"], float)) * 1e3
    out["pos_err_mm"] = np.linalg.norm(err, axis=1).tolist()
    out["pos_err_xz_mm"] = err.tolist()
    return out


def run_task(trace_dir: str, method: str, with_sequence: bool) -> dict:
    d = Path(trace_dir)
    rec = {"id": d.name, "method": method, "with_sequence": with_sequence}
    try:
        scenario, trace, truth = load_case(d, with_sequence)
        modes = {k: (math.degrees(m.angle), m.friction) for k, m in scenario.modes.items()}
        rec.update({k: truth[k] for k in ("robot", "surface", "noise_rad", "rate_hz", "description")})
        rec["lifted_ms"] = truth.get("diagnostics", {}).get("lifted_ms")  # the tip off the surface in MuJoCo
        rec["friction_ratio"] = truth.get("diagnostics", {}).get("friction_ratio")  # MuJoCo's |F_t| / F_n
        start = time.perf_counter()
        est = METHODS[method].run(scenario, trace, with_sequence)
        rec["time_s"] = time.perf_counter() - start
        rec.update(score(est, truth, modes, with_sequence))
        rec.update(est.extra)
        rec["true_tau"] = truth["tau"]
    except Exception as exc:  # a failure of the method on this trace is a result, not a crash
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc(limit=6)
        truth = json.loads((d / "truth.json").read_text())
        rec.update({k: truth[k] for k in ("robot", "surface", "noise_rad", "rate_hz", "description")})
    return rec


def _worker(queue, args) -> None:
    queue.put(run_task(*args))


def run_all(tasks: list[tuple[str, str, bool]], workers: int, timeout: float, log) -> list[dict]:
    """Each task in its own process (at most ``workers`` at a time), killed after ``timeout`` s."""
    ctx = mp.get_context("fork")
    pending = list(tasks)
    running: list[tuple] = []
    results = []
    while pending or running:
        while pending and len(running) < workers:
            args = pending.pop(0)
            q = ctx.Queue()
            p = ctx.Process(target=_worker, args=(q, args), daemon=True)
            p.start()
            running.append((p, q, args, time.perf_counter()))
        time.sleep(0.05)
        for item in list(running):
            p, q, args, t0 = item
            rec = None
            if not q.empty():
                rec = q.get()
                p.join()
            elif not p.is_alive():
                p.join()
                rec = {"id": Path(args[0]).name, "method": args[1], "with_sequence": args[2],
                       "error": f"worker exited with code {p.exitcode}"}
            elif time.perf_counter() - t0 > timeout:
                p.terminate()
                p.join()
                rec = {"id": Path(args[0]).name, "method": args[1], "with_sequence": args[2],
                       "error": f"timeout after {timeout:.0f} s", "time_s": timeout}
            if rec is not None:
                if "robot" not in rec:
                    truth = json.loads((Path(args[0]) / "truth.json").read_text())
                    rec.update({k: truth[k] for k in ("robot", "surface", "noise_rad", "rate_hz", "description")})
                running.remove(item)
                results.append(rec)
                log(rec)
    return results


def _pct(values, p) -> float:
    return float(np.percentile(values, p)) if len(values) else float("nan")


def _touched(r: dict) -> bool:
    """A trace with corners whose tip never left the surface (MuJoCo's lift-off at most 1 ms): the corners
    the tip flew over are not in its path."""
    return r["surface"] != "friction" and r.get("lifted_ms") is not None and r["lifted_ms"] <= 1.0


FRICTION_SEEN = 0.1
"""Change of MuJoCo's own friction force ratio |F_t| / F_n across a friction boundary (medians over 5-50 ms
each side, ``truth.json``'s ``diagnostics.friction_ratio``) below which the change is not in the dynamics: a
soft friction law (``solreffriction``) can creep below the cone on both sides, and then no kinematic method
can see the boundary."""


def _friction_seen(r: dict) -> bool:
    """A friction trace whose change is in the dynamics: MuJoCo's force ratio changes by FRICTION_SEEN or more
    (traces generated before the diagnostic existed have none and count as not)."""
    fr = r.get("friction_ratio")
    return (r["surface"] == "friction" and fr is not None and None not in fr
            and abs(fr[1] - fr[0]) >= FRICTION_SEEN)


def table(results: list[dict], method: str) -> str:
    """Markdown table of one method: rows by surface type and noise level, then totals."""
    loc = [r for r in results if r["method"] == method and r["with_sequence"]]
    det = [r for r in results if r["method"] == method and not r["with_sequence"]]
    groups = sorted({(r["surface"], r["noise_rad"]) for r in loc + det})
    rows = ["| surface | noise [rad] | traces | localized | \\|τ err\\| median / p95 [ms] | "
            "position median / p95 [mm] | not converged | detection (no sequence) | "
            "time median: localize / detect [s] | \\|τ err\\| ≤ 2 SE | position in its 95 % ellipse |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]

    def line(label_s, label_n, sel_loc, sel_det):
        ok = [r for r in sel_loc if r.get("matched")]
        tau = np.abs(np.concatenate([r["tau_err_ms"] for r in ok])) if ok else np.zeros(0)
        pos = np.concatenate([r["pos_err_mm"] for r in ok]) if ok else np.zeros(0)
        finite = np.isfinite(tau) & np.isfinite(pos)
        nan_feats = int(np.count_nonzero(~finite))
        tau, pos = tau[finite], pos[finite]
        noconv = sum(1 for r in ok if r.get("converged") is False)
        det_ok = sum(1 for r in sel_det if r.get("count_ok") and r.get("types_ok"))
        t_loc = [r["time_s"] for r in sel_loc if "time_s" in r]
        t_det = [r["time_s"] for r in sel_det if "time_s" in r]
        n = len({r["id"] for r in sel_loc + sel_det})
        errors = sum(1 for r in sel_loc if "error" in r)
        notes = ([f"{nan_feats} feat. NaN"] if nan_feats else []) + ([f"{errors} error/timeout"] if errors else [])
        loc_s = (f"{len(ok)}/{len(sel_loc)}" + (f" ({', '.join(notes)})" if notes else "")) if sel_loc else "–"
        tau_s = f"{np.median(tau):.2f} / {_pct(tau, 95):.2f}" if tau.size else "–"
        pos_s = f"{np.median(pos):.2f} / {_pct(pos, 95):.2f}" if pos.size else "–"
        det_s = f"{det_ok}/{len(sel_det)}" if sel_det else "–"
        t_s = " / ".join(f"{np.median(x):.1f}" if x else "–" for x in (t_loc, t_det))
        conv_s = str(noconv) if any(r.get("converged") is not None for r in ok) else "–"
        zs = [np.abs(r["tau_err_ms"]) / (1e3 * np.asarray(r["tau_std"], float)) for r in ok if "tau_std" in r]
        # a feature with no estimate (NaN) is left out; a zero SE under a nonzero error (inf) is not covered
        z = np.concatenate(zs) if zs else np.zeros(0)
        z = z[~np.isnan(z)]
        cov_s = f"{np.mean(z <= 2.0):.0%}" if z.size else "–"
        # the position's error over its SE per axis, as a squared Mahalanobis distance with the axes independent:
        # within chi2(2 dof, 0.95) = 5.99 for 95 % of Gaussian errors
        m2 = [np.sum((np.asarray(r["pos_err_xz_mm"]) / (1e3 * np.asarray(r["position_std"], float))) ** 2, axis=1)
              for r in ok if "position_std" in r and "pos_err_xz_mm" in r]
        m2 = np.concatenate(m2) if m2 else np.zeros(0)
        m2 = m2[~np.isnan(m2)]
        pcov_s = f"{np.mean(m2 <= 5.991):.0%}" if m2.size else "–"
        rows.append(f"| {label_s} | {label_n} | {n} | {loc_s} | {tau_s} | {pos_s} | {conv_s} | {det_s} | {t_s} | "
                    f"{cov_s} | {pcov_s} |")

    for s, nz in groups:
        line(s, f"{nz:g}", [r for r in loc if (r["surface"], r["noise_rad"]) == (s, nz)],
             [r for r in det if (r["surface"], r["noise_rad"]) == (s, nz)])
    for nz in sorted({g[1] for g in groups}):
        line("**all**", f"{nz:g}", [r for r in loc if r["noise_rad"] == nz], [r for r in det if r["noise_rad"] == nz])
    for s in sorted({g[0] for g in groups}):
        line(s, "all", [r for r in loc if r["surface"] == s], [r for r in det if r["surface"] == s])
    for rb in sorted({r["robot"] for r in loc + det}):
        line(f"robot {rb}", "all", [r for r in loc if r["robot"] == rb], [r for r in det if r["robot"] == rb])

    def target(r):  # issue 15's first target: ledges, bumps and holes at noise <= 0.005 rad
        return r["surface"] != "friction" and r["noise_rad"] <= 0.005

    line("ledges, bumps, holes", "≤ 0.005", [r for r in loc if target(r)], [r for r in det if target(r)])
    line("ledges, bumps, holes, tip never lifted", "≤ 0.005", [r for r in loc if target(r) and _touched(r)],
         [r for r in det if target(r) and _touched(r)])
    line("ledges, bumps, holes, tip never lifted", "all", [r for r in loc if _touched(r)],
         [r for r in det if _touched(r)])
    line(f"friction, ratio change ≥ {FRICTION_SEEN:g} in MuJoCo", "≤ 0.005",
         [r for r in loc if _friction_seen(r) and r["noise_rad"] <= 0.005],
         [r for r in det if _friction_seen(r) and r["noise_rad"] <= 0.005])
    line(f"friction, ratio change ≥ {FRICTION_SEEN:g} in MuJoCo", "all", [r for r in loc if _friction_seen(r)],
         [r for r in det if _friction_seen(r)])
    line("**all**", "all", loc, det)
    return "\n".join(rows)


FRICTION_WINDOW_MS = 10.0
"""Issue 15's friction target: a change found with no sequence given within this many ms of MuJoCo's boundary."""


def friction_detection_table(results: list[dict], method: str = "pipeline") -> str:
    """Friction changes detected with no sequence given: per noise level, the traces whose change is in the
    dynamics (:func:`_friction_seen`) and all of them: the right sequence (both frictions, in order), the right
    sequence within FRICTION_WINDOW_MS, and the median / p95 |τ error| of the right ones."""
    rows = ["| noise [rad] | changes | in the dynamics: right sequence | … and within 10 ms | "
            "\\|τ err\\| median / p95 [ms] | all: right sequence | … and within 10 ms |",
            "|---|---|---|---|---|---|---|"]
    det = [r for r in results if r["method"] == method and not r["with_sequence"] and r["surface"] == "friction"]

    def counts(sel):
        right = [r for r in sel if r.get("count_ok") and r.get("types_ok") and "det_tau_err_ms" in r]
        err = np.abs([r["det_tau_err_ms"][0] for r in right])
        return right, err, int(np.count_nonzero(err <= FRICTION_WINDOW_MS))

    for nz in [*sorted({r["noise_rad"] for r in det}), None]:
        sel = [r for r in det if nz is None or r["noise_rad"] == nz]
        seen = [r for r in sel if _friction_seen(r)]
        right_s, err_s, win_s = counts(seen)
        right_a, _, win_a = counts(sel)
        err_txt = f"{np.median(err_s):.1f} / {_pct(err_s, 95):.1f}" if err_s.size else "–"
        rows.append(f"| {'all' if nz is None else f'{nz:g}'} | {len(sel)} | {len(right_s)}/{len(seen)} | "
                    f"{win_s}/{len(seen)} | {err_txt} | {len(right_a)}/{len(sel)} | {win_a}/{len(sel)} |")
    return "\n".join(rows)


def stage_table(results: list[dict], method: str = "pipeline") -> str:
    """The pipeline's stages per feature on the same features (ledges, bumps and holes, the sequence given):
    the geometric stage's times (the model fit's where a corner is untimed, as ``detect`` falls back), the
    model fit's own, and the times ``detect`` reports (their combination); median / p95 |τ error| in ms."""
    rows = ["| noise [rad] | features | geometric stage | model fit | reported (combined) | reported / geometric |",
            "|---|---|---|---|---|---|"]
    sel = [r for r in results if r["method"] == method and r["with_sequence"] and r.get("matched")
           and r["surface"] != "friction" and "geo_tau" in r and len(r["geo_tau"]) == len(r["true_tau"])]
    for nz in sorted({r["noise_rad"] for r in sel}):
        err: dict[str, list] = {"geometric": [], "model": [], "reported": []}
        for r in (r for r in sel if r["noise_rad"] == nz):
            truth, model = np.asarray(r["true_tau"]), np.asarray(r["model_tau"], float)
            geo = np.asarray(r["geo_tau"], float)
            err["geometric"] += list(np.abs(np.where(np.isfinite(geo), geo, model) - truth) * 1e3)
            err["model"] += list(np.abs(model - truth) * 1e3)
            err["reported"] += list(np.abs(np.asarray(r["tau_err_ms"], float)))
        e = {k: np.asarray(v)[np.isfinite(v)] for k, v in err.items()}
        if not e["geometric"].size:
            continue
        cells = [f"{np.median(v):.2f} / {_pct(v, 95):.1f}" if v.size else "–" for v in e.values()]
        ratio = np.median(e["reported"]) / np.median(e["geometric"]) if np.median(e["geometric"]) > 0 else np.nan
        rows.append(f"| {nz:g} | {e['geometric'].size} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    return "\n".join(rows)


def side_by_side(results: list[dict], methods: list[str]) -> str:
    """Compact markdown table, methods side by side: per noise level, per surface type and the sigma <= 0.005
    target rows; per method: localized, |tau err| median / p95 (ms), position median / p95 (mm), detection."""
    head = "| rows | traces | " + " | ".join(f"{m}: localized | τ med / p95 [ms] | pos med / p95 [mm] | detection"
                                             for m in methods) + " |"
    rows = [head, "|---|---|" + "---|---|---|---|" * len(methods)]

    def cell(sel_loc, sel_det):
        ok = [r for r in sel_loc if r.get("matched")]
        tau = np.abs(np.concatenate([r["tau_err_ms"] for r in ok])) if ok else np.zeros(0)
        pos = np.concatenate([r["pos_err_mm"] for r in ok]) if ok else np.zeros(0)
        fin = np.isfinite(tau) & np.isfinite(pos)
        tau, pos = tau[fin], pos[fin]
        det_ok = sum(1 for r in sel_det if r.get("count_ok") and r.get("types_ok"))
        return [f"{len(ok)}/{len(sel_loc)}" if sel_loc else "–",
                f"{np.median(tau):.2f} / {_pct(tau, 95):.1f}" if tau.size else "–",
                f"{np.median(pos):.2f} / {_pct(pos, 95):.1f}" if pos.size else "–",
                f"{det_ok}/{len(sel_det)}" if sel_det else "–"]

    def line(label, pred):
        sel = [r for r in results if pred(r)]
        n = len({r["id"] for r in sel})
        cells = []
        for m in methods:
            cells += cell([r for r in sel if r["method"] == m and r["with_sequence"]],
                          [r for r in sel if r["method"] == m and not r["with_sequence"]])
        rows.append(f"| {label} | {n} | " + " | ".join(cells) + " |")

    for nz in sorted({r["noise_rad"] for r in results}):
        line(f"noise {nz:g}", lambda r, nz=nz: r["noise_rad"] == nz)
    for sf in sorted({r["surface"] for r in results}):
        line(sf, lambda r, sf=sf: r["surface"] == sf)
    line("ledges, bumps, holes, σ ≤ 0.005", lambda r: r["surface"] != "friction" and r["noise_rad"] <= 0.005)
    line("ledges, bumps, holes, σ ≥ 0.02", lambda r: r["surface"] != "friction" and r["noise_rad"] >= 0.02)
    line("ledges, bumps, holes, tip never lifted (MuJoCo lift-off ≤ 1 ms)", _touched)
    line(f"friction changes in the dynamics (MuJoCo's force ratio changes by ≥ {FRICTION_SEEN:g})", _friction_seen)
    line("**all**", lambda r: True)
    return "\n".join(rows)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", type=Path, default=DEFAULT_TRACES, help="directory of trace folders")
    ap.add_argument("--n", type=int, default=60, help="number of traces (mm000 .. mm{n-1})")
    ap.add_argument("--seed", type=int, default=0, help="generator seed (traces are generated when missing)")
    ap.add_argument("--quick", action="store_true", help=f"the first {QUICK} traces only")
    ap.add_argument("--only", nargs="*", help="trace ids (mm003 ...)")
    ap.add_argument("--methods", nargs="*", default=["pipeline", "geometric"], choices=sorted(METHODS))
    ap.add_argument("--no-detection", action="store_true", help="skip the runs without a sequence")
    ap.add_argument("--no-localization", action="store_true", help="skip the runs with the sequence")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=600.0, help="s per trace and method")
    ap.add_argument("--json", type=Path, default=None, help="per-trace results (default: TRACES/accuracy.json)")
    ap.add_argument("--tables-from", type=Path, nargs="*", help="only print the tables of these result files")
    ap.add_argument("--true-parameters", nargs="*", default=[],
                    choices=["friction", "angles", "realized-friction", "radius"],
                    help="what-if: MuJoCo's true friction coefficients / face angles / tip radius in the scenario, not "
                         "the user's; realized-friction: the |F_t| / F_n MuJoCo's contact gave on each side of a "
                         "friction boundary")
    ap.add_argument("--friction-smoothing", type=float, default=None,
                    help="what-if: [contact] friction_smoothing (m/s) of every scenario")
    ap.add_argument("--tip-radius-std", type=float, default=None,
                    help="what-if: [robot] tip_radius_std in mm for every scenario (the generator's users know the "
                         "radius to 0.5 mm, rounded: 0.5 / sqrt(12) = 0.144 mm)")
    ap.add_argument("--penetration-std", type=float, default=None,
                    help="what-if: [contact] penetration_std in mm for every scenario (how deep the tip may sink "
                         "into each face, independently per face)")
    ap.add_argument("--angle-std", type=float, default=None,
                    help="fit_geometry's angle_std (degrees) in the geometric and pipeline methods")
    args = ap.parse_args(argv)
    SETTINGS["true_parameters"] = list(args.true_parameters)
    SETTINGS["friction_smoothing"] = args.friction_smoothing
    SETTINGS["tip_radius_std"] = None if args.tip_radius_std is None else args.tip_radius_std * 1e-3
    SETTINGS["penetration_std"] = None if args.penetration_std is None else args.penetration_std * 1e-3
    if args.angle_std is not None:
        SETTINGS["geometric_options"] = {**SETTINGS["geometric_options"], "angle_std": args.angle_std}
        SETTINGS["detect_options"] = {**SETTINGS["detect_options"],
                                      "geometry_options": {"angle_std": args.angle_std}}

    if args.tables_from:
        results, methods = [], []
        for path in args.tables_from:
            doc = json.loads(path.read_text())
            results += doc["results"]
            methods += [m for m in doc["methods"] if m not in methods]
        if args.quick or args.only:  # the tables of these traces only
            keep = set(args.only or [f"mm{i:03d}" for i in range(QUICK)])
            results = [r for r in results if r["id"] in keep]
        for name in methods:
            print(f"### {name}\n\n{table(results, name)}\n")
        print(f"### side by side\n\n{side_by_side(results, methods)}\n")
        if "pipeline" in methods:
            print(f"### the pipeline's stages, per feature\n\n{stage_table(results)}\n")
            print(f"### friction changes, no sequence given\n\n{friction_detection_table(results)}\n")
        return
    n = min(args.n, QUICK) if args.quick else args.n
    ids = args.only or [f"mm{i:03d}" for i in range(n)]
    missing = [int(i[2:]) for i in ids if not (args.traces / i / "truth.json").exists()]
    if missing:
        print(f"generating {len(missing)} traces (seed {args.seed}) into {args.traces}", flush=True)
        subprocess.run([sys.executable, "-m", "benchmarks.mismatch.generate", "--out", str(args.traces),
                        "--seed", str(args.seed), "--only", *map(str, missing)], cwd=REPO, check=True)
    for i in ids:
        seed = json.loads((args.traces / i / "truth.json").read_text())["seed"]
        if seed != args.seed:
            sys.exit(f"{args.traces / i} was generated with seed {seed}, not {args.seed}: regenerate or use --traces")

    methods = []
    for name in args.methods:
        try:
            METHODS[name].check()
            methods.append(name)
        except ImportError as exc:
            print(f"SKIPPED method {name!r}: {exc}", flush=True)
    tasks = []  # every localization first, then the detections (a run stopped early has the main metric)
    for with_sequence in (True, False):
        for i in ids:
            for name in methods:
                m = METHODS[name]
                if with_sequence and m.localizes and not args.no_localization:
                    tasks.append((str(args.traces / i), name, True))
                if not with_sequence and m.detects and not args.no_detection:
                    tasks.append((str(args.traces / i), name, False))
    print(f"{len(tasks)} runs: methods {methods}, {len(ids)} traces, {args.workers} worker(s); settings {SETTINGS}",
          flush=True)

    def log(rec):
        what = "localize" if rec["with_sequence"] else "detect"
        if "error" in rec:
            msg = f"ERROR {rec['error']}"
        elif rec["with_sequence"]:
            msg = (f"tau err {np.round(rec.get('tau_err_ms', []), 2).tolist()} ms, pos err "
                   f"{np.round(rec.get('pos_err_mm', []), 2).tolist()} mm, converged {rec.get('converged')}")
        else:
            msg = (f"sequence {rec['sequence']}, right: {bool(rec['count_ok'] and rec['types_ok'])}"
                   + (f", tau err {np.round(rec['det_tau_err_ms'], 2).tolist()} ms" if "det_tau_err_ms" in rec else ""))
        print(f"{rec['id']} {rec.get('robot', '?'):8s} {rec.get('surface', '?'):10s} noise {rec.get('noise_rad', '?')}"
              f" {rec['method']:>17s} {what:8s} {rec.get('time_s', float('nan')):6.1f} s: {msg}", flush=True)

    start = time.perf_counter()
    out = args.json or (args.traces / "accuracy.json")
    done: list[dict] = []

    def save(complete: bool) -> None:  # after every run (atomic), so an interrupted run keeps what it did
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps({"settings": SETTINGS, "seed": args.seed, "ids": ids, "methods": methods,
                                   "complete": complete, "wall_s": time.perf_counter() - start,
                                   "results": done}, indent=1, default=float) + "\n")
        tmp.replace(out)

    def record(rec):
        done.append(rec)
        log(rec)
        save(False)

    results = run_all(tasks, args.workers, args.timeout, record)
    wall = time.perf_counter() - start
    save(True)
    print(f"\n{len(results)} runs in {wall:.0f} s; per-trace results in {out}\n")
    for name in methods:
        print(f"### {name}\n\n{table(results, name)}\n")
    if len(methods) > 1:
        print(f"### side by side\n\n{side_by_side(results, methods)}\n")
    if "pipeline" in methods:
        print(f"### the pipeline's stages, per feature\n\n{stage_table(results)}\n")
        print(f"### friction changes, no sequence given\n\n{friction_detection_table(results)}\n")


if __name__ == "__main__":
    main()
