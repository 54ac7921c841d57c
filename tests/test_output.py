"""`staged_output` and `--out`: never a user's files, never half a result, no litter."""

import errno
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sensitube.cli import main
from sensitube.report.output import (MARKER, OutputFolderError, check_output_folder, staged_output,
                              sweep_stale_scratch)


def scratch_folders(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(".sensitube-"))


def write_run(target, text):
    with staged_output(target) as folder:
        (folder / "summary.json").write_text(text)


def test_a_successful_run_replaces_an_earlier_sensitube_output(tmp_path):
    target = tmp_path / "out"
    write_run(target, "first")
    with staged_output(target) as folder:
        (folder / "summary.json").write_text("second")
        (folder / "only-in-second.txt").write_text("x")
        assert (target / "summary.json").read_text() == "first"  # untouched while running
    assert (target / "summary.json").read_text() == "second"
    assert (target / "only-in-second.txt").exists()
    assert json.loads((target / MARKER).read_text())["sensitube_output"] == 1
    assert scratch_folders(tmp_path) == []


def test_a_failure_inside_the_staged_folder_keeps_the_earlier_output(tmp_path):
    target = tmp_path / "out"
    write_run(target, "first")
    with pytest.raises(RuntimeError, match="mid-run"):
        with staged_output(target) as folder:
            (folder / "summary.json").write_text("half")
            (folder / "sub").mkdir()
            (folder / "sub" / "fig.png").write_bytes(b"\x89PNG")
            raise RuntimeError("mid-run")
    assert (target / "summary.json").read_text() == "first"
    assert sorted(p.name for p in target.iterdir()) == [MARKER, "summary.json"]
    assert scratch_folders(tmp_path) == []


def test_a_failure_on_the_first_run_writes_nothing(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with staged_output(tmp_path / "out") as folder:
            (folder / "summary.json").write_text("half")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_a_folder_with_user_files_is_refused_and_kept(tmp_path):
    target = tmp_path / "thesis"
    target.mkdir()
    (target / "thesis.tex").write_text("years of work")
    with pytest.raises(OutputFolderError, match=f"{target}.*did not write"):
        with staged_output(target) as folder:
            pytest.fail("the block must not run")
    assert (target / "thesis.tex").read_text() == "years of work"
    assert sorted(os.listdir(tmp_path)) == ["thesis"]


def test_an_empty_folder_is_used(tmp_path):
    target = tmp_path / "empty"
    target.mkdir()
    write_run(target, "run")
    assert (target / "summary.json").read_text() == "run"


def test_user_files_added_to_an_output_during_the_run_are_not_deleted(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(OutputFolderError):
        with staged_output(target) as folder:
            (folder / "summary.json").write_text("run")
            target.mkdir()
            (target / "notes.txt").write_text("mine")
    assert (target / "notes.txt").read_text() == "mine"
    assert scratch_folders(tmp_path) == []


@pytest.mark.parametrize("where", ["cwd", "parent", "home"])
def test_the_working_directory_its_parents_and_home_are_refused_even_when_marked(
        tmp_path, monkeypatch, where):
    home, project = tmp_path / "home", tmp_path / "home" / "project"
    project.mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(project)
    for folder in (home, project):
        (folder / MARKER).write_text(json.dumps({"sensitube_output": 1}))
    (project / "scenario.toml").write_text("samples = 2\n")
    target = {"cwd": ".", "parent": "..", "home": "~"}[where]
    with pytest.raises(OutputFolderError, match="refusing to replace"):
        check_output_folder(target)
    with pytest.raises(OutputFolderError):
        check_output_folder(tmp_path)  # above home and the working directory
    assert (project / "scenario.toml").exists()


def test_bad_targets_are_refused_by_name(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    for target, message in [
        ("", "give a folder name"),
        (a_file, "exists and is not a folder"),
        (a_file / "out", "is a file, not a folder"),
        (tmp_path / ("n" * 300), "longer than|too long"),
    ]:
        with pytest.raises(OutputFolderError, match=message):
            check_output_folder(target)
    assert sorted(os.listdir(tmp_path)) == ["file"]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs POSIX permissions and a user that is not root")
def test_an_unwritable_parent_is_refused(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        with pytest.raises(OutputFolderError, match="not writable"):
            check_output_folder(locked / "out")
    finally:
        locked.chmod(0o700)


def test_an_unwritable_parent_is_refused_whoever_runs(tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: Path(path) != locked
                        and access(path, mode))
    with pytest.raises(OutputFolderError, match=f"{locked} is not writable"):
        check_output_folder(locked / "new" / "out")
    assert list(locked.iterdir()) == []


def test_output_folders_follow_the_umask(tmp_path):
    previous = os.umask(0o027)
    try:
        write_run(tmp_path / "out", "run")
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o750


def dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_scratch_folders_of_dead_processes_are_swept_at_the_next_start(tmp_path):
    from sensitube.report.output import _host

    dead = tmp_path / f".sensitube-scratch-{_host()}-{dead_pid()}-0a1b2c3d"
    old = tmp_path / f".sensitube-old-{_host()}-{dead_pid()}-0a1b2c3e"
    alive = tmp_path / f".sensitube-scratch-{_host()}-{os.getppid()}-0a1b2c3f"
    other_host = tmp_path / f".sensitube-scratch-elsewhere0-{dead_pid()}-0a1b2c40"
    user = tmp_path / ".sensitube-scratch-mine"
    for folder in (dead, old, alive, other_host, user):
        folder.mkdir()
        (folder / "f").write_text("x")
    # an earlier output moved aside: its marker lists what sensitube wrote
    (old / MARKER).write_text(json.dumps({"sensitube_output": 1, "files": ["f"]}))
    write_run(tmp_path / "out", "run")
    assert not dead.exists() and not old.exists()
    assert alive.exists() and other_host.exists() and user.exists()
    assert sweep_stale_scratch(tmp_path) == []


def test_cli_refuses_a_folder_with_user_files_in_one_line(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    (out / "thesis.tex").write_text("x")
    assert main(["validate", "--samples", "2", "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and str(out) in error and "Traceback" not in error
    assert os.listdir(out) == ["thesis.tex"]


def test_cli_checks_out_before_reading_the_scenario(tmp_path, capsys):
    # --out is checked first: a plan with a bad --out fails before any solve.
    (tmp_path / "f").write_text("x")
    assert main(["plan", "--out", str(tmp_path / "f" / "out"), "--quiet"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.parametrize("out", [".", "", ".."])
def test_cli_never_replaces_the_project_folder(tmp_path, monkeypatch, capsys, out):
    project = tmp_path / "project"
    project.mkdir()
    (project / "scenario.toml").write_text("samples = 2\n")
    (project / MARKER).write_text(json.dumps({"sensitube_output": 1}))  # even when marked
    monkeypatch.chdir(project)
    assert main(["validate", "--scenario", "scenario.toml", "--out", out]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "--out" in error
    assert sorted(os.listdir(project)) == [MARKER, "scenario.toml"]
    assert sorted(os.listdir(tmp_path)) == ["project"]


def test_a_name_of_250_characters_is_written(tmp_path):
    # The scratch folder's name does not grow with the target's.
    write_run(tmp_path / ("a" * 250), "run")
    assert (tmp_path / ("a" * 250) / "summary.json").read_text() == "run"


# --------------------------------------------------------------------------- issue 25
TINY = """
duration = 1.0
dt = 0.02
samples = 2
worst_case_times = [1.0]
[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [0.1, 0.0, 1.0, 0.0, 0.0, 0.0]
"""


def one_line(capsys) -> str:
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "Traceback" not in error, error
    return error


def test_the_marker_lists_every_file_sensitube_wrote(tmp_path):
    from sensitube.report.output import foreign_files

    target = tmp_path / "out"
    with staged_output(target) as folder:
        (folder / "summary.json").write_text("{}")
        (folder / "sub").mkdir()
        (folder / "sub" / "fig.png").write_bytes(b"\x89PNG")
        (folder / "empty").mkdir()
    marker = json.loads((target / MARKER).read_text())
    assert marker["sensitube_output"] == 1
    assert sorted(marker["files"]) == ["empty/", "sub/fig.png", "summary.json"]
    assert foreign_files(target) == []


def test_a_rerun_into_an_output_with_user_files_is_refused_naming_them(tmp_path, capsys):
    """Issue 25, 1: `validate --out R`, notes.txt and my.toml added to R, then
    `validate --scenario R/my.toml --out R`. Before: exit 0, both files deleted."""
    scenario, out = tmp_path / "tiny.toml", tmp_path / "R"
    scenario.write_text(TINY)
    assert main(["validate", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    written = sorted(os.listdir(out))
    (out / "notes.txt").write_text("notes")
    (out / "my.toml").write_text(TINY)
    (out / "drafts").mkdir()
    (out / "drafts" / "a.md").write_text("draft")
    capsys.readouterr()
    # the scenario being read lies inside --out
    assert main(["validate", "--scenario", str(out / "my.toml"), "--out", str(out),
                 "--quiet"]) == 2
    error = one_line(capsys)
    assert str(out) in error and "my.toml" in error
    # a scenario elsewhere: the foreign files are named
    assert main(["validate", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 2
    error = one_line(capsys)
    assert "did not write" in error and all(name in error for name in
                                             ("notes.txt", "my.toml", "drafts/a.md"))
    assert (out / "notes.txt").read_text() == "notes" and (out / "my.toml").exists()
    assert (out / "drafts" / "a.md").read_text() == "draft"
    assert sorted(set(os.listdir(out)) - {"notes.txt", "my.toml", "drafts"}) == written
    assert scratch_folders(tmp_path) == []


def test_a_marker_that_lists_no_files_protects_them_all(tmp_path):
    # An output of an earlier sensitube: its marker did not list its files.
    target = tmp_path / "out"
    target.mkdir()
    (target / MARKER).write_text(json.dumps({"sensitube_output": 1}))
    (target / "summary.json").write_text("{}")
    with pytest.raises(OutputFolderError, match="summary.json.*lists no files"):
        check_output_folder(target)


def test_an_old_output_is_removed_by_its_list_only(tmp_path):
    """What the marker does not list survives the removal of an earlier output, even if
    it appeared after the last check (it is kept under a visible name)."""
    from sensitube.report import output

    old = tmp_path / ".sensitube-old-x-1-00"
    (old / "sub").mkdir(parents=True)
    for name in ("summary.json", "sub/fig.png", "late.txt"):
        (old / name).write_text("x")
    (old / MARKER).write_text(json.dumps({"sensitube_output": 1,
                                          "files": ["summary.json", "sub/fig.png", "../x"]}))
    (tmp_path / "x").write_text("outside")
    assert not output._remove_output(old)
    assert sorted(str(p.relative_to(old)) for p in old.rglob("*")) == ["late.txt"]
    assert (tmp_path / "x").read_text() == "outside"


def test_the_scenario_file_is_never_inside_the_output(tmp_path):
    target = tmp_path / "out"
    write_run(target, "run")
    with pytest.raises(OutputFolderError, match="which this run reads"):
        check_output_folder(target, inputs=[target / "sub" / "s.toml"])
    assert check_output_folder(target, inputs=[tmp_path / "s.toml", None]) == target


# --------------------------------------------------------------------------- locks
HOLD = """
import sys
from sensitube.report.output import output_lock
with output_lock(sys.argv[1], command="sensitube validate"):
    print("locked", flush=True)
    sys.stdin.read()
"""


def hold_lock(target):
    env = dict(os.environ, PYTHONPATH=SRC)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(target)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, env=env)
    assert holder.stdout.readline().strip() == "locked"
    return holder


SRC = str(Path(__file__).resolve().parents[1] / "src")


def test_a_second_run_into_a_locked_folder_is_refused_at_start(tmp_path, capsys):
    """Issue 25, 2: before, two runs into one --out both exited 0, the last one's
    result replacing the first's."""
    from sensitube.report.output import LOCK_PREFIX, _host

    target = tmp_path / "R"
    holder = hold_lock(target)
    try:
        lock = tmp_path / f"{LOCK_PREFIX}R"
        owner = json.loads(lock.read_text())
        assert owner["pid"] == holder.pid and owner["host"] == _host()
        assert main(["validate", "--samples", "2", "--out", str(target), "--quiet"]) == 2
        error = one_line(capsys)
        assert f"pid {holder.pid} on {_host()}" in error and "sensitube validate" in error
        assert str(target) in error
        with pytest.raises(OutputFolderError, match="is writing this folder"):
            write_run(target, "second")
    finally:
        holder.communicate("")
    assert sorted(os.listdir(tmp_path)) == []  # the lock is gone, nothing was written
    write_run(target, "now")
    assert (target / "summary.json").read_text() == "now"


def test_two_real_runs_at_once_the_second_is_refused(tmp_path):
    scenario = tmp_path / "long.toml"
    scenario.write_text(TINY.replace("samples = 2", "samples = 100000"))
    env = dict(os.environ, PYTHONPATH=SRC)
    command = [sys.executable, "-m", "sensitube.cli", "validate", "--scenario", str(scenario),
               "--out", str(tmp_path / "R"), "--quiet"]
    first = subprocess.Popen(command + ["--seed", "1"], env=env, stderr=subprocess.PIPE,
                             text=True)
    try:
        lock = tmp_path / ".sensitube-lock-R"
        for _ in range(600):
            if lock.exists() and lock.read_text():
                break
            time.sleep(0.01)
        second = subprocess.run(command + ["--seed", "2"], env=env, capture_output=True,
                                text=True, timeout=60)
        assert second.returncode == 2, second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
        assert f"pid {first.pid}" in second.stderr and "sensitube validate" in second.stderr
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert first.returncode == 143
    assert sorted(os.listdir(tmp_path)) == ["long.toml"]


def test_stale_locks_of_dead_processes_are_taken_over_and_swept(tmp_path):
    from sensitube.report.output import LOCK_PREFIX, _host

    stale = {"pid": dead_pid(), "host": _host(), "command": "sensitube validate"}
    (tmp_path / f"{LOCK_PREFIX}out").write_text(json.dumps(stale))
    (tmp_path / f"{LOCK_PREFIX}other").write_text(json.dumps(stale))
    elsewhere = dict(stale, host="elsewhere0")
    (tmp_path / f"{LOCK_PREFIX}far").write_text(json.dumps(elsewhere))
    write_run(tmp_path / "out", "run")
    assert (tmp_path / "out" / "summary.json").read_text() == "run"
    assert sorted(os.listdir(tmp_path)) == [f"{LOCK_PREFIX}far", "out"]


def test_a_lock_naming_a_live_process_is_respected(tmp_path):
    from sensitube.report.output import LOCK_PREFIX, _host

    (tmp_path / f"{LOCK_PREFIX}out").write_text(json.dumps(
        {"pid": os.getppid(), "host": _host(), "command": "sensitube plan"}))
    with pytest.raises(OutputFolderError, match=rf"sensitube plan \(pid {os.getppid()}"):
        write_run(tmp_path / "out", "run")
    assert sorted(os.listdir(tmp_path)) == [f"{LOCK_PREFIX}out"]


def test_a_lock_for_new_parent_folders_leaves_nothing_on_failure(tmp_path):
    with pytest.raises(RuntimeError):
        with staged_output(tmp_path / "a" / "b" / "out"):
            raise RuntimeError("mid-run")
    assert os.listdir(tmp_path) == []


def test_a_long_target_name_gets_a_lock_that_fits(tmp_path):
    write_run(tmp_path / ("a" * 250), "run")
    assert sorted(os.listdir(tmp_path)) == ["a" * 250]


# --------------------------------------------------------------------------- mount points
def test_a_mount_point_is_refused_at_start(tmp_path, monkeypatch, capsys):
    """Issue 25, 3 (simulated: os.path.ismount says yes). Before: the run went to the
    end, then failed in "case 0 (...)" with "Device or resource busy"."""
    mounted = tmp_path / "mnt"
    mounted.mkdir()
    (mounted / MARKER).write_text(json.dumps({"sensitube_output": 1, "files": []}))
    ismount = os.path.ismount
    monkeypatch.setattr(os.path, "ismount", lambda path: Path(path) == mounted or ismount(path))
    with pytest.raises(OutputFolderError, match="mount point"):
        check_output_folder(mounted)
    import sensitube.studies.validation as validation

    monkeypatch.setattr(validation, "validate_case", lambda *a, **k: pytest.fail("worked"))
    assert main(["validate", "--samples", "2", "--out", str(mounted), "--quiet"]) == 2
    error = one_line(capsys)
    assert "mount point" in error and str(mounted) in error and "case" not in error
    assert sorted(os.listdir(tmp_path)) == ["mnt"]


def can_bind_mount() -> bool:
    return sys.platform.startswith("linux") and os.geteuid() == 0 and shutil.which("mount")


@pytest.mark.skipif(not can_bind_mount(), reason="needs root and mount --bind (Linux)")
def test_a_real_bind_mount_is_refused_at_start(tmp_path, capsys):
    source, mounted = tmp_path / "source", tmp_path / "mnt"
    source.mkdir()
    mounted.mkdir()
    if subprocess.run(["mount", "--bind", str(source), str(mounted)],
                      capture_output=True).returncode != 0:
        pytest.skip("mount --bind is not allowed here")
    try:
        assert not os.path.ismount(mounted)  # same device: os.path.ismount cannot tell
        assert main(["validate", "--samples", "2", "--out", str(mounted), "--quiet"]) == 2
        assert "mount point" in one_line(capsys)
        assert os.listdir(mounted) == []
    finally:
        subprocess.run(["umount", str(mounted)], check=True)


def test_a_failed_final_move_keeps_the_results_and_the_earlier_output(tmp_path, monkeypatch):
    from sensitube.report import output

    target = tmp_path / "out"
    write_run(target, "first")
    replace = os.replace

    def busy(source, destination):  # the results cannot go where the earlier output was
        if Path(destination) == target and ".sensitube-scratch-" in str(source):
            raise OSError(errno.EBUSY, "Device or resource busy")
        return replace(source, destination)

    monkeypatch.setattr(os, "replace", busy)
    with pytest.raises(OutputFolderError, match="cannot move the results.*they are in") as raised:
        with staged_output(target) as folder:
            output.working_on("case 0")
            (folder / "summary.json").write_text("second")
    assert output.current_work() is None  # the error is not blamed on case 0
    kept = Path(str(raised.value).rsplit("they are in ", 1)[1])
    assert (kept / "summary.json").read_text() == "second"
    assert (target / "summary.json").read_text() == "first"
