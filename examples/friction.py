"""Friction change: one flat surface whose friction coefficient changes from 0.1 to 0.4 (1 mode switch, no corner).

Simulates a realistic trace (scenario ``scenarios/surfaces/friction_<robot>.toml``), detects and localizes the
features from the noisy joint angles alone, prints them against the truth (positions on the surface) and writes
a report folder: figures, 3D page (scene.html), index.html, result.json, trace.csv, truth.json.

    python examples/friction.py [--robot finger3r|omni] [--noise 0.002] [--seed 1] [--out friction-finger3r]
"""

import sys

from _common import run_example

if __name__ == "__main__":
    sys.exit(run_example("friction", __doc__))
