"""Output folders that appear whole or not at all, and strict JSON.

:func:`staged_output` hands out a temporary folder next to the target; when the block
succeeds the folder is moved into place (replacing an earlier run), and when it fails
it is deleted, so ``--out`` never holds a half-written result.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["staged_output", "write_json", "to_jsonable", "run_metadata", "Stopwatch"]


@contextlib.contextmanager
def staged_output(target: str | Path) -> Iterator[Path]:
    """Yield a scratch folder that becomes ``target`` when the block completes."""
    target = Path(target).resolve()
    if target.exists() and not target.is_dir():
        raise ValueError(f"--out {target} exists and is not a folder")
    target.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield scratch
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    previous = None
    if target.exists():
        previous = target.with_name(f".{target.name}.old-{os.getpid()}")
        os.replace(target, previous)
    os.replace(scratch, target)
    if previous is not None:
        shutil.rmtree(previous, ignore_errors=True)


def to_jsonable(value):
    """numpy scalars and arrays to plain Python; non-finite floats are an error."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"refusing to write a non-finite number ({value}) to JSON")
        return value
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, data) -> None:
    """Write ``data`` as indented JSON; non-finite numbers raise ``ValueError``."""
    Path(path).write_text(json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


def run_metadata(scenario: dict, seed: int | None, timing_s: dict) -> dict:
    """What every ``summary.json`` records to make a run reproducible."""
    from . import __version__

    return {
        "sensitube_version": __version__,
        "scenario": scenario,
        "seed": seed,
        "timing_s": timing_s,
        "machine": machine_info(),
    }


def machine_info() -> dict:
    import casadi

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "casadi": casadi.__version__,
    }


class Stopwatch:
    """Named wall-clock intervals: ``with watch("simulate"): ...``; ``watch.times``."""

    def __init__(self):
        self.times: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start
