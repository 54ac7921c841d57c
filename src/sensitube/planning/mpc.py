r"""Sensitivity-aware MPC: the robust plan of problem (25) re-solved in a receding horizon.

:class:`RobustMPC` takes a :class:`~sensitube.RobustTrajectoryProblem` (the closed loop,
the nominal parameters, the uncertainty, the grid, the running cost, the input limits
and any static output constraint, the rest-to-rest reference's boundary poses, order,
free shapes and ``output=`` map) and flies it in a receding horizon past spherical
obstacles that may move and may appear during the flight. Every ``replan_period`` it
takes the measured state of the real robot and solves the robust problem again over
the next ``horizon`` seconds. The decisions, and why:

The reference: one polynomial from the flown reference to the goal
-------------------------------------------------------------------
A plan is a :class:`ReferencePiece`: from its anchor time :math:`t_a` to the arrival
time :math:`T_f` each pose coordinate is a polynomial of the reference's ``order`` in
:math:`s = (t - t_a)/(T_f - t_a)`,

.. math::

    y(s) = H(s;\ y_a, \dot y_a, \ddot y_a,\ y_{goal}, 0, 0) + \sum_j c_j\, b_j(s),

:math:`H` the quintic that takes the *flown* reference's value, rate and acceleration at
:math:`t_a` and the goal at rest at :math:`T_f`, :math:`b_j` the free shapes of
:class:`~sensitube.PolynomialReference` (:math:`s^3(1-s)^3(2s-1)^j`, peak 1, which
leave all six boundary conditions alone). So every plan is C² where it takes over
(the controller's feed-forward never jumps) and always ends at the goal at rest:
flying the previous plan after a failed solve still lands. At :math:`t_a = 0` from
rest this is exactly the offline plan's reference (:math:`H = (1-\sigma) y_0 + \sigma
y_T`), and a degree-``order`` polynomial with the same boundary conditions on the same
interval is exactly :math:`H + \sum_j c_j b_j` again (the free shapes span that space
for ``order = 7, n_free = 2``): the warm start below is exact, not a fit.

Only the coefficients of the ``free`` coordinates (default the first three, the
position of a flying robot) are decision variables, ``len(free) * n_free`` of them (6
for the Tilthex): the others keep their previous shape. Few variables is what makes a
solve cheap: the constraint Jacobian costs one tangent per variable through the
sensitivity recursion, and up to 8 of them share one pass of the SIMD lanes.

The constraints hold over the horizon; the cost (the problem's running cost) is
integrated along the nominal closed loop to the end of the flight, the latest of the
horizon's end, ``T_f`` and the problem's ``n_steps dt``: a cost over the horizon alone
put the motion off beyond it. That recursion has no sensitivities and costs a few
percent of the solve.

``T_f`` is the reference's duration, for every plan: the warm start stays exact, and
the robot arrives when the offline plan would. The last ``min_remaining`` seconds
before it (default ``horizon / 2``) are flown on the last plan: a replanning whose
anchor falls there would squeeze a detour into less time than that, with free shapes
whose accelerations grow as :math:`1/(T_f - t_a)^2` (:meth:`RobustMPC.replans_at`
says when a flight replans). An earlier version slid ``T_f`` back instead; its warm
starts were least-squares fits, and the refitted shapes of the last plans made the
attitude references jerky enough for the truth model's commanded inputs to leave their
limits in 4 of 200 runs.

Timing: one period of latency
-----------------------------
A solve started at :math:`t_k` with the state measured then is flown from
:math:`t_{k+1} = t_k + ` ``replan_period`` (the anchor :math:`t_a = t_{k+1}`): the
robot flies the previous plan while the solver runs, as a real computer would. The
horizon's grid starts at :math:`t_k`, the reference on :math:`[t_k, t_a]` is the
previous plan's (data, not a decision) and the tubes cover that period too; the rows
up to the anchor, which no decision can change, are left out of the NLP (as the problem
leaves out :math:`t_0`). The first plan is solved before take-off, to convergence,
anchored at 0, from the reference's own coefficients.

The tubes: from the measured state
----------------------------------
The nominal closed loop of every solve starts at the measured state :math:`\hat q(t_k)`
and the controller's own state :math:`\xi(t_k)` (which the controller knows exactly);
the tubes start there too, with the problem's uncertainty: its parameter bounds and, as
the initial-state set, its initial-state bounds, which the study sets to the state
estimate's error bound (``state_estimate``, ± m per position component): :math:`\Psi(t_k)
= I` on the estimated components, :math:`\Pi(t_k) = 0`. Whatever the robot did before
:math:`t_k` is in the measurement, so the tubes do not grow over the flight, only over a
horizon.

Obstacles: data, not structure
------------------------------
Each :class:`MovingObstacle` is a sphere with a constant, known velocity that becomes
known to the planner at ``appears_at`` (and exists from then on: the study counts
collisions after it). Its rows are eq. (26) for every body point,
:math:`\|b_j(q) - o(t)\| - r_{obs} - r_{body} - \alpha_{d_j} \ge 0`, with the centre
:math:`o(t)` predicted over the horizon along its velocity. The centres enter the
compiled kernels as per-node data, like the reference: an obstacle's motion, or its
appearance, changes numbers, never the NLP. Before it is known an obstacle's rows are
parked far away (inactive, multipliers zero), so the solver is built once and re-used
for every period of every run.

Real-time iteration
-------------------
Each period runs IPOPT for at most ``max_iter`` iterations (default 3) within
``budget_s`` (``max_cpu_time``), warm from the shifted previous solution: the free
coefficients of the flown plan re-expressed on the new interval (exact, see above) and
the previous constraint multipliers moved along the grid by one period. Every trial step
is taken, without second-order corrections (:data:`RTI_OPTIONS`): four kernel
evaluations per solve instead of about ten with the line search, for the same plans
in practice. The iterate need not converge: a plan is *accepted*, and
flown from :math:`t_a`, when its tightened constraints hold on the horizon's grid (within
``feasibility_tol``), or when it violates them less than the plan it would replace
(after an obstacle appears the flown plan may cross it; the less bad plan is then the
safer one). A solve *fails* when IPOPT errs or gives non-finite numbers, when the whole
replanning (data, solve, check) takes more than ``budget_s`` of its thread's CPU time
(not wall time, so that a loaded machine does not change a simulated flight; both are
recorded), or when its result is
infeasible and no better than the flown plan; then the robot keeps flying the
previous plan and :attr:`MPCState.failed_solves` counts it. The next period starts from
the last iterate either way, so the iterations of several periods add up.

What it evaluates
-----------------
The NLP of each solve is the one of :mod:`sensitube.planning.compiled_nlp` on the
horizon's grid: the nominal closed loop and its kept sensitivity columns by RK4, the
tube radii of eq. (17) (smoothed by ``epsilon``) on every output, input and obstacle
row, exact first derivatives through the compiled tangent kernels
(:class:`~sensitube._engine.tangents.TangentRecursion`, one compilation per closed loop
and layout, cached on disk), the reference and the obstacle centres as kernel data.
The problem must have ``sensitivity_stride = 1``: the fine-grid repair of a coarser
sensitivity grid needs a full propagation from the measured state every period, which
costs more than a coarser ``dt`` does. ``tube_order = 2`` is taken as the problem
solves it (a fixed point on the constraint offsets): the first plan iterates it to
convergence; in flight each solve takes the offsets the previous plan's order-2 term
gives, moved by one period, and after the plan is accepted the term is evaluated again
at it (one fixed-point step per period; :meth:`RobustMPC.replan`), with the
second-order sensitivities by CasADi's forward-over-forward AD of the horizon's
recursion: about 0.1 s per period on the Tilthex, outside the budget check (the plan is
delivered before) but in the recorded times.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from .._engine.errors import KernelUnavailable
from .._engine.tangents import TangentRecursion
from .._engine.toolchain import compiler_available
from ..core._checks import as_count, as_finite_array, as_positive_float, as_vector
from ..core.system import stage_times
from .compiled_nlp import MAX_INSTRUCTIONS, CompiledNLP, nlp_functions
from .polynomial import PolynomialReference
from .problem import DEFAULT_OPTIONS, WARM_START_OPTIONS, RobustTrajectoryProblem, \
    smooth_tube_radius
from .set_radius import kept_set_radius_casadi
from .tube_order import OFFSET_TOLERANCE, offset_change

__all__ = ["MovingObstacle", "ReferencePiece", "RecedingReference", "RobustMPC", "MPCState",
           "Replanning", "RTI_OPTIONS", "FIRST_OPTIONS", "PARKED_DISTANCE"]

#: IPOPT options of an in-flight solve, over :data:`~sensitube.planning.problem.DEFAULT_OPTIONS`
#: and :data:`~sensitube.planning.problem.WARM_START_OPTIONS` (``max_iter`` and
#: ``max_cpu_time`` come from :class:`RobustMPC`).
RTI_OPTIONS = {"tol": 1e-4, "acceptable_tol": 1e-3, "acceptable_iter": 1,
               "limited_memory_max_history": 6, "accept_every_trial_step": "yes",
               "max_soc": 0}
#: IPOPT options of the first plan (before take-off, to convergence).
FIRST_OPTIONS = {"tol": 1e-6, "max_iter": 300}
#: Where an obstacle that is not yet known sits for the NLP (m from the body points).
PARKED_DISTANCE = 1.0e3


# --------------------------------------------------------------------------- obstacles
@dataclass(frozen=True)
class MovingObstacle:
    """A sphere of ``radius`` (m) at ``centre`` (m, world) at time ``appears_at`` (s),
    moving at the constant ``velocity`` (m/s) from then on. Unknown to the planner, and
    absent, before ``appears_at``."""

    centre: np.ndarray
    radius: float
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    appears_at: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "centre", as_vector("obstacle centre", self.centre, 3))
        object.__setattr__(self, "radius", as_positive_float("obstacle radius", self.radius))
        object.__setattr__(self, "velocity", as_vector("obstacle velocity", self.velocity, 3))
        appears = float(self.appears_at)
        if not math.isfinite(appears) or appears < 0:
            raise ValueError(f"obstacle appears_at must be a finite time >= 0 s, got "
                             f"{self.appears_at!r}")
        object.__setattr__(self, "appears_at", appears)

    def centre_at(self, times) -> np.ndarray:
        """The centre ``(K, 3)`` at ``times (K,)`` (s), moved back along the velocity
        before ``appears_at`` (where it does not exist yet)."""
        times = np.asarray(times, dtype=float).reshape(-1)
        return self.centre + np.outer(times - self.appears_at, self.velocity)

    def known_at(self, t: float) -> bool:
        """Whether the obstacle exists (and the planner knows it) at ``t``."""
        return t >= self.appears_at - 1e-12


# --------------------------------------------------------------------------- references
def _hermite_matrix(degree: int) -> np.ndarray:
    """``(6, degree + 1)``: row ``i`` holds the ascending coefficients in ``s`` of the
    quintic with the ``i``-th of ``(y(0), y'(0), y''(0), y(1), y'(1), y''(1))`` equal to
    1 and the others 0 (derivatives in ``s``)."""
    conditions = np.zeros((6, 6))
    for k in range(6):
        conditions[0, k] = 1.0 if k == 0 else 0.0
        conditions[1, k] = 1.0 if k == 1 else 0.0
        conditions[2, k] = 2.0 if k == 2 else 0.0
        conditions[3, k] = 1.0
        conditions[4, k] = k
        conditions[5, k] = k * (k - 1)
    rows = np.zeros((6, degree + 1))
    rows[:, :6] = np.linalg.inv(conditions).T
    return rows


def _derivative_matrix(degree: int) -> np.ndarray:
    """``D`` with ``a @ D`` the ascending coefficients of ``d/ds`` of ``a``."""
    D = np.zeros((degree + 1, degree + 1))
    D[1:, :-1] = np.diag(np.arange(1.0, degree + 1.0))
    return D


@dataclass(frozen=True)
class ReferencePiece:
    """One plan: each pose coordinate a polynomial in ``s = (t - start_time)/duration``
    with ascending ``coefficients (n, degree + 1)``; before ``start_time`` it is not
    flown, after ``start_time + duration`` it holds (``s`` clamped to 1)."""

    start_time: float
    duration: float
    coefficients: np.ndarray
    free: np.ndarray  # (n, n_free): the shape coefficients c of the module docstring

    @property
    def arrival(self) -> float:
        """``T_f`` (s): where the piece reaches the goal at rest."""
        return self.start_time + self.duration

    def pose(self, times) -> np.ndarray:
        """``[pos, vel, acc]`` of the ``n`` coordinates, ``(K, 3n)``, at ``times (K,)``."""
        times = np.asarray(times, dtype=float).reshape(-1)
        s = np.clip((times - self.start_time) / self.duration, 0.0, 1.0)
        A = self.coefficients
        D = _derivative_matrix(A.shape[1] - 1)
        powers = s[:, None] ** np.arange(A.shape[1])
        values = [powers @ A.T]
        dA = A
        for k in (1, 2):
            dA = dA @ D
            values.append(powers @ dA.T / self.duration**k)
        inside = (times <= self.arrival)[:, None]  # the rates vanish after arrival exactly
        values[1] = np.where(inside, values[1], 0.0)
        values[2] = np.where(inside, values[2], 0.0)
        return np.hstack(values)


class RecedingReference:
    """The reference the robot flies: :class:`ReferencePiece` after piece, each from its
    ``start_time`` until the next one's; ``output`` (``(pos, vel, acc) -> r``, the
    :class:`~sensitube.PolynomialReference`'s map) gives the controller's reference.
    :meth:`sample` makes it a reference for :meth:`ClosedLoopSystem.simulate`."""

    def __init__(self, pieces, output: ca.Function | None, size: int):
        self.pieces = tuple(pieces)
        if not self.pieces:
            raise ValueError("a RecedingReference needs at least one piece")
        self._output, self.size = output, int(size)
        self._starts = np.array([piece.start_time for piece in self.pieces])

    def with_piece(self, piece: ReferencePiece) -> "RecedingReference":
        """This reference, flown until ``piece.start_time``, then ``piece``."""
        kept = [p for p in self.pieces if p.start_time < piece.start_time - 1e-12]
        return RecedingReference(kept + [piece], self._output, self.size)

    def piece_at(self, t: float) -> ReferencePiece:
        index = max(int(np.searchsorted(self._starts, t + 1e-12, side="right")) - 1, 0)
        return self.pieces[index]

    def pose(self, times) -> np.ndarray:
        """``[pos, vel, acc]`` ``(K, 3n)`` of the flown reference at ``times``."""
        times = np.asarray(times, dtype=float).reshape(-1)
        index = np.maximum(np.searchsorted(self._starts, times + 1e-12, side="right") - 1, 0)
        out = None
        for i in np.unique(index):
            rows = index == i
            values = self.pieces[i].pose(times[rows])
            if out is None:
                out = np.empty((times.size, values.shape[1]))
            out[rows] = values
        return out

    def map_output(self, pose: np.ndarray) -> np.ndarray:
        """The controller's reference ``(K, size)`` of pose samples ``(K, 3n)``."""
        if self._output is None:
            return pose
        n = pose.shape[1] // 3
        mapped = self._output.map(pose.shape[0])(pose[:, :n].T, pose[:, n:2 * n].T,
                                                 pose[:, 2 * n:].T)
        return np.array(mapped).T.reshape(pose.shape[0], self.size)

    def sample(self, times) -> np.ndarray:
        """The controller's reference ``(K, size)`` at ``times``."""
        return self.map_output(self.pose(times))

    def __call__(self, t):
        return ca.DM(self.sample([float(t)])[0])


# --------------------------------------------------------------------------- the NLP
class _CasadiRecursion:
    """:class:`~sensitube._engine.tangents.TangentRecursion`'s ``run`` through CasADi
    (forward-mode AD of ``mapaccum``): the fallback without a compiler, built once per
    number of steps."""

    def __init__(self, step: ca.Function, node: ca.Function):
        self._step, self._node, self._functions = step, node, {}

    def _function(self, n_steps: int) -> ca.Function:
        if n_steps not in self._functions:
            step, node = self._step, self._node
            n_s, n_w, n_v, n_z = (step.size1_in(0), step.size1_in(1), node.size1_in(1),
                                  step.size1_in(2))
            s0, W = ca.MX.sym("s0", n_s), ca.MX.sym("W", n_w, n_steps)
            V, z = ca.MX.sym("V", n_v, n_steps + 1), ca.MX.sym("z", n_z)
            states = step.mapaccum("steps", n_steps)(s0, W, ca.repmat(z, 1, n_steps))
            O = node.map(n_steps + 1)(ca.horzcat(s0, states), V, ca.repmat(z, 1, n_steps + 1))
            self._functions[n_steps] = ca.Function("horizon_recursion", [s0, W, V, z],
                                                   [O, ca.jacobian(ca.vec(O), z)])
        return self._functions[n_steps]

    def run(self, s0, W, V, z, seeds):
        V = np.asarray(V, dtype=float)
        O, J = self._function(V.shape[0] - 1)(s0, np.asarray(W).T, V.T, z)
        O = np.array(O).T                                               # (n+1, n_o)
        J = np.array(J).reshape(O.shape[1], O.shape[0], -1, order="F")  # (n_o, n+1, n_z)
        return O, np.einsum("okz,zs->kos", J, np.asarray(seeds, dtype=float))


class _HorizonNLP(CompiledNLP):
    """The NLP of one horizon of a :class:`RobustMPC` (robust or nominal): the functions
    and exact Jacobians of :class:`~sensitube.planning.compiled_nlp.CompiledNLP` (whose
    radii, interpolation, slacks and caching it keeps), with the initial state, the
    reference and the obstacle centres as data (:meth:`set_data`) instead of constants,
    and the obstacle rows after the problem's own."""

    def __init__(self, mpc: "RobustMPC", robust: bool, use_kernels: bool):
        problem = mpc.problem
        self.problem, self.robust = problem, bool(robust)
        system = problem.system
        self.n_z, self.N, self.stride = mpc.n_z, mpc.n_steps, 1
        self._use_kernels = use_kernels
        n_ref = mpc._reference_data_size
        z, w1, w3 = ca.SX.sym("c", self.n_z), ca.SX.sym("w", n_ref), ca.SX.sym("w", 3 * n_ref)
        reference = ca.Function("mpc_reference", [w1, z], [mpc._reference_expression(w1, z)])
        stages = ca.vertcat(*(reference(w3[i * n_ref:(i + 1) * n_ref], z) for i in range(3)))
        v = ca.SX.sym("v", n_ref + 3 * mpc.n_obstacles)
        r, centres = reference(v[:n_ref], z), v[n_ref:]
        signals = problem._signal_function()
        distances = mpc._distance_function()
        self.A, self.b, self.E = mpc._row_matrices()
        p = ca.DM(problem.p_nominal)
        n_x, n_q = system.n_x, system.n_q

        def node_values(x):
            values = [signals(x, r), distances(x[:n_q], centres)]
            if problem._running_cost is None:
                values.append(ca.SX(0.0))
            else:
                values.append(problem._running_cost(x[:n_q], system.control_law(x, r, p), p))
            return ca.vertcat(*values)

        self._sensitivities = self._nominal = self._last = self._recursions = None
        self._data = {}
        if robust:
            step, _ = problem._kept_functions
            sensitivities, _ = problem._tube_functions()
            m = problem.columns.size
            s = ca.SX.sym("s", n_x * (1 + m))
            x, S = s[:n_x], ca.reshape(s[n_x:], n_x, m)
            x_next, S_next = step(x, S, stages)
            phi = ca.Function("phi", [s, w3, z], [ca.vertcat(x_next, ca.vec(S_next))])
            G = ca.vertcat(sensitivities(x, S, r), mpc._distance_sensitivities(x, S, centres))
            psi = ca.Function("psi", [s, v, z], [ca.vertcat(G, node_values(x))])
            self.n_G = G.numel()
            self._sensitivities = ("sensitivities", self._kernel(phi, psi, "mpc_sensitivities"))
            self._groups = mpc._signal_groups()
            self._ellipsoid = problem.uncertainty.set == "ellipsoid"
            if not self._ellipsoid:
                G_sym = ca.SX.sym("G", self.n_G)
                alpha = mpc._radius_expression(G_sym)
                self._radius = ca.Function("radius_jacobian", [G_sym], [
                    alpha, ca.densify(ca.jacobian(alpha, G_sym))])
                self._radius_maps = {}
            self._fractions = np.zeros(1)
        # the nominal closed loop to the end of the flight: the cost (and, nominal, the
        # constraints on its first N + 1 nodes)
        x = ca.SX.sym("x", n_x)
        phi = ca.Function("phi", [x, w3, z], [system.step_function(x, stages, p, p,
                                                                   problem.dt)])
        psi = ca.Function("psi", [x, v, z], [node_values(x)])
        self._nominal = ("nominal", self._kernel(phi, psi, "mpc_nominal"))

    def _kernel(self, phi, psi, label):
        if self._use_kernels:
            try:
                return TangentRecursion(phi, psi, self.n_z, label,
                                        max_instructions=MAX_INSTRUCTIONS)
            except KernelUnavailable:
                if self._use_kernels == "required":
                    raise
        return _CasadiRecursion(phi, psi)

    def set_data(self, x0: np.ndarray, S0: np.ndarray | None, W: np.ndarray, V: np.ndarray,
                 b: np.ndarray) -> None:
        """The data of one solve: the initial state ``x0 (n_x,)`` (and the kept columns
        of the initial sensitivity ``S0 (n_x, m)``), the reference stages ``W (K, 3
        n_ref)`` and the node data ``V (K+1, n_ref + 3 n_obs)`` for ``K >= N`` steps (the
        cost's; the constraints take the first ``N``), and the row constants ``b``."""
        N = self.N
        s0 = x0 if S0 is None else np.concatenate([x0, S0.reshape(-1, order="F")])
        self._data = {"sensitivities": (s0, W[:N], V[:N + 1]), "nominal": (x0, W, V)}
        self.b = b
        self._last = self._recursions = None

    def _run(self, kernel, z):
        name, recursion = kernel
        s0, W, V = self._data[name]
        return recursion.run(s0, W, V, z, np.eye(z.size))

    def _evaluate_at(self, grid, sensitivities, nominal):
        """:meth:`CompiledNLP._evaluate_at` on the horizon's ``N + 1`` nodes, with the
        cost of the whole nominal recursion (to the end of the flight)."""
        O, dO = nominal
        N = self.N
        result = super()._evaluate_at(grid, sensitivities,
                                      None if sensitivities is not None else (O[:N + 1],
                                                                              dO[:N + 1]))
        ell, d_ell = O[:, self.A.shape[1]], dO[:, self.A.shape[1]]
        dt = self.problem.dt
        result["cost"] = float(dt * (ell.sum() - 0.5 * (ell[0] + ell[-1])))
        result["gradient"] = dt * (d_ell.sum(axis=0) - 0.5 * (d_ell[0] + d_ell[-1]))
        return result


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class Replanning:
    """One solve of a :class:`RobustMPC`.

    ``time``: when the state was measured (s); ``anchor``: from when the plan is flown
    (``time + replan_period``; 0 for the first plan); ``arrival``: its ``T_f``;
    ``solve_s``: wall time of the whole replanning (data, IPOPT, check); ``iterations``
    and ``status``: IPOPT's; ``accepted``: flown from ``anchor``; ``failed``: counted in
    :attr:`MPCState.failed_solves` (``reason`` says why: ``"solver"``, ``"non-finite"``,
    ``"overrun"``, ``"infeasible"``); ``margin`` / ``warm_margin``: the smallest
    tightened slack over the horizon's grid, in units of each row's scale, of the result
    and of the flown plan it would replace (>= 0: feasible); ``coefficients``: the free
    coefficients of the result ``(n, n_free)``; ``known_obstacles``: how many the
    planner knew; ``binding`` / ``warm_binding``: the row and the time after the
    measurement (s) of ``margin`` / ``warm_margin``; ``solve_cpu_s``: the replanning's
    CPU time (its thread's, what the budget is checked against)."""

    time: float
    anchor: float
    arrival: float
    solve_s: float
    iterations: int
    status: str
    accepted: bool
    failed: bool
    reason: str
    margin: float
    warm_margin: float
    coefficients: np.ndarray = field(repr=False, default=None)
    known_obstacles: int = 0
    solve_cpu_s: float = 0.0
    binding: tuple | None = None
    warm_binding: tuple | None = None
    measured_state: np.ndarray = field(repr=False, default=None)


@dataclass
class MPCState:
    """What one flight of a :class:`RobustMPC` carries from period to period: the flown
    ``reference``, the last iterate (free coefficients ``z``, multipliers ``lam`` on the
    grid that started at ``grid_start``), the constraint ``offsets``, the
    ``records`` of every solve and the counts."""

    reference: RecedingReference
    z: np.ndarray
    lam: np.ndarray | None
    grid_start: float
    offsets: np.ndarray
    records: list = field(default_factory=list)
    failed_solves: int = 0
    accepted: int = 0

    @property
    def solve_times_s(self) -> np.ndarray:
        """Wall times of the in-flight solves (the first plan left out)."""
        return np.array([r.solve_s for r in self.records[1:]])


# --------------------------------------------------------------------------- the MPC
class RobustMPC:
    r"""Receding-horizon robust planning on a :class:`~sensitube.RobustTrajectoryProblem`
    (the module docstring states every decision).

    Parameters
    ----------
    problem : RobustTrajectoryProblem
        The flight: closed loop, nominal parameters, uncertainty (its initial-state
        bounds are the state estimate's), nominal start ``q0``, grid ``dt``
        (``sensitivity_stride`` must be 1), running cost, input limits, static output
        constraints, ``tube_order``, and the reference whose ``start``, ``goal``,
        ``duration``, ``order``, ``n_free`` and ``output`` define every plan; its
        ``coefficients`` are the first plan's initial guess.
    obstacles : sequence of MovingObstacle
    body_points : callable ``(q, p) -> 3 x k``
        The points of the body that must stay out of the obstacles (CasADi in and out),
        e.g. :meth:`Robot.body_points`.
    horizon : float, keyword-only
        Seconds of every solve's grid, a whole number of steps ``dt``.
    replan_period : float, keyword-only
        Seconds between solves, at most ``horizon`` (any multiple of the flown robot's
        step; the horizon's grid starts at each measurement, so it need not be one of
        ``dt``).
    body_radius : float, keyword-only
        Radius around each body point (m).
    free : sequence of int, keyword-only
        The pose coordinates whose shapes are decision variables (default the first
        three, or all when there are fewer).
    robust : bool, keyword-only
        Tighten the constraints by the tubes (``False``: the nominal MPC, α = 0).
    max_iter : int, keyword-only
        IPOPT iterations of an in-flight solve (default 3).
    budget_s : float, keyword-only
        Wall time of one replanning (default ``replan_period``); a solve that takes
        longer fails (the module docstring).
    feasibility_tol : float, keyword-only
        A plan counts as feasible when no tightened slack is below ``-feasibility_tol``
        times its row's scale (default 1e-3: 0.1 mm on a distance at its scale of 0.1 m).
    distance_scale, distance_epsilon : float, keyword-only
        The obstacle rows' scale for IPOPT and tube smoothing (m; 0.1 and 1e-6, those of
        the plan study).
    min_remaining : float, keyword-only
        No replanning is anchored less than this (s) before the arrival (default
        ``horizon / 2``; :meth:`replans_at`).
    compile : bool or None, keyword-only
        ``None``: the compiled tangent kernels when a compiler is found and the closed
        loop's ``compile`` is not ``False``, else CasADi; ``True``: the kernels or an
        error; ``False``: CasADi.
    """

    def __init__(self, problem: RobustTrajectoryProblem, obstacles, body_points, *,
                 horizon: float, replan_period: float, body_radius: float = 0.0, free=None,
                 robust: bool = True, max_iter: int = 3, budget_s: float | None = None,
                 feasibility_tol: float = 1e-3, distance_scale: float = 0.1,
                 distance_epsilon: float = 1e-6, min_remaining: float | None = None,
                 compile: bool | None = None):
        if not isinstance(problem, RobustTrajectoryProblem):
            raise TypeError(f"problem must be a RobustTrajectoryProblem, got "
                            f"{type(problem).__name__}")
        if problem.sensitivity_stride != 1:
            raise ValueError(f"problem: RobustMPC needs sensitivity_stride = 1 (got "
                             f"{problem.sensitivity_stride}): use a coarser dt instead")
        if problem._inputs is None and not problem._outputs and not obstacles:
            raise ValueError("problem: no constraint to keep (no inputs, outputs or obstacles)")
        self.problem = problem
        ref = problem.reference
        self.obstacles = tuple(obstacles)
        for obstacle in self.obstacles:
            if not isinstance(obstacle, MovingObstacle):
                raise TypeError(f"obstacles must be MovingObstacle, got {type(obstacle).__name__}")
        if not callable(body_points):
            raise TypeError("body_points must be callable (q, p) -> 3 x k")
        self.body_points = body_points
        dt = problem.dt
        self.horizon = as_positive_float("horizon", horizon)
        self.n_steps = _whole_steps("horizon", self.horizon, dt)
        self.replan_period = as_positive_float("replan_period", replan_period)
        #: Grid times after the first that a solve's decisions cannot change: those up
        #: to the anchor, ``replan_period`` after the measurement.
        self.fixed_steps = int(math.floor(self.replan_period / dt + 1e-9))
        if self.replan_period > self.horizon * (1 + 1e-12):
            raise ValueError(f"replan_period = {replan_period} s must be at most horizon = "
                             f"{horizon} s")
        radius = float(body_radius)
        if not math.isfinite(radius) or radius < 0:
            raise ValueError(f"body_radius must be a finite number >= 0 m, got {body_radius!r}")
        self.body_radius = radius
        n = ref.n
        free = tuple(range(min(3, n))) if free is None else tuple(int(i) for i in free)
        if not free or len(set(free)) != len(free) or min(free) < 0 or max(free) >= n:
            raise ValueError(f"free must be distinct coordinates in 0..{n - 1}, got {free}")
        self.free = np.array(sorted(free))
        self.n_coordinates, self.n_free = n, ref.n_free
        self.n_z = self.free.size * ref.n_free
        self.robust = bool(robust)
        self.max_iter = as_count("max_iter", max_iter)
        self.budget_s = (self.replan_period if budget_s is None
                         else as_positive_float("budget_s", budget_s))
        self.feasibility_tol = as_positive_float("feasibility_tol", feasibility_tol)
        self.distance_scale = as_positive_float("distance_scale", distance_scale)
        self.distance_epsilon = as_positive_float("distance_epsilon", distance_epsilon)
        self.min_remaining = (self.horizon / 2 if min_remaining is None
                              else as_positive_float("min_remaining", min_remaining))
        if compile is not None and not isinstance(compile, (bool, np.bool_)):
            raise TypeError(f"compile must be True, False or None, got {compile!r}")
        self.compile = compile
        degree = max(ref.order, 5)
        self._hermite = _hermite_matrix(degree)
        self._basis = ref.basis()[2:]
        self._D = _derivative_matrix(degree)
        self._output = ref._output_function
        self._reference_data_size = 3 * n + 3 * ref.n_free
        q = ca.SX.sym("q", problem.system.n_q)
        points = body_points(q, ca.DM(problem.p_nominal))
        self.n_body_points = int(ca.SX(points).shape[1])
        self._nlps: dict = {}
        self._solvers: dict = {}
        self._cost_scale: float | None = None
        self._first: dict = {}
        self.last_binding: tuple | None = None

    # ------------------------------------------------------------------ structure
    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def row_names(self) -> tuple[str, ...]:
        """The constraint rows at one grid time: the problem's, then each obstacle's
        body points."""
        names = [f"d{i}[{j}] >= r_obs + r_body" for i in range(self.n_obstacles)
                 for j in range(self.n_body_points)]
        return tuple(self.problem.row_names) + tuple(names)

    def _reference_expression(self, w, z):
        """The controller's reference from one time's data ``w = [base pose (3n), free
        shapes and their rates (3 n_free)]`` and the free coefficients ``z``."""
        n, nf = self.n_coordinates, self.n_free
        Z = ca.reshape(z, nf, self.free.size).T  # (free coordinates, n_free), row-major z
        parts = []
        for k in range(3):
            base = [w[k * n + i] for i in range(n)]
            shapes = w[3 * n + k * nf: 3 * n + (k + 1) * nf]
            offsets = ca.mtimes(Z, shapes)
            for row, i in enumerate(self.free):
                base[i] = base[i] + offsets[row]
            parts.append(ca.vertcat(*base))
        if self._output is not None:
            return self._output(*parts)
        return ca.vertcat(*parts)

    def _distance_terms(self) -> ca.Function:
        """``(q, centres) -> (d, dd/dq, dd/dp)``: the body points' distances to every
        obstacle centre (obstacle-major), at the nominal parameters."""
        system = self.problem.system
        q, p = ca.SX.sym("q", system.n_q), ca.SX.sym("p", system.n_p)
        centres = ca.SX.sym("o", 3 * self.n_obstacles)
        points = ca.SX(self.body_points(q, p))
        rows = []
        for i in range(self.n_obstacles):
            offsets = points - ca.repmat(centres[3 * i:3 * i + 3], 1, points.shape[1])
            rows.append(ca.sqrt(ca.sum1(offsets**2)).T)
        d = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        return ca.Function("distance_terms", [q, p, centres],
                           [d, ca.jacobian(d, q), ca.jacobian(d, p)])

    def _distance_function(self) -> ca.Function:
        system = self.problem.system
        q, centres = ca.SX.sym("q", system.n_q), ca.SX.sym("o", 3 * self.n_obstacles)
        d = self._distance_terms()(q, ca.DM(self.problem.p_nominal), centres)[0]
        return ca.Function("distances", [q, centres], [d])

    def _distance_sensitivities(self, x, S, centres):
        """``vec`` of the distances' sensitivities on the kept columns (eq. 27)."""
        problem, system = self.problem, self.problem.system
        m = problem.columns.size
        _, dd_dq, dd_dp = self._distance_terms()(x[:system.n_q], ca.DM(problem.p_nominal),
                                                 centres)
        n_kept_p = int(np.sum(problem.columns < system.n_p))
        rows = self.n_obstacles * self.n_body_points
        direct = ca.horzcat(dd_dp[:, problem.columns[:n_kept_p].tolist()],
                            ca.SX.zeros(rows, m - n_kept_p))
        return ca.vec(ca.mtimes(dd_dq, S[:system.n_q, :]) + direct)

    def _signal_groups(self) -> list[tuple[int, float]]:
        groups = [(size, bounds.epsilon) for size, bounds in self.problem._signal_groups()]
        return groups + [(self.n_obstacles * self.n_body_points, self.distance_epsilon)]

    def _radius_expression(self, G):
        """The radii of every signal from ``G`` (a set other than the ellipsoid)."""
        problem, m = self.problem, self.problem.columns.size
        split = sum(size * m for size, _ in problem._signal_groups())
        _, radius = problem._tube_functions()
        block = ca.reshape(G[split:], self.n_obstacles * self.n_body_points, m)
        return ca.vertcat(radius(G[:split]), kept_set_radius_casadi(
            problem.uncertainty, problem.columns, block, self.distance_epsilon))

    def _row_matrices(self):
        """``(A, b, E)`` of the problem's rows with the obstacle rows appended (``b``'s
        obstacle entries are ``-(r_obs + r_body)``)."""
        A_p, b_p, _ = self.problem._row_matrices()
        rows = self.n_obstacles * self.n_body_points
        A = np.zeros((A_p.shape[0] + rows, A_p.shape[1] + rows))
        A[:A_p.shape[0], :A_p.shape[1]] = A_p
        A[A_p.shape[0]:, A_p.shape[1]:] = np.eye(rows)
        safe = np.repeat([o.radius + self.body_radius for o in self.obstacles],
                         self.n_body_points)
        return A, np.concatenate([b_p, -safe]), np.abs(A)

    def _row_scales(self) -> np.ndarray:
        rows = self.n_obstacles * self.n_body_points
        scales = [self.problem._row_scales()] if self.problem.row_names else []
        return np.concatenate(scales + [np.full(rows, self.distance_scale)])

    def _use_kernels(self):
        if self.compile is False or self.problem.system.compile is False:
            return False
        if self.compile:
            return "required"
        return compiler_available()

    def nlp(self, robust: bool | None = None) -> _HorizonNLP:
        """The horizon's NLP (built, and its kernels compiled, on first use)."""
        robust = self.robust if robust is None else bool(robust)
        if robust not in self._nlps:
            self._nlps[robust] = _HorizonNLP(self, robust, self._use_kernels())
        return self._nlps[robust]

    # ------------------------------------------------------------------ data
    def _shapes(self, times, anchor, duration):
        """The free shapes and their rates ``(K, 3 n_free)`` at ``times`` of a piece
        anchored at ``anchor`` lasting ``duration`` (zero before the anchor)."""
        times = np.asarray(times, dtype=float)
        s = np.clip((times - anchor) / duration, 0.0, 1.0)
        powers = s[:, None] ** np.arange(self._basis.shape[1])
        B, values = self._basis, []
        for k in range(3):
            values.append(powers @ B.T / duration**k)
            B = B @ self._D
        shapes = np.hstack(values)
        shapes[times < anchor - 1e-12] = 0.0
        return shapes

    def _piece(self, boundary: np.ndarray, anchor: float, arrival: float,
               coefficients: np.ndarray) -> ReferencePiece:
        """The plan from the pose samples ``boundary (3n,)`` at ``anchor`` to the goal at
        rest at ``arrival``, with free coefficients ``(n, n_free)``."""
        n, T = self.n_coordinates, arrival - anchor
        goal = self.problem.reference.goal
        conditions = np.stack([boundary[:n], T * boundary[n:2 * n], T**2 * boundary[2 * n:],
                               goal, np.zeros(n), np.zeros(n)], axis=1)
        A = conditions @ self._hermite + coefficients @ self._basis
        return ReferencePiece(float(anchor), float(T), A, np.array(coefficients, dtype=float))

    def _warm_coefficients(self, reference: RecedingReference, boundary, anchor, arrival):
        """The free coefficients ``(n, n_free)`` of the flown reference on ``[anchor,
        arrival]`` re-expressed on that interval (least squares on its positions; exact
        where the flown piece is of the same degree and arrival, the module docstring)."""
        n = self.n_coordinates
        count = 4 * (self._basis.shape[1] + 1)
        s = (np.arange(count) + 0.5) / count
        times = anchor + s * (arrival - anchor)
        flown = reference.pose(times)[:, :n]
        hermite = self._piece(boundary, anchor, arrival, np.zeros((n, self.n_free))).pose(
            times)[:, :n]
        shapes = (s[:, None] ** np.arange(self._basis.shape[1])) @ self._basis.T
        solution, *_ = np.linalg.lstsq(shapes, flown - hermite, rcond=None)
        return solution.T

    def _data(self, t: float, x: np.ndarray, reference: RecedingReference, anchor: float,
              piece: ReferencePiece):
        """``(x0, S0, W, V, b)`` of the solve measured at ``t``: the flown reference
        before ``anchor``, ``piece`` with its free coefficients zeroed after it, on the
        grid from ``t`` to the end of the flight (the cost's; the constraints take the
        horizon's first ``n_steps``): the latest of ``t + horizon``, the piece's arrival
        and the problem's own end ``n_steps dt``."""
        dt = self.problem.dt
        end = max(t + self.horizon, piece.arrival, self.problem.n_steps * dt)
        N = max(int(round((end - t) / dt)), self.n_steps)  # the cost's steps
        grid, mid = stage_times(dt, N)
        grid, mid = grid + t, mid + t
        times = np.concatenate([grid, mid])
        base_piece = replace(piece, coefficients=piece.coefficients
                             - _embed(piece.free, self.free) @ self._basis)
        pose = base_piece.pose(times)
        before = times < anchor - 1e-12
        if np.any(before):
            pose[before] = reference.pose(times[before])
        data = np.hstack([pose, self._shapes(times, anchor, piece.duration)])
        on_grid, at_mid = data[:N + 1], data[N + 1:]
        W = np.hstack([on_grid[:-1], at_mid, on_grid[1:]])
        centres = []
        for obstacle in self.obstacles:
            if obstacle.known_at(t):
                centres.append(obstacle.centre_at(grid))
            else:
                centres.append(np.full((grid.size, 3), PARKED_DISTANCE))
        V = np.hstack([on_grid] + centres) if centres else on_grid
        problem, system = self.problem, self.problem.system
        S0 = None
        if self.nlp()._sensitivities is not None:
            full = np.zeros((system.n_x, system.n_gamma))
            full[:system.n_q, system.n_p:] = np.eye(system.n_q)
            S0 = full[:, problem.columns]
        _, b, _ = self._row_matrices()
        return x, S0, W, V, b

    # ------------------------------------------------------------------ solving
    def _solver(self, kind: str):
        """The IPOPT solver of ``kind`` (``"first"``: cold, to convergence; ``"rti"``:
        warm, ``max_iter`` iterations within the budget), built once."""
        if kind not in self._solvers:
            nlp = self.nlp()
            row_scales = self._row_scales()
            kept = self._kept(kind)
            functions = nlp_functions(nlp, self._cost_scale or 1.0, row_scales, kept)
            if kind == "first":
                options = dict(DEFAULT_OPTIONS, **FIRST_OPTIONS)
            else:
                options = {**DEFAULT_OPTIONS, **WARM_START_OPTIONS, **RTI_OPTIONS,
                           "max_iter": self.max_iter, "max_cpu_time": 0.9 * self.budget_s}
            z, p = ca.MX.sym("c", nlp.n_z), ca.MX.sym("p", kept.size)
            settings = {"ipopt": options, "print_time": False, "calc_lam_p": False,
                        "grad_f": functions["grad_f"], "jac_g": functions["jac_g"]}
            solver = ca.nlpsol(f"mpc_{kind}_{'robust' if self.robust else 'nominal'}", "ipopt",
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

    def _run(self, kind, z0, lam0, offsets):
        """IPOPT from ``z0`` and the multipliers ``lam0`` (every grid entry, or
        ``None``); returns ``(z, lam, stats)`` with ``lam`` on every entry (zero on
        those the solve does not hold)."""
        solver, kept = self._solver(kind), self._kept(kind)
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

    def start(self, q0=None) -> MPCState:
        """The first plan, solved before take-off to convergence from the problem's
        reference (its coefficients the initial guess), at rest at ``q0`` (default the
        problem's) with the obstacles known at ``t = 0``; the state of a new flight.
        Cached per ``q0``: every flight of a campaign starts from the same plan."""
        problem, ref = self.problem, self.problem.reference
        system = problem.system
        q0 = problem.q0 if q0 is None else as_vector("q0", q0, system.n_q)
        key = q0.tobytes()
        if key not in self._first:
            began = time.perf_counter()
            x0 = np.concatenate([q0, np.zeros(system.n_xi)])
            n = self.n_coordinates
            boundary = np.concatenate([ref.start, np.zeros(2 * n)])
            arrival = ref.duration
            fixed = np.array(ref.coefficients, dtype=float)
            piece = self._piece(boundary, 0.0, arrival, fixed)
            reference = RecedingReference([piece], self._output, ref.size)
            nlp = self.nlp()
            nlp.set_data(*self._data(0.0, x0, reference, 0.0, piece))
            z0 = fixed[self.free].reshape(-1)
            if self._cost_scale is None:
                cost = abs(nlp.evaluate(z0)["cost"])
                self._cost_scale = cost if cost > 0 else 1.0
            offsets = np.zeros(self.n_steps * len(self.row_names))
            warm_margin = self._margin(z0, offsets, "first")
            z, lam, stats = self._run("first", z0, None, offsets)
            iterations, rounds = int(stats["iter_count"]), 0
            if self._second_order:  # the problem's fixed point on the offsets
                epsilon = self._row_epsilons()
                while rounds < problem.max_repair_rounds:
                    updated = self._second_order_offsets(z)
                    change = offset_change(offsets.reshape(self.n_steps, -1).T,
                                           updated.reshape(self.n_steps, -1).T, epsilon)
                    offsets = updated
                    if change <= OFFSET_TOLERANCE:
                        break
                    z, lam, stats = self._run("first", z, None, offsets)
                    iterations, rounds = iterations + int(stats["iter_count"]), rounds + 1
            margin = self._margin(z, offsets, "first")
            piece = self._piece(boundary, 0.0, arrival, self._coefficient_rows(z, fixed))
            record = Replanning(
                time=0.0, anchor=0.0, arrival=arrival, solve_s=time.perf_counter() - began,
                iterations=iterations, status=str(stats["return_status"]),
                accepted=True, failed=False, reason="", margin=margin, warm_margin=warm_margin,
                coefficients=piece.free, measured_state=x0,
                known_obstacles=sum(o.known_at(0.0) for o in self.obstacles))
            self._first[key] = (piece, z, lam, offsets, record)
        piece, z, lam, offsets, record = self._first[key]
        return MPCState(reference=RecedingReference([piece], self._output, ref.size),
                        z=z.copy(), lam=lam.copy(), grid_start=0.0, offsets=offsets.copy(),
                        records=[record], failed_solves=0, accepted=1)

    def _shifted(self, values: np.ndarray | None, steps: int) -> np.ndarray | None:
        """Grid-major values ``(N * rows,)`` moved ``steps`` grid times earlier, the end
        filled with the last time's."""
        if values is None:
            return None
        rows = len(self.row_names)
        grid = values.reshape(self.n_steps, rows)
        if steps <= 0:
            return grid.reshape(-1).copy()
        steps = min(steps, self.n_steps)
        shifted = np.concatenate([grid[steps:], np.repeat(grid[-1:], steps, axis=0)])
        return shifted.reshape(-1)

    def replans_at(self, t: float) -> bool:
        """Whether a flight replans at ``t`` (s): when the plan would be anchored at least
        ``min_remaining`` before the arrival (the module docstring)."""
        return t + self.replan_period <= self.problem.reference.duration - self.min_remaining \
            + 1e-9

    def replan(self, state: MPCState, t: float, x) -> Replanning:
        """One period: solve from the state ``x (n_x,)`` (measured plant state and the
        controller's state) measured at ``t``; the plan, if accepted, is flown from
        ``t + replan_period`` (``state.reference`` is updated). Returns the record,
        also appended to ``state.records``."""
        began, began_cpu = time.perf_counter(), time.thread_time()
        problem, ref = self.problem, self.problem.reference
        x = as_vector("x", x, problem.system.n_x)
        anchor = float(t) + self.replan_period
        flown = state.reference
        current = flown.piece_at(anchor)
        arrival = current.arrival
        if anchor > arrival - self.min_remaining + 1e-9:
            raise ValueError(f"t = {t:g} s: no replanning in the last min_remaining = "
                             f"{self.min_remaining:g} s before the arrival at {arrival:g} s "
                             "(see replans_at)")
        boundary = flown.pose([anchor])[0]
        fixed = self._warm_coefficients(flown, boundary, anchor, arrival)
        warm = self._piece(boundary, anchor, arrival, fixed)
        nlp = self.nlp()
        nlp.set_data(*self._data(t, x, flown, anchor, warm))
        steps = int(round((t - state.grid_start) / problem.dt))
        lam0 = self._shifted(state.lam, steps)
        offsets = self._shifted(state.offsets, steps)
        z0 = fixed[self.free].reshape(-1)
        warm_margin = self._margin(z0, offsets)
        warm_binding = self.last_binding
        reason, status, iterations = "", "", 0
        z, lam, margin = z0, lam0, -math.inf
        try:
            z, lam, stats = self._run("rti", z0, lam0, offsets)
            status, iterations = str(stats["return_status"]), int(stats["iter_count"])
            if not (np.all(np.isfinite(z)) and np.all(np.isfinite(lam))):
                reason = "non-finite"
            else:
                margin = self._margin(z, offsets)
        except RuntimeError as error:  # IPOPT's own failures surface as RuntimeError
            reason, status = "solver", str(error).splitlines()[0][:120]
        elapsed, cpu = time.perf_counter() - began, time.thread_time() - began_cpu
        tolerance = -self.feasibility_tol
        if not reason and cpu > self.budget_s:
            reason = "overrun"
        if not reason and margin < tolerance and margin <= warm_margin:
            reason = "infeasible"
        accepted = not reason
        if accepted:
            piece = self._piece(boundary, anchor, arrival, self._coefficient_rows(z, fixed))
            state.reference = flown.with_piece(piece)
            state.accepted += 1
            if self._second_order:  # one step of the fixed point: the next period's offsets,
                offsets = self._second_order_offsets(z)  # after the plan is delivered
                elapsed, cpu = time.perf_counter() - began, time.thread_time() - began_cpu
        else:
            state.failed_solves += 1
        if reason not in ("solver", "non-finite"):  # the next period starts from here
            state.z, state.lam = z, lam
        state.grid_start, state.offsets = float(t), offsets
        record = Replanning(time=float(t), anchor=anchor, arrival=arrival, solve_s=elapsed,
                            solve_cpu_s=cpu, iterations=iterations, status=status, accepted=accepted,
                            failed=not accepted, reason=reason, margin=margin,
                            warm_margin=warm_margin,
                            coefficients=self._coefficient_rows(z, fixed),
                            known_obstacles=sum(o.known_at(t) for o in self.obstacles),
                            measured_state=x, warm_binding=warm_binding,
                            binding=self.last_binding if math.isfinite(margin) else None)
        state.records.append(record)
        return record


    # ------------------------------------------------------------------ order 2
    @property
    def _second_order(self) -> bool:
        return self.robust and self.problem.tube_order == 2

    def _row_epsilons(self) -> np.ndarray:
        """Each row's smoothing ``epsilon`` ``(rows, 1)``."""
        rows = self.n_obstacles * self.n_body_points
        epsilons = [self.problem._row_epsilons()[:, 0]] if self.problem.row_names else []
        return np.concatenate(epsilons + [np.full(rows, self.distance_epsilon)])[:, None]

    def _hessian_function(self) -> ca.Function:
        r"""``(x0, W, V, z) -> H``: the second-order sensitivities
        :math:`\partial^2 s_k/\partial\gamma^2` of every signal (the problem's outputs,
        the inputs, the obstacle distances) at the horizon's nodes over the kept columns,
        by CasADi's forward-over-forward AD of the nominal recursion with the plant at
        :math:`p_n + \Delta p` and the state at :math:`x_0 + \Delta x_0` (the controller
        keeps :math:`p_n`, as in every sensitivity)."""
        if "hessian" in self._solvers:
            return self._solvers["hessian"]
        problem, system, N = self.problem, self.problem.system, self.n_steps
        m, n_x, n_q, n_p = problem.columns.size, system.n_x, system.n_q, system.n_p
        n_ref = self._reference_data_size
        p_n = ca.DM(problem.p_nominal)
        z, w3 = ca.SX.sym("c", self.n_z), ca.SX.sym("w", 3 * n_ref)
        x, p = ca.SX.sym("x", n_x), ca.SX.sym("p", n_p)
        v = ca.SX.sym("v", n_ref + 3 * self.n_obstacles)
        w1 = ca.SX.sym("w", n_ref)
        reference = ca.Function("mpc_reference", [w1, z], [self._reference_expression(w1, z)])
        stages = ca.vertcat(*(reference(w3[i * n_ref:(i + 1) * n_ref], z) for i in range(3)))
        step = ca.Function("step", [x, w3, z, p],
                           [system.step_function(x, stages, p, p_n, problem.dt)])
        r = reference(v[:n_ref], z)
        signals = [c.derivatives(x[:n_q], p)[0] for c in problem._outputs]
        if problem._inputs is not None:
            signals.append(system.control_law(x, r, p_n))
        signals.append(self._distance_terms()(x[:n_q], p, v[n_ref:])[0])
        node = ca.Function("signals", [x, v, z, p], [ca.vertcat(*signals)])
        x0, W = ca.MX.sym("x0", n_x), ca.MX.sym("W", 3 * n_ref, N)
        V, Z, d = ca.MX.sym("V", v.numel(), N + 1), ca.MX.sym("z", self.n_z), ca.MX.sym("d", m)
        kept_p = problem.columns[problem.columns < n_p]
        P = np.zeros((n_p, m))
        P[kept_p, np.arange(kept_p.size)] = 1.0
        full = np.zeros((n_x, system.n_gamma))
        full[:n_q, n_p:] = np.eye(n_q)
        start = x0 + ca.mtimes(ca.DM(full[:, problem.columns]), d)
        plant = p_n + ca.mtimes(ca.DM(P), d)
        X = step.mapaccum("steps", N)(start, W, ca.repmat(Z, 1, N), ca.repmat(plant, 1, N))
        S = node.map(N + 1)(ca.horzcat(start, X), V, ca.repmat(Z, 1, N + 1),
                            ca.repmat(plant, 1, N + 1))
        J = ca.jacobian(ca.vec(S), d)
        H = ca.jacobian(ca.vec(J), d)
        H = ca.substitute(H, d, ca.DM.zeros(m))
        self._solvers["hessian"] = ca.Function("horizon_hessians", [x0, W, V, Z], [H])
        return self._solvers["hessian"]

    def _second_order_offsets(self, z) -> np.ndarray:
        r"""The order-2 term :math:`\beta` of every row at ``t_1 .. t_N`` (grid-major)
        with the data set, at the free coefficients ``z``: the set's bound on
        :math:`\tfrac12|\Delta\gamma^T H \Delta\gamma|`
        (:meth:`Uncertainty._second_order_radius`), the offsets of the next solve."""
        nlp, problem, N = self.nlp(), self.problem, self.n_steps
        s0, W, V = nlp._data["sensitivities"]
        x0 = s0[:problem.system.n_x]
        m = problem.columns.size
        H = np.array(self._hessian_function()(x0, W.T, V.T, z))
        n_sig = self._row_matrices()[0].shape[1]
        H = H.reshape(m, N + 1, n_sig, m).transpose(1, 2, 0, 3)
        beta = problem.uncertainty._second_order_radius(H, problem.columns, None)
        E = self._row_matrices()[2]
        return (beta[1:] @ E.T).reshape(-1)

    # ------------------------------------------------------------------ figures
    def reference_at(self, state: MPCState, record: Replanning) -> RecedingReference:
        """The reference as planned by ``record`` (one of ``state.records``): the pieces
        flown up to its anchor and, if it was accepted, its own."""
        pieces = [p for p in state.reference.pieces
                  if p.start_time < record.anchor - 1e-12
                  or (record.accepted and abs(p.start_time - record.anchor) < 1e-12)]
        return RecedingReference(pieces or state.reference.pieces[:1], self._output,
                                 self.problem.reference.size)

    def predict(self, t: float, x, reference: RecedingReference) -> dict:
        """The nominal closed loop over the horizon from ``x (n_x,)`` measured at ``t``
        along ``reference``, with the kept sensitivity columns (CasADi; for figures):
        ``t (N+1,)``, ``x (N+1, n_x)``, ``S (N+1, n_x, m)`` (zero columns when the
        uncertainty has none) and ``radius(G)``, the tube radius of the rows of ``G
        (K, rows, m)`` for the problem's set (eq. 17 for the ellipsoid)."""
        problem, system, N = self.problem, self.problem.system, self.n_steps
        dt, m = problem.dt, problem.columns.size
        grid, mid = stage_times(dt, N)
        R = reference.sample(np.concatenate([grid + t, mid + t]))
        stages = np.hstack([R[:N], R[N + 1:], R[1:N + 1]])
        if "predict" not in self._solvers:
            step, _ = problem._kept_functions
            self._solvers["predict"] = step.mapaccum("predict", N)
        full = np.zeros((system.n_x, system.n_gamma))
        full[:system.n_q, system.n_p:] = np.eye(system.n_q)
        S0 = full[:, problem.columns]
        x0 = as_vector("x", x, system.n_x)
        X, S = self._solvers["predict"](x0, S0, stages.T)
        X = np.vstack([x0, np.array(X).T])
        S = np.concatenate([S0[None], np.array(S).reshape(system.n_x, N, m)
                            .transpose(1, 0, 2)])
        uncertainty, columns = problem.uncertainty, problem.columns

        def radius(G):
            G = np.asarray(G, dtype=float)
            flat = G.reshape(-1, m)
            if m == 0:
                return np.zeros(G.shape[:-1])
            Gs = ca.SX.sym("G", 1, m)
            function = ca.Function("radius", [Gs], [kept_set_radius_casadi(
                uncertainty, columns, Gs, 1e-12)])
            return np.array(function.map(flat.shape[0])(flat.reshape(1, -1))).reshape(G.shape[:-1])

        return {"t": grid + t, "x": X, "S": S, "radius": radius}


def _embed(free_rows: np.ndarray, free: np.ndarray) -> np.ndarray:
    """``free_rows (n, n_free)`` with every row but those of ``free`` zeroed."""
    rows = np.zeros_like(free_rows)
    rows[free] = free_rows[free]
    return rows


def _whole_steps(name: str, duration: float, dt: float) -> int:
    steps = int(round(duration / dt))
    if steps < 1 or abs(steps * dt - duration) > 1e-9 * max(duration, dt):
        raise ValueError(f"{name} = {duration:g} s must be a whole number (>= 1) of steps "
                         f"dt = {dt:g} s")
    return steps
