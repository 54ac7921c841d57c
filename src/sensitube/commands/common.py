"""Options shared by the CLI verbs."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable

from ..robots.tilthex import DEFAULT_ATTITUDE_POLE, DEFAULT_POSITION_POLE, TilthexGains
from ..scenario import Field

__all__ = ["CONTROLLER", "add_output_options", "add_campaign_options", "default_out",
           "gains_from", "report_summary"]

#: The ``[controller]`` table of every Tilthex verb: the triple real poles of
#: :meth:`sensitube.robots.tilthex.TilthexGains.critically_damped` (rad/s, > 0).
CONTROLLER = {
    "position_pole": Field("float", DEFAULT_POSITION_POLE, minimum=0.0, exclusive=True,
                           help="triple pole of the position channels (rad/s)"),
    "attitude_pole": Field("float", DEFAULT_ATTITUDE_POLE, minimum=0.0, exclusive=True,
                           help="triple pole of the attitude channels (rad/s)"),
}


def gains_from(scenario: dict) -> TilthexGains:
    """The controller gains of a resolved scenario's ``[controller]`` table."""
    return TilthexGains.critically_damped(**scenario["controller"])


def default_out(verb: str) -> str:
    """``sensitube-out/<verb>`` in the working directory."""
    return os.path.join("sensitube-out", verb)


def add_output_options(parser: argparse.ArgumentParser, verb: str) -> None:
    """``--scenario``, ``--out`` (default ``sensitube-out/<verb>``), ``--quiet``, ``--json``."""
    parser.add_argument("--scenario", metavar="FILE.toml", default=None,
                        help="scenario file (TOML); without it, the paper's setting")
    parser.add_argument("--out", metavar="DIR", default=default_out(verb),
                        help=f"output folder, written whole at the end (default: {default_out(verb)})")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or summary table")
    parser.add_argument("--json", action="store_true", help="print summary.json to stdout")


def add_campaign_options(parser: argparse.ArgumentParser,
                         samples_help: str = "Monte Carlo samples (overrides the scenario)") -> None:
    """``--samples``, ``--seed`` and ``--scheduler`` (dask address, or $SENSITUBE_SCHEDULER)."""
    parser.add_argument("--samples", type=int, default=None, metavar="N", help=samples_help)
    parser.add_argument("--seed", type=int, default=None, metavar="S",
                        help="random seed (overrides the scenario)")
    parser.add_argument("--scheduler", default=os.environ.get("SENSITUBE_SCHEDULER"),
                        metavar="ADDRESS",
                        help="dask.distributed scheduler for the simulations "
                             "(default: $SENSITUBE_SCHEDULER, else in-process)")


def report_summary(args: argparse.Namespace, summary: dict,
                   print_table: Callable[[dict], None]) -> int:
    """The end of every verb: ``--json`` prints the summary to stdout; otherwise, unless
    ``--quiet``, a table and the output folder go to stderr. Returns exit code 0."""
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        print()
    elif not args.quiet:
        print_table(summary)
        print(f"wrote {args.out}/summary.json and figures", file=sys.stderr)
    return 0
