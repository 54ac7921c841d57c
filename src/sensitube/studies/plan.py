r"""The Tilthex plan of ``sensitube plan`` (paper Sect. VI, eqs. 25-27, Fig. 5).

The problem
-----------
The Tilthex flies a rest-to-rest full-pose reference from ``start`` to ``goal`` in
``T`` seconds, each DoF (x, y, z, roll, pitch, yaw) a 7th-order polynomial: a
:class:`~sensitube.PolynomialReference` (``order=7, n_free=2``, the basis of
:func:`sensitube.robots.tilthex.reference.rest_to_rest`) whose ``output=``
(:func:`pose_reference`) turns roll-pitch-yaw into the controller's 18-entry
reference. The boundary conditions of problem (25) are met by every iterate; the 12
free coefficients (two per DoF, in m or rad) are the decision variables.

The plan is one instance of :class:`~sensitube.RobustTrajectoryProblem`
(:func:`trajectory_problem`), along the nominal closed loop :math:`(q, u)(t_k)`
(controller and plant at the nominal parameters):

.. math::

    \min_c\ E(c) = \sum_{k=0}^{N} w_k\, \Delta t\, P(u_k), \qquad
    P(u) = \sum_{i=1}^{6} k_{\tau,i}\, \omega_{p_i}^3 = \sum_i k_{\tau,i}\, u_i^{3/2}
    \quad (:func:`propeller_power`)

    \text{s.t.}\quad u_{\min} \le u_i(t_k) - \alpha_{u_i}(t_k), \qquad
    u_i(t_k) + \alpha_{u_i}(t_k) \le u_{\max},

    d_{p_i}(t_k) - \alpha_{d_{p_i}}(t_k) \ge r_{obs} + r_{props}
    \quad (\text{eqs. 26-27}), \qquad k = 1, \dots, N,\ i = 1, \dots, 6,

with :math:`d_{p_i} = \|p + R\, p_i - p_{obs}\|` the distance of the robot's body point
``i`` (:func:`sensitube.robots.tilthex.propeller_positions`) to the obstacle centre
(:func:`propeller_distances`); :math:`E` is the paper's power sum integrated in time
(trapezoidal rule), an energy in joules. The nominal TO (Fig. 5b) is the same problem
solved with ``robust=False``.

Tubes, grids and solver
-----------------------
See :mod:`sensitube.planning.problem`: :math:`\Gamma_d = (\partial d/\partial q)\,\Gamma`
(eq. 27; the arm geometry is not uncertain, so no :math:`\partial d/\partial p`),
:math:`[\Theta\ \Phi]` for the inputs, radii of eq. (17) smoothed by
:math:`\varepsilon` = 1 µm (distances) and 1 rad²/s² (inputs), only the columns of
:math:`S` with a non-zero bound propagated (10 of 46 for the experiment set).
The constraints live on the grid ``dt`` (0.01 s, that of the verification): between
grid points a grazing distance dips by up to :math:`\tfrac{h^2}{8}\max|\ddot d|`, about
0.3 mm for h = 0.03 s here. The sensitivities are propagated on the coarser
``sensitivity_dt`` (0.03 s, ``sensitivity_stride = 3``), interpolated onto ``dt``,
and the fine-grid repair leaves a fine-grid margin of at least :math:`-10^{-7}` m.
IPOPT sees the energy divided by that of the straight line, the inputs in units of
:math:`u_{\max}` and the distances in units of 0.1 m. ``tube_order = 2`` tightens every
row by the order-2 tube instead (:mod:`sensitube.planning.tube_order`), in the solve,
the re-evaluation and the figures.

Each plan is checked on the perturbed runs and at the adversarial worst case of its six
tightest distance rows (:func:`sensitube.planning.worst_case.adversarial_check`,
``adversarial`` in its summary).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..core._checks import as_positive_float, as_vector
from ..core.system import ClosedLoopSystem
from ..core.trajectory import Trajectory
from ..core.uncertainty import Uncertainty
from ..planning.polynomial import PolynomialReference
from ..planning.problem import Plan, RobustTrajectoryProblem
from ..planning.worst_case import adversarial_check
from ..robots.tilthex import model as tilthex
from ..robots.tilthex.reference import body_rates_from_rpy
from .plan_config import PlanConfig
from .plan_failures import api_warnings_silenced, check_endpoints, failed_plans

__all__ = [
    "Obstacle",
    "PlanConfig",
    "PlanEvaluation",
    "PlanResult",
    "PlanningProblem",
    "benchmark_solve",
    "count_violations",
    "evaluate_plan",
    "perturbed_distances",
    "plan_views",
    "pose_reference",
    "problem_from",
    "propeller_distances",
    "propeller_power",
    "run_plan",
    "steps_of",
    "trajectory_problem",
    "uncertainty_from",
]

#: Units of the scaled distance constraints (m).
_DISTANCE_SCALE = 0.1
#: How far (m) a run may leave a distance tube before it counts as outside.
_TUBE_TOLERANCE_M = 1e-5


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

    def reference(self, free=None) -> PolynomialReference:
        """The rest-to-rest reference (order 7, two free coefficients per DoF) with free
        coefficients ``free`` (6, 2) (default 0: the straight-line minimum-jerk profile),
        mapped to the controller's 18 entries by :func:`pose_reference`."""
        return PolynomialReference(self.start, self.goal, self.duration, order=7, n_free=2,
                                   coefficients=free, output=pose_reference)


def steps_of(duration: float, dt: float, name: str = "dt") -> int:
    """``duration / dt`` as a whole number of steps, or ``ValueError`` naming ``name``."""
    n_steps = int(round(duration / dt))
    if n_steps < 1 or abs(n_steps * dt - duration) > 1e-9 * duration:
        raise ValueError(f"duration {duration} s must be a whole number of steps "
                         f"{name} = {dt} s")
    return n_steps


def pose_reference(pos, vel, acc):
    r"""The Tilthex's 18-entry reference :math:`[p_r, \dot p_r, \ddot p_r, \phi_r,
    \omega_r, \dot\omega_r]` from the six coordinates ``(x, y, z, roll, pitch, yaw)``,
    their rates and accelerations (CasADi columns), with :math:`\omega_r, \dot\omega_r`
    from :func:`sensitube.robots.tilthex.reference.body_rates_from_rpy`: the ``output=``
    of the plan's :class:`~sensitube.PolynomialReference`."""
    omega, domega = body_rates_from_rpy(pos[3:6], vel[3:6], acc[3:6])
    return ca.vertcat(pos[0:3], vel[0:3], acc[0:3], pos[3:6], omega, domega)


def propeller_power(q, u, p):
    r"""The Tilthex's power model :math:`\sum_i k_{\tau,i}\, \omega_{p_i}^3 =
    \sum_i k_{\tau,i}\, u_i^{3/2}` (W), ``k_tau`` the drag coefficients of ``p``."""
    k_tau = p[tilthex.PARAMETER_SLICES["drag_coefficients"]]
    return ca.dot(k_tau, ca.fmax(u, 0.0) ** 1.5)


def propeller_distances(q, obstacle: Obstacle):
    """Distances ``d_{p_i} = ||p_{p_i}(q) - p_obs||`` (m) of the 6 propeller centres (the
    robot's body points, :func:`sensitube.robots.tilthex.propeller_positions`) to the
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


def trajectory_problem(problem: PlanningProblem, uncertainty: Uncertainty,
                       system: ClosedLoopSystem | None = None, *, dt: float | None = None,
                       threads: int | None = None, epsilon_distance: float = 1e-6,
                       epsilon_input: float = 1.0, compile: bool | None = None,
                       tube_order: int = 1) -> RobustTrajectoryProblem:
    """Problem (25) for the Tilthex as a :class:`~sensitube.RobustTrajectoryProblem`:
    the energy of :func:`propeller_power`, the propeller-obstacle distances >=
    ``r_obs + r_props`` and the input limits, each tightened by its tube.

    ``system`` defaults to ``tilthex.make_system(residual_wrench=True)`` (``uncertainty``
    in its 28 + 18 layout). ``dt`` (default ``problem.dt``, with the sensitivities on
    ``problem.sensitivity_dt``) gives the grid; another ``dt`` (the verification grid)
    propagates the sensitivities on it. ``epsilon_distance`` (m) and ``epsilon_input``
    (rad²/s²) smooth the tubes (:func:`sensitube.planning.problem.smooth_tube_radius`);
    ``compile`` picks the NLP's evaluation and ``tube_order`` the tubes' order
    (:class:`~sensitube.RobustTrajectoryProblem`)."""
    system = system or tilthex.make_system(residual_wrench=True)
    if not isinstance(problem, PlanningProblem):
        raise TypeError(f"problem must be a PlanningProblem, got {type(problem).__name__}")
    if not isinstance(uncertainty, Uncertainty):
        raise TypeError(f"uncertainty must be an Uncertainty, got {type(uncertainty).__name__}")
    if uncertainty.n_p != system.n_p:
        raise ValueError(f"uncertainty has {uncertainty.n_p} parameter bounds, the system needs "
                         f"{system.n_p}: build it with tilthex.uncertainty(..., residual_wrench=...)")
    if dt is None:
        dt, n_steps = problem.dt, problem.n_steps
        stride = problem.n_steps // problem.n_sensitivity_steps
    else:
        n_steps, stride = steps_of(problem.duration, dt, "verification_dt"), 1
    p = tilthex.nominal_parameters(system.n_p > tilthex.N_PARAMETERS)
    trajectory = RobustTrajectoryProblem(system, problem.reference(), p, problem.initial_state,
                                         uncertainty, dt=dt, n_steps=n_steps,
                                         sensitivity_stride=stride, threads=threads,
                                         compile=compile, tube_order=tube_order)
    trajectory.minimise(propeller_power)
    trajectory.output_constraint(lambda q, _: propeller_distances(q, problem.obstacle),
                                 lower=problem.safe_distance, epsilon=epsilon_distance,
                                 scale=_DISTANCE_SCALE, name="d")
    u_min, u_max = tilthex.input_bounds()
    trajectory.input_constraint(lower=u_min, upper=u_max, epsilon=epsilon_input)
    return trajectory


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


def evaluate_plan(problem: PlanningProblem, reference, uncertainty: Uncertainty, dt: float, *,
                  system: ClosedLoopSystem | None = None, tube_order: int = 1,
                  adversarial: bool = False) -> PlanEvaluation:
    """Propagate ``reference`` (a PolynomialReference, or the free coefficients (6, 2)) at
    step ``dt`` and evaluate eq. (25)'s quantities with the tubes of ``uncertainty``
    (eq. 17 without the epsilon, or of order ``tube_order``):
    :meth:`RobustTrajectoryProblem.evaluate` of :func:`trajectory_problem` on that grid,
    and the summary of the closest approach; with ``adversarial``, the summary's
    ``adversarial`` is :func:`~sensitube.planning.worst_case.adversarial_check` there."""
    planner = trajectory_problem(problem, uncertainty, system, dt=dt, tube_order=tube_order)
    evaluation = planner.evaluate(reference)
    trajectory = evaluation["trajectory"]
    distances, tubes = evaluation["outputs"][0], evaluation["output_tubes"][0]
    margins = evaluation["margins"][:, :6]  # d - alpha_d - (r_obs + r_props); then the inputs
    body = np.linalg.norm(trajectory.q[:, :3] - problem.obstacle.centre, axis=1)
    clearance = distances - problem.safe_distance
    k_closest, i_closest = np.unravel_index(np.argmin(clearance), clearance.shape)
    k, i = np.unravel_index(np.argmin(margins), margins.shape)
    if not isinstance(reference, PolynomialReference):
        reference = problem.reference(reference)
    rpy = reference.sample(trajectory.t)[:, 9:12]
    summary = {
        "clearance_m": float(clearance[k_closest, i_closest]),
        "tube_radius_at_closest_m": float(tubes[k_closest, i_closest]),
        "closest_time_s": float(trajectory.t[k_closest]),
        "closest_propeller": int(i_closest) + 1,
        "cost": evaluation["cost"],
        "min_margin_m": float(margins.min()),
        "min_margin_time_s": float(trajectory.t[k]),
        "min_margin_propeller": int(i) + 1,
        "tube_at_min_margin_m": float(tubes[k, i]),
        "max_distance_tube_m": float(tubes.max()),
        "min_clearance_m": float(clearance.min()),
        "min_input_margin": float(evaluation["margins"][:, 6:].min()),
        "body_clearance_m": float((body - problem.obstacle.radius).min()),
        "max_reference_roll_pitch_rad": float(np.abs(rpy[:, :2]).max()),
    }
    if adversarial:
        summary["adversarial"] = adversarial_check(planner, reference, evaluation=evaluation)
    return PlanEvaluation(trajectory, distances, tubes, evaluation["input_tubes"], margins,
                          evaluation["cost"], summary)


# --------------------------------------------------------------------------- verification
def perturbed_distances(system: ClosedLoopSystem, runs, reference: PolynomialReference,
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
def uncertainty_from(config: PlanConfig) -> tuple[Uncertainty, dict]:
    """The uncertainty set of a :class:`PlanConfig`, in the 28 + 18 layout of
    ``tilthex.make_system(residual_wrench=True)``, and a description for the summary.

    ``set = "experiment"`` (Sect. V-B, VI-1): the mass (``mass_bound_kg``), W_residual
    (``residual_wrench``, else :func:`sensitube.studies.residual.identify_residual_bounds`
    with the configuration's seed) and the initial position. ``set = "physical"``
    (Sect. V-A): 10 % on m, k_f, k_tau, alpha_tilt, 0.01 m on r_c, and the initial
    position.
    """
    settings = config.uncertainty
    initial = settings.initial_position
    if settings.set == "physical":
        uncertainty = tilthex.uncertainty(mass=0.10, com=0.01, thrust_coeff=0.10, drag_coeff=0.10,
                                          tilt=0.10, initial_position=initial,
                                          residual_wrench=np.zeros(tilthex.N_RESIDUAL_WRENCH))
        return uncertainty, {"set": "physical", "initial_position_m": initial,
                             "parameters": "10 % of m, k_f, k_tau, alpha_tilt; 0.01 m on r_c"}
    bounds, source = settings.residual_wrench, "scenario"
    if bounds is None:
        from .residual import identify_residual_bounds

        bounds = identify_residual_bounds(seed=config.seed).tolist()
        source = f"sensitube.studies.residual.identify_residual_bounds(seed={config.seed})"
    mass = settings.mass_bound_kg
    uncertainty = tilthex.uncertainty(mass=mass / tilthex.NOMINAL_MODEL.mass,
                                      initial_position=initial, residual_wrench=list(bounds))
    return uncertainty, {"set": "experiment", "mass_bound_kg": mass, "initial_position_m": initial,
                         "residual_wrench": [float(b) for b in bounds],
                         "residual_wrench_source": source}


def problem_from(config: PlanConfig) -> PlanningProblem:
    """The :class:`PlanningProblem` of a :class:`PlanConfig`."""
    obstacle = Obstacle(config.obstacle.centre, config.obstacle.radius)
    return PlanningProblem(start=config.start, goal=config.goal, obstacle=obstacle,
                           duration=config.duration, dt=config.dt,
                           sensitivity_dt=config.sensitivity_dt,
                           propeller_radius=config.propeller_radius)


def _solver_options(config: PlanConfig) -> dict:
    return {"tol": config.solver.tol, "max_iter": config.solver.max_iter}


def _truth_model():
    """``(make_truth_system, truth_initial_state)``, or ``None`` when not installed."""
    try:
        from ..robots.tilthex.truth import make_truth_system, truth_initial_state
    except ImportError:
        return None
    return make_truth_system, truth_initial_state


def _study_systems(config: PlanConfig):
    """``(gains, system, truth_system)`` of a :class:`PlanConfig`: the controller of its
    ``[controller]`` table in the nominal closed loop with W_residual (the planner, the
    evaluation and the Monte Carlo runs) and in the truth model (``None`` when
    :mod:`sensitube.robots.tilthex.truth` is missing)."""
    gains = config.controller.gains()
    system = tilthex.make_system(residual_wrench=True, gains=gains)
    truth = _truth_model()
    return gains, system, None if truth is None else truth[0](gains=gains)


def _plan_summary(name: str, plan: Plan, evaluation: PlanEvaluation,
                  planner: RobustTrajectoryProblem, initial_guess: str) -> dict:
    """A plan's entry of ``summary.json``: the solve, the evaluation on the verification
    grid, the input limits and the NLP's own distance margin (with the repair offsets)."""
    from .input_limits import input_limit_report

    u_min, u_max = tilthex.input_bounds()
    trajectory = evaluation.trajectory
    c = plan.coefficients.reshape(-1)
    g = planner.constraint_function(plan.robust, offsets=True)(c, plan.tube_offsets.reshape(-1))
    distance_rows = np.array(g).reshape(planner.n_steps, -1)[:, :6]
    p = planner.p_nominal
    hover_energy = float(planner.reference.duration
                         * np.sum(p[tilthex.PARAMETER_SLICES["drag_coefficients"]])
                         * tilthex.NOMINAL_MODEL.hover_speed**3)
    return {
        "converged": plan.converged,
        "failed": not plan.converged,
        "status": plan.status,
        "setup_s": plan.setup_s,
        "solve_time_s": plan.solve_time_s,
        "iterations": plan.iterations,
        "initial_guess": initial_guess,
        "objective": plan.cost / hover_energy,
        **evaluation.summary,
        **input_limit_report(f"plan {name}", trajectory.t, trajectory.u, u_min, u_max,
                             tube=evaluation.input_tubes),
        "min_margin_nlp_m": float(distance_rows.min()),
        "fine_grid_repair_rounds": plan.repair_rounds,
        "offset_change": plan.offset_change, "offsets_converged": plan.offsets_converged,
        "max_fine_grid_offset_m": float(plan.tube_offsets[:, :6].max()),
        "free": plan.coefficients,
    }


_STRAIGHT_LINE = "straight line (free = 0)"


def _say(message: str, quiet: bool) -> None:
    if not quiet:
        import sys

        print(f"plan: {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class PlanResult:
    """The outcome of :func:`run_plan`, with what its figures draw.

    ``plans`` and ``evaluations`` hold the ``"robust"`` and ``"nominal"``
    :class:`~sensitube.Plan` and its :class:`PlanEvaluation` on the verification grid;
    ``straight_line`` the evaluation of the minimum-jerk straight line (free = 0);
    ``distances[name][simulator]`` the propeller distances ``(B, N+1, 6)`` of the perturbed
    runs flown with each plan (``"mc"``: the nominal simulator, ``"mc_truth"``: the truth
    model, when installed); ``views`` the 3-D view of each plan (:func:`plan_views`).
    ``entries`` are the plans' keys of ``summary.json``, ``uncertainty_summary`` its
    ``uncertainty`` (the bounds and where W_residual's come from), ``kept_columns`` the
    uncertain quantities the planner propagates, ``by_set`` the result of
    :func:`sensitube.studies.plan_by_set.plans_by_set` (``None`` when not run).
    :meth:`summary` is ``summary.json``."""

    config: PlanConfig
    problem: PlanningProblem
    plans: dict
    evaluations: dict
    straight_line: PlanEvaluation
    distances: dict
    views: dict
    entries: dict
    uncertainty_summary: dict
    kept_columns: tuple
    gains: object
    truth_model: bool
    by_set: dict | None
    timing_s: dict

    def summary(self) -> dict:
        """The content of ``summary.json``: each plan's entry with its Monte Carlo counts,
        the problem, the uncertainty, the controller, the input limits and
        :func:`~sensitube.report.output.run_metadata` (the configuration as a mapping)."""
        from dataclasses import asdict

        from ..report.output import run_metadata, to_jsonable

        problem, config = self.problem, self.config
        summary = {name: dict(entry) for name, entry in self.entries.items()}
        summary["problem"] = {
            "start": problem.start, "goal": problem.goal, "duration_s": problem.duration,
            "dt_s": problem.dt, "sensitivity_dt_s": problem.sensitivity_dt,
            "verification_dt_s": config.verification_dt,
            "obstacle": {"centre": problem.obstacle.centre, "radius_m": problem.obstacle.radius},
            "propeller_radius_m": problem.propeller_radius,
            "safe_distance_m": problem.safe_distance,
            "hessian": "IPOPT limited-memory BFGS (history 30)",
            "kept_sensitivity_columns": list(self.kept_columns),
        }
        summary["tube_order"] = config.tube_order
        summary["failed_plans"] = [name for name, plan in self.plans.items()
                                   if not plan.converged]
        summary["uncertainty"] = self.uncertainty_summary
        summary["controller"] = {**config.controller.as_dict(), "gains": asdict(self.gains)}
        summary["input_limits"] = [float(b[0]) for b in tilthex.input_bounds()]
        summary["truth_model"] = "sensitube.robots.tilthex.truth" if self.truth_model else \
            "not installed: mc_truth not run"
        if self.by_set is not None:
            summary["by_set"] = self.by_set
        summary.update(run_metadata(config.as_dict(), config.seed, self.timing_s))
        return to_jsonable(summary)


def run_plan(config: PlanConfig | None = None, out=None, *, quiet: bool = False,
             scheduler=None, by_set=None) -> PlanResult:
    """The whole study of Sect. VI for a :class:`PlanConfig` (default: that of
    :mod:`sensitube.cli.plan`), on the Tilthex.

    1. The nominal TO (Fig. 5b) from the straight line, then the robust TO (Fig. 5a)
       from the nominal plan or the straight line (``solver.warm_start``).
    2. Both plans on the verification grid (``verification_dt``): distances, tubes
       (eq. 17 on the full set, or of order ``tube_order``), margins, cost, the
       adversarial check; and the 3-D views (:func:`plan_views`).
    3. ``samples`` perturbations drawn once from the uncertainty set (seeded), flown with
       each plan on the nominal simulator and, when :mod:`sensitube.robots.tilthex.truth` is
       installed, on the truth model (mass and initial position from the same draws;
       the truth's own unmodelled dynamics replace W_residual). A run *violates* when any
       propeller-obstacle distance falls below ``r_obs + r_props`` at a grid time.
    4. With ``by_set``, a function of the study's pieces such as
       :func:`sensitube.studies.plan_by_set.plans_by_set` (the command line passes it
       when ``config.by_set``), its result under ``by_set``.
    5. With ``out`` (a folder), the figures and ``out/summary.json``
       (:meth:`PlanResult.summary`), written whole. Returns the :class:`PlanResult`.

    A start or goal inside the obstacle with its tube (at the straight line's nominal
    closed loop) is refused before IPOPT runs
    (:func:`~sensitube.studies.plan_failures.check_endpoints`); a plan IPOPT did not
    solve is said in one warning line, ``failed: true`` in its entry and listed in
    ``failed_plans`` (issue 25, item 4).
    """
    from ..core.campaign import Perturbations, sample_deviations
    from ..report.output import Stopwatch, staged_output, write_json
    from ..report.planning import plot_distances, plot_inputs, plot_paths
    from .progress import progress

    config = (PlanConfig() if config is None else config).checked()
    watch = Stopwatch()
    with watch("uncertainty"):
        uncertainty, uncertainty_info = uncertainty_from(config)
    problem = problem_from(config)
    options = _solver_options(config)
    with watch("build"):
        gains, system, truth_system = _study_systems(config)

    iterations = options["max_iter"]
    with watch("nominal_solve"):
        planner = trajectory_problem(problem, uncertainty, system, tube_order=config.tube_order)
        check_endpoints(planner, problem.reference())  # before IPOPT (issue 25, item 4)
        _say(f"nominal TO ({problem.n_steps} steps of {problem.dt} s)", quiet)
        with progress("plan: nominal TO, IPOPT iterations", iterations, quiet,
                      at_most=True) as advance, api_warnings_silenced():
            nominal = planner.solve(robust=False, options=options, advance=advance)
    warm = config.solver.warm_start == "nominal"
    _say(f"robust TO (from the {'nominal plan' if warm else 'straight line'})", quiet)
    with watch("robust_solve"):
        with progress("plan: robust TO, IPOPT iterations", iterations, quiet,
                      at_most=True) as advance, api_warnings_silenced():
            robust = planner.solve(robust=True, start=nominal if warm else None, options=options,
                                   advance=advance)
    guesses = {"robust": "nominal plan" if warm else _STRAIGHT_LINE, "nominal": _STRAIGHT_LINE}
    plans = {"robust": robust, "nominal": nominal}
    failed_plans(plans)  # one warning line per plan that did not converge

    dt = config.verification_dt
    with watch("evaluate"):
        evaluations = {name: evaluate_plan(problem, plan.reference, uncertainty, dt, system=system,
                                           tube_order=config.tube_order, adversarial=True)
                       for name, plan in plans.items()}
        straight = evaluate_plan(problem, problem.reference(), uncertainty, dt, system=system,
                                 tube_order=config.tube_order)
        views = plan_views(evaluations, uncertainty, config.tube_order)

    rng = np.random.default_rng(config.seed)
    samples = config.samples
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
    distances = {name: {} for name in plans}
    with progress("plan: Monte Carlo runs", samples * len(plans) * len(runs), quiet) as advance, \
            watch("monte_carlo"):
        for name, plan in plans.items():
            for key, (plant, perturbations) in runs.items():
                distances[name][key] = perturbed_distances(
                    plant, perturbations, plan.reference, problem, dt, scheduler=scheduler,
                    batch_size=config.batch_size, advance=advance)

    entries = {}
    for name, plan in plans.items():
        entry = _plan_summary(name, plan, evaluations[name], planner, guesses[name])
        for key in ("mc", "mc_truth"):
            entry[key] = (count_violations(distances[name][key], evaluations[name], problem)
                          if key in distances[name] else None)
        entries[name] = entry
    by_set_summary = None
    if by_set is not None:  # issue 12 item 3, e.g. sensitube.studies.plan_by_set.plans_by_set
        with api_warnings_silenced():
            by_set_summary = by_set(config, problem, system, uncertainty, robust, runs["mc"][1],
                                    options=options, scheduler=scheduler)
    result = PlanResult(
        config=config, problem=problem, plans=plans, evaluations=evaluations,
        straight_line=straight, distances=distances, views=views, entries=entries,
        uncertainty_summary=uncertainty_info,
        kept_columns=tuple(system.parameter_names[c] if c < system.n_p
                           else f"q0:{system.state_names[c - system.n_p]}"
                           for c in planner.columns),
        gains=gains, truth_model=truth_system is not None, by_set=by_set_summary,
        timing_s=watch.times)

    if out is not None:
        with staged_output(out) as folder:
            with watch("figures"):
                plot_distances(problem, evaluations, distances, entries, folder / "distances.png")
                plot_paths(problem, evaluations, folder / "paths.png", straight_line=straight)
                plot_inputs(evaluations, folder / "inputs.png")
            write_json(folder / "summary.json", result.summary())
    return result


def plan_views(evaluations: dict, uncertainty: Uncertainty, tube_order: int = 1) -> dict:
    """Per plan (``"robust plan"``, ``"nominal plan"``): the body path, the per-axis
    position tube (the robust plan's, of ``tube_order``: its evaluation's trajectory must
    have the second-order sensitivities for 2) and the propeller centres along its
    evaluation on the verification grid (the 3-D view of the demo report)."""
    views = {}
    for name in ("robust", "nominal"):
        trajectory = evaluations[name].trajectory
        q = trajectory.q
        views[f"{name} plan"] = {
            "position": q[:, :3],
            "tube": (uncertainty.state_tubes(trajectory, order=tube_order)[:, :3]
                     if name == "robust" else None),
            "propellers": np.stack([tilthex.propeller_positions(state) for state in q]),
        }
    return views


def benchmark_solve(scenario: PlanConfig, compile: bool | None = None) -> dict:
    """The robust problem of a :class:`PlanConfig` (``sensitube bench`` passes the
    defaults, ``PlanConfig()``), solved cold and warm.

    Cold: from the straight line, nothing built before (``setup_s``, ``solve_time_s``,
    ``converged``, ``iterations``, ``fine_grid_repair_rounds``). Warm: the nominal TO
    is solved, then the robust TO again from the nominal plan (its point and
    multipliers), with the solver already built (``warm_solve_time_s``,
    ``warm_iterations``, ``warm_converged``, ``nominal_solve_time_s``). Resolving the
    uncertainty set (identifying the residual-wrench bounds) happens before the clock
    starts and is reported as ``uncertainty_s``. ``compile`` as in
    :func:`trajectory_problem` (``False``: the CasADi graph, the baseline); ``setup_s``
    includes compiling the planner's kernels, or loading them from the cache.
    """
    began = time.perf_counter()
    uncertainty, _ = uncertainty_from(scenario)
    uncertainty_s = time.perf_counter() - began
    problem = problem_from(scenario)
    _, system, _ = _study_systems(scenario)
    options = _solver_options(scenario)
    planner = trajectory_problem(problem, uncertainty, system, compile=compile)
    cold = planner.solve(robust=True, options=options)
    nominal = planner.solve(robust=False, options=options)
    planner.solve(robust=True, start=nominal, options=options)  # builds the warm solver
    warm = planner.solve(robust=True, start=nominal, options=options)
    return {"setup_s": cold.setup_s, "solve_time_s": cold.solve_time_s,
            "converged": cold.converged, "iterations": cold.iterations,
            "fine_grid_repair_rounds": cold.repair_rounds, "cold_margin_m": cold.margin,
            "warm_solve_time_s": warm.solve_time_s, "warm_iterations": warm.iterations,
            "warm_converged": warm.converged, "warm_margin_m": warm.margin,
            "nominal_solve_time_s": nominal.solve_time_s,
            "kernels": planner.compiled_nlp(True) is not None, "cost_J": cold.cost,
            "warm_cost_J": warm.cost, "warm_coefficients": warm.coefficients.tolist(),
            "uncertainty_s": uncertainty_s, "dt": problem.dt, "n_steps": problem.n_steps}
