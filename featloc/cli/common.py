"""Argument parsing and printing shared by the commands.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from featloc.io.atomic import atomic_write_text, to_json


def parse_floats(text: str, what: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected comma-separated numbers, got {text!r}") from None


def parse_delta(text: str) -> list[list[float]]:
    """``a,b,c;d,e,f``: one impulse per ';'-separated group."""
    return [parse_floats(group, "--delta") for group in text.split(";") if group.strip()]


def print_features(result, truth=None, file=sys.stdout) -> None:
    """A readable table of the features (with the truth when known)."""
    head = f"{'feature':>8} {'from->to':>16} {'tau [s]':>9} {'+-':>8} {'x [mm]':>9} {'+-':>6} {'z [mm]':>9} {'+-':>6}"
    if truth is not None:
        head += f" {'true tau':>9} {'err [ms]':>9} {'pos err [mm]':>12}"
    print(head, file=file)
    for f in result.features:
        sx, sz = (float(v) * 1e3 for v in np.asarray(f.position_std, float).reshape(-1)[:2])
        line = (f"{f.index + 1:>8} {f.from_mode + '->' + f.to_mode:>16} {f.time:9.4f} {f.time_std:8.1e} "
                f"{f.position[0] * 1e3:9.3f} {sx:6.3f} {f.position[1] * 1e3:9.3f} {sz:6.3f}")
        if truth is not None:
            err = np.linalg.norm(f.position - truth.positions[f.index]) * 1e3
            line += f" {truth.tau[f.index]:9.4f} {(f.time - truth.tau[f.index]) * 1e3:9.3f} {err:12.3f}"
        print(line, file=file)


def write_result(result, path) -> None:
    atomic_write_text(path, to_json(result.to_dict()))


def add_convex_argument(parser) -> None:
    """``--convex``: override the scenario's ``[features] convex`` (see :func:`with_convex`)."""
    from featloc.model.scenario import CONVEX_MODELS

    parser.add_argument("--convex", choices=CONVEX_MODELS, default=None,
                        help="how the tip crosses a convex corner: a kink (the paper), a round tip's roll as a "
                             "chamfer, a flight, or auto (the kink, or chamfer or flight per corner, by BIC); default: "
                             "the scenario's [features] convex")


def with_convex(scenario, args):
    """The scenario with ``--convex`` applied, if given."""
    return scenario if getattr(args, "convex", None) is None else scenario.replace(convex=args.convex)


def add_trace_arguments(parser) -> None:
    """The positional ``trace`` and ``--topic`` of every command that reads one trace."""
    parser.add_argument("trace", help="trace CSV/NPZ, or a ROS 1 .bag / ROS 2 bag folder (sensor_msgs/JointState)")
    parser.add_argument("--topic", default=None,
                        help="JointState topic of a ROS bag trace (default: the bag's only JointState topic)")


def print_summary(res, label: str = "") -> None:
    """One line on the optimizer's outcome, then the table of features."""
    print(f"{label}{'converged' if res.converged else 'NOT converged'} after {res.iterations} iterations "
          f"({res.elapsed_s:.2f} s): J = {res.cost:.6g}, |DJ| = {res.grad_norm:.3g}")
    print_features(res)


def exit_status(res, command: str) -> int:
    """0 when the localization converged; else 1, with the reason on stderr."""
    if not res.converged:
        print(f"featloc {command}: not converged: {res.reason}", file=sys.stderr)
        return 1
    return 0


def unavailable(module: str, exc: Exception) -> int:
    print(f"featloc: {module} could not be imported: {exc}", file=sys.stderr)
    return 2


def parse_smoothing(text: str) -> float | str:
    """``--smoothing``: ``auto`` or a Gaussian filter SD >= 0 in samples."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--smoothing: expected 'auto' or a number of samples, got {text!r}") from None
    if not (value >= 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"--smoothing: expected 'auto' or a number >= 0 of samples, got {text!r}")
    return value


def add_smoothing_argument(parser) -> None:
    """``--smoothing``: override the scenario's ``[measurement] smoothing_sigma``."""
    parser.add_argument("--smoothing", type=parse_smoothing, default=None,
                        help="Gaussian smoothing of the trace: 'auto' (from the noise estimated on the trace; the "
                             "default of [measurement] smoothing_sigma) or its SD in samples, e.g. 5; 0 for none")
