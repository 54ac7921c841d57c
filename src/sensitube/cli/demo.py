"""``sensitube demo``: the validation campaign, the residual study and the robust plan,
with a self-contained HTML report (``DIR/index.html``).

At the paper's sizes by default (3 x 500 validation flights, 500 Monte Carlo runs per
plan); ``--quick`` runs the documented reduced sizes of :data:`QUICK` (a few minutes on
two cores): 3 x 60 validation flights, one flight per calibration trajectory, 100 runs
per plan.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .scenario import load_scenario
from .common import default_out, report_summary

#: The reduced sizes of ``--quick``, per study (scenario keys of each verb).
QUICK = {
    "validate": {"samples": 60},
    "residual": {"calibration_repeats": 1},
    "plan": {"samples": 100},
}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", default=default_out("demo"),
                        help=f"report folder, written whole at the end (default: {default_out('demo')})")
    parser.add_argument("--quick", action="store_true", help="reduced sizes (see QUICK)")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="seed for every study")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="dask.distributed scheduler for the simulations")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or summary table")
    parser.add_argument("--json", action="store_true", help="print summary.json to stdout")


def scenarios(quick: bool, seed: int | None) -> dict:
    """The resolved default scenario of each study, reduced with ``quick``."""
    from . import plan
    from . import residual
    from . import validate

    schemas = {"validate": validate.SCHEMA, "residual": residual.SCHEMA, "plan": plan.SCHEMA}
    return {name: load_scenario(None, schema, {**(QUICK[name] if quick else {}), "seed": seed})
            for name, schema in schemas.items()}


def run(args: argparse.Namespace) -> int:
    from ..report.output import Stopwatch, run_metadata, staged_output, write_json
    from ..studies.plan import run_plan
    from ..studies.residual import run_residual
    from ..studies.validation import run_validation

    resolved = scenarios(args.quick, args.seed)
    watch = Stopwatch()
    options = dict(quiet=args.quiet, scheduler=args.scheduler)
    with staged_output(args.out) as folder:
        with watch("validate"):
            validation = run_validation(resolved["validate"], folder / "validate", **options)
        with watch("residual"):
            residual = run_residual(resolved["residual"], folder / "residual", **options)
        with watch("plan"):
            plan = run_plan(resolved["plan"], folder / "plan", **options)
        with watch("report"):
            from ..report.demo import write_demo_report
            from ..studies.plan import plan_views

            write_demo_report(folder, validation, residual, plan,
                              plan_views(resolved["plan"], plan))
        summary = {
            "quick": args.quick,
            "validate": {"totals": validation["totals"],
                         "worst_ratio": [c["worst_ratio"] for c in validation["cases"]]},
            "residual": {"residual_bounds": residual["residual_bounds"],
                         "flights": residual["flights"]},
            "plan": {name: {key: plan[name][key] for key in
                            ("converged", "setup_s", "solve_time_s", "iterations", "cost",
                             "min_margin_m", "mc", "mc_truth")} for name in ("robust", "nominal")},
            **run_metadata(resolved, args.seed, watch.times),
        }
        write_json(folder / "summary.json", summary)
    if not args.quiet and not args.json:
        print(f"report: {Path(args.out) / 'index.html'}", file=sys.stderr)
    return report_summary(args, summary, lambda s: None)
