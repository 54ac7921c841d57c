"""`staged_output` and `--out`: never a user's files, never half a result, no litter."""

import json
import os
import stat
import subprocess
import sys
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
