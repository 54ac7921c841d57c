"""Sensitivity-aware MPC: the robust plan of problem (25) re-solved in a receding horizon.

:class:`RobustMPC` takes a :class:`~sensitube.RobustTrajectoryProblem` and flies it in a
receding horizon past spherical obstacles (:mod:`sensitube.planning.obstacles`) that
may move and may appear during the flight: every ``replan_period`` it takes the
measured state and solves the robust problem again over the next ``horizon`` seconds,
on a reference of :mod:`sensitube.planning.receding` pieces, through the NLP of
:mod:`sensitube.planning.horizon_nlp` and the solves of
:mod:`sensitube.planning.inflight`. Every decision, and why, is in docs/mpc.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from ..core._checks import as_count, as_positive_float, as_vector
from ..core.system import stage_times
from .horizon_nlp import _HorizonRows
from .inflight import FIRST_OPTIONS, RTI_OPTIONS, _InFlightSolves
from .obstacles import PARKED_DISTANCE, MovingObstacle
from .problem import RobustTrajectoryProblem
from .receding import RecedingReference, ReferencePiece, _derivative_matrix, _hermite_matrix
from .set_radius import kept_set_radius_casadi
from .tube_order import OFFSET_TOLERANCE, offset_change

__all__ = ["MovingObstacle", "ReferencePiece", "RecedingReference", "RobustMPC", "MPCState",
           "Replanning", "RTI_OPTIONS", "FIRST_OPTIONS", "PARKED_DISTANCE"]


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
class RobustMPC(_HorizonRows, _InFlightSolves):
    r"""Receding-horizon robust planning on a :class:`~sensitube.RobustTrajectoryProblem`
    (docs/mpc.md states every decision).

    Parameters
    ----------
    problem : RobustTrajectoryProblem
        The flight: closed loop, nominal parameters, uncertainty (its initial-state
        bounds are the state estimate's), nominal start ``q0``, grid ``dt`` and
        ``sensitivity_stride`` (a divisor of the horizon's steps; no fine-grid repair in
        the MPC), running cost, input limits, static output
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
        longer fails (docs/mpc.md).
    feasibility_tol : float, keyword-only
        A plan counts as feasible when no tightened slack is below ``-feasibility_tol``
        times its row's scale (default 1e-3: 0.1 mm on a distance at its scale of 0.1 m).
    distance_scale, distance_epsilon : float, keyword-only
        The obstacle rows' scale for IPOPT and tube smoothing (m; 0.1 and 1e-6, those of
        the plan study).
    screen_slack : float or None, keyword-only
        An in-flight solve hands IPOPT the constraint entries (row and grid time) whose
        slack at its start is below this many times their row's scale (default 0.3: 3 cm
        on a distance, 30 % of the largest input limit), padded with the next-smallest to
        one of :data:`~sensitube.planning.inflight._SIZE_CLASSES` entries (a solver per
        class, built once); ``None`` hands it all. The acceptance check evaluates every
        entry; when one left out comes out violated the solve is run again with all of
        them.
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
                 screen_slack: float | None = 0.3, compile: bool | None = None):
        if not isinstance(problem, RobustTrajectoryProblem):
            raise TypeError(f"problem must be a RobustTrajectoryProblem, got "
                            f"{type(problem).__name__}")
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
        if self.n_steps % problem.sensitivity_stride:
            raise ValueError(f"horizon = {horizon:g} s must be a whole number of the "
                             f"sensitivity steps {problem.sensitivity_stride} dt = "
                             f"{problem.sensitivity_stride * dt:g} s")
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
        if problem.tube_order > 2:  # its 2m order-2 propagations per period
            raise ValueError(f"RobustMPC takes a problem of tube_order 1 or 2, got "
                             f"{problem.tube_order}: order 3 is for offline plans")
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
        self.screen_slack = (None if screen_slack is None
                             else as_positive_float("screen_slack", screen_slack))
        self._held: dict = {}
        self._screened: np.ndarray | None = None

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
        where the flown piece is of the same degree and arrival, docs/mpc.md)."""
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
        problem, system = self.problem, self.problem.system
        dt, stride = problem.dt, problem.sensitivity_stride
        end = max(t + self.horizon, piece.arrival, problem.n_steps * dt)
        N = max(int(round((end - t) / dt)), self.n_steps)  # the cost's steps
        base_piece = replace(piece, coefficients=piece.coefficients
                             - _embed(piece.free, self.free) @ self._basis)

        def grid_data(step, steps):
            """``(W, V)`` on the grid ``t + k step``, ``k = 0 .. steps``."""
            grid, mid = stage_times(step, steps)
            grid, mid = grid + t, mid + t
            times = np.concatenate([grid, mid])
            pose = base_piece.pose(times)
            before = times < anchor - 1e-12
            if np.any(before):
                pose[before] = reference.pose(times[before])
            data = np.hstack([pose, self._shapes(times, anchor, piece.duration)])
            on_grid, at_mid = data[:steps + 1], data[steps + 1:]
            W = np.hstack([on_grid[:-1], at_mid, on_grid[1:]])
            centres = [obstacle.centre_at(grid) if obstacle.known_at(t)
                       else np.full((grid.size, 3), PARKED_DISTANCE)
                       for obstacle in self.obstacles]
            return W, np.hstack([on_grid] + centres)

        W, V = grid_data(dt, N)
        W_s, V_s = (W[:self.n_steps], V[:self.n_steps + 1]) if stride == 1 else \
            grid_data(stride * dt, self.n_steps // stride)
        S0 = None
        if self.nlp()._sensitivities is not None:
            full = np.zeros((system.n_x, system.n_gamma))
            full[:system.n_q, system.n_p:] = np.eye(system.n_q)
            S0 = full[:, problem.columns]
        _, b, _ = self._row_matrices()
        return x, S0, W, V, W_s, V_s, b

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
        ``min_remaining`` before the arrival (docs/mpc.md)."""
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
                if self._screened is not None and margin < -self.feasibility_tol \
                        and self._unheld_violated(z, offsets):
                    # an entry left out came out violated: solve again with every entry
                    z, lam, stats = self._run("rti", z0, lam0, offsets, screen=False)
                    status = str(stats["return_status"])
                    iterations += int(stats["iter_count"])
                    if np.all(np.isfinite(z)) and np.all(np.isfinite(lam)):
                        margin = self._margin(z, offsets)
                    else:
                        reason = "non-finite"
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
        along ``reference``, with the kept sensitivity columns, on the sensitivity grid
        (CasADi; for figures):
        ``t (N+1,)``, ``x (N+1, n_x)``, ``S (N+1, n_x, m)`` (zero columns when the
        uncertainty has none) and ``radius(G)``, the tube radius of the rows of ``G
        (K, rows, m)`` for the problem's set (eq. 17 for the ellipsoid)."""
        problem, system = self.problem, self.problem.system
        stride, m = problem.sensitivity_stride, problem.columns.size
        N, dt = self.n_steps // stride, stride * problem.dt  # the sensitivity grid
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
