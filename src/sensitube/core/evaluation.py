r"""Running a :class:`~sensitube.ClosedLoopSystem`: :meth:`~Evaluation.propagate` (the
nominal and its sensitivities, eqs. 5, 8-12), :meth:`~Evaluation.tubes` and
:meth:`~Evaluation.simulate`, one run or a batch, through the C kernels or CasADi
(docs/concepts.md and docs/performance.md say how). :class:`Evaluation` is that part of
the system; both paths raise :class:`~sensitube.DivergenceError` at the first non-finite
state, input or sensitivity.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .._engine import toolchain
from .._engine.kernels import pool, tube_spec
from ._checks import as_batch, as_count, as_order, as_positive_float, as_vector
from .errors import DivergenceError, first_non_finite
from .second_order import propagate_second_order
from .trajectory import Trajectory
from .tubes import Tubes
from .uncertainty import uncertainty_for

__all__ = ["Evaluation"]


def _vector_or_batch(name: str, value, size: int) -> tuple[np.ndarray, bool]:
    """``(B, size)`` and whether batched: a ``(B, size)`` array with ``B > 1`` is a batch;
    anything else must be one vector of ``size`` entries (a row or column too)."""
    if np.ndim(value) == 2 and np.shape(value)[0] > 1 and np.shape(value)[1] == size:
        return as_batch(name, value, size)
    return as_vector(name, value, size)[None, :], False

#: How the tube kernel reduces a row for each set kind: sums of squares (2) or of
#: magnitudes (1), and whether the radius is the root of such a sum.
_ROW_NORMS = {"ellipsoid": (2, True), "box": (1, False)}

def _kernel_tube_plan(uncertainty):
    r"""The :func:`~sensitube._engine.kernels.tube_spec` of ``uncertainty`` for the tube
    kernel, or ``None`` for a set it does not reduce: one set over all of
    :math:`\gamma` takes the radius of the sum of both column groups (parameters,
    initial states); a product set adds the radii of its parts (eq. 17 per part for
    ellipsoids)."""
    first = uncertainty.set
    second = first if uncertainty.initial_state_set is None else uncertainty.initial_state_set
    if first not in _ROW_NORMS or second not in _ROW_NORMS:
        return None
    (norm_p, root_p), (norm_q, root_q) = _ROW_NORMS[first], _ROW_NORMS[second]
    return tube_spec(norm_p, norm_q, uncertainty.initial_state_set is None, root_p, root_q)

#: What a run costs in the batched tube kernel relative to a call of the single-run
#: kernel (measured on the Tilthex with AVX-512: about 0.8 ms against 1.0 ms of CPU).
_BATCHED_RUN_COST = 0.8

def _grouped_runs(batch: int, lanes: int) -> int:
    """How many of ``batch`` runs go through the batched tube kernel, whole groups of
    ``lanes`` first: a last, partly filled group only when it is cheaper than its runs
    one at a time (the results are the same either way)."""
    whole, rest = divmod(batch, lanes)
    return batch if rest > _BATCHED_RUN_COST * lanes else whole * lanes


class Evaluation:
    """``propagate``, ``tubes`` and ``simulate`` of :class:`~sensitube.ClosedLoopSystem`."""

    # ------------------------------------------------------------------ evaluation
    def _check_horizon(self, dt, n_steps):
        """``(dt, n_steps)`` checked; a sampled-data loop's ``dt`` must be its period."""
        dt = self.discretisation.check_step(as_positive_float("dt", dt))
        return dt, as_count("n_steps", n_steps)

    @staticmethod
    def _check_divergence(fields: dict, dt: float, batched: bool = False):
        """Raise :class:`DivergenceError` at the first non-finite value of ``fields``
        (quantity -> array ``(B, N+1, ...)``)."""
        error = first_non_finite(fields, dt, batched)
        if error is not None:
            raise error

    def _selection(self, name: str, value, size: int) -> np.ndarray:
        """Indices ``0 <= i < size`` from ``None`` (all), a boolean mask or indices."""
        if value is None:
            return np.arange(size)
        array = np.asarray(value)
        if array.dtype == bool:
            if array.shape != (size,):
                raise ValueError(f"{name} as a mask must have shape ({size},), got {array.shape}")
            return np.flatnonzero(array)
        if array.size and not np.issubdtype(array.dtype, np.integer):
            raise TypeError(f"{name} must be None, a boolean mask of length {size} or "
                            f"indices, got {array.dtype} values")
        indices = np.unique(array.astype(int).reshape(-1))
        if indices.size and (indices[0] < 0 or indices[-1] >= size):
            raise ValueError(f"{name} indices must lie in [0, {size}), got {indices.tolist()}")
        return indices

    def propagate(self, q0, p, reference, dt: float, n_steps: int, *, parameters=None,
                  initial_states=None, threads: int | None = None, order: int = 1,
                  xi0=None):
        """Integrate the nominal closed loop and all its sensitivities (eqs. 5, 8-12).

        The sensitivities are the exact derivatives of the discrete scheme
        (:attr:`discretisation`: RK4, Euler, or a sampled-data loop's map over one
        period), not of the ODE: those of :meth:`simulate` at the same ``dt``.

        Parameters
        ----------
        q0 : array (n_q,) or (B, n_q)
            Nominal initial state.
        p : array (n_p,) or (B, n_p)
            Nominal parameters, used by both the plant and the controller.
        reference : callable, array (N+1, n_r) or stage array (N, 3 n_r), or a batch
            The reference ``r(t)`` (see :meth:`reference_stages`); a batch is an array
            ``(B, N+1, n_r)`` or ``(B, N, 3 n_r)``, or a list of ``B`` references.
        dt : float
            Step in seconds; for a sampled-data loop its ``sample_period`` (a ValueError
            otherwise).
        n_steps : int
            Number of steps ``N``.
        parameters, initial_states : boolean mask, indices or None, keyword-only
            Which columns of ``Pi`` (parameters) and ``Psi`` (initial-state
            components) to compute; ``None`` (default) means all. The other columns of
            ``Pi, Pi_xi, Theta`` and ``Psi, Psi_xi, Phi`` are returned as zeros
            (including ``Psi(0)``). Tubes over bounds that are zero outside the tracked
            columns are unchanged, so ``parameters=bounds_p > 0`` and
            ``initial_states=bounds_q0 > 0`` make a tube computation cheaper.
        threads : int, optional, keyword-only
            Threads for a batch (default ``SENSITUBE_THREADS``, else the CPU count).
        order : {1, 2}, keyword-only
            ``1`` (default): the first-order sensitivities. ``2``: also the second-order
            ones, exact for the discrete scheme, through the variational loop of
            :mod:`sensitube.core.second_order` (the same kernels or CasADi fallback); its
            cost is that of a first-order propagation of a loop with ``1 + m`` times the
            states, ``m`` the tracked columns, so select them with ``parameters`` and
            ``initial_states``.
        xi0 : array (n_xi,) or (B, n_xi), keyword-only
            Initial controller state (default zeros); known, so
            :math:`\\Psi_\\xi(0) = 0`.

        Returns
        -------
        Trajectory, or a list of B of them for a batch
            With ``Pi (N+1, n_q, n_p)``, ``Psi (N+1, n_q, n_q)``, ``Theta (N+1, n_u, n_p)``,
            ``Phi (N+1, n_u, n_q)``, ``Pi_xi``, ``Psi_xi``; ``Pi(0) = 0``, ``Psi(0) = I``.
            With ``order=2`` also ``state_hessian (N+1, n_q, m, m)`` (d2q/dgamma2 over
            the ``m`` tracked columns of gamma = (p, q0), their indices
            ``hessian_columns``), ``xi_hessian`` and ``input_hessian`` (d2u/dgamma2),
            symmetric (see :class:`Trajectory`).
            A batch (any of ``q0``, ``p``, ``reference`` batched; the others shared) runs
            its trajectories in one call over threads, each bitwise the trajectory of
            the unbatched call.

        Raises
        ------
        DivergenceError
            When the state, the input or a tracked sensitivity becomes non-finite; it
            names the step and which of them (and, for a batch, the first such sample).
        """
        order = as_order(order)
        dt, n_steps = self._check_horizon(dt, n_steps)
        X0, P, stages, batched = self._batch(q0, p, reference, dt, n_steps, xi0)
        columns_p = self._selection("parameters", parameters, self.n_p)
        columns_q = self._selection("initial_states", initial_states, self.n_q)
        if order == 2:
            kernel = self._pair_kernel()
            parts = toolchain.threads(threads) if X0.shape[0] == 1 else 1

            def one(b):
                return self._propagate_second_order(X0[b], P[b], stages[b], dt, n_steps,
                                                    columns_p, columns_q, parts)
        else:
            kernel = self._kernel_for(columns_p, columns_q)

            def one(b):
                return self._propagate_one(kernel, X0[b], P[b], stages[b], dt, n_steps,
                                           columns_p, columns_q)

        results = self._over_batch(one, X0.shape[0], threads if kernel is not None else 1,
                                   batched)
        return results if batched else results[0]

    def tubes(self, q0, p, reference, dt: float, n_steps: int, uncertainty, *,
              threads: int | None = None, order: int = 1, xi0=None) -> "Tubes":
        r"""The nominal closed loop and its state and input tubes, without storing a
        sensitivity: ``Uncertainty.state_tubes`` and ``input_tubes`` of :meth:`propagate`.

        The tubes are computed as the propagation runs. The tracked columns are seeded
        with the semi-axes :math:`a` of the set (the tangents are linear in the seeds),
        so the kernel's sensitivity rows are those of :math:`G\,\mathrm{diag}(a)`, and at
        each grid time it reduces every state row of :math:`\Gamma = [\Pi\ \Psi]` and
        every input row of :math:`[\Theta\ \Phi]` to a sum over its columns:
        :math:`\sum_m G_{im}^2 a_m^2 = (G W G^T)_{ii}`, whose root is eq. (17) along row
        ``i`` (the ellipsoid), or :math:`\sum_m |G_{im}|\,a_m` (the box's support
        function; a :class:`~sensitube.ProductSet` adds the radii of its two parts).
        Memory is :math:`O(n_q n_\gamma)` for the sensitivities, plus the
        :math:`O(N)` nominal and radii, instead of :math:`O(N n_q n_\gamma)`.
        Superquadric sets, and systems evaluated through CasADi, go through
        :meth:`propagate` and the set's radius (the same numbers, more memory).
        One run splits its column blocks in two halves that run on two threads
        (``threads`` > 1), each with its own copy of the nominal; the radii are bitwise
        those of one thread. A batch runs whole groups of trajectories (8 with AVX-512)
        in the SIMD lanes of a batched kernel (the nominal part once per group, one
        vector of runs per column), with the single-run kernel's arithmetic lane by lane,
        so the batch is bitwise its runs one at a time whatever its size, order or
        threads.

        With ``order=2`` the tubes are second order (``Uncertainty.state_tubes(...,
        order=2)``): each run is propagated with ``order=2`` over the columns with
        non-zero bounds and reduced by the set's radius and second-order bound.

        Parameters
        ----------
        q0, p, reference, dt, n_steps, threads, xi0
            As in :meth:`propagate`, batches included.
        uncertainty : Uncertainty
            The bounds and the set of :math:`\gamma = (p, q_0)`; only the columns with
            non-zero bounds are propagated.
        order : {1, 2}, keyword-only
            First-order tubes (default) or second-order ones.

        Returns
        -------
        Tubes
            ``t, q, xi, u`` and the radii ``state (N+1, n_q)``, ``input (N+1, n_u)``
            (a leading batch axis for a batch), equal to ``uncertainty.state_tubes`` and
            ``input_tubes`` of the propagated trajectory to round-off (about 1e-16
            relative); a batch is bitwise the unbatched calls.

        Raises
        ------
        DivergenceError
            As :meth:`propagate`.
        """
        uncertainty = uncertainty_for(uncertainty, self)
        order = as_order(order)
        dt, n_steps = self._check_horizon(dt, n_steps)
        X0, P, stages, batched = self._batch(q0, p, reference, dt, n_steps, xi0)
        columns_p, columns_q, seeds = self._tube_columns(uncertainty)
        plan = _kernel_tube_plan(uncertainty) if order == 1 else None
        if order == 2:
            kernel = self._pair_kernel()
            parts = toolchain.threads(threads) if X0.shape[0] == 1 else 1
        else:
            kernel = self._kernel_for(columns_p, columns_q)
        batch, steps, n_q, n_u = X0.shape[0], n_steps + 1, self.n_q, self.n_u
        X = np.empty((batch, steps, self.n_x))
        U = np.empty((batch, steps, n_u))
        radii = np.empty((batch, steps, n_q + n_u))  # state rows, then input rows
        state, inputs = radii[..., :n_q], radii[..., n_q:]

        columns = np.concatenate([columns_p, self.n_p + columns_q])  # gamma's, tracked

        def through_propagate(b):
            if order == 2 and kernel is None:  # CasADi's second order, unpacked
                trajectory = self._propagate_second_order(X0[b], P[b], stages[b], dt, n_steps,
                                                          columns_p, columns_q)
                state[b] = uncertainty.state_tubes(trajectory, order=2)
                inputs[b] = uncertainty.input_tubes(trajectory, order=2)
            elif order == 2:  # packed from the pair kernel, bounded in C
                trajectory, (PX, PU) = self._propagate_second_order(
                    X0[b], P[b], stages[b], dt, n_steps, columns_p, columns_q, parts, True)
                split = dict(submit=pool().submit, parts=parts)
                state[b] = uncertainty.state_tubes(trajectory) + \
                    uncertainty._packed_second_order_radius(PX, columns, n_q, **split)
                inputs[b] = uncertainty.input_tubes(trajectory) + \
                    uncertainty._packed_second_order_radius(PU, columns, n_u, **split)
            else:
                trajectory = self._propagate_one(kernel, X0[b], P[b], stages[b], dt, n_steps,
                                                 columns_p, columns_q)
                state[b] = uncertainty.state_tubes(trajectory)
                inputs[b] = uncertainty.input_tubes(trajectory)
            X[b] = np.concatenate([trajectory.q, trajectory.xi], axis=1)
            U[b] = trajectory.u

        if kernel is None or plan is None:
            self._over_batch(through_propagate, batch, threads if kernel is not None else 1,
                             batched)
        else:
            def in_kernel(b, halves_threads=1):  # threads for the halves of one run
                bad = kernel.tubes(X0[b], stages[b], P[b], dt, n_steps, seeds, plan, X[b], U[b],
                                   radii[b], halves_threads)
                if bad == -2:
                    raise MemoryError("tubes: the kernel could not allocate its work space")
                if bad >= 0:  # the full propagation names what went wrong there
                    self._propagate_one(kernel, X0[b], P[b], stages[b], dt, n_steps,
                                        columns_p, columns_q)
                    raise DivergenceError(bad, bad * dt)

            # Whole groups of runs in the lanes of the batched kernel (bitwise the same
            # as in_kernel), the few left over one at a time.
            lanes_kernel = self._batch_tube_kernel(seeds.columns, seeds.parameter_columns) \
                if batch > 1 and seeds.columns else None
            grouped = 0 if lanes_kernel is None else _grouped_runs(batch, lanes_kernel.lanes)
            if grouped:
                bad = lanes_kernel.tubes(X0[:grouped], stages[:grouped], P[:grouped], dt, n_steps,
                                         seeds,
                                         plan, X[:grouped], U[:grouped], radii[:grouped],
                                         threads)
                diverged = np.flatnonzero(bad >= 0)
                if diverged.size:  # the first diverging run, named as in_kernel does
                    self._over_batch(in_kernel, int(diverged[0]) + 1, 1, True,
                                     start=int(diverged[0]))
                    raise DivergenceError(int(bad[diverged[0]]), bad[diverged[0]] * dt,
                                          int(diverged[0]))
            if batched:
                self._over_batch(in_kernel, batch, threads, batched, start=grouped)
            else:  # one run: its two halves of columns over two threads
                in_kernel(0, threads)
            # Radii are >= 0: max < inf is the finiteness test (a NaN fails it too).
            if not radii.max() < np.inf:  # a sum overflowed: the set's radius rescales
                for b in np.flatnonzero(~np.isfinite(radii).all(axis=(1, 2))):
                    through_propagate(b)
        if not batched:
            X, U, radii = X[0], U[0], radii[0]
        return Tubes(t=dt * np.arange(steps), q=X[..., :n_q], xi=X[..., n_q:], u=U,
                     state=radii[..., :n_q], input=radii[..., n_q:])

    # ------------------------------------------------------------------ batches
    def _batch(self, q0, p, reference, dt, n_steps, xi0=None):
        """``(x0 (B, n_x), p (B, n_p), stages, batched)``: ``x0 = (q0, xi0)`` and
        ``stages[b]`` the stage references of run ``b`` (one shared array when the
        reference is not batched)."""
        Q0, batched_q = _vector_or_batch("q0", q0, self.n_q)
        P, batched_p = _vector_or_batch("p", p, self.n_p)
        XI0, batched_xi = _vector_or_batch("xi0", np.zeros(self.n_xi) if xi0 is None else xi0,
                                           self.n_xi)
        references = None
        if isinstance(reference, (list, tuple)) and reference and all(map(callable, reference)):
            references = list(reference)
        elif not callable(reference) and not isinstance(reference, (list, tuple)) \
                and np.ndim(reference) == 3:
            references = list(np.asarray(reference))
        sizes = {a.shape[0] for a in (Q0, P, XI0) if a.shape[0] > 1}
        if references is not None and len(references) > 1:
            sizes.add(len(references))
        if len(sizes) > 1:
            raise ValueError(f"batch sizes of q0, p, xi0 and reference disagree: {sorted(sizes)}")
        batch = sizes.pop() if sizes else 1
        if references is None:
            shared = self.reference_stages(reference, dt, n_steps)
            stages = [shared] * batch
        else:
            stages = [self.reference_stages(r, dt, n_steps) for r in references]
            stages = stages * batch if len(stages) == 1 else stages
        X0 = np.hstack([np.broadcast_to(Q0, (batch, self.n_q)),
                        np.broadcast_to(XI0, (batch, self.n_xi))])
        if P.shape[0] != batch:
            P = np.broadcast_to(P, (batch, self.n_p))
        batched = batched_q or batched_p or batched_xi or references is not None
        return np.ascontiguousarray(X0), np.ascontiguousarray(P), stages, batched

    @staticmethod
    def _over_batch(function, batch: int, threads: int | None, batched: bool,
                    start: int = 0) -> list:
        """``[function(b) for b in range(start, batch)]``, in contiguous chunks over
        ``threads`` threads (the kernels release the GIL). The :class:`DivergenceError`
        of the first diverging sample is raised, naming it."""
        count = 1 if batch - start <= 1 else min(toolchain.threads(threads), batch - start)

        def chunk(first, last):
            results = []
            for b in range(first, last):
                try:
                    results.append(function(b))
                except DivergenceError as error:
                    return results, (b, error)
            return results, None

        if count <= 1:
            parts = [chunk(start, batch)]
        else:
            edges = np.linspace(start, batch, count + 1).round().astype(int)
            futures = [pool().submit(chunk, int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
            parts = [future.result() for future in futures]
        results = []
        for part, failure in parts:
            if failure is not None:
                b, error = failure
                if not batched:
                    raise error
                raise DivergenceError(error.step, error.time, b, error.quantity) from None
            results.extend(part)
        return results

    def _propagate_one(self, kernel, x0, p, stages, dt, n_steps, columns_p,
                       columns_q) -> Trajectory:
        p = np.ascontiguousarray(p)
        if kernel is not None:
            fields = self._propagate_kernel(kernel, x0, p, stages, dt, n_steps, columns_p,
                                            columns_q)
        else:
            fields = self._propagate_casadi(x0, p, stages, dt, n_steps, columns_p, columns_q)
        return Trajectory(
            t=dt * np.arange(n_steps + 1), p=p, p_controller=p,
            state_names=self.state_names, input_names=self.input_names,
            parameter_names=self.parameter_names, reference_stages=stages, **fields,
        )

    def _propagate_second_order(self, x0, p, stages, dt, n_steps, columns_p, columns_q,
                                parts: int = 1, packed: bool = False):
        """One run of ``propagate(order=2)`` from ``x0 = (q0, xi0)``
        (:func:`~sensitube.core.second_order.propagate_second_order`), its pairs split into
        ``parts`` calls on the thread pool; with ``packed`` (the kernel only), the
        trajectory of order 1 and the packed second-order columns."""
        p = np.ascontiguousarray(p)
        fields = propagate_second_order(self, x0, p, stages, dt, n_steps, columns_p, columns_q,
                                        pool().submit, parts, packed)
        if packed:
            fields, second = fields
            return self._trajectory(fields, p, stages, dt, n_steps), second
        return self._trajectory(fields, p, stages, dt, n_steps)

    def _trajectory(self, fields: dict, p, stages, dt, n_steps) -> Trajectory:
        return Trajectory(
            t=dt * np.arange(n_steps + 1), p=p, p_controller=p,
            state_names=self.state_names, input_names=self.input_names,
            parameter_names=self.parameter_names, reference_stages=stages, **fields,
        )

    def _propagate_columns(self, x0, p, stages, dt, n_steps, columns_p, columns_q):
        """From ``x0 (n_x,)``: the nominal ``X (N+1, n_x)``, ``U (N+1, n_u)`` and the
        tracked sensitivity columns alone, in their order (parameters, then initial
        states), ``dX (N+1, n_x, c)`` and ``dU (N+1, n_u, c)``: through the kernels, or
        CasADi's forward mode."""
        x0 = np.ascontiguousarray(x0, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        kernel = self._kernel_for(columns_p, columns_q)
        seeds = self._seeds_for(columns_p, columns_q)
        if kernel is not None:
            steps, c = n_steps + 1, seeds.columns
            X, U = np.empty((steps, self.n_x)), np.empty((steps, self.n_u))
            dX, dU = np.empty((steps, self.n_x, c)), np.empty((steps, self.n_u, c))
            bad = kernel.run_columns(x0, stages, p, dt, n_steps, seeds, X, U, dX, dU)
            if bad == -2:
                raise MemoryError("propagate: the kernel could not allocate its work space")
            if bad >= 0:  # rows up to the bad step are written: name what went wrong there
                self._check_divergence({"state": X[None, : bad + 1],
                                        "state sensitivity": dX[None, : bad + 1],
                                        "input": U[None, : bad + 1],
                                        "input sensitivity": dU[None, : bad + 1]}, dt)
                raise DivergenceError(bad, bad * dt)
            return X, U, dX, dU
        propagation = self._tangent_propagation(n_steps, seeds.columns)
        with np.errstate(invalid="ignore", over="ignore"):
            X, U, dX, dU = (np.array(value) for value in propagation(
                x0, seeds.S0, seeds.pseed, stages.T, p, dt))
        c = seeds.columns
        X = np.vstack([x0, X.T])
        dX = np.concatenate([seeds.S0[None], dX.reshape(self.n_x, n_steps, c).transpose(1, 0, 2)])
        U, dU = U.T, dU.reshape(self.n_u, n_steps + 1, c).transpose(1, 0, 2)
        self._check_divergence({"state": X[None], "state sensitivity": dX[None],
                                "input": U[None], "input sensitivity": dU[None]}, dt)
        return X, U, dX, dU

    def _tangent_propagation(self, n_steps: int, columns: int) -> ca.Function:
        """``(x0, S0, Pseed, RR, p, dt) -> (X, U, dX, dU)``: the CasADi evaluation of
        :meth:`_propagate_columns`, the steps of the closed loop and of ``columns``
        tangents (forward mode, :meth:`Discretisation.tangent_step_function`), the inputs
        and ``h_x S`` on the grid."""
        cache = self.__dict__.setdefault("_tangent_propagations", {})
        key = (n_steps, columns)
        if key in cache:
            return cache[key]
        kind = self._kind
        x, r, p, _ = self._symbols()
        S = kind.sym("S", self.n_x, columns)
        step = self.discretisation.tangent_step_function(self, columns)
        u = self.control_law(x, r, p)
        law = self._finish(ca.Function("law_tangents", [x, S, r, p], [u, ca.jtimes(u, x, S)]))
        steps = step.mapaccum("tangent_steps", n_steps, [0, 1], [0, 1])
        x0, S0 = ca.MX.sym("x0", self.n_x), ca.MX.sym("S0", self.n_x, columns)
        seed, RR = ca.MX.sym("Pseed", self.n_p, columns), ca.MX.sym("RR", 3 * self.n_r, n_steps)
        p_m, dt_m = ca.MX.sym("p", self.n_p), ca.MX.sym("dt")
        X, dX = steps(x0, S0, seed, RR, p_m, dt_m)
        grid_x = ca.horzcat(x0, X)
        grid_S = ca.horzcat(S0, dX)
        grid_r = ca.horzcat(RR[: self.n_r, :], RR[2 * self.n_r :, -1])
        U, dU = law.map(n_steps + 1)(grid_x, grid_S, grid_r, p_m)
        cache[key] = ca.Function("tangent_propagation", [x0, S0, seed, RR, p_m, dt_m],
                                 [X, U, dX, dU])
        return cache[key]

    def _propagate_kernel(self, kernel, x0, p, stages, dt, n_steps, columns_p,
                          columns_q) -> dict:
        n_q, n_p, n_xi, n_u, n_x = self.n_q, self.n_p, self.n_xi, self.n_u, self.n_x
        seeds = self._seeds_for(columns_p, columns_q)
        steps = n_steps + 1
        shapes = dict(q=(steps, n_x), u=(steps, n_u), Pi=(steps, n_q, n_p),
                      Psi=(steps, n_q, n_q), Pi_xi=(steps, n_xi, n_p), Psi_xi=(steps, n_xi, n_q),
                      Theta=(steps, n_u, n_p), Phi=(steps, n_u, n_q))
        # One allocation for all outputs: repeated calls reuse the same block of memory
        # instead of faulting in fresh pages for eight arrays each time.
        offsets = [0]
        for shape in shapes.values():
            offsets.append(offsets[-1] + math.prod(shape))
        block = np.empty(offsets[-1])
        bad = kernel.run(x0, stages, p, dt, n_steps, seeds, block, offsets[:-1])
        if bad == -2:
            raise MemoryError("propagate: the kernel could not allocate its work space")
        outputs = {name: block[a:b].reshape(shape) for (name, shape), a, b
                   in zip(shapes.items(), offsets[:-1], offsets[1:])}
        x = outputs.pop("q")
        outputs.update(q=x[:, :n_q], xi=x[:, n_q:])
        if bad >= 0:  # rows up to the bad step are written: name what went wrong there
            self._check_divergence(self._divergence_fields(
                {name: value[: bad + 1] for name, value in outputs.items()}), dt)
            raise DivergenceError(bad, bad * dt)
        return outputs

    def _propagate_casadi(self, x0, p, stages, dt, n_steps, columns_p, columns_q) -> dict:
        n_q, n_p = self.n_q, self.n_p
        S0 = np.zeros((self.n_x, self.n_gamma))
        S0[columns_q, n_p + columns_q] = 1.0
        X, S = self.propagation_function(n_steps)(x0, S0, stages.T, p, dt)
        x = np.vstack([x0, np.array(X).T])
        S = np.concatenate(
            [S0[None], np.array(S).reshape(self.n_x, n_steps, self.n_gamma).transpose(1, 0, 2)]
        )
        kept = np.zeros(self.n_gamma, dtype=bool)
        kept[columns_p] = kept[n_p + columns_q] = True
        S[:, :, ~kept] = 0.0
        grid_refs = np.vstack([stages[:, : self.n_r], stages[-1:, 2 * self.n_r :]])
        inputs = self.input_function.map(n_steps + 1)
        with np.errstate(invalid="ignore", over="ignore"):
            U, dU = inputs(x.T, ca.DM(S.transpose(1, 0, 2).reshape(self.n_x, -1)),
                           grid_refs.T, p)
        dU = np.array(dU).reshape(self.n_u, n_steps + 1, self.n_gamma).transpose(1, 0, 2)
        fields = dict(
            q=x[:, :n_q], xi=x[:, n_q:], u=np.array(U).T,
            Pi=S[:, :n_q, :n_p], Psi=S[:, :n_q, n_p:],
            Pi_xi=S[:, n_q:, :n_p], Psi_xi=S[:, n_q:, n_p:],
            Theta=dU[:, :, :n_p], Phi=dU[:, :, n_p:],
        )
        self._check_divergence(self._divergence_fields(fields), dt)
        return fields

    @staticmethod
    def _divergence_fields(fields: dict) -> dict:
        """The arrays of a propagated trajectory by quantity, for
        :meth:`_check_divergence` (a leading batch axis of 1)."""
        x = np.concatenate([fields["q"], fields["xi"]], axis=1)
        S = np.concatenate([fields[name].reshape(x.shape[0], -1)
                            for name in ("Pi", "Psi", "Pi_xi", "Psi_xi")], axis=1)
        dU = np.concatenate([fields["Theta"].reshape(x.shape[0], -1),
                             fields["Phi"].reshape(x.shape[0], -1)], axis=1)
        return {"state": x[None], "state sensitivity": S[None], "input": fields["u"][None],
                "input sensitivity": dU[None]}

    def simulate(self, q0, p, reference, dt: float, n_steps: int, p_controller=None,
                 xi0=None) -> Trajectory:
        """Simulate the nonlinear closed loop, plant at ``p`` and controller at ``p_controller``.

        ``q0 (n_q,)`` or ``(B, n_q)`` and ``p (n_p,)`` or ``(B, n_p)`` (likewise
        ``p_controller``, default ``p``) give a batch of ``B`` simulations, evaluated in
        one call (vectorised over samples, over threads for large batches; see
        ``SENSITUBE_THREADS``). Batched results carry a leading batch axis:
        ``q (B, N+1, n_q)``, ``u (B, N+1, n_u)``. ``reference`` is as in
        :meth:`propagate`.

        Raises
        ------
        DivergenceError
            When a state or an input becomes non-finite; it names the step, the sample
            and which of the two.
        """
        dt, n_steps = self._check_horizon(dt, n_steps)
        q0, batched_q = as_batch("q0", q0, self.n_q)
        p, batched_p = as_batch("p", p, self.n_p)
        if p_controller is None:
            p_c, batched_c = p, batched_p
        else:
            p_c, batched_c = as_batch("p_controller", p_controller, self.n_p)
        xi_0, batched_xi = as_batch("xi0", np.zeros(self.n_xi) if xi0 is None else xi0, self.n_xi)
        sizes = {a.shape[0] for a in (q0, p, p_c, xi_0) if a.shape[0] > 1}
        if len(sizes) > 1:
            raise ValueError(f"batch sizes of q0, p, p_controller and xi0 disagree: {sorted(sizes)}")
        batch = sizes.pop() if sizes else 1
        batched = batched_q or batched_p or batched_c or batched_xi
        stages = self.reference_stages(reference, dt, n_steps)
        x0 = np.hstack([np.broadcast_to(q0, (batch, self.n_q)),
                        np.broadcast_to(xi_0, (batch, self.n_xi))])
        P = np.ascontiguousarray(np.broadcast_to(p, (batch, self.n_p)))
        P_c = np.ascontiguousarray(np.broadcast_to(p_c, (batch, self.n_p)))
        x, u = self.simulate_stages(x0, P, P_c, stages, dt, n_steps)
        result = dict(q=x[..., : self.n_q], xi=x[..., self.n_q :], u=u, p=P, p_controller=P_c)
        if not batched:
            result = {key: value[0] for key, value in result.items()}
        return Trajectory(t=dt * np.arange(n_steps + 1), state_names=self.state_names,
                          input_names=self.input_names, parameter_names=self.parameter_names,
                          **result)

    def simulate_stages(self, x0, p, p_controller, stages, dt: float, n_steps: int,
                        out=None):
        """The batch core of :meth:`simulate`: ``x (B, N+1, n_x)`` and ``u (B, N+1, n_u)``.

        ``x0 (B, n_x)`` (controller states included), ``p`` and ``p_controller``
        ``(B, n_p)`` and the stage references ``(N, 3 n_r)`` of :meth:`reference_stages`;
        no broadcasting. Campaigns call it to ship arrays, not reference objects.
        ``out = (x, u)``, writeable C-contiguous float64 arrays of those shapes (or
        ``None`` for either), receives the result, which is returned: campaigns write
        each batch into arrays of their own instead of copying it.
        """
        dt, n_steps = self._check_horizon(dt, n_steps)
        x0 = np.ascontiguousarray(x0, dtype=float)
        P = np.ascontiguousarray(p, dtype=float)
        P_c = np.ascontiguousarray(p_controller, dtype=float)
        stages = np.ascontiguousarray(stages, dtype=float)
        batch = x0.shape[0]
        if x0.shape != (batch, self.n_x) or P.shape != (batch, self.n_p) \
                or P_c.shape != (batch, self.n_p) or stages.shape != (n_steps, 3 * self.n_r):
            raise ValueError(
                f"simulate_stages needs x0 (B, {self.n_x}), p and p_controller (B, {self.n_p}) "
                f"and stages ({n_steps}, {3 * self.n_r}); got {x0.shape}, {P.shape}, "
                f"{P_c.shape}, {stages.shape}")
        x_out, u_out = (None, None) if out is None else out
        for name, array, shape in (("out[0]", x_out, (batch, n_steps + 1, self.n_x)),
                                   ("out[1]", u_out, (batch, n_steps + 1, self.n_u))):
            if array is not None and (not isinstance(array, np.ndarray) or array.shape != shape
                                      or array.dtype != np.float64
                                      or not array.flags.c_contiguous
                                      or not array.flags.writeable):
                raise ValueError(f"simulate_stages: {name} must be a writeable C-contiguous "
                                 f"float64 array of shape {shape}")
        if batch == 0:
            return (np.zeros((0, n_steps + 1, self.n_x)) if x_out is None else x_out,
                    np.zeros((0, n_steps + 1, self.n_u)) if u_out is None else u_out)
        if self._kernel_program() is not None:
            x, u, bad = self._simulation_kernel.run(x0, stages, P, P_c, dt, n_steps,
                                                    X=x_out, U=u_out)
            diverged = bad >= 0
            if diverged.any():
                step = int(bad[diverged].min())
                sample = int(np.flatnonzero(bad == step)[0])
                # Each run is written up to its own bad step: name what went wrong.
                quantity = "state" if not np.isfinite(x[sample, step]).all() else "input"
                raise DivergenceError(step, step * dt, sample if batch > 1 else None, quantity)
            return x, u
        simulation = self.simulation_function(n_steps)
        if batch > 1:
            simulation = simulation.map(batch, "thread", toolchain.threads(None))
        X = np.array(simulation(x0.T, stages.T, P.T, P_c.T, dt))
        x = np.concatenate([x0[:, None, :],
                            X.reshape(self.n_x, batch, n_steps).transpose(1, 2, 0)], axis=1)
        grid_refs = np.vstack([stages[:, : self.n_r], stages[-1:, 2 * self.n_r :]])
        controls = self.control_law.map((n_steps + 1) * batch)
        U = np.array(controls(x.reshape(-1, self.n_x).T, np.tile(grid_refs.T, (1, batch)),
                              np.repeat(P_c, n_steps + 1, axis=0).T)).T
        U = U.reshape(batch, n_steps + 1, self.n_u)
        self._check_divergence({"state": x, "input": U}, dt, batched=batch > 1)
        if x_out is not None:
            x_out[...] = x
            x = x_out
        if u_out is not None:
            u_out[...] = U
            U = u_out
        return x, U
