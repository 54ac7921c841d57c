r"""The Tilthex as a :class:`~sensitube.robots.base.Robot` (paper Sect. IV).

A thin layer over :mod:`.model` and :mod:`.reference`: the system factory with the
robot's gains, the uncertainty preset of Sect. V-A, hover states and full-pose
rest-to-rest references from ``[x, y, z, roll, pitch, yaw]`` poses, the six propeller
centres for collision constraints, the position rows ``0:3`` and the rigid-body terms
:math:`(M, h, F)` of eq. (20).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from ..base import ResidualDefaults, check_uncertainty_names
from . import model
from .momentum import momentum_function
from .reference import body_rates_from_rpy, rest_to_rest

__all__ = ["DEFAULT_CASES", "RESIDUAL_DEFAULTS", "TilthexRobot"]

#: Three rest-to-rest cases [x, y, z, roll, pitch, yaw] (m, rad) of our choosing for the
#: validation study: moves of 1.1-1.6 m in 3 s (peak reference acceleration about
#: 0.9 m/s^2), which leave the controller the thrust margin to correct the 0.15 m
#: initial-position errors of Sect. V-A.
DEFAULT_CASES = (
    {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [1.0, 0.5, 1.5, 0.0, 0.0, 0.5]},
    {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [-0.8, 0.8, 1.3, 0.05, -0.05, -0.6]},
    {"start": [1.0, -1.0, 2.0, 0.0, 0.0, 0.3], "goal": [0.5, 0.0, 1.5, -0.05, 0.05, -0.3]},
)

#: The uncertainty of Sect. V-A, by the keywords of :func:`model.uncertainty`.
PRESET = {"mass": 0.10, "thrust_coeff": 0.10, "drag_coeff": 0.10, "tilt": 0.10,
          "com": 0.01, "initial_position": 0.15}
UNITS = {"mass": "fraction of nominal", "thrust_coeff": "fraction of nominal",
         "drag_coeff": "fraction of nominal", "tilt": "fraction of nominal",
         "com": "m, each component", "initial_position": "m, each component"}

#: The residual study's defaults (Sect. V-B): four calibration moves (other directions,
#: heights and yaw turns than the test flight, at similar speeds), the test flight of
#: Fig. 3 (on the nominal model its propellers stay within 185-436 rad/s, limits
#: 100-600), the controller mass offsets of the five flights (kg), and the closed-form
#: momentum of :mod:`.momentum` for the observer. The trajectories, the initial-position
#: bound and the observer gain are ours: the paper gives none.
RESIDUAL_DEFAULTS = ResidualDefaults(
    calibration=(
        {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [-1.5, 1.0, 1.5, 0.0, 0.0, -0.5]},
        {"start": [0.0, 0.0, 1.5, 0.0, 0.0, 0.0], "goal": [1.0, 1.5, 1.0, 0.04, 0.04, 0.8]},
        {"start": [1.0, -1.0, 1.0, 0.0, 0.0, 0.3],
         "goal": [-0.5, -1.5, 2.0, -0.05, 0.03, -0.4]},
        {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [0.3, -0.2, 1.2, 0.0, 0.0, 1.0]},
    ),
    flight={"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            "goal": [1.5, -1.0, 1.8, 0.03, -0.03, 0.4]},
    mass_offsets=(0.0, -0.08, 0.08, -0.15, 0.15),
    offset_parameter="m", offset_in="controller", offset_nominal=model.NOMINAL_MODEL.mass,
    duration=3.0, hold=1.0, dt=0.01,
    observer_gain=20.0, initial_position=0.005, initial_position_unit="m",
    momentum=momentum_function)


@dataclass(frozen=True)
class TilthexRobot:
    """The Tilthex of :mod:`sensitube.robots.tilthex` behind the :class:`Robot` protocol."""

    gains: model.TilthexGains = model.DEFAULT_GAINS
    name = "tilthex"
    pose_size = 6
    position_rows = model.STATE_SLICES["position"]
    velocity_rows = model.STATE_SLICES["velocity"]
    twist_rows = slice(12, 18)  # (p dot, omega)
    uncertainty_preset = PRESET
    uncertainty_units = UNITS
    default_cases = DEFAULT_CASES
    input_unit = "rad^2/s^2"
    residual_names = model.RESIDUAL_WRENCH_NAMES
    residual_units = ("N", "N", "N", "N m", "N m", "N m")

    def with_poles(self, position_pole: float, attitude_pole: float) -> "TilthexRobot":
        return replace(self, gains=model.TilthexGains.critically_damped(position_pole,
                                                                       attitude_pole))

    def make_system(self, *, compile: bool | None = None, residual: bool = False):
        return model.make_system(residual_wrench=residual, gains=self.gains, compile=compile)

    def nominal_parameters(self, residual: bool = False) -> np.ndarray:
        return model.nominal_parameters(residual)

    def residual_defaults(self) -> ResidualDefaults:
        """:data:`RESIDUAL_DEFAULTS`."""
        return RESIDUAL_DEFAULTS

    def uncertainty(self, **bounds):
        return model.uncertainty(**check_uncertainty_names(self.name, PRESET, bounds))

    def initial_state(self, pose) -> np.ndarray:
        pose = np.asarray(pose, dtype=float).reshape(-1)
        if pose.size != self.pose_size:
            raise ValueError(f"pose must have 6 entries (x, y, z, roll, pitch, yaw), "
                             f"got {pose.size}")
        return model.hover_state(pose[:3], pose[3:])

    def reference(self, start, goal, duration: float):
        return rest_to_rest(start, goal, duration)

    def reference_output(self, position, velocity, acceleration):
        r""":math:`r = [p_r, \dot p_r, \ddot p_r, \phi_r, \omega_r, \dot\omega_r]` with the
        body rates of :func:`body_rates_from_rpy` (the layout of :mod:`.reference`)."""
        omega, domega = body_rates_from_rpy(position[3:6], velocity[3:6], acceleration[3:6])
        return ca.vertcat(position[0:3], velocity[0:3], acceleration[0:3], position[3:6],
                          omega, domega)

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return model.input_bounds()

    def body_points(self, q, p=None):
        """The six propeller centres (3 x 6), :func:`model.propeller_positions`."""
        return model.propeller_positions(q, p)

    def position(self, q, p=None):
        return q[self.position_rows]

    def rigid_body_terms(self, q, p):
        """``(M, h, F)`` of eq. (20): :func:`model.mass_matrix`, :func:`model.bias_wrench`
        and :func:`model.input_wrench_matrix` (twist :math:`\\nu = (\\dot p, \\omega)`)."""
        return (model.mass_matrix(q, p), model.bias_wrench(q, p),
                model.input_wrench_matrix(q, p))

    def plant_dynamics(self, q, u, p):
        """:func:`model.dynamics` (eqs. 19-22, 24)."""
        return model.dynamics(q, u, p)

