"""Output folders that appear whole or not at all, never over a user's files; strict JSON.

:func:`staged_output` hands out a scratch folder next to the target; when the block
succeeds the folder is moved into place, and when it fails (an error, Ctrl-C, SIGTERM)
it is deleted, so ``--out`` never holds a half-written result.

The target must be *usable* (:func:`check_output_folder`): absent, an empty folder, or
an earlier sensitube output, recognised by the marker file :data:`MARKER` that every
output carries and that lists every file sensitube wrote there. Anything else is
refused with an :class:`OutputFolderError` naming the folder, before anything is
written or removed: a folder with files the marker does not list (they are named; a
user's notes, a scenario copied there), a folder without the marker, a file, a mount
point (it cannot be moved aside), the working directory, one of its parents, the home
folder, or a folder that holds a file the run reads (``inputs``).

Two runs never write the same target at once: :func:`output_lock` holds the lock file
``.sensitube-lock-<name>`` in the target's parent (its pid, host, command and start
time) from the start of the run to its end, and a second run is refused at start in one
line naming the first. The lock is also an ``flock``, so a run killed with SIGKILL
leaves a file that the next run takes over (this host, dead pid) and sweeps.

Scratch folders are named ``.sensitube-scratch-<host>-<pid>-<random>`` (and the
earlier output, while it is being replaced, ``.sensitube-old-<host>-<pid>-<random>``)
so that the next run in the same parent folder removes those of processes of this host
that no longer exist (killed with SIGKILL or by a power cut); of an old output only the
files its marker lists are removed, never another file. Folders follow the umask.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import platform
import re
import secrets
import shutil
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..core import interrupts

__all__ = ["MARKER", "OutputFolderError", "check_output_folder", "foreign_files",
           "output_lock", "staged_output", "sweep_stale_scratch", "working_on", "current_work",
           "write_json", "to_jsonable", "run_metadata", "Stopwatch"]

#: The file that marks a folder as a sensitube output (JSON: format and version).
MARKER = ".sensitube-output"
_MARKER_FORMAT = 1
_SCRATCH = re.compile(
    r"^\.sensitube-(?P<kind>scratch|old)-(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)-[0-9a-f]+$")
#: Lock files in the target's parent: ``.sensitube-lock-<target name>`` (a hash of the
#: name where it would not fit the file system).
LOCK_PREFIX = ".sensitube-lock-"
#: Foreign entries named in a refusal (the count of the others follows).
_NAMED = 5
#: Entries of an earlier output looked at before giving up (a folder this large is not one).
_MAX_ENTRIES = 100_000


class OutputFolderError(ValueError):
    """``--out`` cannot be used; the message names the folder and why."""


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:32] or "host"


def _marker(folder: Path) -> dict | None:
    """The content of ``folder``'s :data:`MARKER`, or ``None`` where it is absent or not
    sensitube's."""
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("sensitube_output") == _MARKER_FORMAT \
        else None


def _is_marked(folder: Path) -> bool:
    return _marker(folder) is not None


def _entries(folder: Path, limit: int = _MAX_ENTRIES) -> list[str] | None:
    """Every file, link and empty folder under ``folder`` as a relative POSIX path (an
    empty folder with a trailing ``/``), :data:`MARKER` at the top left out; links are
    not followed. ``None`` beyond ``limit`` entries."""
    found = []
    for here, folders, files in os.walk(folder, followlinks=False):
        relative = Path(here).relative_to(folder)
        links = [name for name in folders if os.path.islink(os.path.join(here, name))]
        folders[:] = sorted(name for name in folders if name not in links)
        for name in sorted(files + links):
            path = (relative / name).as_posix()
            if path != MARKER:
                found.append(path)
        if not files and not folders and not links and here != str(folder):
            found.append(relative.as_posix() + "/")
        if len(found) > limit:
            return None
    return found


def foreign_files(folder: str | Path) -> list[str]:
    """The entries of an output ``folder`` that sensitube did not write: those its
    :data:`MARKER` does not list (every entry when the folder has no marker, or a
    marker of an earlier sensitube that listed nothing). Relative POSIX paths."""
    folder = Path(folder)
    marker = _marker(folder)
    listed = set(marker.get("files", [])) if marker is not None and isinstance(
        marker.get("files"), list) else set()
    entries = _entries(folder)
    if entries is None:
        return [f"more than {_MAX_ENTRIES} files"]
    return [entry for entry in entries if entry not in listed]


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


def _mount_points() -> set[str]:
    """The mount points of this process (Linux ``/proc/self/mountinfo``; empty
    elsewhere). A bind mount of a folder of the same file system is one too, which
    ``os.path.ismount`` does not see (same device)."""
    points = set()
    try:
        with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                fields = line.split(" ")
                if len(fields) > 4:
                    points.add(re.sub(r"\\([0-7]{3})", lambda m: chr(int(m[1], 8)), fields[4]))
    except OSError:
        pass
    return points


def _is_mount_point(folder: Path) -> bool:
    try:
        return os.path.ismount(folder) or str(folder) in _mount_points()
    except OSError:
        return False


def _listing(names: list[str]) -> str:
    shown = ", ".join(names[:_NAMED])
    return shown + (f" and {len(names) - _NAMED} more" if len(names) > _NAMED else "")


def check_output_folder(target: str | Path, inputs=()) -> Path:
    """The resolved ``target`` if sensitube may write it, else :class:`OutputFolderError`.

    Usable: absent (its parents can be created), an empty folder, or a folder holding
    :data:`MARKER` (an earlier output, which a successful run replaces) and nothing the
    marker does not list (else the error names those files: a rerun never removes
    them). Never the working directory, a folder that holds it, the home folder, a
    mount point (it cannot be moved aside), or a folder holding one of ``inputs`` (the
    files the run reads: its scenario), marker or not. Checks also that the closest
    existing parent is a writable folder and that each new name fits the file system.
    Nothing is created.
    """
    try:
        return _check_output_folder(target, inputs)
    except OutputFolderError:
        raise
    except OSError as error:  # e.g. a name too long for the file system, a loop of links
        raise OutputFolderError(f"--out {target}: {error.strerror or error}") from None


def _check_output_folder(target: str | Path, inputs=()) -> Path:
    text = str(target)
    if not text.strip():
        raise OutputFolderError("--out '': give a folder name")
    resolved = Path(os.path.abspath(os.path.expanduser(text)))
    resolved = resolved.resolve()
    why = _protected(resolved)
    if why:
        raise OutputFolderError(f"--out {resolved}: refusing to replace this folder ({why})")
    for item in inputs:
        if item is None:
            continue
        path = Path(os.path.abspath(os.path.expanduser(str(item)))).resolve()
        if path == resolved or path.is_relative_to(resolved):
            raise OutputFolderError(f"--out {resolved}: the folder holds {path}, which this "
                                    "run reads; choose another folder")
    if resolved.exists() or resolved.is_symlink():
        if not resolved.is_dir():
            raise OutputFolderError(f"--out {resolved}: exists and is not a folder")
        if not os.access(resolved, os.R_OK | os.X_OK):
            raise OutputFolderError(f"--out {resolved}: the folder cannot be read")
        if _is_mount_point(resolved):
            raise OutputFolderError(
                f"--out {resolved}: is a mount point, which cannot be moved aside and "
                f"replaced; give a folder inside it (e.g. {resolved / 'run'})")
        if any(resolved.iterdir()):
            marker = _marker(resolved)
            if marker is None:
                raise OutputFolderError(
                    f"--out {resolved}: the folder holds files that sensitube did not write "
                    f"(no {MARKER}); choose an empty or new folder")
            foreign = foreign_files(resolved)
            if foreign:
                legacy = "" if isinstance(marker.get("files"), list) else \
                    f" (its {MARKER}, of an earlier sensitube, lists no files)"
                raise OutputFolderError(
                    f"--out {resolved}: the folder holds files that sensitube did not write: "
                    f"{_listing(foreign)}{legacy}; move them away or choose another folder")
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


# --------------------------------------------------------------------------- locks
_locks: dict[str, list] = {}   # lock path -> [fd, holders] of this process
_locks_guard = threading.Lock()


def _lock_path(target: Path) -> Path:
    name = LOCK_PREFIX + target.name
    if len(os.fsencode(name)) > min(_name_max(target.parent), 255):
        name = LOCK_PREFIX + hashlib.sha256(os.fsencode(target.name)).hexdigest()[:24]
    return target.parent / name


def _flock(fd: int) -> bool | None:
    """Take the ``flock`` of ``fd`` without waiting: ``True``, ``False`` when another
    process holds it, ``None`` where the file system has no such locks."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError as error:
        if error.errno in (errno.EAGAIN, errno.EACCES):
            return False
        return None
    return True


def _read_owner(fd: int) -> dict | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = json.loads(os.read(fd, 65536).decode("utf-8", "replace") or "null")
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("pid"), int) else None


def _owner_alive(owner: dict | None) -> bool:
    """Whether the run named in a lock file may still be running."""
    if owner is None:
        return False
    if owner.get("host") != _host():
        return True  # another machine's run: sensitube cannot tell
    return owner["pid"] != os.getpid() and _process_exists(owner["pid"])


def _describe(owner: dict | None) -> str:
    if owner is None:
        return "another sensitube run"
    started = owner.get("started")
    since = f", started {started}" if isinstance(started, str) else ""
    command = owner.get("command")
    what = command if isinstance(command, str) and command else "sensitube"
    return f"{what} (pid {owner['pid']} on {owner.get('host')}{since})"


def _busy(target: Path, lock: Path, owner: dict | None) -> OutputFolderError:
    return OutputFolderError(
        f"--out {target}: {_describe(owner)} is writing this folder; wait for it to end "
        f"(or, if it is gone, remove {lock})")


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


def _acquire(target: Path, lock: Path, command: str) -> int:
    for attempt in range(20):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            taken = _flock(fd)
            if taken is False:
                owner = _read_owner(fd)
                if _owner_alive(owner) or attempt >= 10:
                    raise _busy(target, lock, owner)
                os.close(fd)  # a dead run's lock that a sweep holds for an instant
                time.sleep(0.02)
                continue
            if not _same_file(fd, lock):  # removed or replaced since it was opened
                os.close(fd)
                continue
            owner = _read_owner(fd)
            if _owner_alive(owner):
                raise _busy(target, lock, owner)
            content = json.dumps({"pid": os.getpid(), "host": _host(),
                                  "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                                  "command": command, "target": str(target)}).encode()
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, content)
            return fd
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            raise
    raise OutputFolderError(f"--out {target}: cannot take the lock {lock}")


def _release(lock: Path, fd: int) -> None:
    if _same_file(fd, lock):
        with contextlib.suppress(OSError):
            os.unlink(lock)
    with contextlib.suppress(OSError):
        os.close(fd)


def _command() -> str:
    words = [os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python",
             *sys.argv[1:2]]
    if words[0] in ("__main__.py", "-m", "-c"):
        words[0] = "sensitube"
    return " ".join(words)


@contextlib.contextmanager
def output_lock(target: str | Path, command: str | None = None) -> Iterator[Path]:
    """Hold the lock of output folder ``target`` for the block: yields ``target``
    resolved (and checked, :func:`check_output_folder`).

    The lock file (:data:`LOCK_PREFIX` and the target's name, in its parent, created
    with the parents it needs) records this process's pid, host, ``command`` (default:
    the program and its verb) and start time. If another live process holds it, an
    :class:`OutputFolderError` names that run. A lock left by a dead process of this
    host is taken over. A process may take the lock it holds again (the CLI takes it
    before a verb starts, :func:`staged_output` inside the verb). The lock file, and
    the parent folders created for it if they are still empty, are removed at the end.
    """
    target = check_output_folder(target)
    created = []
    parent = target.parent
    while not parent.exists():
        created.append(parent)
        parent = parent.parent
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = _lock_path(target)
    key = str(lock)
    with _locks_guard:
        held = _locks.get(key)
        if held is not None:
            held[1] += 1
        else:
            try:
                fd = _acquire(target, lock, command or _command())
            except BaseException:
                for folder in created:
                    with contextlib.suppress(OSError):
                        folder.rmdir()
                raise
            _locks[key] = held = [fd, 1]
    try:
        yield target
    finally:
        with _locks_guard:
            held[1] -= 1
            if held[1] == 0:
                del _locks[key]
                _release(lock, held[0])
                for folder in created:
                    with contextlib.suppress(OSError):
                        folder.rmdir()


def _sweep_lock(entry: Path) -> bool:
    """Remove a lock file that no live process holds (this host, dead pid)."""
    try:
        fd = os.open(entry, os.O_RDWR | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return False
    try:
        if _flock(fd) is False or str(entry) in _locks:
            return False
        owner = _read_owner(fd)
        if owner is None or owner.get("host") != _host() or _owner_alive(owner):
            return False
        if _same_file(fd, entry):
            os.unlink(entry)
            return True
        return False
    except OSError:
        return False
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)


def _remove_output(folder: Path) -> bool:
    """Remove an earlier output moved aside: the files its marker lists, the marker,
    then the folders left empty. Anything else stays; returns whether the folder is
    gone."""
    marker = _marker(folder)
    listed = marker.get("files", []) if marker is not None else []
    for entry in listed if isinstance(listed, list) else []:
        if not isinstance(entry, str) or entry.startswith("/") or ".." in entry.split("/"):
            continue
        path = folder / entry.rstrip("/")
        parents = path.relative_to(folder).parents
        if any((folder / part).is_symlink() for part in parents if str(part) != "."):
            continue  # never through a link, out of the folder
        with contextlib.suppress(OSError):
            if path.is_symlink() or path.is_file():
                path.unlink()
    with contextlib.suppress(OSError):
        (folder / MARKER).unlink()
    for here, _, _ in sorted(os.walk(folder), key=lambda item: -len(item[0])):
        with contextlib.suppress(OSError):
            os.rmdir(here)
    return not folder.exists()


def _keep_leftovers(folder: Path, name: str) -> None:
    """Give an old output that still holds files a name the sweep leaves alone, and
    say so."""
    kept = folder.parent / f"{name[:200]}.kept-{time.strftime('%Y%m%d-%H%M%S')}-" \
                           f"{secrets.token_hex(2)}"
    with contextlib.suppress(OSError):
        os.replace(folder, kept)
        folder = kept
    print(f"sensitube: warning: files that sensitube did not write were kept in {folder}",
          file=sys.stderr, flush=True)


def sweep_stale_scratch(parent: Path) -> list[Path]:
    """Remove the scratch folders and lock files in ``parent`` left by dead processes of
    this host; returns what was removed. Of an old output being replaced
    (``.sensitube-old-...``) only what its marker lists is removed."""
    removed = []
    host = _host()
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if entry.name.startswith(LOCK_PREFIX):
            if entry.is_file() and not entry.is_symlink() and _sweep_lock(entry):
                removed.append(entry)
            continue
        match = _SCRATCH.match(entry.name)
        if (match and match["host"] == host and int(match["pid"]) != os.getpid()
                and not _process_exists(int(match["pid"])) and entry.is_dir()
                and not entry.is_symlink()):
            if match["kind"] == "scratch":
                shutil.rmtree(entry, ignore_errors=True)
            elif not _remove_output(entry):
                _keep_leftovers(entry, "sensitube-old")
                continue
            removed.append(entry)
    return removed


def _scratch_name(kind: str) -> str:
    return f".sensitube-{kind}-{_host()}-{os.getpid()}-{secrets.token_hex(4)}"


@contextlib.contextmanager
def staged_output(target: str | Path) -> Iterator[Path]:
    """Yield a scratch folder that becomes ``target`` when the block completes.

    ``target`` is checked first (:func:`check_output_folder`) and locked for the block
    (:func:`output_lock`); an :class:`OutputFolderError` leaves everything as it was.
    On success the scratch folder receives :data:`MARKER`, listing every file in it,
    and replaces ``target`` (an earlier output is moved aside, then the files its
    marker lists are deleted: a file that appeared there meanwhile is kept); on any
    exception, Ctrl-C and SIGTERM included, the scratch folder is deleted and ``target``
    is left untouched. A signal whose exception was swallowed on the way (see
    :mod:`sensitube.core.interrupts`) is raised again before the folder is moved into
    place. If the move itself fails, the earlier output is put back and the error
    names the folder that holds the new results.
    """
    with output_lock(target) as target:
        sweep_stale_scratch(target.parent)
        scratch = target.parent / _scratch_name("scratch")
        try:
            scratch.mkdir(mode=0o777)  # the umask applies
            yield scratch
            working_on(None)  # what fails from here is the output folder, not the last case
            files = _entries(scratch) or []
            (scratch / MARKER).write_text(json.dumps({"sensitube_output": _MARKER_FORMAT,
                                                      "sensitube_version": _version(),
                                                      "files": files}) + "\n")
            interrupts.checkpoint()
            check_output_folder(target)  # still usable after the run (nothing appeared there)
        except BaseException:
            shutil.rmtree(scratch, ignore_errors=True)
            raise
        _move_into_place(scratch, target)


def _move_into_place(scratch: Path, target: Path) -> None:
    previous = None
    with interrupts.deferred():
        try:
            if target.exists():
                previous = target.parent / _scratch_name("old")
                os.replace(target, previous)
                foreign = foreign_files(previous)
                if foreign:  # appeared after the last check: put everything back
                    os.replace(previous, target)
                    previous = None
                    raise OutputFolderError(
                        f"--out {target}: the folder holds files that sensitube did not "
                        f"write: {_listing(foreign)}; move them away or choose another "
                        "folder")
            os.replace(scratch, target)
        except OSError as error:
            if previous is not None:
                with contextlib.suppress(OSError):
                    os.replace(previous, target)
            kept = target.parent / f".sensitube-results-{_host()}-{os.getpid()}-" \
                                   f"{secrets.token_hex(4)}"
            with contextlib.suppress(OSError):
                os.replace(scratch, kept)
                scratch = kept
            raise OutputFolderError(f"--out {target}: cannot move the results into place "
                                    f"({error.strerror or error}); they are in {scratch}") \
                from None
        except OutputFolderError:
            shutil.rmtree(scratch, ignore_errors=True)
            raise
    if previous is not None and not _remove_output(previous):
        _keep_leftovers(previous, target.name)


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


def to_jsonable(value, _limits: bool = False):
    """numpy scalars and arrays to plain Python; non-finite floats are an error.

    One exception: under a key that ends in ``limits`` or ``limit`` (``input_limits``,
    ``position_limits``), an infinite number means "no limit" (a URDF joint without an
    effort limit) and is written as the largest float, ``±1.7976931348623157e308``,
    which strict JSON can hold and which compares as no limit. NaN stays an error."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, _is_limit_key(k)) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, _limits) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), _limits)
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        if _limits and math.isinf(value):
            return math.copysign(sys.float_info.max, value)
        if not math.isfinite(value):
            raise ValueError(f"refusing to write a non-finite number ({value}) to JSON")
        return value
    if isinstance(value, Path):
        return str(value)
    return value


def _is_limit_key(key) -> bool:
    return isinstance(key, str) and (key.endswith("limits") or key.endswith("limit"))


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
