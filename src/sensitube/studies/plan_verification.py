r"""How the sphere plan study (:func:`sensitube.studies.plan.plan_robot`) checks a plan:
on its own grid, on a second (fine) time grid, and on the robot's truth model.

Each check reports the plan's closest approach with its tube (:func:`closest_approach`)
and counts the perturbed runs that violate (:func:`run_counts`): a run violates when a
body point ever comes closer to the obstacle's centre than :math:`r_{obs} + r_{body}`.

**The fine grid** (``verification_dt``). The constraints of problem (25) hold at the
nodes :math:`t_k = k\,dt` of the plan's grid only, and the perturbed runs are sampled
there too: between two nodes a body point may pass closer to the sphere than at either.
:func:`fine_grid_check` propagates the plan's nominal closed loop with its tubes (eq. 17,
without the smoothing epsilon) on steps of ``verification_dt`` and flies the same
perturbed runs on that grid, so a violation between the nodes shows.

**The truth runs.** :func:`truth_perturbations` gives the same draws (parameters and
initial states) to the robot's truth model (:class:`~sensitube.robots.base.TruthPlant`,
:func:`sensitube.robots.truths.truth_model`): the simulated "real" robot with the effects
its model lacks (the quadrotor's motor lag, drag and a constant wrench, an arm's friction
and joint effects), in closed loop with the robot's nominal controller. The tubes do not
bound those effects: the truth's violations say how the plan fares on a robot that is
not its model. The truth runs are flown on the fine grid when there is one (a truth's
motor lag needs a step of about 0.02 s or less), else on the plan's grid.
"""

from __future__ import annotations

import numpy as np

from ..core.campaign import Perturbations, simulate_batches
from ..core.trajectory import Trajectory, output_sensitivity
from .plan_problem import body_distances

__all__ = ["closest_approach", "fine_grid_check", "flown_clearance", "run_counts",
           "truth_perturbations"]


def closest_approach(distances: np.ndarray, tubes: np.ndarray, t: np.ndarray,
                     safe_distance: float) -> dict:
    """The nominal body-point distances ``(N+1, k)`` and their tubes on the grid ``t``:
    the clearance :math:`d - (r_{obs} + r_{body})` at the closest approach, the tube
    there, when and for which point, the smallest margin (clearance less the tube) and
    the largest tube."""
    clearance = distances - safe_distance
    k, i = np.unravel_index(np.argmin(clearance), clearance.shape)
    return {"clearance_m": float(clearance[k, i]),
            "tube_radius_at_closest_m": float(tubes[k, i]),
            "closest_time_s": float(t[k]), "closest_point": int(i),
            "min_margin_m": float((clearance - tubes).min()),
            "max_distance_tube_m": float(tubes.max())}


def run_counts(closest: np.ndarray) -> dict:
    """``samples``, ``violations`` (runs whose clearance is ever below 0) and the smallest
    clearance of runs whose clearance at each grid time is ``closest (B, N+1)``."""
    clearance = closest.min(axis=1)
    return {"samples": int(clearance.size), "violations": int(np.sum(clearance < 0.0)),
            "min_clearance_m": float(clearance.min())}


def flown_clearance(robot, q: np.ndarray, p: np.ndarray, centre: np.ndarray,
                    safe_distance: float) -> np.ndarray:
    """The clearance ``(B, N+1)`` of the closest body point along runs of robot states
    ``q (B, N+1, n_q)``, each with its own parameters ``p (B, n_p)`` (the body points of
    the perturbed geometry)."""
    runs = Trajectory(t=np.arange(q.shape[1], dtype=float), q=q, xi=None, u=None, p=p,
                      p_controller=p)
    distances = output_sensitivity(runs, body_distances(robot, centre)).y
    return (distances - safe_distance).min(axis=2)


def truth_perturbations(truth, robot, runs: Perturbations) -> Perturbations:
    """The perturbed runs ``runs`` of the robot's closed loop as runs of ``truth``'s: its
    initial states from the robot's (:meth:`TruthPlant.initial_state`), the same plant
    parameters, and the nominal ones for the controller (as in ``runs``)."""
    return Perturbations(truth.initial_state(robot, runs.q0), runs.p, runs.p_controller)


def fine_grid_check(planner, reference, system, runs: Perturbations, robot,
                    centre: np.ndarray, safe_distance: float, *, scheduler=None,
                    batch_size: int = 250) -> dict:
    """A plan on the grid of ``planner`` (the sphere problem built on the fine step,
    :func:`~sensitube.studies.plan_problem.trajectory_problem` with ``dt``): the step
    ``dt_s``, the closest approach of its nominal closed loop with the exact tubes
    (:func:`closest_approach`) and the counts of ``runs`` flown on that grid (``mc``)."""
    evaluation = planner.evaluate(reference)
    q, _ = simulate_batches(system, runs, reference, planner.dt, planner.n_steps,
                            scheduler=scheduler, batch_size=batch_size)
    closest = flown_clearance(robot, q, runs.p, centre, safe_distance)
    return {"dt_s": float(planner.dt),
            **closest_approach(evaluation["outputs"][0], evaluation["output_tubes"][0],
                               evaluation["trajectory"].t, safe_distance),
            "mc": run_counts(closest)}
