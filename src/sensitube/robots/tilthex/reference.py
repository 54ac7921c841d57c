r"""Polynomial full-pose references (paper Sect. VI).

A full-pose reference is a position :math:`p_r(t) \in \mathbb{R}^3` (world frame, m)
and a roll-pitch-yaw orientation :math:`\phi_r(t) = (\phi, \theta, \psi)` (rad), each
degree of freedom a polynomial of order 7 in ``t`` (8 coefficients, ascending powers),

.. math::

    y_j(t) = \sum_{k=0}^{7} a_{jk}\, t^k, \qquad j = 1, \dots, 6,

so the coefficients form a ``(6, 8)`` array ``a`` (rows ``x, y, z, roll, pitch, yaw``).
They may be numbers or CasADi expressions (``SX``/``MX``), so a planner can make them,
or the free parameters of :func:`rest_to_rest`, decision variables.

Orientation convention (ZYX, intrinsic yaw-pitch-roll):
:math:`R = R_z(\psi) R_y(\theta) R_x(\phi)`. The body-frame angular velocity that
follows from the RPY rates is

.. math::

    \omega = E(\phi, \theta)\, \dot\phi_r, \qquad
    E = \begin{bmatrix} 1 & 0 & -s_\theta \\ 0 & c_\phi & s_\phi c_\theta \\
        0 & -s_\phi & c_\phi c_\theta \end{bmatrix},
    \qquad [\omega]_\times = R^T \dot R,

and its derivative :math:`\dot\omega = E \ddot\phi_r + \dot E \dot\phi_r`, both computed
analytically.

The controller reference vector (:data:`REFERENCE_SIZE` = 18 entries, names in
:data:`REFERENCE_NAMES`) is

.. math::

    r = [p_r,\ \dot p_r,\ \ddot p_r,\ \phi_r,\ \omega_r,\ \dot\omega_r].

Outside ``[0, T]`` the reference holds the pose at ``clamp(t, 0, T)`` with zero
derivatives (for a rest-to-rest reference this is the goal at rest).
"""

from __future__ import annotations


import casadi as ca
import numpy as np

__all__ = [
    "DEGREE",
    "REFERENCE_NAMES",
    "REFERENCE_SIZE",
    "REFERENCE_SLICES",
    "PoseReference",
    "body_rates_from_rpy",
    "rest_to_rest",
    "rest_to_rest_basis",
    "rotation_to_rpy",
    "rpy_to_rotation",
]

#: Order of the per-DoF polynomials (8 coefficients).
DEGREE = 7
_N_COEFFS = DEGREE + 1
_N_DOF = 6

#: Length of the controller reference vector ``r``.
REFERENCE_SIZE = 18

#: Names of the entries of ``r`` (world-frame position, velocity, acceleration; RPY
#: angles; body-frame angular velocity and its derivative).
REFERENCE_NAMES: tuple[str, ...] = (
    "x_r", "y_r", "z_r",
    "vx_r", "vy_r", "vz_r",
    "ax_r", "ay_r", "az_r",
    "roll_r", "pitch_r", "yaw_r",
    "wx_r", "wy_r", "wz_r",
    "dwx_r", "dwy_r", "dwz_r",
)

#: Where each block of ``r`` lies.
REFERENCE_SLICES: dict[str, slice] = {
    "position": slice(0, 3),
    "velocity": slice(3, 6),
    "acceleration": slice(6, 9),
    "rpy": slice(9, 12),
    "angular_velocity": slice(12, 15),
    "angular_acceleration": slice(15, 18),
}

_SYMBOLIC = (ca.SX, ca.MX)


def _is_symbolic(value) -> bool:
    return isinstance(value, _SYMBOLIC)


# --------------------------------------------------------------------------- rotations
def _rotation_casadi(roll, pitch, yaw):
    cr, sr = ca.cos(roll), ca.sin(roll)
    cp, sp = ca.cos(pitch), ca.sin(pitch)
    cy, sy = ca.cos(yaw), ca.sin(yaw)
    return ca.vertcat(
        ca.horzcat(cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        ca.horzcat(sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        ca.horzcat(-sp, cp * sr, cp * cr),
    )


def rpy_to_rotation(rpy):
    r"""Rotation matrix :math:`R = R_z(\psi) R_y(\theta) R_x(\phi)` of ``rpy = (roll, pitch, yaw)``.

    Numbers in (sequence or numpy array of 3) give a numpy ``(3, 3)`` array; CasADi
    ``SX``/``MX`` in gives a CasADi ``3 x 3`` expression.
    """
    if _is_symbolic(rpy):
        if rpy.numel() != 3:
            raise ValueError(f"rpy must have 3 entries, got shape {rpy.shape}")
        rpy = ca.reshape(rpy, 3, 1)
        return _rotation_casadi(rpy[0], rpy[1], rpy[2])
    angles = np.asarray(rpy, dtype=float).reshape(-1)
    if angles.size != 3:
        raise ValueError(f"rpy must have 3 entries, got shape {np.shape(rpy)}")
    return np.array(ca.DM(_rotation_casadi(*angles)))


def rotation_to_rpy(rotation) -> np.ndarray:
    r"""Roll-pitch-yaw angles (rad) of a rotation matrix, inverse of :func:`rpy_to_rotation`.

    Returns the branch with pitch in :math:`[-\pi/2, \pi/2]`, roll and yaw in
    :math:`(-\pi, \pi]`. Numbers only (numpy ``(3, 3)``).
    """
    R = np.asarray(rotation, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
    pitch = np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0]))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def body_rates_from_rpy(rpy, rpy_rate, rpy_acceleration):
    r"""Body-frame angular velocity and acceleration from RPY angles and their rates.

    :math:`\omega = E(\phi, \theta) \dot\eta` and
    :math:`\dot\omega = E \ddot\eta + \dot E \dot\eta` with :math:`\eta` = (roll, pitch, yaw)
    (ZYX convention, see the module docstring). CasADi columns in, CasADi ``(3x1, 3x1)``
    out; numpy arrays ``(3, ...)`` in, numpy ``(3, ...)`` out.
    """
    symbolic = any(_is_symbolic(v) for v in (rpy, rpy_rate, rpy_acceleration))
    cos, sin = (ca.cos, ca.sin) if symbolic else (np.cos, np.sin)
    stack = ca.vertcat if symbolic else (lambda *rows: np.stack(rows))
    phi, theta = rpy[0], rpy[1]
    dphi, dtheta, dpsi = rpy_rate[0], rpy_rate[1], rpy_rate[2]
    ddphi, ddtheta, ddpsi = rpy_acceleration[0], rpy_acceleration[1], rpy_acceleration[2]
    cf, sf = cos(phi), sin(phi)
    ct, st = cos(theta), sin(theta)
    omega = stack(
        dphi - st * dpsi,
        cf * dtheta + sf * ct * dpsi,
        -sf * dtheta + cf * ct * dpsi,
    )
    domega = stack(
        ddphi - st * ddpsi - ct * dtheta * dpsi,
        cf * ddtheta + sf * ct * ddpsi
        - sf * dphi * dtheta + cf * ct * dphi * dpsi - sf * st * dtheta * dpsi,
        -sf * ddtheta + cf * ct * ddpsi
        - cf * dphi * dtheta - sf * ct * dphi * dpsi - cf * st * dtheta * dpsi,
    )
    return omega, domega


# --------------------------------------------------------------------------- polynomials
def _falling_factorials(order: int) -> np.ndarray:
    """``k!/(k-order)!`` for k = order..DEGREE: the factors of the order-th derivative."""
    k = np.arange(order, _N_COEFFS)
    factors = np.ones(k.size)
    for j in range(order):
        factors *= k - j
    return factors


def _derivative_casadi(coefficients, t, order: int):
    """The ``order``-th time derivative of the 6 polynomials at ``t``: a 6x1 column."""
    factors = _falling_factorials(order)
    powers = [t ** j for j in range(_N_COEFFS - order)]
    column = ca.vertcat(*powers)
    scaled = coefficients[:, order:] * ca.repmat(ca.DM(factors).T, _N_DOF, 1)
    return ca.mtimes(scaled, column)


def _reference_expression(coefficients, duration: float, t):
    """The 18-vector ``r(t)`` as a CasADi expression of ``t`` and the coefficients."""
    tc = ca.fmin(ca.fmax(t, 0.0), duration)
    inside = ca.logic_and(t >= 0.0, t <= duration)
    value, rate, accel = (_derivative_casadi(coefficients, tc, k) for k in range(3))
    rate, accel = inside * rate, inside * accel
    omega, domega = body_rates_from_rpy(value[3:6], rate[3:6], accel[3:6])
    return ca.vertcat(value[0:3], rate[0:3], accel[0:3], value[3:6], omega, domega)


def _reference_samples(coefficients: np.ndarray, duration: float, times: np.ndarray) -> np.ndarray:
    """``r(t)`` at numeric ``times (n,)`` as ``(n, 18)``: the same maths as
    :func:`_reference_expression`, vectorised with numpy."""
    tc = np.clip(times, 0.0, duration)
    inside = (times >= 0.0) & (times <= duration)

    def derivative(order: int) -> np.ndarray:  # (6, n)
        scaled = coefficients[:, order:] * _falling_factorials(order)
        return scaled @ tc[None, :] ** np.arange(_N_COEFFS - order)[:, None]

    value, rate, accel = derivative(0), derivative(1) * inside, derivative(2) * inside
    omega, domega = body_rates_from_rpy(value[3:6], rate[3:6], accel[3:6])
    return np.vstack([value[0:3], rate[0:3], accel[0:3], value[3:6], omega, domega]).T


def _as_coefficients(coefficients):
    if _is_symbolic(coefficients):
        if coefficients.shape != (_N_DOF, _N_COEFFS):
            raise ValueError(
                f"coefficients must have shape ({_N_DOF}, {_N_COEFFS}), got {coefficients.shape}"
            )
        return coefficients
    try:
        array = np.array(ca.DM(coefficients) if isinstance(coefficients, ca.DM) else coefficients,
                         dtype=float)
    except (TypeError, ValueError) as error:
        raise TypeError(
            f"coefficients must be numeric or CasADi, got {type(coefficients).__name__}"
        ) from error
    if array.shape != (_N_DOF, _N_COEFFS):
        raise ValueError(f"coefficients must have shape ({_N_DOF}, {_N_COEFFS}), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("coefficients must be finite")
    return array


def _as_duration(duration) -> float:
    try:
        value = float(duration)
    except (TypeError, ValueError) as error:
        raise TypeError(f"duration must be a number of seconds, got {type(duration).__name__}") \
            from error
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"duration must be a finite number of seconds > 0, got {duration!r}")
    return value


class PoseReference:
    r"""A full-pose reference: six order-7 polynomials on ``[0, T]`` (Sect. VI).

    Parameters
    ----------
    coefficients : array (6, 8) or CasADi 6x8
        Ascending-power coefficients in ``t`` (seconds) of ``x, y, z`` (m) and
        ``roll, pitch, yaw`` (rad).
    duration : float
        ``T`` in seconds.

    Calling the reference gives the controller vector
    ``r = [p_r, v_r, a_r, rpy_r, omega_r, domega_r]`` (18 entries, see the module
    docstring): a numpy ``(18,)`` array for a float ``t``, ``(len(t), 18)`` for an
    array of times, and a CasADi ``18 x 1`` column when ``t`` or the coefficients are
    symbolic.
    """

    def __init__(self, coefficients, duration: float):
        self.coefficients = _as_coefficients(coefficients)
        self.duration = _as_duration(duration)

    @property
    def is_symbolic(self) -> bool:
        """Whether the coefficients are CasADi expressions."""
        return _is_symbolic(self.coefficients)

    def __repr__(self) -> str:
        kind = type(self.coefficients).__name__
        return f"PoseReference(duration={self.duration:g}, coefficients={kind} 6x8)"

    # -------------------------------------------------------------- evaluation
    def _evaluate(self, t):
        """``r(t)``; see the class docstring for the return types."""
        if _is_symbolic(t) or self.is_symbolic:
            coefficients = self.coefficients
            if not self.is_symbolic:
                coefficients = ca.DM(coefficients)
            if not _is_symbolic(t):
                t = float(t)
            return _reference_expression(coefficients, self.duration, t)
        times = np.asarray(t, dtype=float)
        if times.ndim > 1:
            raise ValueError(f"t must be a number or a 1-D array of times, got shape {times.shape}")
        values = _reference_samples(self.coefficients, self.duration, times.reshape(-1))
        return values[0] if times.ndim == 0 else values

    def __call__(self, t):
        """The 18-entry controller reference ``r(t)``."""
        return self._evaluate(t)

    def sample(self, times) -> np.ndarray:
        """``r`` at the numeric ``times (n,)`` as ``(n, 18)``, vectorised (numpy).

        :meth:`ClosedLoopSystem.reference_stages` uses this when a reference has it,
        instead of tracing ``r(t)`` with CasADi."""
        if self.is_symbolic:
            raise ValueError("sample() needs numeric coefficients; call the reference instead")
        times = np.asarray(times, dtype=float)
        if times.ndim != 1:
            raise ValueError(f"times must be a 1-D array, got shape {times.shape}")
        return self._evaluate(times)

    def _block(self, t, name: str):
        value = self._evaluate(t)
        return value[..., REFERENCE_SLICES[name]] if isinstance(value, np.ndarray) \
            else value[REFERENCE_SLICES[name]]

    def position(self, t):
        """Reference position ``p_r(t)`` in the world frame (m)."""
        return self._block(t, "position")

    def velocity(self, t):
        """Reference velocity (m/s, world frame)."""
        return self._block(t, "velocity")

    def acceleration(self, t):
        """Reference acceleration (m/s^2, world frame)."""
        return self._block(t, "acceleration")

    def rpy(self, t):
        """Reference roll, pitch, yaw (rad)."""
        return self._block(t, "rpy")

    def angular_velocity(self, t):
        """Reference body-frame angular velocity (rad/s)."""
        return self._block(t, "angular_velocity")

    def angular_acceleration(self, t):
        """Time derivative of :meth:`angular_velocity` (rad/s^2, body frame)."""
        return self._block(t, "angular_acceleration")

    def derivative(self, t, order: int = 0):
        """The ``order``-th time derivative of all 6 polynomials, clamped like ``r(t)``.

        Rows ``x, y, z, roll, pitch, yaw``; numpy ``(6,)`` for a float ``t`` with numeric
        coefficients, CasADi 6x1 otherwise. Outside ``[0, T]`` derivatives of order >= 1
        are zero.
        """
        if not isinstance(order, (int, np.integer)) or not 0 <= order <= DEGREE + 1:
            raise ValueError(f"order must be an integer in [0, {DEGREE + 1}], got {order!r}")
        symbolic = _is_symbolic(t) or self.is_symbolic
        if order == DEGREE + 1:
            return ca.DM.zeros(_N_DOF, 1) if symbolic else np.zeros(_N_DOF)
        coefficients = self.coefficients if self.is_symbolic else ca.DM(self.coefficients)
        tc = ca.fmin(ca.fmax(t, 0.0), self.duration)
        value = _derivative_casadi(coefficients, tc, order)
        if order > 0:
            value = ca.logic_and(t >= 0.0, t <= self.duration) * value
        return value if symbolic else np.array(ca.DM(value)).reshape(_N_DOF)

    def rotation(self, t):
        """Reference rotation matrix ``R_r(t)`` (ZYX convention)."""
        return rpy_to_rotation(self.rpy(t))


# --------------------------------------------------------------------------- rest-to-rest
def _polynomial(*terms: tuple[float, int]) -> np.ndarray:
    out = np.zeros(_N_COEFFS)
    for coefficient, power in terms:
        out[power] += coefficient
    return out


#: Minimum-jerk quintic blend sigma(s) = 10 s^3 - 15 s^4 + 6 s^5 (ascending powers of s).
_SIGMA = _polynomial((10.0, 3), (-15.0, 4), (6.0, 5))
#: s^3 (1-s)^3, the product that vanishes with its first two derivatives at s = 0, 1.
_BUMP = np.append(np.convolve([0.0, 0.0, 0.0, 1.0], [1.0, -3.0, 3.0, -1.0]), 0.0)
#: Symmetric free direction, 64 s^3 (1-s)^3: equals 1 at s = 1/2.
_FREE_SYMMETRIC = 64.0 * _BUMP
#: Antisymmetric free direction, s^3 (1-s)^3 (s - 1/2) scaled to a peak of 1, reached at
#: s = 1/2 +- 1/sqrt(28).
_FREE_ANTISYMMETRIC = (np.sqrt(28.0) * (14.0 / 3.0) ** 3
                       * np.convolve(_BUMP, [-0.5, 1.0])[:_N_COEFFS])


def rest_to_rest_basis(duration: float) -> np.ndarray:
    r"""The affine map of :func:`rest_to_rest` as a ``(4, 8)`` array ``B``.

    Each DoF's coefficients (ascending powers of ``t``) are
    ``start * B[0] + goal * B[1] + free[:, 0] * B[2] + free[:, 1] * B[3]``.
    In normalised time :math:`s = t/T` the rows are :math:`1 - \sigma(s)`,
    :math:`\sigma(s)`, :math:`b_1(s)` and :math:`b_2(s)` (see :func:`rest_to_rest`).
    """
    T = _as_duration(duration)
    to_time = T ** -np.arange(_N_COEFFS, dtype=float)
    rows = np.array([_polynomial((1.0, 0)) - _SIGMA, _SIGMA, _FREE_SYMMETRIC, _FREE_ANTISYMMETRIC])
    return rows * to_time


def _as_pose_vector(name: str, value):
    if _is_symbolic(value):
        if value.numel() != _N_DOF:
            raise ValueError(f"{name} must have 6 entries (x, y, z, roll, pitch, yaw), "
                             f"got shape {value.shape}")
        return ca.reshape(value, _N_DOF, 1)
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name} must be 6 numbers or a CasADi vector, "
                        f"got {type(value).__name__}") from error
    if array.size != _N_DOF:
        raise ValueError(f"{name} must have 6 entries (x, y, z, roll, pitch, yaw), "
                         f"got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array}")
    return array


def rest_to_rest(start, goal, duration: float, free=None) -> PoseReference:
    r"""A rest-to-rest full-pose reference from ``start`` to ``goal`` in ``duration`` s.

    Each DoF ``j`` meets the 6 boundary conditions of problem (25): value ``start_j``,
    ``goal_j`` and zero velocity and acceleration at ``t = 0`` and ``t = T``. They are
    eliminated exactly: with :math:`s = t/T`,

    .. math::

        y_j(t) = y_{0j} + (y_{Tj} - y_{0j})\, \sigma(s) + c_{j1} b_1(s) + c_{j2} b_2(s),

        \sigma(s) = 10 s^3 - 15 s^4 + 6 s^5, \qquad
        b_1(s) = 64\, s^3 (1-s)^3, \qquad
        b_2(s) = \kappa\, s^3 (1-s)^3 (s - \tfrac12),\ \kappa = \sqrt{28}\,(14/3)^3 .

    :math:`\sigma` is the minimum-jerk quintic, so ``free = 0`` gives the straight-line
    (in position and RPY) minimum-jerk profile. :math:`b_1, b_2` vanish with their first
    two derivatives at both ends, so any ``free`` keeps the boundary conditions. They are
    the symmetric and antisymmetric directions about :math:`s = 1/2` (hence orthogonal in
    :math:`L^2(0, 1)`), each with peak magnitude 1: ``free[j, 0]`` is the deviation from
    the minimum-jerk profile at mid-time and ``free[j, 1]`` the peak of an S-shaped
    deviation, both in the DoF's unit (m or rad), which keeps a planner's 12 decision
    variables well scaled whatever ``T``.

    Parameters
    ----------
    start, goal : 6 numbers or CasADi 6-vectors
        ``[x, y, z, roll, pitch, yaw]`` in m and rad.
    duration : float
        ``T > 0`` in seconds.
    free : array (6, 2) or CasADi 6x2, optional
        The two free parameters per DoF (default zeros).

    Returns
    -------
    PoseReference
        With coefficients affine in ``(start, goal, free)``; CasADi if any of them is.
    """
    T = _as_duration(duration)
    start = _as_pose_vector("start", start)
    goal = _as_pose_vector("goal", goal)
    if free is None:
        free = np.zeros((_N_DOF, 2))
    if _is_symbolic(free):
        if free.shape != (_N_DOF, 2):
            raise ValueError(f"free must have shape (6, 2), got {free.shape}")
    else:
        free = np.asarray(free, dtype=float)
        if free.shape != (_N_DOF, 2):
            raise ValueError(f"free must have shape (6, 2), got {free.shape}")
        if not np.all(np.isfinite(free)):
            raise ValueError("free must be finite")
    B = rest_to_rest_basis(T)
    if any(_is_symbolic(v) for v in (start, goal, free)):
        rows = [ca.DM(B[i]).T for i in range(4)]
        coefficients = (ca.mtimes(start, rows[0]) + ca.mtimes(goal, rows[1])
                        + ca.mtimes(free[:, 0], rows[2]) + ca.mtimes(free[:, 1], rows[3]))
    else:
        coefficients = (np.outer(start, B[0]) + np.outer(goal, B[1])
                        + np.outer(free[:, 0], B[2]) + np.outer(free[:, 1], B[3]))
    return PoseReference(coefficients, T)
