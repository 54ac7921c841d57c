"""The ``sensitube`` command line: ``validate | residual | plan | bench | demo | cache``.

Each verb lives in its own module, which provides ``configure(parser)`` and
``run(args) -> int``; modules are imported only when their verb runs, so the command
starts quickly. User mistakes (``ValueError``, ``TypeError``, missing files) become one
line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

__all__ = ["main", "VERBS"]

#: verb -> (module, one-line help)
VERBS = {
    "validate": ("sensitube.commands.validate", "Monte Carlo validation of the tubes (Sect. V-A, Fig. 2)"),
    "residual": ("sensitube.commands.residual", "residual-wrench bounds and the flights of Sect. V-B (Fig. 3)"),
    "plan": ("sensitube.commands.plan", "robust trajectory optimisation (Sect. VI, Fig. 5)"),
    "bench": ("sensitube.commands.bench", "timings of propagation, Monte Carlo and planning"),
    "demo": ("sensitube.commands.demo", "everything above, with an HTML report"),
    "cache": ("sensitube.commands.cache", "the compiled-kernel cache: info | clear"),
}


def _available_verbs() -> dict:
    available = {}
    for verb, (module, help_text) in VERBS.items():
        if importlib.util.find_spec(module) is not None:
            available[verb] = (module, help_text)
    return available


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="sensitube",
        description="Closed-loop state sensitivity tubes for uncertain robots (Afifi et al., RA-L 2024).",
    )
    parser.add_argument("--version", action="version", version=f"sensitube {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb, (module, help_text) in _available_verbs().items():
        sub = verbs.add_parser(verb, help=help_text, description=help_text)
        sub.set_defaults(_module=module)
        importlib.import_module(module).configure(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``sensitube VERB ...``; returns the exit code (2 for a user mistake)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except (ValueError, TypeError, FileNotFoundError) as error:
        print(f"sensitube {args.verb}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sensitube {args.verb}: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
