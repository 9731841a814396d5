"""Can inverse dynamics tell a flight from a face?  A rule tried for detection and not kept (docs/geometric.md).

    python -m benchmarks.flight_force [--traces DIR ...] [--workers 2]

On the model-mismatch benchmark most ledges the geometric stage miscounts have a segment too many at the end of the
trace. Often it is the tip flying off the top of an up-ledge (MuJoCo's lift-off 14-89 ms), which the stage fits as
one more slope. A face carries the tip and a flight does not. So the tip's contact force, from the measured
joints, should tell them apart. At each sample of the smoothed joints (their Gaussian derivatives for q' and q''),
Pinocchio's RNEA gives the joint torques the motion needs. Take away the scenario's controller (PD to the desired
joints, damping, gravity compensation), and what is left is J^T f, f the tip force in the x-z plane. Its component
along each segment's normal is averaged over the segment, with a standard error that counts one independent sample
per correlation time of the smoothing.

The rules below drop the last (or also the first) segment of each trace's no-sequence geometric fit when its normal
force says "airborne", and count the traces whose sequence is then right. Ledges, bumps and holes only: friction
changes have no corner.
- ``significance z``: the segment's mean normal force is below z standard errors (not significantly pushing);
- ``relative frac``: below ``frac`` of the trace's contact level (the median of the other segments' means), where
  that level is at least 5 of their median standard errors (else the trace gives no verdict).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchmarks.accuracy import DEFAULT_TRACES, load_case  # noqa: E402

MIN_SIGMA = 2.0  # samples: a noise-free trace is not smoothed by the stage, but q'' needs a filter


def tip_forces(scenario, trace, sigma: float) -> np.ndarray:
    """(N, 2) x-z tip force that the measured motion needs beyond the controller, by inverse dynamics."""
    import pinocchio as pin
    from scipy.ndimage import gaussian_filter1d

    robot, ctrl = scenario.robot, scenario.controller
    model, data = robot.model, robot.model.createData()
    t = np.asarray(trace.t)
    dt = float(np.median(np.diff(t)))
    q = robot.measured_to_model(np.asarray(trace.q))  # the benchmark's traces: columns q1..qn in joint order
    s = max(sigma, MIN_SIGMA)
    qs, v, a = (gaussian_filter1d(q, s, axis=0, order=k, mode="nearest") / dt**k for k in range(3))
    qd = ctrl.desired.q(t)
    gain = np.asarray(ctrl.kd) + np.asarray(robot.damping)
    F = np.empty((t.size, 2))
    for k in range(t.size):
        tau = ctrl.kp * (qd[k] - qs[k]) - gain * v[k]
        if ctrl.gravity_compensation:
            tau = tau + pin.computeGeneralizedGravity(model, data, qs[k])
        residual = pin.rnea(model, data, qs[k], v[k], a[k]) - tau
        J = pin.computeFrameJacobian(model, data, qs[k], robot.tip_frame_id, pin.LOCAL_WORLD_ALIGNED)[[0, 2]]
        F[k] = np.linalg.lstsq(J.T, residual, rcond=None)[0]
    return F


def one(trace_dir: str) -> dict | None:
    from featloc.detection.geometric import fit_geometry

    scenario, trace, truth = load_case(Path(trace_dir), with_sequence=False)
    if truth["surface"] == "friction":
        return None
    geo = fit_geometry(scenario, trace)
    F = tip_forces(scenario, trace, geo.smoothing_sigma)
    corr = max(1.0, 2.0 * np.sqrt(np.pi) * max(geo.smoothing_sigma, MIN_SIGMA))  # samples per independent one
    segs = []
    for line in geo.lines:
        fn = F[line.i_start:line.i_end] @ line.normal
        segs.append((float(fn.mean()), float(fn.std() * np.sqrt(corr / fn.size))))
    def angles(names):  # modes of one angle are one geometric class (a bump's top and its flats)
        return [round(math.degrees(scenario.modes[n].angle), 3) for n in names]
    return {"trace": trace_dir, "surface": truth["surface"], "noise": truth["noise_rad"],
            "lifted_ms": truth["diagnostics"]["lifted_ms"], "truth": angles(truth["sequence"]),
            "sequence": angles(geo.sequence), "segments": segs}


def airborne_significance(z: float):
    return lambda segs, k: segs[k][0] < z * segs[k][1]


def airborne_relative(frac: float):
    def rule(segs, k):
        others = [s for j, s in enumerate(segs) if j != k]
        level = float(np.median([s[0] for s in others]))
        if level < 5.0 * float(np.median([s[1] for s in others])):
            return False  # this trace's contact force is not measured well enough to judge
        return segs[k][0] < frac * level
    return rule


def apply(rule, result: dict, both_ends: bool) -> list[float]:
    segs, seq = list(result["segments"]), list(result["sequence"])
    if len(segs) > 1 and rule(segs, len(segs) - 1):
        segs.pop(), seq.pop()
    if both_ends and len(segs) > 1 and rule(segs, 0):
        segs.pop(0), seq.pop(0)
    return seq


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--traces", nargs="+", type=Path, default=[DEFAULT_TRACES],
                    help="mismatch benchmark folders (each of mmNNN trace folders)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write the per-trace segment forces here")
    args = ap.parse_args(argv)
    dirs = [str(d) for root in args.traces for d in sorted(root.iterdir()) if (d / "truth.json").is_file()]
    with ProcessPoolExecutor(args.workers) as ex:
        results = [r for r in ex.map(one, dirs, chunksize=4) if r is not None]
    if args.json:
        args.json.write_text(json.dumps(results))
    right = [r["sequence"] == r["truth"] for r in results]
    print(f"{len(results)} ledge, bump and hole traces; the geometric stage right on {sum(right)}")
    faces = [s for r, ok in zip(results, right, strict=True) if ok for s in r["segments"]]
    print(f"segments of the right fits (faces): {len(faces)}, of which {sum(m <= 0 for m, _ in faces)} with a mean "
          f"normal force <= 0 and {sum(m < 2 * se for m, se in faces)} not 2 SE above 0")
    print("| rule | ends | right | put right | made wrong |")
    print("|---|---|---|---|---|")
    rules = [(f"significance z={z:g}", airborne_significance(z)) for z in (1.0, 2.0)]
    rules += [(f"relative frac={f:g}", airborne_relative(f)) for f in (0.1, 0.2, 0.3)]
    for name, rule in rules:
        for both in (False, True):
            after = [apply(rule, r, both) == r["truth"] for r in results]
            fixed = sum(a and not b for a, b in zip(after, right, strict=True))
            broke = sum(b and not a for a, b in zip(after, right, strict=True))
            print(f"| {name} | {'first and last' if both else 'last'} | {sum(after)} | {fixed} | {broke} |")


if __name__ == "__main__":
    main()
