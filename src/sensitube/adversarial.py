r"""The nonlinear worst case over an uncertainty set: how far the real closed loop goes.

The tubes are first order: along a direction :math:`n` at time :math:`t_k` the radius
is the support function of the set mapped by :math:`\Gamma(t_k)` (eq. 17 for the
ellipsoid), attained by the *linear* worst case :math:`\Delta\gamma^*`. The nonlinear
closed loop can go further. :func:`nonlinear_worst_case` searches for

.. math::  \max_{\Delta\gamma \in \mathcal S}\; n^T\big(q(t_k; \gamma_n + \Delta\gamma) - q(t_k; \gamma_n)\big)

with the plant at :math:`p_n + \Delta p`, the initial state at :math:`q_{0,n} + \Delta q_0`
and the controller at the nominal :math:`p_n` (as in the validation runs), by projected
gradient ascent started at the linear worst case.

* **Coordinates.** The ascent runs in the normalised coordinates
  :math:`\sigma = D^{-1}\Delta\gamma` (:math:`D = \mathrm{diag}` of the semi-axes), where
  every set is the unit ball of its norm (:mod:`sensitube.sets`). There the Euclidean
  projection is exact and cheap: radial scaling for the ellipsoid (the unit
  :math:`\ell_2` ball), clipping for the box, nested bisections for the superquadric.
  In :math:`\Delta\gamma` this is projected gradient ascent in the metric
  :math:`D^{-2}` (steps :math:`D^2\nabla`), which also makes it invariant to the units
  of each quantity.
* **Gradients.** :meth:`~sensitube.ClosedLoopSystem.propagate` differentiates a closed
  loop whose controller shares the plant's parameters (:math:`p_n = p`), which is the
  right linearisation only at the nominal. Away from it the controller must stay at
  :math:`p_n`, so the gradient of :math:`n^T q(t_k)` comes from CasADi's reverse mode
  through :meth:`~sensitube.ClosedLoopSystem.simulation_function`, the same RK4 map
  that ``simulate`` evaluates (one forward and one backward sweep per evaluation,
  whatever the number of uncertain quantities). At :math:`\Delta\gamma = 0` it equals
  :math:`\Gamma(t_k)^T n` from ``propagate``.
* **Steps.** Each search keeps its own step length :math:`s`: the trial
  :math:`P(\sigma + s\, g)` is accepted when it satisfies the Armijo condition
  :math:`f(\sigma^+) \ge f(\sigma) + 10^{-4} g^T(\sigma^+ - \sigma)` (then :math:`s`
  doubles), else :math:`s` shrinks fourfold. Accepted steps only increase the
  deviation, so the result is never below the linear worst case's actual deviation.
  A search stops at a fixed point of the projected step, when an accepted step gains
  less than ``tolerance`` times the tube radius, or after ``max_iterations``. All
  searches advance together, one batched evaluation per iteration.

It is a local search: it finds the largest deviation reachable uphill from the linear
worst case, a lower bound on the true maximum (which the first-order tube is meant to
bound). ``inflation_factor`` is the factor by which the tube would have to grow to
contain every point found.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ._validation import as_count, as_finite_array, as_positive_float, as_vector
from .system import ClosedLoopSystem
from .trajectory import Trajectory
from .tubes import Uncertainty

__all__ = ["NonlinearWorstCase", "nonlinear_worst_case", "grid_steps"]

_ARMIJO = 1e-4


def grid_steps(times, dt: float, n_steps: int) -> np.ndarray:
    """Times (s) rounded to the grid steps ``1..n_steps``, sorted and unique."""
    times = as_finite_array("times", times).reshape(-1)
    if times.size == 0:
        raise ValueError("times must hold at least one time (s)")
    return np.unique(np.clip(np.rint(times / dt).astype(int), 1, n_steps))


@dataclass(frozen=True)
class NonlinearWorstCase:
    r"""The nonlinear worst cases at ``K`` times along ``D`` directions.

    Attributes
    ----------
    times : (K,) grid times (s); ``steps (K,)`` their grid indices.
    directions : (D, n_q) the state-space directions :math:`n`.
    radius : (K, D) the tube of the ``uncertainty`` along each direction (its
        ``state_tubes``): the first-order prediction.
    linear_deviation : (K, D) the actual :math:`n^T \Delta q(t_k)` under the linear
        worst case (the start of each search).
    deviation : (K, D) the largest :math:`n^T \Delta q(t_k)` found.
    delta : (K, D, n_p + n_q) the perturbation :math:`(\Delta p, \Delta q_0)` attaining it.
    iterations : (K, D) accepted ascent steps per search.
    evaluations : total closed-loop evaluations (one forward simulation and one
        reverse sweep each, value and gradient together).
    seconds : wall-clock time of the whole search, nominal propagation included.
    """

    times: np.ndarray
    steps: np.ndarray
    directions: np.ndarray
    radius: np.ndarray
    linear_deviation: np.ndarray
    deviation: np.ndarray
    delta: np.ndarray
    iterations: np.ndarray
    evaluations: int
    seconds: float

    def ratios(self, radius=None) -> np.ndarray:
        """``deviation / radius (K, D)`` (``radius`` defaults to this tube's); NaN where
        the radius is 0 and nothing deviates, ``inf`` where only the radius is 0."""
        radius = self.radius if radius is None else np.asarray(radius, dtype=float)
        if radius.shape != self.deviation.shape:
            raise ValueError(f"radius must have shape {self.deviation.shape}, got {radius.shape}")
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where((radius == 0) & (np.abs(self.deviation) <= 1e-12), np.nan,
                            self.deviation / radius)

    @property
    def nonlinear_worst_ratio(self) -> float:
        """The largest real deviation over the tube, at every time and direction checked."""
        return float(np.nanmax(self.ratios()))

    @property
    def linear_worst_ratio(self) -> float:
        """The same for the linear worst cases alone (``worst_ratio`` of the validation)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where((self.radius == 0) & (np.abs(self.linear_deviation) <= 1e-12),
                             np.nan, self.linear_deviation / self.radius)
        return float(np.nanmax(ratio))

    @property
    def inflation_factor(self) -> float:
        """The factor (>= 1) the tube needs to contain every point found."""
        return max(1.0, self.nonlinear_worst_ratio)

    def summary(self) -> dict:
        """JSON-ready numbers: ratios, inflation factor and cost."""
        return {
            "nonlinear_worst_ratio": self.nonlinear_worst_ratio,
            "linear_worst_ratio": self.linear_worst_ratio,
            "inflation_factor": self.inflation_factor,
            "nonlinear_worst_ratio_per_time": [float(r) for r in np.nanmax(self.ratios(), axis=1)],
            "times_s": [float(t) for t in self.times],
            "evaluations": int(self.evaluations),
            "seconds": float(self.seconds),
        }


class _DeviationObjective:
    r"""``f(Δγ) = Σ_i w_i^T x(t_{i+1})`` and its gradient in :math:`(\Delta p, \Delta q_0)`,
    for a batch: plant at ``p + Δp``, initial state ``(q0 + Δq0, 0)``, controller at ``p``.

    ``w (n_x, N)`` selects :math:`n` at the column of :math:`t_k` (a column per step).
    """

    def __init__(self, system: ClosedLoopSystem, q0, p, stages: np.ndarray, dt: float):
        self.system, self.q0, self.p, self.dt = system, q0, p, dt
        self.stages = ca.DM(stages.T)
        n_steps = stages.shape[0]
        x0 = ca.MX.sym("x0", system.n_x)
        RR = ca.MX.sym("RR", 3 * system.n_r, n_steps)
        plant, controller = ca.MX.sym("p", system.n_p), ca.MX.sym("p_n", system.n_p)
        step, weights = ca.MX.sym("dt"), ca.MX.sym("w", system.n_x, n_steps)
        X = system.simulation_function(n_steps)(x0, RR, plant, controller, step)
        value = ca.sum1(ca.sum2(weights * X))
        gradient = ca.vertcat(ca.gradient(value, plant), ca.gradient(value, x0)[: system.n_q])
        self.function = ca.Function("deviation_objective", [x0, RR, plant, controller, step,
                                                            weights], [value, gradient])
        self._mapped = {}

    def __call__(self, delta: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``delta (B, n_p + n_q)``, ``weights (B, n_x, N)`` -> values ``(B,)``, gradients ``(B, m)``."""
        system, batch = self.system, delta.shape[0]
        if batch not in self._mapped:
            self._mapped[batch] = self.function.map(batch, "thread", os.cpu_count() or 1)
        x0 = np.zeros((batch, system.n_x))
        x0[:, : system.n_q] = self.q0 + delta[:, system.n_p :]
        plant = self.p + delta[:, : system.n_p]
        W = np.concatenate(list(weights), axis=1)  # (n_x, B N)
        value, gradient = self._mapped[batch](x0.T, self.stages, plant.T, self.p, self.dt, W)
        return np.array(value).reshape(-1), np.array(gradient).T


def _directions(directions, axes, n_q: int) -> np.ndarray:
    if directions is not None:
        if axes is not None:
            raise ValueError("give directions or axes, not both")
        directions = as_finite_array("directions", directions)
        if directions.ndim != 2 or directions.shape[1] != n_q or directions.shape[0] == 0:
            raise ValueError(f"directions must have shape (D, {n_q}), got {directions.shape}")
        if np.any(np.linalg.norm(directions, axis=1) == 0):
            raise ValueError("directions must be non-zero")
        return directions
    indices = np.arange(n_q)[axes if axes is not None else slice(None)].reshape(-1)
    if indices.size == 0:
        raise ValueError(f"axes selects no state component of {n_q}")
    rows = []
    for index in indices:
        for sign in (1.0, -1.0):
            row = np.zeros(n_q)
            row[index] = sign
            rows.append(row)
    return np.array(rows)


def nonlinear_worst_case(
    system: ClosedLoopSystem,
    q0,
    p,
    reference,
    uncertainty: Uncertainty,
    *,
    dt: float,
    n_steps: int,
    times,
    axes=None,
    directions=None,
    nominal: Trajectory | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-4,
) -> NonlinearWorstCase:
    r"""Maximise the real deviation :math:`n^T \Delta q(t_k)` over ``uncertainty``'s set.

    Parameters
    ----------
    system, q0, p, reference, dt, n_steps
        The closed loop and its nominal run, as for
        :meth:`~sensitube.ClosedLoopSystem.propagate`.
    uncertainty : Uncertainty
        The search covers :attr:`~sensitube.Uncertainty.uncertainty_set` (the full
        :math:`(\Delta p, \Delta q_0)`); ``radius`` is its
        :meth:`~sensitube.Uncertainty.state_tubes` along each direction.
    times : array (K,)
        Times (s), rounded to the grid (:func:`grid_steps`).
    axes : slice, int or indices, optional
        State components: each gives the directions :math:`+e_i` and :math:`-e_i`, in
        that order (``None``: all of ``q``). Or give ``directions (D, n_q)`` instead.
    nominal : Trajectory, optional
        ``system.propagate(q0, p, reference, dt, n_steps)`` if already computed.
    max_iterations : int
        Ascent iterations per search (each one batched evaluation of all searches).
    tolerance : float
        A search stops when an accepted step gains less than ``tolerance`` times its
        tube radius, or when the projected step moves σ by less than ``tolerance / 100``
        (in every component).

    Returns
    -------
    NonlinearWorstCase
        Its ``nonlinear_worst_ratio``, ``inflation_factor`` and ``summary()`` are what
        a study reports.

    Examples
    --------
    >>> result = nonlinear_worst_case(system, q0, p, reference, uncertainty, dt=0.01,
    ...                               n_steps=300, times=[1.0, 2.0], axes=slice(0, 3))
    """
    start = time.perf_counter()
    if not isinstance(system, ClosedLoopSystem):
        raise TypeError(f"system must be a ClosedLoopSystem, got {type(system).__name__}")
    if not isinstance(uncertainty, Uncertainty):
        raise TypeError(f"uncertainty must be an Uncertainty, got {type(uncertainty).__name__}")
    if (uncertainty.n_p, uncertainty.n_q) != (system.n_p, system.n_q):
        raise ValueError(f"uncertainty has {uncertainty.n_p} parameter and {uncertainty.n_q} "
                         f"initial-state bounds, the system n_p = {system.n_p}, n_q = {system.n_q}")
    dt = as_positive_float("dt", dt)
    n_steps = as_count("n_steps", n_steps)
    q0, p = as_vector("q0", q0, system.n_q), as_vector("p", p, system.n_p)
    max_iterations = as_count("max_iterations", max_iterations, minimum=0)
    tolerance = as_positive_float("tolerance", tolerance)
    steps = grid_steps(times, dt, n_steps)
    directions = _directions(directions, axes, system.n_q)
    if nominal is None:
        nominal = system.propagate(q0, p, reference, dt, n_steps)
    elif not isinstance(nominal, Trajectory) or nominal.n_steps != n_steps:
        raise ValueError(f"nominal must be the propagated Trajectory of {n_steps} steps")

    the_set = uncertainty.uncertainty_set
    semi_axes = the_set.semi_axes
    radius = uncertainty.state_tubes(nominal, directions)[steps]  # (K, D)
    cases = [(i, j) for i in range(steps.size) for j in range(directions.shape[0])]
    starts = np.array([np.concatenate(uncertainty.worst_case(nominal, steps[i], directions[j]))
                       for i, j in cases])
    centre = np.array([directions[j] @ nominal.q[steps[i]] for i, j in cases])
    scale = np.array([radius[i, j] for i, j in cases])
    horizon = int(steps.max())
    weights = np.zeros((len(cases), system.n_x, horizon))
    for b, (i, j) in enumerate(cases):
        weights[b, : system.n_q, steps[i] - 1] = directions[j]

    stages = system.reference_stages(reference, dt, n_steps)[:horizon]
    objective = _DeviationObjective(system, q0, p, stages, dt)
    sigma = the_set.normalised(starts)
    value, gradient = objective(starts, weights)
    evaluations = len(cases)
    linear = value - centre
    gradient_sigma = gradient * semi_axes
    length = 0.5 / np.maximum(np.linalg.norm(gradient_sigma, axis=1), 1e-300)
    active = np.ones(len(cases), dtype=bool)
    accepted = np.zeros(len(cases), dtype=int)
    for _ in range(max_iterations):
        index = np.flatnonzero(active)
        trial = the_set.project_normalised(sigma[index] + length[index, None] * gradient_sigma[index])
        moving = np.abs(trial - sigma[index]).max(axis=1) > 1e-2 * tolerance
        active[index[~moving]] = False  # a fixed point of the projected step
        index, trial = index[moving], trial[moving]
        if index.size == 0:
            break
        new_value, new_gradient = objective(trial * semi_axes, weights[index])
        evaluations += index.size
        gain = new_value - value[index]
        good = gain >= _ARMIJO * np.einsum("bm,bm->b", gradient_sigma[index], trial - sigma[index])
        good &= np.isfinite(new_value) & np.all(np.isfinite(new_gradient), axis=1)
        take = index[good]
        sigma[take], value[take] = trial[good], new_value[good]
        gradient_sigma[take] = new_gradient[good] * semi_axes
        accepted[take] += 1
        length[take] *= 2.0
        length[index[~good]] *= 0.25
        converged = good & (gain <= tolerance * scale[index])
        active[index[converged]] = False
    shape = (steps.size, directions.shape[0])
    return NonlinearWorstCase(
        times=steps * dt, steps=steps, directions=directions, radius=radius,
        linear_deviation=linear.reshape(shape), deviation=(value - centre).reshape(shape),
        delta=(sigma * semi_axes).reshape(*shape, -1), iterations=accepted.reshape(shape),
        evaluations=evaluations, seconds=time.perf_counter() - start)
