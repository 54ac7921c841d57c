"""``sensitube cache info | clear``: the folder of compiled kernels.

``info`` prints the folder (``$SENSITUBE_CACHE_DIR``, else ``$XDG_CACHE_HOME/sensitube``,
else ``~/.cache/sensitube``), whether it is trusted (see ``docs/performance.md``, "The
kernel cache"), and the number and size of sensitube's libraries against the size cap
(``$SENSITUBE_CACHE_MAX_MB``). ``clear`` removes sensitube's own files from it (the
libraries, their recorded hashes, scratch files of dead compilations) and nothing else.
Neither creates the folder.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("info", "clear"),
                        help="info: folder, status, libraries and size; clear: remove "
                             "sensitube's kernel files (never other files)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _megabytes(size: float) -> str:
    return "no cap" if math.isinf(size) else f"{size / 1e6:.1f} MB"


def run(args: argparse.Namespace) -> int:
    from .._engine import cache as _cache

    folder = _cache.cache_dir()
    if args.action == "clear":
        files, freed = _cache.clear_cache(folder) if folder.is_dir() else (0, 0)
        if args.json:
            print(json.dumps({"path": str(folder), "files_removed": files,
                              "bytes_freed": freed}, indent=2))
        else:
            where = "" if folder.is_dir() else " (no such folder)"
            print(f"removed {files} files ({_megabytes(freed)}) from {folder}{where}")
        return 0
    exists = folder.is_dir()
    problem = _cache.cache_problem(folder) if exists else None
    entries = _cache.cache_entries(folder) if exists else []
    size = sum(entry.size for entry in entries)
    limit = _cache.cache_limit_bytes()
    if args.json:
        print(json.dumps({"path": str(folder), "exists": exists, "trusted": problem is None,
                          "problem": problem, "libraries": len(entries), "bytes": size,
                          "limit_bytes": None if math.isinf(limit) else limit}, indent=2))
        return 0
    if not exists:
        status = "absent (created with mode 0700 by the first compilation)"
    elif problem is None:
        status = "in use"
    else:
        status = f"NOT USED: {problem}; each process compiles into a private folder instead"
    print(f"kernel cache: {folder}")
    print(f"  status: {status}")
    noun = "library" if len(entries) == 1 else "libraries"
    print(f"  {len(entries)} {noun}, {_megabytes(size)} (cap {_megabytes(limit)}, "
          "SENSITUBE_CACHE_MAX_MB)")
    if entries:
        oldest = datetime.datetime.fromtimestamp(entries[0].last_used, datetime.timezone.utc)
        print(f"  least recently used: {entries[0].path.name} "
              f"({oldest:%Y-%m-%d %H:%M} UTC)")
    return 0
