r"""Second-order closed-loop sensitivities: the variational closed loop (issue 21).

The first-order sensitivities :math:`S = \partial x/\partial\gamma` of Sect. II obey,
column by column, the variational equations (eqs. 5, 8, 12)

.. math::

    \dot S_q = f_q S_q + f_u \Theta + f_p E, \qquad
    \dot S_\xi = g_q S_q + g_\xi S_\xi, \qquad
    \Theta = h_q S_q + h_\xi S_\xi,

with :math:`E = \partial p/\partial\gamma` (a column of the identity for a parameter
column, zero for an initial-state column). Read as dynamics, they are a closed loop of
their own: a *plant* with state :math:`Q = (q, S_q)`, input :math:`U = (u, \Theta)` and
the true parameters :math:`p`, and a *controller* with state :math:`\Xi = (\xi, S_\xi)`
and law :math:`U = (h, h_q S_q + h_\xi S_\xi)` at the nominal :math:`p_n`.
:class:`VariationalLoop` builds it for the tracked columns of γ. It has the structure
of eq. (1-3), so :class:`~sensitube.ClosedLoopSystem` integrates it with the same
scheme, the same generated kernels and the same CasADi fallback as any robot.

Its RK4 step is, stage by stage, the RK4 step of the first-order recursion that
:meth:`ClosedLoopSystem.propagate` takes, so its own first-order sensitivities are the
exact derivatives of :math:`S_k` with respect to γ for the discrete scheme: with
:math:`\partial S_0/\partial\gamma = 0` and :math:`\partial Q_0/\partial q_{0,b} =
e_b`, the column :math:`b` of :math:`\partial S_q[:, a]/\partial\gamma` is

.. math::  \frac{\partial^2 q}{\partial\gamma_a \partial\gamma_b}(t_k),

and likewise for :math:`\xi` and :math:`u` (the second-order input sensitivity
:math:`\partial^2 u/\partial\gamma^2 = h_{xx}[S_a, S_b] + h_x\,\partial^2 x/\partial\gamma_a
\partial\gamma_b` is the derivative of :math:`\Theta`). The cost is that of the
first-order propagation of a closed loop with :math:`(1 + m)` times the states, for the
:math:`m` tracked columns: it grows with the columns that have a non-zero bound only.
The result is symmetric in :math:`(a, b)` up to round-off; it is returned symmetrised.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["VariationalLoop"]


class VariationalLoop:
    r"""The closed loop of the first-order variational equations of ``system`` for the
    tracked columns (``columns_p`` of the parameters, then ``columns_q`` of the initial
    state): the callables and sizes of a :class:`~sensitube.ClosedLoopSystem` (see the
    module docstring), how its initial state is seeded and how its propagated
    sensitivities unpack into the second-order sensitivities of ``system``.

    The layouts, column-major as CasADi's ``vec``: :math:`Q = (q, \mathrm{vec}\,S_q)`,
    :math:`\Xi = (\xi, \mathrm{vec}\,S_\xi)` and :math:`U = (u, \mathrm{vec}\,\Theta)`,
    each sensitivity ``rows x m`` with the tracked columns in their order.
    """

    def __init__(self, system, columns_p: np.ndarray, columns_q: np.ndarray):
        self.system = system
        self.columns_p, self.columns_q = columns_p, columns_q
        self.m = m = columns_p.size + columns_q.size
        n_q, n_u, n_xi, n_p = system.n_q, system.n_u, system.n_xi, system.n_p
        self.n_q, self.n_u, self.n_xi = n_q * (1 + m), n_u * (1 + m), n_xi * (1 + m)
        E = np.zeros((n_p, m))
        E[columns_p, np.arange(columns_p.size)] = 1.0
        self._E = ca.DM(E)
        kind = system._kind
        q, u, p = kind.sym("q", n_q), kind.sym("u", n_u), kind.sym("p", n_p)
        xi, r = kind.sym("xi", n_xi), kind.sym("r", system.n_r)
        qdot = system.plant(q, u, p)
        #: ``(q, u, p) -> (f, f_q, f_u, f_p)``.
        self._plant = ca.Function("plant_jacobians", [q, u, p],
                                  [qdot, ca.jacobian(qdot, q), ca.jacobian(qdot, u),
                                   ca.jacobian(qdot, p)])
        x = ca.vertcat(q, xi)
        law = system.control_law(x, r, p)
        #: ``(q, xi, r, p_n) -> (h, h_q, h_xi)``.
        self._law = ca.Function("law_jacobians", [q, xi, r, p],
                                [law, ca.jacobian(law, q), ca.jacobian(law, xi)])
        if n_xi:
            xidot = system.closed_loop(x, r, p, p)[n_q:]
            #: ``(q, xi, r, p_n) -> (g, g_q, g_xi)``.
            self._update = ca.Function("controller_jacobians", [q, xi, r, p],
                                       [xidot, ca.jacobian(xidot, q), ca.jacobian(xidot, xi)])

    # ------------------------------------------------------------------ the loop
    def _split(self, vector, rows: int):
        """``(value (rows,), sensitivity (rows, m))`` of a stacked ``(value, vec S)``."""
        return vector[:rows], ca.reshape(vector[rows:], rows, self.m)

    def dynamics(self, Q, U, p):
        """The plant: :math:`(f,\\ f_q S_q + f_u\\Theta + f_p E)`."""
        q, S_q = self._split(Q, self.system.n_q)
        u, Theta = self._split(U, self.system.n_u)
        f, f_q, f_u, f_p = self._plant(q, u, p)
        dS = ca.mtimes(f_q, S_q) + ca.mtimes(f_u, Theta)
        if self.system.n_p:
            dS = dS + ca.mtimes(f_p, self._E)
        return ca.vertcat(f, ca.vec(dS))

    def control(self, Q, XI, r, p_n):
        """The law: :math:`(h,\\ h_q S_q + h_\\xi S_\\xi)` (eqs. 5 and 10)."""
        q, S_q = self._split(Q, self.system.n_q)
        xi, S_xi = self._split(XI, self.system.n_xi)
        h, h_q, h_xi = self._law(q, xi, r, p_n)
        Theta = ca.mtimes(h_q, S_q)
        if self.system.n_xi:
            Theta = Theta + ca.mtimes(h_xi, S_xi)
        return ca.vertcat(h, ca.vec(Theta))

    def controller_dynamics(self, Q, XI, r, p_n):
        """The controller's states: :math:`(g,\\ g_q S_q + g_\\xi S_\\xi)` (eqs. 5, 12)."""
        q, S_q = self._split(Q, self.system.n_q)
        xi, S_xi = self._split(XI, self.system.n_xi)
        g, g_q, g_xi = self._update(q, xi, r, p_n)
        return ca.vertcat(g, ca.vec(ca.mtimes(g_q, S_q) + ca.mtimes(g_xi, S_xi)))

    # ------------------------------------------------------------------ seeds, results
    def initial_state(self, q0: np.ndarray) -> np.ndarray:
        r""":math:`Q_0 = (q_0, \mathrm{vec}\,S_q(0))`: :math:`S_q(0)` is 1 in row
        ``columns_q[j]`` of initial-state column ``j`` (:math:`\Psi(0) = I`), else 0."""
        n_q, n = self.system.n_q, self.columns_p.size
        S0 = np.zeros((n_q, self.m))
        S0[self.columns_q, n + np.arange(self.columns_q.size)] = 1.0
        return np.concatenate([q0, S0.T.reshape(-1)])

    def unpack(self, X: np.ndarray, U: np.ndarray, dX: np.ndarray, dU: np.ndarray) -> dict:
        """The fields of a :class:`~sensitube.Trajectory` of ``system`` from the
        variational loop's nominal ``X (N+1, n_x')``, ``U (N+1, n_u')`` and tracked
        sensitivity columns ``dX (N+1, n_x', m)``, ``dU (N+1, n_u', m)``: the first-order
        sensitivities (from its nominal; untracked columns of γ zero) and the
        second-order ones over the tracked columns alone, ``(N+1, rows, m, m)`` with
        ``hessian_columns`` their indices in γ."""
        system, m = self.system, self.m
        n_q, n_xi, n_u, n_p = system.n_q, system.n_xi, system.n_u, system.n_p
        steps = X.shape[0]
        columns = np.concatenate([self.columns_p, n_p + self.columns_q])

        def split(values, sensitivities, rows):
            first = np.zeros((steps, rows, n_p + n_q))
            first[:, :, columns] = values[:, rows:].reshape(steps, m, rows).transpose(0, 2, 1)
            second = sensitivities[:, rows:].reshape(steps, m, rows, m).transpose(0, 2, 1, 3)
            return values[:, :rows], first, 0.5 * (second + second.transpose(0, 1, 3, 2))

        plant, controller = slice(0, self.n_q), slice(self.n_q, None)
        q, S_q, H_q = split(X[:, plant], dX[:, plant], n_q)
        xi, S_xi, H_xi = split(X[:, controller], dX[:, controller], n_xi)
        u, dU_dgamma, H_u = split(U, dU, n_u)
        return dict(
            q=q, xi=xi, u=u,
            Pi=S_q[..., :n_p], Psi=S_q[..., n_p:], Pi_xi=S_xi[..., :n_p], Psi_xi=S_xi[..., n_p:],
            Theta=dU_dgamma[..., :n_p], Phi=dU_dgamma[..., n_p:],
            state_hessian=H_q, xi_hessian=H_xi, input_hessian=H_u, hessian_columns=columns,
        )
