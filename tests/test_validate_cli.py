"""`sensitube validate`: a reduced campaign end to end, and strict scenario files."""

import json
import re

import pytest

from sensitube.cli import main

REDUCED = """
duration = 1.0
dt = 0.02
samples = 12
seed = 7
worst_case_times = [0.5, 1.0]

[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [1.0, 0.5, 1.5, 0.0, 0.0, 0.3]

[uncertainty]
mass = 0.1
initial_position = 0.1
"""


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("validate")
    scenario = folder / "reduced.toml"
    scenario.write_text(REDUCED)
    out = folder / "out"
    assert main(["validate", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_reduced_campaign_writes_summary_and_figures(reduced_run):
    out, summary = reduced_run
    assert (out / "case0.png").stat().st_size > 10_000
    (case,) = summary["cases"]
    assert case["samples"] == 12 and summary["totals"]["samples"] == 12
    for key in ("inside", "worst_ratio", "sampled_worst_ratio"):
        assert set(case[key]) >= {"proposed", "without_initial_state", "legacy"}
    # The first-order tube holds the uniform samples, and its linear worst case lands
    # near the boundary (the tube is accurate to first order, not just conservative).
    assert case["inside"]["proposed"] == 12
    assert 0.8 < case["worst_ratio"]["proposed"] < 1.25
    assert case["sampled_worst_ratio"]["proposed"] <= 1.0
    # The smaller tubes cover no more runs than the proposed one.
    assert case["inside"]["legacy"] <= case["inside"]["proposed"]
    assert case["inside"]["without_initial_state"] <= case["inside"]["proposed"]
    assert summary["scenario"]["samples"] == 12 and summary["seed"] == 7
    assert summary["sensitube_version"]


def test_same_seed_gives_identical_results(reduced_run, tmp_path):
    out, summary = reduced_run
    again = tmp_path / "again"
    scenario = tmp_path / "s.toml"
    scenario.write_text(REDUCED)
    assert main(["validate", "--scenario", str(scenario), "--out", str(again), "--quiet"]) == 0
    repeat = json.loads((again / "summary.json").read_text())
    assert repeat["cases"] == summary["cases"]


@pytest.mark.parametrize(
    "text, message",
    [
        ("samples = 10\ncolour = 'red'\n", "unknown key 'colour'"),
        ("samples = 'many'\n", "key 'samples': expected a number"),
        ("dt = nan\n", "key 'dt': expected a finite number"),
        ("dt = -0.01\n", "key 'dt': must be > 0"),
        ("case = []\n", "key 'case': the list is empty"),
        ("[[case]]\nstart = [0, 0, 1]\ngoal = [1, 1, 1, 0, 0, 0]\n", r"key 'case\[0\].start': expected 6 numbers"),
        ("[uncertainty]\nmass = -0.1\n", "key 'uncertainty.mass': must be >= 0"),
        ("[uncertainty]\nfoo = 1\n", "unknown key 'uncertainty.foo'"),
        ("samples = [\n", "not valid TOML"),
    ],
)
def test_bad_scenarios_are_one_line_errors_and_write_nothing(tmp_path, capsys, text, message):
    scenario = tmp_path / "bad.toml"
    scenario.write_text(text)
    out = tmp_path / "out"
    assert main(["validate", "--scenario", str(scenario), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "Traceback" not in error
    assert str(scenario) in error
    assert re.search(message, error), error
    assert not out.exists() and list(tmp_path.iterdir()) == [scenario]


def test_missing_scenario_file(tmp_path, capsys):
    assert main(["validate", "--scenario", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "scenario file not found" in capsys.readouterr().err
