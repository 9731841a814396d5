"""Stress study of the optimizer at and beyond the paper's limit of noise (issue: honest optimizer under stress).

For each noise SD sigma (default 0.1, 0.15, 0.2 rad), ``--trials`` noisy traces of the Section III ledge are
localized exactly as in ``noise_study.py`` (sigma_G = 5 samples, tau0 = (0.270, 0.350)).  A run passes when it
either converges or returns ``converged = False`` with a reason, and never gives a NaN, an infinite value or an
impulse time outside the horizon.  Prints, per sigma: the convergence count, the reasons of the others, the
checks, and the bias/SD of the converged estimates; writes ``stress_study.json``.

Resumable: each trial is saved as ``<out>/trials/<sigma>_<seed>.json`` and skipped when present.

    python examples/stress_study.py [--trials 100] [--sigmas 0.1,0.15,0.2] [--workers 1] [--out stress_study]
                                    [--continuation 15] [--velocity-weight 0] [--tol 1e-6]
"""

from __future__ import annotations

import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from featloc.io.atomic import atomic_write_text

sys.path.insert(0, str(Path(__file__).resolve().parent))
from noise_study import run_trials, study_options, study_parser  # noqa: E402  (the same trials and files, so the two studies agree)

HORIZON = (0.0, 0.38)


def checks(row: dict) -> list[str]:
    """What is wrong with a trial's output (empty when the run is honest).  A run that did not converge may have
    no standard errors (its Hessian need not be positive definite): that is reported, not a problem."""
    bad = []
    if row.get("exception"):
        bad.append("raised")
    tau, std = list(row.get("tau", [])), list(row.get("tau_std", []))
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in tau):
        bad.append("non-finite tau")
    if row["converged"] and not all(isinstance(v, (int, float)) and math.isfinite(v) for v in std):
        bad.append("converged without standard errors")
    if tau and not all(HORIZON[0] < t < HORIZON[1] for t in tau):
        bad.append("tau outside the horizon")
    if len(tau) > 1 and np.any(np.diff(tau) <= 0):
        bad.append("tau out of order")
    if not row["converged"] and not row.get("reason"):
        bad.append("not converged without a reason")
    return bad


def main() -> None:
    args = study_parser(__doc__.splitlines()[0], 100, "0.1,0.15,0.2", 1, "stress_study").parse_args()
    out = Path(args.out)
    sigmas = [float(s) for s in args.sigmas.split(",")]
    rows = run_trials(sigmas, args.trials, out, study_options(args), args.workers, "stress study", args.quiet)
    summary = []
    for s in sigmas:
        sel = [r for r in rows if r["sigma"] == s]
        ok = [r for r in sel if r["converged"]]
        reasons = Counter(r["reason"].split(":")[0] for r in sel if not r["converged"])
        problems = Counter(p for r in sel for p in checks(r))
        tau = np.array([r["tau"] for r in ok]).reshape(-1, 2)
        truth = np.array(ok[0]["truth"]) if ok else np.full(2, np.nan)
        bias = (tau.mean(axis=0) - truth) * 1e3 if len(ok) else np.full(2, np.nan)
        sd = tau.std(axis=0, ddof=1) * 1e3 if len(ok) > 1 else np.full(2, np.nan)
        summary.append({"sigma": s, "trials": len(sel), "converged": len(ok), "reasons": dict(reasons),
                        "problems": dict(problems), "tau_bias_ms": bias.tolist(), "tau_sd_ms": sd.tolist()})
        print(f"sigma {s:g}: {len(ok)}/{len(sel)} converged; not converged: {dict(reasons) or 'none'}; "
              f"problems (non-finite tau, outside the horizon, exception, silent failure): {dict(problems) or 'none'}; "
              f"tau bias {np.round(bias, 2).tolist()} ms, SD {np.round(sd, 2).tolist()} ms")
    atomic_write_text(out / "stress_study.json", json.dumps({"summary": summary, "trials": rows}, indent=2))
    print(f"wrote {out}/stress_study.json")


if __name__ == "__main__":
    main()
