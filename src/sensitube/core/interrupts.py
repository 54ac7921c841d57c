"""Ctrl-C and SIGTERM that always stop a run.

Python's default SIGINT handler raises ``KeyboardInterrupt`` at the next bytecode; when
that bytecode runs inside a C extension's callback (CasADi's conversion of a numpy
array, ``ca.DM(array)``, tries several protocols and clears the errors of those that
fail), the exception is cleared with them and the run carries on. :func:`handled`
replaces the handlers of SIGINT and SIGTERM by one that *records* the signal before
raising, so that a swallowed interrupt is raised again at the next :func:`checkpoint`.
The campaigns call it between batches and :func:`sensitube.report.output.staged_output` before
it moves a finished folder into place, so an interrupted run never writes its output.

SIGTERM raises :class:`Terminated` (a ``BaseException``, like ``KeyboardInterrupt``), so
``finally`` blocks and the scratch-folder cleanup of ``staged_output`` run on ``kill``.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["Terminated", "handled", "checkpoint", "pending", "deferred"]


class Terminated(BaseException):
    """The process received SIGTERM (exit code 143 at the CLI)."""


_pending: int | None = None


def _record(signum, frame):
    global _pending
    _pending = signum
    _raise(signum)


def _raise(signum):
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Terminated(f"terminated by signal {signum}")


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Handle SIGINT and SIGTERM as described above inside the block, then restore the
    previous handlers (main thread only; elsewhere the block runs unchanged)."""
    global _pending
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    names = [name for name in ("SIGINT", "SIGTERM") if hasattr(signal, name)]
    previous = {name: signal.getsignal(getattr(signal, name)) for name in names}
    _pending = None
    for name in names:
        signal.signal(getattr(signal, name), _record)
    try:
        yield
    finally:
        for name in names:
            signal.signal(getattr(signal, name), previous[name])
        _pending = None


def pending() -> int | None:
    """The number of the signal received inside :func:`handled`, or ``None``."""
    return _pending


def checkpoint() -> None:
    """Raise ``KeyboardInterrupt`` (SIGINT) or :class:`Terminated` (SIGTERM) again if a
    signal was received, even if its first exception was swallowed."""
    if _pending is not None:
        _raise(_pending)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back for a few instructions that must not be cut in two
    (two renames); a signal received meanwhile is delivered when the block ends."""
    block = getattr(signal, "pthread_sigmask", None)
    if block is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = {getattr(signal, name) for name in ("SIGINT", "SIGTERM") if hasattr(signal, name)}
    previous = block(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        block(signal.SIG_SETMASK, previous)
