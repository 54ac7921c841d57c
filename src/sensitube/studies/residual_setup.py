r"""What the residual study (:mod:`sensitube.studies.residual`) needs of a robot.

The study of Sect. V-B runs on any :class:`~sensitube.robots.base.Robot` that has

* rigid-body terms :math:`(M, h, F)` (:meth:`Robot.rigid_body_terms`), for the momentum
  observer of :mod:`sensitube.observers.momentum`;
* a residual input: ``make_system(residual=True)`` appends the residual
  :math:`W_{residual}` of eq. (24) to the plant's parameters (nominal 0;
  :attr:`residual_names`, :attr:`residual_units`), so that :math:`\Pi, \Psi` with
  respect to it give the tubes of W_residual, as a constant or as a bounded signal;
* a truth model (:func:`sensitube.robots.truths.truth_model`, a
  :class:`~sensitube.robots.base.TruthPlant`): the simulated "real" robot with the
  effects its model lacks;
* its defaults, :meth:`~sensitube.robots.base.ResidualRobot.residual_defaults` (a
  :class:`~sensitube.robots.base.ResidualDefaults`: the default flights, the parameter
  the test flights offset and, where the robot has one, its own momentum model for the
  observer).

The Tilthex (:mod:`sensitube.robots.tilthex`), the quadrotor
(:mod:`sensitube.robots.quadrotor`) and URDF arms (:mod:`sensitube.robots.urdf`) have
all four. :class:`ResidualSetup` gathers what the study does with them;
:func:`residual_defaults` gives a robot's defaults. Nothing here is particular to one
robot.

The mass offset of the test flights
-----------------------------------
The paper flies its test trajectory with the *controller's* mass off. For the flying
robots (the Tilthex and the quadrotor, with a nominal CoM at the body origin) the mass
enters the closed loop only through the ratio :math:`m_c / m_p` (see
:mod:`sensitube.studies.residual`), so a controller offset :math:`\delta` is exactly the
plant offset :math:`-\delta\, m_n / (m_n + \delta)`, and the tubes' plant-mass bound
covers it. For an arm the analogue is the payload its controller assumes wrong: the arm
carries :math:`m_{L,n} + \delta` while the computed torque assumes :math:`m_{L,n}`. A
payload offset is not a reparametrisation of the controller (the payload enters
:math:`M` and :math:`h` at every joint), so for the arm the offset is put in the
*plant* (the truth carries it), exactly the quantity the tube's payload bound is on.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np

from ..core.trajectory import output_sensitivity
from ..core.uncertainty import Uncertainty
from ..observers.momentum import estimate_rigid_body_residual, rigid_body_momentum
from ..robots.base import ResidualDefaults
from ..robots.truths import truth_model

__all__ = ["ResidualDefaults", "ResidualSetup", "residual_defaults", "residual_setup"]


def residual_defaults(robot) -> ResidualDefaults:
    """The residual study's defaults for ``robot``: its
    :meth:`~sensitube.robots.base.ResidualRobot.residual_defaults` (the Tilthex's are
    those of Sect. V-B; the others are ours, sized to the robot and flyable within its
    input limits: the tests check it). A robot without them is a ValueError naming it."""
    own = getattr(robot, "residual_defaults", None)
    if own is None:
        raise ValueError(f"robot: {getattr(robot, 'name', robot)!r} has no residual study "
                         "(it needs (M, h, F), a residual input, a truth model and "
                         "residual_defaults(): the tilthex, the quadrotor and URDF arms have "
                         "them)")
    return own()


class ResidualSetup:
    """A robot, its truth model and what the residual study does with them.

    ``compile`` is passed to every :class:`~sensitube.ClosedLoopSystem` made (``False``:
    CasADi's virtual machine, no kernel build)."""

    def __init__(self, robot, truth=None, *, compile: bool | None = None):
        for member in ("rigid_body_terms", "residual_names"):
            if not hasattr(robot, member):
                raise ValueError(f"robot: {getattr(robot, 'name', robot)!r} has no residual "
                                 f"study (it lacks {member})")
        self.robot = robot
        self.truth = truth_model(robot) if truth is None else truth
        self.compile = compile
        self.defaults = residual_defaults(robot)
        names = tuple(self.nominal_system(False).parameter_names)
        if self.defaults.offset_parameter not in names:
            raise ValueError(f"robot: {robot.name!r} has no parameter "
                             f"{self.defaults.offset_parameter!r} to offset")
        self.offset_index = names.index(self.defaults.offset_parameter)

    # ---------------------------------------------------------------- layout
    @property
    def residual_names(self) -> tuple[str, ...]:
        return tuple(self.robot.residual_names)

    @property
    def residual_units(self) -> tuple[str, ...]:
        return tuple(self.robot.residual_units)

    @property
    def n_parameters(self) -> int:
        """Entries of the plant's parameters without the residual."""
        return self.nominal_system(False).n_p

    @property
    def residual_indices(self) -> list[int]:
        """Indices of the residual in the parameters of ``nominal_system(True)``."""
        return list(range(self.n_parameters, self.n_parameters + len(self.residual_names)))

    @property
    def initial_rows(self) -> slice:
        """The state rows the initial-position bound is on: the position of a flying
        robot (m), the joint angles of an arm (rad)."""
        rows = self.robot.position_rows
        return rows if rows is not None else slice(0, self.robot.pose_size)

    @property
    def initial_size(self) -> int:
        rows = self.initial_rows
        return rows.stop - rows.start

    # ---------------------------------------------------------------- systems
    @cached_property
    def _systems(self) -> dict:
        return {}

    def nominal_system(self, residual: bool = False):
        """The robot in closed loop (with the residual parameters when ``residual``)."""
        if residual not in self._systems:
            self._systems[residual] = self.robot.make_system(compile=self.compile,
                                                             residual=residual)
        return self._systems[residual]

    def truth_system(self):
        """The truth in closed loop with the robot's nominal controller."""
        if "truth" not in self._systems:
            self._systems["truth"] = self.truth.closed_loop(self.robot, compile=self.compile)
        return self._systems["truth"]

    def nominal_parameters(self, residual: bool = False) -> np.ndarray:
        return self.robot.nominal_parameters(residual)

    def start_state(self, pose) -> np.ndarray:
        return self.robot.initial_state(pose)

    def reference(self, trajectory: dict, duration: float):
        return self.robot.reference(trajectory["start"], trajectory["goal"], duration)

    # ---------------------------------------------------------------- flights
    def offset_parameters(self, offsets: np.ndarray):
        """``(p_plant (F, n_p), p_controller (F, n_p), equivalent (F,))`` of the test
        flights with these offsets of the offset parameter, and each flight's
        equivalent offset of the *plant's* value (module docstring)."""
        p = self.nominal_parameters()
        plant, controller = np.tile(p, (offsets.size, 1)), np.tile(p, (offsets.size, 1))
        nominal = p[self.offset_index]
        if self.defaults.offset_in == "controller":
            controller[:, self.offset_index] += offsets
            equivalent = -offsets * nominal / (nominal + offsets)
        else:
            plant[:, self.offset_index] += offsets
            equivalent = offsets.copy()
        return plant, controller, equivalent

    def check_offsets(self, offsets) -> np.ndarray:
        """The offsets as an array; a ValueError when one would make the parameter
        negative (a mass at least as large as the nominal, in magnitude)."""
        offsets = np.asarray(offsets, dtype=float).reshape(-1)
        nominal = self.nominal_parameters()[self.offset_index]
        if offsets.size == 0:
            raise ValueError("mass_offsets must list at least one flight")
        if not np.all(np.isfinite(offsets)) or np.any(np.abs(offsets) >= nominal):
            raise ValueError(f"mass offsets must be smaller than the mass {nominal} kg in "
                             f"magnitude, got {offsets.tolist()}")
        return offsets

    def positions(self, q) -> np.ndarray:
        """The validated position ``(..., 3)`` (m) of measured states ``(..., n_q)``."""
        q = np.asarray(q)
        rows = self.robot.position_rows
        if rows is not None:
            return q[..., rows]
        lead = q.shape[:-1]
        flat = q.reshape(-1, q.shape[-1])
        values = np.array(self._position_function.map(flat.shape[0])(flat.T)).T
        return values.reshape(lead + (3,))

    @cached_property
    def _position_function(self) -> ca.Function:
        q = ca.SX.sym("q", self.nominal_system(False).n_q)
        return ca.Function("position", [q], [self.robot.position(q)])

    def observe(self, q, u, dt: float, gain: float, p) -> np.ndarray:
        """The momentum observer's estimate of :math:`W_{residual}` along measured states
        ``q (..., N+1, n_q)`` and commanded inputs
        (:func:`~sensitube.observers.momentum.estimate_rigid_body_residual`), with the
        robot's own momentum model where its defaults give one (the Tilthex's closed
        form), else its :math:`(M, h, F)` differentiated
        (:func:`~sensitube.observers.momentum.rigid_body_momentum`)."""
        return estimate_rigid_body_residual(self._momentum, q, u, p, dt, gain)

    @cached_property
    def _momentum(self) -> ca.Function:
        if self.defaults.momentum is not None:
            return self.defaults.momentum()
        system = self.nominal_system(False)
        return rigid_body_momentum(self.robot, system.n_u, system.n_p)

    def true_residual(self, q, u, p) -> np.ndarray:
        """The truth's actual residual along truth states ``q`` and commanded ``u``."""
        return self.truth.residual(self.robot, q, u, p)

    # ---------------------------------------------------------------- tubes
    def uncertainty(self, mass_bound: float, residual_bounds, initial: float) -> Uncertainty:
        """The constant set of the tubes over the parameters of ``nominal_system(True)``:
        the offset parameter within ``mass_bound``, the residual within
        ``residual_bounds`` (zeros: left out) and each initial-position row within
        ``initial``."""
        system = self.nominal_system(True)
        bounds = np.zeros(system.n_p)
        bounds[self.offset_index] = mass_bound
        bounds[self.residual_indices] = residual_bounds
        initial_bounds = np.zeros(system.n_q)
        initial_bounds[self.initial_rows] = initial
        return Uncertainty(bounds, initial_bounds)

    def position_tube(self, uncertainty: Uncertainty, nominal) -> np.ndarray:
        """The position tube ``(N+1, 3)`` of a constant set along the propagated nominal
        (state rows for a flying robot, the output :math:`[\\Pi_y\\ \\Psi_y]` of the
        arm's tip, eqs. 6 and 27)."""
        rows = self.robot.position_rows
        if rows is not None:
            return uncertainty.state_tubes(nominal)[:, rows]
        return uncertainty.output_tubes(output_sensitivity(nominal, self.robot.position))

    def signal_position_radius(self, signal, nominal) -> np.ndarray:
        """The position radius ``(N+1, 3)`` of a bounded signal along the nominal."""
        system = self.nominal_system(True)
        rows = self.robot.position_rows
        if rows is not None:
            return signal.state_radius(system, nominal)[:, rows]
        return signal.output_radius(system, nominal, self.robot.position)


def residual_setup(robot=None, truth=None, *, compile: bool | None = None) -> ResidualSetup:
    """:class:`ResidualSetup` of ``robot`` (default the Tilthex, the registry's default)."""
    if robot is None:
        from ..robots import get_robot

        robot = get_robot()
    return ResidualSetup(robot, truth, compile=compile)
