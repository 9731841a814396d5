"""Monte Carlo study of measurement noise (paper Section III, Fig. 9).

For each noise SD sigma in 0 ... 0.1 rad, ``--trials`` noisy traces of the Section III ledge are smoothed
(sigma_G = 5 samples), splined and localized from tau0 = (0.270, 0.350).  Prints, per sigma: the convergence
count, the bias and SD of each tau estimate, and the mean standard errors predicted by the Hessian formula and by the
sandwich (featloc.estimation.uncertainty: the raw noise propagated through the filter and spline); fits the SD
against sigma with a line through the origin (the paper: linear, unbiased); saves Fig. 9 and a JSON.

    python examples/noise_study.py [--trials 30] [--sigmas 0,0.02,0.04,0.06,0.08,0.1] [--workers 2] [--out noise_study]
                                   [--continuation 15] [--velocity-weight 0] [--tol 1e-6]

Resumable: each trial is saved as ``<out>/trials/<sigma>_<seed>.json`` and skipped when present (the stress
study writes the same files, so the two can share a folder).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import featloc
from featloc.io.atomic import atomic_write_text
from featloc.model.scenario import MeasurementSpec
from featloc.viz.figures import plot_noise_study
from featloc.viz.report import progress

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "ledge_finger3r.toml"


def trial(job):
    """One trial: ``job = (sigma, seed)`` or ``(sigma, seed, options)`` with ``options`` (a dict) holding
    ``continuation`` (smoothing widths fitted first), ``velocity_weight`` (Q on qdot relative to q; 1 is the
    paper's Q = I) and ``tol`` (the |DJ| tolerance)."""
    sigma, seed, *rest = job
    options = dict(rest[0]) if rest else {}
    continuation = tuple(options.get("continuation", ()))
    velocity_weight = float(options.get("velocity_weight", 1.0))
    tol = float(options.get("tol", 1e-5))
    sc = featloc.load_scenario(SCENARIO)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=sigma, seed=seed)
    sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0 if sigma > 0 else 0.0,
                                                velocity_weight=velocity_weight))
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)
    res = featloc.localize(sc, trace, [0.270, 0.350], delta0, continuation=continuation, tol=tol)
    res.sandwich()  # the sandwich SE too, next to the Hessian formula's tau_std
    return {"sigma": sigma, "seed": seed, "converged": res.converged, "reason": res.reason,
            "iterations": res.iterations, "tau": res.tau.tolist(), "tau_std": res.tau_std.tolist(),
            "tau_std_hessian": _listed(res.tau_std_hessian), "tau_std_sandwich": _listed(res.tau_std_sandwich),
            "std_method": res.std_method, "std_note": res.std_note, "sandwich_note": res.sandwich_note,
            "noise_sigma": None if not np.isfinite(res.noise_sigma) else float(res.noise_sigma),
            "truth": truth.tau.tolist(), "elapsed_s": res.elapsed_s, "options": {
                "continuation": list(continuation), "velocity_weight": velocity_weight, "tol": tol}}


def _listed(a) -> list | None:
    return None if a is None else [float(v) if np.isfinite(v) else None for v in np.asarray(a, float)]


def _se(rows: list[dict], key: str) -> np.ndarray:
    """Mean of the per-trial standard errors ``key`` (K,) over ``rows`` (NaN where none is recorded: trials of
    an older version recorded only ``tau_std``, the Hessian's)."""
    vals = [[np.nan if v is None else v for v in r[key]] for r in rows if r.get(key)]
    if not vals:
        return np.full(2, np.nan)
    with np.errstate(all="ignore"):
        return np.nanmean(np.array(vals, float).reshape(-1, 2), axis=0)


def trial_path(out: Path, sigma: float, seed: int) -> Path:
    return out / "trials" / f"{sigma:g}_{seed}.json"


def run_trial(job) -> dict:
    """One trial ``(sigma, seed, out, options)``, saved at once so that an interrupted study resumes where it
    stopped; an exception is recorded as a failed trial (a failure of the study, not hidden)."""
    sigma, seed, out, options = job
    try:
        row = trial((sigma, seed, options))
    except Exception as exc:
        row = {"sigma": sigma, "seed": seed, "converged": False, "reason": f"exception: {exc!r}",
               "exception": True, "tau": [], "tau_std": [], "iterations": 0}
    atomic_write_text(trial_path(Path(out), sigma, seed), json.dumps(row))
    return row


def run_trials(sigmas, trials: int, out: Path, options: dict, workers: int, desc: str, quiet: bool,
               noise_free_once: bool = False) -> list[dict]:
    """Every trial of the study, run or read back: seeds 1000, 1001, ... per sigma (one at sigma 0 when
    ``noise_free_once``: a noise-free trace is the same for every seed).  ``options``: see :func:`trial`."""
    rows, todo = [], []
    for s in sigmas:
        for k in range(1 if noise_free_once and s == 0 else trials):
            path = trial_path(out, s, 1000 + k)
            if path.exists():
                rows.append(json.loads(path.read_text()))
            else:
                todo.append((s, 1000 + k, str(out), options))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows += list(progress(pool.map(run_trial, todo), total=len(todo), desc=desc, quiet=quiet))
    return rows


def study_options(args) -> dict:
    """The trial options from the command line (shared by this study and the stress study)."""
    return {"continuation": [float(w) for w in args.continuation.split(",")] if args.continuation else [],
            "velocity_weight": args.velocity_weight, "tol": args.tol}


def add_study_arguments(ap) -> None:
    ap.add_argument("--continuation", default="",
                    help="smoothing widths (samples, comma-separated) fitted first, coarse to fine (localize's "
                         "continuation); use a fresh --out for each setting")
    ap.add_argument("--velocity-weight", type=float, default=1.0,
                    help="Q on qdot relative to q (default 1: the paper's Q = I; 0: positions only); use a fresh "
                         "--out for each setting")
    ap.add_argument("--tol", type=float, default=1e-5,
                    help="|DJ| tolerance (default 1e-5; positions only make J and DJ smaller: use 1e-6 there)")


def study_parser(description: str, trials: int, sigmas: str, workers: int, out: str) -> argparse.ArgumentParser:
    """The command line of a Monte Carlo study over noise levels (this one and ``stress_study.py``)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--trials", type=int, default=trials)
    ap.add_argument("--sigmas", default=sigmas)
    ap.add_argument("--workers", type=int, default=workers)
    ap.add_argument("--out", default=out)
    add_study_arguments(ap)
    ap.add_argument("--quiet", action="store_true")
    return ap


def main() -> None:
    args = study_parser(__doc__.splitlines()[0], 30, "0,0.02,0.04,0.06,0.08,0.1", 2, "noise_study").parse_args()
    sigmas = [float(s) for s in args.sigmas.split(",")]
    out = Path(args.out)
    rows = run_trials(sigmas, args.trials, out, study_options(args), args.workers, "noise study", args.quiet,
                      noise_free_once=True)
    rows = [r for r in rows if r["sigma"] in sigmas]
    sd_mc, se_h, se_s = [], [], []
    print(f"{'sigma':>6} {'conv':>6} {'iter':>5} | " + " | ".join(
        f"tau{k + 1}: bias [ms]  SD [ms]  SE Hessian  SE sandwich [ms]" for k in range(2)))
    for s in sigmas:
        sel = [r for r in rows if r["sigma"] == s]
        ok = [r for r in sel if r["converged"]]
        tau = np.array([r["tau"] for r in ok]).reshape(-1, 2)
        se = np.array([r["tau_std"] for r in ok]).reshape(-1, 2)
        truth = np.array(sel[0]["truth"])
        bias = tau.mean(axis=0) - truth if len(ok) else np.full(2, np.nan)
        sd = tau.std(axis=0, ddof=1) if len(ok) > 1 else np.zeros(2) if len(ok) == 1 and s == 0 else np.full(2, np.nan)
        sd_mc.append(sd)
        hess = _se(ok, "tau_std_hessian")  # the Hessian formula; older trials: their tau_std
        se_h.append(hess if np.all(np.isfinite(hess)) else
                    np.nanmean(se, axis=0) if len(ok) else np.full(2, np.nan))
        se_s.append(_se(ok, "tau_std_sandwich"))
        it = np.mean([r["iterations"] for r in ok]) if ok else np.nan
        cells = " | ".join(f"{bias[k] * 1e3:14.3f} {sd[k] * 1e3:8.3f} {se_h[-1][k] * 1e3:11.3f} "
                           f"{se_s[-1][k] * 1e3:12.3f}" for k in range(2))
        print(f"{s:6.3f} {len(ok):>3}/{len(sel):<2} {it:5.1f} | {cells}")
    sd_mc, se_h, se_s = np.array(sd_mc), np.array(se_h), np.array(se_s)
    with np.errstate(all="ignore"):
        for name, se in (("Hessian", se_h), ("sandwich", se_s)):
            print(f"SE {name} / SD: " + ", ".join(f"sigma {s_:g}: " + " ".join(f"{v:.2f}" for v in se[i] / sd_mc[i])
                                                  for i, s_ in enumerate(sigmas) if s_ > 0))
    s = np.array(sigmas)
    for k in range(2):
        ok = np.isfinite(sd_mc[:, k])
        slope = float(s[ok] @ sd_mc[ok, k] / (s[ok] @ s[ok]))
        resid = sd_mc[ok, k] - slope * s[ok]
        r2 = 1 - resid @ resid / max(((sd_mc[ok, k] - sd_mc[ok, k].mean()) ** 2).sum(), 1e-300)
        print(f"tau{k + 1}: SD = {slope * 1e3:.3f} ms per rad of noise (line through the origin, R^2 = {r2:.3f})")
    plot_noise_study(s, sd_mc, se_h, out / "fig9_noise_study.png")
    atomic_write_text(out / "noise_study.json", json.dumps({"trials": rows, "sigmas": sigmas,
                                                            "tau_sd": sd_mc.tolist(),
                                                            "tau_se_hessian": se_h.tolist(),
                                                            "tau_se_sandwich": se_s.tolist()}, indent=2))
    print(f"wrote {out}/fig9_noise_study.png and noise_study.json")


if __name__ == "__main__":
    main()
