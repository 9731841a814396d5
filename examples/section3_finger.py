"""Reproduce paper Section III: the simulated 3R finger on the flat-slope-flat ledge.

Truth tau = (0.247, 0.329) s over [0, 0.38] s sampled at 1 kHz; initial guess tau0 = (0.270, 0.350) with delta0
offset from the truth.  Runs the noise-free case and a noisy case (sigma = 0.1 rad, Gaussian filter with
sigma_G = 5 samples, quintic spline), prints iterations and errors, and saves the convergence plot (Fig. 8).
The noise-free case is run twice: with the paper's Q = I, and with positions only (``[measurement]
velocity_weight = 0``), because the spline's velocity across an impulse is off by about the jump itself and
with Q = I that alone moves tau_2 by 0.19 ms.  ``--velocity-weight`` sets the noisy case's.

    python examples/section3_finger.py [--out section3] [--noise 0.1] [--sd-iterations 10] [--velocity-weight 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import featloc
from featloc.io.atomic import atomic_write_text
from featloc.model.scenario import MeasurementSpec
from featloc.viz.figures import plot_convergence, plot_localization

SCENARIO = Path(__file__).resolve().parent / "scenarios" / "ledge_finger3r.toml"


def run(sc, trace, truth, label, sd_iterations, tol=1e-5):
    delta0 = truth.delta + 0.05 * np.sign(truth.delta)  # offset from the truth as in the paper
    res = featloc.localize(sc, trace, [0.270, 0.350], delta0, steepest_descent_iterations=sd_iterations, tol=tol)
    err = res.tau - truth.tau
    methods = res.history["method"]
    print(f"{label}: {'converged' if res.converged else 'NOT converged (' + res.reason + ')'} in "
          f"{res.iterations} iterations ({methods.count('steepest')} steepest descent, "
          f"{sum(m.endswith('newton') for m in methods)} Newton), {res.elapsed_s:.1f} s; "
          f"|DJ| = {res.grad_norm:.2e}; tau = {np.round(res.tau, 5).tolist()}, "
          f"error = {np.round(err * 1e3, 3).tolist()} ms")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="section3")
    ap.add_argument("--noise", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sd-iterations", type=int, default=None,
                    help="fixed steepest-descent iterations before Newton (the paper: 10); default automatic")
    ap.add_argument("--velocity-weight", type=float, default=1.0,
                    help="Q on qdot relative to q in the noisy case (default 1: the paper's Q = I)")
    args = ap.parse_args()
    out = Path(args.out)
    sc = featloc.load_scenario(SCENARIO)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau)
    clean = run(sc, trace, truth, "noise-free, Q = I", args.sd_iterations)
    sc_pos = sc.replace(measurement=MeasurementSpec(smoothing_sigma=0.0, velocity_weight=0.0))
    # J without the velocity terms is ~1000x smaller, and so is its gradient: at tol 1e-6 tau_2 stopped 0.69 ms off
    clean_pos = run(sc_pos, trace, truth, "noise-free, positions only (tol 1e-7)", args.sd_iterations, tol=1e-7)
    noisy_trace, _ = featloc.simulate_trace(sc, sc.simulation.tau, noise=args.noise, seed=args.seed)
    sc_noisy = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0, velocity_weight=args.velocity_weight))
    noisy = run(sc_noisy, noisy_trace, truth, f"noise sigma = {args.noise:g} rad", args.sd_iterations)
    plot_convergence({"noise-free, Q = I": clean.history, "noise-free, positions only": clean_pos.history,
                      f"σ = {args.noise:g} rad": noisy.history}, out / "fig8_convergence.png", tol=1e-5)
    plot_localization(noisy, out / "noisy_fit.png", truth=truth, trace=noisy_trace, robot=sc.robot)
    atomic_write_text(out / "section3.json", json.dumps({"noise_free": clean.to_dict(),
                                                         "noise_free_positions": clean_pos.to_dict(),
                                                         "noisy": noisy.to_dict(), "truth": truth.to_dict()},
                                                        indent=2))
    print(f"wrote {out}/fig8_convergence.png, noisy_fit.png, section3.json")


if __name__ == "__main__":
    main()
