"""The noise-free Section III error against the sampling interval, with Q = I and with positions only.

The reference's velocity is the spline's derivative, and across an impulse it is off by about the jump itself
over a sample or two; with Q = I that error enters the cost and moves tau.  This study simulates the Section III
ledge at dt = 2, 1, 0.5 and 0.25 ms (noise-free), localizes it from the paper's start with the paper's Q = I
and with positions only (``velocity_weight = 0``, tol 1e-7: that J is ~1000x smaller), and prints the tau
errors, so the size of the velocity-reference effect, and how it falls with the sampling interval, can be
rerun.  About 20 s.

    python examples/sampling_rate_study.py [--dts 2e-3,1e-3,5e-4,2.5e-4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import featloc
from featloc.model.scenario import MeasurementSpec

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "ledge_finger3r.toml"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dts", default="2e-3,1e-3,5e-4,2.5e-4", help="sampling intervals, s, comma separated")
    args = ap.parse_args(argv)
    try:
        dts = [float(s) for s in args.dts.split(",")]
    except ValueError:
        ap.error(f"--dts must be comma-separated numbers, got {args.dts!r}")
    if not dts or any(not np.isfinite(d) or d <= 0 for d in dts):
        ap.error(f"--dts must be positive numbers, got {args.dts!r}")
    sc = featloc.load_scenario(SCENARIO)
    print("dt (ms) | Q        | converged | iterations | tau_1 error (ms) | tau_2 error (ms) | wall (s)")
    for dt in dts:
        trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, dt=dt)
        delta0 = truth.delta + 0.05 * np.sign(truth.delta)
        for label, vw, tol in (("I", 1.0, 1e-5), ("q only", 0.0, 1e-7)):
            s = sc.replace(measurement=MeasurementSpec(smoothing_sigma=0.0, velocity_weight=vw))
            r = featloc.localize(s, trace, [0.270, 0.350], delta0, tol=tol)
            e1, e2 = (r.tau - truth.tau) * 1e3
            print(f"{dt * 1e3:7g} | {label:8s} | {str(r.converged):9s} | {r.iterations:10d} | {e1:+16.4f} | "
                  f"{e2:+16.4f} | {r.elapsed_s:8.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
