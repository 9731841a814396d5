"""Model-order study: does BIC pick the right number of features with no hand-tuned threshold?

Simulated 3R-finger traces of the Section III scenario with 0, 1, 2 and 4 corners (the flat and slope modes
alternating: nothing, one step onto the slope, the ledge, a two-step staircase), noise sigma = 0.005 rad
smoothed with sigma_G = 5 samples.  Each trace goes through ``featloc.detection.select_model_order`` on the
scenario *without* its sequence, with candidates of 0 .. ``--max-impulses`` changes (the forward pass stops
after two orders that do not lower the best BIC: ``patience=2``, the default); the study prints the
confusion table (true number of corners against the chosen one) and the fraction right per class, and writes
``model_order_study.json``.

Resumable: each trial is saved as ``<out>/trials/<K>_<seed>.json`` and skipped when present.

    python examples/model_order_study.py [--trials 40] [--max-impulses 5] [--workers 1] [--out model_order_study]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import featloc
from featloc.detection.model_order import select_model_order
from featloc.io.atomic import atomic_write_text
from featloc.model.scenario import MeasurementSpec
from featloc.viz.report import progress

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "ledge_finger3r.toml"
NOISE = 0.005
# true hypotheses: number of corners -> (sequence, impulse times); K = 2 is the scenario's own ledge
TRUTHS = {
    0: (("flat",), ()),
    1: (("flat", "slope"), (0.25,)),
    2: (("flat", "slope", "flat"), (0.247, 0.329)),
    4: (("flat", "slope", "flat", "slope", "flat"), (0.10, 0.16, 0.247, 0.329)),
}


def trial_path(out: Path, K: int, seed: int) -> Path:
    return out / "trials" / f"{K}_{seed}.json"


def run_trial(job) -> dict:
    K, seed, max_impulses, out = job
    sc = featloc.load_scenario(SCENARIO)
    seq, tau = TRUTHS[K]
    trace, _ = featloc.simulate_trace(sc, tau, sequence=seq, noise=NOISE, seed=seed)
    open_sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0)).with_sequence(None)
    try:
        res = select_model_order(open_sc, trace, max_impulses=max_impulses)
        row = {"K": K, "seed": seed, "chosen": res.choice.K, "sequence": list(res.choice.sequence),
               "table": [{"K": c.K, "bic": c.bic, "rss": c.rss, "converged": c.converged} for c in res.table]}
    except Exception as exc:  # a crash is a wrong answer of the study, recorded rather than ending it
        row = {"K": K, "seed": seed, "chosen": -1, "sequence": [], "table": [], "error": repr(exc)}
    atomic_write_text(trial_path(Path(out), K, seed), json.dumps(row))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--max-impulses", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="model_order_study")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    rows, todo = [], []
    for k in range(args.trials):  # classes interleaved, so that a partial run covers all of them
        for K in TRUTHS:
            path = trial_path(out, K, 2000 + k)
            if path.exists():
                rows.append(json.loads(path.read_text()))
            else:
                todo.append((K, 2000 + k, args.max_impulses, str(out)))
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows += list(progress(pool.map(run_trial, todo), total=len(todo), desc="model order", quiet=args.quiet))
    choices = list(range(args.max_impulses + 1))
    errors = [r for r in rows if r.get("error")]
    if errors:
        print(f"{len(errors)} trial(s) raised: {errors[0]['error']}")
    confusion = {K: [sum(1 for r in rows if r["K"] == K and r["chosen"] == c) for c in choices] for K in TRUTHS}
    print("true \\ chosen " + " ".join(f"{c:>4}" for c in choices) + "   right")
    right = {}
    for K, counts in confusion.items():
        n = sum(counts)
        right[K] = counts[K] / n if n else float("nan")
        print(f"{K:>13} " + " ".join(f"{c:>4}" for c in counts) + f"   {counts[K]}/{n} ({100 * right[K]:.0f} %)")
    atomic_write_text(out / "model_order_study.json", json.dumps(
        {"noise": NOISE, "max_impulses": args.max_impulses, "confusion": {str(k): v for k, v in confusion.items()},
         "fraction_right": {str(k): v for k, v in right.items()}, "trials": rows}, indent=2))
    print(f"wrote {out}/model_order_study.json; overall {np.mean([r['K'] == r['chosen'] for r in rows]):.1%} right")


if __name__ == "__main__":
    main()
