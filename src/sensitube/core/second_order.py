r"""Second-order closed-loop sensitivities: the variational closed loop.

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

A sampled-data loop (:class:`~sensitube.core.discretisation.SampledData`) reads the
discrete first-order recursion :math:`(x_k, S_k) \mapsto (x_{k+1}, S_{k+1})` the same
way: the plant :math:`(f, f_q S_q + f_u\Theta + f_p E)` is integrated over the period
with :math:`U = (u, \Theta)` held, the sensor is :math:`Y = (m,\ m_q S_q + m_u\Theta +
m_p E)` and the controller's memory :math:`\Xi_{k+1} = (g_d,\ g_{d,q} S_q + g_{d,\xi}
S_\xi + g_{d,u}\Theta + g_{d,y} S_y)`, a sampled-data loop of the same period, integrator
and sub-steps.

The variational loop is stepped with the scheme of ``system`` (the same
:attr:`~sensitube.ClosedLoopSystem.discretisation`). An explicit Runge-Kutta or Euler
step of the variational equations is the derivative of that step of the closed loop, so
its step is the step of the first-order recursion that
:meth:`ClosedLoopSystem.propagate` takes, and its own first-order sensitivities are the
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

from .._engine.pairs import unpack_pairs
from .errors import DivergenceError, first_non_finite

__all__ = ["VariationalLoop", "propagate_second_order", "second_order_fields",
           "variational_loop"]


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
        self.sampled = system.discretisation.sampled
        self.n_y = system.n_y * (1 + m)
        if n_xi and not self.sampled:
            xidot = system.closed_loop(x, r, p, p)[n_q:]
            #: ``(q, xi, r, p_n) -> (g, g_q, g_xi)``.
            self._update = ca.Function("controller_jacobians", [q, xi, r, p],
                                       [xidot, ca.jacobian(xidot, q), ca.jacobian(xidot, xi)])
        elif n_xi:
            y = system.measurement(q, u, p)
            #: ``(q, u, p) -> (m, m_q, m_u, m_p)``.
            self._measure = ca.Function("measurement_jacobians", [q, u, p],
                                        [y, ca.jacobian(y, q), ca.jacobian(y, u),
                                         ca.jacobian(y, p)])
            y_in = kind.sym("y", system.n_y)
            xi_next = system.controller_update(q, xi, u, y_in, r, p)
            #: ``(q, xi, u, y, r, p_n) -> (g_d, g_d_q, g_d_xi, g_d_u, g_d_y)``.
            self._update = ca.Function(
                "update_jacobians", [q, xi, u, y_in, r, p],
                [xi_next, ca.jacobian(xi_next, q), ca.jacobian(xi_next, xi),
                 ca.jacobian(xi_next, u), ca.jacobian(xi_next, y_in)])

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

    def measurement(self, Q, U, p):
        """The sensor of a sampled-data loop: :math:`(m,\\ m_q S_q + m_u\\Theta + m_p E)`."""
        q, S_q = self._split(Q, self.system.n_q)
        u, Theta = self._split(U, self.system.n_u)
        y, m_q, m_u, m_p = self._measure(q, u, p)
        S_y = ca.mtimes(m_q, S_q) + ca.mtimes(m_u, Theta)
        if self.system.n_p:
            S_y = S_y + ca.mtimes(m_p, self._E)
        return ca.vertcat(y, ca.vec(S_y))

    def controller_update(self, Q, XI, U, Y, r, p_n):
        """The memory of a sampled-data controller: :math:`(g_d,\\ g_{d,q} S_q +
        g_{d,\\xi} S_\\xi + g_{d,u}\\Theta + g_{d,y} S_y)`."""
        q, S_q = self._split(Q, self.system.n_q)
        xi, S_xi = self._split(XI, self.system.n_xi)
        u, Theta = self._split(U, self.system.n_u)
        y, S_y = self._split(Y, self.system.n_y)
        g, g_q, g_xi, g_u, g_y = self._update(q, xi, u, y, r, p_n)
        S_next = ca.mtimes(g_q, S_q) + ca.mtimes(g_xi, S_xi) + ca.mtimes(g_u, Theta)
        if self.system.n_y:
            S_next = S_next + ca.mtimes(g_y, S_y)
        return ca.vertcat(g, ca.vec(S_next))

    def keywords(self) -> dict:
        """The :class:`~sensitube.ClosedLoopSystem` keywords of the loop besides its
        callables ``dynamics``, ``control`` and sizes: its controller state's callables
        and the discretisation of ``system``."""
        keywords = dict(self.system.discretisation.keywords())
        if self.system.n_xi and self.sampled:
            keywords["controller_update"] = self.controller_update
            if self.system.n_y:
                keywords.update(measurement=self.measurement, n_y=self.n_y)
        elif self.system.n_xi:
            keywords["controller_dynamics"] = self.controller_dynamics
        return keywords

    # ------------------------------------------------------------------ seeds, results
    def initial_state(self, x0: np.ndarray) -> np.ndarray:
        r"""The loop's initial state from ``x0 = (q_0, \xi_0)``: :math:`Q_0 = (q_0,
        \mathrm{vec}\,S_q(0))` and :math:`\Xi_0 = (\xi_0, 0)`: :math:`S_q(0)` is 1 in row
        ``columns_q[j]`` of initial-state column ``j`` (:math:`\Psi(0) = I`), else 0."""
        n_q, n = self.system.n_q, self.columns_p.size
        S0 = np.zeros((n_q, self.m))
        S0[self.columns_q, n + np.arange(self.columns_q.size)] = 1.0
        return np.concatenate([x0[:n_q], S0.T.reshape(-1), x0[n_q:],
                               np.zeros(self.system.n_xi * self.m)])

    def unpack(self, X: np.ndarray, U: np.ndarray, dX: np.ndarray, dU: np.ndarray) -> dict:
        """The fields of a :class:`~sensitube.Trajectory` of ``system`` (see
        :func:`second_order_fields`) from the variational loop's nominal ``X (N+1, n_x')``,
        ``U (N+1, n_u')`` and tracked sensitivity columns ``dX (N+1, n_x', m)``,
        ``dU (N+1, n_u', m)``: its nominal holds the first-order sensitivities, its
        sensitivities the second-order ones (symmetrised)."""
        system, m = self.system, self.m
        steps = X.shape[0]

        def split(values, sensitivities, rows):
            first = values[:, rows:].reshape(steps, m, rows).transpose(0, 2, 1)
            second = sensitivities[:, rows:].reshape(steps, m, rows, m).transpose(0, 2, 1, 3)
            return values[:, :rows], first, 0.5 * (second + second.transpose(0, 1, 3, 2))

        plant, controller = slice(0, self.n_q), slice(self.n_q, None)
        q, S_q, H_q = split(X[:, plant], dX[:, plant], system.n_q)
        xi, S_xi, H_xi = split(X[:, controller], dX[:, controller], system.n_xi)
        u, S_u, H_u = split(U, dU, system.n_u)
        return second_order_fields(
            system, self.columns_p, self.columns_q, np.concatenate([q, xi], axis=1), u,
            np.concatenate([S_q, S_xi], axis=1), S_u, np.concatenate([H_q, H_xi], axis=1), H_u)


def second_order_fields(system, columns_p: np.ndarray, columns_q: np.ndarray, X, U, dX, dU,
                        HX, HU) -> dict:
    """The fields of a :class:`~sensitube.Trajectory` of ``system`` from the nominal
    ``X (N+1, n_x)`` (state, then controller state) and ``U (N+1, n_u)``, the tracked
    first-order columns ``dX (N+1, n_x, m)``, ``dU (N+1, n_u, m)`` (parameters
    ``columns_p``, then initial states ``columns_q``) and the second-order ones
    ``HX (N+1, n_x, m, m)``, ``HU (N+1, n_u, m, m)``: the first-order sensitivities over
    all of γ (untracked columns zero) and the second-order ones over the tracked columns
    alone, with ``hessian_columns`` their indices in γ (first order alone when ``HX`` is
    ``None``)."""
    n_q, n_p = system.n_q, system.n_p
    steps = X.shape[0]
    columns = np.concatenate([columns_p, n_p + columns_q])

    def full(tracked):
        spread = np.zeros(tracked.shape[:2] + (n_p + n_q,))
        spread[:, :, columns] = tracked
        return spread

    S_x, S_u = full(dX.reshape(steps, X.shape[1], columns.size)), full(dU)
    fields = dict(
        q=X[:, :n_q], xi=X[:, n_q:], u=U,
        Pi=S_x[:, :n_q, :n_p], Psi=S_x[:, :n_q, n_p:], Pi_xi=S_x[:, n_q:, :n_p],
        Psi_xi=S_x[:, n_q:, n_p:], Theta=S_u[..., :n_p], Phi=S_u[..., n_p:],
    )
    if HX is None:
        return fields
    return dict(fields, state_hessian=HX[:, :n_q], xi_hessian=HX[:, n_q:], input_hessian=HU,
                hessian_columns=columns)


def variational_loop(system, columns_p: np.ndarray, columns_q: np.ndarray) -> VariationalLoop:
    """The :class:`VariationalLoop` of ``system`` for these tracked columns, with a closed
    loop of the same class as ``closed_loop`` evaluated by CasADi (kept on ``system`` per
    layout): the second-order path without a kernel."""
    loops = system.__dict__.setdefault("_variational_loops", {})
    key = (columns_p.tobytes(), columns_q.tobytes())
    if key not in loops:
        loop = VariationalLoop(system, columns_p, columns_q)
        loop.closed_loop = type(system)(
            loop.dynamics, loop.control, loop.n_q, loop.n_u, system.n_p, system.n_r,
            n_xi=loop.n_xi, compile=False, **loop.keywords())
        loops.setdefault(key, loop)
    return loops[key]


def propagate_second_order(system, x0, p, stages, dt, n_steps, columns_p, columns_q,
                           submit=None, parts: int = 1, packed: bool = False):
    """The fields of a :class:`~sensitube.Trajectory` of order 2 (:func:`second_order_fields`)
    from one run of ``system`` from ``x0 = (q0, xi0)``: through its second-order kernel
    (:class:`~sensitube._engine.pairs.PairKernel`, the pair vectors split into ``parts``
    calls by ``submit``), or its variational loop through CasADi. Raises
    :class:`~sensitube.DivergenceError` at the first non-finite value.

    ``packed=True`` (the kernel only) returns ``(fields, (PX, PU))`` instead: fields of
    order 1 and the second-order columns packed, ``(N+1, n_x | n_u, m (m + 1) / 2)``
    (:meth:`~sensitube._engine.pairs.PairKernel.packed`), which the tubes bound without
    unpacking them."""
    kernel = system._pair_kernel()
    if kernel is None:
        if packed:
            raise ValueError("packed second-order sensitivities need the second-order kernel")
        loop = variational_loop(system, columns_p, columns_q)
        return loop.unpack(*loop.closed_loop._propagate_columns(
            loop.initial_state(x0), p, stages, dt, n_steps, loop.columns_p, loop.columns_q))
    seeds = system._seeds_for(columns_p, columns_q)
    bad, (X, U, dX, dU, PX, PU) = kernel.packed(x0, stages, p, dt, n_steps, seeds.S0,
                                                seeds.pseed, submit, parts)
    if bad >= 0:  # rows up to the bad step are written: name what went wrong there
        error = first_non_finite({"state": X[None, : bad + 1],
                                  "state sensitivity": dX[None, : bad + 1],
                                  "second-order state sensitivity": PX[None, : bad + 1],
                                  "input": U[None, : bad + 1],
                                  "input sensitivity": dU[None, : bad + 1],
                                  "second-order input sensitivity": PU[None, : bad + 1]},
                                 dt, False)
        raise error if error is not None else DivergenceError(bad, bad * dt)
    if packed:
        fields = second_order_fields(system, columns_p, columns_q, X, U, dX, dU, None, None)
        return fields, (PX, PU)
    m = dX.shape[-1]
    return second_order_fields(system, columns_p, columns_q, X, U, dX, dU,
                               unpack_pairs(PX, m), unpack_pairs(PU, m))
