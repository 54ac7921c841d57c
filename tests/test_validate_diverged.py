"""Runs that diverge in a validate campaign are counted and named, not the end of it
(issue 25, item 6).

An uncertainty set that makes the closed loop unstable in part of it (the generic URDF
preset's friction bound on a double pendulum) gave a "tube ratio" of 278, or a
DivergenceError that ended the whole campaign. Now each case counts the runs that
diverge (``diverged``, ``diverged_runs``, ``diverged_worst_cases``, ``set_too_large``
in summary.json) and one warning line says the set is too large for the tube to mean
anything."""

import json

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.core.campaign import Perturbations, reduce_batches
from sensitube.report.output import to_jsonable
from sensitube.report.validation import plot_case
from sensitube.studies.validation import validate_case

DT, STEPS = 0.05, 300
#: q' = p q + u, u = -2 (q - r): stable for p < 2; RK4 overflows for p above about 40.
BOUND = 60.0


def unstable_in_part():
    system = st.ClosedLoopSystem(lambda q, u, p: p[0] * q + u,
                                 lambda q, xi, r, p: -2.0 * (q - r[:3]),
                                 n_q=3, n_u=3, n_p=1, n_r=3, compile=False)
    return system, st.Uncertainty(parameter_bounds=[BOUND], initial_state_bounds=[0.0, 0.0, 0.0])


def reference(t):
    return ca.vertcat(0.0, 0.0, 0.0)


def test_runs_that_diverge_are_counted_named_and_said_in_one_line(capsys, tmp_path):
    system, uncertainty = unstable_in_part()
    result = validate_case(system, np.array([0.0]), np.array([0.1, -0.1, 0.05]), reference,
                           uncertainty, samples=40, rng=np.random.default_rng(3), dt=DT,
                           n_steps=STEPS, worst_case_times=np.array([1.0]), batch_size=16)
    summary = result.summary
    # the runs whose p the RK4 steps cannot carry over 15 s diverge, the others do not
    ids = summary["diverged_runs"]
    assert 0 < summary["diverged"] < 40 and ids == sorted(ids) and len(ids) == summary["diverged"]
    assert summary["set_too_large"] is True
    for kind, inside in result.inside_runs.items():
        assert not inside[ids].any()  # a diverged run is inside no tube
    json.dumps(to_jsonable(summary), allow_nan=False)  # no NaN, no infinity
    assert all(r not in ids for r in result.kept_runs)  # nor drawn
    lines = [line for line in capsys.readouterr().err.splitlines() if "diverged" in line]
    assert len(lines) == 1, lines
    assert f"{summary['diverged']} of 40 runs diverged" in lines[0]
    assert f"runs {ids[0]}" in lines[0] and "too large" in lines[0]
    plot_case(result, tmp_path / "case.png")


def test_a_stable_set_diverges_nowhere(capsys):
    system, _ = unstable_in_part()
    result = validate_case(system, np.array([0.0]), np.array([0.1, -0.1, 0.05]), reference,
                           st.Uncertainty(parameter_bounds=[1.0], initial_state_bounds=[0.0, 0.0, 0.0]), samples=8,
                           rng=np.random.default_rng(3), dt=DT, n_steps=STEPS,
                           worst_case_times=np.array([1.0]))
    assert result.summary["diverged"] == 0 and result.summary["set_too_large"] is False
    assert result.summary["diverged_runs"] == [] and result.summary["diverged_worst_cases"] == 0
    assert "diverged" not in capsys.readouterr().err


def test_reduce_batches_raises_by_default_and_hands_nan_rows_on_request():
    system, _ = unstable_in_part()
    p = np.array([[0.0], [80.0], [1.0], [90.0]])
    runs = Perturbations.around(np.array([0.1, 0.1, 0.1]), np.array([0.0]), np.zeros((4, 3)),
                                p)
    with pytest.raises(st.DivergenceError) as caught:
        reduce_batches(system, runs, reference, DT, STEPS, lambda *a: None, batch_size=4)
    assert caught.value.sample in (1, 3)  # the earliest non-finite step names its run
    seen = {}

    def keep(start, q, u):
        for r in range(len(q)):
            seen[start + r] = (np.isfinite(q[r]).all(), np.isfinite(u[r]).all())

    reduce_batches(system, runs, reference, DT, STEPS, keep, batch_size=3, diverged="nan")
    assert seen == {0: (True, True), 1: (False, False), 2: (True, True), 3: (False, False)}
    with pytest.raises(ValueError, match="diverged"):
        reduce_batches(system, runs, reference, DT, STEPS, keep, diverged="skip")
