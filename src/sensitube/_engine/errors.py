"""The engine's errors and its one-line warnings."""

from __future__ import annotations

import sys
import threading

__all__ = ["KernelUnavailable", "KernelsRequired", "warn_once"]


class KernelUnavailable(RuntimeError):
    """The closed loop cannot run through a generated kernel (no compiler, MX-only
    construct, unsupported operation, failed compilation); unless the kernels were
    required, callers fall back to CasADi's evaluator with a one-line warning."""


class KernelsRequired(ValueError, RuntimeError):
    """The kernels were required (``compile=True`` or ``SENSITUBE_COMPILE=1``) and cannot
    be used. A ``ValueError`` (the CLI reports it in one line, exit code 2) and, as
    before, a ``RuntimeError``."""


_WARNED: set[str] = set()
_WARN_LOCK = threading.Lock()


def warn_once(message: str) -> None:
    """Print ``sensitube: warning: message`` on stderr, once per process and message."""
    with _WARN_LOCK:
        if message in _WARNED:
            return
        _WARNED.add(message)
    print(f"sensitube: warning: {message}", file=sys.stderr, flush=True)


