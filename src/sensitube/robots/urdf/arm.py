"""A URDF arm behind :class:`sensitube.robots.base.Robot` (:class:`URDFArm`), and the
preset of an arm without a worked setting: sized to the arm, then checked at the
vertices of its set (:func:`_stable_preset`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from ...core.system import ClosedLoopSystem
from ..base import ResidualDefaults, check_uncertainty_names
from .builtin import BUILT_IN_ARMS, UNCERTAINTY_PRESET
from .factory import closed_loop, make_urdf_system, residual_names
from .files import example_robot_path
from .model import DEFAULT_GAINS, ComputedTorqueGains, JointReference, URDFRobot

UNCERTAINTY_UNITS = {"payload_mass": "kg", "payload_com": "m, each component",
                     "friction": "fraction of nominal", "link_mass": "fraction of nominal",
                     "initial_joint": "rad, each joint"}
_BLOCK_OF = {"payload_mass": "payload_mass", "payload_com": "payload_com",
             "friction": "friction", "link_mass": "link_masses"}


def _default_cases(robot: URDFRobot) -> tuple:
    """One move for an arm without a worked case: from the middle of each joint's range
    (0 where a side is unbounded) by +0.5 rad (or back by 0.5 rad where that leaves the
    range)."""
    lower, upper = robot.position_limits
    bounded = np.isfinite(lower) & np.isfinite(upper)
    start = np.where(bounded, 0.5 * (np.where(bounded, lower, 0.0) + np.where(bounded, upper, 0.0)),
                     0.0)
    start = np.clip(start, lower, upper)
    goal = np.where(start + 0.5 <= upper, start + 0.5, start - 0.5)
    return ({"start": start.tolist(), "goal": goal.tolist()},)


def _arm_preset(robot: URDFRobot, pose, gains: ComputedTorqueGains = DEFAULT_GAINS) -> dict:
    r"""The preset of a held-out arm: 50 % on its nominal payload, 2 cm on the payload's CoM,
    5 % on each link's mass, 2 mrad on each initial joint, and on the friction the
    fraction :math:`f = \min(0.5,\ \tfrac14 K_D \min_j M_{jj}/d_j)` at ``pose``.

    The controller cancels its nominal friction :math:`d_j`, so a shortfall :math:`f d_j`
    acts as negative damping :math:`f d_j / M_{jj}` on joint ``j``, which must stay well
    below :math:`K_D` (a small arm's wrist has :math:`M_{jj} \sim 10^{-4}` kg m^2: the
    UR5's 50 % diverge there within 0.05 s)."""
    blocks = robot._blocks
    payload = robot.nominal[blocks["payload_mass"]][0] if "payload_mass" in blocks else 0.0
    preset = {"payload_mass": float(0.5 * payload), "payload_com": 0.02, "friction": 0.5,
              "link_mass": 0.05, "initial_joint": 0.002}
    if "friction" in robot._blocks:
        n = robot.n_joints
        M, _, _ = robot.numeric_terms(np.asarray(pose, dtype=float), np.zeros(n), robot.nominal)
        damping = robot.nominal[robot._blocks["friction"]]
        preset["friction"] = float(min(0.5, 0.25 * gains.derivative * np.min(np.diag(M) / damping)))
    return preset


#: The vertex check of :func:`_stable_preset`: the move's duration (s), the step (s), the
#: random vertices beside the 2 m axis ends, their seed, the joint error (rad) that
#: counts as diverged, and the most halvings.
STABILITY_CHECK = {"duration": 3.0, "dt": 0.01, "random_vertices": 8, "seed": 0,
                   "diverged_error": 1.0, "halvings": 6}


def _diverges(system, robot: URDFRobot, uncertainty, case: dict, check: dict) -> bool:
    """Whether the closed loop at some vertex of ``uncertainty``'s set diverges on
    ``case`` (controller at the nominal): the ends of the 2 m semi-axes and
    ``check["random_vertices"]`` seeded sign vectors, each projected onto the set
    (:meth:`UncertaintySet.project_normalised`: on the ellipsoid's surface, a box's
    corner). A run diverges when it turns non-finite or a joint strays more than
    ``check["diverged_error"]`` from the reference at some step."""
    from ...core.system import DivergenceError

    axes = uncertainty.semi_axes
    active = np.flatnonzero(axes)
    signs = np.sign(np.random.default_rng(check["seed"]).standard_normal(
        (check["random_vertices"], active.size)))
    eye = np.eye(active.size)
    sigma = np.zeros((2 * active.size + len(signs), axes.size))
    sigma[:, active] = np.vstack([eye, -eye, signs])
    delta = uncertainty.uncertainty_set.project_normalised(sigma) * axes
    n_p, n = robot.nominal.size, robot.n_joints
    steps = int(round(check["duration"] / check["dt"]))
    reference = robot.reference(case["start"], case["goal"], check["duration"])
    q0 = robot.rest_state(case["start"])
    try:
        run = system.simulate(q0 + delta[:, n_p:], robot.nominal + delta[:, :n_p], reference,
                              check["dt"], steps, p_controller=robot.nominal)
    except DivergenceError:
        return True
    error = run.q[:, :, :n] - reference.sample(run.t)[None, :, :n]
    return bool(np.abs(error).max() > check["diverged_error"])


def _stable_preset(robot: URDFRobot, gains: ComputedTorqueGains, preset: dict, case: dict,
                   name: str, check: dict = STABILITY_CHECK) -> dict:
    """``preset``, or where the closed loop diverges at a vertex of its set
    (:func:`_diverges`) every bound halved until it no longer does (at most
    ``check["halvings"]`` times), with one warning line naming the arm and the factor."""
    system = closed_loop(robot, gains, compile=False)
    for halvings in range(check["halvings"] + 1):
        factor = 0.5**halvings
        scaled = {key: factor * value for key, value in preset.items()}
        stable = not _diverges(system, robot, robot.uncertainty(**scaled), case, check)
        if stable:
            break
    if factor < 1.0:
        from ..._engine.errors import warn_once

        warn_once(f"robot {name}: the closed loop diverges at a vertex of its preset "
                  f"uncertainty set; every bound is shrunk by a factor {factor:g}"
                  + ("" if stable else ", and it still diverges there"))
    return scaled


@dataclass(frozen=True, eq=False)
class URDFArm:
    r"""A URDF arm behind :class:`sensitube.robots.base.Robot`: poses are joint vectors,
    the position is the tip link's origin (an output of the joint angles, so
    ``position_rows`` is ``None``), the body points are the origins of the moving links,
    and :math:`(M, h, F) = (M, h + D\dot\theta, I)`."""

    robot: URDFRobot
    gains: ComputedTorqueGains = DEFAULT_GAINS
    name: str = "urdf"
    cases: tuple = ()
    preset: dict = field(default_factory=lambda: dict(UNCERTAINTY_PRESET))
    calibration: tuple | None = None
    position_rows = None
    uncertainty_units = UNCERTAINTY_UNITS

    @classmethod
    def from_urdf(cls, path, joints=None, root: str | None = None, tip: str | None = None, *,
                  name: str | None = None, cases: tuple | None = None,
                  preset: dict | None = None, gains: ComputedTorqueGains = DEFAULT_GAINS,
                  damping=None, payload_mass: float = 1.0,
                  calibration: tuple | None = None) -> "URDFArm":
        """Build the arm of :func:`make_urdf_system` (its argument checks, every
        uncertain block on; ``damping`` the nominal joint friction, as there).

        Without ``preset`` (an arm without a worked setting) the payload and the bounds
        are sized to the arm: a nominal payload of 10 % of the moving links' mass with
        50 % on it, and a friction bound no larger than keeps the nominal loop stable
        (:func:`_arm_preset`); with ``preset`` (a :class:`BuiltInArm`'s) the payload is
        ``payload_mass`` (kg). ``calibration``: the residual study's calibration moves
        (:meth:`residual_defaults`)."""
        if preset is not None:
            _, robot = make_urdf_system(path, joints, root, tip, payload_mass=payload_mass,
                                        damping=damping, compile=False)
            cases = _default_cases(robot) if cases is None else cases
        else:
            _, probe = make_urdf_system(path, joints, root, tip, damping=damping,
                                        compile=False)
            payload = 0.1 * sum(probe._links[link].mass
                                for group in probe.link_groups.values() for link in group)
            _, robot = make_urdf_system(path, joints, root, tip, payload_mass=payload,
                                        damping=damping, compile=False)
            cases = _default_cases(robot) if cases is None else cases
            preset = _stable_preset(robot, gains, _arm_preset(robot, cases[0]["start"], gains),
                                    cases[0], Path(path).stem if name is None else name)
        return cls(robot, gains, name=Path(path).stem if name is None else name, cases=cases,
                   preset=preset, calibration=calibration)

    @classmethod
    def built_in(cls, name: str) -> "URDFArm":
        """The arm of :data:`BUILT_IN_ARMS` named ``name`` (``"ur5"``, ``"panda"``)."""
        setting = BUILT_IN_ARMS[name]
        return cls.from_urdf(example_robot_path(setting.file), tip=setting.tip, name=name,
                             cases=setting.cases, preset=dict(setting.preset),
                             gains=setting.gains, damping=setting.damping,
                             payload_mass=setting.payload_mass,
                             calibration=setting.calibration)

    @property
    def pose_size(self) -> int:
        return self.robot.n_joints

    @property
    def velocity_rows(self) -> slice:
        return slice(self.robot.n_joints, 2 * self.robot.n_joints)

    @property
    def twist_rows(self) -> slice:
        r"""The joint velocities: :math:`\nu = \dot\theta`."""
        return self.velocity_rows

    def plant_dynamics(self, q, u, p):
        """The arm's forward dynamics (:meth:`URDFRobot.dynamics`)."""
        return self.robot.dynamics(q, u, p)

    @property
    def default_cases(self) -> tuple:
        return self.cases

    @property
    def uncertainty_preset(self) -> dict:
        """The preset keywords this arm has (its uncertain blocks, and the initial joints)."""
        return {key: value for key, value in self.preset.items()
                if key == "initial_joint" or _BLOCK_OF[key] in self.robot._blocks}

    def with_poles(self, position_pole: float, attitude_pole: float) -> "URDFArm":
        """Computed torque with the triple pole ``attitude_pole`` (the joint loop is the
        inner, fast loop; an arm has no outer position loop, ``position_pole`` is unused)."""
        return replace(self, gains=ComputedTorqueGains.critically_damped(attitude_pole))

    def make_system(self, *, compile: bool | None = None,
                    residual: bool = False) -> ClosedLoopSystem:
        return closed_loop(self.robot, self.gains, compile=compile, residual=residual)

    def nominal_parameters(self, residual: bool = False) -> np.ndarray:
        nominal = self.robot.nominal_parameters()
        return np.concatenate([nominal, np.zeros(self.robot.n_joints)]) if residual else nominal

    def residual_defaults(self) -> ResidualDefaults:
        """The residual study's defaults: the arm's default case as the test move; as
        calibration its :attr:`calibration` (the UR5's worked moves) or, without them,
        that move backwards and at half amplitude. The payload offsets are +-25 and +-50 %
        of the nominal payload, carried by the plant (:mod:`sensitube.studies.
        residual_setup`); the observer by automatic differentiation of
        :meth:`rigid_body_terms`. An arm without a payload parameter has no residual
        study (a ``ValueError`` naming it)."""
        blocks = self.robot._blocks
        if "payload_mass" not in blocks:
            raise ValueError(f"robot: {self.name!r} has no payload parameter "
                             "(make_urdf_system(payload=True)), the residual study's offset")
        payload = float(self.robot.nominal[blocks["payload_mass"]][0])
        flight = dict(self.default_cases[0])
        calibration = self.calibration
        if calibration is None:
            start, goal = np.asarray(flight["start"]), np.asarray(flight["goal"])
            calibration = ({"start": goal.tolist(), "goal": start.tolist()},
                           {"start": start.tolist(), "goal": (0.5 * (start + goal)).tolist()})
        offsets = tuple(float(f * payload) for f in (0.0, -0.25, 0.25, -0.5, 0.5))
        return ResidualDefaults(
            calibration=calibration, flight=flight, mass_offsets=offsets,
            offset_parameter="m_payload", offset_in="plant", offset_nominal=payload,
            duration=3.0, hold=1.0, dt=0.005, observer_gain=25.0, initial_position=0.002,
            initial_position_unit="rad")

    @property
    def residual_names(self) -> tuple[str, ...]:
        """The residual joint torques of ``make_system(residual=True)``."""
        return residual_names(self.robot)

    @property
    def residual_units(self) -> tuple[str, ...]:
        """N m for the torque residual of a revolute joint, N for a prismatic one's force."""
        return self.robot.input_units

    @property
    def input_unit(self) -> str:
        """``"N m"``, ``"N"`` when every joint is prismatic, or both in joint order."""
        units = self.robot.input_units
        return units[0] if len(set(units)) == 1 else ", ".join(units)

    def uncertainty(self, **bounds):
        return self.robot.uncertainty(**check_uncertainty_names(
            self.name, self.uncertainty_preset, bounds))

    def initial_state(self, pose) -> np.ndarray:
        return self.robot.rest_state(pose)

    def reference(self, start, goal, duration: float) -> JointReference:
        return self.robot.reference(start, goal, duration)

    def reference_output(self, position, velocity, acceleration):
        r"""The joint reference :math:`(\theta_r, \dot\theta_r, \ddot\theta_r)` itself."""
        return ca.vertcat(position, velocity, acceleration)

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.robot.input_bounds()

    def body_points(self, q, p=None):
        """Origins of the moving links and the tip (3 x k), in the root frame."""
        links = [*dict.fromkeys((*self.robot.moving_links, self.robot.tip))]
        columns = [self.robot.point_position(link)(q) for link in links]
        points = ca.horzcat(*columns)
        return points if isinstance(q, (ca.SX, ca.MX)) else np.array(ca.DM(points))

    def position(self, q, p=None):
        """The tip link's origin (m, root frame), :meth:`URDFRobot.point_position`."""
        return self.robot.point_position()(q, p)

    def rigid_body_terms(self, q, p):
        n = self.robot.n_joints
        M, h, D = self.robot.dynamics_terms(q[:n], q[n:], p)
        return M, h + ca.mtimes(D, q[n:]), ca.DM.eye(n)
