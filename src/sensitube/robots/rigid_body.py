r"""The state layout shared by the flying robots (the Tilthex and the quadrotor).

``q = (p, vec(R), \dot p, \omega)``: the position of the body frame's origin (world,
``q[0:3]``), the rotation body -> world stored column-major (``q[3:12]``), the world
velocity (``q[12:15]``) and the body angular velocity (``q[15:18]``), 18 entries.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["N_STATES", "as_column", "split_state"]

#: Entries of the state ``(p, vec(R), v, omega)``.
N_STATES = 18


def as_column(value, rows: int, name: str):
    """A CasADi column of ``rows`` entries (numbers become ``DM``); a TypeError or
    ValueError naming ``name`` otherwise."""
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        try:
            value = ca.DM(np.asarray(value, dtype=float).reshape(-1))
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name} must be numeric or CasADi, got {type(value).__name__}") \
                from error
    if value.numel() != rows:
        raise ValueError(f"{name} must have {rows} entries, got shape {value.shape}")
    return ca.reshape(value, rows, 1)


def split_state(q):
    """``(p, R (3x3), v, omega)`` of a state ``q`` (18 entries, CasADi or numbers)."""
    q = as_column(q, N_STATES, "q")
    return q[0:3], ca.reshape(q[3:12], 3, 3), q[12:15], q[15:18]
