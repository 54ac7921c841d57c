r"""The third-order term of the tubes, for closed loops where order 2 is not enough.

The second-order tube (docs/second_order.md) neglects the remainder of the Taylor
expansion of the deviation :math:`y(\gamma_n + \delta) - y(\gamma_n)` of a tubed row,
whose leading part is

.. math::  \tfrac16\, T[\delta, \delta, \delta] = \tfrac16 \sum_j \delta_j\,
           \delta^T T_j\, \delta, \qquad T_j = \partial H/\partial\gamma_j ,

:math:`H` the row's second-order sensitivity. With :math:`\delta = D\sigma` (σ in the
unit ball of the set's norm, :math:`D` the semi-axes) and the halved differences of
the exact second-order sensitivities along each tracked column,

.. math::  B_j = \tfrac12\big(H(\gamma_n + a_j e_j) - H(\gamma_n - a_j e_j)\big)
           = a_j T_j + O(a_j^3),

:math:`\delta_j\,\delta^T T_j\,\delta = \sigma_j\,\delta^T B_j\,\delta` up to that order,
so that

.. math::  \tfrac16 |T[\delta,\delta,\delta]| \le \tfrac16 \sum_j |\sigma_j|\,K_j
           \le \tfrac16\, \|K\|_*, \qquad K_j = \max_{\delta} |\delta^T B_j \delta|,

:math:`K_j` twice the set's own second-order bound of :math:`B_j`
(:meth:`~sensitube.core.sets.UncertaintySet.second_order_radius`) and
:math:`\|\cdot\|_*` the dual norm of the set's (its support function in σ: 2-norm for
the ellipsoid, 1-norm for the box, the blocks' for a product). The sets are symmetric
in each coordinate, so the support of :math:`K \ge 0` bounds :math:`\sum_j |\sigma_j| K_j`.

The differences need :math:`2m` propagations of order 2 at the points
:math:`\gamma_n \pm a_j e_j` (plant perturbed, controller at the nominal, as in the
validation runs), one column at a time so that memory stays that of one order-2
trajectory. What is still neglected is the fourth-order remainder.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._engine.pairs import pair_layout
from .adversarial import controller_held_system
from .system import ClosedLoopSystem
from .trajectory import Trajectory, output_sensitivity
from .uncertainty import Uncertainty, uncertainty_for

__all__ = ["third_order_radius", "third_order_terms"]

#: What a third-order term is of: the state's rows, the inputs', or an output's.
ROWS = ("state", "input")


def _rows_hessian(trajectory: Trajectory, rows, n_p: int) -> np.ndarray:
    """The second-order sensitivities ``(N+1, rows, m, m)`` of ``rows`` (:data:`ROWS`, a
    pair ``("state", selection)`` of state rows, or an output ``(q, p) -> y`` of the
    plant's ``n_p`` parameters) on a run of the controller-held loop."""
    if isinstance(rows, tuple):
        return trajectory.state_hessian[:, rows[1]]
    if rows == "state":
        return trajectory.state_hessian
    if rows == "input":
        return trajectory.input_hessian
    return output_sensitivity(trajectory, lambda q, p: rows(q, p[:n_p])).hessian


def _second_order_bound(uncertainty: Uncertainty, H: np.ndarray, packed: np.ndarray,
                        columns: np.ndarray) -> np.ndarray:
    """The set's bound on ½|δᵀHδ| per row: from the upper triangles ``packed`` of ``H``
    through :meth:`Uncertainty._packed_second_order_radius` (ρ in C, from above) when
    the set takes all of ``columns``, else from ``H`` itself."""
    if uncertainty._second_order_set(columns)[1] is None:
        return uncertainty._packed_second_order_radius(packed, columns, packed.shape[-2])
    return uncertainty._second_order_radius(H, columns, None)


def third_order_radius(system: ClosedLoopSystem, uncertainty: Uncertainty, q0, p, reference,
                       dt: float, n_steps: int, *, rows: str | Callable = "state",
                       xi0=None) -> np.ndarray:
    r"""Bound on the third-order term of the tubes of ``rows`` (module docstring),
    ``(N+1, n_rows)``: add it to the second-order tube
    (``uncertainty.state_tubes(trajectory, order=2)``, ``input_tubes`` or
    ``output_tubes``) of the same run.

    Parameters
    ----------
    system, q0, p, reference, dt, n_steps, xi0
        The closed loop and its nominal run, as for
        :meth:`~sensitube.ClosedLoopSystem.propagate`.
    uncertainty : Uncertainty
        Its :attr:`~sensitube.Uncertainty.tube_set` is the set of the tubes; the columns
        with a non-zero bound are the ones differenced.
    rows : ``"state"``, ``"input"`` or callable ``(q, p) -> y``
        The state's rows, the inputs', or an output's (e.g. an arm's tip).
    """
    terms = third_order_terms(system, {0: uncertainty}, q0, p, reference, dt, n_steps,
                              {0: rows}, xi0=xi0)
    return terms[0, 0]


def third_order_terms(system: ClosedLoopSystem, uncertainties: dict, q0, p, reference,
                      dt: float, n_steps: int, rows: dict, *, pairs=None, xi0=None) -> dict:
    """:func:`third_order_radius` of every set of ``uncertainties`` (name -> Uncertainty,
    the same bounds, e.g. the set kinds and the parameters-only part of one preset) for
    every kind of ``rows`` (name -> rows: :data:`ROWS`, ``("state", selection)`` or an
    output), or only the ``pairs`` (set name, rows name) given, from one set of 2m
    order-2 propagations: ``{(set name, rows name): (N+1, n_rows)}``."""
    for name, value in rows.items():
        if not (isinstance(value, tuple) and value[0] == "state" or value in ROWS
                or callable(value)):
            raise ValueError(f"rows[{name!r}] must be one of {ROWS}, ('state', rows) or an "
                             f"output (q, p) -> y, got {value!r}")
    pairs = [(key, name) for key in uncertainties for name in rows] if pairs is None \
        else list(pairs)
    sets = {key: uncertainty_for(value, system) for key, value in uncertainties.items()}
    first = next(iter(sets.values()))
    for key, value in sets.items():
        if not np.array_equal(value.semi_axes, first.semi_axes):
            raise ValueError(f"uncertainties[{key!r}] has other bounds than the first: the "
                             "third-order terms share their differences")
    n_p = system.n_p
    q0 = np.asarray(q0, dtype=float).reshape(system.n_q)
    p = np.asarray(p, dtype=float).reshape(n_p)
    columns_p = np.flatnonzero(first.parameter_bounds > 0)
    columns_q = np.flatnonzero(first.initial_state_bounds > 0)
    columns = np.concatenate([columns_p, n_p + columns_q])
    held = controller_held_system(system)
    stages = system.reference_stages(reference, dt, n_steps)
    semi_axes = first.semi_axes[columns]
    upper = pair_layout(columns.size)
    K = {}  # (set, rows) -> (N+1, n_rows, m)
    for j, (column, a) in enumerate(zip(columns, semi_axes)):
        step = np.zeros(n_p + system.n_q)
        step[column] = a
        ends = [held.propagate(q0 + sign * step[n_p:],
                               np.concatenate([p + sign * step[:n_p], p]), stages, dt, n_steps,
                               xi0=xi0, order=2, parameters=columns_p,
                               initial_states=columns_q) for sign in (1.0, -1.0)]
        differences = {name: 0.5 * (_rows_hessian(ends[0], kind, n_p)
                                    - _rows_hessian(ends[1], kind, n_p))
                       for name, kind in rows.items() if any(n == name for _, n in pairs)}
        packed = {name: np.ascontiguousarray(value[..., upper[0], upper[1]])
                  for name, value in differences.items()}
        for key, name in pairs:
            if column >= n_p and not sets[key].include_initial_state:
                continue  # a set of the parameters alone: its support leaves the column out
            bound = 2.0 * _second_order_bound(sets[key], differences[name], packed[name],
                                              columns)
            K.setdefault((key, name), np.zeros(bound.shape + (columns.size,)))[..., j] = bound
    terms = {}
    nominal = None
    for key, name in pairs:
        uncertainty, kind = sets[key], rows[name]
        if (key, name) not in K:  # nothing is uncertain: no term
            if nominal is None:
                nominal = system.propagate(q0, p, stages, dt, n_steps, xi0=xi0)
            if isinstance(kind, tuple):
                shape = nominal.q[:, kind[1]].shape
            elif kind in ROWS:
                shape = {"state": nominal.q.shape, "input": nominal.u.shape}[kind]
            else:
                shape = output_sensitivity(nominal, kind).y.shape
            terms[key, name] = np.zeros(shape)
            continue
        # The support of K in σ: a row G over the tube set's γ with D G^T = K.
        size = uncertainty.tube_set.semi_axes.size
        kept = columns < size
        G = np.zeros(K[key, name].shape[:-1] + (size,))
        G[..., columns[kept]] = K[key, name][..., kept] / semi_axes[kept]
        terms[key, name] = uncertainty.tube_set.radius(G) / 6.0
    return terms
