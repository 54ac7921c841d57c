"""``sensitube plan --robot NAME``: the robust plan past a sphere for a robot other than the
Tilthex (:mod:`sensitube.studies.robot_plan`).

The scenario has the keys of :class:`~sensitube.studies.robot_plan.RobotPlanConfig`,
whose defaults are the robot's :class:`~sensitube.studies.robot_plan.PlanSetting` (the
quadrotor: 2.5 m in 3 s past a 0.3 m sphere; the UR5: its tool past a 5 cm sphere on the
straight-line path). A URDF arm
without a default setting needs ``start``, ``goal`` and ``[obstacle]``. The uncertainty
keys are the robot's preset names. ``compile = false`` skips the C kernels (CasADi's
virtual machine): the planner itself always runs through CasADi graphs.
"""

from __future__ import annotations

import argparse
import sys

from ..studies.robot_plan import RobotPlanConfig
from .common import check_memory, failed_exit_code, report_summary


def run(args: argparse.Namespace, robot, table: dict) -> int:
    """Read the scenario into a :class:`~sensitube.studies.robot_plan.RobotPlanConfig` for
    ``robot`` (``table``: its resolved ``[robot]`` table), run the study, print a table."""
    config = RobotPlanConfig.load(args.scenario, {"samples": args.samples, "seed": args.seed,
                                                  "tube_order": args.tube_order,
                                                  "robot": table}, robot=robot)
    check_memory(args.scenario, "'samples', 'duration', 'dt'", config.n_steps,
                 2 * config.samples, trajectories_held=4, robot=robot)
    from ..studies.plan_failures import EndpointInObstacle
    from ..studies.robot_plan import run_robot_plan

    try:
        result = run_robot_plan(config, robot, args.out, quiet=args.quiet,
                                scheduler=args.scheduler)
    except EndpointInObstacle as error:  # before any solve: the scenario's key
        raise ValueError(f"{args.scenario}: {error}" if args.scenario else str(error)) \
            from None
    summary = result.summary()
    code = report_summary(args, summary, print_table)
    return failed_exit_code(summary, code)


def print_table(summary: dict) -> None:
    """The two plans side by side (stderr)."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=f"{summary['robot']}: robust vs nominal trajectory optimisation, "
                        f"tubes of order {summary['tube_order']}")
    rows = [
        ("converged", lambda e: str(e["converged"])),
        ("iterations", lambda e: str(e["iterations"])),
        ("setup / solve [s]", lambda e: f"{e['setup_s']:.1f} / {e['solve_time_s']:.1f}"),
        ("clearance, no tubes [mm]", lambda e: f"{1e3 * e['clearance_m']:.2f}"),
        ("tube at the closest approach [mm]", lambda e: f"{1e3 * e['tube_radius_at_closest_m']:.2f}"),
        ("min margin with tubes [mm]", lambda e: f"{1e3 * e['min_margin_m']:.3f}"),
        ("violations, simulator", lambda e: f"{e['mc']['violations']} / {e['mc']['samples']}"),
        ("violations, adversarial worst case",
         lambda e: f"{e['adversarial']['violations']} / {e['adversarial']['cases']}"),
    ]
    table.add_column("")
    for name in ("robust", "nominal"):
        table.add_column(name, justify="right")
    for label, cell in rows:
        table.add_row(escape(label), cell(summary["robust"]), cell(summary["nominal"]))
    Console(file=sys.stderr).print(table)
