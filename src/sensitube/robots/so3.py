r"""Rotation helpers for rigid-body robots whose state stores :math:`\mathrm{vec}(R)`.

:func:`skew` is :math:`[v]_\times` (:math:`[v]_\times w = v \times w`), :func:`vee` its
inverse on skew-symmetric matrices, and :func:`gram_defect` is :math:`R^T R - I`, the
off-manifold part that the robots' attitude kinematics damp
(:math:`\dot R = R[\omega]_\times - \tfrac{k_R}{2} R (R^T R - I)`).
"""

from __future__ import annotations

import casadi as ca

__all__ = ["skew", "vee", "gram_defect"]


def skew(v):
    """:math:`[v]_\\times`, the 3x3 CasADi matrix with :math:`[v]_\\times w = v \\times w`."""
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def vee(S):
    """The vector of a skew-symmetric 3x3 matrix (the inverse of :func:`skew`)."""
    return ca.vertcat(S[2, 1], S[0, 2], S[1, 0])


def gram_defect(R):
    """:math:`R^T R - I` with its six distinct entries computed once."""
    entries = {}
    for i in range(3):
        for j in range(i, 3):
            entries[i, j] = entries[j, i] = ca.dot(R[:, i], R[:, j]) - (1.0 if i == j else 0.0)
    return ca.vertcat(*(ca.horzcat(*(entries[i, j] for j in range(3))) for i in range(3)))
