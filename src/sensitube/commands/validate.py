"""``sensitube validate``: the Monte Carlo validation of Sect. V-A (Fig. 2) on the Tilthex.

Without ``--scenario`` it runs the paper's campaign: 3 boundary-condition cases x 500
perturbed simulations, T = 3 s, dt = 0.01 s, bounds of 10 % on m, k_f, k_tau and
alpha_tilt, 0.01 m on each r_c component and 0.15 m on each initial-position component.
The paper does not list its three boundary conditions; ours are in ``DEFAULT_CASES``
(roll and pitch stay below 0.1 rad: with 20 deg tilt the hovering Tilthex can hold
about 0.16 rad before a squared speed would have to turn negative).
"""

from __future__ import annotations

import argparse
import sys

from ..scenario import Field, TableList, check_at_most, check_steps, load_scenario
from .common import (CONTROLLER, add_campaign_options, add_output_options, check_memory,
                     report_summary)

#: Three rest-to-rest cases [x, y, z, roll, pitch, yaw] (m, rad) of our choosing.
DEFAULT_CASES = (
    {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [2.0, 1.0, 2.0, 0.0, 0.0, 0.5]},
    {"start": [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "goal": [-1.5, 2.0, 1.5, 0.08, -0.08, -0.8]},
    {"start": [1.0, -1.0, 2.0, 0.05, 0.05, 0.3], "goal": [0.0, 1.5, 1.0, -0.08, 0.06, -0.5]},
)

POSE = Field("vector", length=6, required=True, help="[x, y, z, roll, pitch, yaw] in m and rad")
SCHEMA = {
    "controller": CONTROLLER,
    "duration": Field("float", 3.0, minimum=0.0, exclusive=True, help="T in s"),
    "dt": Field("float", 0.01, minimum=0.0, exclusive=True, help="RK4 step in s"),
    "samples": Field("int", 500, minimum=1, help="perturbed simulations per case"),
    "seed": Field("int", 2024, minimum=0),
    "worst_case_times": Field("vector", [0.5, 1.0, 1.5, 2.0, 2.5, 3.0], minimum=0.0,
                              min_length=1, help="times (s) of the linear worst cases"),
    "batch_size": Field("int", 250, minimum=1, help="simulations per compiled call"),
    "case": TableList({"start": POSE, "goal": POSE}, default=DEFAULT_CASES),
    "uncertainty": {
        "mass": Field("float", 0.10, minimum=0.0, help="fraction of nominal"),
        "thrust_coeff": Field("float", 0.10, minimum=0.0, help="fraction of nominal"),
        "drag_coeff": Field("float", 0.10, minimum=0.0, help="fraction of nominal"),
        "tilt": Field("float", 0.10, minimum=0.0, help="fraction of nominal"),
        "com": Field("float", 0.01, minimum=0.0, help="m, each component"),
        "initial_position": Field("float", 0.15, minimum=0.0, help="m, each component"),
    },
}


def configure(parser: argparse.ArgumentParser) -> None:
    add_output_options(parser, "validate")
    add_campaign_options(parser)


def run(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, SCHEMA, {"samples": args.samples, "seed": args.seed})
    n_steps = check_steps(scenario, args.scenario)
    check_at_most(scenario, args.scenario, "worst_case_times", "duration")
    check_memory(args.scenario, "'samples', 'duration', 'dt'", n_steps,
                 scenario["samples"] + 6 * len(scenario["worst_case_times"]))
    from ..validation import run_validation

    summary = run_validation(scenario, args.out, quiet=args.quiet, scheduler=args.scheduler)
    return report_summary(args, summary, print_table)


def print_table(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="Position tubes vs perturbed nonlinear runs (Sect. V-A)")
    for column in ("case", "runs", "kind", "inside", "worst_ratio", "sampled_worst_ratio"):
        table.add_column(column, justify="right" if column != "kind" else "left")
    for i, case in enumerate(summary["cases"]):
        for kind in case["inside"]:
            table.add_row(str(i), str(case["samples"]), kind, str(case["inside"][kind]),
                          f"{case['worst_ratio'][kind]:.3f}", f"{case['sampled_worst_ratio'][kind]:.3f}")
    Console(file=sys.stderr).print(table)
