"""The C toolchain of the kernels: the compiler, its flags, the SIMD width it targets.

``$CC`` picks the compiler (split as a shell splits it, so ``ccache gcc`` works) and
``$SENSITUBE_CFLAGS`` replaces the kernels' optimisation flags (both read by
:mod:`sensitube._engine.environment`). The kernels are compiled with
``-ffp-contract=off``: no fused multiply-add is formed behind the generator's back, so a
kernel computes exactly the operations it was written with.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

from . import environment
from .environment import compiler_command
from .errors import KernelUnavailable

__all__ = [
    "CASADI_FLAGS",
    "KERNEL_FLAGS",
    "TARGETS",
    "Target",
    "compile_shared",
    "compiler_available",
    "compiler_command",
    "cpu_fingerprint",
    "find_compiler",
    "first_error",
    "kernel_flags",
    "lanes",
    "second_order_flags",
    "target_flags",
    "threads",
]

_SHARED = ("-fPIC", "-shared")
#: Optimisation flags of the kernels. ``-O1`` compiles the large straight-line stage
#: functions about 2x faster than ``-O3`` and runs faster here (measured, see
#: docs/performance.md); ``-ffp-contract=off`` keeps results bit-reproducible.
KERNEL_FLAGS = ("-O1", "-march=native", "-fno-math-errno", "-ffp-contract=off",
                "-fno-strict-aliasing")
#: Flags of :func:`sensitube._engine.kernels.compiled` (CasADi's own generated C).
CASADI_FLAGS = ("-O3", "-fno-math-errno")


class Target(NamedTuple):
    """An instruction set to build the kernels for: the ``-march`` value, the doubles
    per SIMD vector, and the CPU features (``/proc/cpuinfo`` flags) it needs."""

    march: str
    lanes: int
    features: tuple[str, ...]


#: Instruction sets the kernels can be built for instead of this CPU's own
#: (``-march=native``), by name. ``avx2`` is x86-64-v3 (AVX2, FMA, BMI2; 4 doubles):
#: what x86 CPUs since about 2015 run, so its figures are those to expect on a CPU
#: without AVX-512.
TARGETS = {"avx2": Target("x86-64-v3", 4, ("avx2", "fma", "bmi2"))}


def kernel_flags() -> tuple[str, ...]:
    """``$SENSITUBE_CFLAGS`` (split as a shell splits it) or :data:`KERNEL_FLAGS`."""
    return environment.kernel_flags() or KERNEL_FLAGS


def second_order_flags() -> tuple[str, ...]:
    """:func:`kernel_flags` with ``-O1`` raised to ``-O2``: the flags of the second-order
    kernels (:mod:`~sensitube._engine.pairs`, :mod:`~sensitube._engine.spectral`), whose
    loops over pair vectors and matrices run about 8 % faster so, in the same build time
    (the Tilthex's and the UR5's, measured on 2026-12-24)."""
    return tuple("-O2" if flag == "-O1" else flag for flag in kernel_flags())


def target_flags(target: str) -> tuple[str, ...]:
    """:func:`kernel_flags` built for ``target`` (a key of :data:`TARGETS`): every
    ``-march=`` word replaced by the target's (added when there is none)."""
    if target not in TARGETS:
        raise ValueError(f"target: unknown instruction set {target!r} (known: "
                         f"{', '.join(TARGETS)})")
    kept = tuple(flag for flag in kernel_flags() if not flag.startswith("-march="))
    return (*kept, f"-march={TARGETS[target].march}")


def threads(requested: int | None) -> int:
    """Threads for a batch: ``requested``, else ``$SENSITUBE_THREADS``, else the CPU
    count."""
    if requested is not None:
        return max(int(requested), 1)
    setting = environment.threads_setting()
    return setting if setting is not None else max(os.cpu_count() or 1, 1)


def compiler_available() -> bool:
    """Whether the C compiler (:func:`compiler_command`) is on the ``PATH``."""
    return shutil.which(compiler_command()[0]) is not None


def find_compiler() -> tuple[str, ...]:
    """The C compiler's command as words (:func:`compiler_command`);
    :class:`KernelUnavailable` if its program is not on the ``PATH``."""
    command = compiler_command()
    if shutil.which(command[0]) is None:
        origin = f"CC={environment.raw('CC')!r}" if environment.raw("CC") else "the default"
        raise KernelUnavailable(f"no C compiler: {command[0]!r} ({origin}) is not on the PATH "
                                "(set CC, or SENSITUBE_COMPILE=0)")
    return command


@lru_cache(maxsize=1)
def cpu_fingerprint() -> str:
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
    setting = environment.lanes_setting()
    if setting is not None:
        return setting
    try:
        command = find_compiler()
    except KernelUnavailable:
        return 2
    return _target_lanes(command, kernel_flags())


def first_error(log: str) -> str:
    """The compiler's first error line (else its last line), for a one-line message."""
    lines = [line.strip() for line in log.splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    return (errors or lines or ["no output"])[0][:300]


def compile_shared(name: str, source, output: Path, command, flags, libraries) -> None:
    """Compile the C file ``source`` (or the files of a list, each a translation unit,
    compiled at once in as many processes and then linked) into the shared library
    ``output``; :class:`KernelUnavailable` with the compiler's first error line (and its
    whole output as ``.log``) when that fails."""
    sources = [source] if isinstance(source, (str, Path)) else list(source)
    if len(sources) == 1:
        _run_compiler(name, [*command, *flags, *_SHARED, str(sources[0]), "-o", str(output),
                             *libraries], output)
        return
    objects = [Path(f"{path}.o") for path in sources]
    try:
        running = [subprocess.Popen([*command, *flags, "-fPIC", "-c", str(path), "-o",
                                     str(obj)], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, text=True)
                   for path, obj in zip(sources, objects)]
    except OSError as error:
        raise KernelUnavailable(f"compiling {name} failed: cannot run {command[0]!r} "
                                f"({error.strerror})") from None
    failures = [(process.returncode, log) for process in running
                for log in [process.communicate()[1]] if process.returncode != 0]
    if failures:
        _failed(name, command, *failures[0], output)
    _run_compiler(name, [*command, *flags, *_SHARED, *map(str, objects), "-o", str(output),
                         *libraries], output)


def _run_compiler(name: str, arguments: list, output: Path) -> None:
    """Run one compiler command that writes ``output``."""
    try:
        result = subprocess.run(arguments, capture_output=True, text=True)
    except OSError as error:
        raise KernelUnavailable(f"compiling {name} failed: cannot run {arguments[0]!r} "
                                f"({error.strerror})") from None
    if result.returncode != 0 or not output.exists():
        _failed(name, arguments, result.returncode, result.stderr, output)


def _failed(name: str, command, returncode: int, log: str, output: Path):
    output.unlink(missing_ok=True)
    error = KernelUnavailable(f"compiling {name} failed ({command[0]} exit "
                              f"{returncode}): {first_error(log)}")
    error.log = log  # the whole compiler output, for debugging
    raise error
