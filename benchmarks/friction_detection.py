"""Friction changes with no sequence given: found, timed, and not invented where there is none.

    python -m benchmarks.friction_detection [--traces benchmarks/mismatch/out] [--methods friction relaxation]

Two sets of traces, each detected with ``featloc.detection.detect(..., method=M, localize_result=False)`` and the
scenario's sequence removed:

* **featloc's own** (``examples/scenarios/surfaces/friction_finger3r.toml``, sigma = 0.005 rad, ``--seeds``):
  a change smooth -> rough at each of ``--taus``, and no change at all on either friction;
* **MuJoCo windows with no change**: each friction trace of the mismatch benchmark (``--traces``, see
  ``benchmarks/accuracy.py``) cut to before its boundary and to after it, 30 ms away, where a window is at
  least 0.12 s long.  The full traces' detection is ``accuracy.py``'s friction table.

Per method and set: the traces, the right sequence (both frictions, in order; or the one friction for no change),
a change reported where there is none, and, for the changes, how many are timed within 10 ms and the median
|tau error| of the right ones.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks.accuracy import DEFAULT_TRACES, load_case  # noqa: E402

OWN = HERE.parent / "examples" / "scenarios" / "surfaces" / "friction_finger3r.toml"
MARGIN = 0.03  # s between a window's end and the boundary
MIN_WINDOW = 0.12  # s


def _cases(args):
    """(set, label, scenario without sequence, trace, true sequence, true tau)"""
    import featloc
    from featloc.io.trace import Trace
    from featloc.simulation.simulate import simulate_trace

    base = featloc.load_scenario(OWN)
    for seed in range(1, args.seeds + 1):
        for tau in args.taus:
            trace, _ = simulate_trace(base, [tau], noise=0.005, seed=seed)
            yield "featloc's own, change", f"tau {tau} seed {seed}", base.with_sequence(None), trace, \
                tuple(base.sequence), [tau]
        for mode in base.modes:
            trace, _ = simulate_trace(base, [], sequence=(mode,), noise=0.005, seed=seed)
            yield "featloc's own, no change", f"{mode} seed {seed}", base.with_sequence(None), trace, (mode,), []
    for d in sorted(args.traces.glob("mm*")):
        truth = json.loads((d / "truth.json").read_text())
        if truth["surface"] != "friction":
            continue
        sc, trace, _ = load_case(d, with_sequence=False)
        tt, tf = truth["tau"][0], float(trace.t[-1])
        for (a, b), mode in (((float(trace.t[0]), tt - MARGIN), truth["sequence"][0]),
                             ((tt + MARGIN, tf), truth["sequence"][1])):
            if b - a < MIN_WINDOW:
                continue
            keep = (trace.t >= a) & (trace.t <= b)
            cut = Trace(trace.t[keep], trace.q[keep], trace.joint_names, source=f"{d.name}[{a:.3f}, {b:.3f}] s")
            yield "MuJoCo windows, no change", f"{d.name} {a:.3f}-{b:.3f} s (noise {truth['noise_rad']:g})", sc, \
                cut, (mode,), []


def _types(scenario, seq):
    return [(round(scenario.modes[s].angle, 6), round(scenario.modes[s].friction, 6)) for s in seq]


def main(argv=None) -> None:
    from featloc.detection import DetectionError, detect
    from featloc.detection.relaxation import RelaxationError

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", type=Path, default=DEFAULT_TRACES)
    ap.add_argument("--methods", nargs="*", default=["friction"], choices=["friction", "relaxation"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--taus", type=float, nargs="*", default=[0.15, 0.19, 0.25, 0.29])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for group, label, sc, trace, true_seq, true_tau in _cases(args):
        for method in args.methods:
            t1 = time.perf_counter()
            try:
                res = detect(sc, trace, method=method, localize_result=False)
                seq = tuple(res.sequence)
                tau = np.asarray(res.start_tau0 if res.start_tau0 is not None else res.tau0, float)
            except (DetectionError, RelaxationError) as exc:  # counted as a wrong sequence
                seq, tau = (), np.zeros(0)
                print(f"  {label}: {method} failed: {exc}")
            el = time.perf_counter() - t1
            right = _types(sc, seq) == _types(sc, true_seq)
            err = float(abs(tau[0] - true_tau[0]) * 1e3) if right and true_tau else None
            rows.append({"group": group, "label": label, "method": method, "sequence": list(seq),
                         "true": list(true_seq), "right": right, "invented": len(seq) > len(true_seq),
                         "tau_err_ms": err, "time_s": el})
            print(f"{group:28s} {label:40s} {method:10s} {el:5.1f} s: {seq} right {right}"
                  + (f", tau err {err:.1f} ms" if err is not None else ""), flush=True)
    if args.json:
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps(rows, indent=1) + "\n")
        tmp.replace(args.json)
    print("\n| traces | method | n | right sequence | a change where there is none | within 10 ms | "
          "\\|τ err\\| median [ms] | time median [s] |\n|---|---|---|---|---|---|---|---|")
    for group in dict.fromkeys(r["group"] for r in rows):
        for method in args.methods:
            sel = [r for r in rows if r["group"] == group and r["method"] == method]
            errs = [r["tau_err_ms"] for r in sel if r["tau_err_ms"] is not None]
            change = "change" in group and "no change" not in group
            print(f"| {group} | {method} | {len(sel)} | {sum(r['right'] for r in sel)} | "
                  f"{'–' if change else sum(r['invented'] for r in sel)} | "
                  f"{sum(e <= 10 for e in errs) if change else '–'} | "
                  f"{f'{np.median(errs):.1f}' if errs else '–'} | {np.median([r['time_s'] for r in sel]):.1f} |")


if __name__ == "__main__":
    main()
