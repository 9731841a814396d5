"""Shared code of the surface examples (``ledge.py``, ``bump.py``, ``hole.py``, ``friction.py``).

Each example simulates a realistic trace of one surface for ``finger3r`` or the Omni (scenarios in
``examples/scenarios/surfaces/``), checks that the simulated contact is physically plausible
(:func:`realism`), detects and localizes the features from the noisy joint angles alone, prints a table against
the truth and writes a report folder (figures, 3D page, result JSON, trace, truth).

Positions are reported **on the surface**: with ``[robot] tip_radius = r`` the tip centre slides on a line
offset by ``r`` along the segment normal, so a corner on the surface is the intersection of the two segment
lines each moved by ``r`` against its normal, and a friction boundary (no corner) is the point under the tip
centre, ``c - r n`` (:func:`featloc.model.surface.contact_point`; what ``Feature.position`` holds).  The truth of
a simulated trace gives the same surface points (``Truth.positions``; the tip centres are
``Truth.tip_positions``), so the two compare like for like.  See ``docs/surfaces.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import featloc
from featloc.model.grid import refine_grid
from featloc.model.hybrid import simulate
from featloc.model.scenario import MeasurementSpec
from featloc.model.system import hybrid_system

HERE = Path(__file__).resolve().parent
SCENARIOS = HERE / "scenarios" / "surfaces"
ROBOTS = ("finger3r", "omni")
# |DJ| tolerance: the adjoint gradient's accuracy (RK4, 2 steps per sample) floors |DJ| at ~2e-5 on some of these
# traces, where the optimizer would keep taking zero-progress line searches until max_iter; at |DJ| = 1e-4 the
# Newton step left is below 0.01 ms.
LOCALIZE = {"tol": 1e-4, "max_iter": 30}


def scenario_path(kind: str, robot: str) -> Path:
    return SCENARIOS / f"{kind}_{robot}.toml"


# ------------------------------------------------------------------------------------------------------------
# Surface points
# ------------------------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------------------------
# Realism of a simulated trace
# ------------------------------------------------------------------------------------------------------------


@dataclass
class Realism:
    """Extremes along a simulated (noise-free) trajectory, per segment: contact force, tangential tip speed,
    largest |eigenvalue| of the mode Jacobian D1f."""

    min_force: np.ndarray  # (K+1,) N
    min_speed: np.ndarray  # (K+1,) m/s
    max_eig: np.ndarray  # (K+1,) 1/s

    def ok(self, max_eig: float = 1000.0, min_speed: float = 0.0) -> bool:
        return bool(np.all(self.min_force > 0) and np.all(self.min_speed > min_speed)
                    and np.all(self.max_eig < max_eig))

    def summary(self) -> str:
        return (f"min contact force {self.min_force.min():.3f} N, min tangential speed {self.min_speed.min():.3f} m/s,"
                f" max |eig D1f| {self.max_eig.max():.0f} 1/s")


def realism(sc, tau=None, *, substeps: int = 4, eig_every: int = 8, skip: float = 0.002) -> Realism:
    """Simulate the scenario (plastic impacts, as :func:`featloc.simulate_trace`) and evaluate, along each mode's
    segment, the normal contact force, the tangential tip velocity and the eigenvalues of D1f (every
    ``eig_every``-th node).  The first ``skip`` seconds after each impulse are ignored for the speed, where the
    Baumgarte term is still removing the normal velocity the plastic impact left (none: it is projected)."""
    seq = sc.sequence
    tau = sc.simulation.tau if tau is None else tau
    system = hybrid_system(sc, seq)
    sim = sc.simulation
    n_samples = int(round((sc.simulation_tf - sim.t0) / sim.dt)) + 1
    t = sim.t0 + sim.dt * np.arange(n_samples)
    from featloc.model.system import consistent_state

    x0 = consistent_state(system.modes[0], np.asarray(sc.simulation_q0, float),
                          np.asarray(sc.controller.desired.qdot(sim.t0), float))
    traj = simulate(system, x0, tau, None, refine_grid(t, substeps))
    robot = sc.robot
    n = robot.nv
    ws = system.modes[0].workspace()
    fmin, smin, emax = [], [], []
    for seg in traj.segments:
        mode = system.modes[seg.mode]
        forces = [mode.contact_force(x, tt, ws) for tt, x in zip(seg.t, seg.x, strict=True)]
        keep = seg.t >= seg.t[0] + (skip if seg.mode > 0 else 0.0)
        speeds = [mode.tangent @ robot.tip_jacobian(x[:n]) @ x[n:] for x in seg.x[keep]]
        eigs = [np.max(np.abs(np.linalg.eigvals(mode.derivatives(x, tt, ws)[1])))
                for tt, x in zip(seg.t[::eig_every], seg.x[::eig_every], strict=True)]
        fmin.append(min(forces))
        smin.append(min(speeds) if speeds else np.inf)
        emax.append(max(eigs))
    return Realism(np.array(fmin), np.array(smin), np.array(emax))


# ------------------------------------------------------------------------------------------------------------
# Table
# ------------------------------------------------------------------------------------------------------------


def feature_table(res, truth, truth_points) -> str:
    """Text table of the localized features against the truth (times in s / ms, positions in mm)."""
    head = (f"{'k':>2} {'from->to':>14} {'tau [s]':>8} {'+-[ms]':>7} {'true tau':>8} {'err[ms]':>8} "
            f"{'x [mm]':>8} {'z [mm]':>8} {'true x':>8} {'true z':>8} {'err[mm]':>8}")
    rows = [head]
    for k, f in enumerate(res.features):
        tt = truth.tau[k] if k < truth.tau.size else np.nan
        tp = truth_points[k] if k < len(truth_points) else np.full(2, np.nan)
        err = np.linalg.norm(f.position - tp)
        rows.append(f"{k + 1:>2} {f.from_mode + '->' + f.to_mode:>14} {f.time:8.4f} {f.time_std * 1e3:7.2f} "
                    f"{tt:8.4f} {(f.time - tt) * 1e3:8.2f} {f.position[0] * 1e3:8.2f} {f.position[1] * 1e3:8.2f} "
                    f"{tp[0] * 1e3:8.2f} {tp[1] * 1e3:8.2f} {err * 1e3:8.3f}")
    return "\n".join(rows)


# ------------------------------------------------------------------------------------------------------------
# The example pipeline
# ------------------------------------------------------------------------------------------------------------


def initial_guess(sc, trace, det) -> tuple[np.ndarray, np.ndarray, str]:
    """First guess ``(tau0, delta0, origin)`` for localization from a detection result: the cheapest of its
    hypotheses by the plastic-impact cost, which ``featloc.detect`` chose (``featloc.detection.best_start``)."""
    if det.start_tau0 is None:
        return np.asarray(det.tau0, float), np.asarray(det.delta0, float), "relaxation"
    return np.asarray(det.start_tau0, float), np.asarray(det.start_delta0, float), det.start


def parse_args(kind: str, doc: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--robot", choices=ROBOTS, default="finger3r")
    ap.add_argument("--noise", type=float, default=0.002, help="joint-angle noise sigma, rad (default 0.002)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None, help=f"report folder (default {kind}-<robot>)")
    ap.add_argument("--no-report", action="store_true", help="skip the figures and the 3D page")
    ap.add_argument("--check", action="store_true", help="also run the realism checks of the simulated trace")
    return ap.parse_args()


def run_example(kind: str, doc: str) -> int:
    """Simulate, detect, localize, print the table and write the report for ``kind`` (the CLI of the scripts)."""
    from featloc.viz.report import run_report

    args = parse_args(kind, doc)
    start = time.perf_counter()
    path = scenario_path(kind, args.robot)
    sc = featloc.load_scenario(path)
    trace, truth = featloc.simulate_trace(sc, sc.simulation.tau, noise=args.noise, seed=args.seed)
    if args.noise > 0:
        sc = sc.replace(measurement=MeasurementSpec(smoothing_sigma=5.0))
    out = Path(args.out or f"{kind}-{args.robot}")
    print(f"{sc.name}: {' -> '.join(sc.sequence)}, {trace.t.size} samples, noise {args.noise:g} rad "
          f"(seed {args.seed}), tip radius {sc.robot.tip_radius * 1e3:g} mm")
    if args.check:
        print("realism:", realism(sc).summary())
    points = truth.positions  # on the surface, like the estimates
    truth_doc = truth.to_dict()
    out.mkdir(parents=True, exist_ok=True)
    featloc.write_trace(out / "trace.csv", trace)
    (out / "truth.json").write_text(json.dumps(truth_doc, indent=2), encoding="utf-8")
    from featloc.detection.detector import detect
    from featloc.viz.figures import plot_detection

    det = detect(sc, trace, localize_result=False)
    tau0, delta0, origin = initial_guess(sc, trace, det)
    print(f"detection ({det.elapsed_s:.1f} s): sequence {' -> '.join(det.sequence)}; tau0 = "
          f"{np.round(tau0, 4).tolist()} s (hypothesis: {origin})")
    if args.no_report:
        res = featloc.localize(sc, trace, tau0, delta0, sequence=det.sequence, **LOCALIZE)
    else:
        rep = run_report(sc, trace, out, tau0=tau0, delta0=delta0, truth=truth_doc, quiet=True, **LOCALIZE)
        res = rep.result
        plot_detection(det, out / "figures" / "detection.png")
    status = "converged" if res.converged else f"NOT converged ({res.reason})"
    print(f"localization {status} after {res.iterations} iterations ({res.elapsed_s:.1f} s), |DJ| = "
          f"{res.grad_norm:.1e}")
    print(feature_table(res, truth, points))
    files = "figures/, scene.html, index.html, " if not args.no_report else ""
    print(f"wrote {out}/ ({files}result.json, trace.csv, truth.json) in {time.perf_counter() - start:.1f} s")
    return 0 if res.converged else 1
