r"""What a robot provides to the studies and the planner: the :class:`Robot` protocol.

A robot is a plant :math:`\dot q = f(q, u, p)` with a controller
:math:`u = g(q, \xi, r, p_n)`, :math:`\dot\xi = h(q, \xi, r, p_n)` (eqs. 1-3), packaged
with what a study needs to fly it: nominal parameters, uncertainty presets, an initial
state and a controller reference from a pose, input limits, the points of the body that
collision constraints watch (eqs. 26-27), and its *position*, the output that the
validation study draws tubes for.

The position is an output :math:`y = f_y(q, p)` (3 entries, m) with the sensitivity
:math:`[\Pi_y\ \Psi_y]` of eq. (6) and (27). For a flying robot it is three state rows
(:attr:`Robot.position_rows`, and then :math:`\Pi_y` is those rows of :math:`\Pi`); for an
arm it is the tip, a function of the joint angles (``position_rows`` is ``None``).

A new robot is one class with these members; the studies (:mod:`sensitube.studies`)
and the planner take a ``Robot`` and nothing robot-specific. Robots that are rigid
bodies also give their :math:`(M, h, F)` of :math:`M(q)\dot\nu + h(q, \nu) = F(q) u + W`
(eqs. 20, 24) through :meth:`Robot.rigid_body_terms` (``None`` where the robot does not
provide them), for a momentum observer of the residual wrench :math:`W`
(:mod:`sensitube.observers.momentum`).

A robot may fly more than its own continuous controller: its ``controller_kinds``
attribute (optional; ``("continuous",)`` without it) lists the ``[controller] kind``
values of the scenarios, and :func:`sensitube.robots.with_controller` builds the robot
with one (the quadrotor's ``"indi"``, a sampled-data loop:
:mod:`sensitube.robots.quadrotor.indi`, ``docs/sampled_data.md``).

A robot that can also run the residual study of Sect. V-B is a :class:`ResidualRobot`:
``make_system(residual=True)`` appends its residual :math:`W` (eq. 24) to the plant's
parameters, nominal zero, :func:`sensitube.robots.truths.truth_model` gives its
:class:`TruthPlant`, the simulated "real" robot with the effects its model lacks, and
:meth:`ResidualRobot.residual_defaults` its :class:`ResidualDefaults`: the study's
default flights, the parameter the test flights offset, and (optionally) the robot's
own momentum model for the observer.

Implementations: :class:`sensitube.robots.tilthex.robot.TilthexRobot`,
:class:`sensitube.robots.quadrotor.QuadrotorRobot` and
:class:`sensitube.robots.urdf.URDFArm`; :func:`sensitube.robots.get_robot` builds one
by name.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..core.system import ClosedLoopSystem
from ..core.uncertainty import Uncertainty

__all__ = ["ResidualDefaults", "ResidualRobot", "Robot", "TruthPlant",
           "check_uncertainty_names"]


@runtime_checkable
class Robot(Protocol):
    """The members every robot of sensitube implements (see the module docstring).

    Attributes
    ----------
    name : str
        Short name, as the scenario's ``[robot] name`` and ``--robot`` spell it (for a
        URDF arm, the file's stem).
    pose_size : int
        Entries of a pose as the studies give it (``start``/``goal``): 6 for the
        Tilthex (x, y, z, roll, pitch, yaw), 4 for the quadrotor (x, y, z, yaw), the
        number of joints for an arm (joint angles, rad).
    position_rows : slice or None
        The state rows that are the position (world, m), or ``None`` when the position
        is an output of the state (:meth:`position`).
    velocity_rows : slice
        The state rows of the rates of motion: the linear velocity of a flying robot,
        the joint rates of an arm (the planner's default cost is their squared norm).
    uncertainty_preset : dict of str to float
        The default bound of each keyword of :meth:`uncertainty` (its names are the
        scenario's ``[uncertainty]`` keys); ``uncertainty()`` is the preset.
    uncertainty_units : dict of str to str
        What each bound of :attr:`uncertainty_preset` is (e.g. ``"fraction of
        nominal"``, ``"m, each component"``).
    default_cases : tuple of dict
        Rest-to-rest boundary conditions ``{"start": pose, "goal": pose}`` that the
        validation study flies by default (flyable within :meth:`input_bounds`).
    gains : object
        The controller gains :meth:`make_system` uses.
    input_unit : str
        The unit of the inputs ``u`` (e.g. ``"rad^2/s^2"``, ``"N m"``).
    twist_rows : slice
        The state rows of the (quasi-)velocity nu of :meth:`rigid_body_terms`.
    """

    name: str
    pose_size: int
    position_rows: slice | None
    velocity_rows: slice
    twist_rows: slice
    uncertainty_preset: dict
    uncertainty_units: dict
    default_cases: tuple
    gains: object
    input_unit: str

    def with_poles(self, position_pole: float, attitude_pole: float) -> "Robot":
        """The same robot with the controller of the ``[controller]`` table: triple real
        poles (rad/s) of the outer (position) and inner (attitude, or joint) loops."""
        ...

    def make_system(self, *, compile: bool | None = None) -> ClosedLoopSystem:
        """The closed loop (plant and controller at :attr:`gains`); ``compile`` as for
        :class:`~sensitube.ClosedLoopSystem`."""
        ...

    def nominal_parameters(self) -> np.ndarray:
        """The nominal plant parameters :math:`p_n` ``(n_p,)``."""
        ...

    def uncertainty(self, **bounds) -> Uncertainty:
        """The uncertainty preset with the ``bounds`` given by name replaced (the names of
        :attr:`uncertainty_preset`; another name is a ``ValueError`` naming it)."""
        ...

    def initial_state(self, pose) -> np.ndarray:
        """The state ``(n_q,)`` at rest at ``pose`` (:attr:`pose_size` entries)."""
        ...

    def reference(self, start, goal, duration: float):
        """A rest-to-rest controller reference ``r(t)`` from ``start`` to ``goal`` poses in
        ``duration`` s, for :meth:`ClosedLoopSystem.propagate` (``n_r`` entries)."""
        ...

    def reference_output(self, position, velocity, acceleration):
        """The controller reference ``r`` (``n_r`` entries, CasADi) from the values, rates
        and accelerations of the pose coordinates (CasADi :attr:`pose_size`-columns): the
        ``output=`` of a :class:`~sensitube.PolynomialReference` over poses, for the
        planner."""
        ...

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        r"""The actuator limits :math:`(\underline u, \overline u)`, each ``(n_u,)``."""
        ...

    def body_points(self, q, p=None):
        """World positions of the points that collision constraints watch (eqs. 26-27):
        ``3 x k`` (CasADi for CasADi ``q``, numpy ``(3, k)`` for numbers)."""
        ...

    def position(self, q, p=None):
        """The validated position :math:`y = f_y(q, p)` (3 entries, m; CasADi in, CasADi
        out), for :func:`~sensitube.output_sensitivity`."""
        ...

    def rigid_body_terms(self, q, p):
        r"""``(M, h, F)`` of :math:`M\dot\nu + h = F u + W` at ``(q, p)`` (CasADi), or
        ``None`` where the robot does not provide them."""
        ...

    def plant_dynamics(self, q, u, p):
        """The plant's state derivative :math:`f(q, u, p)` (CasADi), the ``dynamics`` of
        :meth:`make_system`'s closed loop."""
        ...


@runtime_checkable
class TruthPlant(Protocol):
    """A simulated "real" robot for the residual study: the robot's nominal model plus
    effects it lacks (:mod:`sensitube.robots.tilthex.truth`,
    :mod:`sensitube.robots.quadrotor.truth`, :mod:`sensitube.robots.urdf.truth`), in
    closed loop with the robot's *nominal* controller."""

    def closed_loop(self, robot, *, compile: bool | None = None) -> ClosedLoopSystem:
        """The truth plant with ``robot``'s nominal controller at its gains; its
        parameters are the robot's (without the residual), ``p`` the plant's and
        ``p_controller`` the controller's; the controller sees the robot's states."""
        ...

    def initial_state(self, robot, q0, p=None) -> np.ndarray:
        """Truth states ``(B, n_truth)`` from robot states at rest ``q0 (B, n_q)``."""
        ...

    def measured(self, q) -> np.ndarray:
        """The robot states ``(..., n_q)`` of truth states ``(..., n_truth)`` (what the
        observer and the tubes see)."""
        ...

    def residual(self, robot, q, u, p) -> np.ndarray:
        """The truth's actual residual ``(..., n_w)`` w.r.t. the nominal model along
        truth states and commanded inputs, at the plant's parameters ``p``."""
        ...

    def as_dict(self) -> dict:
        """The truth's settings as plain data (for ``summary.json``)."""
        ...


@dataclass(frozen=True)
class ResidualDefaults:
    r"""A robot's defaults of the residual study (SI units; poses in the robot's
    :attr:`Robot.pose_size` layout), given by :meth:`ResidualRobot.residual_defaults`.

    ``calibration`` are the calibration moves and ``flight`` the test move (each
    ``{"start": pose, "goal": pose}``), flown for ``duration`` s and held ``hold`` s on
    steps of ``dt`` s; ``observer_gain`` is :math:`K_O` (1/s) and ``initial_position``
    the bound on each initial-position row (unit ``initial_position_unit``).

    ``offset_parameter`` names the parameter whose offset the test flights carry
    (``mass_offsets``), ``offset_in`` says whether the controller (``"controller"``) or
    the plant (``"plant"``) carries it, ``offset_nominal`` is its nominal value, and
    :attr:`mass_bound` the tubes' bound on the plant's value of it
    (:meth:`mass_bound_for` the default offsets).

    ``momentum`` is the robot's own observer model, where it has one: a function of no
    argument returning the CasADi function ``(q, u, p) -> (p_g, sigma)`` of the
    momentum observer (:mod:`sensitube.observers.momentum`; the Tilthex's closed form).
    ``None``: the generic one, by automatic differentiation of the robot's
    :math:`(M, h, F)` (:func:`sensitube.observers.momentum.rigid_body_momentum`)."""

    calibration: tuple
    flight: dict
    mass_offsets: tuple
    offset_parameter: str
    offset_in: str
    offset_nominal: float
    duration: float
    hold: float
    dt: float
    observer_gain: float
    initial_position: float
    initial_position_unit: str
    momentum: Callable | None = None

    def mass_bound_for(self, offsets) -> float:
        r"""The smallest symmetric bound on the plant's value of the offset parameter that
        holds every flight of ``offsets``: :math:`\max_k |\delta_k|` for offsets the plant
        carries, and for offsets of the controller the plant equivalents
        :math:`\max_k |\delta_k|\, m_n / (m_n + \delta_k)`
        (:mod:`sensitube.studies.residual_setup`; the Tilthex's -150 g give 161.5 g)."""
        if self.offset_in == "plant":
            return max((abs(float(d)) for d in offsets), default=0.0)
        m = self.offset_nominal
        return max((abs(float(d)) * m / (m + float(d)) for d in offsets), default=0.0)

    @property
    def mass_bound(self) -> float:
        """The tubes' bound for the default offsets (:meth:`mass_bound_for`)."""
        return self.mass_bound_for(self.mass_offsets)


@runtime_checkable
class ResidualRobot(Robot, Protocol):
    r"""A :class:`Robot` with what the residual study needs besides :math:`(M, h, F)`.

    Attributes
    ----------
    residual_names, residual_units : tuple of str
        The residual :math:`W` of ``make_system(residual=True)``, in the frames of
        :meth:`Robot.rigid_body_terms` (a flying robot's force in the world frame and
        moment in the body frame; an arm's joint torques).
    """

    residual_names: tuple
    residual_units: tuple

    def make_system(self, *, compile: bool | None = None,
                    residual: bool = False) -> ClosedLoopSystem:
        """:meth:`Robot.make_system`; with ``residual`` the residual :math:`W` is appended
        to the parameters (plant only, nominal 0)."""
        ...

    def nominal_parameters(self, residual: bool = False) -> np.ndarray:
        """The nominal parameters, with ``residual`` zeros appended for :math:`W`."""
        ...

    def residual_defaults(self) -> ResidualDefaults:
        """The residual study's defaults for this robot (its flights, offset parameter
        and, where it has one, its observer model); a ``ValueError`` naming the robot
        where it has no residual study (e.g. an arm without a payload parameter)."""
        ...


def check_uncertainty_names(robot_name: str, preset: dict, bounds: dict) -> dict:
    """``preset`` updated by ``bounds``; a ``ValueError`` naming the first key of
    ``bounds`` that is not a preset name, or a bound that is not a finite number >= 0."""
    unknown = sorted(set(bounds) - set(preset))
    if unknown:
        raise ValueError(f"{unknown[0]}: not an uncertainty of the {robot_name} (allowed: "
                         f"{', '.join(sorted(preset))})")
    values = {**preset, **bounds}
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not np.isfinite(value) or value < 0:
            raise ValueError(f"{key}: must be a finite number >= 0, got {value!r}")
    return values
