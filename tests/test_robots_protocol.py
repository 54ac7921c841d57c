"""The Robot protocol: the three robots conform, each member has the right shape, and the
registry rejects what it cannot build, naming the key."""

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.planning.polynomial import PolynomialReference
from sensitube.robots import Robot, get_robot, urdf
from sensitube.robots.tilthex.reference import rest_to_rest

NAMES = ("tilthex", "quadrotor", "ur5")


@pytest.fixture(scope="module", params=NAMES)
def robot(request):
    return get_robot(request.param)


def test_robot_conforms_and_members_have_the_right_shapes(robot):
    assert isinstance(robot, Robot)
    system = robot.make_system(compile=False)
    p = robot.nominal_parameters()
    assert p.shape == (system.n_p,)
    case = robot.default_cases[0]
    assert len(case["start"]) == len(case["goal"]) == robot.pose_size
    q0 = robot.initial_state(case["start"])
    assert q0.shape == (system.n_q,)
    reference = robot.reference(case["start"], case["goal"], 2.0)
    assert np.asarray(reference(0.3)).reshape(-1).shape == (system.n_r,)
    lower, upper = robot.input_bounds()
    assert lower.shape == upper.shape == (system.n_u,) and np.all(lower < upper)
    preset = robot.uncertainty()
    assert (preset.n_p, preset.n_q) == (system.n_p, system.n_q)
    assert np.count_nonzero(preset.semi_axes) > 0
    q, pp = ca.SX.sym("q", system.n_q), ca.SX.sym("p", system.n_p)
    assert robot.position(q, pp).shape == (3, 1)
    points = robot.body_points(q0, p)
    assert isinstance(points, np.ndarray) and points.shape[0] == 3 and points.shape[1] >= 1
    assert robot.body_points(q, pp).shape == points.shape
    # the position at rest is where the pose says (flying robots) / a body point (arms)
    position = np.array(ca.Function("y", [q, pp], [robot.position(q, pp)])(q0, p)).reshape(-1)
    if robot.position_rows is not None:
        np.testing.assert_allclose(position, q0[robot.position_rows])
        np.testing.assert_allclose(position, case["start"][:3])
    else:
        assert np.min(np.linalg.norm(points - position[:, None], axis=0)) < 1e-12
    rates = ca.SX.sym("v", robot.pose_size)
    r = robot.reference_output(ca.SX.sym("y", robot.pose_size), rates, rates)
    assert r.shape == (system.n_r, 1)


def test_uncertainty_keywords_are_the_preset_names(robot):
    preset = robot.uncertainty()
    key = next(iter(robot.uncertainty_preset))
    doubled = robot.uncertainty(**{key: 2 * robot.uncertainty_preset[key]})
    changed = doubled.semi_axes != preset.semi_axes
    assert changed.any()
    np.testing.assert_allclose(doubled.semi_axes[changed], 2 * preset.semi_axes[changed])
    with pytest.raises(ValueError, match="^no_such_bound: not an uncertainty"):
        robot.uncertainty(no_such_bound=0.1)
    with pytest.raises(ValueError, match=f"^{key}: must be a finite number >= 0"):
        robot.uncertainty(**{key: -1.0})


def test_rigid_body_terms_explain_the_dynamics():
    """M nu_dot + h = F u along the plant (Tilthex, twist (v, w); UR5, joint rates) at a
    random state and input (the quadrotor's with its CoM offset)."""
    rng = np.random.default_rng(3)
    for name, nu_rows in (("tilthex", np.r_[12:18]), ("quadrotor", np.r_[12:18]),
                          ("ur5", np.r_[6:12])):
        robot = get_robot(name)
        system = robot.make_system(compile=False)
        p = robot.nominal_parameters() * (1 + 0.05 * rng.standard_normal(system.n_p))
        com = {"tilthex": slice(1, 4), "quadrotor": slice(4, 7)}.get(name)
        if com is not None:  # a CoM offset, so that the coupling terms of M and h count
            p[com] = [0.01, -0.015, 0.02]
        q = robot.initial_state(robot.default_cases[0]["goal"])
        q = q + np.concatenate([np.zeros(q.size - nu_rows.size), 0.3 * rng.standard_normal(nu_rows.size)])
        u = np.mean(robot.input_bounds(), axis=0) + 0.1 * rng.standard_normal(system.n_u)
        sq, su, sp = ca.SX.sym("q", system.n_q), ca.SX.sym("u", system.n_u), ca.SX.sym("p", system.n_p)
        if name == "tilthex":
            from sensitube.robots.tilthex import model
            qdot = model.dynamics(sq, su, sp)
        elif name == "quadrotor":
            from sensitube.robots import quadrotor
            qdot = quadrotor.dynamics(sq, su, sp)
        else:
            qdot = robot.robot.dynamics(sq, su, sp)
        M, h, F = robot.rigid_body_terms(sq, sp)
        residual = ca.Function("r", [sq, su, sp], [ca.mtimes(M, qdot[nu_rows.tolist()]) + h
                                                    - ca.mtimes(F, su)])
        assert np.max(np.abs(np.array(residual(q, u, p)))) < 1e-8 * max(1.0, np.abs(u).max())


def test_tilthex_reference_output_is_the_rest_to_rest_reference():
    """The polynomial reference over poses, mapped by reference_output, is the Tilthex's own
    rest_to_rest reference (the same basis, the same RPY-to-body-rate map)."""
    robot = get_robot("tilthex")
    case = robot.default_cases[1]
    free = np.array([[0.1, -0.05]] * 6)
    poly = PolynomialReference(case["start"], case["goal"], 3.0, output=robot.reference_output,
                               coefficients=free)
    t = np.linspace(0.0, 3.2, 17)
    np.testing.assert_allclose(poly.sample(t), rest_to_rest(case["start"], case["goal"], 3.0,
                                                            free=free).sample(t), atol=1e-10)


def test_registry_names_the_key_of_a_bad_table(tmp_path):
    ur5 = str(urdf.ur5_path())
    cases = [({"name": "hexapod"}, "name"), ({"urdf": str(tmp_path / "none.urdf")}, "urdf"),
             ({"urdf": ur5, "joints": ["elbow_joint", "no_joint"]}, "joints"),
             ({"urdf": ur5, "tip": "no_link"}, "tip"), ({"urdf": ur5, "root": "no_link"}, "root"),
             ({"name": "ur5", "urdf": ur5}, "name"), ({"name": "quadrotor", "tip": "x"}, "tip"),
             ({"colour": "red"}, "colour")]
    for table, key in cases:
        with pytest.raises(ValueError, match=f"^{key}: "):
            get_robot(table)
    assert get_robot(None).name == get_robot({}).name == "tilthex"
    arm = get_robot({"urdf": ur5, "tip": "tool0"})
    assert arm.name == "ur5_joint_limited_robot" and arm.pose_size == 6
    assert isinstance(st.robots.get_robot("quadrotor"), Robot)
