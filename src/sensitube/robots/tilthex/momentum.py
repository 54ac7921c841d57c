r"""The Tilthex's generalised momentum in closed form, for the momentum observer of the
residual study (:mod:`sensitube.observers.momentum`, where the derivation is).

:func:`momentum_function` is :math:`(q, u, p) \mapsto (p_g, \sigma)` with
:math:`p_g = M(q)\nu` and :math:`\sigma = F u - h + \dot M\nu`, where on :math:`SO(3)`

.. math::

    \dot M \nu = \begin{bmatrix} -m R\,\big(\omega \times (r_c \times \omega)\big) \\
             -m\, r_c \times \big(\omega \times R^T \dot p\big) \end{bmatrix}

(:math:`M, h, F` of :mod:`.model`, eq. 20). The Tilthex gives it to the study as its
observer model (:meth:`sensitube.robots.tilthex.robot.TilthexRobot.residual_defaults`);
any other rigid body gets the same terms by automatic differentiation
(:func:`sensitube.observers.momentum.rigid_body_momentum`).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca

from . import model as tilthex
from .model import NOMINAL_MODEL, TilthexModel

__all__ = ["momentum_function"]


@lru_cache(maxsize=8)
def momentum_function(model: TilthexModel = NOMINAL_MODEL) -> ca.Function:
    """``(q (18), u (6), p (22)) -> (p_g (6), sigma (6))`` of ``model`` (the module
    docstring)."""
    q = ca.SX.sym("q", tilthex.N_STATES)
    u = ca.SX.sym("u", tilthex.N_INPUTS)
    p = ca.SX.sym("p", tilthex.N_PARAMETERS)
    R = ca.reshape(q[3:12], 3, 3)
    v, w = q[12:15], q[15:18]
    m, r_c = p[0], p[1:4]
    nu = ca.vertcat(v, w)
    momentum = ca.mtimes(tilthex.mass_matrix(q, p, model=model), nu)
    m_dot_nu = ca.vertcat(-m * ca.mtimes(R, ca.cross(w, ca.cross(r_c, w))),
                          -m * ca.cross(r_c, ca.cross(w, ca.mtimes(R.T, v))))
    sigma = (ca.mtimes(tilthex.input_wrench_matrix(q, p, model=model), u)
             - tilthex.bias_wrench(q, p, model=model) + m_dot_nu)
    return ca.Function("momentum_terms", [q, u, p], [momentum, sigma], ["q", "u", "p"],
                       ["p_g", "sigma"])
