"""sensitube: closed-loop state sensitivity tubes for uncertain robots.

Implements and extends Afifi et al., "Safe and Robust Planning for Uncertain Robots:
A Closed-Loop State Sensitivity Approach", RA-L 2024.
"""

from importlib.metadata import PackageNotFoundError, version

from .sampling import WorstCase, linear_worst_case, sample_ellipsoid
from .signals import BoundedSignal
from .system import ClosedLoopSystem, DivergenceError, stage_times
from .trajectory import OutputSensitivity, Trajectory, output_sensitivity
from .tubes import Uncertainty, legacy_tube_radius, tube_radius

try:
    __version__ = version("sensitube")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "BoundedSignal",
    "ClosedLoopSystem",
    "DivergenceError",
    "OutputSensitivity",
    "Trajectory",
    "Uncertainty",
    "WorstCase",
    "legacy_tube_radius",
    "linear_worst_case",
    "output_sensitivity",
    "sample_ellipsoid",
    "stage_times",
    "tube_radius",
    "__version__",
]
