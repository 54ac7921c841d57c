"""Robust trajectory optimisation for any closed loop (paper Sect. VI, eqs. 17, 25-27):
:class:`RobustTrajectoryProblem`, the problem's builder and its solve.

A closed loop tracks a rest-to-rest :class:`~sensitube.PolynomialReference` whose free
coefficients are the decision variables; the cost is integrated along the nominal
closed loop and every output and input constraint is tightened by its tube on the grid.
The NLP is in :mod:`sensitube.planning.transcription`, the result, the repair loop and
the verification in :mod:`sensitube.planning.solution`, the row bounds in
:mod:`sensitube.planning.constraints`; the maths (the problem, the tubes, the two
grids and the fine-grid repair, bounded signals, second-order tubes, derivatives and
solver) in docs/planning.md.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable

import casadi as ca
import numpy as np

from ..core._checks import as_count, as_finite_array, as_positive_float, as_vector
from .constraints import _Bounds, _bounds, _OutputConstraint
from .polynomial import PolynomialReference
from .solution import (DEFAULT_OPTIONS, WARM_SCREEN_SLACK, WARM_START_OPTIONS, Plan,
                       PlanNotConverged, _Repair, not_converged_message)
from .transcription import _Transcription, smooth_tube_radius
from .tube_order import check_tube_order, next_offsets
from ..core.system import ClosedLoopSystem
from ..core.trajectory import output_function
from ..core.uncertainty import Uncertainty, uncertainty_for

__all__ = ["DEFAULT_OPTIONS", "WARM_SCREEN_SLACK", "WARM_START_OPTIONS", "Plan",
           "PlanNotConverged", "RobustTrajectoryProblem", "not_converged_message",
           "smooth_tube_radius"]


class RobustTrajectoryProblem(_Transcription, _Repair):
    r"""Robust trajectory optimisation over the free coefficients of a reference (problem 25).

    Parameters
    ----------
    system : ClosedLoopSystem
        The robot and its controller; ``system.n_r`` must equal ``reference.size``.
    reference : PolynomialReference
        Boundary conditions, duration and basis; its coefficients are the default
        initial guess.
    p_nominal : array (n_p,)
        Nominal parameters (plant and controller).
    q0 : array (n_q,)
        Nominal initial state (the controller state starts at zero).
    uncertainty : Uncertainty
        The bounds behind the tubes (``n_p`` parameter and ``n_q`` initial-state
        bounds); an ellipsoid (eq. 13).
    dt : float
        RK4 step and constraint grid (s).
    n_steps : int
        Number of steps ``N``; the horizon ``N dt`` may exceed the reference's duration
        (the reference then holds at ``goal``).
    sensitivity_stride : int, keyword-only
        The sensitivities behind the tubes are propagated with the step
        ``sensitivity_stride * dt`` (a divisor of ``n_steps``; default 1, the grid
        itself) and interpolated onto the grid, with the fine-grid repair of the module
        docstring.
    threads : int, keyword-only
        Threads for the constraint Jacobian when CasADi evaluates it (the largest
        divisor of the number of free coefficients not above it; default: the cores,
        at most 4). 1 uses CasADi's own.
    max_repair_rounds : int, keyword-only
        Most re-solves of the fine-grid repair, or of the offsets' fixed point with
        ``tube_order`` 2 or 3 (default 4).
    tube_order : {1, 2, 3}, keyword-only
        The order of the tubes that tighten the constraints: 1 (default, eq. 17), 2
        (plus the set's bound on the second-order term) or 3 (the outputs' also plus the
        third-order term), through the offsets' fixed point of
        :mod:`sensitube.planning.tube_order`; the NLP itself is unchanged.
    compile : bool or None, keyword-only
        Evaluate the NLP's functions and exact Jacobians with compiled tangent kernels
        (:mod:`sensitube.planning.compiled_nlp`; the same numbers to rounding, about ten
        times faster, one compilation per problem, cached on disk). ``None`` (default):
        when a compiler is found, the system's ``compile`` is not ``False`` and the
        problem is long enough to repay the compilation (sensitivity steps times free
        coefficients at least :data:`~sensitube.planning.compiled_nlp.MIN_WORK`), else
        CasADi's virtual machine, with one warning line if the kernels fail; ``True``:
        the kernels or a ``KernelsRequired`` error; ``False``: CasADi only.

    Notes
    -----
    Build the problem with :meth:`minimise`, :meth:`output_constraint` and
    :meth:`input_constraint`, then :meth:`solve`.
    """

    def __init__(self, system: ClosedLoopSystem, reference: PolynomialReference, p_nominal, q0,
                 uncertainty: Uncertainty, dt: float = 0.01, n_steps: int = 200, *,
                 sensitivity_stride: int = 1, threads: int | None = None,
                 max_repair_rounds: int = 4, compile: bool | None = None,
                 tube_order: int = 1):
        if not isinstance(system, ClosedLoopSystem):
            raise TypeError(f"system must be a ClosedLoopSystem, got {type(system).__name__}")
        if not isinstance(reference, PolynomialReference):
            raise TypeError(f"reference must be a PolynomialReference, got "
                            f"{type(reference).__name__}")
        if reference.is_symbolic:
            raise ValueError("reference must have numeric coefficients (the initial guess)")
        if reference.n_free < 1:
            raise ValueError("reference must have n_free >= 1: the free coefficients are the "
                             "decision variables")
        if reference.size != system.n_r:
            raise ValueError(f"reference gives {reference.size} entries, the controller takes "
                             f"n_r = {system.n_r}")
        uncertainty = uncertainty_for(uncertainty, system)
        if uncertainty.initial_state_set is not None:
            raise ValueError("uncertainty: RobustTrajectoryProblem takes one set over gamma "
                             "(ellipsoid, box or superquadric), not a product of two")
        self.system, self.reference, self.uncertainty = system, reference, uncertainty
        self.p_nominal = as_vector("p_nominal", p_nominal, system.n_p)
        self.q0 = as_vector("q0", q0, system.n_q)
        self.dt = system.discretisation.check_step(as_positive_float("dt", dt))
        self.n_steps = as_count("n_steps", n_steps)
        self.sensitivity_stride = as_count("sensitivity_stride", sensitivity_stride)
        if system.sample_period is not None and self.sensitivity_stride != 1:
            raise ValueError(f"sensitivity_stride = {self.sensitivity_stride}: a sampled-data "
                             f"loop's sensitivities are those of its one-period map, so they "
                             f"step with dt = sample_period; use sensitivity_stride = 1")
        if self.n_steps % self.sensitivity_stride:
            raise ValueError(f"sensitivity_stride = {self.sensitivity_stride} must divide "
                             f"n_steps = {self.n_steps}")
        self.threads = None if threads is None else as_count("threads", threads)
        self.max_repair_rounds = as_count("max_repair_rounds", max_repair_rounds, minimum=0)
        self.tube_order = check_tube_order(tube_order)
        if compile is not None and not isinstance(compile, (bool, np.bool_)):
            raise TypeError(f"compile must be True, False or None, got {compile!r}")
        self.compile = None if compile is None else bool(compile)
        weights = uncertainty.semi_axes**2
        if not uncertainty.include_initial_state:
            weights[system.n_p:] = 0.0
        #: Columns of ``S`` with a non-zero bound, and their weights ``W_jj``.
        self.columns = np.flatnonzero(weights > 0)
        self._weights = weights[self.columns]
        self._running_cost: ca.Function | None = None
        self._outputs: list[_OutputConstraint] = []
        self._inputs: _Bounds | None = None
        self._solvers: dict = {}
        self._cost_scales: dict = {}
        self._graphs: dict = {}
        self._compiled: dict = {}
        self._counters: dict = {}

    # ------------------------------------------------------------------ building
    def minimise(self, running_cost: Callable) -> "RobustTrajectoryProblem":
        """Minimise :math:`\\int \\ell(q, u, p)\\, dt` (trapezoidal on the grid); replaces
        a previous cost. ``running_cost(q, u, p)`` takes CasADi columns and returns a
        scalar. Without a cost the problem is a feasibility problem."""
        if not callable(running_cost):
            raise TypeError(f"running_cost must be callable (q, u, p) -> scalar, "
                            f"got {type(running_cost).__name__}")
        n_q, n_u, n_p = self.system.n_q, self.system.n_u, self.system.n_p
        q, u, p = ca.SX.sym("q", n_q), ca.SX.sym("u", n_u), ca.SX.sym("p", n_p)
        value = running_cost(q, u, p)
        if not isinstance(value, (ca.SX, ca.DM, int, float)) or ca.SX(value).numel() != 1:
            raise TypeError("running_cost must return a CasADi scalar")
        self._running_cost = ca.Function("running_cost", [q, u, p], [ca.SX(value)])
        self._solvers.clear()
        self._cost_scales.clear()
        self._graphs.clear()
        self._compiled.clear()
        return self

    def output_constraint(self, f_y: Callable, lower=None, upper=None, *, epsilon: float = 1e-6,
                          scale: float = 1.0, name: str | None = None) -> "RobustTrajectoryProblem":
        """Require ``lower <= y - alpha_y`` and ``y + alpha_y <= upper`` at every grid time,
        ``y = f_y(q, p)`` (CasADi columns in, a vector out; ``p`` the plant parameters).
        ``lower``/``upper``: a number or one per entry of ``y`` (``+-inf`` to leave an
        entry free). ``epsilon`` smooths the tube (docs/planning.md); IPOPT sees
        the slacks divided by ``scale`` (a typical size of the margin, in ``y``'s unit);
        ``name`` labels the rows (default ``y<i>``)."""
        if not callable(f_y):
            raise TypeError(f"f_y must be callable (q, p) -> vector, got {type(f_y).__name__}")
        label = f"y{len(self._outputs)}" if name is None else str(name)
        try:
            derivatives = output_function(f_y, self.system.n_q, self.system.n_p)
        except TypeError as error:
            raise TypeError(f"f_y: {error}") from error
        n_y = derivatives.numel_out(0)
        bounds = _bounds("output_constraint", lower, upper, n_y, epsilon,
                         [f"{label}[{i}]" for i in range(n_y)], scale)
        self._outputs.append(_OutputConstraint(f_y, derivatives, bounds))
        self._solvers.clear()
        self._cost_scales.clear()
        self._graphs.clear()
        self._compiled.clear()
        return self

    def input_constraint(self, lower=None, upper=None, *,
                         epsilon: float = 1e-6,
                         scale: float | None = None) -> "RobustTrajectoryProblem":
        """Require ``lower <= u - alpha_u`` and ``u + alpha_u <= upper`` at every grid time
        (a number or ``n_u`` numbers each); replaces previous input limits. IPOPT sees the
        slacks divided by ``scale`` (default: the largest finite ``|bound|``)."""
        self._inputs = _bounds("input_constraint", lower, upper, self.system.n_u, epsilon,
                               self.system.input_names, scale)
        self._solvers.clear()
        self._cost_scales.clear()
        self._graphs.clear()
        self._compiled.clear()
        return self

    @property
    def row_names(self) -> tuple[str, ...]:
        """Names of the constraint rows at one grid time, in the order of the NLP."""
        names = [n for c in self._outputs for n in c.bounds.row_names()]
        return tuple(names + (self._inputs.row_names() if self._inputs else []))

    def _row_scales(self) -> np.ndarray:
        """The ``scale`` of each row of :attr:`row_names`."""
        groups = [c.bounds for c in self._outputs] + ([self._inputs] if self._inputs else [])
        return np.concatenate([np.full(b.row_count(), b.scale) for b in groups])

    def _coefficient_vector(self, start) -> np.ndarray:
        shape = (self.reference.n, self.reference.n_free)
        if start is None:
            values = self.reference.coefficients
        elif isinstance(start, Plan):
            values = start.coefficients
        else:
            values = as_finite_array("start", start)
        if values.shape != shape and values.shape != (math.prod(shape),):
            raise ValueError(f"start must be a Plan or coefficients of shape {shape}, got "
                             f"{values.shape}")
        return np.asarray(values, dtype=float).reshape(-1)

    def solve(self, robust: bool = True, start=None, options: dict | None = None, *,
              advance: Callable[[], None] | None = None) -> Plan:
        """Solve the robust (``robust=True``) or the nominal TO with IPOPT.

        ``start``: a :class:`Plan` or free coefficients (``(n, n_free)`` or flat) as the
        initial guess (default: the reference's coefficients). A Plan also hands over
        its constraint multipliers, and IPOPT then starts warm (:data:`WARM_START_OPTIONS`;
        through the kernels on the entries near active only, :data:`WARM_SCREEN_SLACK`).
        ``options``: IPOPT options merged over :data:`DEFAULT_OPTIONS`. The solver is
        built on the first call for each ``robust``, warm or cold start and options, and
        reused (``Plan.setup_s`` is 0 then). ``advance()`` is called once per IPOPT
        iteration (a progress bar ends at :attr:`Plan.iterations`).

        With ``sensitivity_stride > 1`` and ``robust``, the solution is checked on the
        grid with the tubes of the full propagation and repaired where the interpolated
        tubes fell short (docs/planning.md): ``Plan.repair_rounds`` re-solves, each
        warm; ``iterations`` and ``solve_time_s`` count all of them. With
        ``tube_order=2`` and ``robust``, the offsets carry the second-order term and
        are re-computed after each solve until they stop moving
        (:mod:`sensitube.planning.tube_order`; ``Plan.offset_change``,
        ``Plan.offsets_converged``).

        A plan IPOPT did not solve is returned with ``converged`` False, and a
        :class:`PlanNotConverged` warning gives its status and worst violation.
        """
        if not isinstance(robust, (bool, np.bool_)):
            raise TypeError(f"robust must be True or False, got {robust!r}")
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"options must be a dict of IPOPT options, got {type(options).__name__}")
        robust = bool(robust)
        guess = self._coefficient_vector(start)
        rows = len(self.row_names)
        multipliers = None
        if isinstance(start, Plan) and start.multipliers is not None \
                and start.multipliers.size == rows * self.n_steps:
            multipliers = start.multipliers
        cold = dict(DEFAULT_OPTIONS, **(options or {}))
        warm = {**cold, **WARM_START_OPTIONS, **(options or {})}  # the user's options win
        advance = advance or (lambda: None)
        began = time.perf_counter()
        screened = (multipliers is not None and math.isfinite(WARM_SCREEN_SLACK)
                    and self.compiled_nlp(robust) is not None)
        if screened:  # the solvers are built in the solve: its setup_s is the kernels'
            setup_s, began = time.perf_counter() - began, time.perf_counter()
        else:
            solver, setup_s = self._built(robust, warm if multipliers is not None else cold)
            began = time.perf_counter()
        repairing = robust and (self.sensitivity_stride > 1 or self.tube_order >= 2
                                or self.uncertainty.signals is not None)
        # orders 2, 3 start from the order-1 repair's offsets (tube_order module docstring)
        offsets = (self._check_grid(guess, tube_order=1)[0] if repairing
                   else np.zeros((rows, self.n_steps)))
        counter = self._iterations(guess.size, rows * self.n_steps, rows * self.n_steps)
        counter.advance = advance

        def warm_run(c, lam):  # (result, stats, iterations) from c and its multipliers
            nonlocal building
            if screened:
                return self._screened_run(robust, warm, c, lam, offsets, advance,
                                          WARM_SCREEN_SLACK)
            solver, extra = self._built(robust, warm)
            building += extra
            result, stats = self._run(solver, c, lam, offsets, counter)
            return result, stats, int(stats["iter_count"])

        building = 0.0
        if multipliers is not None:
            result, stats, iterations = warm_run(guess, multipliers)
        else:
            result, stats = self._run(solver, guess, None, offsets, counter)
            iterations = int(stats["iter_count"])
        rounds, change, settled = 0, 0.0, True
        while repairing:
            c = np.array(result["x"]).reshape(-1)
            updated, settled, change = next_offsets(self.tube_order, offsets,
                                                    *self._check_grid(c), self._row_epsilons())
            if settled or rounds >= self.max_repair_rounds:
                break
            offsets = updated
            result, stats, more = warm_run(c, np.array(result["lam_g"]).reshape(-1))
            iterations, rounds = iterations + more, rounds + 1
        elapsed = time.perf_counter() - began
        reference = self.reference.with_coefficients(np.array(result["x"]).reshape(-1))
        evaluation = self.evaluate(reference)
        plan = Plan(robust=robust, reference=reference, converged=bool(stats["success"]),
                    status=str(stats["return_status"]), iterations=iterations,
                    solve_time_s=elapsed - building, setup_s=setup_s + building,
                    multipliers=np.array(result["lam_g"]).reshape(-1),
                    tube_offsets=offsets.T.copy(), repair_rounds=rounds,
                    tube_order=self.tube_order, offset_change=change,
                    offsets_converged=bool(settled), **evaluation)
        if not plan.converged:  # never a failed plan without a word
            warnings.warn(PlanNotConverged(not_converged_message(plan)), stacklevel=2)
        return plan
