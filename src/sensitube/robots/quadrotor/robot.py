"""The quadrotor behind :class:`sensitube.robots.base.Robot` (:class:`QuadrotorRobot`):
its worked cases, uncertainty preset and units."""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from ...core.system import ClosedLoopSystem
from ..base import ResidualDefaults, check_uncertainty_names
from .model import (
    DEFAULT_GAINS,
    NOMINAL_MODEL,
    POSITION_ROWS,
    RESIDUAL_WRENCH_NAMES,
    QuadrotorGains,
    QuadrotorModel,
    dynamics,
    hover_state,
    input_bounds,
    make_system,
    nominal_parameters,
    rigid_body_terms,
    rotor_positions,
    uncertainty,
)
from .reference import FlatReference, flat_state, reference

__all__ = ["DEFAULT_CASES", "UNCERTAINTY_PRESET", "UNCERTAINTY_UNITS", "QuadrotorRobot"]

#: Rest-to-rest cases (x, y, z, yaw in m and rad) of the validation study: the Tilthex's
#: moves of 1.1-1.6 m in 3 s with their yaw, without roll and pitch (not flat outputs).
DEFAULT_CASES = (
    {"start": [0.0, 0.0, 1.0, 0.0], "goal": [1.0, 0.5, 1.5, 0.5]},
    {"start": [0.0, 0.0, 1.0, 0.0], "goal": [-0.8, 0.8, 1.3, -0.6]},
    {"start": [1.0, -1.0, 2.0, 0.3], "goal": [0.5, 0.0, 1.5, -0.3]},
)
#: The bounds of :func:`physical_uncertainty`, by keyword.
UNCERTAINTY_PRESET = {"mass": 0.10, "inertia": 0.10, "com": 0.005, "thrust_coeff": 0.10,
                      "drag_coeff": 0.10, "arm_length": 0.02, "initial_position": 0.15}
UNCERTAINTY_UNITS = {"mass": "fraction of nominal", "inertia": "fraction of nominal",
                     "com": "m, each component", "thrust_coeff": "fraction of nominal",
                     "drag_coeff": "fraction of nominal", "arm_length": "fraction of nominal",
                     "initial_position": "m, each component"}


@dataclass(frozen=True)
class QuadrotorRobot:
    """The quadrotor behind :class:`sensitube.robots.base.Robot`: poses ``(x, y, z, yaw)``,
    flat references (:func:`reference`), the four rotor centres as body points, the
    position rows ``0:3``, the :math:`(M, h, F)` of :func:`rigid_body_terms`, and the
    residual wrench of ``make_system(residual=True)`` (:attr:`residual_names`)."""

    gains: QuadrotorGains = DEFAULT_GAINS
    model: QuadrotorModel = NOMINAL_MODEL
    name = "quadrotor"
    pose_size = 4
    position_rows = POSITION_ROWS
    velocity_rows = slice(12, 15)
    twist_rows = slice(12, 18)  # (p dot, omega)
    uncertainty_preset = UNCERTAINTY_PRESET
    uncertainty_units = UNCERTAINTY_UNITS
    default_cases = DEFAULT_CASES
    input_unit = "rad^2/s^2"
    residual_names = RESIDUAL_WRENCH_NAMES
    residual_units = ("N", "N", "N", "N m", "N m", "N m")
    #: The ``[controller] kind`` values the quadrotor flies: this continuous geometric
    #: controller and the sampled-data INDI of :mod:`sensitube.robots.quadrotor.indi`
    #: (:func:`sensitube.robots.with_controller` builds either).
    controller_kinds = ("continuous", "indi")

    def with_poles(self, position_pole: float, attitude_pole: float) -> "QuadrotorRobot":
        return replace(self, gains=QuadrotorGains.critically_damped(position_pole, attitude_pole))

    def make_system(self, *, compile: bool | None = None,
                    residual: bool = False) -> ClosedLoopSystem:
        return make_system(model=self.model, gains=self.gains, compile=compile,
                           residual=residual)

    def nominal_parameters(self, residual: bool = False) -> np.ndarray:
        return nominal_parameters(residual, model=self.model)

    def residual_defaults(self) -> ResidualDefaults:
        """The residual study's defaults: the Tilthex's test and calibration moves in
        (x, y, z, yaw), and +-7 % of the mass (the Tilthex's 150 g of 2.1 kg) in the
        controller: +-30 and +-50 g of 716 g; the observer by automatic differentiation
        of :func:`rigid_body_terms`."""
        return ResidualDefaults(
            calibration=(
                {"start": [0.0, 0.0, 1.0, 0.0], "goal": [-1.5, 1.0, 1.5, -0.5]},
                {"start": [0.0, 0.0, 1.5, 0.0], "goal": [1.0, 1.5, 1.0, 0.8]},
                {"start": [1.0, -1.0, 1.0, 0.3], "goal": [-0.5, -1.5, 2.0, -0.4]},
                {"start": [0.0, 0.0, 1.0, 0.0], "goal": [0.3, -0.2, 1.2, 1.0]},
            ),
            flight={"start": [0.0, 0.0, 1.0, 0.0], "goal": [1.5, -1.0, 1.8, 0.4]},
            mass_offsets=(0.0, -0.03, 0.03, -0.05, 0.05),
            offset_parameter="m", offset_in="controller", offset_nominal=self.model.mass,
            duration=3.0, hold=1.0, dt=0.01,
            observer_gain=20.0, initial_position=0.005, initial_position_unit="m")

    def uncertainty(self, **bounds):
        return uncertainty(**check_uncertainty_names(self.name, UNCERTAINTY_PRESET, bounds),
                           model=self.model)

    def initial_state(self, pose) -> np.ndarray:
        return hover_state(pose)

    def reference(self, start, goal, duration: float) -> FlatReference:
        return reference(start, goal, duration, model=self.model)

    def reference_output(self, position, velocity, acceleration):
        """The 16 entries of :data:`REFERENCE_NAMES` from (x, y, z, yaw) with its rates and
        accelerations: the attitude feed-forward of :func:`flat_state` without jerk and
        snap (a polynomial reference over poses gives neither), i.e. the body rates of the
        yaw motion only; the attitude loop corrects the rest."""
        zero = ca.DM.zeros(3)
        _, omega, domega = flat_state(acceleration[0:3], zero, zero, position[3], velocity[3],
                                      acceleration[3], gravity=self.model.gravity)
        return ca.vertcat(position[0:3], velocity[0:3], acceleration[0:3], position[3],
                          omega, domega)

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return input_bounds(model=self.model)

    def body_points(self, q, p=None):
        """The four rotor centres (3 x 4), :func:`rotor_positions`."""
        return rotor_positions(q, p, model=self.model)

    def position(self, q, p=None):
        return q[POSITION_ROWS]

    def rigid_body_terms(self, q, p):
        """``(M, h, F)``: :func:`rigid_body_terms` of the nominal model."""
        return rigid_body_terms(q, p)

    def plant_dynamics(self, q, u, p):
        """:func:`dynamics` of the nominal model."""
        return dynamics(q, u, p)
