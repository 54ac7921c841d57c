"""The MPC's solves: IPOPT's solvers (the first plan to convergence, the in-flight
real-time iterations within the budget), the screening of the entries near active, the
feasibility margin that accepts a plan, and the offsets of the second-order tubes
(docs/mpc.md, "Real-time iteration"). Mixed into :class:`~sensitube.planning.mpc.RobustMPC`.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._engine.errors import KernelUnavailable
from .._engine.kernels import compiled
from .compiled_nlp import nlp_functions
from .horizon_nlp import _held_functions
from .problem import DEFAULT_OPTIONS, WARM_START_OPTIONS
from .tube_order import propagation_options

__all__ = ["FIRST_OPTIONS", "RTI_OPTIONS"]

#: IPOPT options of an in-flight solve, over :data:`~sensitube.planning.problem.DEFAULT_OPTIONS`
#: and :data:`~sensitube.planning.problem.WARM_START_OPTIONS` (``max_iter`` and
#: ``max_cpu_time`` come from :class:`~sensitube.planning.mpc.RobustMPC`).
RTI_OPTIONS = {"tol": 1e-4, "acceptable_tol": 1e-3, "acceptable_iter": 1,
               "limited_memory_max_history": 6, "accept_every_trial_step": "yes",
               "max_soc": 0}
#: IPOPT options of the first plan (before take-off, to convergence).
FIRST_OPTIONS = {"tol": 1e-6, "max_iter": 300}
#: The sizes of the screened in-flight NLPs (constraint entries; more near-active
#: entries than the largest: all of them).
_SIZE_CLASSES = (64, 128, 256, 512)


class _InFlightSolves:
    """The solvers and the margins of :class:`~sensitube.planning.mpc.RobustMPC`."""

    def _solver(self, kind: str):
        """The IPOPT solver of ``kind`` (``"first"``: cold, to convergence; ``"rti"``:
        warm, ``max_iter`` iterations within the budget), built once."""
        if kind not in self._solvers:
            nlp = self.nlp()
            row_scales = self._row_scales()
            kept = self._kept(kind)
            if kind.startswith("rti:"):  # a held subset of this size (self._held)
                size = int(kind[4:])
                kept = np.arange(size)
                self._held[size] = {"size": size, "entries": None}
                functions = _held_functions(nlp, self._cost_scale or 1.0, row_scales,
                                            self._held[size])
            else:
                functions = nlp_functions(nlp, self._cost_scale or 1.0, row_scales, kept)
            if kind == "first":
                options = dict(DEFAULT_OPTIONS, **FIRST_OPTIONS)
            else:
                options = {**DEFAULT_OPTIONS, **WARM_START_OPTIONS, **RTI_OPTIONS,
                           "max_iter": self.max_iter, "max_cpu_time": 0.9 * self.budget_s}
            z, p = ca.MX.sym("c", nlp.n_z), ca.MX.sym("p", kept.size)
            settings = {"ipopt": options, "print_time": False, "calc_lam_p": False,
                        "grad_f": functions["grad_f"], "jac_g": functions["jac_g"]}
            solver = ca.nlpsol(f"mpc_{kind.replace(':', '_')}_"
                               f"{'robust' if self.robust else 'nominal'}", "ipopt",
                               {"x": z, "f": functions["f"](z, p), "g": functions["g"](z, p),
                                "p": p}, settings)
            self._solvers[kind] = (solver, functions)  # the callbacks live with the solver
        return self._solvers[kind][0]

    def _fixed_steps(self, kind: str) -> int:
        """Grid times after the first that no decision of a ``kind`` solve can change:
        none for the first plan; in flight, those up to the anchor, ``replan_period``
        after the measurement (the reference there is the flown one, and so is the state
        at the anchor)."""
        return 0 if kind == "first" else self.fixed_steps

    def _kept(self, kind: str) -> np.ndarray:
        """The entries of the grid-major constraints (``t_1 .. t_N``) a ``kind`` solve
        holds: those that depend on the decisions."""
        rows = len(self.row_names)
        return np.arange(self._fixed_steps(kind) * rows, self.n_steps * rows)

    def _margin(self, z, offsets, kind: str = "rti") -> float:
        """The smallest tightened slack of the rows a ``kind`` solve holds, in units of
        each row's scale, at ``z`` with the data set (:attr:`last_binding` names its row
        and grid time)."""
        evaluation = self.nlp().evaluate(z)
        slacks = evaluation["slacks"][:, 1:] - offsets.reshape(self.n_steps, -1).T
        skip = self._fixed_steps(kind)
        scaled = (slacks / self._row_scales()[:, None])[:, skip:]
        if not scaled.size:
            return math.inf
        row, k = np.unravel_index(np.argmin(scaled), scaled.shape)
        self.last_binding = (self.row_names[row], (1 + skip + k) * self.problem.dt)
        value = float(scaled[row, k])
        return value if math.isfinite(value) else -math.inf

    def _unheld_violated(self, z, offsets) -> bool:
        """Whether an entry the last screened solve left out is violated at ``z``."""
        evaluation = self.nlp().evaluate(z)
        slacks = (evaluation["slacks"][:, 1:] - offsets.reshape(self.n_steps, -1).T) \
            / self._row_scales()[:, None]
        scaled = slacks.T.reshape(-1)
        unheld = np.setdiff1d(self._kept("rti"), self._screened)
        return bool(np.any(scaled[unheld] < -self.feasibility_tol))

    def _run(self, kind, z0, lam0, offsets, screen: bool = True):
        """IPOPT from ``z0`` and the multipliers ``lam0`` (every grid entry, or
        ``None``); returns ``(z, lam, stats)`` with ``lam`` on every entry (zero on
        those the solve does not hold). An in-flight solve holds the entries of
        ``screen_slack`` (``screen=False``: all)."""
        kept = self._kept(kind)
        self._screened = None
        if kind == "rti" and self.screen_slack is not None and screen:
            # the entries near active at the start (the data are set and z0 evaluated:
            # the warm margin), padded to a size class with the next-smallest slacks
            evaluation = self.nlp().evaluate(z0)
            slacks = (evaluation["slacks"][:, 1:] - offsets.reshape(self.n_steps, -1).T) \
                / self._row_scales()[:, None]
            scaled = slacks.T.reshape(-1)[kept]
            near = int(np.count_nonzero(scaled < self.screen_slack))
            size = next((c for c in _SIZE_CLASSES if c >= near), kept.size)
            if size < kept.size:
                kept = np.sort(kept[np.argpartition(scaled, size - 1)[:size]])
                kind = f"rti:{size}"
                self._solver(kind)
                self._held[size]["entries"] = self._screened = kept
        solver = self._solver(kind)
        arguments = dict(x0=z0, lbg=0.0, ubg=np.inf, p=offsets[kept])
        if lam0 is not None:
            arguments["lam_g0"] = lam0[kept]
        result = solver(**arguments)
        stats = solver.stats()
        lam = np.zeros(offsets.size)
        lam[kept] = np.array(result["lam_g"]).reshape(-1)
        return np.array(result["x"]).reshape(-1), lam, stats

    def _coefficient_rows(self, z, fixed) -> np.ndarray:
        """The ``(n, n_free)`` coefficients: ``fixed``'s rows with the free ones from ``z``."""
        rows = np.array(fixed, dtype=float, copy=True)
        rows[self.free] = np.asarray(z, dtype=float).reshape(self.free.size, self.n_free)
        return rows

    # ------------------------------------------------------------------ order 2
    @property
    def _second_order(self) -> bool:
        return self.robust and self.problem.tube_order == 2

    def _row_epsilons(self) -> np.ndarray:
        """Each row's smoothing ``epsilon`` ``(rows, 1)``."""
        rows = self.n_obstacles * self.n_body_points
        epsilons = [self.problem._row_epsilons()[:, 0]] if self.problem.row_names else []
        return np.concatenate(epsilons + [np.full(rows, self.distance_epsilon)])[:, None]

    def _horizon_signals(self) -> tuple[ca.Function, ca.Function, ca.Function]:
        """``(reference, stages, node)``: the horizon's reference ``r(w, z)`` from one
        stage's data, the three stage references of a step from its data ``w3``, and
        the rows' signals ``s(x, v, z, p)`` at a node (the problem's outputs, the inputs,
        the obstacle distances, in the order of the row matrices)."""
        if "signals" in self._solvers:
            return self._solvers["signals"]
        problem, system = self.problem, self.problem.system
        n_x, n_q, n_p = system.n_x, system.n_q, system.n_p
        n_ref = self._reference_data_size
        p_n = ca.DM(problem.p_nominal)
        z, w3 = ca.SX.sym("c", self.n_z), ca.SX.sym("w", 3 * n_ref)
        x, p = ca.SX.sym("x", n_x), ca.SX.sym("p", n_p)
        v = ca.SX.sym("v", n_ref + 3 * self.n_obstacles)
        w1 = ca.SX.sym("w", n_ref)
        reference = ca.Function("mpc_reference", [w1, z], [self._reference_expression(w1, z)])
        stages = ca.Function("mpc_stages", [w3, z], [ca.vertcat(
            *(reference(w3[i * n_ref:(i + 1) * n_ref], z) for i in range(3)))])
        r = reference(v[:n_ref], z)
        signals = [c.derivatives(x[:n_q], p)[0] for c in problem._outputs]
        if problem._inputs is not None:
            signals.append(system.control_law(x, r, p_n))
        signals.append(self._distance_terms()(x[:n_q], p, v[n_ref:])[0])
        node = ca.Function("signals", [x, v, z, p], [ca.vertcat(*signals)])
        self._solvers["signals"] = (reference, stages, node)
        return self._solvers["signals"]

    def _hessian_function(self) -> ca.Function:
        r"""``(x0, W, V, z) -> H``: the second-order sensitivities
        :math:`\partial^2 s_k/\partial\gamma^2` of every signal (the problem's outputs,
        the inputs, the obstacle distances) at the horizon's nodes over the kept columns,
        by CasADi's forward-over-forward AD of the nominal recursion with the plant at
        :math:`p_n + \Delta p` and the state at :math:`x_0 + \Delta x_0` (the controller
        keeps :math:`p_n`, as in every sensitivity): the path of a system without the
        second-order kernel (:meth:`_horizon_hessians`)."""
        if "hessian" in self._solvers:
            return self._solvers["hessian"]
        problem, system, N = self.problem, self.problem.system, self.n_steps
        m, n_x, n_q, n_p = problem.columns.size, system.n_x, system.n_q, system.n_p
        _, stage_references, node = self._horizon_signals()
        p_n = ca.DM(problem.p_nominal)
        z, w3 = ca.SX.sym("c", self.n_z), ca.SX.sym("w", 3 * self._reference_data_size)
        x, p = ca.SX.sym("x", n_x), ca.SX.sym("p", n_p)
        step = ca.Function("step", [x, w3, z, p],
                           [system.step_function(x, stage_references(w3, z), p, p_n,
                                                 problem.dt)])
        x0, W = ca.MX.sym("x0", n_x), ca.MX.sym("W", w3.numel(), N)
        V = ca.MX.sym("V", node.size1_in(1), N + 1)
        Z, d = ca.MX.sym("z", self.n_z), ca.MX.sym("d", m)
        P, full = self._column_maps()
        start = x0 + ca.mtimes(ca.DM(full), d)
        plant = p_n + ca.mtimes(ca.DM(P), d)
        X = step.mapaccum("steps", N)(start, W, ca.repmat(Z, 1, N), ca.repmat(plant, 1, N))
        S = node.map(N + 1)(ca.horzcat(start, X), V, ca.repmat(Z, 1, N + 1),
                            ca.repmat(plant, 1, N + 1))
        J = ca.jacobian(ca.vec(S), d)
        H = ca.jacobian(ca.vec(J), d)
        H = ca.substitute(H, d, ca.DM.zeros(m))
        self._solvers["hessian"] = ca.Function("horizon_hessians", [x0, W, V, Z], [H])
        return self._solvers["hessian"]

    def _column_maps(self) -> tuple[np.ndarray, np.ndarray]:
        r"""``(P, Q)``: :math:`\partial p/\partial\gamma` ``(n_p, m)`` and
        :math:`\partial x_0/\partial\gamma` ``(n_x, m)`` over the kept columns."""
        problem, system = self.problem, self.problem.system
        n_p, n_q = system.n_p, system.n_q
        kept_p = problem.columns[problem.columns < n_p]
        P = np.zeros((n_p, problem.columns.size))
        P[kept_p, np.arange(kept_p.size)] = 1.0
        full = np.zeros((system.n_x, system.n_gamma))
        full[:n_q, n_p:] = np.eye(n_q)
        return P, full[:, problem.columns]

    def _stage_references(self) -> ca.Function:
        """``(W, z) -> R``: the stage references ``(3 n_r, N)`` of the horizon's steps
        from their data (:meth:`_horizon_signals`, mapped over the steps)."""
        if "stage_references" not in self._solvers:
            self._solvers["stage_references"] = self._horizon_signals()[1].map(self.n_steps)
        return self._solvers["stage_references"]

    def _node_hessians(self) -> ca.Function:
        r"""``(x, v, z, p, S, H_x) -> H_s``: a node's signal Hessians
        :math:`s_x H_x + [S; P]^T \nabla^2 s\, [S; P]` (``H_s`` and ``H_x`` flattened,
        row-major ``(rows, m, m)``) from the state's first- and second-order sensitivities
        :math:`S`, :math:`H_x` over the kept columns, :math:`P = \partial p/\partial\gamma`:
        the chain rule of :math:`s(x(\gamma), p(\gamma))` to second order, by CasADi's
        forward-over-forward AD of the node alone."""
        if "node_hessians" in self._solvers:
            return self._solvers["node_hessians"]
        system, m = self.problem.system, self.problem.columns.size
        node = self._horizon_signals()[2]
        x, v = ca.SX.sym("x", system.n_x), ca.SX.sym("v", node.size1_in(1))
        z, p = ca.SX.sym("c", self.n_z), ca.SX.sym("p", system.n_p)
        S, Hx = ca.SX.sym("S", system.n_x, m), ca.SX.sym("Hx", system.n_x, m * m)
        d = ca.SX.sym("d", m)
        P = ca.DM(self._column_maps()[0])
        signal = node(x + ca.mtimes(S, d), v, z, p + ca.mtimes(P, d))
        rows = signal.numel()
        second = ca.jacobian(ca.jacobian(signal, d), d)  # row a rows + i: d2 s_i / dd_a dd
        curvature = ca.horzcat(*(second[a * rows:(a + 1) * rows, :] for a in range(m)))
        curvature = ca.substitute(curvature, d, ca.DM.zeros(m))
        chained = ca.mtimes(ca.jacobian(node(x, v, z, p), x), Hx)  # (rows, m m), row-major
        total = curvature + chained
        function = ca.Function("mpc_node_hessians", [x, v, z, p, S, Hx],
                               [ca.vec(total.T)]).map(self.n_steps + 1)
        if self.compile is not False:  # CasADi's generated C: its VM takes ~45 ms a call
            try:
                function = compiled(function)
            except KernelUnavailable:
                if self.compile:
                    raise
        self._solvers["node_hessians"] = function
        return function

    def _horizon_hessians(self, z, kernel: bool | None = None) -> np.ndarray:
        r"""``H (N+1, rows, m, m)``: :math:`\partial^2 s_k/\partial\gamma^2` of every
        signal at the horizon's nodes, with the data set, at the free coefficients ``z``.

        Through the closed loop's second-order kernel when it has one: ``propagate(...,
        order=2)`` from the horizon's start over the kept columns, its reference the
        horizon's at ``z``, then each node's chain rule (:meth:`_node_hessians`); else
        (or with ``kernel=False``) :meth:`_hessian_function`. Both are exact for the RK4
        scheme."""
        nlp, problem, N = self.nlp(), self.problem, self.n_steps
        system, m = problem.system, problem.columns.size
        x0, W, V = nlp._data["nominal"]
        W, V = W[:N], V[:N + 1]
        rows = self._row_matrices()[0].shape[1]
        if kernel is None:
            kernel = system._pair_kernel() is not None
        if not kernel:
            H = np.array(self._hessian_function()(x0, W.T, V.T, z))
            return H.reshape(m, N + 1, rows, m).transpose(1, 2, 0, 3)
        stages = self._stage_references()(W.T, z).full().T
        n_q = system.n_q
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        run = system.propagate(x0[:n_q], problem.p_nominal, stages, problem.dt, N, xi0=x0[n_q:],
                               **propagation_options(problem.columns, system.n_p, 2))
        gamma = np.concatenate([np.concatenate([run.Pi, run.Psi], axis=-1),
                                np.concatenate([run.Pi_xi, run.Psi_xi], axis=-1)], axis=1)
        S = gamma[..., problem.columns]                                # (N+1, n_x, m)
        Hx = np.concatenate([run.state_hessian, run.xi_hessian], axis=1)  # tracked, sorted
        X = np.concatenate([run.q, run.xi], axis=1)
        steps = N + 1

        def side_by_side(per_node):  # (steps, r, c) -> (r, steps c), as a map takes it
            return np.concatenate(list(per_node), axis=1)

        H = self._node_hessians()(
            X.T, V.T, np.repeat(np.asarray(z, dtype=float).reshape(-1, 1), steps, axis=1),
            np.repeat(problem.p_nominal[:, None], steps, axis=1), side_by_side(S),
            side_by_side(Hx.reshape(steps, system.n_x, m * m)))
        return H.full().T.reshape(steps, rows, m, m)

    def _second_order_offsets(self, z) -> np.ndarray:
        r"""The order-2 term :math:`\beta` of every row at ``t_1 .. t_N`` (grid-major)
        with the data set, at the free coefficients ``z``: the set's bound on
        :math:`\tfrac12|\Delta\gamma^T H \Delta\gamma|`
        (:meth:`Uncertainty._second_order_radius`), the offsets of the next solve."""
        problem = self.problem
        H = self._horizon_hessians(z)
        beta = problem.uncertainty._second_order_radius(H, problem.columns, None)
        E = self._row_matrices()[2]
        return (beta[1:] @ E.T).reshape(-1)
