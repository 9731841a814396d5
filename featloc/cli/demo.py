"""``featloc demo``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from featloc.cli.common import print_features
from featloc.estimation.problem import DEFAULT_SUBSTEPS
from featloc.io.atomic import atomic_write_text, to_json


def cmd_demo(args) -> int:
    """Simulate the Section III ledge with noise; detect its features from the trace alone (the geometric stage:
    mode sequence, corners and first guesses), localize them (Sec. II-B), print and save the result."""
    from featloc.detection import detect
    from featloc.io.files import write_trace
    from featloc.io.scenario_toml import load_scenario
    from featloc.resources import demo_scenario
    from featloc.simulation.simulate import simulate_trace

    scenario = demo_scenario()
    sc = load_scenario(scenario)
    out = Path(args.out)
    print(f"featloc demo: {sc.name} ({scenario.name}), noise sigma = {args.noise:g} rad, seed {args.seed}")
    trace, truth = simulate_trace(sc, sc.simulation.tau, noise=args.noise, seed=args.seed)
    write_trace(out / "trace.csv", trace)
    atomic_write_text(out / "truth.json", to_json(truth.to_dict()))
    # the user gives no sequence and no initial guess: both come from the relaxation
    det = detect(sc.with_sequence(None), trace, substeps=args.substeps)
    res = det.localization
    print(f"detected ({det.method}) sequence {' -> '.join(det.sequence)} (true: {' -> '.join(truth.sequence)}); "
          f"first guesses tau0 = {np.round(det.tau0, 3).tolist()} s ({det.elapsed_s - res.elapsed_s:.1f} s)")
    sm = res.smoothing
    print(f"smoothing {sm.get('setting')}: noise estimated {sm.get('noise_estimate', float('nan')):.2g} rad, "
          f"Gaussian filter of {sm.get('sigma_G', 0.0):.2f} samples")
    print(f"localization {'converged' if res.converged else 'NOT converged'} after {res.iterations} iterations "
          f"({res.elapsed_s:.1f} s): |DJ| = {res.grad_norm:.2g}")
    same = tuple(det.sequence) == tuple(truth.sequence)
    print_features(res, truth if same else None)
    if det.choice:  # which times are combined, and whether their standard errors were widened
        print(f"features: {det.choice}")
    doc = res.to_dict()
    doc["detection"] = {"sequence": list(det.sequence), "tau0": det.tau0.tolist(), "delta0": det.delta0.tolist(),
                        "method": det.method, "choice": det.choice}
    atomic_write_text(out / "result.json", to_json(doc))
    written = ["trace.csv", "truth.json", "result.json"]
    from featloc.viz.figures import plot_localization

    plot_localization(res, out / "localization.png", truth=truth, trace=trace, robot=sc.robot)
    written.append("localization.png")
    print(f"wrote {', '.join(written)} to {out}/")
    if not res.converged:
        print(f"featloc demo: not converged: {res.reason}", file=sys.stderr)
        return 1
    return 0


def register_cli(sub) -> None:
    """``featloc demo``."""
    d = sub.add_parser("demo", help="simulate the Section III ledge with noise and localize it")
    d.add_argument("--out", default="featloc-demo")
    d.add_argument("--noise", type=float, default=0.005)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS)
    d.set_defaults(func=cmd_demo)
