"""featloc: detect and localize surface features from a robot finger's joint kinematics.

Implements "Feature Localization Using Kinematics and Impulsive Hybrid Optimization": impulsive hybrid
least squares over impulse times tau and velocity impulses delta with first- and second-order adjoints.
Data flow: scenario + trace -> measurement (reference) -> localization -> features -> report.
"""

from .localization import Feature, LocalizationResult, localize
from .measurement import Trace, make_reference, read_trace, write_trace
from .robot import Robot, load_robot
from .scenario import Scenario, load_scenario
from .simulation import Truth, simulate_trace

__version__ = "0.1.0"
__all__ = ["Feature", "LocalizationResult", "Robot", "Scenario", "Trace", "Truth", "load_robot", "load_scenario",
           "localize", "make_reference", "read_trace", "simulate_trace", "write_trace", "__version__"]
