"""The result of a :class:`~sensitube.RobustTrajectoryProblem` and how it is reached:
:class:`Plan`, the IPOPT options, the warm solve on the near-active entries and the
fine-grid repair of the tubes (the offsets' loop), and the verification of a plan by a
fresh propagation with the exact tubes.

The maths (the repair offsets, bounded signals, second-order tubes) is in
docs/planning.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .compiled_nlp import scaled_constraints
from .polynomial import PolynomialReference
from .tube_order import check_tube_order, propagation_options
from ..core.third_order import third_order_terms
from ..core.trajectory import Trajectory, output_sensitivity

__all__ = ["DEFAULT_OPTIONS", "WARM_SCREEN_SLACK", "WARM_START_OPTIONS", "Plan",
           "PlanNotConverged", "not_converged_message"]


class PlanNotConverged(UserWarning):
    """Issued by :meth:`RobustTrajectoryProblem.solve` when IPOPT did not report success
    (the plan is returned, ``converged`` False): its status and the worst violation."""


def not_converged_message(plan: "Plan") -> str:
    """``the robust plan did not converge: IPOPT <status> after <n> iterations; worst
    violation <v> (<row> at t = <t> s)`` (tube-tightened rows for a robust plan)."""
    margins = plan.margins if plan.robust else plan.nominal_margins
    text = (f"the {'robust' if plan.robust else 'nominal'} plan did not converge: IPOPT "
            f"{plan.status} after {plan.iterations} iterations")
    if not margins.size or margins.min() >= 0:
        return text + "; worst violation 0 (every constraint holds)"
    k, i = np.unravel_index(np.argmin(margins), margins.shape)
    return (text + f"; worst violation {-margins[k, i]:.3g} ({plan.row_names[i]} at "
            f"t = {plan.trajectory.t[k]:.3g} s)")

#: IPOPT options used unless ``solve(options=...)`` overrides them.
DEFAULT_OPTIONS = {
    "hessian_approximation": "limited-memory",
    "limited_memory_max_history": 30,
    # the L-BFGS update as extra rows of the factorised system: one factorisation and a
    # few back-solves per iteration instead of 2 x 30 back-solves (Sherman-Morrison);
    # the same iterates to rounding, half the solve time of the Tilthex plan
    "limited_memory_aug_solver": "extended",
    "tol": 1e-6,
    "acceptable_tol": 1e-4,
    "constr_viol_tol": 1e-8,
    "bound_relax_factor": 0.0,  # IPOPT relaxes bounds by 1e-8 otherwise: margins of -1e-8
    "max_iter": 300,
    "print_level": 0,
    "sb": "yes",
}

#: IPOPT options added when a solve starts from a :class:`Plan` (its point and
#: multipliers): start at the given point with a small barrier parameter.
WARM_START_OPTIONS = {
    "warm_start_init_point": "yes",
    "mu_init": 1e-5,
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
}

#: A warm solve through the kernels holds only the constraint entries (row and grid
#: time) whose scaled slack at the start is below this (a tenth of the row's scale),
#: adds those that come below it at the solution and solves again, until none does:
#: the result is then a KKT point of the whole NLP (the entries left out are inactive,
#: their multipliers zero). ``math.inf`` holds every entry.
WARM_SCREEN_SLACK = 0.1


@dataclass(frozen=True)
class Plan:
    r"""A solved :class:`RobustTrajectoryProblem`, evaluated on its grid.

    Attributes
    ----------
    robust : bool
        Whether the constraints were tightened by the tubes (``solve(robust=...)``).
    reference : PolynomialReference
        The optimal reference; ``coefficients`` is its ``(n, n_free)`` free part.
    converged : bool
        IPOPT reported success; ``status`` is its return status.
    iterations : int
    solve_time_s, setup_s : float
        Wall time of the IPOPT solve, and of building the NLP and solver (s; 0 when
        the solver was already built).
    cost : float
        The running cost integrated in time (trapezoidal rule), unscaled.
    trajectory : Trajectory
        The nominal closed loop with all sensitivities on the grid (``propagate``; with
        ``tube_order=2`` those of the columns with a non-zero bound, and their
        second-order sensitivities).
    outputs, output_tubes : tuple of arrays ``(N+1, n_y)``
        Per output constraint, in the order they were added: ``y`` and the tube radii
        of eq. (17) on :math:`[\Pi_y\ \Psi_y]` (of order ``tube_order``).
    input_tubes : array ``(N+1, n_u)``
        Radii of eq. (17) on :math:`[\Theta\ \Phi]` (of order ``tube_order``).
    margins, nominal_margins : arrays ``(N+1, rows)``
        Slacks of every constraint row (``row_names``), tightened by the tubes and
        without them, at every grid time (``t_0`` included); >= 0 means satisfied.
    multipliers : array
        IPOPT's constraint multipliers (a warm start from this plan uses them).
    tube_offsets : array ``(N, rows)``
        The fine-grid repair offsets the plan was solved with (per ``t_1..t_N`` and
        row, in the row's unit; zeros without repair; docs/planning.md).
    repair_rounds : int
        Re-solves of the fine-grid repair (with ``tube_order=2``: of the offsets' fixed
        point, :mod:`sensitube.planning.tube_order`).
    tube_order : int
        1 (eq. 17) or 2: the order of the tubes of the constraints and the margins.
    offset_change : float
        The relative change of the offsets the last check found
        (:func:`~sensitube.planning.tube_order.offset_change`; 0 without repair).
    offsets_converged : bool
        Whether that check ended the rounds (order 1: no grid slack below
        :math:`-\varepsilon/10`; order 2: ``offset_change`` at most
        :data:`~sensitube.planning.tube_order.OFFSET_TOLERANCE`), not
        ``max_repair_rounds``.
    """

    robust: bool
    reference: PolynomialReference
    converged: bool
    status: str
    iterations: int
    solve_time_s: float
    setup_s: float
    cost: float
    trajectory: Trajectory
    outputs: tuple
    output_tubes: tuple
    input_tubes: np.ndarray
    margins: np.ndarray
    nominal_margins: np.ndarray
    row_names: tuple
    multipliers: np.ndarray = field(repr=False, default=None)
    tube_offsets: np.ndarray = field(repr=False, default=None)
    repair_rounds: int = 0
    tube_order: int = 1
    offset_change: float = 0.0
    offsets_converged: bool = True

    @property
    def coefficients(self) -> np.ndarray:
        """The free coefficients ``(n, n_free)`` of :attr:`reference`."""
        return self.reference.coefficients

    @property
    def margin(self) -> float:
        """The smallest tube-tightened slack over all constraints and grid times
        (>= 0: every constraint holds for the whole uncertainty set, to the order of
        :attr:`tube_order`)."""
        return float(self.margins.min()) if self.margins.size else math.inf

    @property
    def nominal_margin(self) -> float:
        """The smallest slack of the nominal closed loop, without tubes."""
        return float(self.nominal_margins.min()) if self.nominal_margins.size else math.inf

    @property
    def binding(self) -> tuple[str, float]:
        """The row name and time (s) of :attr:`margin`."""
        k, i = np.unravel_index(np.argmin(self.margins), self.margins.shape)
        return self.row_names[i], float(self.trajectory.t[k])

    def summary(self) -> dict:
        """The solve and the margins as plain numbers (for ``summary.json``)."""
        row, time_s = self.binding
        return {
            "robust": self.robust, "converged": self.converged, "status": self.status,
            "iterations": self.iterations, "setup_s": self.setup_s,
            "solve_time_s": self.solve_time_s, "cost": self.cost, "margin": self.margin,
            "nominal_margin": self.nominal_margin, "binding_row": row, "binding_time_s": time_s,
            "max_output_tubes": [float(a.max()) for a in self.output_tubes],
            "max_input_tubes": self.input_tubes.max(axis=0).tolist(),
            "coefficients": self.coefficients.tolist(), "repair_rounds": self.repair_rounds,
            "tube_order": self.tube_order, "offset_change": self.offset_change,
            "offsets_converged": self.offsets_converged,
        }


class _Repair:
    """The solve's loops and the verification of :class:`~sensitube.RobustTrajectoryProblem`
    (mixed into it): the screened warm run, the grid check of the repair offsets, and
    :meth:`evaluate`."""

    def _screened_run(self, robust: bool, options: dict, start, multipliers, offsets,
                      advance, screen: float = WARM_SCREEN_SLACK):
        """IPOPT from ``start`` and ``multipliers`` (all entries) on the entries of ``g``
        with a scaled slack below ``screen`` (:data:`WARM_SCREEN_SLACK`) at ``start``, re-solved with
        those that come below it at the solution until none does. ``(result, stats,
        iterations)``; the result's ``lam_g`` has every entry (zeros for those left
        out)."""
        compiled, row_scales = self.compiled_nlp(robust), self._row_scales()
        offsets = offsets.reshape(-1, order="F")  # (rows, N) -> g's order, time-major
        held = np.zeros(offsets.size, dtype=bool)
        point, lam, iterations = np.asarray(start, dtype=float), multipliers, 0
        result, stats = None, None
        while True:
            g = scaled_constraints(compiled.evaluate(point), offsets, row_scales)
            below = g < screen
            if result is not None and not np.any(below & ~held):
                return result, stats, iterations
            held |= below
            kept = np.flatnonzero(held)
            # functions: the callbacks, kept alive while the solver runs
            solver, functions = self._screened_solver(robust, options, kept)
            counter = self._iterations(point.size, kept.size, kept.size)
            counter.advance = advance
            result, stats = self._run(solver, point, lam[kept], offsets[kept], counter)
            iterations += int(stats["iter_count"])
            point = np.array(result["x"]).reshape(-1)
            lam = np.zeros(offsets.size)
            lam[kept] = np.array(result["lam_g"]).reshape(-1)
            result = dict(result, lam_g=lam)

    @staticmethod
    def _run(solver, start, multipliers, offsets, counter):
        arguments = dict(x0=start, lbg=0.0, ubg=np.inf, p=offsets.reshape(-1, order="F"))
        if multipliers is not None:
            arguments["lam_g0"] = multipliers
        counter.started = False
        result = solver(**arguments)
        return result, solver.stats()

    def _row_epsilons(self) -> np.ndarray:
        """Each row's smoothing ``epsilon`` ``(rows, 1)``."""
        return np.concatenate([np.full(b.row_count(), b.epsilon)
                               for b in self._groups()])[:, None]

    def _check_grid(self, c, tube_order: int | None = None) -> tuple[np.ndarray, bool]:
        """``(shortfall, short)`` at ``c``: how much the NLP's (interpolated) radii fall
        short of each row's tube from the full propagation on the grid (``(rows, N)`` at
        ``t_1..t_N``, >= 0; 0 where the interpolation over-estimates; with the NLP's
        epsilon; the tube of order ``tube_order``, default the problem's), and whether a
        slack with the grid's tubes falls below zero by more than a tenth of its row's
        epsilon."""
        evaluation = self.evaluate(c, tube_order=tube_order)
        loose, tight = evaluation["nominal_margins"][1:].T, evaluation["margins"][1:].T
        epsilon = self._row_epsilons()
        fine = np.hypot(loose - tight, epsilon)
        compiled = self.compiled_nlp(True)  # the kernels' radii, equal to the graph's
        radii = (compiled.evaluate(c)["radii"][:, 1:] if compiled is not None
                 else np.array(self._nlp(True)["radii_function"](c)))
        return (np.maximum(fine - radii, 0.0),
                bool(np.any(loose - fine < -0.1 * epsilon)))

    def _signal_arguments(self, trajectory, **output) -> dict:
        """What the tubes of an uncertainty with bounded signals need besides the
        sensitivities (the closed loop, the trajectory, the output function); nothing
        without signals."""
        if self.uncertainty.signals is None:
            return {}
        if output:
            return dict(system=self.system, trajectory=trajectory, **output)
        return dict(system=self.system)

    def _third_order_terms(self, reference) -> list[np.ndarray]:
        """The third-order term ``(N+1, rows)`` of each output constraint's tube along
        ``reference`` (:func:`~sensitube.core.third_order.third_order_terms`, one set
        of 2m order-2 propagations for them all)."""
        rows = {str(index): constraint.function for index, constraint in
                enumerate(self._outputs)}
        if not rows:
            return []
        terms = third_order_terms(self.system, {"tubes": self.uncertainty}, self.q0,
                                  self.p_nominal, reference, self.dt, self.n_steps, rows)
        return [terms[("tubes", name)] for name in rows]

    def evaluate(self, reference, *, tube_order: int | None = None) -> dict:
        """Propagate ``reference`` (a PolynomialReference or free coefficients) and evaluate
        every constraint with the exact tubes of eq. (17), or of order 2 (first-order
        radius plus the set's bound on the second-order term, ``propagate(order=2)``)
        with ``tube_order=2``, or with ``tube_order=3`` the output rows' also plus their
        third-order term (:meth:`_third_order_terms`; default: the problem's
        ``tube_order``): the fields
        ``cost``, ``trajectory``, ``outputs``, ``output_tubes``, ``input_tubes``,
        ``margins``, ``nominal_margins`` and ``row_names`` of a :class:`Plan`."""
        order = self.tube_order if tube_order is None else check_tube_order(tube_order)
        if not isinstance(reference, PolynomialReference):
            reference = self.reference.with_coefficients(self._coefficient_vector(reference))
        system, N = self.system, self.n_steps
        trajectory = system.propagate(self.q0, self.p_nominal, reference, self.dt, N,
                                      **propagation_options(self.columns, system.n_p, order))
        third = self._third_order_terms(reference) if order == 3 else None
        outputs, tubes, tight, loose = [], [], [], []
        for index, constraint in enumerate(self._outputs):
            output = output_sensitivity(trajectory, constraint.function)
            alpha = self.uncertainty.output_tubes(output, order=min(order, 2),
                                                  **self._signal_arguments(
                                                      trajectory,
                                                      output_function=constraint.function))
            if third is not None:
                alpha = alpha + third[index]
            outputs.append(output.y)
            tubes.append(alpha)
            tight += constraint.bounds.slacks(output.y.T, alpha.T)
            loose += constraint.bounds.slacks(output.y.T, np.zeros_like(alpha.T))
        input_tubes = self.uncertainty.input_tubes(trajectory, order=min(order, 2),
                                                   **self._signal_arguments(trajectory))
        if self._inputs is not None:
            tight += self._inputs.slacks(trajectory.u.T, input_tubes.T)
            loose += self._inputs.slacks(trajectory.u.T, np.zeros_like(input_tubes.T))
        cost = 0.0
        if self._running_cost is not None:
            ell = np.array(self._running_cost.map(N + 1)(trajectory.q.T, trajectory.u.T,
                                                         self.p_nominal)).reshape(-1)
            cost = float(self.dt * (ell.sum() - 0.5 * (ell[0] + ell[-1])))
        stack = (lambda rows: np.stack(rows, axis=1) if rows else np.zeros((N + 1, 0)))
        return dict(cost=cost, trajectory=trajectory, outputs=tuple(outputs),
                    output_tubes=tuple(tubes), input_tubes=input_tubes, margins=stack(tight),
                    nominal_margins=stack(loose), row_names=self.row_names)
