"""featloc: detect and localize surface features from a robot finger's joint kinematics.

Implements "Feature Localization Using Kinematics and Impulsive Hybrid Optimization": impulsive hybrid
least squares over impulse times tau and velocity impulses delta with first- and second-order adjoints.
Data flow: scenario + trace -> measurement (reference) -> localization -> features -> report.
"""

import os as _os
import sys as _sys

# one BLAS thread: the featloc command sets it for itself (below), featloc.batch for its worker processes
ONE_BLAS_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

if _os.path.basename(_sys.argv[0] if _sys.argv else "") == "featloc" and "numpy" not in _sys.modules:
    # The featloc command only: its arrays are tiny and BLAS threads only contend with each other and with
    # batch workers (measured: one detection 9.9-10.4 s with OpenBLAS's default threads, 3.4-3.7 s with one).
    # A library import leaves the user's threading alone.  Set before numpy loads, or it has no effect.
    for _var, _value in ONE_BLAS_THREAD.items():
        _os.environ.setdefault(_var, _value)

from .localization import Feature, LocalizationResult, localize  # noqa: E402
from .measurement import Trace, make_reference, read_trace, write_trace  # noqa: E402
from .robot import Robot, load_robot  # noqa: E402
from .scenario import Scenario, load_scenario  # noqa: E402
from .simulation import Truth, simulate_trace  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Feature", "LocalizationResult", "Robot", "Scenario", "Trace", "Truth", "load_robot", "load_scenario",
           "localize", "make_reference", "read_trace", "simulate_trace", "write_trace", "__version__"]
