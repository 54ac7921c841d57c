r"""The state layout shared by the flying robots (the Tilthex and the quadrotor).

``q = (p, vec(R), \dot p, \omega)``: the position of the body frame's origin (world,
``q[0:3]``), the rotation body -> world stored column-major (``q[3:12]``), the world
velocity (``q[12:15]``) and the body angular velocity (``q[15:18]``), 18 entries.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .so3 import skew

__all__ = ["N_STATES", "as_column", "split_state", "newton_euler_terms"]

#: Entries of the state ``(p, vec(R), v, omega)``.
N_STATES = 18


def as_column(value, rows: int, name: str):
    """A CasADi column of ``rows`` entries (numbers become ``DM``); a TypeError or
    ValueError naming ``name`` otherwise."""
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        try:
            value = ca.DM(np.asarray(value, dtype=float).reshape(-1))
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name} must be numeric or CasADi, got {type(value).__name__}") \
                from error
    if value.numel() != rows:
        raise ValueError(f"{name} must have {rows} entries, got shape {value.shape}")
    return ca.reshape(value, rows, 1)


def split_state(q):
    """``(p, R (3x3), v, omega)`` of a state ``q`` (18 entries, CasADi or numbers)."""
    q = as_column(q, N_STATES, "q")
    return q[0:3], ca.reshape(q[3:12], 3, 3), q[12:15], q[15:18]


_E3 = ca.DM([0.0, 0.0, 1.0])


def newton_euler_terms(R, w, m, r_c, I_O, gravity: float):
    r"""``(M, h)`` of :math:`M(q)\dot\nu + h(q, \nu) = W_{in}` for a rigid body with twist
    :math:`\nu = (\dot p, \omega)` (world velocity of the body origin, body angular
    velocity), mass ``m``, CoM at ``r_c`` (body frame) and inertia ``I_O`` about the body
    origin (eqs. 19-20 in these frames; :mod:`sensitube.robots.tilthex.model` derives them):

    .. math::

        M = \begin{bmatrix} m I & -m R [r_c]_\times \\ m [r_c]_\times R^T & I_O \end{bmatrix},
        \qquad
        h = \begin{bmatrix} m R\,\omega\times(\omega\times r_c) + m g e_3 \\
            \omega \times I_O \omega + m g\, r_c \times R^T e_3 \end{bmatrix}.
    """
    S = skew(r_c)
    top = ca.horzcat(m * ca.DM.eye(3), -m * ca.mtimes(R, S))
    bottom = ca.horzcat(m * ca.mtimes(S, R.T), I_O)
    force = m * ca.mtimes(R, ca.cross(w, ca.cross(w, r_c))) + m * gravity * _E3
    moment = ca.cross(w, ca.mtimes(I_O, w)) + m * gravity * ca.cross(r_c, ca.mtimes(R.T, _E3))
    return ca.vertcat(top, bottom), ca.vertcat(force, moment)
