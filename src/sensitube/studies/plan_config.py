"""The configurations of the plan study (``sensitube plan``, Sect. VI, Fig. 5): every
default of the study, in one place (the reasons for each are in :mod:`sensitube.cli.plan`).

:class:`PlanConfig` is the Tilthex's plan. Its default flight is the rest-to-rest move
from (0, 0, 1.5) to (2.5, 0, 1.5) m with a 0.4 rad turn in yaw, in 3 s, past a sphere of
0.5 m at (1.25, 0.8, 1.5) m, with the constraints on the 0.01 s grid and the
sensitivities on 0.03 s; the uncertainty of the experiments (``[uncertainty]``,
:class:`PlanUncertaintyConfig`) and IPOPT's settings (``[solver]``,
:class:`PlanSolverConfig`). The steps left out follow the duration: ``dt`` and
``verification_dt`` are 0.01 s or the largest step below that divides it, and
``sensitivity_dt`` the largest whole multiple of ``dt`` that divides it and is at most
0.03 s.

:class:`RobotPlanConfig` is the plan of every other robot, its defaults the robot's
:class:`PlanSetting` (:func:`setting_for`): the quadrotor's and the UR5's in
:data:`SETTINGS`, and for any other URDF arm :func:`arm_setting`, its first validate
case past a small sphere just off the tip's path at mid-move.

From Python::

    from sensitube.studies import PlanConfig, run_plan

    config = PlanConfig().replace(samples=100)
    result = run_plan(config, out="out/plan")
    result.summary()["robust"]["mc"]
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..robots import CONTINUOUS
from .config import (ControllerConfig, RobotConfig, StudyConfig, check_study_steps, open_table,
                     schema_robot, setting, table)
from .scenario import (Field, ScenarioError, check_multiple, check_steps, fitted_multiple,
                       fitted_step)

__all__ = ["CHECKS_OFF", "ObstacleConfig", "PlanUncertaintyConfig", "SolverConfig", "PlanSolverConfig",
           "PlanConfig", "PlanSetting", "SETTINGS", "setting_for", "arm_setting",
           "RobotObstacleConfig", "RobotUncertaintyConfig", "RobotPlanConfig"]

_POSE_HELP = "[x, y, z, roll, pitch, yaw] in m and rad"
#: The Tilthex plan's ``dt`` and ``verification_dt`` (s) when they are left out (or the
#: largest step below that divides the duration).
STEP = 0.01
#: The most its ``sensitivity_dt`` (s) is when it is left out.
SENSITIVITY_STEP = 0.03


@dataclass(frozen=True)
class ObstacleConfig(StudyConfig):
    """``[obstacle]``: the sphere's ``centre`` (world frame, m) and ``radius`` r_obs (m)."""

    centre: tuple[float, ...] = setting([1.25, 0.8, 1.5], length=3,
                                        help="sphere centre, world (m)")
    radius: float = setting(0.5, minimum=0.0, exclusive=True, help="r_obs in m")


@dataclass(frozen=True)
class PlanUncertaintyConfig(StudyConfig):
    """``[uncertainty]`` of the plan: ``set = "experiment"`` (Sect. V-B, VI-1: the mass,
    W_residual and the initial position; ``residual_wrench`` ``None`` identifies the
    W_residual bounds with :func:`sensitube.studies.residual.identify_residual_bounds`)
    or ``"physical"`` (the parameter bounds of Sect. V-A and the initial position)."""

    set: str = setting("experiment", choices=("experiment", "physical"),
                       help="experiment: mass, W_residual, initial position; physical: Sect. V-A")
    mass_bound_kg: float = setting(0.15, minimum=0.0, help="experiment set: +-kg on m")
    initial_position: float = setting(0.02, minimum=0.0, help="m, each component")
    residual_wrench: tuple[float, ...] | None = setting(
        None, length=6, minimum=0.0, help="experiment set: W_residual bounds (N, N m); "
                                          "default: identify_residual_bounds(seed)")


@dataclass(frozen=True)
class SolverConfig(StudyConfig):
    """``[solver]``: IPOPT's ``tol`` and ``max_iter``."""

    tol: float = setting(1e-5, minimum=0.0, exclusive=True, help="IPOPT tol")
    max_iter: int = setting(200, minimum=1, help="IPOPT max_iter")


@dataclass(frozen=True)
class PlanSolverConfig(SolverConfig):
    """``[solver]`` of the Tilthex plan: IPOPT's settings and the robust solve's initial
    guess (the nominal plan, or the straight line)."""

    warm_start: str = setting("nominal", choices=("nominal", "straight_line"),
                              help="initial guess of the robust solve")


@dataclass(frozen=True)
class PlanConfig(StudyConfig):
    """The Tilthex plan study (:func:`sensitube.studies.plan.run_plan`).

    ``duration`` must be a whole number of steps of ``dt`` (the nominal closed loop and
    the constraint grid), of ``sensitivity_dt`` (the sensitivities behind the tubes, a
    whole multiple of ``dt``) and of ``verification_dt`` (the re-evaluation and the Monte
    Carlo runs). ``by_set`` also plans with a superquadric tube and the bounded-signal
    residual tube (:func:`sensitube.studies.plan_problem.plans_by_set`). ``tube_order = 2`` tightens the
    constraints by the order-2 tubes (:mod:`sensitube.planning.tube_order`)."""

    robot: RobotConfig = table(RobotConfig)
    controller: ControllerConfig = table(ControllerConfig)
    duration: float = setting(3.0, minimum=0.0, exclusive=True, help="T in s")
    dt: float | None = setting(None, minimum=0.0, exclusive=True,
                               help="RK4 step of the nominal closed loop and grid of the "
                                    "constraints (s; default 0.01, or the largest step below "
                                    "that divides the duration and sensitivity_dt)")
    sensitivity_dt: float | None = setting(None, minimum=0.0, exclusive=True,
                                           help="RK4 step of the sensitivities behind the tubes "
                                                "(s), a multiple of dt (default: the largest "
                                                "one <= 0.03 s that divides the duration)")
    verification_dt: float | None = setting(None, minimum=0.0, exclusive=True,
                                            help="RK4 step of the re-evaluation and the Monte "
                                                 "Carlo runs (s; default 0.01, or the largest "
                                                 "step below that divides the duration)")
    samples: int = setting(500, minimum=1, help="perturbed runs per plan and simulator")
    seed: int = setting(2024, minimum=0)
    batch_size: int = setting(250, minimum=1, help="simulations per compiled call")
    by_set: bool = setting(False, help="also plan with a superquadric tube, and evaluate the "
                                       "bounded-signal residual tube")
    tube_order: int = setting(1, choices=(1, 2, 3), help="order of the tubes that tighten "
                              "the constraints: 1 (eq. 17), 2 (plus the second-order term) "
                              "or 3 (the outputs' also plus the third-order term)")
    start: tuple[float, ...] = setting([0.0, 0.0, 1.5, 0.0, 0.0, 0.0], length=6, help=_POSE_HELP)
    goal: tuple[float, ...] = setting([2.5, 0.0, 1.5, 0.0, 0.0, 0.4], length=6, help=_POSE_HELP)
    propeller_radius: float = setting(0.1524, minimum=0.0, exclusive=True,
                                      help="r_props in m (12-inch propellers)")
    obstacle: ObstacleConfig = table(ObstacleConfig)
    uncertainty: PlanUncertaintyConfig = table(PlanUncertaintyConfig)
    solver: PlanSolverConfig = table(PlanSolverConfig)

    @classmethod
    def derived_values(cls, values, robot=None) -> dict:
        """The steps left out, from the duration (module docstring): ``dt`` and
        ``verification_dt`` :data:`STEP` or the largest step below it that divides the
        duration (and a given ``sensitivity_dt``); ``sensitivity_dt`` the largest whole
        multiple of ``dt`` that divides the duration and is at most
        :data:`SENSITIVITY_STEP`."""
        duration, derived = values["duration"], {}
        dt = values.get("dt")
        if dt is None:
            spans = (duration,) if values.get("sensitivity_dt") is None \
                else (values["sensitivity_dt"], duration)
            dt = derived["dt"] = fitted_step(STEP, *spans)
        if values.get("sensitivity_dt") is None:
            derived["sensitivity_dt"] = fitted_multiple(dt, SENSITIVITY_STEP, duration)
        if values.get("verification_dt") is None:
            derived["verification_dt"] = fitted_step(STEP, duration)
        return derived

    @classmethod
    def check(cls, resolved: dict, source: str) -> None:
        """``duration`` a whole number of steps of each grid; ``sensitivity_dt`` a whole
        multiple of ``dt``."""
        check_steps(resolved, source)
        check_steps(resolved, source, dt="sensitivity_dt")
        check_multiple(resolved, source, "sensitivity_dt", "dt")
        check_steps(resolved, source, dt="verification_dt")

    @property
    def verification_steps(self) -> int:
        """Steps of the re-evaluation and of each Monte Carlo run."""
        return int(round(self.duration / self.verification_dt))


@dataclass(frozen=True)
class PlanSetting:
    """The default problem of one robot (SI units, rad).

    ``start``/``goal`` are poses of the robot; ``obstacle_centre`` (m, world or the arm's
    root frame) and ``obstacle_radius`` the sphere; ``body_radius`` the radius around
    each body point (a rotor disc); ``uncertainty`` overrides of the robot's preset.
    """

    start: tuple
    goal: tuple
    duration: float = 3.0
    dt: float = 0.01
    obstacle_centre: tuple = (0.0, 0.0, 0.0)
    obstacle_radius: float = 0.1
    body_radius: float = 0.0
    uncertainty: dict = field(default_factory=dict)


#: The default problems, by robot name.
SETTINGS = {
    "quadrotor": PlanSetting(start=(0.0, 0.0, 1.0, 0.0), goal=(2.5, 0.0, 1.0, 0.0),
                             obstacle_centre=(1.25, 0.35, 1.0), obstacle_radius=0.3,
                             body_radius=0.1, uncertainty={"initial_position": 0.02}),
    "ur5": PlanSetting(start=(0.0, -1.2, 1.2, -1.57, -1.57, 0.0),
                       goal=(1.2, -0.6, 0.8, -1.2, -1.57, 0.5), dt=0.03,
                       obstacle_centre=(0.534, 0.498, 0.257), obstacle_radius=0.05),
}


#: The checks of a sphere plan beyond its own grid, by key of :class:`RobotPlanConfig`,
#: with the value that turns each off (its default): the fine grid and the truth runs
#: (:mod:`sensitube.studies.plan_verification`).
CHECKS_OFF = {"verification_dt": None, "truth_runs": False}

#: :func:`arm_setting`: the sphere's radius is this share of the tip's travel, at most
#: :data:`ARM_OBSTACLE_RADIUS` (m), and its centre this share of the radius below the tip.
ARM_OBSTACLE_SHARE, ARM_OBSTACLE_RADIUS, ARM_OBSTACLE_DEPTH = 0.1, 0.05, 0.4
#: :func:`arm_setting`'s step (s): the UR5's (:data:`SETTINGS`).
ARM_DT = 0.03


def arm_setting(arm) -> PlanSetting | None:
    r"""The default plan of a URDF arm without one in :data:`SETTINGS`: its first validate
    case (:attr:`Robot.default_cases`) in 3 s on a 0.03 s grid, past a sphere just off the
    tip's path at mid-move. With :math:`p_{1/2}` the tip's position at the mid-move pose
    (the mean of start and goal, where a rest-to-rest reference is at :math:`T/2`) and
    :math:`L` the tip's travel from start to goal, the sphere has radius
    :math:`r = \min(0.1 L, 0.05\ \text{m})` and centre :math:`p_{1/2} - 0.4 r\, e_z`: the
    straight path passes through it, 0.6 r inside its surface, so both plans must bend
    (the UR5's setting is this rule, rounded). The uncertainty is the arm's whole preset,
    every quantity (the planner's kernels go by RK4 stage, docs/performance.md).
    ``None`` for a robot that is not an arm (it has
    position rows) or has no validate case, or whose tip does not move."""
    import casadi as ca

    cases = getattr(arm, "default_cases", ())
    if getattr(arm, "position_rows", 0) is not None or not cases:
        return None
    start, goal = (np.asarray(cases[0][key], dtype=float) for key in ("start", "goal"))
    q = ca.SX.sym("q", arm.initial_state(start).size)
    tip = ca.Function("tip", [q], [arm.position(q)])
    at = lambda pose: np.asarray(tip(arm.initial_state(pose)), dtype=float).reshape(-1)
    travel = float(np.linalg.norm(at(goal) - at(start)))
    if travel <= 0.0:
        return None
    radius = min(ARM_OBSTACLE_SHARE * travel, ARM_OBSTACLE_RADIUS)
    centre = at(0.5 * (start + goal)) - np.array([0.0, 0.0, ARM_OBSTACLE_DEPTH * radius])
    return PlanSetting(start=tuple(start.tolist()), goal=tuple(goal.tolist()), dt=ARM_DT,
                       obstacle_centre=tuple(centre.tolist()), obstacle_radius=radius)


def setting_for(robot) -> PlanSetting | None:
    """The default :class:`PlanSetting` of ``robot``: its entry of :data:`SETTINGS`, else
    for a URDF arm :func:`arm_setting`; ``None`` for a robot with neither (the Tilthex,
    whose plan is :class:`PlanConfig`)."""
    known = SETTINGS.get(robot.name)
    return known if known is not None else arm_setting(robot)


@dataclass(frozen=True)
class RobotObstacleConfig(StudyConfig):
    """``[obstacle]`` of a robot's plan: the sphere's ``centre`` (m, world or the arm's root
    frame) and ``radius`` (m); ``None``: the robot's :class:`PlanSetting` (required for a
    robot without one)."""

    centre: tuple[float, ...] | None = setting(None, length=3, help="sphere centre (m)")
    radius: float | None = setting(None, minimum=0.0, exclusive=True, help="sphere radius (m)")

    @classmethod
    def schema(cls, robot=None) -> dict:
        """The robot's sphere as the defaults, or both keys required."""
        default = setting_for(schema_robot(robot))
        known = default is not None
        return {"centre": Field("vector", list(default.obstacle_centre) if known else None,
                                length=3, required=not known, help="sphere centre (m)"),
                "radius": Field("float", default.obstacle_radius if known else None,
                                minimum=0.0, exclusive=True, required=not known,
                                help="sphere radius (m)")}


@dataclass(frozen=True)
class RobotUncertaintyConfig(StudyConfig):
    """``[uncertainty]`` of a robot's plan: a bound for each quantity of the robot's preset
    (the keywords of :meth:`Robot.uncertainty`), the defaults those of the preset with the
    overrides of its :class:`PlanSetting`."""

    bounds: dict = open_table()

    @classmethod
    def open_schema(cls, robot=None) -> dict:
        """The robot's preset (with its setting's overrides), each bound >= 0."""
        robot = schema_robot(robot)
        default = setting_for(robot)
        preset = {**robot.uncertainty_preset, **(default.uncertainty if default else {})}
        return {key: Field("float", value, minimum=0.0, help=robot.uncertainty_units[key])
                for key, value in preset.items()}


@dataclass(frozen=True)
class RobotPlanConfig(StudyConfig):
    """The plan study of a robot other than the Tilthex (``sensitube plan --robot``).

    Its defaults are the robot's :class:`PlanSetting` (:func:`setting_for`; :meth:`schema`
    takes the robot): the fields left ``None`` here are the robot's, filled in when the
    configuration is read or checked for it (a URDF arm's is :func:`arm_setting`).
    ``compile`` ``None`` builds C kernels for the Monte Carlo runs when a compiler is
    found; ``duration`` must be a whole number of steps ``dt`` (derived to be one when
    ``dt`` is left out).

    ``verification_dt`` (a second, fine grid) and ``truth_runs`` (the perturbed runs also
    on the robot's truth model) are the checks of the Tilthex's study for every robot
    (:mod:`sensitube.studies.plan_verification`). Both are off by default
    (:data:`CHECKS_OFF`), so the summary of a scenario that does not set them is the
    one it had before they existed."""

    robot: RobotConfig = table(RobotConfig)
    controller: ControllerConfig = table(ControllerConfig)
    compile: bool | None = setting(None, help="generated C kernels for the Monte Carlo runs "
                                   "(default: when a compiler is found)")
    duration: float | None = setting(None, minimum=0.0, exclusive=True, help="T in s")
    dt: float | None = setting(None, minimum=0.0, exclusive=True,
                               help="step and constraint grid (s; default the robot's, or the "
                                    "largest step below it that divides the duration; a "
                                    "sampled-data controller's sample_period, which it must "
                                    "equal)")
    samples: int = setting(500, minimum=1, help="perturbed runs per plan")
    seed: int = setting(2024, minimum=0)
    batch_size: int = setting(250, minimum=1, help="simulations per compiled call")
    start: tuple[float, ...] | None = setting(None)
    goal: tuple[float, ...] | None = setting(None)
    body_radius: float | None = setting(None, minimum=0.0,
                                        help="radius around each body point (m)")
    obstacle: RobotObstacleConfig = table(RobotObstacleConfig)
    uncertainty: RobotUncertaintyConfig = table(RobotUncertaintyConfig)
    solver: SolverConfig = table(SolverConfig)
    tube_order: int = setting(1, choices=(1, 2, 3), help="order of the tubes that tighten "
                              "the constraints: 1 (eq. 17), 2 (plus the second-order term) "
                              "or 3 (the outputs' also plus the third-order term)")
    verification_dt: float | None = setting(
        None, minimum=0.0, exclusive=True,
        help="the second (fine) time grid (s): both plans re-evaluated with their tubes and "
             "flown again on it (default: not checked; a step that divides the duration, "
             "finer than dt)")
    truth_runs: bool = setting(False, help="also fly the perturbed runs on the robot's truth "
                                           "model (on verification_dt when set, else dt)")

    @classmethod
    def schema(cls, robot=None) -> dict:
        """The fields' schema with ``robot``'s setting as the defaults (poses of its
        :attr:`pose_size`)."""
        robot = schema_robot(robot)
        default = setting_for(robot)
        known = default is not None
        schema = super().schema(robot)
        pose = dict(kind="vector", length=robot.pose_size, required=not known,
                    help=f"a pose of the {robot.name} ({robot.pose_size} numbers)")
        defaults = {"duration": default.duration if known else 3.0,
                    "body_radius": default.body_radius if known else 0.0}
        for key, value in defaults.items():
            schema[key] = dataclasses.replace(schema[key], default=value)
        schema["start"] = Field(**pose, default=list(default.start) if known else None)
        schema["goal"] = Field(**pose, default=list(default.goal) if known else None)
        return schema

    @staticmethod
    def _default_dt(robot) -> float:
        """The step of the robot's setting (0.01 s without one)."""
        default = setting_for(schema_robot(robot))
        return default.dt if default is not None else 0.01

    @classmethod
    def derived_values(cls, values, robot=None) -> dict:
        """``dt`` left out: a sampled-data controller's sample period, else the step of the
        robot's setting or, when the duration is no whole number of it, the largest step
        below it that does divide the duration."""
        if values.get("dt") is not None or values.get("duration") is None:
            return {}
        period = ControllerConfig.sample_period_of(values["controller"])
        return {"dt": period if period is not None
                else fitted_step(cls._default_dt(robot), values["duration"])}

    @classmethod
    def check_for(cls, resolved: dict, source: str, robot, prefix: str = "") -> None:
        """The tables' checks; ``dt`` a sampled-data controller's sample period (when it
        has one) and ``duration`` a whole number of steps of it; ``duration`` a whole
        number of steps of ``verification_dt`` when it is set. The fine grid and the truth
        runs need the robot's continuous controller (a sampled-data one runs on its sample
        period; the truth plants fly the continuous controller), and the truth runs a
        truth model of the robot."""
        super().check_for(resolved, source, robot, prefix)
        check_study_steps(resolved, source, cls._default_dt(robot))
        given = [key for key, off in CHECKS_OFF.items() if resolved[key] != off]
        if given and resolved["controller"]["kind"] != CONTINUOUS:
            raise ScenarioError(f"{source}: key '{given[0]}': only with the robot's continuous "
                                f"controller, not kind = {resolved['controller']['kind']!r}")
        if resolved["verification_dt"] is not None:
            check_steps(resolved, source, dt="verification_dt")
        if resolved["truth_runs"]:
            from ..robots.truths import truth_model

            try:
                truth_model(schema_robot(robot))
            except ValueError:
                raise ScenarioError(f"{source}: key 'truth_runs': the "
                                    f"{schema_robot(robot).name} has no truth model") from None

    @property
    def n_steps(self) -> int:
        """RK4 steps of the plan and of each Monte Carlo run."""
        return int(round(self.duration / self.dt))

    @property
    def verification_steps(self) -> int:
        """Steps of the fine-grid check and of its runs (0 when it is off)."""
        return 0 if self.verification_dt is None else \
            int(round(self.duration / self.verification_dt))

    def plan_setting(self) -> PlanSetting:
        """The problem of this configuration (a checked one: no ``None`` left)."""
        return PlanSetting(start=tuple(self.start), goal=tuple(self.goal),
                           duration=self.duration, dt=self.dt,
                           obstacle_centre=tuple(self.obstacle.centre),
                           obstacle_radius=self.obstacle.radius,
                           body_radius=self.body_radius,
                           uncertainty=dict(self.uncertainty.bounds))
