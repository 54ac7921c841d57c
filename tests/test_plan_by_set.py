"""The robust plan by uncertainty set (issue 12 item 3): the planner's set radius and
`sensitube plan` with ``by_set = true`` on a reduced problem."""

from __future__ import annotations

import contextlib
import io
import json
import re
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from sensitube.cli import main
from sensitube.core.sets import Superquadric
from sensitube.planning.problem import smooth_tube_radius
from sensitube.planning.set_radius import kept_set_radius_casadi
from sensitube.robots.tilthex import model as tilthex


def test_the_planner_radius_of_each_set_on_the_kept_columns():
    uncertainty = tilthex.uncertainty(mass=0.1, initial_position=0.02,
                                      residual_wrench=[1.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    columns = np.flatnonzero(uncertainty.semi_axes > 0)
    G = np.random.default_rng(4).normal(size=(6, columns.size))
    full = np.zeros((6, uncertainty.semi_axes.size))
    full[:, columns] = G
    epsilon = 1e-6
    ellipsoid = np.array(kept_set_radius_casadi(uncertainty, columns, ca.DM(G), epsilon)).ravel()
    np.testing.assert_allclose(ellipsoid, np.array(smooth_tube_radius(
        ca.DM(G), uncertainty.semi_axes[columns] ** 2, epsilon)).ravel(), rtol=1e-14)
    for kind in ("box", "superquadric"):
        of_set = replace(uncertainty, set=kind, p=5.0)
        smooth = np.array(kept_set_radius_casadi(of_set, columns, ca.DM(G), epsilon)).ravel()
        exact = of_set.tube_set.radius(full)  # the set over all 46 columns
        assert np.all(smooth >= exact - 1e-12) and np.all(smooth <= exact + epsilon + 1e-12)
        assert np.all(exact > ellipsoid)  # both contain the ellipsoid
    assert isinstance(replace(uncertainty, set="superquadric").tube_set, Superquadric)
    with pytest.raises(ValueError, match="columns must hold every column"):
        kept_set_radius_casadi(uncertainty, columns[1:], ca.DM(G[:, 1:]), epsilon)


@pytest.mark.slow
def test_plan_by_set_solves_the_superquadric_and_the_bounded_signal_plans(tmp_path):
    text = Path(__file__).with_name("test_planning.py").read_text()
    scenario = re.search(r'SCENARIO = """(.*?)"""', text, re.S).group(1)
    # W_residual bounds of 0.3 N / 0.03 N m: with the 1 N of test_planning the signal
    # tube's inputs leave the limits and the bounded-signal plan has no feasible point
    scenario = scenario.replace("samples = 40", "samples = 10").replace(
        "residual_wrench = [1.0, 1.0, 1.0, 0.1, 0.1, 0.1]",
        "residual_wrench = [0.3, 0.3, 0.3, 0.03, 0.03, 0.03]")
    assert "0.03, 0.03, 0.03]" in scenario
    (tmp_path / "s.toml").write_text("by_set = true\n" + scenario)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert main(["plan", "--scenario", str(tmp_path / "s.toml"), "--out",
                     str(tmp_path / "o"), "--json"]) == 0
    summary = json.loads(out.getvalue())
    by_set = summary["by_set"]
    ellipsoid, superquadric = by_set["ellipsoid"], by_set["superquadric"]
    assert ellipsoid["cost"] == summary["robust"]["cost"]
    assert superquadric["converged"] and superquadric["p"] == 4.0
    # each plan keeps its own tube clear (the fine-grid repair's tolerance)
    assert superquadric["min_margin_m"] >= -1e-6 and ellipsoid["min_margin_m"] >= -1e-6
    # the superquadric contains the ellipsoid: wider tubes, a plan further away
    assert superquadric["max_distance_tube_m"] > ellipsoid["max_distance_tube_m"]
    assert superquadric["clearance_m"] > ellipsoid["clearance_m"]
    for entry in (ellipsoid, superquadric):
        assert entry["mc"]["samples"] == 10
    # the residual as a signal: never below the constant tube (constant signals are
    # admissible, and sqrt(a^2 + b^2) <= a + b), so the ellipsoid plan's margin shrinks
    signal = by_set["bounded_signal_residual"]
    assert signal["ellipsoid_plan"]["max_distance_tube_m"] >= ellipsoid["max_distance_tube_m"]
    assert signal["ellipsoid_plan"]["min_margin_m"] <= ellipsoid["min_margin_m"] + 1e-12
    # the plan solved with the signal tube keeps that tube clear, further away than the
    # ellipsoid plan, where the ellipsoid plan does not hold it
    assert signal["solved"] and signal["converged"]
    assert signal["min_margin_m"] >= -1e-6 > signal["ellipsoid_plan"]["min_margin_m"]
    assert signal["clearance_m"] > ellipsoid["clearance_m"]
    assert signal["max_distance_tube_m"] > ellipsoid["max_distance_tube_m"]
