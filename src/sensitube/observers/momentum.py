r"""Momentum-based residual observer (paper Sect. V-B, ref. [17]): the Tilthex in closed
form, any rigid body through :func:`rigid_body_momentum`.

The model of eq. (24) is :math:`M(q)\dot\nu + h(q, \nu) = F(q)\,u + W_{residual}` with
the twist :math:`\nu = (\dot p, \omega)` (world-frame velocity, body-frame angular
velocity), :math:`M, h, F` of :mod:`sensitube.robots.tilthex.model`, and the residual wrench
:math:`W` (force in the world frame, torque about :math:`O_v` in the body frame, the
frames of ``W_residual`` in :func:`tilthex.dynamics`). The observer of Haddadin et
al. (2008) estimates :math:`W(t)` from the measured state and the commanded input only,
without accelerations.

Derivation
----------
With the generalised momentum :math:`p_g = M(q)\,\nu`,

.. math::

    \dot p_g = \dot M \nu + M \dot\nu = \dot M\nu + F u - h + W =: \sigma(q, \nu, u) + W.

(For a Lagrangian system :math:`\dot M = C + C^T` turns :math:`\dot M\nu - h` into
:math:`C^T\dot q - g`, the form of [17]. Here :math:`\nu` is a quasi-velocity and
:math:`h` is not in Coriolis form, so we keep :math:`\dot M\nu - h` as it is.) Only the
attitude enters :math:`M`; with :math:`\dot R = R[\omega]_\times`,

.. math::

    \dot M = \begin{bmatrix} 0 & -m R[\omega]_\times[r_c]_\times \\
             -m [r_c]_\times[\omega]_\times R^T & 0 \end{bmatrix}, \qquad
    \dot M \nu = \begin{bmatrix} -m R\,\big(\omega \times (r_c \times \omega)\big) \\
             -m\, r_c \times \big(\omega \times R^T \dot p\big) \end{bmatrix},

which vanishes for :math:`r_c = 0`. The residual

.. math::

    r(t) = K_O \Big( p_g(t) - p_g(0) - \int_0^t \big(\sigma + r\big)\, ds \Big),
    \qquad\text{so}\qquad \dot r = K_O\,(W - r),

is a first-order low-pass copy of :math:`W` with bandwidth :math:`K_O` (1/s): a
constant wrench is recovered as :math:`W(1 - e^{-K_O t})`.

Discrete time
-------------
A flight is sampled on the grid :math:`t_k = k\,dt` (the grid of ``simulate``). Over
each interval the known part is integrated with the trapezoidal rule, so

.. math::

    \Delta y_k = p_{g,k+1} - p_{g,k} - \tfrac{dt}{2}(\sigma_k + \sigma_{k+1})
    \approx \int_{t_k}^{t_{k+1}} W\, dt,

and :math:`r_{k+1} = a\, r_k + (1 - a)\, \Delta y_k/dt`, :math:`a = e^{-K_O dt}`, the
exact solution of :math:`\dot r = K_O(W - r)` for :math:`W` equal to its interval mean
:math:`\Delta y_k/dt` (stable for any :math:`K_O\,dt`). The recurrence is evaluated
as a log-depth prefix scan over time (numpy, vectorised over batches and components),
not as a loop over steps.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..core._checks import as_finite_array, as_positive_float
from ..robots.tilthex import model as tilthex
from ..robots.tilthex.model import NOMINAL_MODEL, TilthexModel
from ..robots.tilthex.momentum import momentum_function

__all__ = ["momentum_terms", "rigid_body_momentum", "estimate_residual",
           "estimate_rigid_body_residual", "first_order_filter"]


def rigid_body_momentum(robot, n_u: int, n_p: int) -> ca.Function:
    r"""``(q, u, p) -> (p_g, sigma)`` for any robot with :math:`(M, h, F)`
    (:meth:`sensitube.robots.base.Robot.rigid_body_terms`): the generalised momentum
    :math:`p_g = M(q)\nu` and :math:`\sigma = F u - h + \dot M\nu` of the derivation above,
    with :math:`\nu` the robot's ``twist_rows`` of ``q``.

    :math:`\dot M\nu` is the derivative of :math:`M(q)\bar\nu` along the plant's flow
    :math:`\dot q = f(q, u, p)` (:meth:`Robot.plant_dynamics`) at :math:`\bar\nu = \nu`,
    a forward-mode directional derivative (``ca.jtimes``): no closed form of
    :math:`\dot M` is needed. For the Tilthex it equals the closed form of
    :func:`momentum_terms` on SO(3) (tested), so the observer of :func:`estimate_residual`
    runs on any rigid body with these terms.
    """
    terms = getattr(robot, "rigid_body_terms", None)
    n_q = robot.make_system(compile=False).n_q
    q, u, p = ca.SX.sym("q", n_q), ca.SX.sym("u", n_u), ca.SX.sym("p", n_p)
    rigid = terms(q, p) if terms is not None else None
    if rigid is None:
        raise ValueError(f"robot: {getattr(robot, 'name', robot)!r} gives no (M, h, F) terms "
                         "(rigid_body_terms), so it has no momentum observer")
    M, h, F = rigid
    nu = q[robot.twist_rows]
    frozen = ca.SX.sym("nu", nu.numel())
    m_dot_nu = ca.substitute(ca.jtimes(ca.mtimes(M, frozen), q, robot.plant_dynamics(q, u, p)),
                             frozen, nu)
    sigma = ca.mtimes(F, u) - h + m_dot_nu
    return ca.Function("rigid_body_momentum", [q, u, p], [ca.mtimes(M, nu), sigma],
                       ["q", "u", "p"], ["p_g", "sigma"])


def _tilthex_states(q) -> np.ndarray:
    q = as_finite_array("q", q)
    if q.ndim < 2 or q.shape[-1] not in (tilthex.N_STATES, tilthex.N_STATES + tilthex.N_INPUTS):
        raise ValueError(f"q must have shape (N+1, 18) or (B, N+1, 18) (or 24 truth states), "
                         f"got {q.shape}")
    return q[..., : tilthex.N_STATES]


def momentum_terms(q, u, p=None, *, model: TilthexModel = NOMINAL_MODEL):
    r"""Generalised momentum :math:`p_g = M\nu` and :math:`\sigma = F u - h + \dot M\nu`.

    ``q (..., 18)`` states (24 truth states: the first 18 are used), ``u (..., 6)``
    commanded inputs, ``p`` the 22 nominal parameters (or 28: the residual entries are
    ignored; default nominal). Returns two ``(..., 6)`` arrays.
    """
    q = np.asarray(q, dtype=float)[..., : tilthex.N_STATES]
    u = as_finite_array("u", u)
    if u.shape != q.shape[:-1] + (tilthex.N_INPUTS,):
        raise ValueError(f"u must have shape {q.shape[:-1] + (6,)} to match q, got {u.shape}")
    params = tilthex.nominal_parameters(model=model) if p is None \
        else as_finite_array("p", p).reshape(-1)
    if params.size not in (tilthex.N_PARAMETERS, tilthex.N_PARAMETERS + tilthex.N_RESIDUAL_WRENCH):
        raise ValueError(f"p must have 22 or 28 entries, got {params.size}")
    lead = q.shape[:-1]
    count = int(np.prod(lead))
    momentum, sigma = momentum_function(model).map(count)(
        q.reshape(count, -1).T, u.reshape(count, -1).T, params[: tilthex.N_PARAMETERS])
    return (np.array(momentum).T.reshape(lead + (6,)), np.array(sigma).T.reshape(lead + (6,)))


def first_order_filter(increments: np.ndarray, a: float, initial=None) -> np.ndarray:
    r"""``x_0 = initial`` (default 0), ``x_{k+1} = a x_k + increments_k`` along axis -2.

    ``increments (..., N, c)`` gives ``(..., N+1, c)``. A Hillis-Steele prefix scan:
    after the pass with shift :math:`s`, entry :math:`k` holds
    :math:`\sum_{j=k-2s+1}^{k} a^{k-j} c_j`; :math:`\lceil \log_2(N+1) \rceil` passes,
    each a vectorised numpy update, and no power of ``a`` above 1 (no overflow).
    """
    increments = np.asarray(increments, dtype=float)
    start = np.zeros(increments.shape[:-2] + (1,) + increments.shape[-1:])
    if initial is not None:
        start = start + np.asarray(initial, dtype=float)[..., None, :]
    x = np.concatenate([start, increments], axis=-2)
    shift, n = 1, x.shape[-2]
    while shift < n:
        previous = x[..., :-shift, :]
        x = np.concatenate([x[..., :shift, :], x[..., shift:, :] + a**shift * previous],
                           axis=-2)
        shift *= 2
    return x


def estimate_residual(q, u, dt: float, gain: float, p=None, *,
                      model: TilthexModel = NOMINAL_MODEL) -> np.ndarray:
    r"""The observer's estimate :math:`r(t_k)` of :math:`W_{residual}` along a flight.

    Parameters
    ----------
    q : array (N+1, 18) or (B, N+1, 18)
        Measured states on the grid (24 truth states: the first 18 are used).
    u : array (N+1, 6) or (B, N+1, 6)
        Commanded squared rotor speeds on the grid (``Trajectory.u``).
    dt : float
        Grid step (s).
    gain : float
        Observer gain :math:`K_O` (1/s); the estimate lags :math:`W` with time constant
        :math:`1/K_O`.
    p : array (22,) or (28,), optional
        The nominal parameters of the observer's model (default nominal).

    Returns
    -------
    array (N+1, 6) or (B, N+1, 6)
        Force in the world frame (N), torque about :math:`O_v` in the body frame (N m);
        :math:`r(0) = 0`.
    """
    dt = as_positive_float("dt", dt)
    gain = as_positive_float("gain", gain)
    states = _tilthex_states(q)
    if states.shape[-2] < 2:
        raise ValueError(f"q needs at least 2 grid times, got {states.shape[-2]}")
    return _observe(*momentum_terms(states, u, p, model=model), dt, gain)


def estimate_rigid_body_residual(terms: ca.Function, q, u, p, dt: float,
                                 gain: float) -> np.ndarray:
    r"""The observer of :func:`estimate_residual` for any robot: ``terms`` is
    :func:`rigid_body_momentum` of the robot, ``q (..., N+1, n_q)`` the measured states,
    ``u (..., N+1, n_u)`` the commanded inputs, ``p`` the observer's nominal parameters.
    Returns the estimate of :math:`W` ``(..., N+1, n_nu)`` in the frames of the robot's
    :math:`(M, h, F)` (joint torques for an arm); :math:`r(0) = 0`."""
    dt = as_positive_float("dt", dt)
    gain = as_positive_float("gain", gain)
    q, u = as_finite_array("q", q), as_finite_array("u", u)
    p = as_finite_array("p", p).reshape(-1)
    if q.ndim < 2 or q.shape[-2] < 2 or q.shape[-1] != terms.size1_in(0):
        raise ValueError(f"q must have shape (N+1, {terms.size1_in(0)}) with N >= 1, or a "
                         f"batch of those, got {q.shape}")
    if u.shape != q.shape[:-1] + (terms.size1_in(1),):
        raise ValueError(f"u must have shape {q.shape[:-1] + (terms.size1_in(1),)}, got {u.shape}")
    if p.size != terms.size1_in(2):
        raise ValueError(f"p must have {terms.size1_in(2)} entries, got {p.size}")
    lead, count = q.shape[:-1], int(np.prod(q.shape[:-1]))
    momentum, sigma = terms.map(count)(q.reshape(count, -1).T, u.reshape(count, -1).T, p)
    rows = terms.size1_out(0)
    return _observe(np.array(momentum).T.reshape(lead + (rows,)),
                    np.array(sigma).T.reshape(lead + (rows,)), dt, gain)


def _observe(momentum: np.ndarray, sigma: np.ndarray, dt: float, gain: float) -> np.ndarray:
    r"""The discrete observer of the module docstring from :math:`p_g` and :math:`\sigma`
    on the grid ``(..., N+1, rows)``."""
    increments = (np.diff(momentum, axis=-2)
                  - 0.5 * dt * (sigma[..., :-1, :] + sigma[..., 1:, :]))
    a = float(np.exp(-gain * dt))
    return first_order_filter((1.0 - a) / dt * increments, a)
