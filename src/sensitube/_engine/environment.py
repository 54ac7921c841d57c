"""Every environment variable sensitube reads, in one place.

Each variable is read by one function below, when it is called (never at import), and
a value it cannot use is a ``ValueError`` naming the variable. Unset and empty are the
same. The defaults that a variable overrides live with the code that uses them; these
functions return ``None`` when the variable is unset.

=========================  ===========================================================
``SENSITUBE_COMPILE``      ``1`` the C kernels or an error, ``0`` CasADi only
                           (:func:`compile_setting`)
``SENSITUBE_CACHE_DIR``    the kernel cache folder (:func:`cache_dir`, with
                           ``XDG_CACHE_HOME``)
``SENSITUBE_CACHE_MAX_MB`` the cache's size cap in MB, ``inf`` for none
                           (:func:`cache_max_mb`)
``CC``                     the C compiler, split as a shell splits it
                           (:func:`compiler_command`)
``SENSITUBE_CFLAGS``       replaces the kernels' optimisation flags
                           (:func:`kernel_flags`)
``SENSITUBE_LANES``        the kernels' SIMD width in doubles (:func:`lanes_setting`)
``SENSITUBE_THREADS``      threads of a simulation batch or a batched propagation
                           (:func:`threads_setting`)
``SENSITUBE_SCHEDULER``    the default dask scheduler address of the CLI
                           (:func:`scheduler`)
``SENSITUBE_DASK_TIMEOUT`` how long connecting to a scheduler may take
                           (:func:`dask_timeout`)
=========================  ===========================================================
"""

from __future__ import annotations

import math
import os
import shlex
from pathlib import Path

__all__ = [
    "LANE_CHOICES",
    "cache_dir",
    "cache_max_mb",
    "compile_setting",
    "compiler_command",
    "dask_timeout",
    "kernel_flags",
    "lanes_setting",
    "raw",
    "scheduler",
    "threads_setting",
]

#: SIMD widths (doubles per vector) the kernels can be written for.
LANE_CHOICES = (1, 2, 4, 8, 16)


def raw(name: str) -> str:
    """The value of ``$name``, stripped; ``""`` when unset."""
    return os.environ.get(name, "").strip()


def _words(name: str) -> tuple[str, ...] | None:
    value = raw(name)
    try:
        return tuple(shlex.split(value)) if value else None
    except ValueError as error:
        raise ValueError(f"{name} cannot be split into words ({error}): {value!r}") from None


def compile_setting() -> bool | None:
    """``$SENSITUBE_COMPILE``: ``1`` kernels or an error, ``0`` CasADi only, unset or
    empty automatic (``None``)."""
    value = raw("SENSITUBE_COMPILE")
    if value not in ("", "0", "1"):
        raise ValueError(f"SENSITUBE_COMPILE must be 1 or 0 (or unset), got {value!r}")
    return None if value == "" else value == "1"


def cache_dir() -> Path:
    """The configured cache folder: ``$SENSITUBE_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/sensitube``, else ``~/.cache/sensitube`` (see
    :func:`sensitube._engine.cache.kernel_cache` for the folder actually used)."""
    configured = raw("SENSITUBE_CACHE_DIR")
    if configured:
        return Path(configured).expanduser()
    base = raw("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sensitube"


def cache_max_mb() -> float | None:
    """``$SENSITUBE_CACHE_MAX_MB``: megabytes > 0 (``inf``: no cap), or ``None``."""
    value = raw("SENSITUBE_CACHE_MAX_MB")
    if not value:
        return None
    try:
        megabytes = float(value)
    except ValueError:
        megabytes = math.nan
    if not megabytes > 0:  # also NaN
        raise ValueError(f"SENSITUBE_CACHE_MAX_MB must be a number of megabytes > 0 "
                         f"(inf: no cap), got {value!r}")
    return megabytes


def compiler_command() -> tuple[str, ...]:
    """``$CC`` split as a shell splits it (``gcc -O2``, ``ccache gcc``), else ``cc``."""
    return _words("CC") or ("cc",)


def kernel_flags() -> tuple[str, ...] | None:
    """``$SENSITUBE_CFLAGS`` split as a shell splits it, or ``None``."""
    return _words("SENSITUBE_CFLAGS")


def lanes_setting() -> int | None:
    """``$SENSITUBE_LANES``: a SIMD width in :data:`LANE_CHOICES`, or ``None`` (unset)."""
    value = raw("SENSITUBE_LANES")
    if not value:
        return None
    if not value.isdigit() or int(value) not in LANE_CHOICES:
        raise ValueError(f"SENSITUBE_LANES must be one of "
                         f"{', '.join(map(str, LANE_CHOICES))} (doubles per SIMD vector), "
                         f"got {value!r}")
    return int(value)


def threads_setting() -> int | None:
    """``$SENSITUBE_THREADS``: an integer >= 1, or ``None`` (unset)."""
    value = raw("SENSITUBE_THREADS")
    if not value:
        return None
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"SENSITUBE_THREADS must be an integer >= 1, got {value!r}")
    return int(value)


def scheduler() -> str | None:
    """``$SENSITUBE_SCHEDULER``: a dask scheduler address, or ``None`` (in-process)."""
    return raw("SENSITUBE_SCHEDULER") or None


def dask_timeout() -> str:
    """``$SENSITUBE_DASK_TIMEOUT`` (a dask duration such as ``30s``), default ``"30s"``."""
    return raw("SENSITUBE_DASK_TIMEOUT") or "30s"
