"""Output folders that appear whole or not at all, never over a user's files; strict JSON.

:func:`staged_output` hands out a scratch folder next to the target; when the block
succeeds the folder is moved into place, and when it fails (an error, Ctrl-C, SIGTERM)
it is deleted, so ``--out`` never holds a half-written result.

The target must be *usable* (:func:`check_output_folder`): absent, an empty folder, or
an earlier sensitube output, recognised by the marker file :data:`MARKER` that every
output carries. Anything else (a folder with other files, a file, the working
directory, one of its parents, the home folder) is refused with an
:class:`OutputFolderError` naming the folder, before anything is written or removed.

Scratch folders are named ``.sensitube-scratch-<host>-<pid>-<random>`` (and the
earlier output, while it is being replaced, ``.sensitube-old-<host>-<pid>-<random>``)
so that the next run in the same parent folder removes those of processes of this host
that no longer exist (killed with SIGKILL or by a power cut). Folders follow the umask.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import re
import secrets
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..core import interrupts

__all__ = ["MARKER", "OutputFolderError", "check_output_folder", "staged_output",
           "sweep_stale_scratch", "working_on", "current_work", "write_json", "to_jsonable",
           "run_metadata", "Stopwatch"]

#: The file that marks a folder as a sensitube output (JSON: format and version).
MARKER = ".sensitube-output"
_MARKER_FORMAT = 1
_SCRATCH = re.compile(
    r"^\.sensitube-(?:scratch|old)-(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)-[0-9a-f]+$")


class OutputFolderError(ValueError):
    """``--out`` cannot be used; the message names the folder and why."""


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:32] or "host"


def _is_marked(folder: Path) -> bool:
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("sensitube_output") == _MARKER_FORMAT


def _protected(target: Path) -> str | None:
    """Why ``target`` must never be replaced, or ``None``."""
    cwd = Path.cwd().resolve()
    if target == cwd:
        return "it is the working directory"
    if cwd.is_relative_to(target):
        return "it holds the working directory"
    try:
        home = Path.home().resolve()
    except (RuntimeError, KeyError):  # no home folder known
        return None
    if target == home or home.is_relative_to(target):
        return "it is or holds the home folder"
    return None


def _name_max(folder: Path) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError, AttributeError):
        return 255


def check_output_folder(target: str | Path) -> Path:
    """The resolved ``target`` if sensitube may write it, else :class:`OutputFolderError`.

    Usable: absent (its parents can be created), an empty folder, or a folder holding
    :data:`MARKER` (an earlier output, which a successful run replaces). Never the
    working directory, a folder that holds it, or the home folder, marker or not.
    Checks also that the closest existing parent is a writable folder and that each
    new name fits the file system. Nothing is created.
    """
    try:
        return _check_output_folder(target)
    except OutputFolderError:
        raise
    except OSError as error:  # e.g. a name too long for the file system, a loop of links
        raise OutputFolderError(f"--out {target}: {error.strerror or error}") from None


def _check_output_folder(target: str | Path) -> Path:
    text = str(target)
    if not text.strip():
        raise OutputFolderError("--out '': give a folder name")
    resolved = Path(os.path.abspath(os.path.expanduser(text)))
    resolved = resolved.resolve()
    why = _protected(resolved)
    if why:
        raise OutputFolderError(f"--out {resolved}: refusing to replace this folder ({why})")
    if resolved.exists() or resolved.is_symlink():
        if not resolved.is_dir():
            raise OutputFolderError(f"--out {resolved}: exists and is not a folder")
        if not os.access(resolved, os.R_OK | os.X_OK):
            raise OutputFolderError(f"--out {resolved}: the folder cannot be read")
        if any(resolved.iterdir()) and not _is_marked(resolved):
            raise OutputFolderError(
                f"--out {resolved}: the folder holds files that sensitube did not write "
                f"(no {MARKER}); choose an empty or new folder")
    parent, missing = resolved.parent, [resolved.name]
    while not parent.exists():
        if parent.is_symlink():
            raise OutputFolderError(f"--out {resolved}: {parent} is a broken link")
        missing.append(parent.name)
        parent = parent.parent
    if not parent.is_dir():
        raise OutputFolderError(f"--out {resolved}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputFolderError(f"--out {resolved}: {parent} is not writable")
    longest = _name_max(parent)
    for name in missing + [resolved.name]:
        if len(os.fsencode(name)) > longest:
            raise OutputFolderError(f"--out {resolved}: the name {name[:20]}... is longer "
                                    f"than the {longest} bytes the file system allows")
    return resolved


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def sweep_stale_scratch(parent: Path) -> list[Path]:
    """Remove the scratch folders in ``parent`` left by dead processes of this host;
    returns what was removed."""
    removed = []
    host = _host()
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = _SCRATCH.match(entry.name)
        if (match and match["host"] == host and int(match["pid"]) != os.getpid()
                and not _process_exists(int(match["pid"])) and entry.is_dir()
                and not entry.is_symlink()):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def _scratch_name(kind: str) -> str:
    return f".sensitube-{kind}-{_host()}-{os.getpid()}-{secrets.token_hex(4)}"


@contextlib.contextmanager
def staged_output(target: str | Path) -> Iterator[Path]:
    """Yield a scratch folder that becomes ``target`` when the block completes.

    ``target`` is checked first (:func:`check_output_folder`); an
    :class:`OutputFolderError` leaves everything as it was. On success the scratch
    folder receives :data:`MARKER` and replaces ``target`` (an earlier output is moved
    aside, then deleted); on any exception, Ctrl-C and SIGTERM included, the scratch
    folder is deleted and ``target`` is left untouched. A signal whose exception was
    swallowed on the way (see :mod:`sensitube.core.interrupts`) is raised again before the
    folder is moved into place.
    """
    target = check_output_folder(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_scratch(target.parent)
    scratch = target.parent / _scratch_name("scratch")
    try:
        scratch.mkdir(mode=0o777)  # the umask applies
        yield scratch
        (scratch / MARKER).write_text(json.dumps({"sensitube_output": _MARKER_FORMAT,
                                                  "sensitube_version": _version()}) + "\n")
        interrupts.checkpoint()
        check_output_folder(target)  # still usable after the run (nothing appeared there)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    previous = None
    with interrupts.deferred():
        if target.exists():
            previous = target.parent / _scratch_name("old")
            os.replace(target, previous)
        os.replace(scratch, target)
    if previous is not None:
        shutil.rmtree(previous, ignore_errors=True)


def _version() -> str:
    from .. import __version__

    return __version__


_work: list[str] = []


def working_on(label: str | None) -> None:
    """Name what the run is doing now (``"case 2"``, ``"test flight 3"``): one line in a
    study's loop. The CLI prefixes an error with it (``... error: case 2: closed loop
    diverged ...``); ``None`` clears it."""
    _work[:] = [] if label is None else [str(label)]


def current_work() -> str | None:
    """The label of the last :func:`working_on`, or ``None``."""
    return _work[0] if _work else None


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
    from .. import __version__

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
