"""`sensitube validate --set/--adversarial` and the per-batch reduction of the campaign
(issue 12 items 2 and 4, issue 14 item 14)."""

from __future__ import annotations

import contextlib
import io
import json
from dataclasses import replace

import numpy as np
import pytest

from sensitube.cli import main
from sensitube.core.campaign import Perturbations, sample_deviations, simulate_batches
from sensitube.robots.tilthex import model as tilthex
from sensitube.robots.tilthex.reference import rest_to_rest
from sensitube.studies.validation import set_tubes, validate_case

START, GOAL = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.0, 0.5, 1.5, 0.0, 0.0, 0.5]
DT, N_STEPS, TIMES = 0.05, 30, np.array([0.8, 1.5])


@pytest.fixture(scope="module")
def case():
    system = tilthex.make_system()
    reference = rest_to_rest(START, GOAL, N_STEPS * DT)
    return (system, tilthex.nominal_parameters(), tilthex.hover_state(START[:3], START[3:]),
            reference)


def run_case(case, uncertainty, samples=30, batch_size=7, **options):
    system, p, q0, reference = case
    return validate_case(system, p, q0, reference, uncertainty, samples=samples,
                         rng=np.random.default_rng(11), dt=DT, n_steps=N_STEPS,
                         worst_case_times=TIMES, input_limits=tilthex.input_bounds(),
                         batch_size=batch_size, **options)


def test_the_reduced_campaign_equals_the_materialised_one(case):
    """Counts, ratios and input extremes reduced over batches of 7 runs equal those of
    every run held at once (simulate_batches), computed here directly."""
    system, p, q0, reference = case
    uncertainty = replace(tilthex.physical_uncertainty(), set="box")
    result = run_case(case, uncertainty)
    summary = result.summary
    assert summary["set"] == "box"

    d_p, d_q0 = sample_deviations(uncertainty, np.random.default_rng(11), 30)
    q, u = simulate_batches(system, Perturbations.around(q0, p, d_q0, d_p), reference, DT, N_STEPS)
    nominal = system.propagate(q0, p, reference, DT, N_STEPS)
    deviation = np.abs(q[:, :, :3] - nominal.q[:, :3])
    for kind, tubes in set_tubes(nominal, uncertainty).items():
        for tube, radius in tubes.items():
            within = deviation <= radius * (1 + 1e-9) + 1e-12
            got = summary["by_set"][kind]
            assert got["inside"][tube] == int(np.all(within, axis=(1, 2)).sum())
            assert got["inside_fraction_of_points"][tube] == within.mean()
            positive = np.broadcast_to(radius > 1e-12, deviation.shape)
            ratio = np.max(deviation[positive] / np.broadcast_to(radius, deviation.shape)[positive])
            assert got["sampled_worst_ratio"][tube] == ratio
    # the ellipsoid's keys are the proposed/without-Psi tubes of the TUBE_KINDS
    for tube in ("proposed", "without_initial_state"):
        assert summary["inside"][tube] == summary["by_set"]["ellipsoid"]["inside"][tube]
        assert summary["worst_ratio"][tube] == pytest.approx(
            summary["by_set"]["ellipsoid"]["worst_ratio"][tube], rel=1e-12)
    lower, upper = tilthex.input_bounds()
    assert summary["sampled_input_min"] == u.min() and summary["sampled_input_max"] == u.max()
    assert summary["sampled_runs_within_input_limits"] == int(
        np.all((u >= lower) & (u <= upper), axis=(1, 2)).sum())
    # the figures' runs are the campaign's runs
    np.testing.assert_array_equal(result.samples_q, q[result.kept_runs][:, :, :3])


def test_the_batch_size_changes_nothing_and_only_the_figure_runs_are_kept(case):
    uncertainty = tilthex.physical_uncertainty()
    small = run_case(case, uncertainty, samples=130, batch_size=9)
    whole = run_case(case, uncertainty, samples=130, batch_size=500)
    assert json.dumps(small.summary, sort_keys=True) == json.dumps(whole.summary, sort_keys=True)
    np.testing.assert_array_equal(small.worst_q, whole.worst_q)
    np.testing.assert_array_equal(small.kept_runs, whole.kept_runs)
    assert len(small.kept_runs) < 130  # with 130 runs, some are not drawn and not kept
    for kind in small.figure_kinds:  # every run a figure draws is kept
        for side in (small.inside_runs[kind], ~small.inside_runs[kind]):
            assert set(np.flatnonzero(side)[:120]) <= set(small.kept_runs.tolist())


def test_box_samples_are_covered_by_the_box_tube_at_least_as_often_as_by_the_ellipsoid(case):
    """The box contains the ellipsoid and the superquadric of the same semi-axes, so its
    radius is pointwise the largest and its inside counts can only be larger; samples lie
    in the box and some (its corners) outside the ellipsoid."""
    uncertainty = replace(tilthex.physical_uncertainty(), set="box")
    d_p, d_q0 = sample_deviations(uncertainty, np.random.default_rng(3), 200)
    sigma = np.hstack([d_p, d_q0])[:, uncertainty.semi_axes > 0] / uncertainty.semi_axes[
        uncertainty.semi_axes > 0]
    assert np.all(np.abs(sigma) <= 1) and np.mean(np.sum(sigma**2, axis=1) > 1) > 0.9
    result = run_case(case, uncertainty)
    by_set = result.summary["by_set"]
    kind, radius, inside = result.set_tube  # the figures' fourth column
    assert kind == "box" and int(inside.sum()) == by_set["box"]["inside"]["proposed"]
    assert run_case(case, tilthex.physical_uncertainty(), samples=3).set_tube is None
    for tube in ("proposed", "without_initial_state"):
        counts = [by_set[kind]["inside"][tube] for kind in ("ellipsoid", "superquadric", "box")]
        assert counts == sorted(counts)
    assert by_set["box"]["inside"]["proposed"] > by_set["ellipsoid"]["inside"]["proposed"]


def test_adversarial_check_starts_at_the_campaigns_linear_worst_case(case):
    uncertainty = replace(tilthex.physical_uncertainty(), set="superquadric", p=6.0)
    summary = run_case(case, uncertainty, samples=4, adversarial=True).summary
    adversarial = summary["adversarial"]
    assert adversarial["set"] == "superquadric" and adversarial["points"] == 2 * 6
    assert adversarial["seconds"] > 0 and adversarial["evaluations"] >= adversarial["points"]
    for kind, found in adversarial["by_set"].items():
        # the linear worst cases, propagated on the controller-held loop, are the
        # campaign's simulated ones; the ascent only climbs from there
        assert found["linear_worst_ratio"] == pytest.approx(
            summary["by_set"][kind]["worst_ratio"]["proposed"], rel=1e-7)
        assert found["nonlinear_worst_ratio"] >= found["linear_worst_ratio"] - 1e-12
        assert found["inflation_factor"] == max(1.0, found["nonlinear_worst_ratio"])
    lower, upper = tilthex.input_bounds()
    within = (adversarial["adversarial_input_min"] >= lower.min()
              and adversarial["adversarial_input_max"] <= upper.max())
    if adversarial["adversarial_inputs_within_limits"]:
        assert within
    else:
        assert adversarial["adversarial_runs_within_input_limits"] < adversarial["points"]


SCENARIO = """
duration = 1.5
dt = 0.05
samples = 3
worst_case_times = [1.5]

[[case]]
start = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
goal = [1.0, 0.5, 1.5, 0.0, 0.0, 0.5]
"""


def cli(tmp_path, text, *flags):
    scenario = tmp_path / "s.toml"
    scenario.write_text(text)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["validate", "--scenario", str(scenario), "--out", str(tmp_path / "out"),
                     "--json", *flags])
    return code, out.getvalue(), err.getvalue()


def test_cli_reports_the_set_and_by_set(tmp_path):
    code, out, _ = cli(tmp_path, SCENARIO + '\n[uncertainty]\nset = "superquadric"\np = 3.0\n')
    assert code == 0
    summary = json.loads(out)
    assert summary["set"] == "superquadric" and summary["p"] == 3.0
    assert set(summary["cases"][0]["by_set"]) == {"ellipsoid", "box", "superquadric"}
    assert set(summary["totals"]["by_set"]) == {"ellipsoid", "box", "superquadric"}
    code, out, _ = cli(tmp_path, SCENARIO, "--set", "box")
    assert code == 0 and json.loads(out)["set"] == "box"


@pytest.mark.parametrize("text, flags, message", [
    (SCENARIO, ("--set", "cube"), "--set: expected one of ellipsoid, box, superquadric"),
    (SCENARIO + '\n[uncertainty]\nset = "cube"\n', (), "'uncertainty.set'"),
    (SCENARIO + '\n[uncertainty]\nset = "superquadric"\np = 1.5\n', (), "'uncertainty.p'"),
])
def test_bad_sets_are_one_line_errors_and_write_nothing(tmp_path, text, flags, message):
    code, out, err = cli(tmp_path, text, *flags)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err
    assert not (tmp_path / "out").exists()


def test_long_runs_are_drawn_decimated_with_every_extreme_kept():
    from sensitube.report.validation import _decimated

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 200.0, 20_001)
    runs = np.cumsum(rng.normal(size=(5, t.size)), axis=1)
    runs[2, 12_345] = 1e3  # a one-sample excursion
    lines = _decimated(t, runs, points=4000)
    assert lines.shape[0] == 5 and lines.shape[1] <= 4001
    np.testing.assert_array_equal(lines[:, :, 1].max(axis=1), runs.max(axis=1))
    np.testing.assert_array_equal(lines[:, :, 1].min(axis=1), runs.min(axis=1))
    assert np.all(np.diff(lines[:, :, 0], axis=1) > 0)  # in time order
    np.testing.assert_array_equal(lines[:, -1], np.stack([np.full(5, 200.0), runs[:, -1]], -1))
    short = _decimated(t[:300], runs[:, :300])
    np.testing.assert_array_equal(short[:, :, 1], runs[:, :300])
