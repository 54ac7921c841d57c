"""The ``sensitube`` command line: ``validate | residual | plan | mpc | bench | demo | cache``.

Each verb lives in its own module, which provides ``configure(parser)`` and
``run(args) -> int``; modules are imported only when their verb runs, so the command
starts quickly.

Before any work, :func:`main` checks what can be checked without running: every
``SENSITUBE_*`` variable (:func:`sensitube._engine.environment.check_all`; the error
names the variable), that ``--out`` may be written
(:func:`sensitube.report.output.check_output_folder`: not over a user's file, not a
mount point, not the folder of the scenario being read), that ``--scheduler`` (or
``$SENSITUBE_SCHEDULER``) reads as an address and dask.distributed is installed; then
it takes the lock of ``--out`` (:func:`sensitube.report.output.output_lock`) for the
whole run, so a second run into the same folder is refused at once, naming the first.
User mistakes and what the environment refuses (``ValueError``,
``TypeError``, a closed loop that diverges, an unwritable or missing file, a name too
long, memory that runs out, an optional extra that is not installed) become one line on
stderr, prefixed with what the run was doing
(:func:`sensitube.report.output.working_on`), and exit code 2, never a traceback.
A run that finished but holds a plan IPOPT did not solve writes its results and exits
with :data:`EXIT_PLAN_FAILED` (3). Ctrl-C exits with 130 and SIGTERM with 143, always, with nothing written
(:mod:`sensitube.core.interrupts`); ``--json | head`` ends quietly.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import sys

__all__ = ["main", "VERBS", "EXTRAS", "EXIT_PLAN_FAILED", "one_line"]

#: Exit code of a run that finished and wrote its results, but a plan in it failed
#: (IPOPT did not converge): ``plan`` (issue 25, item 4).
EXIT_PLAN_FAILED = 3

#: verb -> (module, one-line help)
VERBS = {
    "validate": ("sensitube.cli.validate", "Monte Carlo validation of the tubes (Sect. V-A, Fig. 2)"),
    "residual": ("sensitube.cli.residual", "residual-wrench bounds and the flights of Sect. V-B (Fig. 3)"),
    "plan": ("sensitube.cli.plan", "robust trajectory optimisation (Sect. VI, Fig. 5)"),
    "mpc": ("sensitube.cli.mpc", "robust MPC: replanning with sensitivity tubes in a receding horizon"),
    "bench": ("sensitube.cli.bench", "timings of propagation, Monte Carlo and planning"),
    "demo": ("sensitube.cli.demo", "everything above, with an HTML report"),
    "cache": ("sensitube.cli.cache", "the compiled-kernel cache: info | clear"),
}


def _available_verbs() -> dict:
    available = {}
    for verb, (module, help_text) in VERBS.items():
        if importlib.util.find_spec(module) is not None:
            available[verb] = (module, help_text)
    return available


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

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


#: Optional extras, by the top-level module a missing one fails to import.
EXTRAS = {"adam": "urdf", "liecasadi": "urdf", "urdf_parser_py": "urdf",
          "example_robot_data": "urdf", "distributed": "dask", "dask": "dask",
          "scipy": "test", "hypothesis": "test"}


def _check_environment(args: argparse.Namespace) -> None:
    """Every ``SENSITUBE_*`` variable, and the scheduler: ``--scheduler`` or else
    ``$SENSITUBE_SCHEDULER`` (then set on ``args``), named as the user gave it."""
    from .._engine import environment

    environment.check_all()
    if not hasattr(args, "scheduler"):
        return
    given = "--scheduler"
    if args.scheduler is None:
        args.scheduler = environment.scheduler()
        given = "SENSITUBE_SCHEDULER"
    if not args.scheduler:
        return
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise ValueError(f"{given} {args.scheduler!r}: dask.distributed is not installed: "
                         "pip install 'sensitube[dask]'"
                         + (" (or unset SENSITUBE_SCHEDULER)" if given != "--scheduler"
                            else " (or run without --scheduler)")) from None
    from ..core._distributed import check_address

    try:
        check_address(args.scheduler)
    except ValueError as error:
        if given == "--scheduler":
            raise
        raise ValueError(f"SENSITUBE_SCHEDULER: {error}".replace("--scheduler ", "")) from None


def _check_paths(args: argparse.Namespace) -> None:
    """What a verb needs from its environment, checked before it starts working."""
    from ..report.output import check_output_folder

    if getattr(args, "out", None) is not None:
        check_output_folder(args.out, inputs=[getattr(args, "scenario", None)])


def _locked(args: argparse.Namespace):
    """The lock of ``--out`` for the whole run (nothing without ``--out``)."""
    from ..report.output import output_lock

    if getattr(args, "out", None) is None:
        return contextlib.nullcontext()
    return output_lock(args.out, command=f"sensitube {args.verb}")


def _cluster_errors() -> tuple:
    """dask.distributed's errors for a cluster lost during a run (``()`` where dask was
    never imported): the scheduler gone (its futures cancelled, the connection closed),
    or a task whose workers kept dying (``KilledWorker``)."""
    if "distributed" not in sys.modules or sys.modules["distributed"] is None:
        return ()
    try:
        from distributed.client import FutureCancelledError
        from distributed.comm.core import CommClosedError
        from distributed.scheduler import KilledWorker
    except ImportError:
        return ()
    return (FutureCancelledError, CommClosedError, KilledWorker)


@contextlib.contextmanager
def _quiet_cluster_logs(quiet: bool):
    """dask.distributed logs a lost worker or scheduler in many lines; sensitube says
    what matters in one (a lost worker's tasks are rescheduled: the run goes on). The
    levels are restored at the end."""
    if not quiet:
        yield
        return
    import logging

    silent = logging.CRITICAL + 1
    names = [name for name in list(logging.root.manager.loggerDict)
             if name.split(".")[0] in ("distributed", "tornado")]
    saved = []
    for name in {"distributed", "tornado", *names}:
        logger = logging.getLogger(name)
        saved.append((logger, logger.level))
        logger.setLevel(silent)
        for handler in logger.handlers:  # a child's record reaches these whatever its level
            saved.append((handler, handler.level))
            handler.setLevel(silent)
    try:
        yield
    finally:
        for item, level in saved:
            item.setLevel(level)


def _missing_module(error: ModuleNotFoundError) -> str | None:
    """The one line for a module that is not installed, or ``None`` for sensitube's own
    (a broken installation: the traceback says more)."""
    name = (error.name or "").split(".")[0]
    if name == "sensitube":
        return None
    if not name:  # raised by sensitube with its own message and install hint
        return str(error)
    extra = EXTRAS.get(name)
    if extra is not None:
        return f"{name} is not installed, and this run needs it: pip install 'sensitube[{extra}]'"
    return f"{name} is not installed, and this run needs it: pip install {name}"


def one_line(text: str) -> str:
    """``text`` with every character that is not printable (line breaks of any kind,
    other control characters, bidirectional overrides) written as its escape, so that
    an error is one line whatever a scenario's keys or a file's names hold."""
    return "".join(char if char.isprintable() else char.encode("unicode_escape").decode("ascii")
                   for char in str(text))


def _quiet_stdout() -> None:
    """After a broken pipe (``--json | head``): send what is left to /dev/null, so that
    the interpreter's final flush does not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None) -> int:
    """Run ``sensitube VERB ...``; returns the exit code (2 for a user mistake, 130 after
    Ctrl-C, 143 after SIGTERM)."""
    from ..core import interrupts

    with interrupts.handled():
        try:
            try:
                return _run(argv)
            except Exception:
                # A signal can surface as another error (CasADi turns a KeyboardInterrupt
                # raised inside its argument conversion into a NotImplementedError).
                interrupts.checkpoint()
                raise
        except KeyboardInterrupt:
            print("sensitube: interrupted; nothing was written", file=sys.stderr)
            return 130
        except interrupts.Terminated:
            print("sensitube: terminated; nothing was written", file=sys.stderr)
            return 143


def _run(argv: list[str] | None) -> int:
    from ..core import interrupts
    from ..report.output import current_work, working_on
    from ..core.system import DivergenceError

    args = build_parser().parse_args(argv)
    working_on(None)

    def fail(message, blame: bool = True) -> int:
        interrupts.checkpoint()  # an error caused by Ctrl-C is an interrupt
        work = current_work() if blame else None
        prefix = f"{work}: " if work else ""
        print(one_line(f"sensitube {args.verb}: error: {prefix}{message}"), file=sys.stderr)
        return 2

    try:
        _check_environment(args)
        _check_paths(args)
        with _locked(args), _quiet_cluster_logs(bool(getattr(args, "scheduler", None))):
            return int(importlib.import_module(args._module).run(args) or 0)
    except _cluster_errors() as error:  # evaluated when an error arrives here
        reason = str(error).strip().splitlines()[0] if str(error).strip() else ""
        lost = ("a task's workers kept dying" if type(error).__name__ == "KilledWorker"
                else "the connection to the scheduler was lost")
        return fail(f"dask scheduler {args.scheduler}: {lost} ({type(error).__name__}: "
                    f"{reason[:200]}); nothing was written", blame=False)
    except BrokenPipeError:
        _quiet_stdout()
        return 0
    except (ValueError, TypeError, DivergenceError) as error:
        return fail(error)
    except OverflowError as error:
        return fail(f"a number in the scenario is too large ({error})")
    except MemoryError:
        return fail("out of memory; reduce the samples, the duration or the batch size")
    except ModuleNotFoundError as error:  # an optional extra that is not installed
        message = _missing_module(error)
        if message is None:
            raise
        return fail(message)
    except OSError as error:  # unwritable, missing, a file where a folder should be
        where = f": {error.filename}" if getattr(error, "filename", None) else ""
        return fail(f"{error.strerror or error}{where}")
    finally:
        working_on(None)


if __name__ == "__main__":
    sys.exit(main())
