r"""Generated C for the closed loop, compiled once and cached by content hash.

Two things live here.

* :func:`compiled`: any ``casadi.Function`` evaluated through CasADi's own generated C
  (``casadi.external``), for callers that want a compiled CasADi function.
* The *kernels* behind :meth:`ClosedLoopSystem.propagate` and
  :meth:`ClosedLoopSystem.simulate`: whole RK4 trajectories in one C call, written
  from the instruction list of the traced closed loop
  :math:`G(x, r, p, p_c) = (F(x, r, p, p_c),\ h(x, r, p_c))`.

Kernel design (see ``docs/performance.md`` for the measurements behind it)
--------------------------------------------------------------------------
*Loop-invariant hoisting.* Every instruction whose operands depend only on the
parameters (plant ``p``, controller ``p_c``) and constants is evaluated once per
trajectory in ``prepare``; the per-stage code reads the results. For a controller
at the nominal parameters this takes, e.g., the factorisation of the Tilthex's
constant allocation matrix out of the time loop.

*Forward-mode sensitivities.* The sensitivity kernel does not form Jacobians. It
propagates the tracked columns of :math:`S = \partial x/\partial\gamma` through the
instructions of ``G`` as tangents (forward mode with the columns of ``S`` as seeds,
plus unit seeds on the plant parameters), so each RK4 stage computes
:math:`F_x S + F_p E` and :math:`h_x S` directly: the exact derivative of the same RK4
map as the nominal, stage by stage. The linearised instructions are first reduced by
cross-country elimination (see :class:`_Emitter`); tangents are GNU C vectors of
:func:`lanes` doubles, the tracked columns filling whole vectors and a narrower tail.

*Batched simulations.* The simulation kernel runs :func:`lanes` samples in the lanes
of the same vectors; values that do not depend on the sample (the reference, ``dt``)
stay scalars. Lanes never interact, so a sample's result does not depend on which
other samples share its batch.

The generated code uses element-wise IEEE operations, libm and correctly rounded
fused multiply-adds (in the tangents only), and is compiled with
``-ffp-contract=off``: a kernel gives bit-identical results wherever it runs (scalar or
vector lanes, one thread or many, in-process or on a dask worker with the same
compiler and libm), and the nominal of ``propagate`` is bitwise the ``simulate`` run.
The SIMD width (:func:`lanes`) changes no operation either (see :meth:`_Emitter._dot`
and :data:`_COST_WIDTH`), so results are bitwise the same for every width.

Cache
-----
Libraries are named ``<name>-<hash>.so`` in :func:`kernel_cache`: the folder of
:func:`cache_dir` (``$SENSITUBE_CACHE_DIR``, else ``$XDG_CACHE_HOME/sensitube``, else
``~/.cache/sensitube``), created with mode 0700, when :func:`cache_problem` finds it
private to this user, else a private folder for the process (with a one-line warning).
The hash covers the C source, the compiler command and flags, the CPU (the flags
include ``-march=native``) and the CasADi version. Each library has a ``.sha256`` file
recording its content's hash; a library is loaded only when it is a private file of this
user whose content matches it, and is otherwise rebuilt, with a one-line warning.
Compilation writes scratch files that are renamed into place, so concurrent processes
never load a half-written library. The least recently used libraries are evicted beyond
:func:`cache_limit_bytes`. ``$CC`` picks the compiler (split as a shell splits it) and
``$SENSITUBE_CFLAGS`` replaces the optimisation flags.

Environment
-----------
Each variable is read by one function of the "environment" section below, when it is
needed, and a value it cannot use is a ``ValueError`` naming the variable.
"""

from __future__ import annotations

import atexit
import ctypes
import hashlib
import math
import os
import platform
import re
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np

__all__ = [
    "CACHE_LIMIT_MB",
    "CacheEntry",
    "KernelUnavailable",
    "KernelsRequired",
    "Seeds",
    "SensitivityKernel",
    "SimulationKernel",
    "StageProgram",
    "cache_dir",
    "cache_entries",
    "cache_limit_bytes",
    "cache_problem",
    "clear_cache",
    "compile_setting",
    "compiled",
    "compiler_available",
    "compiler_command",
    "evict",
    "find_compiler",
    "kernel_cache",
    "lanes",
    "sweep_scratch",
    "warn_once",
]


_SHARED = ("-fPIC", "-shared")
#: Optimisation flags of the kernels. ``-O1`` compiles the large straight-line stage
#: functions about 2x faster than ``-O3`` and runs faster here (measured, see
#: docs/performance.md); ``-ffp-contract=off`` keeps results bit-reproducible.
_KERNEL_FLAGS = ("-O1", "-march=native", "-fno-math-errno", "-ffp-contract=off",
                 "-fno-strict-aliasing")
#: Flags of :func:`compiled` (CasADi's own generated C).
_FLAGS = ("-O3", "-fno-math-errno")
#: Default size cap of the kernel cache (``$SENSITUBE_CACHE_MAX_MB`` overrides).
CACHE_LIMIT_MB = 200.0
#: SIMD widths (doubles per vector) the kernels can be written for.
_LANE_CHOICES = (1, 2, 4, 8, 16)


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


# --------------------------------------------------------------------------- environment
# Every environment variable of the engine, each read by one function, when it is called.
def _environment(name: str) -> str:
    return os.environ.get(name, "").strip()


def compile_setting() -> bool | None:
    """``$SENSITUBE_COMPILE``: ``1`` kernels or an error, ``0`` CasADi only, unset or
    empty automatic (``None``)."""
    value = _environment("SENSITUBE_COMPILE")
    if value not in ("", "0", "1"):
        raise ValueError(f"SENSITUBE_COMPILE must be 1 or 0 (or unset), got {value!r}")
    return None if value == "" else value == "1"


def cache_dir() -> Path:
    """The configured cache folder: ``$SENSITUBE_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/sensitube``, else ``~/.cache/sensitube`` (see :func:`kernel_cache`
    for the folder actually used)."""
    configured = _environment("SENSITUBE_CACHE_DIR")
    if configured:
        return Path(configured).expanduser()
    base = _environment("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sensitube"


def cache_limit_bytes() -> float:
    """``$SENSITUBE_CACHE_MAX_MB`` (default :data:`CACHE_LIMIT_MB`; ``inf``: no cap) in
    bytes."""
    value = _environment("SENSITUBE_CACHE_MAX_MB")
    if not value:
        return CACHE_LIMIT_MB * 1e6
    try:
        megabytes = float(value)
    except ValueError:
        megabytes = math.nan
    if not megabytes > 0:  # also NaN
        raise ValueError(f"SENSITUBE_CACHE_MAX_MB must be a number of megabytes > 0 "
                         f"(inf: no cap), got {value!r}")
    return megabytes * 1e6


def compiler_command() -> tuple[str, ...]:
    """``$CC`` split as a shell splits it (``gcc -O2``, ``ccache gcc``), else ``cc``."""
    value = _environment("CC")
    try:
        command = tuple(shlex.split(value)) if value else ("cc",)
    except ValueError as error:
        raise ValueError(f"CC cannot be split into words ({error}): {value!r}") from None
    return command or ("cc",)


def _kernel_flags() -> tuple[str, ...]:
    """``$SENSITUBE_CFLAGS`` (split as a shell splits it) or :data:`_KERNEL_FLAGS`."""
    value = _environment("SENSITUBE_CFLAGS")
    try:
        return tuple(shlex.split(value)) if value else _KERNEL_FLAGS
    except ValueError as error:
        raise ValueError(f"SENSITUBE_CFLAGS cannot be split into words ({error}): "
                         f"{value!r}") from None


def _lanes_setting() -> int | None:
    """``$SENSITUBE_LANES``: a SIMD width in :data:`_LANE_CHOICES`, or ``None`` (unset)."""
    value = _environment("SENSITUBE_LANES")
    if not value:
        return None
    if not value.isdigit() or int(value) not in _LANE_CHOICES:
        raise ValueError(f"SENSITUBE_LANES must be one of "
                         f"{', '.join(map(str, _LANE_CHOICES))} (doubles per SIMD vector), "
                         f"got {value!r}")
    return int(value)


def _threads(requested: int | None) -> int:
    """Threads for a simulation batch: ``requested``, else ``$SENSITUBE_THREADS``, else
    the CPU count."""
    if requested is not None:
        return max(int(requested), 1)
    value = _environment("SENSITUBE_THREADS")
    if not value:
        return max(os.cpu_count() or 1, 1)
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"SENSITUBE_THREADS must be an integer >= 1, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------- compiler
def compiler_available() -> bool:
    """Whether the C compiler (:func:`compiler_command`) is on the ``PATH``."""
    return shutil.which(compiler_command()[0]) is not None


def find_compiler() -> tuple[str, ...]:
    """The C compiler's command as words (:func:`compiler_command`);
    :class:`KernelUnavailable` if its program is not on the ``PATH``."""
    command = compiler_command()
    if shutil.which(command[0]) is None:
        origin = f"CC={_environment('CC')!r}" if _environment("CC") else "the default"
        raise KernelUnavailable(f"no C compiler: {command[0]!r} ({origin}) is not on the PATH "
                                "(set CC, or SENSITUBE_COMPILE=0)")
    return command


@lru_cache(maxsize=1)
def _cpu_fingerprint() -> str:
    """What ``-march=native`` resolves from: the CPU model and its feature flags."""
    parts = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            for line in info:
                if line.startswith(("model name", "flags", "Features", "CPU part")):
                    parts.append(line.strip())
                if line.strip() == "":  # the first processor is enough
                    break
    except OSError:
        pass
    return "\n".join(parts)


@lru_cache(maxsize=8)
def _target_lanes(command: tuple[str, ...], flags: tuple[str, ...]) -> int:
    try:
        result = subprocess.run([*command, *flags, "-dM", "-E", "-x", "c", os.devnull],
                                capture_output=True, text=True, timeout=60)
        macros = result.stdout
    except (OSError, subprocess.SubprocessError):
        macros = ""
    if "__AVX512F__" in macros:
        return 8
    if "__AVX__" in macros:
        return 4
    return 2


def lanes() -> int:
    """Doubles per SIMD vector of the kernels: the widest the compiler targets here.

    8 with AVX-512, 4 with AVX, 2 otherwise (``$SENSITUBE_LANES`` overrides). Vectors
    wider than the hardware's are split by the compiler into slow sequences, so the
    width follows what ``-march=native`` enables. The width changes the speed, never
    the results (see :class:`_Emitter`).
    """
    setting = _lanes_setting()
    if setting is not None:
        return setting
    try:
        command = find_compiler()
    except KernelUnavailable:
        return 2
    return _target_lanes(command, _kernel_flags())


def _first_error(log: str) -> str:
    """The compiler's first error line (else its last line), for a one-line message."""
    lines = [line.strip() for line in log.splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    return (errors or lines or ["no output"])[0][:300]


# --------------------------------------------------------------------------- the cache
# Trust, as ssh trusts its keys: the cache folder, its parents, and every file loaded
# from it must belong to this user (or root, for the parents) and must not be writable
# by group or others (parents may be, with the sticky bit, as /tmp is). A library is
# loaded only when its content matches the SHA-256 recorded when it was built.
_OWN_LIBRARY = re.compile(r"sensitube_[A-Za-z0-9_]+-[0-9a-f]{16}\.so")
_OWN_HASH = re.compile(r"sensitube_[A-Za-z0-9_]+-[0-9a-f]{16}\.so\.sha256")
#: Scratch files of a compilation: ``.<file>.<host>.<pid>.<thread>.tmp``.
_OWN_SCRATCH = re.compile(r"\.(sensitube_[A-Za-z0-9_]+-[0-9a-f]{16}\.so(?:\.sha256)?)"
                          r"\.([A-Za-z0-9_.-]+)\.(\d+)\.(\d+)\.tmp")
#: Scratch files older than this are swept even when their process cannot be checked
#: (another host sharing the folder).
_STALE_S = 24 * 3600.0
_PRIVATE: list[Path] = []
_CACHE_LOCK = threading.Lock()


def _untrusted(path: Path, info: os.stat_result, what: str) -> str | None:
    """Why ``path`` (``what``: "folder" or "file") may not be trusted, or ``None``."""
    uid = os.getuid()
    if info.st_uid != uid:
        return f"{what} {path} belongs to uid {info.st_uid}, not to this user (uid {uid})"
    if info.st_mode & 0o022:
        return (f"{what} {path} is writable by group or others "
                f"(mode {stat.S_IMODE(info.st_mode):04o})")
    return None


def cache_problem(directory: Path) -> str | None:
    """Why the existing folder ``directory`` may not hold kernels, or ``None`` if it may:
    it is a folder of this user, not writable by group or others, and each of its
    parents belongs to this user or root and is not writable by others unless sticky."""
    real = Path(os.path.realpath(directory))
    try:
        info = os.stat(real)
    except OSError as error:
        return f"folder {directory} cannot be read ({error.strerror})"
    if not stat.S_ISDIR(info.st_mode):
        return f"{directory} is not a folder"
    reason = _untrusted(directory, info, "folder")
    if reason:
        return reason
    for parent in real.parents:
        try:
            info = os.stat(parent)
        except OSError as error:
            return f"its parent {parent} cannot be read ({error.strerror})"
        if info.st_uid not in (0, os.getuid()):
            return f"its parent {parent} belongs to uid {info.st_uid}"
        if info.st_mode & 0o022 and not info.st_mode & stat.S_ISVTX:
            return (f"its parent {parent} is writable by group or others without the "
                    f"sticky bit (mode {stat.S_IMODE(info.st_mode):04o})")
    return None


def _private_cache() -> Path:
    """A folder of this process only (mode 0700, removed at exit)."""
    with _CACHE_LOCK:
        if not _PRIVATE:
            path = Path(tempfile.mkdtemp(prefix="sensitube-cache-"))
            atexit.register(shutil.rmtree, path, True)
            _PRIVATE.append(path)
        return _PRIVATE[0]


def kernel_cache() -> Path:
    """The folder that kernels are built into and loaded from: :func:`cache_dir`,
    created with mode 0700 when absent, if :func:`cache_problem` finds nothing wrong
    with it; otherwise a private folder for this process, with a one-line warning."""
    directory = cache_dir()
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        reason = cache_problem(directory)
    except OSError as error:
        reason = f"folder {directory} cannot be created ({error.strerror or error})"
    if reason is None:
        return directory
    private = _private_cache()
    warn_once(f"kernel cache not used: {reason}; compiling into {private} for this process "
              "(see docs/performance.md, 'The kernel cache')")
    return private


def _hash_path(library: Path) -> Path:
    return library.with_name(library.name + ".sha256")


def _host() -> str:
    """This machine's name, as it appears in scratch file names."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", platform.node() or "host")


def _scratch(path: Path) -> Path:
    return path.with_name(f".{path.name}.{_host()}.{os.getpid()}.{threading.get_ident()}.tmp")


def _digest_of(handle) -> str:
    digest = hashlib.sha256()
    for block in iter(lambda: handle.read(1 << 20), b""):
        digest.update(block)
    return digest.hexdigest()


def _open_verified(library: Path) -> tuple[int | None, str | None]:
    """``(descriptor, None)`` of ``library`` when it is a regular file of this user, not
    writable by others, whose content has the SHA-256 of its ``.sha256`` file; else
    ``(None, why)``, ``why`` being ``None`` for a library that is simply absent or has
    no hash file (one built by a version before the hashes: rebuilt without a word)."""
    try:
        descriptor = os.open(library, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except FileNotFoundError:
        return None, None
    except OSError as error:
        return None, f"cannot be opened ({error.strerror})"
    try:
        info = os.fstat(descriptor)
        reason = ("is not a regular file" if not stat.S_ISREG(info.st_mode)
                  else _untrusted(library, info, "file"))
        if reason is None:
            try:
                recorded_info = os.lstat(_hash_path(library))
                reason = _untrusted(_hash_path(library), recorded_info, "file")
                if reason is None:
                    recorded = _hash_path(library).read_text(encoding="ascii").strip()
            except FileNotFoundError:
                os.close(descriptor)
                return None, None
            except (OSError, UnicodeError) as error:
                reason = f"has an unreadable hash file ({error})"
        if reason is None:
            with os.fdopen(os.dup(descriptor), "rb") as handle:
                if _digest_of(handle) != recorded:
                    reason = "does not match the hash recorded when it was built " \
                             "(corrupt, truncated or replaced)"
    except OSError as error:
        reason = f"cannot be read ({error.strerror})"
    if reason is not None:
        os.close(descriptor)
        return None, reason
    return descriptor, None


def _library_path(name: str, source: str, command, flags, libraries) -> Path:
    digest = hashlib.sha256("\0".join(
        (source, *command, *flags, *libraries, _cpu_fingerprint(), ca.__version__)
    ).encode()).hexdigest()[:16]
    return kernel_cache() / f"{name}-{digest}.so"


def _compile(name: str, source: str, command, flags, libraries, library: Path) -> None:
    """Compile ``source`` into ``library`` and record its hash, both written to scratch
    names and renamed into place (the hash first), so no process reads half a file."""
    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch, f"{name}.c")
        path.write_text(source)
        partial = _scratch(library)
        try:
            result = subprocess.run(
                [*command, *flags, *_SHARED, str(path), "-o", str(partial), *libraries],
                capture_output=True, text=True,
            )
        except OSError as error:
            raise KernelUnavailable(f"compiling {name} failed: cannot run {command[0]!r} "
                                    f"({error.strerror})") from None
        if result.returncode != 0 or not partial.exists():
            partial.unlink(missing_ok=True)
            error = KernelUnavailable(f"compiling {name} failed ({command[0]} exit "
                                      f"{result.returncode}): {_first_error(result.stderr)}")
            error.log = result.stderr  # the whole compiler output, for debugging
            raise error
        os.chmod(partial, stat.S_IMODE(os.stat(partial).st_mode) & ~0o022)
        with open(partial, "rb") as handle:
            digest = _digest_of(handle)
        recorded = _scratch(_hash_path(library))
        descriptor = os.open(recorded, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(descriptor, "w", encoding="ascii") as handle:
            handle.write(digest + "\n")
        os.replace(recorded, _hash_path(library))
        os.replace(partial, library)


#: Libraries loaded by this process, by path and loader: loaded (and checked) once.
_LOADED: dict[tuple[Path, str], object] = {}
#: Descriptors behind the ``/proc/self/fd/N`` names of loaded libraries. They stay
#: open, so that no later library gets the same name (the dynamic loader recognises
#: libraries by name).
_OPEN_DESCRIPTORS: list[int] = []


def _load(name: str, source: str, flags: tuple[str, ...], loader=None,
          libraries=("-lm",)):
    """The library of ``source``, loaded by ``loader(path)`` (default ``ctypes.CDLL``).

    From the cache when it passes :func:`_open_verified`, else (re)compiled first, with
    a one-line warning when a library was there but could not be trusted. ``ctypes``
    loads the verified file itself (through its open descriptor where ``/proc/self/fd``
    exists), so it cannot be swapped between the check and the load; another ``loader``
    (CasADi's, which wants a file name ending in ``.so``) gets the checked path."""
    command = find_compiler()
    library = _library_path(name, source, command, flags, libraries)
    key = (library, "ctypes" if loader is None else name)
    with _CACHE_LOCK:
        if key in _LOADED:
            return _LOADED[key]
    descriptor, reason = _open_verified(library)
    if descriptor is None:
        if reason is not None:
            warn_once(f"cached kernel {library} {reason}; rebuilding it")
        _compile(name, source, command, flags, libraries, library)
        descriptor, reason = _open_verified(library)
        if descriptor is None:
            raise KernelUnavailable(f"the kernel just built at {library} {reason}")
        evict(library.parent, keep=library)
    else:
        try:  # the modification time is the last use, for the size cap
            os.utime(library)
        except OSError:
            pass
    proc = f"/proc/self/fd/{descriptor}"
    through_descriptor = loader is None and os.path.exists(proc)
    try:
        loaded = (loader or ctypes.CDLL)(proc if through_descriptor else str(library))
    except BaseException:
        os.close(descriptor)
        raise
    with _CACHE_LOCK:
        if through_descriptor:
            _OPEN_DESCRIPTORS.append(descriptor)
        else:
            os.close(descriptor)
        return _LOADED.setdefault(key, loaded)


class CacheEntry(NamedTuple):
    """A library of the kernel cache: its path, size in bytes (with its hash file) and
    last use (modification time, seconds since the epoch)."""

    path: Path
    size: int
    last_used: float


def cache_entries(directory: Path) -> list[CacheEntry]:
    """sensitube's libraries in ``directory``, least recently used first (other files
    are never listed)."""
    entries = []
    try:
        names = os.listdir(directory)
    except OSError:
        return []
    for name in names:
        if not _OWN_LIBRARY.fullmatch(name):
            continue
        path = Path(directory, name)
        try:
            info = os.lstat(path)
        except OSError:
            continue
        size = info.st_size
        try:
            size += os.lstat(_hash_path(path)).st_size
        except OSError:
            pass
        entries.append(CacheEntry(path, size, info.st_mtime))
    return sorted(entries, key=lambda entry: (entry.last_used, entry.path.name))


def _remove(path: Path) -> int | None:
    """Remove one of sensitube's files if it is a regular file of this user; its size,
    or ``None`` when it was left."""
    try:
        info = os.lstat(path)
        if info.st_uid != os.getuid() or not stat.S_ISREG(info.st_mode):
            return None
        path.unlink()
        return info.st_size
    except OSError:
        return None


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def sweep_scratch(directory: Path) -> int:
    """Remove the scratch files of compilations whose process is gone (on this host),
    or older than a day; the bytes freed."""
    host = _host()
    freed = 0
    try:
        names = os.listdir(directory)
    except OSError:
        return 0
    for name in names:
        match = _OWN_SCRATCH.fullmatch(name)
        if not match:
            continue
        path = Path(directory, name)
        try:
            age = time.time() - os.lstat(path).st_mtime
        except OSError:
            continue
        dead = match.group(2) == host and not _process_alive(int(match.group(3)))
        if dead or age > _STALE_S:
            freed += _remove(path) or 0
    return freed


def evict(directory: Path, keep: Path | None = None, limit: float | None = None) -> int:
    """Keep sensitube's libraries in ``directory`` within ``limit`` bytes (default
    :func:`cache_limit_bytes`) by removing the least recently used ones (never ``keep``),
    and sweep dead scratch files; the number of libraries removed."""
    limit = cache_limit_bytes() if limit is None else limit
    sweep_scratch(directory)
    entries = cache_entries(directory)
    total = sum(entry.size for entry in entries)
    removed = 0
    for entry in entries:
        if total <= limit:
            break
        if keep is not None and entry.path == keep:
            continue
        if _remove(entry.path) is not None:
            _remove(_hash_path(entry.path))
            total -= entry.size
            removed += 1
    return removed


def clear_cache(directory: Path) -> tuple[int, int]:
    """Remove sensitube's own files from ``directory``: libraries, hash files and the
    scratch files of dead compilations, of this user only; nothing else in the folder
    is touched. ``(files removed, bytes freed)``."""
    try:
        names = os.listdir(directory)
    except OSError:
        return 0, 0
    files = freed = 0
    for name in names:
        if _OWN_LIBRARY.fullmatch(name) or _OWN_HASH.fullmatch(name):
            size = _remove(Path(directory, name))
            if size is not None:
                files, freed = files + 1, freed + size
    scratch = sweep_scratch(directory)
    return files, freed + scratch


def compiled(function: ca.Function) -> ca.Function:
    """``function`` evaluated through CasADi's generated C, compiled and cached."""
    name = function.name()
    with tempfile.TemporaryDirectory() as scratch:
        generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        generator.add(function)
        generator.generate(scratch + os.sep)
        source = Path(scratch, f"{name}.c").read_text()
    label = "sensitube_casadi_" + re.sub(r"[^A-Za-z0-9_]", "_", name)
    return _load(label, source, _FLAGS, loader=lambda path: ca.external(name, path))


# --------------------------------------------------------------------------- the instruction list
# Dependency flags of a value.
_X, _R, _P, _C = 1, 2, 4, 8
_INPUT_FLAGS = (_X, _R, _P, _C)

#: Scalar C of each supported operation (``{0}``, ``{1}``: operands).
_SCALAR = {
    ca.OP_ASSIGN: "{0}", ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}",
    ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}", ca.OP_NEG: "-{0}",
    ca.OP_EXP: "exp({0})", ca.OP_LOG: "log({0})", ca.OP_POW: "pow({0}, {1})",
    ca.OP_CONSTPOW: "pow({0}, {1})", ca.OP_SQRT: "sqrt({0})", ca.OP_SQ: "{0} * {0}",
    ca.OP_TWICE: "2.0 * {0}", ca.OP_SIN: "sin({0})", ca.OP_COS: "cos({0})",
    ca.OP_TAN: "tan({0})", ca.OP_ASIN: "asin({0})", ca.OP_ACOS: "acos({0})",
    ca.OP_ATAN: "atan({0})", ca.OP_LT: "(double)({0} < {1})", ca.OP_LE: "(double)({0} <= {1})",
    ca.OP_EQ: "(double)({0} == {1})", ca.OP_NE: "(double)({0} != {1})",
    ca.OP_NOT: "(double)(!{0})", ca.OP_AND: "(double)({0} && {1})",
    ca.OP_OR: "(double)({0} || {1})", ca.OP_FLOOR: "floor({0})", ca.OP_CEIL: "ceil({0})",
    ca.OP_FMOD: "fmod({0}, {1})", ca.OP_FABS: "fabs({0})", ca.OP_SIGN: "st_sign({0})",
    ca.OP_COPYSIGN: "copysign({0}, {1})", ca.OP_IF_ELSE_ZERO: "({0} ? {1} : 0.0)",
    ca.OP_ERF: "erf({0})", ca.OP_FMIN: "fmin({0}, {1})", ca.OP_FMAX: "fmax({0}, {1})",
    ca.OP_INV: "1.0 / {0}", ca.OP_SINH: "sinh({0})", ca.OP_COSH: "cosh({0})",
    ca.OP_TANH: "tanh({0})", ca.OP_ASINH: "asinh({0})", ca.OP_ACOSH: "acosh({0})",
    ca.OP_ATANH: "atanh({0})", ca.OP_ATAN2: "atan2({0}, {1})", ca.OP_LOG1P: "log1p({0})",
    ca.OP_EXPM1: "expm1({0})", ca.OP_HYPOT: "hypot({0}, {1})",
    ca.OP_REMAINDER: "remainder({0}, {1})",
}
#: Operations that GNU C vectors do natively (others run lane by lane).
_NATIVE = {ca.OP_ASSIGN, ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_NEG, ca.OP_SQ,
           ca.OP_TWICE}
#: Operations whose derivative is zero almost everywhere.
_FLAT = {ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_NOT, ca.OP_AND, ca.OP_OR,
         ca.OP_FLOOR, ca.OP_CEIL, ca.OP_SIGN}
#: Partial derivatives ``(d/d{0}, d/d{1})`` as scalar C; ``{z}`` is the result.
_PARTIALS = {
    ca.OP_ASSIGN: ("1.0", None), ca.OP_ADD: ("1.0", "1.0"), ca.OP_SUB: ("1.0", "-1.0"),
    ca.OP_NEG: ("-1.0", None), ca.OP_TWICE: ("2.0", None), ca.OP_SQ: ("2.0 * {0}", None),
    ca.OP_MUL: ("{1}", "{0}"), ca.OP_DIV: ("1.0 / {1}", "-{z} / {1}"), ca.OP_EXP: ("{z}", None), ca.OP_LOG: ("1.0 / {0}", None),
    ca.OP_SQRT: ("0.5 / {z}", None), ca.OP_SIN: ("cos({0})", None),
    ca.OP_COS: ("-sin({0})", None), ca.OP_TAN: ("1.0 + {z} * {z}", None),
    ca.OP_ASIN: ("1.0 / sqrt(1.0 - {0} * {0})", None),
    ca.OP_ACOS: ("-1.0 / sqrt(1.0 - {0} * {0})", None),
    ca.OP_ATAN: ("1.0 / (1.0 + {0} * {0})", None), ca.OP_FABS: ("st_sign({0})", None),
    ca.OP_INV: ("-({z} * {z})", None), ca.OP_SINH: ("cosh({0})", None),
    ca.OP_COSH: ("sinh({0})", None), ca.OP_TANH: ("1.0 - {z} * {z}", None),
    ca.OP_ASINH: ("1.0 / sqrt(1.0 + {0} * {0})", None),
    ca.OP_ACOSH: ("1.0 / sqrt({0} * {0} - 1.0)", None),
    ca.OP_ATANH: ("1.0 / (1.0 - {0} * {0})", None),
    ca.OP_ERF: ("1.1283791670955126 * exp(-{0} * {0})", None),
    ca.OP_LOG1P: ("1.0 / (1.0 + {0})", None), ca.OP_EXPM1: ("{z} + 1.0", None),
    ca.OP_POW: ("{1} * pow({0}, {1} - 1.0)", "log({0}) * {z}"),
    ca.OP_CONSTPOW: ("{1} * pow({0}, {1} - 1.0)", None),
    ca.OP_ATAN2: ("{1} / ({0} * {0} + {1} * {1})", "-{0} / ({0} * {0} + {1} * {1})"),
    ca.OP_HYPOT: ("{0} / {z}", "{1} / {z}"),
    # As CasADi differentiates them: ties share the derivative, the condition is 0/1.
    ca.OP_FMIN: ("(double)({0} <= {1}) / ((double)({0} <= {1}) + (double)({1} <= {0}))",
                 "(double)({1} <= {0}) / ((double)({0} <= {1}) + (double)({1} <= {0}))"),
    ca.OP_FMAX: ("(double)({1} <= {0}) / ((double)({0} <= {1}) + (double)({1} <= {0}))",
                 "(double)({0} <= {1}) / ((double)({0} <= {1}) + (double)({1} <= {0}))"),
    ca.OP_IF_ELSE_ZERO: (None, "({0} ? 1.0 : 0.0)"),
}

_PRELUDE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#define LANES %(lanes)d
typedef double vec __attribute__((vector_size(8 * LANES)));
static inline double st_sign(double a) { return a < 0.0 ? -1.0 : (a > 0.0 ? 1.0 : a); }
static inline vec splat(double a) { vec r = {0}; return r + a; }
/* c * t + acc and acc - c * t, each rounded once (the same result with or without FMA
   hardware). */
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif
#if LANES == 8 && defined(__AVX512F__)
#define ST_FMA(c, t, acc) ((vec)_mm512_fmadd_pd(_mm512_set1_pd(c), (t), (acc)))
#define ST_FNMA(c, t, acc) ((vec)_mm512_fnmadd_pd(_mm512_set1_pd(c), (t), (acc)))
#elif LANES == 4 && defined(__FMA__)
#define ST_FMA(c, t, acc) ((vec)_mm256_fmadd_pd(_mm256_set1_pd(c), (t), (acc)))
#define ST_FNMA(c, t, acc) ((vec)_mm256_fnmadd_pd(_mm256_set1_pd(c), (t), (acc)))
#else
static inline vec ST_FMA(double c, vec t, vec acc) {
  vec r; for (int l = 0; l < LANES; l++) r[l] = fma(c, t[l], acc[l]); return r; }
static inline vec ST_FNMA(double c, vec t, vec acc) {
  vec r; for (int l = 0; l < LANES; l++) r[l] = fma(-c, t[l], acc[l]); return r; }
#endif
static void* st_alloc(size_t bytes) {
  void* p = NULL;
  if (posix_memalign(&p, 64, bytes ? bytes : 64) != 0) return NULL;
  memset(p, 0, bytes ? bytes : 64);
  return p;
}
"""


def _literal(value: float) -> str:
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    text = repr(float(value))
    return f"({text})" if text.startswith("-") else text


class StageProgram:
    """The instruction list of ``G(x, r, p, p_c) -> [F; u]`` (an SX function).

    ``values[k] = (op, operands, constant, flags)`` in evaluation order, operands
    being earlier value indices; ``outputs[row]`` is the value of output row ``row``
    (absent rows are structural zeros). ``flags`` says on which inputs a value
    depends (bits for ``x, r, p, p_c``).
    """

    def __init__(self, function: ca.Function, n_x: int, n_u: int):
        if not function.is_a("SXFunction"):
            raise KernelUnavailable("the closed loop is not an SX function")
        self.n_x, self.n_u = n_x, n_u
        self.n_r = function.size1_in(1)
        self.n_p = function.size1_in(2)
        rows = function.sparsity_out(0).row()
        slots: dict[int, int] = {}
        values: list[tuple] = []
        outputs: dict[int, int] = {}
        for k in range(function.n_instructions()):
            op = function.instruction_id(k)
            inputs = function.instruction_input(k)
            result = function.instruction_output(k)
            if op == ca.OP_OUTPUT:
                outputs[rows[result[1]]] = slots[inputs[0]]
                continue
            if op == ca.OP_INPUT:
                entry = (op, (inputs[0], inputs[1]), 0.0, _INPUT_FLAGS[inputs[0]])
            elif op == ca.OP_CONST:
                entry = (op, (), float(function.instruction_constant(k)), 0)
            elif op in _SCALAR:
                operands = tuple(slots[i] for i in inputs)
                flags = 0
                for i in operands:
                    flags |= values[i][3]
                entry = (op, operands, 0.0, flags)
            else:
                raise KernelUnavailable(f"operation {op} of the closed loop has no C kernel")
            slots[result[0]] = len(values)
            values.append(entry)
        self.values = values
        self.outputs = outputs

    @classmethod
    def from_closed_loop(cls, closed_loop: ca.Function, control_law: ca.Function,
                         n_x: int, n_r: int, n_p: int, n_u: int) -> "StageProgram":
        x, r = ca.SX.sym("x", n_x), ca.SX.sym("r", n_r)
        p, p_c = ca.SX.sym("p", n_p), ca.SX.sym("p_c", n_p)
        try:
            expression = ca.vertcat(closed_loop(x, r, p, p_c), control_law(x, r, p_c))
        except Exception as error:  # MX-only functions cannot take SX arguments
            raise KernelUnavailable(f"the closed loop cannot be traced with SX: {error}") \
                from None
        cse = getattr(ca, "cse", lambda e: e)  # common subexpressions (CasADi >= 3.6)
        function = ca.Function("stage", [x, r, p, p_c], [cse(expression)])
        return cls(function, n_x, n_u)

    def digest(self) -> str:
        """A short hash of the instruction list (names the generated files)."""
        text = repr((self.n_x, self.n_u, self.n_r, self.n_p, self.values,
                     sorted(self.outputs.items())))
        return hashlib.sha256(text.encode()).hexdigest()[:12]


#: Edges per fused multiply-add chain, and chains per sum at most: long sums are split
#: into independent chains (shorter dependencies, measured 15 % faster).
_CHAIN = 4
_CHAINS = 4
#: Cost of a scalar product relative to one vector FMA per tangent vector, for the
#: elimination (measured: flat between 0.25 and 2).
_SCALAR_WEIGHT = 1.0
#: The vector width (doubles) that the elimination's cost assumes, whatever the
#: kernel's own width (the AVX-512 width, for which the weights were measured).
_COST_WIDTH = 8


class _Coefficient:
    """A scalar factor of the linearised closed loop: a C name (``None`` is 1), a sign,
    and whether it depends on invariant values only (then ``prepare`` computes it)."""

    __slots__ = ("name", "negative", "invariant")

    def __init__(self, name, negative=False, invariant=True):
        self.name, self.negative, self.invariant = name, negative, invariant

    def text(self) -> str:
        magnitude = self.name or "1.0"
        return f"-{magnitude}" if self.negative else magnitude


class _Emitter:
    r"""C text of ``prepare`` (hoisted, per trajectory) and ``stage`` (per RK4 stage).

    ``mode`` is ``"sens"`` (scalar values, tangent vectors) or ``"sim"`` (sample
    lanes in vectors, sample-independent values in scalars).

    Tangents (``"sens"``) come from the *linearised* closed loop: a graph whose vertices
    are the values that depend on ``x`` or ``p`` and whose edges carry the partial
    derivatives of each instruction. Forward mode materialises every vertex; here
    vertices are eliminated first (cross-country elimination: the edges ``a -> v -> b``
    become ``a -> b`` with the product of the factors, merged with an existing
    ``a -> b``) whenever that lowers the cost ``vectors * (edges) + (scalar products
    that are not invariant)``, lowest Markowitz degree first. Each edge left into a
    vertex costs one fused multiply-add per tangent vector; products of invariant
    factors (e.g. a constant allocation matrix times its nominal inverse) move to
    ``prepare``, once per trajectory.

    The ``columns`` tracked columns (the first ``parameter_columns`` of them parameters)
    fill ``NVF`` whole vectors and a narrower tail. The vector statements are written
    once per kind of block, in a loop over the blocks: blocks with parameter columns,
    blocks of initial-state columns only (there the parameter tangents hoisted from
    ``prepare`` are zero, so their terms are left out), and the tail.
    """

    def __init__(self, program: StageProgram, mode: str, columns: int = 1,
                 parameter_columns: int = 0, scalar_weight: float = 1.0, width: int = 2):
        self.program, self.mode, self.scalar_weight = program, mode, scalar_weight
        # Column blocks: NVF full vectors, then a narrower tail; blocks past the
        # parameter columns carry no parameter tangents.
        self.full_blocks, tail = divmod(max(columns, 1), width)
        self.tail = 1 << (tail - 1).bit_length() if tail else 0
        if self.tail == width:  # as wide as a vector: a whole block
            self.full_blocks, self.tail, tail = self.full_blocks + 1, 0, 0
        self.vectors = self.full_blocks + (tail > 0)
        self.columns = max(columns, 1)
        self.parameter_blocks = -(-parameter_columns // width)
        values = program.values
        self.varying = [bool(v[3] & (_X | _R)) for v in values]
        self.lanes = [mode == "sim" and bool(v[3] & (_X | _P | _C)) for v in values]
        # Invariant values read by the stage, and where prepare stores them.
        self.hoisted: dict[int, int] = {}
        self.hoisted_lanes: dict[int, int] = {}
        needed = set()
        for k, (op, operands, _, _) in enumerate(values):
            if self.varying[k] and op != ca.OP_INPUT:
                needed.update(i for i in operands if not self.varying[i])
        needed.update(k for k in program.outputs.values() if not self.varying[k])
        for k in sorted(needed):
            if values[k][0] == ca.OP_CONST:
                continue
            table = self.hoisted_lanes if self.lanes[k] else self.hoisted
            table[k] = len(table)
        self.tangent = self._tangent_flags() if mode == "sens" else [False] * len(values)
        self._helpers: set[int] = set()
        self._hoisted_coefficients: list[str] = []

    # ----------------------------------------------------------------- analysis
    def _tangent_flags(self) -> list[bool]:
        """Whether each value may have a non-zero tangent (depends on x or plant p)."""
        values = self.program.values
        has = [False] * len(values)
        for k, (op, operands, _, _) in enumerate(values):
            if op == ca.OP_INPUT:
                has[k] = operands[0] in (0, 2)
            elif op == ca.OP_CONST or op in _FLAT:
                has[k] = False
            elif op in _PARTIALS:
                has[k] = any(has[i] and partial is not None
                             for i, partial in zip(operands, _PARTIALS[op]))
            elif any(has[i] for i in operands):
                raise KernelUnavailable(f"operation {op} has no derivative in the C kernel")
        return has

    # ----------------------------------------------------------------- names
    @staticmethod
    def _at(base: str, row: int, j) -> str:
        return f"{base}[{row} * NV + {j}]"

    def _value(self, k: int, phase: str) -> str:
        op, operands, constant, _ = self.program.values[k]
        if op == ca.OP_CONST:
            return _literal(constant)
        if phase == "stage" and not self.varying[k]:
            if k in self.hoisted_lanes:
                return f"H->w[{self.hoisted_lanes[k]}]"
            return f"H->v[{self.hoisted[k]}]"
        return f"a{k}"

    def _ref(self, k: int, where: str = "loop") -> str:
        """The tangent of vertex or source ``k`` in a loop over blocks ``j``, or in
        the tail block."""
        name = self._names[k]
        if name[0] == "temp":
            return f"t{k}"
        if name[0] == "seed":
            return f"s{name[1]}"
        if where == "tail":
            return f"TAIL({name[1]}, {name[2]})"
        return f"{name[1]}[{name[2]} * NV + j]"

    # ----------------------------------------------------------------- emission
    def emit(self, phase: str) -> str:
        """Statements of ``phase`` (``"prepare"`` or ``"stage"``)."""
        values = self.program.values
        self._phase = phase
        self._scalar: list[str] = []
        self._names: dict[int, tuple] = {}
        self._count = 0
        self._graph: dict[int, dict[int, _Coefficient]] = {}
        scalar = self._scalar
        if phase == "stage":
            for k, index in self.hoisted.items():
                if self.tangent[k]:
                    self._names[k] = ("array", "H->t", index)
        inputs = ("x", "r", "p", "pc")
        for k, (op, operands, constant, _) in enumerate(values):
            if op == ca.OP_CONST or self.varying[k] != (phase == "stage"):
                continue
            kind = "vec" if self.lanes[k] else "double"
            if op == ca.OP_INPUT:
                which, nz = operands
                scalar.append(f"const {kind} a{k} = {inputs[which]}[{nz}];")
                if self.tangent[k]:
                    self._names[k] = ("seed", nz) if which == 0 else ("array", "pseed", nz)
                continue
            args = [self._value(i, phase) for i in operands]
            scalar.append(f"const {kind} a{k} = {self._expression(op, operands, args)};")
            if self.tangent[k]:
                self._linearise(k, op, operands, args)
        vector: list[str] = []
        if self.mode == "sens":
            if phase == "prepare":
                required = {k for k in self.hoisted if self.tangent[k]}
            else:
                required = {k for k in self.program.outputs.values() if self.tangent[k]}
            self._eliminate(required)
            for k in self._graph:
                self._names[k] = ("temp", k)
            if phase == "prepare":
                body = self._vector_program(False, "loop")
                body += [f"H->t[{index} * NV + j] = {self._ref(k)};"
                         for k, index in self.hoisted.items() if self.tangent[k]]
                vector = self._loop("0", "NV", body)
            else:
                full, blocks = self.full_blocks, min(self.parameter_blocks, self.full_blocks)
                vector = self._loop("0", str(blocks), self._vector_program(False, "loop"))
                vector += self._loop(str(blocks), str(full), self._vector_program(True, "loop"))
                if self.tail:
                    with_p = self.parameter_blocks > full
                    vector += ["{", *("  " + v for v in self._vector_program(not with_p, "tail")),
                               "}"]
        if phase == "prepare":
            for k, index in self.hoisted.items():
                scalar.append(f"H->v[{index}] = a{k};")
            for k, index in self.hoisted_lanes.items():
                scalar.append(f"H->w[{index}] = a{k};")
        else:
            self._emit_outputs()
        return "\n  ".join(scalar + vector)

    @staticmethod
    def _loop(start: str, stop: str, body: list[str]) -> list[str]:
        if start == stop or not body:
            return []
        return [f"for (int j = {start}; j < {stop}; j++) {{", *("  " + v for v in body), "}"]

    def _expression(self, op, operands, args) -> str:
        vector = any(self.lanes[i] for i in operands)
        if not vector or op in _NATIVE:
            if vector and op == ca.OP_SQ:
                return f"{args[0]} * {args[0]}"
            return _SCALAR[op].format(*args)
        # Lane by lane, through a helper that takes vectors.
        lanes = [a if self.lanes[i] else f"splat({a})" for a, i in zip(args, operands)]
        self._helpers.add(op)
        return f"st_op{op}({', '.join(lanes)})"

    # ----------------------------------------------------------------- the linear graph
    def _scalar_factor(self, expression: str, invariant: bool) -> _Coefficient:
        """A new coefficient computed from ``expression`` (in prepare when invariant)."""
        if invariant and self._phase == "stage":
            name = f"H->c[{len(self._hoisted_coefficients)}]"
            self._hoisted_coefficients.append(f"{name} = {expression};")
            return _Coefficient(name, False, True)
        self._count += 1
        name = f"c{self._count}"
        self._scalar.append(f"const double {name} = {expression};")
        return _Coefficient(name, False, invariant and self._phase == "stage")

    def _product(self, left: _Coefficient, right: _Coefficient) -> _Coefficient:
        negative = left.negative != right.negative
        invariant = left.invariant and right.invariant
        if left.name is None or right.name is None:
            return _Coefficient(left.name or right.name, negative, invariant)
        product = self._scalar_factor(f"{left.name} * {right.name}", invariant)
        product.negative = negative
        return product

    def _sum(self, left: _Coefficient, right: _Coefficient) -> _Coefficient:
        sign = "-" if left.negative != right.negative else "+"
        factor = self._scalar_factor(f"{left.name or '1.0'} {sign} {right.name or '1.0'}",
                                     left.invariant and right.invariant)
        factor.negative = left.negative
        return factor

    def _invariant_text(self, text: str, operands) -> bool:
        referenced = [i for position, i in enumerate(operands) if f"{{{position}}}" in text]
        return "{z}" not in text and all(not self.varying[i] for i in referenced)

    def _linearise(self, k, op, operands, args):
        edges: dict[int, _Coefficient] = {}
        for position, (i, partial) in enumerate(zip(operands, _PARTIALS[op])):
            if not self.tangent[i] or partial is None:
                continue
            if partial in ("1.0", "-1.0"):
                factor = _Coefficient(None, partial == "-1.0", True)
            else:
                invariant = self._invariant_text(partial, operands)
                factor = self._scalar_factor(partial.format(*args, z=f"a{k}"), invariant)
            edges[i] = self._sum(edges[i], factor) if i in edges else factor
        self._graph[k] = edges

    def _eliminate(self, required: set[int]) -> None:
        graph = self._graph
        users: dict[int, set[int]] = {}
        for b, edges in graph.items():
            for a in edges:
                users.setdefault(a, set()).add(b)
        # The cost counts vectors of a fixed width, not of this kernel's: the same
        # elimination, hence bitwise the same arithmetic, for every SIMD width.
        weight, vectors = self.scalar_weight, -(-self.columns // _COST_WIDTH)

        def cost(v) -> float:
            inputs, outputs = graph[v], users.get(v, ())
            vector_change, scalar_change = -len(inputs) - len(outputs), 0
            for b in outputs:
                into_b = graph[b]
                variant_vb = not graph[b][v].invariant or self._phase == "prepare"
                for a, c_av in inputs.items():
                    product = (graph[b][v].name is not None and c_av.name is not None
                               and (variant_vb or not c_av.invariant))
                    scalar_change += product
                    if a in into_b:
                        scalar_change += variant_vb or not (c_av.invariant and into_b[a].invariant)
                    else:
                        vector_change += 1
            return vectors * vector_change + weight * scalar_change

        changed = True
        while changed:
            changed = False
            order = sorted(graph, key=lambda v: len(graph[v]) * len(users.get(v, ())))
            for v in order:
                if v in required or v not in graph or cost(v) > 0:
                    continue
                inputs = graph.pop(v)
                for b in users.pop(v, ()):
                    c_vb = graph[b].pop(v)
                    for a, c_av in inputs.items():
                        product = self._product(c_vb, c_av)
                        if a in graph[b]:
                            graph[b][a] = self._sum(graph[b][a], product)
                        else:
                            graph[b][a] = product
                            users.setdefault(a, set()).add(b)
                for a in inputs:
                    users[a].discard(v)
                changed = True

    def _dot(self, edges, zeros, fma, fnma, where) -> str:
        """``sum factor * tangent`` over ``edges``: FMA chains, long sums split in chains.

        The chains are formed from all the edges, and then the terms whose tangent is
        known to be zero in this block (``zeros``) are left out. Leaving out an exact
        zero does not change a correctly rounded FMA chain or a sum (up to the sign of
        a zero), so a column gets bitwise the same tangent in every kind of block: the
        results do not depend on the SIMD width, which decides the blocks."""
        chains = 1 if len(edges) <= _CHAIN else min(_CHAINS, -(-len(edges) // _CHAIN))
        partial = []
        for c in range(chains):
            expression = ""
            for source, factor in edges[c::chains]:
                if source in zeros:
                    continue
                t = self._ref(source, where)
                if not expression:
                    expression = t if factor.name is None else f"{factor.name} * {t}"
                    if factor.negative:
                        expression = f"-({expression})"
                elif factor.name is None:
                    expression = f"{expression} {'-' if factor.negative else '+'} {t}"
                else:
                    fused = fnma if factor.negative else fma
                    expression = f"{fused}({factor.name}, {t}, {expression})"
            partial.append(expression)
        while len(partial) > 1:  # add the chains pairwise (an empty chain adds zero)
            partial = [f"({a}) + ({b})" if a and b else a or b
                       for a, b in zip(partial[::2], partial[1::2] + [""])]
        return partial[0]

    def _vector_program(self, states_only: bool, where: str) -> list[str]:
        """Tangent statements of the (eliminated) graph, one block at a time.

        ``states_only``: the block holds only initial-state columns, so the parameter
        tangents hoisted from ``prepare`` (and what only they feed) are zero there.
        ``where``: ``"loop"`` (a block ``j`` of :data:`lanes` doubles) or ``"tail"``
        (the narrower last block, type ``tvec``).
        """
        kind, fma, fnma, zero = (("vec", "ST_FMA", "ST_FNMA", "(vec){0}") if where == "loop"
                                 else ("tvec", "ST_TFMA", "ST_TFNMA", "(tvec){0}"))
        zeros = set()
        if states_only:
            zeros = {k for k, name in self._names.items()
                     if name[0] == "array" and name[1] == "H->t"}
        lines = []
        live = {}
        for k in sorted(self._graph):
            edges = list(self._graph[k].items())
            if all(source in zeros for source, _ in edges):
                zeros.add(k)
            else:
                live[k] = edges
        # Output rows that are tangent-carrying values: a row may be a state itself (a
        # pass-through, ``dq_i/dt = q_j``), whose tangent is a seed.
        rows = {}
        if self._phase == "stage":
            for row in range(self.program.n_x + self.program.n_u):
                k = self.program.outputs.get(row)
                if k is not None and self.tangent[k] and k not in zeros:
                    rows[row] = k
        read = [source for edges in live.values() for source, _ in edges
                if source not in zeros] + list(rows.values())
        seeds = sorted({self._names[source][1] for source in read
                        if self._names[source][0] == "seed"})
        for n in seeds:  # the stage's input S + h K, formed as it is read
            lines.append(f"const {kind} s{n} = " + (f"TAIL(Sb, {n}) + hK * TAIL(Kp, {n});"
                                                    if where == "tail" else
                                                    f"Sb[{n} * NV + j] + hK * Kp[{n} * NV + j];"))
        for k, edges in live.items():
            lines.append(f"const {kind} t{k} = {self._dot(edges, zeros, fma, fnma, where)};")
        if self._phase == "stage":
            n_x = self.program.n_x
            for row in range(n_x + self.program.n_u):
                guard, target, index = ("", "dS", row) if row < n_x else ("if (u) ", "du", row - n_x)
                ref = f"TAIL({target}, {index})" if where == "tail" else f"{target}[{index} * NV + j]"
                lines.append(f"{guard}{ref} = {self._ref(rows[row], where) if row in rows else zero};")
        return lines

    def _emit_outputs(self) -> None:
        program = self.program
        n_x, n_u = program.n_x, program.n_u
        for row in range(n_x + n_u):
            target, index = ("f", row) if row < n_x else ("u", row - n_x)
            k = program.outputs.get(row)
            guard = "" if row < n_x else "if (u) "
            if k is None:
                value = "splat(0.0)" if self.mode == "sim" else "0.0"
            else:
                value = self._value(k, "stage")
                if self.mode == "sim" and not self.lanes[k]:
                    value = f"splat({value})"
            self._scalar.append(f"{guard}{target}[{index}] = {value};")

    def helpers(self) -> str:
        text = []
        for op in sorted(self._helpers):
            arity = 2 if "{1}" in _SCALAR[op] else 1
            params = ", ".join(f"vec x{i}" for i in range(arity))
            body = _SCALAR[op].format(*(f"x{i}[l]" for i in range(arity)))
            text.append(f"static inline vec st_op{op}({params}) {{ vec r; "
                        f"for (int l = 0; l < LANES; l++) r[l] = {body}; return r; }}")
        return "\n".join(text)

    def source(self) -> tuple[str, str, str]:
        """``(helpers, prepare body, stage body)``; invariant factors of the stage are
        computed at the end of ``prepare``."""
        stage = self.emit("stage")
        prepare = self.emit("prepare")
        if self._hoisted_coefficients:
            prepare += "\n  " + "\n  ".join(self._hoisted_coefficients)
        return self.helpers(), prepare, stage


_SENS_TEMPLATE = r"""
#define NX %(nx)d
#define NQ %(nq)d
#define NU %(nu)d
#define NR %(nr)d
#define NP %(np)d
#define NV %(nv)d
#define NVF %(nvf)d
#define TW %(tw)d
/* The tail block: the last TW < LANES columns, in a narrower type. */
#if TW == 1
typedef double tvec;
#define ST_TFMA(c, t, acc) fma((c), (t), (acc))
#define ST_TFNMA(c, t, acc) fma(-(c), (t), (acc))
#elif TW > 1
typedef double tvec __attribute__((vector_size(8 * TW)));
#if TW == 2 && defined(__FMA__)
#define ST_TFMA(c, t, acc) ((tvec)_mm_fmadd_pd(_mm_set1_pd(c), (t), (acc)))
#define ST_TFNMA(c, t, acc) ((tvec)_mm_fnmadd_pd(_mm_set1_pd(c), (t), (acc)))
#elif TW == 4 && defined(__FMA__)
#define ST_TFMA(c, t, acc) ((tvec)_mm256_fmadd_pd(_mm256_set1_pd(c), (t), (acc)))
#define ST_TFNMA(c, t, acc) ((tvec)_mm256_fnmadd_pd(_mm256_set1_pd(c), (t), (acc)))
#else
static inline tvec ST_TFMA(double c, tvec t, tvec acc) {
  tvec r; for (int l = 0; l < TW; l++) r[l] = fma(c, t[l], acc[l]); return r; }
static inline tvec ST_TFNMA(double c, tvec t, tvec acc) {
  tvec r; for (int l = 0; l < TW; l++) r[l] = fma(-c, t[l], acc[l]); return r; }
#endif
#endif
#define TAIL(a, n) (*(tvec*)(void*)&(a)[(n) * NV + NVF])
typedef struct { double v[%(nhv)d]; double c[%(nhc)d]; vec t[%(nht)d * NV]; vec w[1]; } hoist_t;
%(helpers)s

static void prepare(const double* p, const double* pc, const vec* pseed, hoist_t* H) {
  (void)p; (void)pc; (void)pseed;
  %(prepare)s
}

/* One RK4 stage at x with tangent input Sb + hK Kp (formed as it is read). */
static __attribute__((noinline)) void stage(const double* x, const vec* Sb, const vec* Kp,
    double hK, const double* r, const hoist_t* H, double* f, vec* dS, double* u, vec* du) {
  (void)x; (void)Sb; (void)Kp; (void)hK; (void)r; (void)H;
  %(stage)s
}

/* The used lanes of a tangent row: NVF whole vectors, then the TW-lane tail. */
static inline void rows_rk4(vec* S, double h6, const vec* K1, const vec* K2, const vec* K3,
                            const vec* K4) {
  for (size_t i = 0; i < NX; i++) {
    for (size_t j = 0; j < NVF; j++) {
      size_t n = i * NV + j;
      S[n] = S[n] + h6 * (((K1[n] + 2.0 * K2[n]) + 2.0 * K3[n]) + K4[n]);
    }
#if TW
    TAIL(S, i) = TAIL(S, i) + h6 * (((TAIL(K1, i) + 2.0 * TAIL(K2, i)) + 2.0 * TAIL(K3, i))
                                    + TAIL(K4, i));
#endif
  }
}

static inline void copy_row(double* dst, const double* src, int n) {
  int c = 0;
  for (; c + LANES <= n; c += LANES) __builtin_memcpy(dst + c, src + c, sizeof(vec));
  for (; c < n; c++) dst[c] = src[c];
}

/* Grid point k: the state, the inputs and the sensitivities, written as whole rows of
   Pi/Psi (state rows), Pi_xi/Psi_xi (controller rows) and Theta/Phi (inputs):
   tracked column c < ncp is parameter column[c], the others initial state column[c];
   untracked columns are zeros. prefix says whether column[] counts 0, 1, ... within
   each kind (then complete rows are copied as they are). Returns whether x, S, u and
   du are all finite. */
static int grid_point(int k, const double* x, const vec* S, const double* u, const vec* du,
    const int* column, int ncp, int ncols, int prefix, double* X, double* U, double* Pi,
    double* Psi, double* Pi_xi, double* Psi_xi, double* Theta, double* Phi) {
  size_t i;
  int c;
  const int ncq = ncols - ncp;
  vec check = splat(0.0);
  double check_tail = 0.0;
  for (i = 0; i < NX; i++) {
    X[(size_t)k * NX + i] = x[i];
    check_tail += x[i] * 0.0;
    for (size_t j = 0; j < NVF; j++) check += S[i * NV + j] * 0.0;
#if TW
    for (c = 0; c < TW; c++) check_tail += ((const double*)&S[i * NV + NVF])[c] * 0.0;
#endif
  }
  for (i = 0; i < NU; i++) {
    U[(size_t)k * NU + i] = u[i];
    check_tail += u[i] * 0.0;
    for (size_t j = 0; j < NVF; j++) check += du[i * NV + j] * 0.0;
#if TW
    for (c = 0; c < TW; c++) check_tail += ((const double*)&du[i * NV + NVF])[c] * 0.0;
#endif
  }
  for (i = 0; i < NX + NU; i++) {
    const double* row = (const double*)(i < NX ? S + i * NV : du + (i - NX) * NV);
    double *P, *Q;
    if (i < NQ) {
      P = Pi + ((size_t)k * NQ + i) * NP;
      Q = Psi + ((size_t)k * NQ + i) * NQ;
    } else if (i < NX) {
      P = Pi_xi + ((size_t)k * (NX - NQ) + (i - NQ)) * NP;
      Q = Psi_xi + ((size_t)k * (NX - NQ) + (i - NQ)) * NQ;
    } else {
      P = Theta + ((size_t)k * NU + (i - NX)) * NP;
      Q = Phi + ((size_t)k * NU + (i - NX)) * NQ;
    }
    if (prefix && ncp == NP) {
      copy_row(P, row, NP);
    } else {  /* whole rows, zeros in the untracked columns: each line written once */
      vec full[(NP + LANES - 1) / LANES + 1] = {{0}};
      double* line = (double*)full;
      for (c = 0; c < ncp; c++) line[column[c]] = row[c];
      copy_row(P, line, NP);
    }
    if (prefix && ncq == NQ) {
      copy_row(Q, row + ncp, NQ);
    } else {
      vec full[(NQ + LANES - 1) / LANES + 1] = {{0}};
      double* line = (double*)full;
      for (c = ncp; c < ncols; c++) line[column[c]] = row[c];
      copy_row(Q, line, NQ);
    }
  }
  for (c = 0; c < LANES; c++) check_tail += check[c];
  return check_tail == 0.0;
}

/* RK4 of the closed loop and of the tracked sensitivity columns; the first grid step
   with a non-finite state, input or sensitivity, or -1 (-2: out of memory). */
int sensitube_propagate(const double* x0, const double* S0, const double* RR, const double* p,
    const double* pseed0, double dt, int N, const int* column, int ncp, int ncols,
    double* X, double* U, double* Pi, double* Psi, double* Pi_xi, double* Psi_xi,
    double* Theta, double* Phi) {
  const size_t NS = (size_t)NX * NV;
  hoist_t* H = (hoist_t*)st_alloc(sizeof(hoist_t));
  vec* buffer = (vec*)st_alloc(sizeof(vec) * (NS * 6 + (size_t)NP * NV + (size_t)NU * NV));
  double* scalars = (double*)st_alloc(sizeof(double) * (NX * 6 + NU));
  if (!H || !buffer || !scalars) { free(H); free(buffer); free(scalars); return -2; }
  vec *S = buffer, *Z = S + NS, *K1 = Z + NS, *K2 = K1 + NS, *K3 = K2 + NS, *K4 = K3 + NS;
  vec *pseed = K4 + NS, *du = pseed + (size_t)NP * NV;
  double *x = scalars, *xs = x + NX, *k1 = xs + NX, *k2 = k1 + NX, *k3 = k2 + NX,
         *k4 = k3 + NX, *u = k4 + NX;
  size_t i, j;
  int k, bad = -1, prefix = 1;
  for (k = 0; k < ncols; k++) prefix &= column[k] == (k < ncp ? k : k - ncp);
  for (i = 0; i < NX; i++) {
    x[i] = x0[i];
    for (j = 0; j < (size_t)ncols; j++) ((double*)(S + i * NV))[j] = S0[i * ncols + j];
  }
  for (i = 0; i < NP; i++)
    for (j = 0; j < (size_t)ncols; j++) ((double*)(pseed + i * NV))[j] = pseed0[i * ncols + j];
  prepare(p, p, pseed, H);
  const double h2 = 0.5 * dt, h6 = dt / 6.0;
  for (k = 0; k < N; k++) {
    const double* r0 = RR + (size_t)k * 3 * NR;
    stage(x, S, Z, 0.0, r0, H, k1, K1, u, du);
    if (!grid_point(k, x, S, u, du, column, ncp, ncols, prefix, X, U, Pi, Psi, Pi_xi, Psi_xi,
                    Theta, Phi)) {
      bad = k;
      break;
    }
    for (i = 0; i < NX; i++) xs[i] = x[i] + h2 * k1[i];
    stage(xs, S, K1, h2, r0 + NR, H, k2, K2, 0, 0);
    for (i = 0; i < NX; i++) xs[i] = x[i] + h2 * k2[i];
    stage(xs, S, K2, h2, r0 + NR, H, k3, K3, 0, 0);
    for (i = 0; i < NX; i++) xs[i] = x[i] + dt * k3[i];
    stage(xs, S, K3, dt, r0 + 2 * NR, H, k4, K4, 0, 0);
    for (i = 0; i < NX; i++) x[i] = x[i] + h6 * (((k1[i] + 2.0 * k2[i]) + 2.0 * k3[i]) + k4[i]);
    rows_rk4(S, h6, K1, K2, K3, K4);
  }
  if (bad < 0) {
    const double* rN = N > 0 ? RR + (size_t)(N - 1) * 3 * NR + 2 * NR : RR;
    stage(x, S, Z, 0.0, rN, H, k1, K1, u, du);
    if (!grid_point(N, x, S, u, du, column, ncp, ncols, prefix, X, U, Pi, Psi, Pi_xi, Psi_xi,
                    Theta, Phi))
      bad = N;
  }
  free(H); free(buffer); free(scalars);
  return bad;
}
"""

_SIM_TEMPLATE = r"""
#define NX %(nx)d
#define NU %(nu)d
#define NR %(nr)d
#define NP %(np)d
typedef struct { double v[%(nhv)d]; vec w[%(nhw)d]; } hoist_t;
%(helpers)s

static void prepare(const vec* p, const vec* pc, hoist_t* H) {
  (void)p; (void)pc;
  %(prepare)s
}

static __attribute__((noinline)) void stage(const vec* x, const double* r, const hoist_t* H,
    vec* f, vec* u) {
  (void)x; (void)r; (void)H;
  %(stage)s
}

/* Lane groups [g0, g1) of a batch of B runs; bad[b] is the first grid step with a
   non-finite state or input of run b, or -1. */
void sensitube_simulate(const double* X0, const double* RR, const double* P, const double* PC,
    double dt, int N, int B, int g0, int g1, double* X, double* U, int* bad) {
  hoist_t* H = (hoist_t*)st_alloc(sizeof(hoist_t));
  vec* v = (vec*)st_alloc(sizeof(vec) * (NX * 7 + NU + 2 * NP));
  if (!H || !v) { free(H); free(v); return; }
  vec *x = v, *xs = x + NX, *k1 = xs + NX, *k2 = k1 + NX, *k3 = k2 + NX, *k4 = k3 + NX;
  vec *u = k4 + NX, *p = u + NU, *pc = p + NP;
  const double h2 = 0.5 * dt, h6 = dt / 6.0;
  int g, l, k, i;
  for (g = g0; g < g1; g++) {
    int lane_run[LANES], live[LANES], alive = 0;
    for (l = 0; l < LANES; l++) {
      int b = g * LANES + l;
      live[l] = b < B;
      lane_run[l] = live[l] ? b : B - 1;
      alive += live[l];
    }
    for (l = 0; l < LANES; l++) {
      size_t b = (size_t)lane_run[l];
      for (i = 0; i < NX; i++) x[i][l] = X0[b * NX + i];
      for (i = 0; i < NP; i++) { p[i][l] = P[b * NP + i]; pc[i][l] = PC[b * NP + i]; }
    }
    prepare(p, pc, H);
    for (k = 0; k <= N; k++) {
      const double* r0 = k < N ? RR + (size_t)k * 3 * NR
                               : RR + (size_t)(N > 0 ? N - 1 : 0) * 3 * NR + (N > 0 ? 2 * NR : 0);
      stage(x, r0, H, k1, u);
      vec check = splat(0.0);
      for (i = 0; i < NX; i++) check += x[i] * 0.0;
      for (i = 0; i < NU; i++) check += u[i] * 0.0;
      for (l = 0; l < LANES; l++) {
        if (!live[l]) continue;
        size_t b = (size_t)lane_run[l];
        double* xo = X + (b * (size_t)(N + 1) + (size_t)k) * NX;
        double* uo = U + (b * (size_t)(N + 1) + (size_t)k) * NU;
        for (i = 0; i < NX; i++) xo[i] = x[i][l];
        for (i = 0; i < NU; i++) uo[i] = u[i][l];
        if (check[l] != 0.0 && bad[b] < 0) { bad[b] = k; live[l] = 0; alive--; }
      }
      if (k == N || alive == 0) break;
      for (i = 0; i < NX; i++) xs[i] = x[i] + h2 * k1[i];
      stage(xs, r0 + NR, H, k2, 0);
      for (i = 0; i < NX; i++) xs[i] = x[i] + h2 * k2[i];
      stage(xs, r0 + NR, H, k3, 0);
      for (i = 0; i < NX; i++) xs[i] = x[i] + dt * k3[i];
      stage(xs, r0 + 2 * NR, H, k4, 0);
      for (i = 0; i < NX; i++) x[i] = x[i] + h6 * (((k1[i] + 2.0 * k2[i]) + 2.0 * k3[i]) + k4[i]);
    }
  }
  free(H); free(v);
}
"""


def sensitivity_source(program: StageProgram, n_q: int, columns: int,
                       parameter_columns: int) -> str:
    """C source of the sensitivity kernel for ``columns`` tracked columns, the first
    ``parameter_columns`` of them parameters, the others initial states."""
    width = lanes()
    emitter = _Emitter(program, "sens", columns, parameter_columns, _SCALAR_WEIGHT, width)
    helpers, prepare, stage = emitter.source()
    return _PRELUDE % {"lanes": width} + _SENS_TEMPLATE % dict(
        nx=program.n_x, nq=n_q, nu=program.n_u, nr=program.n_r, np=program.n_p,
        nv=emitter.vectors, nvf=emitter.full_blocks, tw=emitter.tail,
        nhv=max(len(emitter.hoisted), 1), nht=max(len(emitter.hoisted), 1),
        nhc=max(len(emitter._hoisted_coefficients), 1),
        helpers=helpers, prepare=prepare, stage=stage)


def simulation_source(program: StageProgram, width: int | None = None) -> str:
    """C source of the batched simulation kernel, ``width`` runs per vector (default
    :func:`lanes`)."""
    width = lanes() if width is None else width
    emitter = _Emitter(program, "sim", width=width)
    helpers, prepare, stage = emitter.source()
    return _PRELUDE % {"lanes": width} + _SIM_TEMPLATE % dict(
        nx=program.n_x, nu=program.n_u, nr=max(program.n_r, 0), np=program.n_p,
        nhv=max(len(emitter.hoisted), 1), nhw=max(len(emitter.hoisted_lanes), 1),
        helpers=helpers, prepare=prepare, stage=stage)


# --------------------------------------------------------------------------- loading and calling
_DOUBLES = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
_INTS = np.ctypeslib.ndpointer(dtype=np.int32, flags="C_CONTIGUOUS")
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=max(os.cpu_count() or 1, 1),
                                       thread_name_prefix="sensitube")
        return _POOL


def _checked(*arrays, dtype=np.float64) -> list[int]:
    """The data pointers of C-contiguous arrays of ``dtype`` (a TypeError otherwise)."""
    for array in arrays:
        if array.dtype != dtype or not array.flags.c_contiguous:
            raise TypeError(f"kernel arrays must be C-contiguous {np.dtype(dtype).name}")
    return [array.ctypes.data for array in arrays]


class Seeds:
    """The tracked columns of one :class:`SensitivityKernel` call, built once per layout.

    ``parameters`` and ``initial_states`` are the tracked indices; ``S0 (n_x, c)`` has a
    1 in row ``initial_states[k]`` of column ``n + k`` and ``pseed (n_p, c)`` a 1 in row
    ``parameters[k]`` of column ``k`` (``n`` parameter columns first).
    """

    def __init__(self, parameters: np.ndarray, initial_states: np.ndarray, n_x: int, n_p: int):
        n, count = parameters.size, parameters.size + initial_states.size
        self.parameter_columns, self.columns = n, count
        self.S0 = np.zeros((n_x, count))
        self.S0[initial_states, n + np.arange(initial_states.size)] = 1.0
        self.pseed = np.zeros((n_p, count))
        self.pseed[parameters, np.arange(n)] = 1.0
        self.indices = np.concatenate([parameters, initial_states]).astype(np.int32)
        self.pointers = _checked(self.S0, self.pseed) + _checked(self.indices, dtype=np.int32)


class SensitivityKernel:
    """``propagate`` in one C call: the nominal, ``columns`` tracked sensitivity
    columns (the first ``parameter_columns`` of them parameters) and the inputs."""

    def __init__(self, program: StageProgram, n_q: int, columns: int, parameter_columns: int):
        self.program, self.n_q = program, n_q
        self.columns, self.parameter_columns = columns, parameter_columns
        name = f"sensitube_propagate_{program.digest()}_{columns}_{parameter_columns}"
        source = sensitivity_source(program, n_q, columns, parameter_columns)
        self._library = _load(name, source, _kernel_flags())
        run = self._library.sensitube_propagate
        run.restype = ctypes.c_int
        run.argtypes = [ctypes.c_void_p] * 5 + [ctypes.c_double, ctypes.c_int, ctypes.c_void_p,
                                                ctypes.c_int, ctypes.c_int] + [ctypes.c_void_p] * 8
        self._run = run

    def run(self, x0, stages, p, dt, n_steps, seeds: Seeds, block, offsets) -> int:
        """Fill the float64 ``block`` with ``X, U, Pi, Psi, Pi_xi, Psi_xi, Theta, Phi``
        (time-major, C order) starting at ``offsets`` (in doubles); untracked columns are
        written as zeros. Returns the first grid step with a non-finite value, -1 if none,
        -2 when the kernel could not allocate its work space."""
        if seeds.columns != self.columns or seeds.parameter_columns != self.parameter_columns:
            raise ValueError("these seeds are for another kernel")
        x0, stages, p, base = _checked(x0, stages, p, block)
        S0, pseed, indices = seeds.pointers
        return self._run(x0, S0, stages, p, pseed, float(dt), int(n_steps), indices,
                         seeds.parameter_columns, seeds.columns,
                         *(base + 8 * int(offset) for offset in offsets))


class SimulationKernel:
    """``simulate`` for a batch in one C call per lane group range, over threads."""

    def __init__(self, program: StageProgram):
        self.program = program
        name = f"sensitube_simulate_{program.digest()}"
        #: Runs per SIMD vector (fixed when the kernel is written).
        self.lanes = lanes()
        self._library = _load(name, simulation_source(program, self.lanes), _kernel_flags())
        run = self._library.sensitube_simulate
        run.restype = None
        run.argtypes = [_DOUBLES, _DOUBLES, _DOUBLES, _DOUBLES, ctypes.c_double, ctypes.c_int,
                        ctypes.c_int, ctypes.c_int, ctypes.c_int, _DOUBLES, _DOUBLES, _INTS]
        self._run = run

    def run(self, x0, stages, P, P_c, dt, n_steps, threads=None):
        """``(X (B, N+1, n_x), U (B, N+1, n_u), bad (B,))`` for runs ``x0 (B, n_x)``."""
        batch = x0.shape[0]
        X = np.empty((batch, n_steps + 1, self.program.n_x))
        U = np.empty((batch, n_steps + 1, self.program.n_u))
        bad = np.full(batch, -1, dtype=np.int32)
        groups = -(-batch // self.lanes)
        count = min(_threads(threads), groups)
        args = (x0, stages, P, P_c, float(dt), int(n_steps), batch)
        if count <= 1:
            self._run(*args, 0, groups, X, U, bad)
        else:
            edges = np.linspace(0, groups, count + 1).round().astype(int)
            futures = [_pool().submit(self._run, *args, int(a), int(b), X, U, bad)
                       for a, b in zip(edges[:-1], edges[1:]) if b > a]
            for future in futures:
                future.result()
        return X, U, bad
