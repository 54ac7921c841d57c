"""``sensitube plan``: robust trajectory optimisation with sensitivity tubes (Sect. VI,
Fig. 5), for every robot.

:func:`prepare` reads the scenario into the configuration of the robot's plan study
(:class:`~sensitube.studies.plan_config.PlanConfig` for the case study's energy-optimal
plan, :class:`~sensitube.studies.plan_config.RobotPlanConfig` for any other robot past a
sphere, whose defaults are its :class:`~sensitube.studies.plan_config.PlanSetting`);
:func:`run` runs :func:`sensitube.studies.plan.run_plan` and prints the two plans side by
side. The default flight, the uncertainty, the obstacle and the reasons for each are in
``docs/plan.md``; ``--tube-order 2`` (or 3) tightens the constraints by the order-2 (or
3) tubes (:mod:`sensitube.planning.tube_order`).
"""

from __future__ import annotations

import argparse
import sys

from .common import (add_campaign_options, add_output_options, add_robot_option, check_memory,
                     failed_exit_code, report_summary, robot_from)


def configure(parser: argparse.ArgumentParser) -> None:
    """The options of ``sensitube plan``."""
    add_output_options(parser, "plan")
    add_campaign_options(parser, "perturbed runs per plan and simulator (overrides the scenario)")
    add_robot_option(parser)
    parser.add_argument("--tube-order", type=int, choices=(1, 2, 3), default=None,
                        help="order of the tubes that tighten the constraints: 1 (eq. 17), "
                             "2 (plus the second-order term) or 3 (the outputs' also plus "
                             "the third-order term; overrides the scenario's tube_order, "
                             "default 1)")


def prepare(scenario=None, overrides: dict | None = None, robot_name: str | None = None):
    """``(config, robot)`` of ``sensitube plan``: the scenario file ``scenario`` (or the
    defaults) with the ``overrides`` of the command line, for the robot of ``robot_name``
    or of the scenario's ``[robot]`` table, read into the configuration of the robot's
    plan study (:func:`sensitube.studies.plan.plan_config_for`: a
    :class:`~sensitube.studies.plan_config.PlanConfig` or a
    :class:`~sensitube.studies.plan_config.RobotPlanConfig`); refused (one line, naming
    the keys) when it would not fit in memory."""
    from ..studies.plan import plan_config_for
    from ..studies.plan_config import PlanConfig

    robot, table = robot_from(scenario, robot_name)
    kind = plan_config_for(robot)
    overrides = dict(overrides or {})
    if kind is PlanConfig:
        config = PlanConfig.load(scenario, {**overrides, "robot": None if robot_name is None
                                            else {"name": robot_name}})
        check_memory(scenario, "'samples', 'duration', 'verification_dt'",
                     config.verification_steps, 2 * config.samples, trajectories_held=4)
    else:
        config = kind.load(scenario, {**overrides, "robot": table}, robot=robot)
        check_memory(scenario, "'samples', 'duration', 'dt', 'verification_dt'",
                     max(config.n_steps, config.verification_steps), 2 * config.samples,
                     trajectories_held=4, robot=robot)
    return config, robot


def run(args: argparse.Namespace) -> int:
    """Read the scenario (:func:`prepare`), run :func:`sensitube.studies.plan.run_plan`,
    print a table."""
    from ..studies.execution import ExecutionOptions
    from ..studies.plan import run_plan
    from ..studies.plan_failures import EndpointInObstacle

    config, robot = prepare(args.scenario, {"samples": args.samples, "seed": args.seed,
                                            "tube_order": args.tube_order}, args.robot)
    try:
        result = run_plan(config, robot, args.out, execution=ExecutionOptions(
            scheduler=args.scheduler, quiet=args.quiet))
    except EndpointInObstacle as error:  # before any solve: the scenario's key
        raise ValueError(f"{args.scenario}: {error}" if args.scenario else str(error)) \
            from None
    summary = result.summary()
    code = report_summary(args, summary, print_table)
    return failed_exit_code(summary, code)


def print_table(summary: dict) -> None:
    """The two plans side by side (stderr); the energy study's rows (cost, inputs) where
    its summary has them, and the truth model's and the fine grid's where they ran."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    robot = summary.get("robot")
    energy = robot is None
    scale, unit = (100, "cm") if energy else (1e3, "mm")
    title = ("Robust vs nominal trajectory optimisation (Sect. VI, Fig. 5)" if energy
             else f"{robot}: robust vs nominal trajectory optimisation")
    table = Table(title=f"{title}, tubes of order {summary['tube_order']}")
    rows = [
        ("converged", lambda e: str(e["converged"])),
        ("iterations", lambda e: str(e["iterations"])),
        ("setup / solve [s]", lambda e: f"{e['setup_s']:.1f} / {e['solve_time_s']:.1f}"),
        *([("cost [J]", lambda e: f"{e['cost']:.2f}")] if energy else []),
        (f"clearance, no tubes [{unit}]", lambda e: f"{scale * e['clearance_m']:.2f}"),
        (f"tube at the closest approach [{unit}]",
         lambda e: f"{scale * e['tube_radius_at_closest_m']:.2f}"),
        ("min margin with tubes [µm]", lambda e: f"{1e6 * e['min_margin_m']:.2f}") if energy
        else ("min margin with tubes [mm]", lambda e: f"{1e3 * e['min_margin_m']:.3f}"),
        *([("nominal inputs [1e3 rad²/s²]", lambda e: f"{1e-3 * e['nominal_input_min']:.0f}"
            f"-{1e-3 * e['nominal_input_max']:.0f}")] if energy else []),
        ("violations, simulator", lambda e: f"{e['mc']['violations']} / {e['mc']['samples']}"),
        *([("violations, truth model", lambda e: "-" if e["mc_truth"] is None else
            f"{e['mc_truth']['violations']} / {e['mc_truth']['samples']}")]
          if "mc_truth" in summary["robust"] else []),
        *([(f"fine grid: min margin [{unit}], violations", lambda e:
            f"{scale * e['fine_grid']['min_margin_m']:.3f}, "
            f"{e['fine_grid']['mc']['violations']} / {e['fine_grid']['mc']['samples']}")]
          if "fine_grid" in summary["robust"] else []),
        ("violations, adversarial worst case",
         lambda e: f"{e['adversarial']['violations']} / {e['adversarial']['cases']}"),
    ]
    table.add_column("")
    for name in ("robust", "nominal"):
        table.add_column(name, justify="right")
    for label, cell in rows:
        table.add_row(escape(label), cell(summary["robust"]), cell(summary["nominal"]))
    Console(file=sys.stderr).print(table)
