"""The configuration of the Tilthex plan study (``sensitube plan``, Sect. VI, Fig. 5):
every default of the study, in one place (the reasons for each are in
:mod:`sensitube.cli.plan`).

The default flight is the rest-to-rest move from (0, 0, 1.5) to (2.5, 0, 1.5) m with a
0.4 rad turn in yaw, in 3 s, past a sphere of 0.5 m at (1.25, 0.8, 1.5) m, with the
constraints on the 0.01 s grid and the sensitivities on 0.03 s; the uncertainty of the
experiments (``[uncertainty]``, :class:`PlanUncertaintyConfig`) and IPOPT's settings
(``[solver]``, :class:`PlanSolverConfig`).

From Python::

    from sensitube.studies import PlanConfig, run_plan

    config = PlanConfig().replace(samples=100)
    result = run_plan(config, out="out/plan")
    result.summary()["robust"]["mc"]
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import ControllerConfig, RobotConfig, StudyConfig, setting, table
from .scenario import check_multiple, check_steps

__all__ = ["ObstacleConfig", "PlanUncertaintyConfig", "SolverConfig", "PlanSolverConfig",
           "PlanConfig"]

_POSE_HELP = "[x, y, z, roll, pitch, yaw] in m and rad"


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
    residual tube (:mod:`sensitube.studies.plan_by_set`). ``tube_order = 2`` tightens the
    constraints by the order-2 tubes (:mod:`sensitube.planning.tube_order`)."""

    robot: RobotConfig = table(RobotConfig)
    controller: ControllerConfig = table(ControllerConfig)
    duration: float = setting(3.0, minimum=0.0, exclusive=True, help="T in s")
    dt: float = setting(0.01, minimum=0.0, exclusive=True,
                        help="RK4 step of the nominal closed loop and grid of the constraints (s)")
    sensitivity_dt: float = setting(0.03, minimum=0.0, exclusive=True,
                                    help="RK4 step of the sensitivities behind the tubes (s), "
                                         "a multiple of dt")
    verification_dt: float = setting(0.01, minimum=0.0, exclusive=True,
                                     help="RK4 step of the re-evaluation and the Monte Carlo "
                                          "runs (s)")
    samples: int = setting(500, minimum=1, help="perturbed runs per plan and simulator")
    seed: int = setting(2024, minimum=0)
    batch_size: int = setting(250, minimum=1, help="simulations per compiled call")
    by_set: bool = setting(False, help="also plan with a superquadric tube, and evaluate the "
                                       "bounded-signal residual tube (issue 12)")
    tube_order: int = setting(1, choices=(1, 2), help="order of the tubes that tighten the "
                              "constraints: 1 (eq. 17) or 2 (plus the second-order term)")
    start: tuple[float, ...] = setting([0.0, 0.0, 1.5, 0.0, 0.0, 0.0], length=6, help=_POSE_HELP)
    goal: tuple[float, ...] = setting([2.5, 0.0, 1.5, 0.0, 0.0, 0.4], length=6, help=_POSE_HELP)
    propeller_radius: float = setting(0.1524, minimum=0.0, exclusive=True,
                                      help="r_props in m (12-inch propellers)")
    obstacle: ObstacleConfig = table(ObstacleConfig)
    uncertainty: PlanUncertaintyConfig = table(PlanUncertaintyConfig)
    solver: PlanSolverConfig = table(PlanSolverConfig)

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
