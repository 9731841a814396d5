"""Bump: flat -> up -> top -> down -> flat (4 impulses), for finger3r or the Omni.

Simulates a realistic trace (scenario ``scenarios/surfaces/bump_<robot>.toml``), detects and localizes the
features from the noisy joint angles alone, prints them against the truth (positions on the surface) and writes
a report folder: figures, 3D page (scene.html), index.html, result.json, trace.csv, truth.json.

    python examples/bump.py [--robot finger3r|omni] [--noise 0.002] [--seed 1] [--out bump-finger3r]
"""

import sys

from _common import run_example

if __name__ == "__main__":
    sys.exit(run_example("bump", __doc__))
