"""featloc: detect and localize surface features from a robot finger's joint kinematics.

Implements "Feature Localization Using Kinematics and Impulsive Hybrid Optimization": impulsive hybrid
least squares over impulse times tau and velocity impulses delta with first- and second-order adjoints.

The subpackages follow the pipeline (``docs/architecture.md``):

``model``  robot, scenario, mode dynamics, hybrid system (immutable descriptions)
``backend``  the native C++ kernels behind the Python reference implementation
``io``  traces (CSV/NPZ/ROS bags), scenario TOML, atomic writes
``simulation``  simulated traces with known truth (featloc's own model, MuJoCo)
``detection``  mode sequence and first guesses: relaxation (Sec. II-A), hypotheses, model order
``estimation``  reference, loss, adjoints, problem, solver, localization (Sec. II-B), uncertainty
``viz``  figures, Meshcat 3D view, report
``cli``  the ``featloc`` command (imported by nothing)
"""

import os as _os
import sys as _sys

from featloc.util import ONE_BLAS_THREAD

if _os.path.basename(_sys.argv[0] if _sys.argv else "") == "featloc" and "numpy" not in _sys.modules:
    # The featloc command only: its arrays are tiny and BLAS threads only contend with each other and with
    # batch workers (measured: one detection 9.9-10.4 s with OpenBLAS's default threads, 3.4-3.7 s with one).
    # A library import leaves the user's threading alone.  Set before numpy loads, or it has no effect.
    for _var, _value in ONE_BLAS_THREAD.items():
        _os.environ.setdefault(_var, _value)

from featloc.estimation.localization import localize  # noqa: E402
from featloc.estimation.reference import make_reference  # noqa: E402
from featloc.estimation.results import Feature, LocalizationResult  # noqa: E402
from featloc.io.files import read_trace, write_trace  # noqa: E402
from featloc.io.scenario_toml import load_scenario  # noqa: E402
from featloc.io.trace import Trace  # noqa: E402
from featloc.model.robot import Robot, load_robot  # noqa: E402
from featloc.model.scenario import Scenario  # noqa: E402
from featloc.simulation.simulate import Truth, simulate_trace  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Feature", "LocalizationResult", "Robot", "Scenario", "Trace", "Truth", "load_robot", "load_scenario",
           "localize", "make_reference", "read_trace", "simulate_trace", "write_trace", "__version__"]

from featloc.moved import install as _install_moved_names  # noqa: E402

_install_moved_names()
