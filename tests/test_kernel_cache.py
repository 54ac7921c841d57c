"""The kernel cache trusts only what this user built (as ssh trusts its keys), recovers
from corrupt libraries, stays within its size cap, and ``sensitube cache`` reports and
clears only its own files."""

import os
import shutil
import stat
import subprocess

import numpy as np
import pytest

from sensitube._engine import cache as engine_cache
from sensitube._engine import errors, kernels
from conftest import DT, msd_control, msd_dynamics, msd_integrator, sine_reference

import sensitube as st

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")

Q0, P = np.array([0.1, -0.2]), np.array([1.0, 4.0, 0.6])


def msd(compile=None):
    return st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                               controller_dynamics=msd_integrator, n_xi=1, compile=compile)


@pytest.fixture
def cache(monkeypatch, tmp_path):
    """A fresh cache folder, as a new process sees it (nothing loaded, nothing warned)."""
    folder = tmp_path / "cache"
    monkeypatch.setenv("SENSITUBE_CACHE_DIR", str(folder))
    monkeypatch.delenv("SENSITUBE_COMPILE", raising=False)
    monkeypatch.delenv("SENSITUBE_CACHE_MAX_MB", raising=False)
    monkeypatch.setattr(engine_cache, "_LOADED", {})
    monkeypatch.setattr(errors, "_WARNED", set())
    return folder


def new_process(monkeypatch):
    """Forget what this process loaded and warned, as the next run would."""
    monkeypatch.setattr(engine_cache, "_LOADED", {})
    monkeypatch.setattr(errors, "_WARNED", set())


def expected_q():
    return msd(False).simulate(Q0, P, sine_reference, DT, 30).q


def simulation_library(folder):
    (library,) = folder.glob("sensitube_simulate_*.so")
    return library


PLANTED = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
  FILE* f = fopen("%(marker)s", "w"); if (f) { fputs("ran", f); fclose(f); } }
void sensitube_simulate(void) {}
int sensitube_propagate(void) { return -1; }
"""


def replace_file(library, data: bytes):
    """Write ``data`` as a new file at ``library``. (This process still maps the old
    file: changing it in place would crash this process, as it would crash any process
    that has the library loaded, not the next run that these tests stand for.)"""
    library.unlink()
    library.write_bytes(data)


def plant(library, marker):
    """Replace ``library`` by a no-op library whose constructor leaves ``marker``."""
    source = library.with_suffix(".planted.c")
    source.write_text(PLANTED % {"marker": marker})
    built = library.with_suffix(".planted.so")
    subprocess.run(["cc", "-shared", "-fPIC", str(source), "-o", str(built)], check=True)
    replace_file(library, built.read_bytes())
    source.unlink()
    built.unlink()


# ----------------------------------------------------------------------- creation
def test_the_cache_is_created_private_with_a_hash_per_library(cache):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    library = simulation_library(cache)
    recorded = (cache / (library.name + ".sha256")).read_text().strip()
    import hashlib
    assert recorded == hashlib.sha256(library.read_bytes()).hexdigest()
    assert not stat.S_IMODE(library.stat().st_mode) & 0o022


# ----------------------------------------------------------------------- what is not loaded
def test_a_planted_library_under_the_kernels_name_is_not_loaded(cache, monkeypatch, tmp_path,
                                                                capsys):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    marker = tmp_path / "constructor-ran"
    plant(library, marker)
    new_process(monkeypatch)
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    assert not marker.exists()  # its constructor never ran
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)  # not garbage
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and str(library) in lines[0] and "rebuilding" in lines[0]
    assert "does not match the hash" in lines[0]


def test_a_library_without_a_recorded_hash_is_rebuilt_quietly(cache, monkeypatch, capsys,
                                                               tmp_path):
    """As an older version left them: never loaded, replaced without a warning."""
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    marker = tmp_path / "constructor-ran"
    plant(library, marker)
    (cache / (library.name + ".sha256")).unlink()
    new_process(monkeypatch)
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    assert not marker.exists()
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)
    assert capsys.readouterr().err == ""
    assert (cache / (library.name + ".sha256")).exists()


@pytest.mark.parametrize("damage", ["truncate", "empty", "garbage"])
def test_a_corrupt_library_is_rebuilt_with_one_warning_line(cache, monkeypatch, capsys, damage):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    good = library.read_bytes()
    replace_file(library, {"truncate": good, "empty": b"", "garbage": b"\x7fELF garbage" * 100}
                 [damage])
    if damage == "truncate":
        os.truncate(library, 1000)  # as `truncate -s 1000` would
    new_process(monkeypatch)
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "rebuilding it" in lines[0], lines
    assert library.read_bytes() == good or len(library.read_bytes()) > 1000  # rebuilt
    new_process(monkeypatch)  # and the next run loads it quietly
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert capsys.readouterr().err == ""


def test_a_library_whose_hash_matches_but_does_not_load_is_rebuilt(cache, monkeypatch, capsys):
    """Issue 25, item 9: a file whose recorded hash matches it but that is not a library
    (written whole, hash and all, by something else) is rebuilt with one warning line
    naming the file; before, the loader's OSError ended the run, blamed on "case 0"."""
    import hashlib
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    garbage = b"\x7fELF not a library" * 100
    replace_file(library, garbage)
    (cache / (library.name + ".sha256")).write_text(hashlib.sha256(garbage).hexdigest() + "\n")
    new_process(monkeypatch)
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and str(library) in lines[0], lines
    assert "cannot be loaded" in lines[0] and "rebuilding it" in lines[0]
    assert "case 0" not in lines[0]
    assert library.read_bytes() != garbage  # rebuilt
    new_process(monkeypatch)  # and the next run loads it quietly
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert capsys.readouterr().err == ""


def test_a_library_that_does_not_load_even_rebuilt_names_the_cache_clear(cache, monkeypatch):
    """If the rebuilt library does not load either, the error names the file and
    `sensitube cache clear`, as a KernelUnavailable (the callers' one-line fallback)."""
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    new_process(monkeypatch)

    def refuse(path):
        raise OSError(f"{path}: invalid ELF header")

    with pytest.raises(errors.KernelUnavailable) as caught:
        engine_cache.load_library(library.name.rsplit("-", 1)[0], "int f(void) { return 0; }",
                                  (), loader=refuse)
    assert "sensitube cache clear" in str(caught.value) and "\n" not in str(caught.value)


def test_a_library_writable_by_others_is_not_loaded(cache, monkeypatch, capsys):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    library.chmod(0o666)
    new_process(monkeypatch)
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert "writable by group or others" in capsys.readouterr().err
    assert not stat.S_IMODE(library.stat().st_mode) & 0o022  # replaced by a private one


def test_a_library_owned_by_another_user_is_not_loaded(cache, monkeypatch, capsys):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    try:
        os.chown(library, os.getuid() + 4242, -1)
    except PermissionError:
        pytest.skip("changing a file's owner needs root")
    new_process(monkeypatch)
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert f"belongs to uid {os.getuid() + 4242}" in capsys.readouterr().err
    assert library.stat().st_uid == os.getuid()


@pytest.mark.parametrize("mode", [0o1777, 0o777, 0o770], ids=["1777", "0777", "0770"])
def test_a_cache_folder_writable_by_others_is_refused_for_a_private_one(cache, monkeypatch,
                                                                      capsys, tmp_path, mode):
    cache.mkdir()
    cache.chmod(mode)
    # What another user planted there under the deterministic name, hash included.
    msd().simulate(Q0, P, sine_reference, DT, 30)  # the first run falls back, too
    assert not list(cache.iterdir())  # nothing was written into the shared folder
    capsys.readouterr()
    marker = tmp_path / "constructor-ran"
    name = engine_cache.kernel_cache()  # the private folder of this process
    library = simulation_library(name)
    planted = cache / library.name
    shutil.copy(library, planted)
    plant(planted, marker)
    import hashlib
    (cache / (library.name + ".sha256")).write_text(
        hashlib.sha256(planted.read_bytes()).hexdigest())
    new_process(monkeypatch)
    monkeypatch.setattr(engine_cache, "_PRIVATE", [])
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    assert not marker.exists()
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "kernel cache not used" in lines[0]
    assert f"mode {mode:04o}" in lines[0]
    assert engine_cache.kernel_cache() != cache


def test_a_cache_path_that_is_a_file_falls_back(monkeypatch, tmp_path, capsys):
    target = tmp_path / "not-a-folder"
    target.write_text("user data")
    monkeypatch.setenv("SENSITUBE_CACHE_DIR", str(target / "cache"))
    monkeypatch.setattr(engine_cache, "_LOADED", {})
    monkeypatch.setattr(errors, "_WARNED", set())
    q = msd().simulate(Q0, P, sine_reference, DT, 30).q
    np.testing.assert_allclose(q, expected_q(), rtol=0, atol=1e-12)
    assert "kernel cache not used" in capsys.readouterr().err
    assert target.read_text() == "user data"


def test_a_parent_writable_by_others_without_the_sticky_bit_is_refused(tmp_path):
    shared = tmp_path / "shared"
    (shared / "cache").mkdir(parents=True, mode=0o700)
    shared.chmod(0o777)
    assert "without the sticky bit" in engine_cache.cache_problem(shared / "cache")
    shared.chmod(0o1777)  # as /tmp: others cannot rename what is ours
    assert engine_cache.cache_problem(shared / "cache") is None


# ----------------------------------------------------------------------- size cap
def test_the_cache_evicts_the_least_recently_used_beyond_its_cap(cache, monkeypatch):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    msd().propagate(Q0, P, sine_reference, DT, 30)
    entries = engine_cache.cache_entries(cache)
    assert len(entries) == 2
    simulation = simulation_library(cache)
    os.utime(simulation, (1e9, 1e9))  # used long ago
    stranger = cache / "notes.txt"
    stranger.write_text("not sensitube's")
    limit = max(entry.size for entry in entries) + 1  # room for one library
    monkeypatch.setenv("SENSITUBE_CACHE_MAX_MB", str(limit / 1e6))
    new_process(monkeypatch)
    st.ClosedLoopSystem(msd_dynamics, msd_control, n_q=2, n_u=1, n_p=3, n_r=3,
                        controller_dynamics=msd_integrator, n_xi=1).propagate(
        Q0, P, sine_reference, DT, 30, parameters=[0])  # a new library: a build, then eviction
    names = {entry.path.name for entry in engine_cache.cache_entries(cache)}
    assert simulation.name not in names and not (cache / (simulation.name + ".sha256")).exists()
    assert any(name.endswith(".so") and "_3_1-" in name for name in names)  # the new one
    assert sum(entry.size for entry in engine_cache.cache_entries(cache)) <= limit
    assert stranger.read_text() == "not sensitube's"


def test_loading_a_library_marks_it_used(cache, monkeypatch):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    os.utime(library, (1e9, 1e9))
    new_process(monkeypatch)
    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert library.stat().st_mtime > 1e9 + 1


def test_scratch_files_of_dead_compilations_are_swept(cache):
    msd().simulate(Q0, P, sine_reference, DT, 30)
    library = simulation_library(cache)
    dead = subprocess.Popen(["true"])
    dead.wait()
    host = engine_cache._host()
    stale = cache / f".{library.name}.{host}.{dead.pid}.1.tmp"
    stale.write_bytes(b"half a library")
    alive = cache / f".{library.name}.{host}.{os.getpid()}.1.tmp"
    alive.write_bytes(b"being written")
    engine_cache.sweep_scratch(cache)
    assert not stale.exists() and alive.exists()


# ----------------------------------------------------------------------- the cache verb
def test_cache_info_and_clear_touch_only_sensitubes_files(cache, capsys):
    from sensitube.cli import main

    msd().propagate(Q0, P, sine_reference, DT, 30)
    mine = sorted(path.name for path in cache.iterdir())
    others = {"README": "keep me", "model.so": "a user's library",
              "sensitube_notes.txt": "a user's file"}
    for name, text in others.items():
        (cache / name).write_text(text)
    size = sum(entry.size for entry in engine_cache.cache_entries(cache))
    assert main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    assert str(cache) in out and "2 libraries" in out and f"{size / 1e6:.1f} MB" in out
    assert main(["cache", "clear"]) == 0
    out = capsys.readouterr().out
    assert f"removed {len(mine)} files" in out
    assert sorted(path.name for path in cache.iterdir()) == sorted(others)
    for name, text in others.items():
        assert (cache / name).read_text() == text
    assert main(["cache", "info"]) == 0
    assert "0 libraries" in capsys.readouterr().out


def test_cache_info_says_when_the_folder_is_not_trusted(cache, capsys):
    from sensitube.cli import main

    cache.mkdir(mode=0o777)
    cache.chmod(0o777)
    assert main(["cache", "info"]) == 0
    assert "writable by group or others" in capsys.readouterr().out


def test_cache_clear_of_a_missing_folder_says_so(monkeypatch, tmp_path, capsys):
    from sensitube.cli import main

    monkeypatch.setenv("SENSITUBE_CACHE_DIR", str(tmp_path / "never-made"))
    assert main(["cache", "clear"]) == 0
    assert "removed 0 files" in capsys.readouterr().out
    assert not (tmp_path / "never-made").exists()


def test_compiled_casadi_functions_are_checked_and_cached_too(cache):
    import casadi as ca

    x = ca.SX.sym("x", 2)
    function = ca.Function("twice_plus_sin", [x], [2 * x + ca.sin(x)])
    fast = kernels.compiled(function)
    np.testing.assert_allclose(np.array(fast([1.0, 2.0])), np.array(function([1.0, 2.0])),
                               rtol=0, atol=1e-15)
    (library,) = cache.glob("sensitube_casadi_twice_plus_sin-*.so")
    assert (cache / (library.name + ".sha256")).exists()


def test_cache_json_reports_what_the_text_says(cache, capsys):
    import json

    from sensitube.cli import main

    msd().simulate(Q0, P, sine_reference, DT, 30)
    assert main(["cache", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["path"] == str(cache) and info["trusted"] and info["libraries"] == 1
    assert info["bytes"] == sum(entry.size for entry in engine_cache.cache_entries(cache))
    assert info["limit_bytes"] == engine_cache.CACHE_LIMIT_MB * 1e6
    assert main(["cache", "clear", "--json"]) == 0
    cleared = json.loads(capsys.readouterr().out)
    assert cleared["files_removed"] == 2 and cleared["bytes_freed"] == info["bytes"]
