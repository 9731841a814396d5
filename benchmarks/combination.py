"""Feature times on featloc's own traces: the geometric stage, the model fit, and ``detect``'s combination.

Where the model is right (traces simulated by featloc's own scenarios, the eight shipped surfaces that give a
sequence and true impulse times, at noise 0.005, 0.02 and 0.05 rad, 3 seeds each, smoothing "auto") the
dynamics carry information the tip path does not.  This benchmark shows how much, side by side in one run:
median and 95th percentile of |tau error| for the geometric stage's times (``result.geometry.tau``), the
model fit's (``result.localization.tau``) and the combined times ``detect`` reports
(:func:`featloc.detection.detector.with_geometry`).  Its counterpart on data featloc did not make is
``benchmarks/accuracy.py`` (the MuJoCo model-mismatch traces).

Run:  python benchmarks/combination.py [--seeds 3] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from featloc.detection import detect
from featloc.io.atomic import atomic_write_text
from featloc.io.scenario_toml import load_scenario
from featloc.model.scenario import MeasurementSpec
from featloc.simulation.simulate import simulate_trace

ROOT = Path(__file__).resolve().parents[1]
SURFACES = ROOT / "examples" / "scenarios" / "surfaces"
NOISES = (0.005, 0.02, 0.05)
SEED0 = 100


def run(seeds: int) -> list[dict]:
    rows = []
    for path in sorted(SURFACES.glob("*.toml")):
        sc = load_scenario(path)
        if sc.sequence is None or sc.simulation.tau is None:
            continue
        scn = sc.replace(measurement=MeasurementSpec(smoothing_sigma="auto"))
        for noise in NOISES:
            for seed in range(SEED0, SEED0 + seeds):
                tr, truth = simulate_trace(scn, scn.simulation.tau, noise=noise, seed=seed)
                w0 = time.perf_counter()
                res = detect(scn, tr)
                wall = time.perf_counter() - w0
                rec = {"scenario": path.name, "noise": noise, "seed": seed, "time_s": wall,
                       "truth": np.asarray(truth.tau, float).tolist(), "choice": res.choice}
                if res.geometry is None or res.localization is None:  # geometry blind: the relaxation's
                    rec["skipped"] = f"method {res.method}"
                else:
                    loc = res.localization
                    K = len(rec["truth"])

                    def times(x, K=K):  # a stage without an estimate of every feature has none (NaN)
                        x = np.asarray(x, float).ravel()
                        return x.tolist() if x.size == K else [float("nan")] * K

                    rec.update(geometric=times(res.geometry.tau), model=times(loc.tau),
                               geometric_std=times(res.geometry.tau_std), model_std=times(loc.tau_std),
                               combined=times([f.time for f in loc.features]),
                               combined_std=times([f.time_std for f in loc.features]), converged=bool(loc.converged))
                rows.append(rec)
                print(f"{path.name:22s} noise {noise:<6g} seed {seed}: {wall:5.2f} s  {rec.get('skipped', res.choice)}",
                      flush=True)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| noise [rad] | features | geometric median / p95 [ms] | model fit | combined (`detect`) | "
             "combined / geometric (medians) | \\|err\\| ≤ 2 SE: geometric / model fit / combined |",
             "|---|---|---|---|---|---|---|"]
    for noise in NOISES:
        sel = [r for r in rows if r["noise"] == noise and "skipped" not in r]
        if not sel:
            continue
        stages = ("geometric", "model", "combined")
        raw = {k: np.concatenate([np.abs(np.asarray(r[k]) - r["truth"]) * 1e3 for r in sel]) for k in stages}
        std = {k: np.concatenate([np.asarray(r[f"{k}_std"]) * 1e3 for r in sel]) for k in stages}
        missing = {k: int(np.count_nonzero(~np.isfinite(v))) for k, v in raw.items()}
        err = {k: v[np.isfinite(v)] for k, v in raw.items()}
        cell = {k: f"{np.median(v):.2f} / {np.percentile(v, 95):.1f}" + (f" ({missing[k]} none)" if missing[k] else "")
                for k, v in err.items()}
        ratio = np.median(err["combined"]) / np.median(err["geometric"])
        n_feat = err["geometric"].size + missing["geometric"]
        cover = []
        for k in stages:  # the standard errors' coverage of the true errors
            z = raw[k] / std[k]
            z = z[np.isfinite(z)]
            cover.append(f"{np.mean(z <= 2.0):.0%}" if z.size else "–")
        lines.append(f"| {noise:g} | {n_feat} | {cell['geometric']} | {cell['model']} | {cell['combined']} | "
                     f"{ratio:.2f} | {' / '.join(cover)} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None, help="per-trace results")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = run(args.seeds)
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(rows, indent=1))
    print("\n" + table(rows))
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
