r"""The robust plan by uncertainty set (issue 12, item 3): ``sensitube plan`` with ``by_set``.

The plan study (:mod:`sensitube.studies.plan`) solves the robust TO with the
ellipsoid's tubes (eq. 17). With the scenario key ``by_set = true`` it also

* solves the same problem with the **superquadric** tube of exponent ``p``
  (:class:`~sensitube.Superquadric`, the :math:`\ell_p` ball with the ellipsoid's
  semi-axes: it contains the ellipsoid, so its tubes are wider). The NLP's radius is
  :func:`sensitube.planning.set_radius.kept_set_radius_casadi` (smooth, within
  :math:`\varepsilon` above the exact one) and the fine-grid repair checks it with the
  set's exact radius (:meth:`Uncertainty.output_tubes`);
* solves it with the **bounded-signal residual tube**: W_residual taken as a signal
  :math:`|w_j(t)| \le b_j` (:class:`~sensitube.BoundedSignal`, ``Uncertainty(signals=...)``)
  instead of a constant, the other quantities in the ellipsoid. The NLP keeps the
  ellipsoid's radius; the signal radius :math:`\sum_j b_j \sum_{s<k}|c_k\Phi(k,s+1)B_{j,s}|`
  enters through the planner's repair offsets (see :mod:`sensitube.planning.problem`,
  "Bounded signals"), and the ellipsoid and superquadric plans are checked against it.

With ``tube_order = 2`` every plan and tube here is of order 2
(:mod:`sensitube.planning.tube_order`), the bounded signal's radius staying first order.

For each it reports ``cost`` (the energy, J), ``clearance_m`` (smallest propeller
clearance of the nominal flight), ``min_margin_m`` (clearance minus that set's tube)
and the Monte Carlo violations of the same perturbations as the ellipsoid plan
(drawn from the scenario's seed in the ellipsoid; the nominal simulator).

The superquadric solve is the study's own problem (:func:`sensitube.studies.plan.trajectory_problem`,
a :class:`~sensitube.RobustTrajectoryProblem`) built on the superquadric uncertainty,
warm-started from the ellipsoid plan: the planner takes any set's radius.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..core.signals import BoundedSignal
from ..core.trajectory import output_sensitivity
from ..core.uncertainty import Uncertainty
from ..planning.tube_order import propagation_options
from ..robots.tilthex import model as tilthex
from .plan import (count_violations, evaluate_plan, perturbed_distances, propeller_distances,
                   trajectory_problem)
from .plan_config import PlanConfig

__all__ = ["SIGNAL_REPAIR_ROUNDS", "residual_signal", "signal_margins", "plans_by_set"]

#: Re-solves the bounded-signal plan may take for its fixed point (the signal radius is
#: not differentiated in the NLP; each round adds its shortfall to the offsets).
SIGNAL_REPAIR_ROUNDS = 8


def residual_signal(uncertainty: Uncertainty) -> Uncertainty | None:
    """``uncertainty`` with W_residual (parameters 22-27 of
    ``tilthex.make_system(residual_wrench=True)``) as a :class:`BoundedSignal` of the
    same bounds; ``None`` when those bounds are all 0."""
    indices = list(range(tilthex.N_PARAMETERS, tilthex.N_PARAMETERS + tilthex.N_RESIDUAL_WRENCH))
    bounds = uncertainty.parameter_bounds[indices]
    if not np.any(bounds > 0):
        return None
    return replace(uncertainty, signals=BoundedSignal(indices, bounds))


def signal_margins(problem, plan, uncertainty: Uncertainty, system, dt: float,
                   tube_order: int = 1) -> dict:
    """A plan's propeller clearances against the tubes of ``uncertainty`` with signals
    (of ``tube_order``): ``min_margin_m`` (clearance minus tube), ``max_distance_tube_m``
    and the input tube's largest value."""
    p = tilthex.nominal_parameters(True)
    n_steps = int(round(problem.duration / dt))
    columns = np.flatnonzero(uncertainty.semi_axes > 0)
    trajectory = system.propagate(problem.initial_state, p, plan.reference, dt, n_steps,
                                  **propagation_options(columns, system.n_p, tube_order))

    def distances(q, _):
        return propeller_distances(q, problem.obstacle)

    output = output_sensitivity(trajectory, distances)
    tubes = uncertainty.output_tubes(output, system=system, trajectory=trajectory,
                                     output_function=distances, order=tube_order)
    inputs = uncertainty.input_tubes(trajectory, system=system, order=tube_order)
    margins = output.y - tubes - problem.safe_distance
    u_min, u_max = tilthex.input_bounds()
    return {"min_margin_m": float(margins.min()), "max_distance_tube_m": float(tubes.max()),
            "max_input_tube": float(inputs.max()),
            "input_tubes_within_limits": bool(np.all(trajectory.u + inputs <= u_max)
                                              and np.all(trajectory.u - inputs >= u_min))}


def _entry(plan, evaluation, violations) -> dict:
    summary = evaluation.summary
    return {"converged": plan.converged, "iterations": plan.iterations,
            "solve_time_s": plan.solve_time_s, "cost": summary["cost"],
            "clearance_m": summary["min_clearance_m"], "min_margin_m": summary["min_margin_m"],
            "max_distance_tube_m": summary["max_distance_tube_m"], "mc": violations}


def plans_by_set(config: PlanConfig, problem, system, uncertainty: Uncertainty, robust, runs, *,
                 p: float = 4.0, options: dict | None = None, scheduler=None) -> dict:
    """``by_set`` of the plan summary (see the module docstring) for the study's
    :class:`~sensitube.studies.plan_config.PlanConfig` (its grids and batch size).

    ``robust`` is the study's ellipsoid plan, ``runs`` its nominal-simulator
    :class:`~sensitube.core.campaign.Perturbations`; ``p`` the superquadric's exponent.
    """
    dt, order = config.verification_dt, config.tube_order

    def monte_carlo(plan, evaluation):
        distances = perturbed_distances(system, runs, plan.reference, problem, dt,
                                        scheduler=scheduler, batch_size=config.batch_size)
        return count_violations(distances, evaluation, problem)

    superquadric = replace(uncertainty, set="superquadric", p=p)
    solver = trajectory_problem(problem, superquadric, system, tube_order=order)
    plans = {"ellipsoid": (robust, uncertainty),
             "superquadric": (solver.solve(robust=True, start=robust, options=options), superquadric)}
    by_set = {}
    for name, (plan, of_set) in plans.items():
        evaluation = evaluate_plan(problem, plan.reference, of_set, dt, system=system,
                                   tube_order=order)
        by_set[name] = _entry(plan, evaluation, monte_carlo(plan, evaluation))
    by_set["superquadric"]["p"] = p
    signal = residual_signal(uncertainty)
    if signal is not None:
        checked = {f"{name}_plan": signal_margins(problem, plan, signal, system, dt, order)
                   for name, (plan, _) in plans.items()}
        planner = trajectory_problem(problem, signal, system, tube_order=order)
        planner.max_repair_rounds = SIGNAL_REPAIR_ROUNDS
        plan = planner.solve(robust=True, start=robust, options=options)
        evaluation = evaluate_plan(problem, plan.reference, signal, dt, system=system,
                                   tube_order=order)
        by_set["bounded_signal_residual"] = {
            "solved": True, "repair_rounds": plan.repair_rounds,
            **_entry(plan, evaluation, monte_carlo(plan, evaluation)), **checked}
    return by_set
