"""Noisy Section III traces with the shipped scenario unchanged: do the defaults converge?

For each noise SD, ``--seeds`` traces of the Section III ledge (featloc's own simulator, plastic impacts) are
localized from tau0 = (0.270, 0.350) exactly as ``featloc localize`` does with the shipped
``examples/scenarios/ledge_finger3r.toml``: its ``[measurement] smoothing_sigma = "auto"`` chooses the Gaussian
filter from the noise estimated on each trace.  Prints per noise level: the convergence count, the chosen
filter, the median and 95th percentile of |tau error|, and the median time.

    python examples/default_smoothing_study.py [--sigmas 0,0.01,0.05,0.1] [--seeds 40] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np

import featloc
from featloc.resources import demo_scenario


def trial(job: tuple[float, int]) -> dict:
    sigma, seed = job
    sc = featloc.load_scenario(demo_scenario())
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=sigma, seed=seed)
    res = featloc.localize(sc, trace, [0.270, 0.350])
    return {"sigma": sigma, "seed": seed, "converged": res.converged, "reason": res.reason,
            "iterations": res.iterations, "err_ms": (1e3 * (res.tau - truth.tau)).tolist(),
            "sigma_G": res.smoothing.get("sigma_G"), "noise_estimate": res.smoothing.get("noise_estimate"),
            "elapsed_s": res.elapsed_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigmas", default="0,0.01,0.05,0.1")
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", default=None, help="write every trial here")
    args = ap.parse_args()
    jobs = [(float(s), seed) for s in args.sigmas.split(",") for seed in range(1, args.seeds + 1)]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(trial, jobs))
    print(f"{'sigma':>6} {'converged':>10} {'sigma_G':>8} {'med|err| ms':>12} {'p95|err| ms':>12} {'iter':>5} "
          f"{'med s':>6}")
    for s in sorted({r["sigma"] for r in rows}):
        sel = [r for r in rows if r["sigma"] == s]
        err = np.abs([e for r in sel for e in r["err_ms"]])
        print(f"{s:6.3f} {sum(r['converged'] for r in sel):>4}/{len(sel):<5} "
              f"{np.median([r['sigma_G'] for r in sel]):8.2f} {np.median(err):12.2f} {np.percentile(err, 95):12.2f} "
              f"{np.median([r['iterations'] for r in sel]):5.0f} {np.median([r['elapsed_s'] for r in sel]):6.2f}")
        for r in sel:
            if not r["converged"]:
                print(f"       seed {r['seed']}: {r['reason']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
