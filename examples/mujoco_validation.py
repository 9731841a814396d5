"""Validate featloc against MuJoCo: the surface scenarios simulated by an independent physics engine.

For each surface (ledge, bump, hole, friction) and robot (finger3r, omni) the scenario's robot, surface, tip
sphere, PD controller and desired path are simulated in MuJoCo (``featloc.simulation.mujoco``: soft contact,
Coulomb cone, 0.1 ms steps), the joint angles are sampled at 1 kHz (optionally with seeded Gaussian noise), and
featloc detects and localizes the features with its rigid hybrid model (``featloc.detect``: detection, the
cost-scored first guess, localization, the next start when that fit fails; ``--convex`` sets how convex corners
are modelled, default ``auto``).  The table gives, per feature, the time error against MuJoCo's ground truth
(the tip centre crossing the corner's bisector line) and the distance of the reported surface point from the
corner of MuJoCo's surface.  See ``docs/mujoco.md``.

    python examples/mujoco_validation.py [--noise 0.002] [--seed 1] [--cases ledge_finger3r ...] [--out DIR]
                                         [--convex auto]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOCALIZE, ROBOTS, scenario_path  # noqa: E402

import featloc  # noqa: E402
from featloc.io.atomic import atomic_write_text, to_json
from featloc.model.scenario import CONVEX_MODELS, MeasurementSpec
from featloc.simulation.mujoco import ContactParams, simulate_mujoco

KINDS = ("ledge", "bump", "hole", "friction")
CASES = tuple(f"{k}_{r}" for r in ROBOTS for k in KINDS)


def _errors(res, truth) -> list[dict]:
    out = []
    for k, f in enumerate(res.features):
        tt = float(truth.tau[k]) if k < truth.tau.size else float("nan")
        tp = truth.positions[k] if k < len(truth.positions) else np.full(2, np.nan)
        out.append({"k": k + 1, "from": f.from_mode, "to": f.to_mode, "tau": float(f.time),
                    "tau_std_ms": f.time_std * 1e3, "true_tau": tt, "tau_err_ms": (f.time - tt) * 1e3,
                    "position": f.position.tolist(), "true_position": np.asarray(tp).tolist(),
                    "pos_err_mm": float(np.linalg.norm(f.position - tp) * 1e3)})
    return out


def run_case(kind: str, robot: str, *, noise: float = 0.0, seed: int = 1, contact: ContactParams | None = None,
             from_truth: bool = True, convex: str = "auto") -> dict:
    """MuJoCo trace -> featloc detection + localization for one scenario; returns the case's table as a dict.

    Per feature: estimated and true time (s), time error (ms), estimated and true surface point (m), position
    error (mm), the standard error featloc reports, and featloc's own (plastic-impact) simulation time of the
    scenario for comparison (how differently the two engines move the tip).  With ``from_truth``, localization
    is also started from MuJoCo's true times + 5 ms (``"from_truth"``): this separates a bias of featloc's
    model on MuJoCo's physics from a wrong first guess of detection.  ``convex``: how featloc models a convex
    corner (``featloc.localize``'s option; MuJoCo's round tip rolls over it or flies off it).
    """
    sc = featloc.load_scenario(scenario_path(kind, robot))
    return run_scenario(sc, kind, robot, noise=noise, seed=seed, contact=contact, from_truth=from_truth,
                        convex=convex)


def run_scenario(sc, kind: str, robot: str, *, noise: float = 0.0, seed: int = 1,
                 contact: ContactParams | None = None, from_truth: bool = True, keep_run: bool = False,
                 convex: str = "auto") -> dict:
    """:func:`run_case` for a loaded scenario ``sc`` (e.g. a variant of a surface scenario); with ``keep_run``
    the :class:`featloc.simulation.mujoco.MujocoRun` is returned too, as ``"run"`` (not JSON)."""
    start = time.perf_counter()
    run = simulate_mujoco(sc, contact=contact, noise=noise, seed=seed)
    sim_s = time.perf_counter() - start
    if noise > 0:  # as the surface examples do: noisy traces are smoothed
        sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    from featloc.detection.detector import detect

    det = detect(sc, run.trace, localize_options={**LOCALIZE, "convex": convex})
    res, tau0, origin = det.localization, det.start_tau0, det.start
    truth = run.truth
    features = _errors(res, truth)
    for k, f in enumerate(features):
        f["featloc_sim_tau"] = float(sc.simulation.tau[k]) if k < len(sc.simulation.tau) else float("nan")
    extra = {}
    if from_truth and np.all(np.isfinite(truth.tau)):
        res_t = featloc.localize(sc, run.trace, truth.tau + 0.005, sequence=sc.sequence, convex=convex, **LOCALIZE)
        extra = {"from_truth": {"converged": bool(res_t.converged), "reason": res_t.reason,
                                "iterations": int(res_t.iterations), "features": _errors(res_t, truth)}}
    return {"case": f"{kind}_{robot}", "kind": kind, "robot": robot, "noise": noise, "seed": seed,
            "convex_model": convex, "sequence": list(det.sequence), "fitted_sequence": list(res.sequence),
            "tau0": np.asarray(tau0).tolist(), "first_guess": origin,
            "converged": bool(res.converged), "reason": res.reason, "iterations": int(res.iterations),
            "cost": float(res.cost), "grad_norm": float(res.grad_norm),
            "mujoco": run.diagnostics(), "truth": truth.to_dict(), "features": features,
            "simulate_s": sim_s, **extra, "elapsed_s": time.perf_counter() - start,
            **({"run": run} if keep_run else {})}


def format_case(case: dict) -> str:
    """The text table of one case."""
    d = case["mujoco"]
    status = "converged" if case["converged"] else f"NOT converged ({case['reason']})"
    lines = [f"{case['case']}: {status}, {case['iterations']} it, {case['elapsed_s']:.1f} s; MuJoCo: max "
             f"penetration {d['max_penetration_mm']:.4f} mm, normal force {d['min_normal_force_N']:.2f}-"
             f"{d['max_normal_force_N']:.2f} N, lift-off up to {d['max_separation_mm']:.3f} mm, "
             f"{d['separated_ms']:.1f} ms off by > 0.01 mm",
             f"{'k':>2} {'from->to':>14} {'tau [s]':>8} {'true':>8} {'err[ms]':>8} {'+-[ms]':>7} "
             f"{'featloc-sim':>11} {'x [mm]':>8} {'z [mm]':>8} {'err[mm]':>8} | from truth+5ms: "
             f"{'err[ms]':>8} {'err[mm]':>8}"]
    ft = case.get("from_truth", {}).get("features", [])
    for i, f in enumerate(case["features"]):
        g = ft[i] if i < len(ft) else {"tau_err_ms": float("nan"), "pos_err_mm": float("nan")}
        lines.append(f"{f['k']:>2} {f['from'] + '->' + f['to']:>14} {f['tau']:8.4f} {f['true_tau']:8.4f} "
                     f"{f['tau_err_ms']:8.2f} {f['tau_std_ms']:7.2f} {f['featloc_sim_tau']:11.4f} "
                     f"{f['position'][0] * 1e3:8.2f} {f['position'][1] * 1e3:8.2f} {f['pos_err_mm']:8.3f} | "
                     f"{'':15}{g['tau_err_ms']:8.2f} {g['pos_err_mm']:8.3f}")
    if "from_truth" in case:
        t = case["from_truth"]
        lines.append(f"   from truth+5ms: {'converged' if t['converged'] else 'NOT converged (' + t['reason'] + ')'}"
                     f", {t['iterations']} it")
    return "\n".join(lines)


def convex_model(case: dict) -> str:
    """The convex-corner model a case's fit used: ``chamfer`` or ``flight`` (from its fitted sequence), else
    ``kink``."""
    kinds = {name.split(":", 1)[0] for name in case.get("fitted_sequence", []) if ":" in name}
    return "+".join(sorted(kinds)) or "kink"


def summary_table(cases: list[dict]) -> str:
    """One line per feature over all cases (Markdown), as in ``docs/mujoco.md``."""
    rows = ["| case | convex model | feature | τ error [ms] | ± [ms] | position error [mm] | converged | from "
            "truth + 5 ms: τ error [ms] | position error [mm] | converged |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        t = c.get("from_truth", {"features": [], "converged": False})
        for i, f in enumerate(c["features"]):
            g = t["features"][i] if i < len(t["features"]) else {"tau_err_ms": float("nan"), "pos_err_mm": float("nan")}
            rows.append(f"| {c['case']} | {convex_model(c)} | {f['k']}: {f['from']}→{f['to']} | "
                        f"{f['tau_err_ms']:+.2f} | {f['tau_std_ms']:.2f} | {f['pos_err_mm']:.3f} | "
                        f"{'yes' if c['converged'] else 'no'} | "
                        f"{g['tau_err_ms']:+.2f} | {g['pos_err_mm']:.3f} | {'yes' if t['converged'] else 'no'} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--noise", type=float, default=0.0, help="joint-angle noise sigma, rad (default 0: none)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=CASES, metavar="KIND_ROBOT",
                    help=f"subset of {' '.join(CASES)}")
    ap.add_argument("--out", default="mujoco-validation", help="folder for results.json")
    ap.add_argument("--convex", default="auto", choices=CONVEX_MODELS,
                    help="featloc's model of a convex corner (default auto: the kink, or a chamfer or a flight per "
                         "corner, by BIC; kink: the paper's)")
    ap.add_argument("--no-from-truth", action="store_true",
                    help="skip the second localization from the true times + 5 ms (about halves the run time)")
    args = ap.parse_args(argv)
    start = time.perf_counter()
    cases = []
    for name in args.cases:
        kind, robot = name.split("_", 1)
        case = run_case(kind, robot, noise=args.noise, seed=args.seed, from_truth=not args.no_from_truth,
                        convex=args.convex)
        cases.append(case)
        print(format_case(case), flush=True)
        print()
    print(summary_table(cases))
    out = Path(args.out)
    doc = {"noise": args.noise, "seed": args.seed, "convex": args.convex, "contact": ContactParams().__dict__,
           "cases": cases,
           "elapsed_s": time.perf_counter() - start}
    atomic_write_text(out / "results.json", to_json(doc))
    print(f"wrote {out / 'results.json'} in {time.perf_counter() - start:.1f} s")
    return 0 if all(c["converged"] for c in cases) else 1


if __name__ == "__main__":
    raise SystemExit(main())
