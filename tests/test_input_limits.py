"""input_limit_report: the figures and the warning for inputs against actuator limits."""

import numpy as np
import pytest

from sensitube.studies.input_limits import input_limit_report


def test_inside_limits_reports_extremes_and_no_warning():
    t = np.linspace(0.0, 1.0, 11)
    u = np.column_stack([2.0 + np.sin(t), 3.0 - t])
    lines = []
    report = input_limit_report("case 0", t, u, 1.0, 5.0, tube=np.full_like(u, 0.5), warn=lines.append)
    assert lines == []
    assert report["nominal_inputs_within_limits"] is True
    assert report["nominal_input_min"] == pytest.approx(2.0)
    assert report["nominal_input_max"] == pytest.approx(3.0)
    assert report["input_plus_tube_max"] == pytest.approx(3.5)
    assert report["input_minus_tube_min"] == pytest.approx(1.5)
    assert report["input_tubes_within_limits"] is True


def test_first_violation_is_named_once():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    u = np.array([[2.0, 2.0], [2.0, 0.5], [2.0, -1.0], [6.0, 2.0]])
    lines = []
    report = input_limit_report("case 2", t, u, 1.0, 5.0, tube=np.zeros_like(u), warn=lines.append)
    assert report["nominal_inputs_within_limits"] is False
    assert report["input_tubes_within_limits"] is False
    assert len(lines) == 1
    assert "case 2" in lines[0] and "input 2" in lines[0] and "t = 0.100 s" in lines[0]


def test_tube_that_leaves_the_limits_is_flagged_while_nominal_is_inside():
    t = np.array([0.0, 1.0])
    u = np.array([[2.0], [4.0]])
    report = input_limit_report("c", t, u, 1.0, 5.0, tube=np.array([[0.1], [1.5]]), warn=lambda m: None)
    assert report["nominal_inputs_within_limits"] is True
    assert report["input_tubes_within_limits"] is False
    assert report["input_plus_tube_max"] == pytest.approx(5.5)


def test_shape_mismatch_names_the_argument():
    with pytest.raises(ValueError, match="tube"):
        input_limit_report("c", [0.0, 1.0], np.ones((2, 3)), 0.0, 2.0, tube=np.ones((2, 2)))
