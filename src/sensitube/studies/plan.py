r"""Robust trajectory optimisation with sensitivity tubes (paper Sect. VI, eqs. 25-27).

The problem
-----------
The Tilthex flies a rest-to-rest full-pose reference from ``start`` to ``goal`` in
``T`` seconds, each DoF (x, y, z, roll, pitch, yaw) a 7th-order polynomial. The six
boundary conditions per DoF of problem (25) (pose, zero velocity and zero acceleration
at both ends) are eliminated exactly by :func:`sensitube.robots.tilthex.reference.rest_to_rest`, so
the decision variables are its 12 free coefficients ``c`` (two per DoF, in m or rad)
and every iterate meets the boundary conditions. Along the nominal closed loop
:math:`(q, u)(t_k)` of that reference (controller and plant at the nominal parameters),

.. math::

    \min_c\ E(c) = \sum_{k=0}^{N} w_k\, \Delta t \sum_{i=1}^{6} k_{\tau,i}\,
    \omega_{p_i}^3(t_k) \qquad (\omega_{p_i}^3 = u_i^{3/2},\ w_0 = w_N = \tfrac12,\
    w_k = 1 \text{ otherwise})

    \text{s.t.}\quad u_{\min} \le u_i(t_k) - \alpha_{u_i}(t_k), \qquad
    u_i(t_k) + \alpha_{u_i}(t_k) \le u_{\max},

    d_{p_i}(t_k) - \alpha_{d_{p_i}}(t_k) \ge r_{obs} + r_{props}
    \quad (\text{eqs. 26-27}), \qquad k = 1, \dots, N,\ i = 1, \dots, 6,

with :math:`d_{p_i} = \|p + R\, p_i - p_{obs}\|` the distance of propeller ``i`` to the
obstacle centre. :math:`E` is the paper's power sum integrated in time (trapezoidal
rule), an energy in joules that does not depend on the grid. At :math:`t_0` the
state, the reference and the sensitivities are fixed by the boundary conditions, so
those constraints do not depend on ``c``; :class:`TrajectoryOptimisation` checks them
once and leaves them out of the NLP.

Tubes (eqs. 17, 27)
-------------------
:math:`\Gamma_{d_i} = (\partial d_{p_i}/\partial q)\,\Gamma` (eq. 27); the propeller
positions depend on ``q`` only (the arm geometry is not among the uncertain
parameters), so there is no :math:`\partial d/\partial p` term. The input sensitivity
is :math:`[\Theta\ \Phi]` of :meth:`ClosedLoopSystem.input_function`. Radii are eq. (17),
made differentiable where the sensitivity vanishes:

.. math::

    \alpha = \sqrt{G W G^T + \varepsilon^2}, \qquad 0 \le \alpha - \alpha_{(17)} \le \varepsilon,

with :math:`\varepsilon` = 1 µm for distances and 1 rad²/s² for inputs
(:class:`TubeConstraints`), so the tightening is never smaller than eq. (17).

Only the uncertain quantities with a non-zero bound matter (:math:`W_{jj} = 0`
otherwise). The planner keeps those columns of :math:`S = \partial x/\partial\gamma`
alone: it evaluates the engine's ``sensitivity_step_function`` and ``input_function``
symbolically (``casadi.SX``) with the other columns set to structural zeros, which
CasADi prunes, giving the exact RK4 sensitivities of the kept columns at a fraction of
the cost (10 of 46 columns for the experiment set). When the engine functions cannot
be called with ``SX`` (e.g. compiled), it falls back to the full ``MX`` evaluation.

Two grids and the fine-grid repair
----------------------------------
The nominal closed loop and all constraints live on the grid ``dt`` (default 0.01 s,
the grid of the verification and of the Monte Carlo runs): between grid points a
grazing distance dips by up to :math:`\tfrac{h^2}{8}\max|\ddot d|`, about 0.3 mm for
h = 0.03 s at this speed, so the constraints must be on the fine grid. The
sensitivities, the expensive part (a ``24 x 10`` matrix per step against the state's
24), are propagated with the coarser step ``sensitivity_dt`` (default 0.03 s); the
output sensitivities :math:`[\Theta\ \Phi]` and :math:`\Gamma_d` (smooth in time,
unlike the radii, which have a kink wherever a sensitivity crosses zero) are
interpolated linearly onto the ``dt`` grid and the radii computed there.

Linear interpolation of a smooth :math:`\Gamma_d` errs by up to
:math:`\tfrac{h^2}{8}\max|\ddot\Gamma_d|` between nodes, so the interpolated radius
:math:`\hat\alpha` can fall short of the fine-grid radius :math:`\alpha` of the full
propagation (by about 30 µm against a 2.9 cm tube for the default problem), and a
plan that meets :math:`d - \hat\alpha \ge r_{obs} + r_{props}` with equality would
violate the fine-grid constraint by that much. :meth:`TrajectoryOptimisation.solve`
removes this defect with constant offsets :math:`\delta \ge 0` per grid point and
constraint (a parameter of the NLP, so no rebuild):

.. math::

    d_{p_i}(t_k) - \hat\alpha_{d_{p_i}}(t_k) - \delta_{d,ik} \ge r_{obs} + r_{props},
    \qquad \delta \leftarrow \max\bigl(\delta,\ \alpha(c) - \hat\alpha(c)\bigr),

(the same for the input rows). The offsets start at the shortfall at the initial
guess; after each solve, the fine-grid tubes at the solution :math:`c` are computed
from the full propagation, and where the fine-grid margin is below
:math:`-10^{-7}` m (or :math:`-0.1` rad²/s²) the offsets are raised to the shortfall at
``c`` and the problem is re-solved from ``c`` with a warm start. Since the shortfall is
a smooth function of ``c`` and the re-solve moves ``c`` little, the fine-grid margin
after a round is the change of the shortfall, second order; ``max_repair_rounds``
(default 4) bounds the rounds, and from the nominal plan the default problem needs
none after the initial offsets. The offsets never loosen a constraint (where the
interpolation over-estimates they stay 0). :func:`evaluate_plan` recomputes every tube
on the fine grid from the full propagation, and ``sensitube plan`` reports both margins
and the rounds (``fine_grid_repair_rounds``, ``max_fine_grid_offset_m``).

Derivatives and solver
----------------------
IPOPT (bundled with CasADi). First derivatives are exact: CasADi differentiates the
objective and the constraints, tubes included, through the RK4 recursion of the
closed loop and of its sensitivities (``mapaccum``; forward mode, one direction per
free coefficient, the 12 directions split over the cores). The Hessian of the
Lagrangian is IPOPT's limited-memory BFGS approximation
(``hessian_approximation = limited-memory``) with a history of 30 pairs, more than the
12 variables, so it is a full quasi-Newton Hessian. An exact Hessian needs second
derivatives of the tubes, i.e. third derivatives of the closed loop through the whole
propagation: tried on the 0.03 s grid it took 11 s to build and 3.9 s per evaluation
(23 iterations, 104 s) against 0.3-0.5 s per Jacobian. Scaling: the objective is
:math:`E/E_{hover}` (the energy of hovering for ``T``), input constraints are in units
of :math:`u_{\max}` and distance constraints in units of 0.1 m, so everything IPOPT
sees is O(1).
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass, field
from typing import ClassVar

import casadi as ca
import numpy as np

from ..core._checks import as_count, as_finite_array, as_positive_float, as_vector
from ..robots.tilthex.reference import PoseReference, rest_to_rest
from ..robots.tilthex import model as tilthex
from ..core.system import ClosedLoopSystem, stage_times
from ..core.trajectory import Trajectory, output_sensitivity
from ..core.uncertainty import Uncertainty

__all__ = [
    "DEFAULT_SOLVER_OPTIONS",
    "N_FREE",
    "NominalConstraints",
    "Obstacle",
    "Plan",
    "PlanEvaluation",
    "PlanningProblem",
    "TrajectoryOptimisation",
    "TubeConstraints",
    "benchmark_solve",
    "plan_views",
    "count_violations",
    "evaluate_plan",
    "perturbed_distances",
    "problem_from",
    "propeller_distances",
    "run_plan",
    "steps_of",
    "uncertainty_from",
]

#: Number of free coefficients of :func:`rest_to_rest` (2 per DoF).
N_FREE = 12
#: Units of the scaled distance constraints (m).
_DISTANCE_SCALE = 0.1
#: How far (m) a run may leave a distance tube before it counts as outside.
_TUBE_TOLERANCE_M = 1e-5
#: Fine-grid shortfalls the repair of :meth:`TrajectoryOptimisation.solve` leaves
#: (m, rad^2/s^2): a tenth of the 1 µm and 1 rad^2/s^2 of the tube epsilons.
_REPAIR_TOLERANCE_M = 1e-7
_REPAIR_TOLERANCE_INPUT = 0.1

#: IPOPT options used unless overridden (see the module docstring).
DEFAULT_SOLVER_OPTIONS = {
    "hessian_approximation": "limited-memory",
    "limited_memory_max_history": 30,
    "tol": 1e-5,
    "acceptable_tol": 1e-4,
    "constr_viol_tol": 1e-6,
    "max_iter": 200,
}


# --------------------------------------------------------------------------- problem data
@dataclass(frozen=True)
class Obstacle:
    """A spherical obstacle: ``centre`` (3,) in the world frame (m) and ``radius`` (m)."""

    centre: np.ndarray
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "centre", as_vector("obstacle centre", self.centre, 3))
        object.__setattr__(self, "radius", as_positive_float("obstacle radius", self.radius))


@dataclass(frozen=True)
class PlanningProblem:
    """Problem (25) for the Tilthex: boundary poses, horizon, grids and obstacle.

    Parameters
    ----------
    start, goal : 6 numbers
        ``[x, y, z, roll, pitch, yaw]`` (m, rad) at ``t = 0`` and ``t = T``; the robot
        starts at rest at ``start`` and the reference ends at rest at ``goal``.
    obstacle : Obstacle
    duration : float
        ``T`` in s.
    dt : float
        RK4 step of the nominal closed loop and the grid of the constraints (s).
    sensitivity_dt : float, optional
        RK4 step of the sensitivities behind the tube radii (s), a whole multiple of
        ``dt`` (default ``dt``); the output sensitivities are interpolated linearly onto the
        ``dt`` grid and the interpolation error repaired (see the module docstring).
    propeller_radius : float
        ``r_props`` (m), the sphere around each propeller centre.
    """

    start: np.ndarray
    goal: np.ndarray
    obstacle: Obstacle
    duration: float = 3.0
    dt: float = 0.01
    sensitivity_dt: float | None = None
    propeller_radius: float = tilthex.NOMINAL_MODEL.propeller_radius

    def __post_init__(self):
        object.__setattr__(self, "start", as_vector("start", self.start, 6))
        object.__setattr__(self, "goal", as_vector("goal", self.goal, 6))
        if not isinstance(self.obstacle, Obstacle):
            raise TypeError(f"obstacle must be an Obstacle, got {type(self.obstacle).__name__}")
        object.__setattr__(self, "duration", as_positive_float("duration", self.duration))
        object.__setattr__(self, "dt", as_positive_float("dt", self.dt))
        coarse = self.dt if self.sensitivity_dt is None else self.sensitivity_dt
        object.__setattr__(self, "sensitivity_dt", as_positive_float("sensitivity_dt", coarse))
        object.__setattr__(self, "propeller_radius",
                           as_positive_float("propeller_radius", self.propeller_radius))
        steps_of(self.duration, self.dt)
        steps_of(self.duration, self.sensitivity_dt, "sensitivity_dt")
        if self.n_steps % self.n_sensitivity_steps:
            raise ValueError(f"sensitivity_dt = {self.sensitivity_dt} s must be a whole multiple "
                             f"of dt = {self.dt} s")

    @property
    def n_steps(self) -> int:
        """Steps of the nominal closed loop and the constraint grid."""
        return steps_of(self.duration, self.dt)

    @property
    def n_sensitivity_steps(self) -> int:
        """Steps of the sensitivity propagation."""
        return steps_of(self.duration, self.sensitivity_dt, "sensitivity_dt")

    @property
    def safe_distance(self) -> float:
        """``r_obs + r_props`` (m): the right-hand side of eq. (26) without the tube."""
        return self.obstacle.radius + self.propeller_radius

    @property
    def initial_state(self) -> np.ndarray:
        """The robot at rest at ``start`` (18,)."""
        return tilthex.hover_state(self.start[:3], self.start[3:])

    def reference(self, free=None) -> PoseReference:
        """The rest-to-rest reference with free coefficients ``free`` (6, 2) (default 0:
        the straight-line minimum-jerk profile)."""
        return rest_to_rest(self.start, self.goal, self.duration, free)


def steps_of(duration: float, dt: float, name: str = "dt") -> int:
    """``duration / dt`` as a whole number of steps, or ``ValueError`` naming ``name``."""
    n_steps = int(round(duration / dt))
    if n_steps < 1 or abs(n_steps * dt - duration) > 1e-9 * duration:
        raise ValueError(f"duration {duration} s must be a whole number of steps "
                         f"{name} = {dt} s")
    return n_steps


def propeller_distances(q, obstacle: Obstacle):
    """Distances ``d_{p_i} = ||p_{p_i}(q) - p_obs||`` (m) of the 6 propeller centres to the
    obstacle centre (eq. 26); CasADi column (6) for a CasADi state ``q`` (18 entries)."""
    centres = tilthex.propeller_positions(q)
    offsets = centres - ca.repmat(ca.DM(obstacle.centre), 1, 6)
    return ca.sqrt(ca.sum1(offsets**2)).T


def _distance_batch(states: np.ndarray, obstacle: Obstacle) -> np.ndarray:
    """Distances ``(..., 6)`` for states ``(..., >= 18)`` (only the first 18 are used)."""
    q = ca.SX.sym("q", tilthex.N_STATES)
    lead = states.shape[:-1]
    flat = np.asarray(states[..., : tilthex.N_STATES]).reshape(-1, tilthex.N_STATES)
    function = ca.Function("distances", [q], [propeller_distances(q, obstacle)])
    values = np.array(function.map(flat.shape[0])(flat.T)).T
    return values.reshape(lead + (6,))


# --------------------------------------------------------------------------- strategies
@dataclass(frozen=True)
class NominalConstraints:
    """The non-robust TO (Fig. 5b): the constraints of (25) on the nominal closed loop,
    without tubes."""

    name: ClassVar[str] = "nominal"

    @property
    def tubes(self) -> bool:
        return False

    def columns(self, n_gamma: int) -> np.ndarray:
        """Columns of ``S`` the constraints need: none."""
        return np.zeros(0, dtype=int)


@dataclass(frozen=True)
class TubeConstraints:
    r"""The robust TO (Fig. 5a): constraints tightened by the tubes of ``uncertainty``
    (eqs. 17, 26, 27), in the layout of ``tilthex.make_system(residual_wrench=True)``
    (28 parameters, 18 initial states).

    ``epsilon_distance`` (m) and ``epsilon_input`` (rad²/s²) are the :math:`\varepsilon`
    of :math:`\alpha = \sqrt{G W G^T + \varepsilon^2}`.
    """

    uncertainty: Uncertainty
    epsilon_distance: float = 1e-6
    epsilon_input: float = 1.0
    name: ClassVar[str] = "robust"

    def __post_init__(self):
        if not isinstance(self.uncertainty, Uncertainty):
            raise TypeError(f"uncertainty must be an Uncertainty, got "
                            f"{type(self.uncertainty).__name__}")
        for name in ("epsilon_distance", "epsilon_input"):
            as_positive_float(name, getattr(self, name))

    @property
    def tubes(self) -> bool:
        return True

    def columns(self, n_gamma: int) -> np.ndarray:
        """Columns of ``S`` with a non-zero bound (the only ones that reach a tube)."""
        semi_axes = self.uncertainty.semi_axes
        if semi_axes.size != n_gamma:
            raise ValueError(f"uncertainty has {semi_axes.size} bounds (parameters + initial "
                             f"states), the system needs {n_gamma}: build it with "
                             "tilthex.uncertainty(..., residual_wrench=...)")
        return np.flatnonzero(semi_axes > 0)


# --------------------------------------------------------------------------- symbolic pieces
def _embed(S_kept, columns: np.ndarray, n_gamma: int):
    """The ``n_x x n_gamma`` matrix with ``S_kept`` in ``columns`` and zeros elsewhere."""
    kind = ca.SX if isinstance(S_kept, ca.SX) else ca.MX
    blocks, previous = [], 0
    for j, column in enumerate(columns):
        if column > previous:
            blocks.append(kind.zeros(S_kept.shape[0], int(column) - previous))
        blocks.append(S_kept[:, j])
        previous = int(column) + 1
    if previous < n_gamma:
        blocks.append(kind.zeros(S_kept.shape[0], n_gamma - previous))
    return ca.horzcat(*blocks)


def _kept_column_functions(system: ClosedLoopSystem, columns: np.ndarray):
    """``step(x, S, rr, p, dt) -> (x+, S+)`` and ``inputs(x, S, r, p) -> (u, dU)`` for the
    kept ``columns`` of ``S``, from the engine's functions (see the module docstring)."""
    n_x, n_gamma, m = system.n_x, system.n_gamma, len(columns)
    kept = [int(c) for c in columns]
    for kind in (ca.SX, ca.MX):
        x, S = kind.sym("x", n_x), kind.sym("S", n_x, m)
        rr, r = kind.sym("rr", 3 * system.n_r), kind.sym("r", system.n_r)
        p, dt = kind.sym("p", system.n_p), kind.sym("dt")
        try:
            x_next, S_next = system.sensitivity_step_function(x, _embed(S, columns, n_gamma),
                                                              rr, p, dt)
            u, dU = system.input_function(x, _embed(S, columns, n_gamma), r, p)
        except (NotImplementedError, RuntimeError, TypeError):
            if kind is ca.MX:
                raise
            continue
        step = ca.Function("kept_sensitivity_step", [x, S, rr, p, dt],
                           [x_next, S_next[:, kept]])
        inputs = ca.Function("kept_input_sensitivity", [x, S, r, p], [u, dU[:, kept]])
        return step, inputs
    raise AssertionError("unreachable")


def _interpolation(n_coarse: int, n_fine: int) -> np.ndarray:
    """``(n_coarse+1, n_fine+1)`` weights of linear interpolation from a coarse uniform grid
    to a fine one with the same ends (``n_fine`` a multiple of ``n_coarse``)."""
    ratio = n_fine // n_coarse
    weights = np.zeros((n_coarse + 1, n_fine + 1))
    fine = np.arange(n_fine + 1)
    below, fraction = np.minimum(fine // ratio, n_coarse - 1), (fine % ratio) / ratio
    fraction[-1] = 1.0
    weights[below, fine] = 1.0 - fraction
    weights[below + 1, fine] += fraction
    return weights


def _jacobian_threads() -> int:
    cores = min(os.cpu_count() or 1, 4)
    return max(n for n in (1, 2, 3, 4) if n <= cores and N_FREE % n == 0)


def _tube(G, weights, epsilon: float):
    """Rows of ``sqrt(G W G^T + eps^2)`` for a diagonal ``W`` (CasADi)."""
    if G.shape[1] == 0:
        return ca.DM.zeros(G.shape[0], 1) + epsilon
    return ca.sqrt(ca.mtimes(G**2, ca.DM(weights)) + epsilon**2)


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Plan:
    """A solved problem (25): the free coefficients and how the solve went.

    ``objective`` is the scaled objective :math:`E/E_{hover}` on the constraint grid;
    ``multipliers`` are IPOPT's constraint multipliers (for warm starts);
    ``tube_offsets (N, 12)`` the fine-grid repair offsets the plan was solved with (6
    input offsets in rad^2/s^2, 6 distance offsets in m per grid time ``t_1..t_N``,
    zeros without tubes) and ``repair_rounds`` the re-solves they took.
    """

    strategy: str
    free: np.ndarray
    reference: PoseReference
    converged: bool
    status: str
    iterations: int
    setup_s: float
    solve_time_s: float
    objective: float
    initial_guess: str
    multipliers: np.ndarray = field(repr=False, default=None)
    tube_offsets: np.ndarray = field(repr=False, default=None)
    repair_rounds: int = 0


class TrajectoryOptimisation:
    """Problem (25) for one constraint strategy, built once (the setup) and solved on demand.

    Parameters
    ----------
    problem : PlanningProblem
    constraints : NominalConstraints or TubeConstraints
    solver_options : dict, optional
        IPOPT options on top of :data:`DEFAULT_SOLVER_OPTIONS`.
    warm_start : bool
        Configure IPOPT to start from a previous plan's point and multipliers
        (``warm_start_init_point``, small initial barrier parameter).
    system : ClosedLoopSystem, optional
        ``tilthex.make_system(residual_wrench=True)`` by default.
    threads : int, optional
        Threads for the constraint Jacobian (a divisor of 12; default: the largest one
        not above the number of cores, at most 4). 1 uses CasADi's own Jacobian.
    max_repair_rounds : int
        Most re-solves of the fine-grid repair (see the module docstring); 0 keeps
        only the offsets from the initial guess.

    Attributes
    ----------
    setup_s : float
        Wall time of building the symbolic problem and the solver (s).
    objective_function, constraint_function : casadi.Function
        ``c (12) -> E/E_hover`` and ``c (12) -> g (18 N)``, the scaled constraints
        ``g >= 0``, grid-major: at each ``t_k`` (k = 1..N) the 6 lower input margins,
        the 6 upper input margins (units of ``u_max``) and the 6 obstacle margins
        (units of 0.1 m), without repair offsets. ``c`` is ``free`` flattened
        column-major (``free[:, 0]`` first).
    tightened_constraint_function : casadi.Function
        ``(c, offsets (12 N)) -> g``, the same with the fine-grid repair offsets
        (``Plan.tube_offsets (N, 12)`` flattened: per ``t_k`` 6 input offsets in
        rad^2/s^2, then 6 distance offsets in m) subtracted from the margins.

    Raises
    ------
    ValueError
        When the constraints at ``t = 0``, which no plan can change, are violated (e.g.
        an initial-position bound so large that the input tube leaves the input bounds).
    """

    def __init__(self, problem: PlanningProblem, constraints, *, solver_options=None,
                 warm_start: bool = False, system: ClosedLoopSystem | None = None,
                 threads: int | None = None, max_repair_rounds: int = 4):
        started = time.perf_counter()
        if not isinstance(problem, PlanningProblem):
            raise TypeError(f"problem must be a PlanningProblem, got {type(problem).__name__}")
        if not isinstance(constraints, (NominalConstraints, TubeConstraints)):
            raise TypeError("constraints must be NominalConstraints() or TubeConstraints(...), "
                            f"got {type(constraints).__name__}")
        self.problem, self.constraints = problem, constraints
        self.system = system or tilthex.make_system(residual_wrench=True)
        self.nominal_parameters = tilthex.nominal_parameters(self.system.n_p > tilthex.N_PARAMETERS)
        self.warm_start = bool(warm_start)
        self.max_repair_rounds = as_count("max_repair_rounds", max_repair_rounds, minimum=0)
        self._build()
        self._options = dict(DEFAULT_SOLVER_OPTIONS, **(solver_options or {}))
        self._options.setdefault("print_level", 0)
        self._options.setdefault("sb", "yes")
        self._iterations = _IterationCounter(self._nlp["x"].numel(), self._nlp["g"].numel(),
                                             self._nlp["p"].numel())
        self.threads = _jacobian_threads() if threads is None else as_count("threads", threads)
        self._jacobian = self._parallel_jacobian(self.threads) if self.threads > 1 else None
        self._solvers = {}
        self._solver_for(self.warm_start)
        self.setup_s = time.perf_counter() - started

    def _solver_for(self, warm: bool):
        """The IPOPT instance, cold or configured for warm starts (built once each)."""
        if warm not in self._solvers:
            options = dict(self._options)
            if warm:
                options.update(warm_start_init_point="yes", mu_init=1e-5,
                               warm_start_bound_push=1e-6, warm_start_mult_bound_push=1e-6)
            solver = {"ipopt": options, "print_time": False,
                      "iteration_callback": self._iterations}
            if self._jacobian is not None:
                solver["jac_g"] = self._jacobian
            self._solvers[warm] = ca.nlpsol(f"plan_{self.constraints.name}", "ipopt", self._nlp,
                                            solver)
        return self._solvers[warm]

    # ---------------------------------------------------------------- building
    def _build(self):
        problem, system = self.problem, self.system
        N, dt, T = problem.n_steps, problem.dt, problem.duration
        p = self.nominal_parameters
        self.columns = columns = self.constraints.columns(system.n_gamma)

        # Reference stages as functions of the free coefficients.
        t_sym, free_sym = ca.SX.sym("t"), ca.SX.sym("free", 6, 2)
        reference = ca.Function("reference", [t_sym, free_sym],
                                [problem.reference(free_sym)(t_sym)])
        z = ca.MX.sym("c", N_FREE)
        free = ca.reshape(z, 6, 2)

        def stages(step: float, n: int):
            grid, mid = stage_times(step, n)
            on_grid = reference.map(n + 1)(ca.DM(grid).T, free)
            at_mid = reference.map(n)(ca.DM(mid).T, free)
            return on_grid, ca.vertcat(on_grid[:, :n], at_mid, on_grid[:, 1:])

        x0 = np.concatenate([problem.initial_state, np.zeros(system.n_xi)])
        r0 = np.array(reference(0.0, np.zeros((6, 2))))  # fixed by the boundary conditions

        # The nominal closed loop on the constraint grid: inputs, distances (eq. 26).
        r_grid, RR = stages(dt, N)
        X = ca.horzcat(x0, system.step_function.mapaccum("simulate", N)(x0, RR, p, p, dt))
        u = system.control_law.map(N + 1)(X, r_grid, p)
        q = ca.SX.sym("q", tilthex.N_STATES)
        distances = ca.Function("distances", [q], [propeller_distances(q, problem.obstacle)])
        d = distances.map(N + 1)(X[: tilthex.N_STATES, :])

        # Tube radii from the kept sensitivity columns (eqs. 5, 8-12, 17, 27).
        alpha_u = alpha_d = 0.0
        alpha0 = np.zeros(12)
        if self.constraints.tubes:
            step, inputs = _kept_column_functions(system, columns)
            sensitivities, alpha = self._tube_functions(inputs, columns)
            S0 = np.zeros((system.n_x, system.n_gamma))
            S0[: system.n_q, system.n_p:] = np.eye(system.n_q)
            S0 = S0[:, columns]
            alpha0 = np.array(alpha(sensitivities(x0, S0, r0))).reshape(-1)
            n_s, dt_s = problem.n_sensitivity_steps, problem.sensitivity_dt
            r_coarse, RR_coarse = stages(dt_s, n_s)
            X_s, S = step.mapaccum("propagate_kept", n_s, 2)(x0, S0, RR_coarse, p, dt_s)
            rows = sensitivities.map(n_s + 1)(ca.horzcat(x0, X_s), ca.horzcat(ca.DM(S0), S),
                                              r_coarse)
            rows = ca.mtimes(rows, ca.DM(_interpolation(n_s, N)))  # onto the constraint grid
            radii = alpha.map(N + 1)(rows)
            alpha_u, alpha_d = radii[:6, :], radii[6:, :]

        # Fine-grid repair offsets (12 per grid time k = 1..N, see solve()).
        offsets = ca.MX.sym("tube_offsets", 12 * N)
        delta = ca.horzcat(ca.MX.zeros(12, 1), ca.reshape(offsets, 12, N))
        delta_u, delta_d = delta[:6, :], delta[6:, :]
        u_min, u_max = (ca.DM(b) for b in tilthex.input_bounds())
        scale = float(u_max[0])
        stacked = ca.vertcat((u - alpha_u - delta_u - ca.repmat(u_min, 1, N + 1)) / scale,
                             (ca.repmat(u_max, 1, N + 1) - u - alpha_u - delta_u) / scale,
                             (d - alpha_d - delta_d - problem.safe_distance) / _DISTANCE_SCALE)
        initial = ca.Function("initial_constraints", [z, offsets], [stacked[:, 0]])
        self._check_initial_constraints(
            np.array(initial(np.zeros(N_FREE), np.zeros(12 * N))).reshape(-1), alpha0)
        g = ca.vec(stacked[:, 1:])
        self._radii_function = ca.Function("tube_radii_on_grid", [z], [ca.vertcat(
            alpha_u + ca.DM.zeros(6, N + 1), alpha_d + ca.DM.zeros(6, N + 1))])

        # Objective: energy on the nominal closed loop (trapezoidal rule).
        k_tau = ca.DM(p[tilthex.PARAMETER_SLICES["drag_coefficients"]])
        power = ca.sum1(ca.fmax(u, 0.0) ** 1.5 * ca.repmat(k_tau, 1, N + 1))  # 1 x (N+1), W
        energy = dt * (ca.sum2(power) - 0.5 * (power[0] + power[N]))
        self.hover_energy = float(T * np.sum(p[tilthex.PARAMETER_SLICES["drag_coefficients"]])
                                  * tilthex.NOMINAL_MODEL.hover_speed**3)
        objective = energy / self.hover_energy

        self.objective_function = ca.Function("objective", [z], [objective], ["c"], ["E_rel"])
        self.tightened_constraint_function = ca.Function(
            "tightened_constraints", [z, offsets], [g], ["c", "tube_offsets"], ["g"])
        self.constraint_function = ca.Function(
            "constraints", [z], [self.tightened_constraint_function(z, ca.DM.zeros(12 * N))],
            ["c"], ["g"])
        self._nlp = {"x": z, "f": objective, "g": g, "p": offsets}

    def _tube_functions(self, inputs: ca.Function, columns) -> tuple[ca.Function, ca.Function]:
        """``(x, S, r) -> G = [vec [Theta Phi]; vec Gamma_d]`` (the output sensitivities at
        one time, ``S`` the kept columns) and ``G -> [alpha_u (6); alpha_d (6)]``."""
        system, strategy = self.system, self.constraints
        m = len(columns)
        x, S = ca.SX.sym("x", system.n_x), ca.SX.sym("S", system.n_x, m)
        r = ca.SX.sym("r", system.n_r)
        _, dU = inputs(x, S, r, self.nominal_parameters)  # [Theta Phi], eqs. (5, 10)
        q = ca.SX.sym("q", tilthex.N_STATES)
        dd_dq = ca.Function("dd_dq", [q], [ca.jacobian(
            propeller_distances(q, self.problem.obstacle), q)])
        G_d = ca.mtimes(dd_dq(x[: tilthex.N_STATES]), S[: tilthex.N_STATES, :])  # eq. (27)
        sensitivities = ca.Function("output_sensitivities", [x, S, r],
                                    [ca.vertcat(ca.vec(dU), ca.vec(G_d))])
        G = ca.SX.sym("G", 12 * m)
        weights = strategy.uncertainty.semi_axes[columns] ** 2
        radii = ca.Function("tube_radii", [G], [ca.vertcat(
            _tube(ca.reshape(G[: 6 * m], 6, m), weights, strategy.epsilon_input),
            _tube(ca.reshape(G[6 * m:], 6, m), weights, strategy.epsilon_distance))])
        return sensitivities, radii

    def _parallel_jacobian(self, threads: int) -> ca.Function:
        """``(x, p) -> (g, dg/dx)`` with the 12 forward directions split over ``threads``
        threads (CasADi ``map`` in ``thread`` mode): the same numbers as CasADi's own
        Jacobian, about ``threads`` times faster on as many cores."""
        z, g, offsets = self._nlp["x"], self._nlp["g"], self._nlp["p"]
        seeds = ca.MX.sym("seeds", N_FREE, N_FREE // threads)
        directions = ca.Function("constraint_directions", [z, offsets, seeds],
                                 [ca.jtimes(g, z, seeds)])
        jacobian = directions.map(threads, "thread", threads)(z, offsets, ca.DM.eye(N_FREE))
        return ca.Function("nlp_jac_g", [z, offsets], [g, jacobian], ["x", "p"],
                           ["g", "jac_g_x"])

    def _check_initial_constraints(self, values: np.ndarray, alpha0: np.ndarray):
        """The constraints at ``t = 0`` (scaled, 18), which no plan can change."""
        if np.all(values >= 0):
            return
        worst = int(np.argmin(values))
        if worst < 12:
            raise ValueError(
                f"the input constraint of propeller {worst % 6 + 1} is violated at t = 0 "
                f"(margin {values[worst] * tilthex.input_bounds()[1][0]:.4g} rad^2/s^2, input "
                f"tube {alpha0[worst % 6]:.4g} rad^2/s^2), where no plan can change it: the "
                "input tube there comes from the initial-state bound alone (Phi(0)); reduce "
                "uncertainty.initial_position")
        raise ValueError(
            f"propeller {worst - 11} is within r_obs + r_props (+ tube) of the obstacle at t = 0 "
            f"(margin {values[worst] * _DISTANCE_SCALE:.4g} m): move start or the obstacle")

    # ---------------------------------------------------------------- solving
    def solve(self, initial=None, advance=lambda: None) -> Plan:
        """Solve from ``initial``: ``None`` (the straight-line minimum-jerk reference,
        ``free = 0``), an array ``(6, 2)`` of free coefficients, or a :class:`Plan`
        (its point, and its multipliers when it has the same constraints).
        ``advance()`` is called after each IPOPT iteration.

        With tubes on a coarser sensitivity grid, the solution is then checked on the
        constraint grid with the tubes of the full propagation there and repaired where
        the interpolated tubes fell short (the fine-grid repair of the module docstring):
        ``Plan.repair_rounds`` re-solves, ``Plan.iterations`` and ``Plan.solve_time_s``
        over all of them.
        """
        self._iterations.advance = advance
        multipliers, guess = None, "straight line (free = 0)"
        if initial is None:
            start = np.zeros(N_FREE)
        elif isinstance(initial, Plan):
            start = initial.free.reshape(-1, order="F")
            guess = f"{initial.strategy} plan"
            if initial.multipliers is not None and initial.multipliers.size == self._nlp["g"].numel():
                multipliers = initial.multipliers
        else:
            start = as_finite_array("initial", initial)
            if start.shape != (6, 2):
                raise ValueError(f"initial must have shape (6, 2), got {start.shape}")
            start = start.reshape(-1, order="F")
            guess = "given free coefficients"
        began = time.perf_counter()
        repairing = self.constraints.tubes and self.problem.sensitivity_dt != self.problem.dt
        offsets = (self._interpolation_shortfall(start) if repairing
                   else np.zeros((self.problem.n_steps, 12)))
        solver = self._solver_for(self.warm_start)
        result, stats = self._run(solver, start, multipliers, offsets)
        iterations, rounds = int(stats["iter_count"]), 0
        while repairing and rounds < self.max_repair_rounds:
            shortfall = self._interpolation_shortfall(result["x"])
            if not self._needs_repair(result["x"], offsets, shortfall):
                break
            offsets = np.maximum(offsets, shortfall)
            result, stats = self._run(self._solver_for(True), np.array(result["x"]).reshape(-1),
                                      np.array(result["lam_g"]).reshape(-1), offsets)
            iterations, rounds = iterations + int(stats["iter_count"]), rounds + 1
        elapsed = time.perf_counter() - began
        free = np.array(result["x"]).reshape(6, 2, order="F")
        return Plan(
            strategy=self.constraints.name, free=free, reference=self.problem.reference(free),
            converged=bool(stats["success"]), status=str(stats["return_status"]),
            iterations=iterations, setup_s=self.setup_s, solve_time_s=elapsed,
            objective=float(result["f"]), initial_guess=guess,
            multipliers=np.array(result["lam_g"]).reshape(-1),
            tube_offsets=offsets, repair_rounds=rounds,
        )

    def _run(self, solver, start, multipliers, offsets):
        arguments = dict(x0=start, lbg=0.0, ubg=np.inf, p=offsets.reshape(-1))
        if multipliers is not None:
            arguments["lam_g0"] = multipliers
        self._iterations.started = False
        result = solver(**arguments)
        return result, solver.stats()

    def _fine_grid_tubes(self, c) -> np.ndarray:
        """``(N, 12)``: at ``t_1..t_N``, the input and distance tubes of the full
        propagation on the constraint grid, with the epsilon of the NLP's radii."""
        problem, strategy = self.problem, self.constraints
        free = np.array(c).reshape(6, 2, order="F")
        evaluation = evaluate_plan(problem, problem.reference(free), strategy.uncertainty,
                                   problem.dt, system=self.system)
        return np.hstack([np.hypot(evaluation.input_tubes, strategy.epsilon_input),
                          np.hypot(evaluation.distance_tubes, strategy.epsilon_distance)])[1:]

    def _interpolation_shortfall(self, c) -> np.ndarray:
        """``(N, 12)``: how much the NLP's (interpolated) radii fall short of the fine-grid
        radii at ``c`` (>= 0; 0 where the interpolation over-estimates)."""
        nlp = np.array(self._radii_function(c)).T[1:]
        return np.maximum(self._fine_grid_tubes(c) - nlp, 0.0)

    def _needs_repair(self, c, offsets: np.ndarray, shortfall: np.ndarray) -> bool:
        """Whether the constraints at ``c`` with the fine-grid radii (the NLP's radii plus
        ``shortfall``, instead of plus ``offsets``) fall below zero by more than the
        repair tolerances."""
        shortfall = shortfall - offsets
        g = np.array(self.tightened_constraint_function(c, offsets.reshape(-1))).reshape(-1, 18)
        scale = tilthex.input_bounds()[1][0]
        fine_input = np.minimum(g[:, :6], g[:, 6:12]) * scale - shortfall[:, :6]
        fine_distance = g[:, 12:] * _DISTANCE_SCALE - shortfall[:, 6:]
        return bool(fine_input.min() < -_REPAIR_TOLERANCE_INPUT
                    or fine_distance.min() < -_REPAIR_TOLERANCE_M)


class _IterationCounter(ca.Callback):
    """IPOPT's ``iteration_callback``: calls :attr:`advance` once per iteration after the
    starting point, so a solve advances by ``iter_count`` (for the progress bar of
    :func:`run_plan`); it never stops the solver."""

    def __init__(self, n_x: int, n_g: int, n_p: int):
        ca.Callback.__init__(self)
        self.n_x, self.n_g, self.n_p = n_x, n_g, n_p
        self.advance = lambda: None
        self.started = False
        self.construct("ipopt_iterations", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        sizes = {"f": 1, "x": self.n_x, "lam_x": self.n_x, "g": self.n_g, "lam_g": self.n_g,
                 "lam_p": self.n_p}
        size = sizes.get(ca.nlpsol_out(i), 0)
        return ca.Sparsity.dense(size, 1) if size else ca.Sparsity(0, 0)

    def eval(self, arg):
        if self.started:  # IPOPT calls it for the starting point (iteration 0) too
            self.advance()
        self.started = True
        return [0]


# --------------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class PlanEvaluation:
    """A plan's nominal closed loop and its tubes on a (fine) grid.

    ``distances``, ``distance_tubes`` and ``margins`` are ``(N+1, 6)`` (m);
    ``margins = d - alpha_d - r_obs - r_props``; ``input_tubes (N+1, 6)`` (rad²/s²).
    """

    trajectory: Trajectory
    distances: np.ndarray
    distance_tubes: np.ndarray
    input_tubes: np.ndarray
    margins: np.ndarray
    cost_J: float
    summary: dict


def evaluate_plan(problem: PlanningProblem, reference: PoseReference, uncertainty: Uncertainty,
                  dt: float, *, system: ClosedLoopSystem | None = None) -> PlanEvaluation:
    """Propagate ``reference`` at step ``dt`` and evaluate eq. (25)'s quantities with the
    tubes of ``uncertainty`` (eq. 17 without the epsilon)."""
    system = system or tilthex.make_system(residual_wrench=True)
    p = tilthex.nominal_parameters(system.n_p > tilthex.N_PARAMETERS)
    n_steps = steps_of(problem.duration, dt, "verification_dt")
    trajectory = system.propagate(problem.initial_state, p, reference, dt, n_steps)
    output = output_sensitivity(trajectory, lambda q, _: propeller_distances(q, problem.obstacle))
    tubes = uncertainty.output_tubes(output)
    input_tubes = uncertainty.input_tubes(trajectory)
    margins = output.y - tubes - problem.safe_distance
    u_min, u_max = tilthex.input_bounds()
    input_margin = np.minimum(trajectory.u - input_tubes - u_min, u_max - trajectory.u - input_tubes)
    k_tau = p[tilthex.PARAMETER_SLICES["drag_coefficients"]]
    power = np.maximum(trajectory.u, 0.0) ** 1.5 @ k_tau
    cost = float(dt * (power.sum() - 0.5 * (power[0] + power[-1])))
    body = np.linalg.norm(trajectory.q[:, :3] - problem.obstacle.centre, axis=1)
    clearance = output.y - problem.safe_distance
    k_closest, i_closest = np.unravel_index(np.argmin(clearance), clearance.shape)
    k, i = np.unravel_index(np.argmin(margins), margins.shape)
    summary = {
        "clearance_m": float(clearance[k_closest, i_closest]),
        "tube_radius_at_closest_m": float(tubes[k_closest, i_closest]),
        "closest_time_s": float(trajectory.t[k_closest]),
        "closest_propeller": int(i_closest) + 1,
        "cost": cost,
        "min_margin_m": float(margins.min()),
        "min_margin_time_s": float(trajectory.t[k]),
        "min_margin_propeller": int(i) + 1,
        "tube_at_min_margin_m": float(tubes[k, i]),
        "max_distance_tube_m": float(tubes.max()),
        "min_clearance_m": float(clearance.min()),
        "min_input_margin": float(input_margin.min()),
        "body_clearance_m": float((body - problem.obstacle.radius).min()),
        "max_reference_roll_pitch_rad": float(np.abs(reference.rpy(trajectory.t)[:, :2]).max()),
    }
    return PlanEvaluation(trajectory, output.y, tubes, input_tubes, margins, cost, summary)


# --------------------------------------------------------------------------- verification
def perturbed_distances(system: ClosedLoopSystem, runs, reference: PoseReference,
                        problem: PlanningProblem, dt: float, *, scheduler=None, batch_size=250,
                        advance=lambda n: None) -> np.ndarray:
    """Propeller distances ``(B, N+1, 6)`` of the perturbed runs (any Tilthex-based plant
    whose first 18 states are the Tilthex's)."""
    from ..core.campaign import simulate_batches

    n_steps = steps_of(problem.duration, dt)
    q, _ = simulate_batches(system, runs, reference, dt, n_steps, batch_size=batch_size,
                            scheduler=scheduler, advance=advance)
    return _distance_batch(q, problem.obstacle)


def count_violations(distances: np.ndarray, evaluation: PlanEvaluation,
                     problem: PlanningProblem) -> dict:
    """For distances ``(B, N+1, 6)`` of perturbed runs on the evaluation's grid:
    ``violations``, the runs whose distance ever falls below ``r_obs + r_props``;
    ``outside_tube``, the runs that leave a distance tube by more than 10 µm (below that,
    second-order effects where the first-order tube passes through zero dominate);
    ``max_beyond_tube_m``, the largest excess over the tube."""
    clearance = (distances - problem.safe_distance).min(axis=(1, 2))
    excess = np.abs(distances - evaluation.distances) - evaluation.distance_tubes
    return {
        "samples": int(distances.shape[0]),
        "violations": int(np.sum(clearance < 0.0)),
        "min_clearance_m": float(clearance.min()),
        "outside_tube": int(np.sum(excess.max(axis=(1, 2)) > _TUBE_TOLERANCE_M)),
        "max_beyond_tube_m": float(max(excess.max(), 0.0)),
    }


# --------------------------------------------------------------------------- the study
def uncertainty_from(scenario: dict) -> tuple[Uncertainty, dict]:
    """The uncertainty set of a resolved ``plan`` scenario, in the 28 + 18 layout of
    ``tilthex.make_system(residual_wrench=True)``, and a description for the summary.

    ``set = "experiment"`` (Sect. V-B, VI-1): the mass (``mass_bound_kg``), W_residual
    (``residual_wrench``, else :func:`sensitube.studies.residual.identify_residual_bounds`
    with the scenario's seed) and the initial position. ``set = "physical"`` (Sect. V-A):
    10 % on m, k_f, k_tau, alpha_tilt, 0.01 m on r_c, and the initial position.
    """
    settings = scenario["uncertainty"]
    initial = settings["initial_position"]
    if settings["set"] == "physical":
        uncertainty = tilthex.uncertainty(mass=0.10, com=0.01, thrust_coeff=0.10, drag_coeff=0.10,
                                          tilt=0.10, initial_position=initial,
                                          residual_wrench=np.zeros(tilthex.N_RESIDUAL_WRENCH))
        return uncertainty, {"set": "physical", "initial_position_m": initial,
                             "parameters": "10 % of m, k_f, k_tau, alpha_tilt; 0.01 m on r_c"}
    bounds, source = settings["residual_wrench"], "scenario"
    if bounds is None:
        from .residual import identify_residual_bounds

        bounds = identify_residual_bounds(seed=scenario["seed"]).tolist()
        source = f"sensitube.studies.residual.identify_residual_bounds(seed={scenario['seed']})"
    mass = settings["mass_bound_kg"]
    uncertainty = tilthex.uncertainty(mass=mass / tilthex.NOMINAL_MODEL.mass,
                                      initial_position=initial, residual_wrench=bounds)
    return uncertainty, {"set": "experiment", "mass_bound_kg": mass, "initial_position_m": initial,
                         "residual_wrench": [float(b) for b in bounds],
                         "residual_wrench_source": source}


def problem_from(scenario: dict) -> PlanningProblem:
    """The :class:`PlanningProblem` of a resolved ``plan`` scenario."""
    obstacle = Obstacle(scenario["obstacle"]["centre"], scenario["obstacle"]["radius"])
    return PlanningProblem(start=scenario["start"], goal=scenario["goal"], obstacle=obstacle,
                           duration=scenario["duration"], dt=scenario["dt"],
                           sensitivity_dt=scenario["sensitivity_dt"],
                           propeller_radius=scenario["propeller_radius"])


def _solver_options(scenario: dict) -> dict:
    solver = scenario["solver"]
    return {"tol": solver["tol"], "max_iter": solver["max_iter"]}


def _truth_model():
    """``(make_truth_system, truth_initial_state)``, or ``None`` when not installed."""
    try:
        from ..robots.tilthex.truth import make_truth_system, truth_initial_state
    except ImportError:
        return None
    return make_truth_system, truth_initial_state


def _study_systems(scenario: dict):
    """``(gains, system, truth_system)`` of a resolved scenario: the controller of its
    ``[controller]`` table (:func:`sensitube.cli.common.gains_from`) in the nominal
    closed loop with W_residual (the planner, the evaluation and the Monte Carlo runs)
    and in the truth model (``None`` when :mod:`sensitube.robots.tilthex.truth` is missing)."""
    from .config import gains_from

    gains = gains_from(scenario)
    system = tilthex.make_system(residual_wrench=True, gains=gains)
    truth = _truth_model()
    return gains, system, None if truth is None else truth[0](gains=gains)


def _plan_summary(name: str, plan: Plan, evaluation: PlanEvaluation, nlp_margin: float) -> dict:
    from .input_limits import input_limit_report

    u_min, u_max = tilthex.input_bounds()
    trajectory = evaluation.trajectory
    offsets = plan.tube_offsets
    return {
        "converged": plan.converged,
        "status": plan.status,
        "setup_s": plan.setup_s,
        "solve_time_s": plan.solve_time_s,
        "iterations": plan.iterations,
        "initial_guess": plan.initial_guess,
        "objective": plan.objective,
        **evaluation.summary,
        **input_limit_report(f"plan {name}", trajectory.t, trajectory.u, u_min, u_max,
                             tube=evaluation.input_tubes),
        "min_margin_nlp_m": nlp_margin,
        "fine_grid_repair_rounds": plan.repair_rounds,
        "max_fine_grid_offset_m": 0.0 if offsets is None else float(offsets[:, 6:].max()),
        "free": plan.free,
    }


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        import sys

        print(f"plan: {message}", file=sys.stderr, flush=True)


def run_plan(scenario: dict, out: str, *, quiet: bool = False, scheduler=None,
             by_set=None) -> dict:
    """The whole study of Sect. VI for a resolved ``plan`` scenario (see
    :mod:`sensitube.cli.plan`).

    1. The nominal TO (Fig. 5b) from the straight line, then the robust TO (Fig. 5a)
       from the nominal plan or the straight line (``solver.warm_start``).
    2. Both plans on the verification grid (``verification_dt``): distances, tubes
       (eq. 17 on the full set), margins, cost.
    3. ``samples`` perturbations drawn once from the uncertainty set (seeded), flown with
       each plan on the nominal simulator and, when :mod:`sensitube.robots.tilthex.truth` is
       installed, on the truth model (mass and initial position from the same draws;
       the truth's own unmodelled dynamics replace W_residual). A run *violates* when any
       propeller-obstacle distance falls below ``r_obs + r_props`` at a grid time.
    4. With ``by_set``, a function of the study's pieces such as
       :func:`sensitube.studies.plan_by_set.plans_by_set`, its result under ``by_set``.
    5. Figures and ``out/summary.json`` (written whole, with
       :func:`sensitube.report.output.run_metadata`). Returns the summary.
    """
    from dataclasses import asdict

    from ..core.campaign import Perturbations, sample_deviations
    from ..report.output import Stopwatch, run_metadata, staged_output, to_jsonable, write_json
    from .progress import progress
    from ..report.planning import plot_distances, plot_inputs, plot_paths

    watch = Stopwatch()
    with watch("uncertainty"):
        uncertainty, uncertainty_info = uncertainty_from(scenario)
    problem = problem_from(scenario)
    options = _solver_options(scenario)
    with watch("build"):
        gains, system, truth_system = _study_systems(scenario)

    _say(f"nominal TO ({problem.n_steps} steps of {problem.dt} s)", quiet)
    iterations = options["max_iter"]
    with watch("nominal_solve"):
        nominal_to = TrajectoryOptimisation(problem, NominalConstraints(), solver_options=options,
                                            system=system)
        with progress("plan: nominal TO, IPOPT iterations", iterations, quiet,
                      at_most=True) as advance:
            nominal = nominal_to.solve(advance=advance)
    warm = scenario["solver"]["warm_start"] == "nominal"
    _say(f"robust TO (from the {'nominal plan' if warm else 'straight line'})", quiet)
    with watch("robust_solve"):
        robust_to = TrajectoryOptimisation(problem, TubeConstraints(uncertainty),
                                           solver_options=options, warm_start=warm, system=system)
        with progress("plan: robust TO, IPOPT iterations", iterations, quiet,
                      at_most=True) as advance:
            robust = robust_to.solve(nominal if warm else None, advance=advance)
    plans = {"robust": (robust, robust_to), "nominal": (nominal, nominal_to)}

    dt = scenario["verification_dt"]
    with watch("evaluate"):
        evaluations = {name: evaluate_plan(problem, plan.reference, uncertainty, dt, system=system)
                       for name, (plan, _) in plans.items()}
    nlp_margins = {name: float(np.array(to.tightened_constraint_function(
        plan.free.reshape(-1, order="F"), plan.tube_offsets.reshape(-1))).reshape(-1, 18)[:, 12:]
        .min() * _DISTANCE_SCALE) for name, (plan, to) in plans.items()}

    rng = np.random.default_rng(scenario["seed"])
    samples = scenario["samples"]
    d_p, d_q0 = sample_deviations(uncertainty, rng, samples)  # sample i: its own stream
    p = tilthex.nominal_parameters(True)
    q0 = problem.initial_state
    runs = {"mc": (system, Perturbations.around(q0, p, d_q0, d_p))}
    if truth_system is not None:
        _, truth_initial_state = _truth_model()
        p22 = p[: tilthex.N_PARAMETERS]
        runs["mc_truth"] = (truth_system, Perturbations(
            truth_initial_state(q0 + d_q0), p22 + d_p[:, : tilthex.N_PARAMETERS],
            np.broadcast_to(p22, (samples, tilthex.N_PARAMETERS)).copy()))
    distances = {}
    with progress("plan: Monte Carlo runs", samples * len(plans) * len(runs), quiet) as advance, \
            watch("monte_carlo"):
        for name, (plan, _) in plans.items():
            for key, (plant, perturbations) in runs.items():
                distances[name, key] = perturbed_distances(
                    plant, perturbations, plan.reference, problem, dt, scheduler=scheduler,
                    batch_size=scenario["batch_size"], advance=advance)

    summary = {}
    for name, (plan, _) in plans.items():
        entry = _plan_summary(name, plan, evaluations[name], nlp_margins[name])
        for key in ("mc", "mc_truth"):
            entry[key] = (count_violations(distances[name, key], evaluations[name], problem)
                          if (name, key) in distances else None)
        summary[name] = entry
    summary["problem"] = {
        "start": problem.start, "goal": problem.goal, "duration_s": problem.duration,
        "dt_s": problem.dt, "sensitivity_dt_s": problem.sensitivity_dt, "verification_dt_s": dt,
        "obstacle": {"centre": problem.obstacle.centre, "radius_m": problem.obstacle.radius},
        "propeller_radius_m": problem.propeller_radius, "safe_distance_m": problem.safe_distance,
        "hessian": "IPOPT limited-memory BFGS (history 30)",
        "kept_sensitivity_columns": [system.parameter_names[c] if c < system.n_p
                                     else f"q0:{system.state_names[c - system.n_p]}"
                                     for c in robust_to.columns],
    }
    summary["uncertainty"] = uncertainty_info
    summary["controller"] = {**scenario["controller"], "gains": asdict(gains)}
    summary["input_limits"] = [float(b[0]) for b in tilthex.input_bounds()]
    summary["truth_model"] = "sensitube.robots.tilthex.truth" if truth_system is not None else \
        "not installed: mc_truth not run"
    if by_set is not None:  # issue 12 item 3, e.g. sensitube.studies.plan_by_set.plans_by_set
        summary["by_set"] = by_set(scenario, problem, system, uncertainty, robust, runs["mc"][1],
                                   options=options, scheduler=scheduler)

    with staged_output(out) as folder:
        with watch("figures"):
            shown = {name: {key: distances[name, key] for key in runs}
                     for name in plans}
            plot_distances(problem, evaluations, shown, summary, folder / "distances.png")
            straight = evaluate_plan(problem, problem.reference(), uncertainty, dt, system=system)
            plot_paths(problem, evaluations, folder / "paths.png", straight_line=straight)
            plot_inputs(evaluations, folder / "inputs.png")
        summary.update(run_metadata(scenario, scenario["seed"], watch.times))
        summary = to_jsonable(summary)
        write_json(folder / "summary.json", summary)
    return summary


def plan_views(scenario: dict, summary: dict) -> dict:
    """Per plan: body path, per-axis position tube and propeller centres on the
    verification grid, recomputed from the plans' free coefficients in ``summary`` with
    the scenario's ``[controller]`` gains (the 3-D view of the demo report)."""
    from .config import gains_from

    resolved = copy.deepcopy(scenario)
    if summary["uncertainty"].get("residual_wrench") is not None:
        resolved["uncertainty"]["residual_wrench"] = summary["uncertainty"]["residual_wrench"]
    uncertainty, _ = uncertainty_from(resolved)
    problem = problem_from(resolved)
    system = tilthex.make_system(residual_wrench=True, gains=gains_from(resolved))
    views = {}
    for name in ("robust", "nominal"):
        reference = problem.reference(np.asarray(summary[name]["free"], dtype=float))
        evaluation = evaluate_plan(problem, reference, uncertainty,
                                            scenario["verification_dt"], system=system)
        q = evaluation.trajectory.q
        views[f"{name} plan"] = {
            "position": q[:, :3],
            "tube": uncertainty.state_tubes(evaluation.trajectory)[:, :3] if name == "robust" else None,
            "propellers": np.stack([tilthex.propeller_positions(state) for state in q]),
        }
    return views


def benchmark_solve(scenario: dict) -> dict:
    """The default robust problem solved from a cold start (straight-line initial guess,
    nothing built before): ``setup_s``, ``solve_time_s``, ``converged``, ``iterations``.

    ``scenario`` is a resolved ``plan`` scenario (``sensitube bench`` passes the CLI's
    defaults). Resolving
    the uncertainty set (identifying the residual-wrench bounds) happens before the clock
    starts and is reported as ``uncertainty_s``.
    """
    began = time.perf_counter()
    uncertainty, _ = uncertainty_from(scenario)
    uncertainty_s = time.perf_counter() - began
    problem = problem_from(scenario)
    _, system, _ = _study_systems(scenario)
    optimisation = TrajectoryOptimisation(problem, TubeConstraints(uncertainty),
                                          solver_options=_solver_options(scenario), system=system)
    plan = optimisation.solve()
    return {"setup_s": optimisation.setup_s, "solve_time_s": plan.solve_time_s,
            "converged": plan.converged, "iterations": plan.iterations,
            "fine_grid_repair_rounds": plan.repair_rounds,
            "uncertainty_s": uncertainty_s, "dt": problem.dt, "n_steps": problem.n_steps}
