r"""The adversarial check of a plan: its tightest output constraints at the nonlinear worst case.

The Monte Carlo runs of a plan study sample the uncertainty set; the tubes are meant
to bound its *worst* point, which random samples rarely reach in many dimensions.
:func:`adversarial_check` searches for it at the constraint entries where the plan is
tightest. For an output row :math:`\sigma (y_i(q, p) - b) \ge 0` (:math:`\sigma = +1`
for a lower bound :math:`b`, :math:`-1` for an upper one) of a
:class:`~sensitube.RobustTrajectoryProblem`:

1. the ``count`` rows with the smallest tube-tightened margin (each at the grid time of
   its minimum, ``t_0`` excluded: no plan changes it) are the cases;
2. at its time :math:`t_k` each case maximises the real deviation
   :math:`n^T (q(t_k; \gamma_n + \Delta\gamma) - q(t_k; \gamma_n))` along
   :math:`n = -\sigma\, \partial y_i/\partial q\,(q_k, p_n)`, the state direction that
   lowers the slack fastest, over the full uncertainty set
   (:func:`sensitube.nonlinear_worst_case`: projected gradient ascent from the linear
   worst case, plant at :math:`p_n + \Delta p`, controller at :math:`p_n`);
3. the perturbation found is flown on the nonlinear closed loop and the row's slack
   evaluated along the whole run, with the exact output function (its curvature in
   :math:`q`, which the search's linear direction leaves out, is in this number).

A *violation* is a case whose flown slack falls below 0 at some grid time. The search is
local (a lower bound on the true worst case) and ignores :math:`\partial y/\partial p`
in its direction (the flown slack includes it).
"""

from __future__ import annotations

import numpy as np

from ..core._checks import as_count
from ..core.adversarial import nonlinear_worst_case
from .polynomial import PolynomialReference

__all__ = ["adversarial_check"]


def _output_rows(problem) -> list[tuple[int, int, float, float]]:
    """``(constraint, entry, sign, bound)`` of each output row of ``problem``, in the
    order of its ``row_names`` (lower bounds, then upper ones, per constraint)."""
    rows = []
    for index, constraint in enumerate(problem._outputs):
        bounds = constraint.bounds
        for sign, values in ((1.0, bounds.lower), (-1.0, bounds.upper)):
            rows += [(index, int(i), sign, float(values[i]))
                     for i in np.flatnonzero(np.isfinite(values))]
    return rows


def adversarial_check(problem, reference, *, count: int = 6, evaluation: dict | None = None,
                      max_iterations: int = 20) -> dict:
    """The nonlinear worst cases of ``reference``'s tightest output constraints (see the
    module docstring) for a :class:`~sensitube.RobustTrajectoryProblem` ``problem``.

    ``evaluation`` is ``problem.evaluate(reference)`` if already computed (its margins,
    of the problem's ``tube_order``, pick the cases). Returns ``cases``, ``violations``
    (cases whose flown slack ever falls below 0), ``min_flown_slack`` (the smallest, in
    the rows' units) and, per case, ``row``, ``time_s``, ``margin`` (slack minus tube
    there), ``linear_slack`` (the nominal slack minus the linear worst case's actual
    deviation along ``n``), ``slack_at_time`` and ``min_flown_slack`` of the flown
    worst case, ``tube`` and ``deviation`` (along ``n``: the first-order tube of
    eq. 17 and the largest real deviation found) and the ascent's ``iterations``."""
    count = as_count("count", count)
    if not isinstance(reference, PolynomialReference):
        reference = problem.reference.with_coefficients(problem._coefficient_vector(reference))
    evaluation = problem.evaluate(reference) if evaluation is None else evaluation
    system, uncertainty, N, dt = problem.system, problem.uncertainty, problem.n_steps, problem.dt
    q0, p = problem.q0, problem.p_nominal
    trajectory, rows = evaluation["trajectory"], _output_rows(problem)
    if not rows:
        return {"cases": 0, "violations": 0, "min_flown_slack": None, "at": []}
    margins = evaluation["margins"][1:, : len(rows)]
    steps = 1 + np.argmin(margins, axis=0)
    chosen = np.argsort(margins[steps - 1, np.arange(len(rows))], kind="stable")[:count]
    cases, deltas = [], []
    for r in chosen:
        index, i, sign, bound = rows[r]
        derivatives = problem._outputs[index].derivatives
        k = int(steps[r])
        y, dy_dq, _ = (np.array(v) for v in derivatives(trajectory.q[k], p))
        direction = -sign * dy_dq[i]
        if not np.any(direction):  # the output does not depend on q here
            continue
        search = nonlinear_worst_case(system, q0, p, reference, uncertainty, dt=dt, n_steps=N,
                                      times=[k * dt], directions=direction[None, :],
                                      nominal=trajectory, max_iterations=max_iterations)
        slack = sign * (float(y[i, 0]) - bound)
        cases.append({"row": problem.row_names[r], "time_s": float(trajectory.t[k]),
                      "margin": float(margins[k - 1, r]),
                      "linear_slack": slack - float(search.linear_deviation[0, 0]),
                      "tube": float(search.radius[0, 0]),
                      "deviation": float(search.deviation[0, 0]),
                      "iterations": int(search.iterations[0, 0]),
                      "_case": (index, i, sign, bound, k)})
        deltas.append(search.delta[0, 0])
    if not cases:
        return {"cases": 0, "violations": 0, "min_flown_slack": None, "at": []}
    deltas = np.array(deltas)
    runs = system.simulate(q0 + deltas[:, system.n_p:], p + deltas[:, : system.n_p], reference,
                           dt, N, p_controller=np.broadcast_to(p, (len(cases), system.n_p)))
    for b, case in enumerate(cases):
        index, i, sign, bound, k = case.pop("_case")
        function = problem._outputs[index].derivatives.map(N + 1)
        y = np.array(function(runs.q[b].T, p + deltas[b, : system.n_p])[0])[i]
        flown = sign * (y - bound)
        case["slack_at_time"], case["min_flown_slack"] = float(flown[k]), float(flown.min())
    flown = np.array([case["min_flown_slack"] for case in cases])
    return {"cases": len(cases), "violations": int(np.sum(flown < 0.0)),
            "min_flown_slack": float(flown.min()), "at": cases}
