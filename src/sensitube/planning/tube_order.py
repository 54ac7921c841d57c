r"""Second-order tubes in the robust plan: a fixed point on the constraint offsets.

The constraint
--------------
With ``RobustTrajectoryProblem(..., tube_order=2)`` each constraint row is tightened by
the order-2 tube of :class:`~sensitube.Uncertainty` (``output_tubes`` / ``input_tubes``
with ``order=2``) instead of eq. (17):

.. math::

    s(c) - \alpha^{(2)}(c) \ge 0, \qquad
    \alpha^{(2)}(t_k) = \alpha^{(1)}(t_k) + \beta(t_k), \qquad
    \beta(t_k) = \max_{\Delta\gamma \in \mathcal S} \tfrac12
    \bigl|\Delta\gamma^T H(t_k)\, \Delta\gamma\bigr|,

with :math:`s` the row's slack without tube, :math:`\alpha^{(1)}` the set's first-order
radius and :math:`H = \partial^2 y/\partial\gamma^2` the second-order sensitivity of the
row's signal (output or input), exact for the RK4 scheme
(:meth:`~sensitube.ClosedLoopSystem.propagate` with ``order=2``, over the columns of γ
with a non-zero bound only).

Order 3
-------
``tube_order=3`` adds to each output row's order-2 tube the bound on its third-order
term, :func:`~sensitube.core.third_order.third_order_terms` (docs/second_order.md, "What
is still neglected"), for closed loops whose nonlinear worst case exceeds the order-2
tube (``sensitube validate --adversarial`` tells). The input rows keep their order-2
tubes, as in ``validate --tube-order 3``. It costs 2m order-2 propagations per
evaluation, so per round of the fixed point below, which is the same for both orders.

The fixed point
---------------
The NLP keeps its first-order radii :math:`\hat\alpha(c)` (the compiled or CasADi
graphs, differentiated exactly) and takes everything else as the constant offsets
:math:`\delta` it already has as parameters (the fine-grid repair of
:mod:`sensitube.planning.problem`):

.. math::

    s(c) - \hat\alpha(c) - \delta \ge 0, \qquad
    T(c) = \Bigl(\sqrt{\alpha^{(2)}(c)^2 + \varepsilon^2} - \hat\alpha(c)\Bigr)_+ ,

:math:`T(c)` the shortfall of the NLP's radius against the order-2 tube of the full
propagation on the grid, with the NLP's smoothing :math:`\varepsilon` (it holds
:math:`\beta`, and also the interpolation error of ``sensitivity_stride > 1`` and a
bounded signal's radius). :meth:`RobustTrajectoryProblem.solve` iterates

.. math::

    \delta_0 = T^{(1)}(c_{\text{guess}}), \qquad
    c_j = \arg\min \text{NLP}(\delta_j)\ \text{(warm from } c_{j-1}), \qquad
    \delta_{j+1} = T(c_j),

until the offsets stop moving, :func:`offset_change` :math:`\le` :data:`OFFSET_TOLERANCE`,
or after ``max_repair_rounds`` re-solves (:attr:`Plan.repair_rounds`,
:attr:`Plan.offset_change`, :attr:`Plan.offsets_converged`). :math:`T^{(1)}` is the
shortfall against the first-order tube (the order-1 repair's start), so :math:`c_0` is
the order-1 plan and the offsets then grow by :math:`\beta`.

Why this way:

* **Feasibility is exact at the fixed point.** If :math:`\delta^* = T(c^*)`, the NLP's
  constraint at :math:`c^*` is :math:`s - \sqrt{(\alpha^{(2)})^2 + \varepsilon^2} \ge 0`,
  the order-2 constraint (tightened by at most :math:`\varepsilon`) on every grid time.
  Before it, at the returned :math:`c_j` (solved with :math:`\delta_j`, NLP slack
  :math:`g_j \ge 0`), the order-2 margin is
  :math:`s - \alpha^{(2)} \ge g_j + \delta_j - \delta_{j+1} \ge -|\delta_{j+1} - \delta_j|`:
  the stopping tolerance bounds the violation (a row's margin is at least
  :math:`-` :data:`OFFSET_TOLERANCE` times its largest offset).
* **The gradient of the frozen term is neglected.** Differentiating :math:`\beta` in the
  NLP would propagate the second-order sensitivities (:math:`1 + m` times the states)
  and their tangents in every free coefficient at every iterate, and the set's bound
  on :math:`\tfrac12|\Delta\gamma^T H \Delta\gamma|` is not smooth. The fixed point is a
  KKT point of the NLP with :math:`\delta` frozen, so its optimality misses the
  multipliers times :math:`\partial\beta/\partial c`, a second-order quantity; its
  feasibility does not depend on that gradient.
* **Offsets are replaced, not raised.** The order-1 repair takes
  :math:`\delta \leftarrow \max(\delta, T(c))` (it never loosens a constraint, and its
  shortfall is a small interpolation error); the second-order term is a property of the
  current trajectory, and a running maximum would keep the initial guess's term where
  the solution no longer has it, so order 2 takes :math:`\delta_{j+1} = T(c_j)`.
  The map is contractive in practice: :math:`\beta` moves by a small fraction of what
  the plan moves per round (two re-solves in the tests, the Tilthex's plan and the
  quadrotor's: the change falls from 1 to a few :math:`10^{-3}`, then below the
  tolerance).
* **Starting from below.** A warm re-solve whose constraints were *loosened* by less
  than IPOPT's ``tol`` allows is already optimal and does not move: starting from the
  nominal plan's second-order term (larger than the robust plan's on the Tilthex) the
  plan kept 0.1 mm of slack. From :math:`T^{(1)}` the offsets grow, a tightened
  constraint is infeasible at the start and the re-solve must move; only the last,
  small changes may leave such a slack (positive: the plan is conservative by it).
"""

from __future__ import annotations

import numpy as np

__all__ = ["OFFSET_TOLERANCE", "TUBE_ORDERS", "check_tube_order", "next_offsets",
           "offset_change", "propagation_options"]

#: The tube orders a plan may use.
TUBE_ORDERS = (1, 2, 3)

#: The order-2 fixed point stops when :func:`offset_change` is at most this: each row's
#: offsets moved by at most this fraction of the row's largest offset (or its epsilon),
#: which bounds the order-2 violation by as much (1.3 µm on the Tilthex's distances).
#: The offsets move with the solution, which IPOPT's ``tol`` leaves only so accurate: with
#: ``tol = 1e-3`` the quadrotor's moved by 1e-4 to 4e-4 round after round.
OFFSET_TOLERANCE = 1e-3


def check_tube_order(value) -> int:
    """``value`` as a tube order (1, 2 or 3), else a ``ValueError`` naming ``tube_order``."""
    if isinstance(value, (bool, np.bool_)) or value not in TUBE_ORDERS:
        raise ValueError(f"tube_order must be 1, 2 or 3, got {value!r}")
    return int(value)


def propagation_options(columns: np.ndarray, n_p: int, order: int) -> dict:
    """The keywords of :meth:`~sensitube.ClosedLoopSystem.propagate` for tubes of
    ``order`` over the γ ``columns`` with a non-zero bound: none for order 1 (all
    first-order sensitivities, as before), ``order=2`` with those columns tracked for
    orders 2 and 3 (the others are structural zeros in every tube; the cost grows with
    the pairs of tracked columns)."""
    if order == 1:
        return {}
    return dict(order=2, parameters=columns[columns < n_p],
                initial_states=columns[columns >= n_p] - n_p)


def offset_change(old: np.ndarray, new: np.ndarray, epsilon: np.ndarray) -> float:
    r"""How far the offsets moved, relative: :math:`\max_r \max_k |\delta'_{rk} -
    \delta_{rk}| / \max(\max_k \delta'_{rk}, \max_k \delta_{rk}, \varepsilon_r)` over the
    rows ``r`` of ``(rows, N)`` offsets, ``epsilon (rows, 1)`` each row's smoothing."""
    if old.size == 0:
        return 0.0
    size = np.maximum(np.maximum(old.max(axis=1), new.max(axis=1)), epsilon[:, 0])
    return float((np.abs(new - old).max(axis=1) / size).max())


def next_offsets(order: int, offsets: np.ndarray, shortfall: np.ndarray, short: bool,
                 epsilon: np.ndarray) -> tuple[np.ndarray, bool, float]:
    """One update of the constraint offsets after a solve: ``(offsets', done, change)``.

    ``shortfall`` is :math:`T(c)` at the solution and ``short`` whether a grid slack with
    the full tubes falls below :math:`-\\varepsilon/10`
    (:meth:`RobustTrajectoryProblem._check_grid`). Order 1 (the fine-grid repair):
    ``max(offsets, shortfall)``, done when not ``short``. Orders 2 and 3 (the fixed point
    of the module docstring): ``shortfall``, done when :func:`offset_change` is at most
    :data:`OFFSET_TOLERANCE`."""
    if order == 1:
        raised = np.maximum(offsets, shortfall)
        return raised, not short, offset_change(offsets, raised, epsilon)
    change = offset_change(offsets, shortfall, epsilon)
    return shortfall, change <= OFFSET_TOLERANCE, change
