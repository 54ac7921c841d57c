r"""Rest-to-rest polynomial references with free coefficients (paper Sect. VI, problem 25).

Each of the ``n`` coordinates (joint angles, positions, Euler angles, ...) moves from
``start`` to ``goal`` in ``T`` seconds along a polynomial of degree ``order`` that
meets the six boundary conditions of problem (25): value ``start`` and ``goal``, zero
velocity and zero acceleration at ``t = 0`` and ``t = T``. In normalised time
:math:`s = t/T`,

.. math::

    y_i(t) = y_{0,i} + (y_{T,i} - y_{0,i})\, \sigma(s) + \sum_{j=0}^{n_{free}-1} c_{ij}\, b_j(s),

    \sigma(s) = 10 s^3 - 15 s^4 + 6 s^5, \qquad
    b_j(s) = \frac{s^3 (1-s)^3 (2s-1)^j}{\max_{[0,1]} |s^3 (1-s)^3 (2s-1)^j|}.

:math:`\sigma` is the minimum-jerk quintic, so ``c = 0`` is the straight line (in the
coordinates) with the minimum-jerk timing. A polynomial of degree ``order`` vanishes
with its first two derivatives at ``s = 0`` and ``s = 1`` exactly when it is
:math:`s^3 (1-s)^3` times a polynomial of degree ``order - 6``, so the
:math:`b_j`, ``j < n_free <= order - 5 = order + 1 - 6``, are a basis of (a subspace
of) the null space of the boundary conditions: every ``c`` keeps them, and
``n_free = order - 5`` spans all of it. Each :math:`b_j` has peak magnitude 1, so
:math:`c_{ij}` is the peak deviation from the minimum-jerk profile along shape ``j``,
in the coordinate's own unit, whatever ``T`` (well-scaled decision variables).
``b_0`` is symmetric about :math:`s = 1/2` (a bulge), ``b_1`` antisymmetric (an S).
For ``order = 7, n_free = 2`` this is exactly the basis of
:func:`sensitube.robots.tilthex.reference.rest_to_rest`.

Outside ``[0, T]`` the reference holds: ``s`` is clamped to ``[0, 1]``, so the robot is
asked to stay at rest at ``start`` before and at ``goal`` after.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
from numpy.polynomial import polynomial as npoly

from ..core._checks import as_count, as_finite_array, as_positive_float

__all__ = ["PolynomialReference"]

_SIGMA = np.array([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])  # minimum-jerk quintic in s
_BUMP = npoly.polypow([0.0, 1.0, -1.0], 3)             # s^3 (1 - s)^3


def _free_shape(j: int) -> np.ndarray:
    r"""Ascending coefficients in ``s`` of :math:`b_j`, scaled to peak magnitude 1.

    With :math:`u = 2s - 1`, :math:`s(1-s) = (1-u^2)/4`, so
    :math:`|s^3(1-s)^3 u^j| = (1-u^2)^3 |u|^j / 64`, largest at :math:`u^2 = j/(j+6)`.
    """
    shape = npoly.polymul(_BUMP, npoly.polypow([-1.0, 2.0], j))
    u2 = j / (j + 6.0)
    peak = (1.0 - u2) ** 3 * (u2 ** (j / 2.0) if j else 1.0) / 64.0
    return shape / peak


def _is_symbolic(value) -> bool:
    return isinstance(value, (ca.SX, ca.MX))


def _horner(rows, s):
    """``sum_k rows[:, k] s^k`` for CasADi ``rows (n, K)`` and a CasADi scalar ``s``."""
    value = rows[:, rows.shape[1] - 1]
    for k in range(rows.shape[1] - 2, -1, -1):
        value = value * s + rows[:, k]
    return value


class PolynomialReference:
    r"""A rest-to-rest polynomial reference ``r(t) = [positions, velocities, accelerations]``.

    Parameters
    ----------
    start, goal : array (n,)
        Values of the ``n`` coordinates at ``t = 0`` and ``t = duration``.
    duration : float
        ``T > 0`` in seconds.
    order : int
        Degree of the polynomials (>= 5).
    n_free : int
        Free coefficients per coordinate, ``0 <= n_free <= order + 1 - 6`` (the six
        boundary conditions take the rest; see the module docstring for the basis).
    coefficients : array (n, n_free) or CasADi (n, n_free), optional
        The free coefficients :math:`c_{ij}` (default 0: the minimum-jerk straight
        line). A flat array of ``n * n_free`` entries is read row by row
        (coordinate-major: ``c.reshape(n, n_free)``). CasADi symbols give a symbolic
        reference, e.g. to build an optimisation problem over ``c``.
    output : callable ``(pos, vel, acc) -> r``, optional
        Maps the three CasADi ``n``-columns to the controller's reference layout (e.g.
        roll-pitch-yaw to a rotation reference). Without it ``r`` is the ``3n`` column
        ``[pos; vel; acc]``.

    Notes
    -----
    Calling ``ref(t)`` gives a CasADi column (``size`` entries) for a float or CasADi
    ``t``, so a reference passes straight to :meth:`ClosedLoopSystem.propagate`;
    :meth:`sample` evaluates it on an array of times with numpy.
    """

    def __init__(self, start, goal, duration: float, order: int = 7, n_free: int = 2, *,
                 coefficients=None, output: Callable | None = None):
        self.start = as_finite_array("start", start).reshape(-1)
        self.goal = as_finite_array("goal", goal).reshape(-1)
        if self.start.size == 0:
            raise ValueError("start must have at least one coordinate")
        if np.ndim(start) > 1 and max(np.shape(start)) != self.start.size:
            raise ValueError(f"start must be a vector, got shape {np.shape(start)}")
        if self.goal.shape != self.start.shape:
            raise ValueError(f"goal must have the {self.start.size} entries of start, "
                             f"got shape {np.shape(goal)}")
        self.duration = as_positive_float("duration", duration)
        self.order = as_count("order", order, minimum=5)
        self.n_free = as_count("n_free", n_free, minimum=0)
        if self.n_free > self.order + 1 - 6:
            raise ValueError(f"n_free must be <= order + 1 - 6 = {self.order - 5} (six boundary "
                             f"conditions per coordinate), got n_free = {self.n_free}")
        self.coefficients = self._check_coefficients(coefficients)
        if output is not None and not callable(output):
            raise TypeError(f"output must be callable (pos, vel, acc) -> r, "
                            f"got {type(output).__name__}")
        self.output = output
        self._output_function = None if output is None else self._trace_output(output)

    # -------------------------------------------------------------- construction
    @property
    def n(self) -> int:
        """Number of coordinates."""
        return self.start.size

    @property
    def size(self) -> int:
        """Length of ``r(t)``: ``3n``, or the length of ``output``'s result."""
        return 3 * self.n if self._output_function is None else self._output_function.numel_out(0)

    @property
    def is_symbolic(self) -> bool:
        """Whether the free coefficients are CasADi expressions."""
        return _is_symbolic(self.coefficients)

    def _check_coefficients(self, coefficients):
        shape = (self.n, self.n_free)
        if coefficients is None:
            return np.zeros(shape)
        if _is_symbolic(coefficients):
            if coefficients.numel() != self.n * self.n_free:
                raise ValueError(f"coefficients must have shape {shape}, got {coefficients.shape}")
            if coefficients.shape != shape:  # flat: row by row, as for numpy
                coefficients = ca.reshape(coefficients, self.n_free, self.n).T
            return coefficients
        array = as_finite_array("coefficients", coefficients)
        if array.shape != shape and not (array.ndim == 1 and array.size == self.n * self.n_free):
            raise ValueError(f"coefficients must have shape {shape} or ({self.n * self.n_free},), "
                             f"got {array.shape}")
        return array.reshape(shape)

    def _trace_output(self, output) -> ca.Function:
        pos, vel, acc = (ca.SX.sym(name, self.n) for name in ("pos", "vel", "acc"))
        try:
            value = output(pos, vel, acc)
        except Exception as error:
            raise TypeError(f"output must accept three CasADi columns (pos, vel, acc) of "
                            f"{self.n} entries: {error}") from error
        if isinstance(value, (list, tuple)):
            value = ca.vertcat(*value)
        if not isinstance(value, (ca.SX, ca.DM)) or min(value.shape) > 1:
            raise TypeError(f"output must return a CasADi column, got {type(value).__name__}")
        return ca.Function("reference_output", [pos, vel, acc], [ca.vec(ca.SX(value))])

    def with_coefficients(self, coefficients) -> "PolynomialReference":
        """The same reference with other free coefficients (shape as in the constructor)."""
        return PolynomialReference(self.start, self.goal, self.duration, self.order, self.n_free,
                                   coefficients=coefficients, output=self.output)

    def __repr__(self) -> str:
        return (f"PolynomialReference(n={self.n}, duration={self.duration:g}, order={self.order}, "
                f"n_free={self.n_free})")

    # -------------------------------------------------------------- the polynomials
    def basis(self) -> np.ndarray:
        """The shapes as ascending coefficients in ``s = t/T``, ``(2 + n_free, order + 1)``:
        rows :math:`1 - \\sigma`, :math:`\\sigma`, then :math:`b_0, \\dots, b_{n_{free}-1}`."""
        rows = np.zeros((2 + self.n_free, self.order + 1))
        rows[0, 0] = 1.0
        rows[0, : _SIGMA.size] -= _SIGMA
        rows[1, : _SIGMA.size] = _SIGMA
        for j in range(self.n_free):
            shape = _free_shape(j)
            rows[2 + j, : shape.size] = shape
        return rows

    def _s_coefficients(self):
        """``(n, order + 1)`` ascending coefficients in ``s`` of the positions."""
        B = self.basis()
        fixed = np.outer(self.start, B[0]) + np.outer(self.goal, B[1])
        if self.is_symbolic:
            return ca.DM(fixed) + ca.mtimes(self.coefficients, ca.DM(B[2:]))
        return fixed + self.coefficients @ B[2:]

    def _derivatives(self, A):
        """Position, velocity and acceleration coefficients in ``s`` (times ``1/T^k``)."""
        T = self.duration
        first = np.diag(np.arange(1.0, self.order + 1.0), 0)  # d/ds on ascending coefficients
        D = np.zeros((self.order + 1, self.order + 1))
        D[1:, :-1] = first
        if _is_symbolic(A) or isinstance(A, ca.DM):
            dA = ca.mtimes(A, ca.DM(D)) / T
            return A, dA, ca.mtimes(dA, ca.DM(D)) / T
        dA = A @ D / T
        return A, dA, dA @ D / T

    def __call__(self, t):
        """``r(t)``: a CasADi column of :attr:`size` entries (``t`` a float or CasADi scalar)."""
        if not _is_symbolic(t):
            try:
                t = float(t)
            except (TypeError, ValueError) as error:
                raise TypeError(f"t must be a number or a CasADi scalar, got "
                                f"{type(t).__name__}") from error
        s = ca.fmin(ca.fmax(t / self.duration, 0.0), 1.0)
        A = self._s_coefficients()
        rows = self._derivatives(A if self.is_symbolic else ca.DM(A))
        pos, vel, acc = (_horner(R, s) for R in rows)
        if self._output_function is not None:
            return self._output_function(pos, vel, acc)
        return ca.vertcat(pos, vel, acc)

    def sample(self, t) -> np.ndarray:
        """``r`` at the times ``t (k,)`` in seconds, shape ``(k, size)`` (numpy)."""
        if self.is_symbolic:
            raise ValueError("sample needs numeric coefficients; this reference is symbolic")
        times = as_finite_array("t", t).reshape(-1)
        s = np.clip(times / self.duration, 0.0, 1.0)
        values = [npoly.polyval(s, R.T).T.reshape(times.size, self.n)
                  for R in self._derivatives(self._s_coefficients())]
        if self._output_function is None:
            return np.hstack(values)
        mapped = self._output_function.map(times.size)(*(v.T for v in values))
        return np.array(mapped).T.reshape(times.size, self.size)
