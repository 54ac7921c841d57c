r"""The Tilthex's closed-loop sensitivities, every column, against central finite
differences of :meth:`~sensitube.ClosedLoopSystem.simulate` (eqs. 5, 8-12).

What is differentiated
----------------------
``propagate(q0, p, ...)`` returns :math:`\Pi = \partial q/\partial p`,
:math:`\Theta = \partial u/\partial p` (the plant's parameters, the controller kept at
the nominal :math:`p_n = p`, Sect. II) and :math:`\Psi = \partial q/\partial q_0`,
:math:`\Phi = \partial u/\partial q_0` (controller state starting at zero). The matching
finite differences therefore perturb the plant only:
``simulate(q0, p ± h e_j, ..., p_controller=p)`` and ``simulate(q0 ± h d, p, ...)``.

The attitude is perturbed along :math:`SO(3)`: :math:`R_0 \exp(\pm\epsilon [w]_\times)`,
whose central difference is the tangent vector :math:`\mathrm{vec}(R_0 [w]_\times)`
(column-major, as the state stores :math:`R`) to :math:`O(\epsilon^2)`; :math:`\Psi`
is applied to that vector, not checked entry by entry of :math:`\mathrm{vec}(R)`.

Step sizes and tolerances
-------------------------
The sensitivities are integrated by RK4 together with the state (RK4 of the variational
equations is the exact derivative of the RK4 map), so the finite difference of
``simulate`` must agree with them up to the difference's own error, not the
integrator's. For a column with step :math:`h = 10^{-6} s` (:math:`s` the parameter's
scale: its nominal magnitude, or a typical size where the nominal is 0):

* truncation, :math:`h^2 |y'''|/6 \approx (h/s)^2 |y'|/6 \sim 10^{-13} |y'|`:
  bounded by ``TRUNCATION_RTOL = 1e-6`` of the column's largest entry (a margin of
  :math:`10^7` for curvature on scales far below :math:`s`);
* roundoff: each simulated output is exact to about ``N eps |y|max`` after ``N`` RK4
  steps (the measured error is ten times smaller), and the central difference divides
  twice that by :math:`2h`: ``N eps |y|max / h``.

Every column must exceed ten times its roundoff bound, so a column whose sign is
flipped (an error of twice the column) or a :math:`\Psi` that is dropped or left at
the identity fails.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sensitube.robots.tilthex.reference import rest_to_rest
from sensitube.robots import tilthex

DT = 0.01
N_STEPS = 100  # 1 s of a 2 s flight: the robot is accelerating and turning
RELATIVE_STEP = 1e-6
TRUNCATION_RTOL = 1e-6
EPS = np.finfo(float).eps
# Typical sizes of the parameters whose nominal value is 0 (m, N, N m): Sect. V-A's
# 0.01 m CoM offset, and a residual wrench of 1 N and 0.1 N m.
COM_SCALE, FORCE_SCALE, TORQUE_SCALE = 0.01, 1.0, 0.1
# Initial-state steps: 1 m, 1 m/s, 1 rad/s and 1 rad, each times RELATIVE_STEP.
STATE_SCALE = 1.0


def reference():
    """A rest-to-rest flight of 0.6 m, 0.3 m and 0.2 m with a 0.2 rad yaw turn and a
    tilted attitude throughout."""
    return rest_to_rest([0.0, 0.0, 1.0, 0.08, -0.06, 0.3], [0.6, -0.3, 1.2, 0.05, -0.05, 0.5],
                        2.0)


def initial_state(r):
    """Off the reference in velocity and angular rate, so that the Coriolis and
    gyroscopic terms and the feedback act from the start."""
    r0 = r(0.0)
    q0 = tilthex.hover_state(r0[0:3], r0[9:12])
    q0[12:15] = [0.1, -0.07, 0.04]  # m/s, world
    q0[15:18] = [0.025, -0.05, 0.04]  # rad/s, body
    return q0


def parameter_scales(p: np.ndarray) -> np.ndarray:
    scales = np.abs(p)
    scales[tilthex.PARAMETER_SLICES["com_offset"]] = COM_SCALE
    if p.size > tilthex.N_PARAMETERS:
        scales[22:25], scales[25:28] = FORCE_SCALE, TORQUE_SCALE
    assert np.all(scales > 0)
    return scales


@pytest.fixture(scope="module", params=[False, True], ids=["22 parameters", "residual wrench"])
def flight(request):
    system = tilthex.make_system(residual_wrench=request.param)
    p = tilthex.nominal_parameters(request.param)
    r = reference()
    q0 = initial_state(r)
    return system, p, r, q0, system.propagate(q0, p, r, DT, N_STEPS)


def assert_columns_match(analytic, plus, minus, steps, nominal, name, labels):
    """Central differences ``(plus - minus) / 2h`` against ``analytic`` column by column.

    ``analytic (N+1, rows, k)``; ``plus, minus (k, N+1, rows)`` the simulated outputs;
    ``steps (k,)`` the h of each column; ``nominal (N+1, rows)`` the unperturbed output
    (for the roundoff bound).
    """
    fd = (plus - minus) / (2 * steps[:, None, None])
    analytic = np.moveaxis(analytic, 2, 0)
    roundoff = N_STEPS * EPS * np.abs(nominal).max() / steps
    for j, label in enumerate(labels):
        size = np.abs(analytic[j]).max()
        assert size > 10 * roundoff[j], (
            f"{name}[{label}] is {size:.3g}, too small to be told from roundoff "
            f"({roundoff[j]:.3g}): the flight does not excite it")
        error = np.abs(fd[j] - analytic[j]).max()
        tolerance = TRUNCATION_RTOL * size + roundoff[j]
        assert error <= tolerance, (
            f"{name}[{label}]: finite differences differ by {error:.3g} "
            f"(tolerance {tolerance:.3g}, column size {size:.3g})")


def test_the_flight_is_physical(flight):
    system, p, r, q0, nominal = flight
    lower, upper = tilthex.input_bounds()
    assert np.all(nominal.u > lower) and np.all(nominal.u < upper)
    assert np.abs(nominal.q[:, 12:15]).max() > 0.3  # m/s: it flies, not hovers
    assert tilthex.orthonormality_error(nominal.q).max() < 1e-8


def test_Pi_and_Theta_match_finite_differences_in_every_parameter(flight):
    system, p, r, q0, nominal = flight
    n_p = p.size
    steps = RELATIVE_STEP * parameter_scales(p)
    perturbed = np.tile(p, (2 * n_p, 1))
    perturbed[np.arange(n_p), np.arange(n_p)] += steps
    perturbed[n_p + np.arange(n_p), np.arange(n_p)] -= steps
    runs = system.simulate(q0, perturbed, r, DT, N_STEPS, p_controller=p)
    names = system.parameter_names
    assert_columns_match(nominal.Pi, runs.q[:n_p], runs.q[n_p:], steps, nominal.q, "Pi", names)
    assert_columns_match(nominal.Theta, runs.u[:n_p], runs.u[n_p:], steps, nominal.u, "Theta",
                         names)


def test_Psi_and_Phi_match_finite_differences_along_every_state_direction():
    """Position, velocity and angular rate along each axis, and the attitude along
    the tangent space of SO(3), :math:`R_0 \\exp(\\epsilon [e_k]_\\times)`."""
    system = tilthex.make_system()
    p = tilthex.nominal_parameters()
    r = reference()
    q0 = initial_state(r)
    nominal = system.propagate(q0, p, r, DT, N_STEPS)
    R0 = q0[3:12].reshape(3, 3, order="F")
    step = RELATIVE_STEP * STATE_SCALE
    directions, plus, minus, labels = [], [], [], []
    for block, name in ((slice(0, 3), "position"), (slice(12, 15), "velocity"),
                        (slice(15, 18), "angular rate")):
        for axis in range(3):
            direction = np.zeros(tilthex.N_STATES)
            direction[block.start + axis] = 1.0
            directions.append(direction)
            plus.append(q0 + step * direction)
            minus.append(q0 - step * direction)
            labels.append(f"{name} {'xyz'[axis]}")
    for axis in range(3):
        w = np.eye(3)[axis]
        tangent = np.zeros(tilthex.N_STATES)
        tangent[3:12] = (R0 @ skew(w)).reshape(-1, order="F")  # d/de R0 exp(e[w]x) at 0
        directions.append(tangent)
        for sign, runs in ((1.0, plus), (-1.0, minus)):
            q = q0.copy()
            q[3:12] = (R0 @ Rotation.from_rotvec(sign * step * w).as_matrix()).reshape(
                -1, order="F")
            runs.append(q)
        labels.append(f"attitude about body {'xyz'[axis]}")
    directions = np.array(directions).T  # (n_q, k)
    k = directions.shape[1]
    runs = system.simulate(np.array(plus + minus), p, r, DT, N_STEPS)
    steps = np.full(k, step)
    assert_columns_match(nominal.Psi @ directions, runs.q[:k], runs.q[k:], steps, nominal.q,
                         "Psi", labels)
    assert_columns_match(nominal.Phi @ directions, runs.u[:k], runs.u[k:], steps, nominal.u,
                         "Phi", labels)


def skew(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
