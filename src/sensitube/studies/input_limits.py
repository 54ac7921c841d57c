r"""Nominal inputs and input tubes against the actuator limits :math:`[\underline u, \overline u]`.

A reference is flyable only if the nominal closed loop keeps every input inside the
limits over the whole flight (the constraints of eq. 25 without tubes); the robust
reading adds the input tube :math:`\alpha_u` of :math:`[\Theta\ \Phi]` (eq. 17):
:math:`\max_t u_i + \alpha_{u_i} \le \overline u` and
:math:`\min_t u_i - \alpha_{u_i} \ge \underline u`.

:func:`input_limit_report` gives the figures every study writes to ``summary.json``
and prints one warning line when the nominal inputs leave the limits (the run goes on).
"""

from __future__ import annotations

import sys

import numpy as np

__all__ = ["input_limit_report"]


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def input_limit_report(name: str, t, u, lower, upper, tube=None, *, warn=_warn,
                       unit: str = "rad^2/s^2") -> dict:
    """Compare the nominal inputs ``u (N+1, n_u)`` on the grid ``t`` with the limits.

    Returns ``nominal_input_min`` and ``nominal_input_max`` (over time and inputs),
    ``nominal_inputs_within_limits``, and with ``tube (N+1, n_u)`` also
    ``input_plus_tube_max`` (:math:`\\max u + \\alpha_u`) and ``input_minus_tube_min``
    (:math:`\\min u - \\alpha_u`) and ``input_tubes_within_limits``. ``lower`` and
    ``upper`` are scalars or ``(n_u,)``. When the nominal inputs leave the limits,
    ``warn`` gets one line naming ``name``, the input (1-based, a propeller for the
    Tilthex), the first time and the value.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or u.shape[0] != t.size:
        raise ValueError(f"u must have shape (len(t), n_u) = ({t.size}, n_u), got {u.shape}")
    lower = np.broadcast_to(np.asarray(lower, dtype=float), u.shape[1:])
    upper = np.broadcast_to(np.asarray(upper, dtype=float), u.shape[1:])
    outside = (u < lower) | (u > upper)
    report = {
        "nominal_input_min": float(u.min()),
        "nominal_input_max": float(u.max()),
        "nominal_inputs_within_limits": not bool(outside.any()),
    }
    if outside.any():
        step, column = np.argwhere(outside)[0]
        value = u[step, column]
        bound = lower[column] if value < lower[column] else upper[column]
        side = "below" if value < lower[column] else "above"
        warn(f"{name}: nominal input {column + 1} is {value:.4g} {unit} at t = {t[step]:.3f} s, "
             f"{side} its limit {bound:.4g} (limits [{lower.min():.4g}, {upper.max():.4g}]); "
             "the reference is not flyable")
    if tube is not None:
        tube = np.asarray(tube, dtype=float)
        if tube.shape != u.shape:
            raise ValueError(f"tube must have the shape of u {u.shape}, got {tube.shape}")
        report["input_plus_tube_max"] = float((u + tube).max())
        report["input_minus_tube_min"] = float((u - tube).min())
        report["input_tubes_within_limits"] = bool(np.all(u + tube <= upper)
                                                   and np.all(u - tube >= lower))
    return report
