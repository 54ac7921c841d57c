"""The INDI quadrotor against an independent numpy simulation of its sampled-data loop.

The simulator below is written from the equations alone (rotor positions and cross
products, Newton for the CoM and Euler about it, Z-Y-X angles, the INDI law), without
sensitube's CasADi terms. It runs the loop of issue 22: per period u_k from
(q_k, xi_k, r(t_k)), y_k = sensor on the true plant, the plant integrated over the
period with u_k held, xi_{k+1} = (y_k, u_k - u_hover). It checks clss-py's published
numbers (amr-nader/clss-py; issue 22's table), the CasADi callables point by point, and,
once the sampled-data ClosedLoopSystem is in the tree, the system built by
``quadrotor_indi.make_system`` (states, and Pi, Theta, Psi against central differences).
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import sensitube as st
from sensitube.robots import Robot
from sensitube.robots import quadrotor as quad
from sensitube.robots import quadrotor_indi as qi

G = 9.81
E3 = np.array([0.0, 0.0, 1.0])
DT, N_STEPS = 1.0 / 50.0, 125  # clss-py: Euler, 50 Hz, T = 2.5 s
#: issue 22's table, from running clss-py at T = 2.5 s
REFERENCE_TABLE = {"x": 0.48441, "z": 0.49968, "dx/dm": -0.083451, "dx/dk_f": 611.79,
                   "dz/dm": -0.0092925, "dz/dk_f": 69.671}
#: the same loop on the 18-entry vec(R) state of the quadrotor module (Euler steps of
#: R leave SO(3)); the values the example's docstring states
MATRIX_TABLE = {"x": 0.484412, "z": 0.500597, "dx/dm": -0.0834616, "dx/dk_f": 611.850,
                "dz/dm": -0.00615999, "dz/dk_f": 46.1295}
CLSS_PY = qi.CLSS_PY_MODEL
GAINS = (5.0, 2.0 * math.sqrt(5.0), 150.0, 2.0 * math.sqrt(150.0))  # kp, kd, kR, k_omega


# --------------------------------------------------------------------------- the numpy model
def clss_parameters():
    """p = (m, J (3), r_c (3), k_f (4), k_tau (4), L) of clss-py's platform."""
    return np.array([0.5, 0.1, 0.1, 0.1, 0, 0, 0] + [6.7e-5] * 4 + [1e-6] * 4 + [0.155])


def cross(a, b):
    """a x b for 3-vectors (np.cross is ten times slower on them)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def rotor_layout(p):
    """Rotor centres (body, + layout: front, left, back, right) and spins (+1 ccw)."""
    L = p[15]
    return L * np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]]), [-1, 1, -1, 1]


def wrench_map(p, about):
    """4x4: squared speeds -> (thrust, moment about the body point ``about``)."""
    centres, spins = rotor_layout(p)
    k_f, k_tau = p[7:11], p[11:15]
    columns = []
    for i in range(4):
        moment = cross(centres[i] - about, k_f[i] * E3) - spins[i] * k_tau[i] * E3
        columns.append(np.concatenate([[k_f[i]], moment]))
    return np.array(columns).T


def accelerations(R, w, u, p):
    """(p_ddot of the rotor-plane centre, w_dot): Newton for the CoM and Euler about it, in
    body coordinates (gravity g R^T e_3 there, as the quadrotor module has it: that also
    fixes the plant off SO(3), where an Euler step of vec(R) leaves it)."""
    m, J, r_c = p[0], np.diag(p[1:4]), p[4:7]
    wrench = wrench_map(p, r_c) @ u
    w_dot = np.linalg.solve(J, wrench[1:] - cross(w, J @ w))
    com_acceleration = wrench[0] * E3 / m - G * R.T @ E3
    return R @ (com_acceleration - cross(w_dot, r_c) - cross(w, cross(w, r_c))), w_dot


def rotation_of(angles):
    (cr, cp, cy), (sr, sp, sy) = np.cos(angles), np.sin(angles)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def euler_angle_rates(angles, w):
    """Z-Y-X angle rates from body rates: R = Rz Ry Rx gives the body rates
    w = e_x roll' + Rx^T e_y pitch' + Rx^T Ry^T e_z yaw', solved for the rates."""
    roll, pitch, _ = angles
    Rx, Ry = rotation_of([roll, 0, 0]), rotation_of([0, pitch, 0])
    axes = np.column_stack([[1.0, 0, 0], Rx.T @ [0, 1.0, 0], Rx.T @ Ry.T @ E3])
    return np.linalg.solve(axes, w)


def split(q, attitude):
    if attitude == "euler":
        return q[0:3], rotation_of(q[3:6]), q[6:9], q[9:12]
    return q[0:3], q[3:12].reshape(3, 3, order="F"), q[12:15], q[15:18]


def plant(q, u, p, attitude):
    pos, R, v, w = split(q, attitude)
    a, w_dot = accelerations(R, w, u, p)
    if attitude == "euler":
        return np.concatenate([v, euler_angle_rates(q[3:6], w), a, w_dot])
    R_dot = R @ skew(w) - 0.5 * 2.0 * R @ (R.T @ R - np.eye(3))  # quadrotor module's k_R = 2
    return np.concatenate([v, R_dot.reshape(-1, order="F"), a, w_dot])


def sensor(q, u, p, attitude):
    _, R, _, w = split(q, attitude)
    return np.concatenate(accelerations(R, w, u, p))


def hover(p_n):
    m, r_c = p_n[0], p_n[4:7]
    weight = m * G * np.concatenate([[1.0], cross(r_c, E3)])
    return np.linalg.solve(wrench_map(p_n, np.zeros(3)), weight)


def indi(q, xi, r, p_n, attitude, gains=GAINS):
    """The INDI law, from Smeur et al. 2016 and Tal and Karaman 2018 (module docstring)."""
    kp, kd, kR, kw = gains
    pos, R, v, w = split(q, attitude)
    m, J, r_c = p_n[0], np.diag(p_n[1:4]), p_n[4:7]
    J_O = J - m * skew(r_c) @ skew(r_c)
    A = wrench_map(p_n, np.zeros(3))
    last = A @ (xi[6:10] + hover(p_n))
    b3 = R[:, 2]
    nu = r[6:9] + kp * (r[0:3] - pos) + kd * (r[3:6] - v)
    force = last[0] * b3 + m * (nu - xi[0:3])
    z = force / np.linalg.norm(force)
    y = cross(z, [math.cos(r[9]), math.sin(r[9]), 0.0])
    y /= np.linalg.norm(y)
    R_d = np.column_stack([cross(y, z), y, z])
    E = R_d.T @ R - R.T @ R_d
    e_R = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
    moment = last[1:] + J_O @ (-kR * e_R - kw * w - xi[3:6])
    return np.linalg.solve(A, np.concatenate([[force @ b3], moment]))


def quintic(t, a, b, T=2.0):
    s = min(max(t / T, 0.0), 1.0)
    return (a + (b - a) * (10 * s**3 - 15 * s**4 + 6 * s**5),
            (b - a) / T * (30 * s**2 - 60 * s**3 + 30 * s**4),
            (b - a) / T**2 * (60 * s - 180 * s**2 + 120 * s**3))


def clss_reference(t):
    """clss-py's move (0, 0, 0) -> (0.5, 0, 0.5) in 2 s, yaw 0 (first 10 entries)."""
    x, z = quintic(t, 0.0, 0.5), quintic(t, 0.0, 0.5)
    return np.array([x[0], 0, z[0], x[1], 0, z[1], x[2], 0, z[2], 0.0])


def step(q, u, p, attitude, integrator, substeps, dt):
    h = dt / substeps
    for _ in range(substeps):
        if integrator == "euler":
            q = q + h * plant(q, u, p, attitude)
        else:
            k1 = plant(q, u, p, attitude)
            k2 = plant(q + h / 2 * k1, u, p, attitude)
            k3 = plant(q + h / 2 * k2, u, p, attitude)
            k4 = plant(q + h * k3, u, p, attitude)
            q = q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return q


def simulate(p, q0, references, p_n, attitude="euler", integrator="euler", substeps=1, dt=DT):
    """The sampled-data loop: ``references (N, >= 10)`` at t_k; returns q (N+1), xi (N+1),
    u (N), y (N)."""
    q, xi = np.array(q0, dtype=float), np.zeros(10)
    qs, xis, us, ys = [q], [xi], [], []
    for r in references:
        u = indi(q, xi, r, p_n, attitude)
        y = sensor(q, u, p, attitude)
        q = step(q, u, p, attitude, integrator, substeps, dt)
        xi = np.concatenate([y, u - hover(p_n)])
        qs.append(q), xis.append(xi), us.append(u), ys.append(y)
    return np.array(qs), np.array(xis), np.array(us), np.array(ys)


CLSS_REFERENCES = np.array([clss_reference(k * DT) for k in range(N_STEPS)])


def clss_run(p, attitude="euler", q0=None):
    if q0 is None:
        q0 = np.zeros(12) if attitude == "euler" else quad.hover_state()
    return simulate(p, q0, CLSS_REFERENCES, clss_parameters(), attitude)


def central(run, p, direction, h):
    plus, minus = run(p + h * direction), run(p - h * direction)
    return [(a - b) / (2 * h) for a, b in zip(plus, minus)]


def table(attitude):
    p = clss_parameters()
    q = clss_run(p, attitude)[0][-1]
    mass, thrust = np.eye(16)[0], np.eye(16)[7:11].sum(axis=0)  # all four k_f together
    d_m = central(lambda pp: clss_run(pp, attitude), p, mass, 1e-6)[0][-1]
    d_kf = central(lambda pp: clss_run(pp, attitude), p, thrust, 1e-10)[0][-1]
    z = 2
    return {"x": q[0], "z": q[z], "dx/dm": d_m[0], "dx/dk_f": d_kf[0], "dz/dm": d_m[z],
            "dz/dk_f": d_kf[z]}


# --------------------------------------------------------------------------- clss-py's numbers
def test_numpy_loop_reproduces_clss_py_table():
    got = table("euler")
    for key, expected in REFERENCE_TABLE.items():
        assert got[key] == pytest.approx(expected, rel=1e-4), key


def test_vec_r_state_gives_the_documented_differences():
    """The same loop on vec(R) (18 states) differs by the Euler step of R (example docstring):
    z moves by 2e-3 relative and its sensitivities by a third."""
    got = table("matrix")
    for key, expected in MATRIX_TABLE.items():
        assert got[key] == pytest.approx(expected, rel=1e-4), key
    assert abs(got["dz/dm"] / REFERENCE_TABLE["dz/dm"] - 1) > 0.3


# --------------------------------------------------------------------------- callables vs numpy
def random_rotation(rng):
    a, b, c, d = rng.normal(size=4)
    n = math.sqrt(a * a + b * b + c * c + d * d)
    w, x, y, z = a / n, b / n, c / n, d / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def points(attitude, rng, count=12):
    """States, controller states, references and parameters: along the clss-py run and
    random ones (tilted, spinning, a CoM offset, distinct rotor coefficients)."""
    qs, xis, _, _ = clss_run(clss_parameters(), attitude)
    for k in range(0, N_STEPS, N_STEPS // 5):
        yield qs[k], xis[k], np.concatenate([CLSS_REFERENCES[k], np.zeros(6)]), clss_parameters()
    for _ in range(count):
        p = clss_parameters() * (1 + 0.2 * rng.uniform(-1, 1, 16))
        p[4:7] = rng.uniform(-0.01, 0.01, 3)
        if attitude == "euler":
            orientation = rng.uniform(-0.6, 0.6, 3)
        else:
            orientation = random_rotation(rng).reshape(-1, order="F")
        q = np.concatenate([rng.normal(size=3), orientation, rng.normal(size=3),
                            rng.normal(size=3)])
        xi = np.concatenate([rng.normal(size=3), 3 * rng.normal(size=3), 2e3 * rng.normal(size=4)])
        r = np.concatenate([rng.normal(size=9), rng.uniform(-3, 3, 1), rng.normal(size=6)])
        yield q, xi, r, p


@pytest.mark.parametrize("attitude", ["euler", "matrix"])
def test_casadi_callables_equal_the_numpy_loop(attitude):
    rng = np.random.default_rng(3)
    model, gains = CLSS_PY, qi.CLSS_PY_GAINS
    n_q = 12 if attitude == "euler" else 18
    q, xi, r, p, pn = (ca.SX.sym(n, k) for n, k in
                       (("q", n_q), ("xi", 10), ("r", 16), ("p", 16), ("pn", 16)))
    u_sym, y_sym = ca.SX.sym("u", 4), ca.SX.sym("y", 6)
    plant_sym = qi.euler_dynamics(q, u_sym, p, model=model) if attitude == "euler" \
        else quad.dynamics(q, u_sym, p, model=model)
    functions = ca.Function("indi", [q, xi, r, p, pn, u_sym, y_sym], [
        qi.control(q, xi, r, pn, model=model, gains=gains, attitude=attitude),
        qi.measurement(q, u_sym, p, model=model, attitude=attitude),
        qi.controller_update(q, xi, u_sym, y_sym, r, pn, model=model), plant_sym])
    checked = 0
    for q_k, xi_k, r_k, p_k in points(attitude, rng):
        p_n = clss_parameters() if checked % 2 else p_k  # controller at nominal or not
        u = indi(q_k, xi_k, r_k, p_n, attitude)
        y = sensor(q_k, u, p_k, attitude)
        out = [np.array(v).reshape(-1) for v in functions(q_k, xi_k, r_k, p_k, p_n, u, y)]
        expected = (u, y, np.concatenate([y, u - hover(p_n)]), plant(q_k, u, p_k, attitude))
        # the scale of each: u - u_hover cancels (1e4 rad^2/s^2 each), y is 0 at rest
        scales = (np.abs(u).max(), max(G, np.abs(y).max()), np.abs(u).max(),
                  max(G, np.abs(expected[3]).max()))
        for value, wanted, scale in zip(out, expected, scales):
            np.testing.assert_allclose(value, wanted, rtol=1e-12, atol=1e-12 * scale)
        checked += 1
    assert checked == 5 + 12


def test_zero_controller_state_is_clss_pys_start():
    """xi = 0 (a hover memory) and clss-py's start (a_0 = -g e_3, u_0 = 0) give the same u_0."""
    q0, r0 = np.zeros(12), np.concatenate([clss_reference(0.0), np.zeros(6)])
    p = clss_parameters()
    start = np.concatenate([-G * E3, np.zeros(3), -hover(p)])  # u_0 - u_hover = -u_hover
    args = dict(model=CLSS_PY, gains=qi.CLSS_PY_GAINS, attitude="euler")
    u_zero = np.array(qi.control(q0, np.zeros(10), r0, p, **args)).reshape(-1)
    u_clss = np.array(qi.control(q0, start, r0, p, **args)).reshape(-1)
    np.testing.assert_allclose(u_zero, u_clss, rtol=1e-12)
    np.testing.assert_allclose(u_zero, indi(q0, np.zeros(10), r0, p, "euler"), rtol=1e-12)


def test_euler_rotation_and_rates_agree_with_the_numpy_ones():
    rng = np.random.default_rng(0)
    for _ in range(5):
        angles, w = rng.uniform(-1.2, 1.2, 3), rng.normal(size=3)
        np.testing.assert_allclose(np.array(qi.euler_rotation(angles)), rotation_of(angles),
                                   atol=1e-15)
        np.testing.assert_allclose(np.array(qi.euler_rates(angles, w)).reshape(-1),
                                   euler_angle_rates(angles, w), rtol=1e-12, atol=1e-12)


def test_quintic_reference_is_clss_pys_profile():
    reference = qi.QuinticReference((0, 0, 0, 0), (0.5, 0, 0.5, 0), 2.0)
    times = np.arange(N_STEPS) * DT
    sampled = reference.sample(times)
    np.testing.assert_allclose(sampled[:, :10], CLSS_REFERENCES, atol=1e-14)
    np.testing.assert_allclose(reference(0.37), reference.sample([0.37])[0], rtol=1e-15)
    assert np.all(sampled[times >= 2.0, 3:] == 0.0)  # at rest after the move, no feed-forward


# --------------------------------------------------------------------------- robot and settings
def test_indi_robot_conforms_and_selects_its_settings():
    robot = qi.with_controller(quad.QuadrotorRobot(), "indi", sample_period=0.01,
                               integrator="rk4", substeps=2, position_pole=2.0,
                               attitude_pole=8.0)
    assert isinstance(robot, Robot) and isinstance(robot, qi.QuadrotorINDIRobot)
    assert (robot.sample_period, robot.integrator, robot.substeps) == (0.01, "rk4", 2)
    assert robot.gains == qi.INDIGains(4.0, 4.0, 64.0, 16.0)
    assert robot.name == "quadrotor" and robot.controller_kind == "indi"
    default = qi.with_controller(quad.QuadrotorRobot(), "indi")
    assert (default.sample_period, default.integrator, default.substeps) == (0.02, "euler", 1)
    assert default.gains == qi.CLSS_PY_GAINS
    for name, value in vars(qi.INDIGains.double_poles(**qi.INDI_POLES)).items():
        assert value == pytest.approx(getattr(qi.CLSS_PY_GAINS, name), rel=1e-15), name
    back = robot.with_controller("geometric", position_pole=2.0, attitude_pole=6.0)
    assert type(back) is quad.QuadrotorRobot and back.gains == quad.QuadrotorGains()
    assert robot.with_controller("continuous") == quad.QuadrotorRobot()  # its default gains
    assert robot.initial_state((0, 0, 1, 0)).shape == (18,)
    system = robot.make_system(compile=False)
    assert (system.n_xi, system.n_y, system.sample_period) == (10, 6, 0.01)
    assert system.discretisation.keywords() == {"integrator": "rk4", "sample_period": 0.01,
                                                "substeps": 2}


@pytest.mark.parametrize("kind, settings, message", [
    ("pid", {}, "^kind: unknown controller 'pid'"),
    ("continuous", {"sample_period": 0.01}, "^sample_period: only kind"),
    ("geometric", {"integrator": "rk4"}, "^integrator: only kind"),
    ("indi", {"sample_period": 0.0}, "^sample_period: must be a finite number > 0"),
    ("indi", {"integrator": "rk45"}, "^integrator: must be one of"),
    ("indi", {"substeps": 0}, "^substeps: must be an integer >= 1"),
    ("indi", {"position_pole": 2.0}, "^attitude_pole: give both poles"),
    ("indi", {"position_pole": -1.0, "attitude_pole": 6.0}, "^position_pole: must be"),
])
def test_controller_table_errors_name_the_key(kind, settings, message):
    with pytest.raises(ValueError, match=message):
        qi.with_controller(quad.QuadrotorRobot(), kind, **settings)


# --------------------------------------------------------------------------- the example
def test_example_prints_the_numbers_of_the_numpy_loop(tmp_path):
    script = Path(__file__).resolve().parents[1] / "examples" / "quadrotor_indi.py"
    result = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    numbers = json.loads((tmp_path / "quadrotor_indi.json").read_text())
    independent = table("euler")
    for key, value in independent.items():
        assert numbers["euler"][key] == pytest.approx(value, rel=1e-6), key
        assert numbers["reference"][key] == REFERENCE_TABLE[key]
    for key, value in MATRIX_TABLE.items():
        assert numbers["matrix"][key] == pytest.approx(value, rel=1e-4), key


# --------------------------------------------------------------------------- the ClosedLoopSystem
def _columns_relative_error(exact, differences, floor):
    """max over columns of |exact - differences| / max |differences| of that column; a
    column below ``floor`` (a sensitivity that is zero, e.g. to J_xx in a planar move,
    where both are round-off) must agree to ``floor`` instead."""
    scale = np.abs(differences).reshape(-1, differences.shape[-1]).max(axis=0)
    error = np.abs(exact - differences).reshape(-1, differences.shape[-1]).max(axis=0)
    used = scale > floor
    assert np.all(error[~used] < floor), error[~used]
    return np.max(error[used] / scale[used])


@pytest.mark.parametrize("case", ["clss-py euler", "hummingbird rk4"])
def test_closed_loop_system_matches_the_numpy_loop(case):
    if case == "clss-py euler":
        model, attitude, integrator, substeps = CLSS_PY, "euler", "euler", 1
        p, q0 = clss_parameters(), np.zeros(12)
        reference = qi.QuinticReference((0, 0, 0, 0), (0.5, 0, 0.5, 0), 2.0)
    else:
        model, attitude, integrator, substeps = quad.NOMINAL_MODEL, "matrix", "rk4", 2
        p, q0 = quad.nominal_parameters(), quad.hover_state((0, 0, 1, 0.2))
        reference = quad.reference((0, 0, 1, 0.2), (0.6, -0.3, 1.4, -0.2), 2.0)
    system = qi.make_system(model=model, gains=qi.CLSS_PY_GAINS, sample_period=DT,
                            integrator=integrator, substeps=substeps, attitude=attitude)
    references = reference.sample(np.arange(N_STEPS) * DT)

    def run(pp, q_start=q0):
        return simulate(pp, q_start, references, p, attitude, integrator, substeps)

    qs, xis, us, _ = run(p)
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    np.testing.assert_allclose(trajectory.q, qs, rtol=0, atol=1e-9 * max(1.0, np.abs(qs).max()))
    np.testing.assert_allclose(trajectory.xi, xis, rtol=1e-9, atol=1e-9 * np.abs(xis).max())
    np.testing.assert_allclose(trajectory.u[:N_STEPS], us, rtol=1e-9)
    steps = np.where(p != 0, 1e-6 * np.abs(p), 1e-7)  # r_c is 0: an absolute 0.1 um
    Pi, Theta = np.zeros_like(trajectory.Pi), np.zeros_like(trajectory.Theta)
    for j in range(p.size):
        d_q, _, d_u, _ = central(run, p, np.eye(p.size)[j], steps[j])
        Pi[:, :, j], Theta[:N_STEPS, :, j] = d_q, d_u
    assert _columns_relative_error(trajectory.Pi, Pi, 1e-8) < 1e-6  # m or rad per unit of p
    # inputs are 1e4 rad^2/s^2
    assert _columns_relative_error(trajectory.Theta[:N_STEPS], Theta[:N_STEPS], 1e-6) < 1e-6
    position = [0, 2]  # initial x and z
    Psi = np.stack([central(lambda q: run(p, q), q0, np.eye(q0.size)[i], 1e-6)[0]
                    for i in position], axis=-1)
    assert _columns_relative_error(trajectory.Psi[:, :, position], Psi, 1e-8) < 1e-6
