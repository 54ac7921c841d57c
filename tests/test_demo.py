"""`sensitube demo --quick` end to end: every study, the report page, in a real browser."""

import json
import re

import pytest

from browser import render
from report_page import NUMBER, assert_shows, read_page
from sensitube.cli import main
from sensitube.cli import demo


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory, monkeypatch_module):
    # Smaller than --quick for the suite: the studies' own tests cover their sizes.
    monkeypatch_module.setitem(demo.QUICK, "validate", {"samples": 8, "worst_case_times": [1.0]})
    monkeypatch_module.setitem(demo.QUICK, "plan", {"samples": 10})
    out = tmp_path_factory.mktemp("demo") / "report"
    assert main(["demo", "--quick", "--quiet", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch


def test_demo_writes_every_study_and_a_summary(demo_run):
    for study in ("validate", "residual", "plan"):
        assert (demo_run / study / "summary.json").exists()
    summary = json.loads((demo_run / "summary.json").read_text())
    assert summary["quick"] is True and summary["sensitube_version"]
    assert summary["validate"]["totals"]["samples"] == 3 * 8
    assert set(summary["plan"]) == {"robust", "nominal"}
    assert len(summary["residual"]["residual_bounds"]) == 6


def test_demo_report_renders_without_errors(demo_run):
    page = demo_run / "index.html"
    state = render(page, screenshot=demo_run.parent / "report.png")
    assert state.get("ready") == "1", state
    assert state["errors"] == ""
    pngs = sum(1 for _ in demo_run.rglob("*.png"))
    assert int(state["figures"]) == pngs and pngs >= 8
    assert state["plots"] == "1"


def test_demo_plans_with_the_bounds_its_residual_study_identified(demo_run):
    residual = json.loads((demo_run / "residual" / "summary.json").read_text())
    plan = json.loads((demo_run / "plan" / "summary.json").read_text())
    assert plan["uncertainty"]["residual_wrench"] == residual["residual_bounds"]


def test_demo_headline_names_every_study(demo_run, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")  # one line per row: rich wraps at the console width
    summary = json.loads((demo_run / "summary.json").read_text())
    demo.print_headline(summary)
    text = capsys.readouterr().err
    inside = summary["validate"]["totals"]["inside"]["proposed"]
    assert "validate (Fig. 2)" in text and f"{inside}/24 runs inside" in text
    assert "residual (Fig. 3)" in text and "plan (Fig. 5)" in text
    robust = summary["plan"]["robust"]["mc"]
    assert f"violations {robust['violations']}/{robust['samples']}" in text


def test_demo_report_quotes_the_summaries(demo_run):
    """Every number in the page's tables and sentences is the one in the studies'
    summary.json (read back without a browser, to the digits shown)."""
    studies = {name: json.loads((demo_run / name / "summary.json").read_text())
               for name in ("validate", "residual", "plan")}
    top = json.loads((demo_run / "summary.json").read_text())
    overview, validation, residual, plan = read_page(demo_run / "index.html")

    # overview: wall time per study
    assert [row[0] for row in overview.rows] == ["validate", "residual", "plan"]
    for name, seconds in overview.rows:
        assert_shows(seconds, sum(studies[name]["timing_s"].values()))

    # validation: one row per (case, tube kind), the figure kinds of Fig. 2a-c for each case
    v = studies["validate"]
    shown = set()
    for case, kind, inside, worst, sampled in validation.rows:
        entry, kind = v["cases"][int(case)], kind.removesuffix(" (diagnostic)")
        shown.add((int(case), kind))
        assert inside == f"{entry['inside'][kind]}/{entry['samples']}"
        for text, value in ((worst, entry["worst_ratio"][kind]),
                            (sampled, entry["sampled_worst_ratio"][kind])):
            if value is None:
                assert text == "n/a"
            else:
                assert_shows(text, value)
    assert {(i, k) for i in range(len(v["cases"]))
            for k in ("proposed", "without_initial_state", "legacy")} <= shown
    assert len(shown) == len(validation.rows)  # no row twice
    text = " ".join(validation.paragraphs)
    totals = top["validate"]["totals"]
    assert totals == v["totals"]
    assert f"In total {totals['inside']['proposed']} of {totals['samples']} runs" in text
    poles = re.search(rf"triple poles at ({NUMBER}) rad/s \(position\) and ({NUMBER}) rad/s",
                      text)
    assert float(poles[1]) == v["controller"]["position_pole"]
    assert float(poles[2]) == v["controller"]["attitude_pole"]
    lower, upper = re.search(rf"limits ({NUMBER}) to ({NUMBER})\)", text).groups()
    assert_shows(lower, v["input_limits"][0])
    assert_shows(upper, v["input_limits"][1])
    quoted = re.findall(rf"case (\d+): median tube ({NUMBER}) cm, nominal inputs ({NUMBER}) "
                        rf"to ({NUMBER})", text)
    assert len(quoted) == len(v["cases"])
    for case, median_cm, low, high in quoted:
        entry = v["cases"][int(case)]
        assert abs(float(median_cm) - 100 * entry["position_tube_median_m"]) <= 0.005 + 1e-12
        assert_shows(low, entry["nominal_input_min"])
        assert_shows(high, entry["nominal_input_max"])

    # residual: one row per flight, in order
    r = studies["residual"]
    assert top["residual"]["residual_bounds"] == r["residual_bounds"]
    assert len(residual.rows) == len(r["flights"])
    for row, flight in zip(residual.rows, r["flights"]):
        offset, with_w, worst, without_w, signal, deviation = row
        assert int(offset) == round(1000 * flight["mass_offset_kg"])
        assert with_w == str(flight["inside_with_residual"])
        assert without_w == str(flight["inside_without_residual"])
        assert signal == str(flight["inside_with_time_varying_residual"])
        assert_shows(worst, flight["worst_ratio_with_residual"])
        assert_shows(deviation, 1000 * max(flight["max_abs_deviation_m"]))
    quoted = dict(re.findall(rf"(W_\w+) \[[^\]]+\] = ({NUMBER})", residual.paragraphs[0]))
    assert list(quoted) == r["residual_bound_names"]
    for name, bound in zip(r["residual_bound_names"], r["residual_bounds"]):
        assert_shows(quoted[name], bound)

    # planning: the robust and the nominal plan
    p = studies["plan"]
    assert [row[0] for row in plan.rows] == ["robust", "nominal"]
    for row in plan.rows:
        entry = p[row[0]]
        assert top["plan"][row[0]]["mc"] == entry["mc"]
        (_, converged, setup, solve, iterations, cost, clearance, tube, margin, violations,
         truth) = row
        assert converged == str(entry["converged"]) and int(iterations) == entry["iterations"]
        assert_shows(setup, entry["setup_s"])
        assert_shows(solve, entry["solve_time_s"])
        assert_shows(cost, entry["cost"], digits=5)
        assert_shows(clearance, entry["clearance_m"])
        assert_shows(tube, entry["tube_radius_at_closest_m"])
        assert_shows(margin, entry["min_margin_m"])
        assert violations == f"{entry['mc']['violations']}/{entry['mc']['samples']}"
        mc_truth = entry.get("mc_truth")
        assert truth == (f"{mc_truth['violations']}/{mc_truth['samples']}" if mc_truth
                         else "not run")
    obstacle = p["problem"]["obstacle"]
    assert (f"sphere at {obstacle['centre']} m of radius {obstacle['radius_m']} m"
            in plan.paragraphs[1])
    assert f"r_props = {p['problem']['propeller_radius_m']} m" in plan.paragraphs[1]
    # the figures embedded are the study folders' PNGs, byte for byte
    for section, folder in ((validation, "validate"), (residual, "residual"), (plan, "plan")):
        files = {path.read_bytes() for path in (demo_run / folder).glob("*.png")}
        assert section.images and set(section.images) <= files
