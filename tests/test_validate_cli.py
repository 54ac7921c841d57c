"""`sensitube validate`: a reduced campaign end to end, and strict scenario files."""

import contextlib
import io
import json
import re

import numpy as np
import pytest

from sensitube.cli import main
from sensitube.robots.tilthex import model as tilthex

# Case 0 is the first default case (flyable); case 1 was a default case of the first
# release, whose nominal squared speeds go negative with the default gains. T = 3 s as
# in the paper, on a coarse grid; t = 0.8 s is where the x and y tubes pinch.
REDUCED = """
duration = 3.0
dt = 0.05
samples = 12
seed = 7
worst_case_times = [0.8, 3.0]

[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [2.0, 1.0, 2.0, 0.0, 0.0, 0.5]

[[case]]
start = [1.0, -1.0, 2.0, 0.05, 0.05, 0.3]
goal = [0.0, 1.5, 1.0, -0.08, 0.06, -0.5]

[uncertainty]
mass = 0.1
initial_position = 0.1
"""


def run_validate(folder, text, name="scenario.toml"):
    scenario = folder / name
    scenario.write_text(text)
    out = folder / f"out-{scenario.stem}"
    errors = io.StringIO()
    with contextlib.redirect_stderr(errors):
        assert main(["validate", "--scenario", str(scenario), "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "summary.json").read_text()), errors.getvalue()


@pytest.fixture(scope="module")
def reduced_run(tmp_path_factory):
    return run_validate(tmp_path_factory.mktemp("validate"), REDUCED)


def test_reduced_campaign_writes_summary_and_figures(reduced_run):
    out, summary, _ = reduced_run
    for i in range(2):
        assert (out / f"case{i}.png").stat().st_size > 10_000
        assert (out / f"case{i}_deviation.png").stat().st_size > 10_000
    assert summary["totals"]["samples"] == 24
    for case in summary["cases"]:
        assert case["samples"] == 12
        for key in ("inside", "worst_ratio", "worst_ratio_min", "sampled_worst_ratio"):
            assert set(case[key]) >= {"proposed", "without_initial_state", "legacy",
                                      "legacy_whole_state", "legacy_position_ellipsoid"}
        # The first-order tube holds the uniform samples, and every linear worst case
        # lands near its boundary (the tube is accurate to first order, not just
        # conservative): the second-order remainder is a few per cent at 10 % bounds.
        assert case["inside"]["proposed"] == 12
        assert 0.9 < case["worst_ratio_min"]["proposed"] <= case["worst_ratio"]["proposed"] < 1.15
        assert case["sampled_worst_ratio"]["proposed"] <= 1.0
        # Fig. 2b and 2c: the tube without Ψ and the legacy radius underestimate. The
        # perturbation that just reaches the proposed tube leaves them clearly.
        assert case["inside"]["without_initial_state"] < 12
        assert case["worst_ratio"]["without_initial_state"] > 1.1
        assert case["worst_ratio"]["legacy"] > 1.2 * case["worst_ratio"]["proposed"]
        assert case["worst_ratio"]["legacy_whole_state"] > case["worst_ratio"]["legacy"]
    assert summary["scenario"]["samples"] == 12 and summary["seed"] == 7
    assert summary["sensitube_version"]
    assert summary["robot"] == "tilthex" and summary["input_limits_unit"] == "rad^2/s^2"


def test_the_default_controller_is_recorded(reduced_run):
    _, summary, _ = reduced_run
    controller = summary["controller"]
    assert (controller["position_pole"], controller["attitude_pole"]) == (2.0, 6.0)
    # The triple real pole -2 rad/s: s^3 + K_D s^2 + K_P s + K_I = (s + 2)^3.
    assert controller["gains"]["position_p"] == 12.0 and controller["gains"]["position_d"] == 6.0
    assert controller["gains"]["position_i"] == 8.0 and controller["gains"]["attitude_p"] == 108.0


def test_inputs_are_reported_against_the_limits_with_one_warning(reduced_run):
    _, summary, errors = reduced_run
    model = tilthex.NOMINAL_MODEL
    assert summary["input_limits"] == [model.speed_min**2, model.speed_max**2]
    flyable, unflyable = summary["cases"]
    assert flyable["nominal_inputs_within_limits"] is True
    assert 1e4 <= flyable["nominal_input_min"] < flyable["nominal_input_max"] <= 3.6e5
    assert unflyable["nominal_inputs_within_limits"] is False
    assert unflyable["nominal_input_min"] < 1e4
    for case in (flyable, unflyable):
        assert case["input_minus_tube_min"] < case["nominal_input_min"]
        assert case["input_plus_tube_max"] > case["nominal_input_max"]
    warnings = [line for line in errors.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "case 1" in warnings[0], errors


def test_position_tube_median_is_that_of_the_proposed_tube(reduced_run):
    from sensitube.robots.tilthex.reference import rest_to_rest

    _, summary, _ = reduced_run
    case = summary["cases"][0]
    system = tilthex.make_system()
    nominal = system.propagate(tilthex.hover_state(case["start"][:3]), tilthex.nominal_parameters(),
                               rest_to_rest(case["start"], case["goal"], 3.0), 0.05, 60)
    tubes = tilthex.physical_uncertainty(mass=0.1, initial_position=0.1).state_tubes(nominal)
    expected = np.median(tubes[nominal.t >= 0.5 - 1e-12, :3])
    assert case["position_tube_median_m"] == pytest.approx(expected, rel=1e-12)


def test_a_stiffer_controller_from_the_scenario_shrinks_the_tubes(reduced_run, tmp_path):
    _, default, _ = reduced_run
    stiff = REDUCED.replace("samples = 12", "samples = 2") + "[controller]\nposition_pole = 4.0\n"
    _, summary, _ = run_validate(tmp_path, stiff)
    assert summary["controller"]["position_pole"] == 4.0
    assert summary["controller"]["gains"]["position_p"] == 48.0
    for fast, slow in zip(summary["cases"], default["cases"]):
        assert fast["position_tube_median_m"] < 0.7 * slow["position_tube_median_m"]


def test_default_cases_are_flyable():
    from sensitube.cli.validate import DEFAULT_CASES
    from sensitube.robots.tilthex.reference import rest_to_rest

    system = tilthex.make_system()
    lower, upper = tilthex.input_bounds()
    for case in DEFAULT_CASES:
        run = system.simulate(tilthex.hover_state(case["start"][:3], case["start"][3:]),
                              tilthex.nominal_parameters(),
                              rest_to_rest(case["start"], case["goal"], 3.0), 0.01, 300)
        assert np.all(run.u >= lower) and np.all(run.u <= upper), case


def test_a_long_horizon_with_vanishing_tubes_finishes_with_null_ratios(tmp_path):
    # Issue 14: with stiff gains, after 30 s the whole-state legacy radius is exactly 0
    # at the only worst-case time; the ratio is then undefined, not NaN.
    text = """
duration = 30.0
dt = 0.02
samples = 2
worst_case_times = [30.0]
[controller]
position_pole = 8.0
attitude_pole = 12.0
[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [1.0, 0.5, 1.5, 0.0, 0.0, 0.3]
"""
    _, summary, _ = run_validate(tmp_path, text)
    (case,) = summary["cases"]
    # second_order is null at tube_order 1 because it is not computed (not a 0 radius)
    assert summary["tube_order"] == 1 and case["worst_ratio"]["second_order"] is None
    undefined = [kind for kind, value in case["worst_ratio"].items()
                 if value is None and kind != "second_order"]
    assert "legacy_whole_state" in undefined
    for kind in undefined:
        assert "radius is 0" in case["undefined_ratio_reasons"][f"worst_ratio.{kind}"]
    assert case["worst_ratio"]["proposed"] == pytest.approx(1.0, abs=0.1)


def test_same_seed_gives_identical_results(reduced_run, tmp_path):
    _, summary, _ = reduced_run
    _, repeat, _ = run_validate(tmp_path, REDUCED, name="again.toml")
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
        ("[controller]\nposition_pole = 0.0\n", "key 'controller.position_pole': must be > 0"),
        ("[controller]\nattitude_pole = nan\n", "key 'controller.attitude_pole': expected a finite"),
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
