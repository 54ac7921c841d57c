"""Generated C for CasADi functions, compiled once and cached by content hash.

``compiled(function)`` writes the C code of ``function``, hashes it together with the
compiler command and the CasADi version, and loads ``<cache>/<name>-<hash>.so`` with
``casadi.external``, compiling it first when it is not cached. The cache directory is
``$SENSITUBE_CACHE_DIR``, else ``$XDG_CACHE_HOME/sensitube``, else
``~/.cache/sensitube``. Compilation goes to a temporary file that is renamed into place,
so concurrent processes never load a half-written library.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

__all__ = ["cache_dir", "compiled"]

_FLAGS = ("-O3", "-fPIC", "-shared", "-fno-math-errno")


def cache_dir() -> Path:
    """The directory that holds compiled libraries."""
    if "SENSITUBE_CACHE_DIR" in os.environ:
        return Path(os.environ["SENSITUBE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sensitube"


def _compiler() -> str:
    compiler = os.environ.get("CC", "cc")
    if shutil.which(compiler) is None:
        raise RuntimeError(
            f"compile=True needs a C compiler: {compiler!r} was not found "
            "(set CC, or construct the system with compile=False)"
        )
    return compiler


def compiled(function: ca.Function) -> ca.Function:
    """``function`` evaluated through compiled generated C (same inputs and outputs)."""
    compiler = _compiler()
    name = function.name()
    with tempfile.TemporaryDirectory() as scratch:
        source_name = f"{name}.c"
        generator = ca.CodeGenerator(source_name, {"with_header": False})
        generator.add(function)
        generator.generate(scratch + os.sep)
        source = Path(scratch, source_name).read_bytes()
        digest = hashlib.sha256(
            source + " ".join((compiler,) + _FLAGS).encode() + ca.__version__.encode()
        ).hexdigest()[:16]
        directory = cache_dir()
        directory.mkdir(parents=True, exist_ok=True)
        library = directory / f"{name}-{digest}.so"
        if not library.exists():
            partial = directory / f".{library.name}.{os.getpid()}.tmp"
            result = subprocess.run(
                [compiler, *_FLAGS, str(Path(scratch, source_name)), "-o", str(partial), "-lm"],
                capture_output=True, text=True,
            )
            if result.returncode != 0:
                partial.unlink(missing_ok=True)
                raise RuntimeError(f"compiling {name} failed:\n{result.stderr[-2000:]}")
            os.replace(partial, library)
    return ca.external(name, str(library))
