r"""The fully actuated tilted hexarotor ("Tilthex") of the case study (paper Sect. IV).

Frames and state
----------------
World frame :math:`F_w` with :math:`z` up (gravity :math:`-g e_3`); body frame
:math:`F_v` at the geometric centre :math:`O_v`; the centre of mass (CoM) lies at
:math:`r_c` in :math:`F_v`. The state (``n_q = 18``, names in :data:`STATE_NAMES`) is

.. math::

    q = (p,\ \mathrm{vec}(R),\ \dot p,\ \omega) \in \mathbb{R}^3 \times \mathbb{R}^9
        \times \mathbb{R}^3 \times \mathbb{R}^3,

with :math:`p` the position of :math:`O_v` (world, ``q[0:3]``), :math:`R = R_v`
(body to world) stored column-major, ``q[3:12] = [R[:, 0]; R[:, 1]; R[:, 2]]``, the
world-frame velocity :math:`\dot p` (``q[12:15]``) and the body-frame angular velocity
:math:`\omega` (``q[15:18]``). The twist is :math:`\nu = (\dot p, \omega)`.

Equations of motion (eqs. 19-20, derived afresh)
------------------------------------------------
With :math:`I_c` the inertia about the CoM (body axes) and
:math:`I_O = I_c - m [r_c]_\times^2` the inertia about :math:`O_v`, Newton's law for the
CoM :math:`p + R r_c` and Euler's law about :math:`O_v` give

.. math::

    M(q)\dot\nu + h(q, \nu) = F(q)\, u + W_{residual}, \qquad
    M = \begin{bmatrix} m I_3 & -m R [r_c]_\times \\ m [r_c]_\times R^T & I_O \end{bmatrix},

    h = \begin{bmatrix} m R\, \omega \times (\omega \times r_c) + m g e_3 \\
        \omega \times I_O \omega + m g\, r_c \times R^T e_3 \end{bmatrix}, \qquad
    F(q) = \begin{bmatrix} R F_1 \\ F_2 \end{bmatrix}
         = \mathrm{blockdiag}(R, I_3)\, F_c .

:math:`M = T M_b T^T` with :math:`T = \mathrm{blockdiag}(R, I_3)` and :math:`M_b` the
matrix printed as eq. (19); the paper's eq. (19)-(20) mix frames (body-frame
:math:`M_b` with a world-frame :math:`\ddot p`, and :math:`h` lacks :math:`m` and one
:math:`\omega` in its rotational row). The rows above are what the Newton-Euler
derivation gives for the state as defined; the tests check them against the kinetic
energy's Hessian and an independent Newton-Euler about the CoM. :math:`W_{residual}`
(eq. 24) is a force in the world frame and a torque about :math:`O_v` in the body frame.
The forward dynamics are solved in closed form (Euler about the CoM, then Newton for
the CoM), see :func:`dynamics`.

Attitude kinematics and orthonormality
--------------------------------------
:math:`\dot R = R [\omega]_\times - \tfrac{k_R}{2} R (R^T R - I_3)`. The second term
vanishes on :math:`SO(3)` and, to first order, damps the symmetric (off-manifold) part
of :math:`R^T R - I` at rate :math:`k_R` (:attr:`TilthexModel.orthonormalisation_gain`,
default 2 1/s) while leaving the tangent directions untouched. It is part of
:math:`f` itself, so :math:`\Pi` and :math:`\Psi` are sensitivities of the very ODE
that is simulated; perturbations of :math:`\mathrm{vec}(R_0)` off :math:`SO(3)` decay.

Actuation (eqs. 21-22)
----------------------
Six arms of length :math:`L` at :math:`\theta_i = (i-1)\,60^\circ` about body
:math:`z`; propeller :math:`i` sits at :math:`p_i = L R_z(\theta_i) e_1` and is tilted
about its arm axis by :math:`s_i \alpha_i`, :math:`s_i = (+1, -1, +1, -1, +1, -1)`
(:data:`TILT_SIGNS`): :math:`R_{p_i} = R_z(\theta_i) R_x(s_i \alpha_i)`,
:math:`z_i = R_{p_i} e_3`. The input is the squared spinning speed
:math:`u_i = \omega_{p_i}^2` (rad^2/s^2, :math:`\omega_{p_i} \ge 0`), with thrust
:math:`k_{f,i} u_i z_i` and drag moment :math:`-\sigma_i k_{\tau,i} u_i z_i` where
:math:`\sigma_i = s_i` is the spin direction (+1 counter-clockwise about :math:`z_i`,
:data:`SPIN_DIRECTIONS`); this pairing lets the tilt-induced and the drag yaw moments
add up, which gives the better-conditioned allocation. Hence

.. math::

    F_c = \begin{bmatrix} \cdots & k_{f,i} z_i & \cdots \\
          \cdots & k_{f,i}\, p_i \times z_i - \sigma_i k_{\tau,i} z_i & \cdots \end{bmatrix}.

Uncertain parameters (Sect. V-A)
--------------------------------
``p = (m, r_c (3), k_f (6), k_tau (6), alpha (6))`` (22, :data:`PARAMETER_NAMES`), with
``alpha_i > 0`` the tilt magnitudes (signs fixed by :data:`TILT_SIGNS`);
``make_system(residual_wrench=True)`` appends ``W_residual`` (6,
:data:`RESIDUAL_WRENCH_NAMES`, nominal 0), which only the plant uses (eq. 24).
The inertia, arm length and gravity are fixed in :class:`TilthexModel`.

Controller (eq. 23)
-------------------
Static feedback linearisation :math:`u = F(q)^{-1}(M \nu^{vi} + h)` at the
controller's nominal parameters, computed as
:math:`F_c^{-1} \mathrm{blockdiag}(R^T, I_3)(M \nu^{vi} + h)`, with the virtual input

.. math::

    \ddot p^{vi} = \ddot p_r - K_D e_v - K_P e_p - K_I \xi_p, \qquad
    \dot\omega^{vi} = R^T R_r \dot\omega_r - \omega \times R^T R_r \omega_r
        - K_{RD} e_\omega - K_{RP} e_R - K_{RI} \xi_R,

:math:`e_p = p - p_r`, :math:`e_v = \dot p - \dot p_r`,
:math:`e_R = \tfrac12 \mathrm{vee}(R_r^T R - R^T R_r)`,
:math:`e_\omega = \omega - R^T R_r \omega_r` and the integral states
:math:`\dot\xi = (e_p, e_R)` (``n_xi = 6``). The reference is the 18-vector of
:mod:`sensitube.robots.tilthex.reference`. Gains: see :class:`TilthexGains`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import casadi as ca
import numpy as np

from .reference import REFERENCE_SIZE, rpy_to_rotation
from ...core.system import ClosedLoopSystem
from ..rigid_body import as_column as _as_casadi, newton_euler_terms, split_state as _split_state
from ..so3 import gram_defect as _gram_defect, skew as _skew, vee as _vee

__all__ = [
    "CONTROLLER_STATE_NAMES",
    "DEFAULT_ATTITUDE_POLE",
    "DEFAULT_GAINS",
    "DEFAULT_POSITION_POLE",
    "INPUT_NAMES",
    "N_INPUTS",
    "N_PARAMETERS",
    "N_RESIDUAL_WRENCH",
    "N_STATES",
    "N_CONTROLLER_STATES",
    "NOMINAL_MODEL",
    "PARAMETER_NAMES",
    "PARAMETER_SLICES",
    "RESIDUAL_WRENCH_NAMES",
    "SPIN_DIRECTIONS",
    "STATE_NAMES",
    "STATE_SLICES",
    "TILT_SIGNS",
    "TilthexGains",
    "TilthexModel",
    "allocation",
    "allocation_matrix",
    "attitude_error",
    "bias_wrench",
    "control",
    "controller_dynamics",
    "dynamics",
    "hover_input",
    "hover_state",
    "input_bounds",
    "input_wrench_matrix",
    "make_system",
    "mass_matrix",
    "nominal_parameters",
    "orthonormality_error",
    "parameter_names",
    "physical_uncertainty",
    "propeller_positions",
    "uncertainty",
    "virtual_input",
]

N_STATES = 18
N_INPUTS = 6
N_CONTROLLER_STATES = 6
N_PARAMETERS = 22
N_RESIDUAL_WRENCH = 6

#: Sign of each propeller's tilt about its arm axis.
TILT_SIGNS: tuple[int, ...] = (1, -1, 1, -1, 1, -1)
#: Spin direction of each propeller, +1 counter-clockwise about its thrust axis z_i.
SPIN_DIRECTIONS: tuple[int, ...] = TILT_SIGNS

STATE_NAMES: tuple[str, ...] = (
    "x", "y", "z",
    "R11", "R21", "R31", "R12", "R22", "R32", "R13", "R23", "R33",
    "vx", "vy", "vz",
    "wx", "wy", "wz",
)
STATE_SLICES: dict[str, slice] = {
    "position": slice(0, 3),
    "rotation": slice(3, 12),
    "velocity": slice(12, 15),
    "angular_velocity": slice(15, 18),
}
INPUT_NAMES: tuple[str, ...] = tuple(f"omega_p{i}^2" for i in range(1, 7))
CONTROLLER_STATE_NAMES: tuple[str, ...] = (
    "int_ex", "int_ey", "int_ez", "int_eRx", "int_eRy", "int_eRz",
)
PARAMETER_NAMES: tuple[str, ...] = (
    ("m", "r_cx", "r_cy", "r_cz")
    + tuple(f"k_f{i}" for i in range(1, 7))
    + tuple(f"k_tau{i}" for i in range(1, 7))
    + tuple(f"alpha{i}" for i in range(1, 7))
)
RESIDUAL_WRENCH_NAMES: tuple[str, ...] = ("W_fx", "W_fy", "W_fz", "W_tx", "W_ty", "W_tz")
PARAMETER_SLICES: dict[str, slice] = {
    "mass": slice(0, 1),
    "com_offset": slice(1, 4),
    "thrust_coefficients": slice(4, 10),
    "drag_coefficients": slice(10, 16),
    "tilt_angles": slice(16, 22),
    "residual_wrench": slice(22, 28),
}

_E3 = ca.DM([0.0, 0.0, 1.0])
_SYMBOLIC = (ca.SX, ca.MX)


# --------------------------------------------------------------------------- model data
@dataclass(frozen=True)
class TilthexModel:
    """Nominal physical data of the Tilthex (SI units), in one place.

    The paper prints no numbers; the values are those of the project's issue for the
    Tilthex of ref. [14] (Rajappa et al., ICRA 2015), cross-checked below.

    With a 20 deg tilt the lateral force is small: at hover, within the speed limits,
    about 4 N along body x and 3.5 N (6.8 N the other way) along body y, so the robot
    can hover at most at about 0.16 rad roll and 0.19 rad pitch. References should keep
    roll and pitch small.
    """

    #: Total mass (kg).
    mass: float = 2.1
    #: Distance from O_v to each propeller centre (m).
    arm_length: float = 0.39
    #: Magnitude of the propeller tilt about the arm axis (rad): 20 deg.
    tilt_angle: float = math.radians(20.0)
    #: Principal moments of inertia about the CoM, body axes (kg m^2).
    inertia: tuple[float, float, float] = (0.0115, 0.0114, 0.0194)
    #: Thrust coefficient k_f (N per (rad/s)^2). Consistent with a 12-inch propeller:
    #: C_T rho D^4 / (4 pi^2) = 0.11 * 1.2 * 0.3048^4 / 39.5 = 2.9e-5.
    thrust_coefficient: float = 2.85e-5
    #: Drag-moment coefficient k_tau (N m per (rad/s)^2); C_Q ~ 0.008 for the same
    #: propeller gives C_Q rho D^5 / (4 pi^2) = 6.4e-7.
    drag_coefficient: float = 6.1e-7
    #: Nominal centre-of-mass offset r_c in the body frame (m).
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Gravitational acceleration (m/s^2); 0 switches gravity off (tests).
    gravity: float = 9.81
    #: Propeller radius (m), a 12-inch propeller (for obstacle clearance, Sect. VI).
    #: Adjacent propeller centres are L = 0.39 m apart, leaving 8.5 cm between tips.
    propeller_radius: float = 0.1524
    #: Slowest commanded propeller speed (rad/s, ~955 rpm): motors keep spinning.
    speed_min: float = 100.0
    #: Fastest propeller speed (rad/s, ~5730 rpm): 10.3 N per propeller, thrust-to-weight
    #: about 2.8. Nominal hover is 358 rad/s, well inside [speed_min, speed_max].
    speed_max: float = 600.0
    #: Gain k_R (1/s) of the orthonormality-restoring term in dR/dt (not physical).
    #: Kept small next to 1/dt: RK4's own error grows with k_R dt (max ||R^T R - I||
    #: over a 3 s flight at dt = 0.01 s: 5e-10 for k_R = 2, 7e-9 for 10, 2e-7 for 50).
    orthonormalisation_gain: float = 2.0

    def __post_init__(self):
        positive = ("mass", "arm_length", "thrust_coefficient", "drag_coefficient",
                    "propeller_radius", "speed_max")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"TilthexModel.{name} must be a finite number > 0, got {value!r}")
        for name in ("gravity", "speed_min", "orthonormalisation_gain", "tilt_angle"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"TilthexModel.{name} must be a finite number >= 0, got {value!r}")
        if self.speed_min >= self.speed_max:
            raise ValueError(f"TilthexModel.speed_min ({self.speed_min}) must be below "
                             f"speed_max ({self.speed_max})")
        for name in ("inertia", "com_offset"):
            value = getattr(self, name)
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"TilthexModel.{name} must be 3 finite numbers, got {value!r}")
        if min(self.inertia) <= 0:
            raise ValueError(f"TilthexModel.inertia must be positive, got {self.inertia!r}")

    @property
    def hover_speed(self) -> float:
        """Propeller speed (rad/s) of the nominal hover at zero attitude."""
        return math.sqrt(self.mass * self.gravity
                         / (6.0 * self.thrust_coefficient * math.cos(self.tilt_angle)))


#: The nominal Tilthex.
NOMINAL_MODEL = TilthexModel()


@dataclass(frozen=True)
class TilthexGains:
    r"""Gains of the virtual input (eq. 23), the same for every axis.

    Each closed-loop error channel
    :math:`\dddot e + K_D \ddot e + K_P \dot e + K_I e = 0` sits at a triple real pole
    :math:`-\lambda`: :math:`K_P = 3\lambda^2`, :math:`K_D = 3\lambda`,
    :math:`K_I = \lambda^3` (see :meth:`critically_damped`). The defaults are
    :math:`\lambda = 2` rad/s for position (:data:`DEFAULT_POSITION_POLE`) and
    :math:`\lambda = 6` rad/s for attitude (:data:`DEFAULT_ATTITUDE_POLE`):
    :math:`K_P = 12`, :math:`K_D = 6`, :math:`K_I = 8` and
    :math:`K_{RP} = 108`, :math:`K_{RD} = 18`, :math:`K_{RI} = 216`.

    Why these numbers: they are the regime a real multirotor flies.

    - The authors' own public Python code for this line of work (clss-py) tracks with a
      position PD of :math:`K_P = 5`, :math:`K_D = 2\sqrt5` (a double pole at about
      2.2 rad/s) and an attitude PD of :math:`K_R = 150`, :math:`K_\omega = 2\sqrt{150}`
      (about 12 rad/s). The triple poles here give a position channel of the same
      bandwidth, with integral action, and an attitude channel three times faster, as a
      cascade of position and attitude loops needs.
    - With the 30 ms motor lag of :mod:`sensitube.robots.tilthex.truth` (about 33 rad/s) the
      attitude pole at 6 rad/s keeps a factor of five of separation from the actuators.
    - The 0.15 m initial-position bound of Sect. V-A then asks for a correction of about
      :math:`K_P \cdot 0.15 \approx 1.8` m/s^2. With the default validation flights
      (1.1-1.6 m in 3 s) 1488 of the 1500 perturbed flights keep their squared speeds
      within the limits; longer, faster moves leave the platform too little margin.

    The first release used 8 and 12 rad/s (:math:`K_P = 192`), which damped every
    position error within a second and made the position tubes sub-millimetre.
    """

    position_p: float = 12.0
    position_d: float = 6.0
    position_i: float = 8.0
    attitude_p: float = 108.0
    attitude_d: float = 18.0
    attitude_i: float = 216.0

    def __post_init__(self):
        for item in fields(self):
            value = getattr(self, item.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"TilthexGains.{item.name} must be a finite number >= 0, "
                                 f"got {value!r}")

    @classmethod
    def critically_damped(cls, position_pole: float = 2.0, attitude_pole: float = 6.0):
        """Gains that put each channel at a triple pole ``-position_pole`` / ``-attitude_pole``."""
        for name, value in (("position_pole", position_pole), ("attitude_pole", attitude_pole)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0 (rad/s), got {value!r}")
        lp, la = float(position_pole), float(attitude_pole)
        return cls(3 * lp**2, 3 * lp, lp**3, 3 * la**2, 3 * la, la**3)


#: Triple pole of the position channels of the default controller (rad/s).
DEFAULT_POSITION_POLE = 2.0
#: Triple pole of the attitude channels of the default controller (rad/s).
DEFAULT_ATTITUDE_POLE = 6.0
#: The default controller gains, ``TilthexGains.critically_damped(2.0, 6.0)``.
DEFAULT_GAINS = TilthexGains()


# --------------------------------------------------------------------------- helpers
def _split_parameters(p):
    """``(m, r_c, k_f, k_tau, alpha, W or None)`` from a 22- or 28-entry vector."""
    size = p.numel() if isinstance(p, _SYMBOLIC + (ca.DM,)) else np.size(p)
    if size not in (N_PARAMETERS, N_PARAMETERS + N_RESIDUAL_WRENCH):
        raise ValueError(f"p must have {N_PARAMETERS} entries (or {N_PARAMETERS + 6} with the "
                         f"residual wrench), got {size}")
    p = _as_casadi(p, size, "p")
    wrench = p[22:28] if size > N_PARAMETERS else None
    return p[0], p[1:4], p[4:10], p[10:16], p[16:22], wrench


def _inertia_matrices(model: TilthexModel, m, r_c):
    """``(I_c, I_O)``: inertia about the CoM and about O_v, body axes."""
    I_c = ca.diag(ca.DM(model.inertia))
    S = _skew(r_c)
    return I_c, I_c - m * ca.mtimes(S, S)


def _arm_directions() -> np.ndarray:
    angles = np.arange(6) * np.pi / 3.0
    return np.vstack([np.cos(angles), np.sin(angles), np.zeros(6)])


def _thrust_axes(alpha):
    """Body-frame thrust axes ``z_i = R_z(theta_i) R_x(s_i alpha_i) e_3`` as a 3x6."""
    radial = _arm_directions()
    tangential = np.vstack([-radial[1], radial[0], np.zeros(6)])
    columns = []
    for i in range(6):
        tilt = TILT_SIGNS[i] * alpha[i]
        columns.append(-ca.sin(tilt) * ca.DM(tangential[:, i]) + ca.cos(tilt) * _E3)
    return ca.horzcat(*columns)


def _numeric(expression) -> np.ndarray:
    return np.array(ca.DM(expression))


# --------------------------------------------------------------------------- model terms
def allocation(p, *, model: TilthexModel = NOMINAL_MODEL):
    r"""Body-frame allocation :math:`F_c = [F_1; F_2]` (eq. 22) as a CasADi 6x6.

    Column ``i`` is the wrench of ``u_i = 1``: force :math:`k_{f,i} z_i` and moment about
    :math:`O_v` :math:`k_{f,i}\, p_i \times z_i - \sigma_i k_{\tau,i} z_i`.
    """
    _, _, k_f, k_tau, alpha, _ = _split_parameters(p)
    axes = _thrust_axes(alpha)
    arms = model.arm_length * _arm_directions()
    columns = []
    for i in range(6):
        z = axes[:, i]
        force = k_f[i] * z
        moment = k_f[i] * ca.cross(ca.DM(arms[:, i]), z) - SPIN_DIRECTIONS[i] * k_tau[i] * z
        columns.append(ca.vertcat(force, moment))
    return ca.horzcat(*columns)


def allocation_matrix(p, *, model: TilthexModel = NOMINAL_MODEL) -> np.ndarray:
    """Numeric body-frame allocation matrix ``F_c (6, 6)`` at parameters ``p``."""
    return _numeric(allocation(_as_numeric_parameters(p), model=model))


def input_wrench_matrix(q, p, *, model: TilthexModel = NOMINAL_MODEL):
    r""":math:`F(q) = \mathrm{blockdiag}(R, I_3) F_c`: force in world, moment in body (eq. 20)."""
    _, R, _, _ = _split_state(q)
    F = allocation(p, model=model)
    return ca.vertcat(ca.mtimes(R, F[0:3, :]), F[3:6, :])


def mass_matrix(q, p, *, model: TilthexModel = NOMINAL_MODEL):
    r"""Inertia matrix :math:`M(q)` of :math:`\nu = (\dot p, \omega)`, eq. (19) in these frames.

    :math:`M = \begin{bmatrix} m I & -m R [r_c]_\times \\ m [r_c]_\times R^T & I_O \end{bmatrix}`,
    the Hessian of the kinetic energy in :math:`\nu`.
    """
    _, R, _, w = _split_state(q)
    m, r_c, *_ = _split_parameters(p)
    _, I_O = _inertia_matrices(model, m, r_c)
    return newton_euler_terms(R, w, m, r_c, I_O, model.gravity)[0]


def bias_wrench(q, p, *, model: TilthexModel = NOMINAL_MODEL):
    r"""Velocity and gravity terms :math:`h(q, \nu)` of eq. (20) in these frames.

    :math:`h = [m R\,\omega\times(\omega\times r_c) + m g e_3;\
    \omega \times I_O \omega + m g\, r_c \times R^T e_3]`.
    """
    _, R, _, w = _split_state(q)
    m, r_c, *_ = _split_parameters(p)
    _, I_O = _inertia_matrices(model, m, r_c)
    return newton_euler_terms(R, w, m, r_c, I_O, model.gravity)[1]


def dynamics(q, u, p, *, model: TilthexModel = NOMINAL_MODEL):
    r"""Plant :math:`\dot q = f(q, u, p)` (eqs. 20-22, 24 with a 28-entry ``p``).

    Solves :math:`M\dot\nu + h = F u + W_{residual}` in closed form. With
    :math:`(f_b, \tau_O) = F_c u` (body frame) and :math:`W = (W_f, W_\tau)`:

    .. math::

        \bar f = f_b + R^T W_f - m g R^T e_3 - m\,\omega\times(\omega\times r_c), \quad
        \bar\tau = \tau_O + W_\tau - \omega \times I_O\omega - m g\, r_c \times R^T e_3,

        \dot\omega = I_c^{-1}(\bar\tau - r_c \times \bar f), \qquad
        \ddot p = R\,(\bar f / m + r_c \times \dot\omega),

        \dot R = R[\omega]_\times - \tfrac{k_R}{2} R (R^T R - I_3).

    Returns a CasADi 18x1 (``DM`` for numeric arguments).
    """
    _, R, v, w = _split_state(q)
    u = _as_casadi(u, N_INPUTS, "u")
    m, r_c, _, _, _, residual = _split_parameters(p)
    I_c, I_O = _inertia_matrices(model, m, r_c)
    g = model.gravity
    wrench = ca.mtimes(allocation(p, model=model), u)
    Rt = R.T
    gravity_body = g * ca.mtimes(Rt, _E3)
    force = wrench[0:3] - m * gravity_body - m * ca.cross(w, ca.cross(w, r_c))
    moment = wrench[3:6] - ca.cross(w, ca.mtimes(I_O, w)) - m * ca.cross(r_c, gravity_body)
    if residual is not None:
        force = force + ca.mtimes(Rt, residual[0:3])
        moment = moment + residual[3:6]
    dw = (moment - ca.cross(r_c, force)) / ca.DM(model.inertia)
    acceleration = ca.mtimes(R, force / m + ca.cross(r_c, dw))
    # R [w]x - k/2 R (R^T R - I) as one product R M (the Gram matrix is symmetric).
    dR = ca.mtimes(R, _skew(w) - 0.5 * model.orthonormalisation_gain * _gram_defect(R))
    return ca.vertcat(v, ca.reshape(dR, 9, 1), acceleration, dw)


def attitude_error(R, R_r):
    r""":math:`e_R = \tfrac12 \mathrm{vee}(R_r^T R - R^T R_r)` (CasADi 3x1); :math:`\approx \theta`
    for :math:`R = R_r \exp([\theta]_\times)` with small :math:`\theta`."""
    A = ca.mtimes(R_r.T, R)  # R^T R_r = A^T entry by entry (the same products and sums)
    return 0.5 * _vee(A - A.T)


def _split_reference(r):
    r = _as_casadi(r, REFERENCE_SIZE, "r")
    return r[0:3], r[3:6], r[6:9], r[9:12], r[12:15], r[15:18]


def _errors(q, xi, r):
    pos, R, v, w = _split_state(q)
    p_r, v_r, a_r, rpy_r, w_r, dw_r = _split_reference(r)
    R_r = rpy_to_rotation(rpy_r)
    if isinstance(R_r, np.ndarray):
        R_r = ca.DM(R_r)
    relative = ca.mtimes(R_r.T, R).T  # R^T R_r, sharing its entries with e_R
    w_ref_body = ca.mtimes(relative, w_r)
    return dict(
        e_p=pos - p_r, e_v=v - v_r, a_r=a_r,
        e_R=attitude_error(R, R_r), e_w=w - w_ref_body,
        dw_ff=ca.mtimes(relative, dw_r) - ca.cross(w, w_ref_body),
    )


def virtual_input(q, xi, r, *, gains: TilthexGains = DEFAULT_GAINS):
    r"""Virtual input :math:`\nu^{vi} = (\ddot p^{vi}, \dot\omega^{vi})` of eq. (23), CasADi 6x1."""
    xi = _as_casadi(xi, N_CONTROLLER_STATES, "xi")
    e = _errors(q, xi, r)
    accel = (e["a_r"] - gains.position_d * e["e_v"] - gains.position_p * e["e_p"]
             - gains.position_i * xi[0:3])
    dw = (e["dw_ff"] - gains.attitude_d * e["e_w"] - gains.attitude_p * e["e_R"]
          - gains.attitude_i * xi[3:6])
    return ca.vertcat(accel, dw)


def control(q, xi, r, p, *, model: TilthexModel = NOMINAL_MODEL,
            gains: TilthexGains = DEFAULT_GAINS):
    r"""Feedback linearisation :math:`u = F(q)^{-1}(M \nu^{vi} + h)` (eq. 23) at nominal ``p``.

    Uses :math:`F^{-1} = F_c^{-1} \mathrm{blockdiag}(R^T, I_3)`; a residual wrench in
    ``p`` is ignored (the controller assumes it is zero, Sect. V-B).
    """
    _, R, _, w = _split_state(q)
    nu = virtual_input(q, xi, r, gains=gains)
    m, r_c, *_ = _split_parameters(p)
    _, I_O = _inertia_matrices(model, m, r_c)
    g = model.gravity
    linear, angular = nu[0:3], nu[3:6]
    # M nu + h (mass_matrix, bias_wrench) as matrix-free products: the force row is
    # m a + m R (w x (w x r_c) - r_c x dw) + m g e_3, the moment row
    # m r_c x R^T a + I_O dw + w x I_O w + m g r_c x R^T e_3.
    force = m * linear + m * ca.mtimes(R, ca.cross(w, ca.cross(w, r_c)) - ca.cross(r_c, angular))
    force = force + m * g * _E3
    up_body = R[2, :].T  # R^T e_3
    moment = (m * ca.cross(r_c, ca.mtimes(R.T, linear)) + ca.mtimes(I_O, angular)
              + ca.cross(w, ca.mtimes(I_O, w)) + m * g * ca.cross(r_c, up_body))
    body = ca.vertcat(ca.mtimes(R.T, force), moment)
    return ca.solve(allocation(p, model=model), body)


def controller_dynamics(q, xi, r, p, *, model: TilthexModel = NOMINAL_MODEL,
                        gains: TilthexGains = DEFAULT_GAINS):
    r"""Integral action :math:`\dot\xi = (e_p, e_R)` (CasADi 6x1); ``p`` is unused."""
    e = _errors(q, xi, r)
    return ca.vertcat(e["e_p"], e["e_R"])


# --------------------------------------------------------------------------- numeric helpers
def parameter_names(residual_wrench: bool = False) -> tuple[str, ...]:
    """Names of the parameter vector (22, or 28 with the residual wrench)."""
    return PARAMETER_NAMES + (RESIDUAL_WRENCH_NAMES if residual_wrench else ())


def nominal_parameters(residual_wrench: bool = False, *,
                       model: TilthexModel = NOMINAL_MODEL) -> np.ndarray:
    """Nominal ``p`` (22,), or (28,) with a zero residual wrench appended."""
    values = np.concatenate([
        [model.mass], model.com_offset,
        np.full(6, model.thrust_coefficient), np.full(6, model.drag_coefficient),
        np.full(6, model.tilt_angle),
    ])
    if residual_wrench:
        values = np.concatenate([values, np.zeros(N_RESIDUAL_WRENCH)])
    return values


def uncertainty(*, mass: float = 0.0, com: float = 0.0, thrust_coeff: float = 0.0,
                drag_coeff: float = 0.0, tilt: float = 0.0, initial_position: float = 0.0,
                residual_wrench=None, model: TilthexModel = NOMINAL_MODEL):
    """An :class:`~sensitube.Uncertainty` for this robot's parameter layout.

    ``mass``, ``thrust_coeff``, ``drag_coeff`` and ``tilt`` are fractions of the nominal
    values; ``com`` (m) bounds each r_c component; ``initial_position`` (m) each
    component of the initial position (the rest of the initial state is known).
    ``residual_wrench`` (6 bounds, N and N m) appends the W_residual parameters of
    eq. (24), for a system made with ``make_system(residual_wrench=True)``.
    """
    from ...core.uncertainty import Uncertainty

    nominal = nominal_parameters(residual_wrench is not None, model=model)
    fractions = {"mass": mass, "thrust_coefficients": thrust_coeff,
                 "drag_coefficients": drag_coeff, "tilt_angles": tilt}
    bounds = np.zeros_like(nominal)
    for block, fraction in fractions.items():
        bounds[PARAMETER_SLICES[block]] = fraction * np.abs(nominal[PARAMETER_SLICES[block]])
    bounds[PARAMETER_SLICES["com_offset"]] = com
    if residual_wrench is not None:
        bounds[PARAMETER_SLICES["residual_wrench"]] = np.asarray(residual_wrench, dtype=float)
    initial = np.zeros(N_STATES)
    initial[STATE_SLICES["position"]] = initial_position
    return Uncertainty(bounds, initial)


def physical_uncertainty(*, mass: float = 0.10, com: float = 0.01, thrust_coeff: float = 0.10,
                         drag_coeff: float = 0.10, tilt: float = 0.10,
                         initial_position: float = 0.15):
    """The uncertainty set of Sect. V-A: 10 % on m, k_f, k_tau and alpha_tilt, 0.01 m
    on each r_c component and 0.15 m on each initial-position component (22 + 3)."""
    return uncertainty(mass=mass, com=com, thrust_coeff=thrust_coeff, drag_coeff=drag_coeff,
                       tilt=tilt, initial_position=initial_position)


def _as_numeric_parameters(p) -> np.ndarray:
    try:
        values = np.asarray(p, dtype=float).reshape(-1)
    except (TypeError, ValueError) as error:
        raise TypeError(f"p must be numeric, got {type(p).__name__}") from error
    if values.size not in (N_PARAMETERS, N_PARAMETERS + N_RESIDUAL_WRENCH):
        raise ValueError(f"p must have {N_PARAMETERS} or {N_PARAMETERS + 6} entries, "
                         f"got shape {np.shape(p)}")
    if not np.all(np.isfinite(values)):
        raise ValueError("p must be finite")
    return values


def hover_state(position=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """State ``(18,)`` at rest at ``position`` (m, world) with attitude ``rpy`` (rad)."""
    position = np.asarray(position, dtype=float).reshape(-1)
    if position.size != 3:
        raise ValueError(f"position must have 3 entries, got shape {position.shape}")
    R = rpy_to_rotation(rpy)
    return np.concatenate([position, R.reshape(-1, order="F"), np.zeros(6)])


def hover_input(params=None, rpy=(0.0, 0.0, 0.0), *,
                model: TilthexModel = NOMINAL_MODEL) -> np.ndarray:
    r"""Squared propeller speeds ``(6,)`` that hold the robot at rest with attitude ``rpy``.

    Solves :math:`F_c u = [R^T(m g e_3 - W_f);\ m g\, r_c \times R^T e_3 - W_\tau]`
    at parameters ``params`` (default the nominal ones).
    """
    p = nominal_parameters(model=model) if params is None else _as_numeric_parameters(params)
    R = rpy_to_rotation(rpy)
    m, r_c = p[0], p[1:4]
    up_body = R.T @ np.array([0.0, 0.0, 1.0])
    wrench = np.concatenate([m * model.gravity * up_body,
                             m * model.gravity * np.cross(r_c, up_body)])
    if p.size > N_PARAMETERS:
        wrench -= np.concatenate([R.T @ p[22:25], p[25:28]])
    return np.linalg.solve(allocation_matrix(p, model=model), wrench)


def input_bounds(*, model: TilthexModel = NOMINAL_MODEL) -> tuple[np.ndarray, np.ndarray]:
    """``(u_min, u_max)``, each ``(6,)``: squared speed limits in rad^2/s^2."""
    return np.full(6, model.speed_min**2), np.full(6, model.speed_max**2)


def propeller_positions(q, p=None, *, model: TilthexModel = NOMINAL_MODEL):
    r"""World-frame propeller centres :math:`p + R\, p_i` as a ``3 x 6`` (column ``i``).

    CasADi in (``SX``/``MX`` state) gives a CasADi 3x6; numbers in give a numpy
    ``(3, 6)`` array. ``p`` is accepted for a uniform signature; the arm geometry is
    not among the uncertain parameters.
    """
    pos, R, _, _ = _split_state(q)
    arms = ca.DM(model.arm_length * _arm_directions())
    centres = ca.repmat(pos, 1, 6) + ca.mtimes(R, arms)
    return centres if isinstance(q, _SYMBOLIC) else _numeric(centres)


def orthonormality_error(q) -> np.ndarray:
    """Frobenius norm of ``R^T R - I`` for states ``(..., 18)`` (numpy)."""
    states = np.asarray(q, dtype=float)
    R = states[..., 3:12].reshape(states.shape[:-1] + (3, 3), order="F")
    RtR = np.swapaxes(R, -1, -2) @ R
    return np.linalg.norm(RtR - np.eye(3), axis=(-2, -1))


# --------------------------------------------------------------------------- factory
def make_system(residual_wrench: bool = False, *, model: TilthexModel = NOMINAL_MODEL,
                gains: TilthexGains = DEFAULT_GAINS,
                compile: bool | None = None) -> ClosedLoopSystem:
    """The Tilthex in closed loop with the controller of eq. (23).

    ``n_q = 18``, ``n_u = 6``, ``n_xi = 6``, ``n_r = 18`` (:mod:`sensitube.robots.tilthex.reference`),
    ``n_p = 22`` or 28 with ``residual_wrench=True`` (plant-only ``W_residual``).
    ``compile`` is passed to :class:`~sensitube.ClosedLoopSystem` (default: the
    generated C kernels when a compiler is found).
    """
    if not isinstance(model, TilthexModel):
        raise TypeError(f"model must be a TilthexModel, got {type(model).__name__}")
    if not isinstance(gains, TilthexGains):
        raise TypeError(f"gains must be TilthexGains, got {type(gains).__name__}")
    names = parameter_names(bool(residual_wrench))
    return ClosedLoopSystem(
        lambda q, u, p: dynamics(q, u, p, model=model),
        lambda q, xi, r, p: control(q, xi, r, p, model=model, gains=gains),
        n_q=N_STATES, n_u=N_INPUTS, n_p=len(names), n_r=REFERENCE_SIZE,
        controller_dynamics=lambda q, xi, r, p: controller_dynamics(q, xi, r, p, model=model,
                                                                    gains=gains),
        n_xi=N_CONTROLLER_STATES,
        state_names=STATE_NAMES, input_names=INPUT_NAMES, parameter_names=names,
        compile=compile,
    )
