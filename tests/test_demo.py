"""`sensitube demo --quick` end to end: every study, the report page, in a real browser."""

import json

import pytest

from browser import render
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
