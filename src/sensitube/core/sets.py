r"""Uncertainty sets for the stacked deviations :math:`\Delta\gamma = (\Delta p, \Delta q_0)`.

Every set is the unit ball of a norm scaled by semi-axes :math:`a`:
:math:`\{\Delta\gamma = D\sigma : \|\sigma\| \le 1\}`, :math:`D = \mathrm{diag}(a)`. A quantity
with first-order sensitivity :math:`G` (e.g. :math:`\Gamma = [\Pi\ \Psi]`, eq. 14) then
deviates by :math:`G\Delta\gamma`, and the tube radius along :math:`n` is the support
function of the set mapped by :math:`G` (eq. 17 for the ellipsoid),

.. math::  \alpha(n) = \max_{\|\sigma\| \le 1} n^T G D \sigma = \|D G^T n\|_*,

the dual norm :math:`\|\cdot\|_*` of :math:`z = D G^T n`:

=====================  ==========================  ==================  ===============================================
set                    ball :math:`\|\sigma\|`     radius              extreme point σ*
=====================  ==========================  ==================  ===============================================
:class:`Ellipsoid`     :math:`\ell_2` (eq. 13)     :math:`\|z\|_2`     :math:`z/\|z\|_2`
:class:`Box`           :math:`\ell_\infty`         :math:`\|z\|_1`     :math:`\mathrm{sign}(z)`
:class:`Superquadric`  :math:`\ell_p`, p >= 2      :math:`\|z\|_q`     :math:`\mathrm{sign}(z)|z|^{q-1}/\|z\|_q^{q-1}`
=====================  ==========================  ==================  ===============================================

with :math:`1/p + 1/q = 1`. :class:`~sensitube.ProductSet` stacks sets over consecutive blocks of
:math:`\Delta\gamma` (e.g. a box of parameters and an ellipsoid of initial states); its
radius is the sum of the blocks' radii.

Second order: with Hessians :math:`H_i = \partial^2 y_i / \partial\gamma^2` the deviation
along :math:`n` gains :math:`\tfrac12 \Delta\gamma^T H_n \Delta\gamma`,
:math:`H_n = \sum_i n_i H_i`, and ``second_order_radius`` bounds its magnitude over the
set: :math:`\max_{\|\sigma\| \le 1} \tfrac12 |\sigma^T A \sigma| \le \tfrac12 \kappa(A)`,
:math:`A = D H_n D` (symmetrised), with the ``quadratic_bound`` :math:`\kappa`

=====================  =========================================================================  ==========================
set                    :math:`\kappa(A) \ge \max_{\|\sigma\| \le 1} |\sigma^T A \sigma|`          ``euclidean_extent`` e
=====================  =========================================================================  ==========================
:class:`Ellipsoid`     :math:`\rho(A)` (exact)                                                    :math:`1`
:class:`Box`           :math:`\min(\sum_{ij} |A_{ij}|,\ m\rho(A))`                                :math:`\sqrt m`
:class:`Superquadric`  :math:`\min(\sum_{ij} |A_{ij}|,\ m^{1-2/p}\rho(A))`                        :math:`m^{1/2-1/p}`
:class:`ProductSet`     :math:`\sum_b \kappa_b(A_{bb})` + the blocks' coupling (see the class)     :math:`(\sum_b e_b^2)^{1/2}`
=====================  =========================================================================  ==========================

where :math:`\rho(A) = \max_i |\lambda_i(A)|` is the spectral radius, ``m`` counts the
non-zero semi-axes and ``e`` is the largest :math:`\|\sigma\|_2` in the unit ball.

Each set gives ``radius`` (numpy, any leading axes), ``second_order_radius`` and
``quadratic_bound`` (the bounds above, any leading axes), ``radius_casadi`` (a CasADi
expression for the planner), ``worst_case`` (the extreme point), ``sample`` (uniform in
the set), ``norm`` (the gauge :math:`\|D^{-1}\Delta\gamma\|`) and
``project_normalised`` (the Euclidean projection onto the unit ball in the normalised
coordinates σ, used by :func:`sensitube.nonlinear_worst_case`).

A zero semi-axis marks an exactly known quantity: its σ component does not matter
(:math:`\Delta\gamma_j = 0`), samples leave it at 0 and are uniform in the set the other
axes span.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import casadi as ca
import numpy as np

from .._engine.errors import KernelUnavailable
from .._engine.pairs import unpack_pairs
from .._engine.spectral import symmetric_bounds
from ._checks import as_count, as_finite_array, as_nonnegative_vector
from .sampling import linear_worst_case, sample_ellipsoid
from .tubes import legacy_tube_radius, tube_radius

__all__ = ["UncertaintySet", "Ellipsoid", "Box", "Superquadric"]


def _semi_axes(name: str, value) -> np.ndarray:
    array = as_finite_array(name, value)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a vector (m,), got shape {array.shape}")
    return as_nonnegative_vector(name, array, array.size)


def _check_rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def _spectral_radius(A: np.ndarray) -> np.ndarray:
    """:math:`\\rho(A) = \\max_i |\\lambda_i(A)|` of symmetric ``A (..., m, m)``, batched; 0 for m = 0."""
    if A.shape[-1] == 0:
        return np.zeros(A.shape[:-2])
    eigenvalues = np.linalg.eigvalsh(A)  # ascending
    return np.maximum(-eigenvalues[..., 0], eigenvalues[..., -1])


def _spectral_norm(B: np.ndarray) -> np.ndarray:
    """The largest singular value :math:`\\|B\\|_2` of ``B (..., r, c)``, batched; 0 if empty."""
    if 0 in B.shape[-2:]:
        return np.zeros(B.shape[:-2])
    return np.linalg.svd(B, compute_uv=False)[..., 0]


def _entrywise(A: np.ndarray) -> np.ndarray:
    """:math:`\\sum_{ij} |A_{ij}|` over the last two axes."""
    return np.abs(A).sum(axis=(-2, -1))


class UncertaintySet(ABC):
    r"""The unit ball of a norm scaled by ``semi_axes``: :math:`\{D\sigma : \|\sigma\| \le 1\}`.

    Subclasses define the norm; see the module docstring for the formulas.
    """

    semi_axes: np.ndarray

    @property
    def size(self) -> int:
        """Number ``m`` of uncertain quantities."""
        return self.semi_axes.size

    # ------------------------------------------------------------------ checks
    def _check_sensitivity(self, G) -> np.ndarray:
        G = as_finite_array("G", G)
        if G.ndim < 2:
            raise ValueError(f"G must have shape (..., rows, m), got {G.shape}")
        if G.shape[-1] != self.size:
            raise ValueError(f"G must have m = {self.size} columns (one per semi-axis of the "
                             f"{type(self).__name__}), got shape {G.shape}")
        return G

    def _mapped(self, G, n) -> tuple[np.ndarray, bool]:
        """``z = D G^T n`` as ``(..., k, m)`` (``k = rows`` for ``n=None``) and whether
        one direction was given (the ``k`` axis is then dropped from the result)."""
        G = self._check_sensitivity(G)
        if n is not None:
            n = as_finite_array("n", n)
            if n.ndim > 2 or n.shape[-1] != G.shape[-2]:
                raise ValueError(f"n must have shape ({G.shape[-2]},) or (k, {G.shape[-2]}), "
                                 f"got {n.shape}")
            single = n.ndim == 1
            G = np.einsum("...im,ki->...km", G, np.atleast_2d(n))
            return G * self.semi_axes, single
        return G * self.semi_axes, False

    def _single(self, G, n) -> np.ndarray:
        """``z = D G^T n (m,)`` for one matrix ``G (rows, m)`` and one direction ``n (rows,)``."""
        G = as_finite_array("G", G)
        if G.ndim != 2:
            raise ValueError(f"G must have shape (rows, m), got {G.shape}")
        n = as_finite_array("n", n)
        if n.ndim != 1:
            raise ValueError(f"n must have shape ({G.shape[0]},), got {n.shape}")
        return self._mapped(G, n)[0][0]

    def _check_delta(self, name: str, value) -> np.ndarray:
        array = as_finite_array(name, value)
        if array.ndim < 1 or array.shape[-1] != self.size:
            raise ValueError(f"{name} must have shape (..., {self.size}), got {array.shape}")
        return array

    def _casadi_rows(self, G, n):
        """``(G^T n)^T`` rows as a CasADi matrix ``(k, m)`` and the number of columns."""
        if not isinstance(G, (ca.SX, ca.MX, ca.DM)):
            G = ca.DM(as_finite_array("G", G))
        if G.shape[1] != self.size:
            raise ValueError(f"G must have m = {self.size} columns, got shape {G.shape}")
        if n is not None:
            n = np.atleast_2d(as_finite_array("n", n))
            if n.ndim != 2 or n.shape[1] != G.shape[0]:
                raise ValueError(f"n must have shape ({G.shape[0]},) or (k, {G.shape[0]}), "
                                 f"got {n.shape}")
            G = ca.mtimes(ca.DM(n), G)
        return G

    @staticmethod
    def _epsilon(epsilon) -> float:
        epsilon = float(epsilon)
        if not math.isfinite(epsilon) or epsilon < 0:
            raise ValueError(f"epsilon must be a finite number >= 0, got {epsilon!r}")
        return epsilon

    def _check_hessian(self, H) -> np.ndarray:
        H = as_finite_array("H", H)
        m = self.size
        if H.ndim < 3 or H.shape[-2:] != (m, m):
            raise ValueError(f"H must have shape (..., rows, {m}, {m}) (one {m} x {m} Hessian per "
                             f"row, m = {m} semi-axes of the {type(self).__name__}), "
                             f"got {H.shape}")
        return H

    def _active_block(self, A: np.ndarray) -> np.ndarray:
        """``A`` with the rows and columns of zero semi-axes set to 0 (σ_j plays no role there)."""
        active = self.semi_axes > 0
        if active.all():
            return A
        return np.where(active[:, None] & active[None, :], A, 0.0)

    @property
    def _active_count(self) -> int:
        return int(np.count_nonzero(self.semi_axes > 0))

    # ------------------------------------------------------------------ interface
    @abstractmethod
    def radius(self, G, n=None) -> np.ndarray:
        r"""First-order tube radius: the support function :math:`\|D G^T n\|_*`.

        Parameters
        ----------
        G : array (..., rows, m)
            Sensitivities (leading axes broadcast), as in :func:`sensitube.tube_radius`.
        n : array (rows,) or (k, rows), optional
            Direction(s); ``None`` gives one radius per row (eq. 18).

        Returns
        -------
        array (..., rows) for ``n=None``, (...,) for one direction, (..., k) for a stack.
        """

    def second_order_radius(self, H, n=None) -> np.ndarray:
        r"""Bound on the second-order term :math:`\max_{\Delta\gamma} \tfrac12 |\Delta\gamma^T H_n \Delta\gamma|`.

        A quantity :math:`y(\gamma + \Delta\gamma) = y + G\Delta\gamma + \tfrac12
        [\Delta\gamma^T H_i \Delta\gamma]_i + \dots` deviates along :math:`n` by
        :math:`n^T G\Delta\gamma` (bounded by :meth:`radius`) plus the second-order term
        :math:`\tfrac12 \Delta\gamma^T H_n \Delta\gamma`, :math:`H_n = \sum_i n_i H_i`. With
        :math:`\Delta\gamma = D\sigma` that term is :math:`\tfrac12 \sigma^T A \sigma`,
        :math:`A = D H_n D`, whose value only depends on the symmetric part of ``A``, so

        .. math::  \beta(n) = \tfrac12 \kappa\big(\tfrac12 (A + A^T)\big)
                   \ge \max_{\|\sigma\| \le 1} \tfrac12 |\sigma^T D H_n D \sigma|

        for any ``H`` (symmetric or not), with :math:`\kappa` the set's
        :meth:`quadratic_bound`: exact for the :class:`Ellipsoid`, an upper bound for the
        other sets. A zero semi-axis removes its row and column of :math:`H_n`.

        Parameters
        ----------
        H : array (..., rows, m, m)
            Hessians, ``H[..., i, :, :]`` :math:`= \partial^2 y_i / \partial\gamma^2` of row
            ``i`` (leading axes broadcast), symmetric in the last two axes.
        n : array (rows,) or (k, rows), optional
            Direction(s); ``None`` gives one bound per row (:math:`n = e_i`).

        Returns
        -------
        array (..., rows) for ``n=None``, (...,) for one direction, (..., k) for a stack.
        """
        H = self._check_hessian(H)
        rows, m = H.shape[-3], self.size
        single = False
        if n is not None:
            n = as_finite_array("n", n)
            if n.ndim not in (1, 2) or n.shape[-1] != rows:
                raise ValueError(f"n must have shape ({rows},) or (k, {rows}), got {n.shape}")
            single = n.ndim == 1
            # H_n = sum_i n_i H_i as one matrix product over the flattened Hessians
            flat = H.reshape(H.shape[:-2] + (m * m,))
            H = (np.atleast_2d(n) @ flat).reshape(H.shape[:-3] + (-1, m, m))
        a = self.semi_axes
        A = H * a[:, None] * a[None, :]
        A = 0.5 * (A + np.swapaxes(A, -1, -2))
        bound = 0.5 * self._quadratic_bound(self._active_block(A))
        return bound[..., 0] if single else bound

    def packed_second_order_radius(self, packed, rows: int | None = None, submit=None,
                                   parts: int = 1) -> np.ndarray:
        r""":meth:`second_order_radius` ``(H)`` (a bound per row) from the upper triangles of
        symmetric Hessians, ``packed (..., R, m (m + 1) / 2)`` row by row (as
        :func:`~sensitube._engine.pairs.pair_layout`), for the first ``rows`` (default
        all) of the axis ``R``: ``(..., rows)``.

        For the sets whose :math:`\kappa` is made of :math:`\rho(A)` and
        :math:`\sum_{ij}|A_{ij}|` (ellipsoid, box, superquadric) both come from
        :func:`~sensitube._engine.spectral.symmetric_bounds` in C, never unpacked; its
        :math:`\rho` is an upper bound within
        :data:`~sensitube._engine.spectral.RELATIVE_TOLERANCE` of the exact one that
        :meth:`second_order_radius` takes. Other sets, or no compiler, unpack.
        ``submit``/``parts`` split the work over threads."""
        packed = np.asarray(packed, dtype=float)  # checked finite by the bound itself
        m = self.size
        if packed.ndim < 2 or packed.shape[-1] != m * (m + 1) // 2:
            raise ValueError(f"packed must have shape (..., rows, {m * (m + 1) // 2}) (the upper "
                             f"triangles of {m} x {m} Hessians), got {packed.shape}")
        rows = packed.shape[-2] if rows is None else int(rows)
        if self._SPECTRAL:
            try:
                rho, entrywise = symmetric_bounds(packed, m, rows, self.semi_axes, submit, parts)
            except KernelUnavailable:
                pass
            else:
                return 0.5 * self._bound_of_spectrum(rho, entrywise)
        return self.second_order_radius(unpack_pairs(packed[..., :rows, :], m))  # checks

    #: Whether :meth:`_bound_of_spectrum` gives :math:`\kappa`.
    _SPECTRAL = False

    def _bound_of_spectrum(self, rho: np.ndarray, entrywise: np.ndarray) -> np.ndarray:
        r""":math:`\kappa` from :math:`\rho(A)` and :math:`\sum_{ij} |A_{ij}|`, for the
        sets with :data:`_SPECTRAL`."""
        raise NotImplementedError

    def quadratic_bound(self, A) -> np.ndarray:
        r"""An upper bound :math:`\kappa(A) \ge \max_{\|\sigma\| \le 1} |\sigma^T A \sigma|`
        over the unit ball of the set's norm, in the normalised coordinates σ.

        ``A (..., m, m)`` (leading axes broadcast) is symmetrised, :math:`(A + A^T)/2`
        (the quadratic form only sees that part), and σ is 0 along zero semi-axes
        (:math:`\Delta\gamma = D\sigma` does not see it there), so their rows and columns
        of ``A`` do not count. Returns ``(...,)``; see each class for its bound.
        """
        A = as_finite_array("A", A)
        m = self.size
        if A.ndim < 2 or A.shape[-2:] != (m, m):
            raise ValueError(f"A must have shape (..., {m}, {m}) (m = {m} semi-axes of the "
                             f"{type(self).__name__}), got {A.shape}")
        A = 0.5 * (A + np.swapaxes(A, -1, -2))
        return self._quadratic_bound(self._active_block(A))

    @abstractmethod
    def _quadratic_bound(self, A: np.ndarray) -> np.ndarray:
        """:meth:`quadratic_bound` for a checked, symmetric ``A`` that is 0 on zero semi-axes."""

    @property
    @abstractmethod
    def euclidean_extent(self) -> float:
        r"""The largest Euclidean length :math:`\max_{\|\sigma\| \le 1} \|\sigma\|_2` in the
        unit ball, σ restricted to the non-zero semi-axes (0 if there is none)."""

    @abstractmethod
    def radius_casadi(self, G, n=None, epsilon: float = 0.0):
        r"""The radius as a CasADi expression, column ``(rows, 1)`` or ``(k, 1)``.

        ``G`` is a CasADi ``SX``/``MX``/``DM`` (or numpy) matrix ``(rows, m)``; ``n`` a
        numeric direction ``(rows,)`` or stack ``(k, rows)``. With ``epsilon > 0`` the
        radius is smoothed so that it is infinitely differentiable everywhere and
        :math:`0 \le \alpha_\varepsilon - \alpha \le \varepsilon`.
        """

    @abstractmethod
    def worst_case(self, G, n) -> np.ndarray:
        r"""The extreme point :math:`\Delta\gamma^* = D\sigma^*` attaining :math:`\alpha(n)`:
        :math:`n^T G \Delta\gamma^* = \alpha(n)`. ``G (rows, m)``, ``n (rows,)``."""

    @abstractmethod
    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` points uniform in the set, ``(count, m)``."""

    @abstractmethod
    def norm(self, delta) -> np.ndarray:
        r"""The gauge :math:`\|D^{-1}\Delta\gamma\|` of ``delta (..., m)``: <= 1 inside.
        A non-zero entry along a zero semi-axis gives ``inf``."""

    @abstractmethod
    def project_normalised(self, sigma) -> np.ndarray:
        r"""Euclidean projection of ``sigma (..., m)`` onto the unit ball :math:`\|\sigma\| \le 1`."""

    def contains(self, delta, tolerance: float = 1e-9) -> np.ndarray:
        """Whether each ``delta (..., m)`` lies in the set (gauge <= 1 + tolerance)."""
        return self.norm(delta) <= 1.0 + tolerance

    def normalised(self, delta) -> np.ndarray:
        r""":math:`\sigma = D^{-1}\Delta\gamma`, with 0 along zero semi-axes."""
        delta = self._check_delta("delta", delta)
        active = self.semi_axes > 0
        return np.where(active, delta / np.where(active, self.semi_axes, 1.0), 0.0)

    def _scaled(self, delta) -> np.ndarray:
        """``|D^{-1} delta|`` with ``inf`` where a zero semi-axis has a non-zero entry."""
        delta = self._check_delta("delta", delta)
        active = self.semi_axes > 0
        with np.errstate(divide="ignore"):
            scaled = np.abs(delta) / np.where(active, self.semi_axes, 1.0)
        return np.where(active, scaled, np.where(delta == 0, 0.0, np.inf))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.semi_axes.tolist()})"


class Ellipsoid(UncertaintySet):
    r"""The paper's ellipsoid :math:`\{W^{1/2}\sigma : \|\sigma\|_2 \le 1\}`,
    :math:`W = \mathrm{diag}(a^2)` (eq. 13).

    Its radius is eq. (17), :func:`sensitube.tube_radius`; its extreme point
    :func:`sensitube.linear_worst_case`; its samples :func:`sensitube.sample_ellipsoid`;
    :meth:`legacy_radius` is the reading of [11] (:func:`sensitube.legacy_tube_radius`).
    The right model for a correlated estimate (a covariance's confidence region, here
    axis-aligned) or when a smooth tube is wanted.

    Second order, :meth:`quadratic_bound` is exact: :math:`\max_{\|\sigma\|_2 \le 1}
    |\sigma^T A\sigma| = \rho(A)`, the spectral radius (Rayleigh quotient).
    """

    def __init__(self, semi_axes):
        self.semi_axes = _semi_axes("semi_axes", semi_axes)

    @property
    def W(self) -> np.ndarray:
        """Diagonal of :math:`W = \\mathrm{diag}(a^2)` (eq. 13)."""
        return self.semi_axes**2

    def radius(self, G, n=None) -> np.ndarray:
        """Eq. (17), :math:`\\sqrt{n^T G W G^T n}` (see :meth:`UncertaintySet.radius`)."""
        return tube_radius(self._check_sensitivity(G), self.W, n)

    def legacy_radius(self, G, n=None, rcond: float = 1e-9) -> np.ndarray:
        """The radius of [11], :math:`1/\\sqrt{n^T K^\\dagger n}` (:func:`sensitube.legacy_tube_radius`)."""
        return legacy_tube_radius(self._check_sensitivity(G), self.W, n, rcond)

    def radius_casadi(self, G, n=None, epsilon: float = 0.0):
        r""":math:`\sqrt{n^T G W G^T n + \varepsilon^2}`: smooth for :math:`\varepsilon > 0`;
        with :math:`\varepsilon = 0` not differentiable where the radius is 0."""
        rows = self._casadi_rows(G, n)
        return ca.sqrt(ca.mtimes(rows**2, ca.DM(self.W)) + self._epsilon(epsilon) ** 2)

    def worst_case(self, G, n) -> np.ndarray:
        """:math:`W^{1/2} \\sigma^*`, :math:`\\sigma^* = W^{1/2}G^Tn/\\|W^{1/2}G^Tn\\|`."""
        return linear_worst_case(self._check_sensitivity(G), self.W, n).delta

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Uniform in the ellipsoid (:func:`sensitube.sample_ellipsoid`)."""
        return sample_ellipsoid(rng, self.semi_axes, count)

    def norm(self, delta) -> np.ndarray:
        return np.linalg.norm(self._scaled(delta), axis=-1)

    def project_normalised(self, sigma) -> np.ndarray:
        """Radial scaling onto the unit Euclidean ball (exact for the ball)."""
        sigma = self._check_delta("sigma", sigma)
        length = np.linalg.norm(sigma, axis=-1, keepdims=True)
        return sigma / np.maximum(length, 1.0)

    @property
    def euclidean_extent(self) -> float:
        """1, the unit ball's radius (0 if every semi-axis is 0)."""
        return 1.0 if self._active_count else 0.0

    def _quadratic_bound(self, A: np.ndarray) -> np.ndarray:
        r"""Exact: :math:`\max_{\|\sigma\|_2 \le 1} |\sigma^T A \sigma| = \rho(A)`.

        By the Rayleigh quotient :math:`\lambda_{min} \|\sigma\|^2 \le \sigma^T A\sigma \le
        \lambda_{max} \|\sigma\|^2`, attained at the unit eigenvector of the eigenvalue of
        largest magnitude. (Zero rows/columns of ``A`` add zero eigenvalues only.)"""
        return self._bound_of_spectrum(_spectral_radius(A), None)

    _SPECTRAL = True

    def _bound_of_spectrum(self, rho, entrywise):
        return rho


class Box(UncertaintySet):
    r"""The hyperbox :math:`\{\Delta\gamma : |\Delta\gamma_j| \le a_j\}` (the :math:`\ell_\infty` ball).

    :math:`\alpha(n) = \sum_j |n^T G_j|\, a_j` is the exact first-order extent over the
    box (Pupa et al., ICRA 2026), attained at the vertex :math:`a \odot \mathrm{sign}(G^Tn)`.
    The right model for independent intervals, e.g. datasheet tolerances. The radius is
    not differentiable where a term :math:`n^T G_j` crosses zero (the extreme vertex
    switches); :meth:`radius_casadi` with ``epsilon > 0`` smooths each term.

    Second order, :meth:`quadratic_bound` is :math:`\min(\sum_{ij} |A_{ij}|,\ m\,\rho(A))`
    (:math:`|\sigma_j| \le 1` and :math:`\|\sigma\|_2^2 \le m`, ``m`` non-zero half-widths),
    exact for a rank-one :math:`A = s s^T`.
    """

    def __init__(self, half_widths):
        self.semi_axes = _semi_axes("half_widths", half_widths)

    @property
    def half_widths(self) -> np.ndarray:
        return self.semi_axes

    def radius(self, G, n=None) -> np.ndarray:
        """:math:`\\sum_j |n^T G_j| a_j` (see :meth:`UncertaintySet.radius`)."""
        z, single = self._mapped(G, n)
        radius = np.abs(z).sum(axis=-1)
        return radius[..., 0] if single else radius

    def radius_casadi(self, G, n=None, epsilon: float = 0.0):
        r""":math:`\sum_j \sqrt{(a_j n^T G_j)^2 + (\varepsilon/m)^2}`; with
        :math:`\varepsilon = 0` the exact :math:`\sum_j a_j |n^T G_j|`, whose derivative
        jumps where a term crosses zero (IPOPT then needs ``epsilon > 0``)."""
        rows = self._casadi_rows(G, n)
        epsilon = self._epsilon(epsilon)
        if epsilon == 0:
            return ca.mtimes(ca.fabs(rows), ca.DM(self.semi_axes))
        scaled = rows * ca.repmat(ca.DM(self.semi_axes).T, rows.shape[0], 1)
        return ca.sum2(ca.sqrt(scaled**2 + (epsilon / max(self.size, 1)) ** 2))

    def worst_case(self, G, n) -> np.ndarray:
        """The vertex :math:`a \\odot \\mathrm{sign}(G^T n)` (+ where a term is 0)."""
        return np.where(self._single(G, n) >= 0, 1.0, -1.0) * self.semi_axes

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Independent uniform :math:`\\Delta\\gamma_j \\in [-a_j, a_j]`."""
        rng, count = _check_rng(rng), as_count("count", count, minimum=0)
        return rng.uniform(-1.0, 1.0, (count, self.size)) * self.semi_axes

    def norm(self, delta) -> np.ndarray:
        return np.max(self._scaled(delta), axis=-1, initial=0.0)

    def project_normalised(self, sigma) -> np.ndarray:
        """Clipping to ``[-1, 1]`` (exact for the cube)."""
        return np.clip(self._check_delta("sigma", sigma), -1.0, 1.0)

    @property
    def euclidean_extent(self) -> float:
        """:math:`\\sqrt{m}`, the length of a vertex, ``m`` the number of non-zero half-widths."""
        return math.sqrt(self._active_count)

    def _quadratic_bound(self, A: np.ndarray) -> np.ndarray:
        r""":math:`\min(\sum_{ij} |A_{ij}|,\ m\,\rho(A))` over the cube :math:`|\sigma_j| \le 1`.

        Both bound :math:`|\sigma^T A \sigma|`: :math:`\le \sum_{ij} |A_{ij}||\sigma_i||\sigma_j|
        \le \sum_{ij} |A_{ij}|`, and :math:`\le \rho(A)\|\sigma\|_2^2 \le m\,\rho(A)` with
        ``m`` the non-zero half-widths (``A`` is 0 elsewhere). The first is exact when
        :math:`A = s s^T` (at the vertex :math:`\mathrm{sign}(s)`), or more generally when
        :math:`\mathrm{sign}(A_{ij}) = \mathrm{sign}(s_i s_j)`; the second when a vertex
        is an eigenvector of the extreme eigenvalue. The exact maximum is NP-hard in
        general (a MAX-CUT-like problem)."""
        return self._bound_of_spectrum(_spectral_radius(A), _entrywise(A))

    _SPECTRAL = True

    def _bound_of_spectrum(self, rho, entrywise):
        return np.minimum(entrywise, self._active_count * rho)


def _as_exponent(p) -> float:
    try:
        value = float(p)
    except (TypeError, ValueError) as error:
        raise TypeError(f"p must be a number >= 2, got {type(p).__name__}") from error
    if not math.isfinite(value) or value < 2.0:
        raise ValueError(f"p must be a finite number >= 2 (use Box for p = inf), got {p!r}")
    return value


def _lq_norm(z: np.ndarray, q: float) -> np.ndarray:
    """``||z||_q`` along the last axis, scaled by ``max|z|`` against over/underflow."""
    magnitude = np.abs(z)
    scale = magnitude.max(axis=-1, keepdims=True, initial=0.0)
    safe = np.where(scale > 0, scale, 1.0)
    return (scale * ((magnitude / safe) ** q).sum(axis=-1, keepdims=True) ** (1.0 / q))[..., 0]


class Superquadric(UncertaintySet):
    r"""The scaled :math:`\ell_p` ball :math:`\{D\sigma : \|\sigma\|_p \le 1\}`, :math:`p \ge 2`.

    :math:`\alpha(n) = \|D G^T n\|_q` with :math:`1/p + 1/q = 1` (Pupa et al., ICRA 2026).
    ``p = 2`` is the :class:`Ellipsoid`; as :math:`p \to \infty` it grows to the
    :class:`Box`, with :math:`\alpha \le \alpha_{box} \le m^{1/p}\alpha` (Hölder). For
    :math:`q > 1` the radius is continuously differentiable wherever it is non-zero
    (its second derivative blows up where a term :math:`n^T G_j` vanishes, for p > 2),
    and :meth:`radius_casadi` with ``epsilon > 0`` is smooth everywhere: the smooth
    planner constraint for a box-like set. Second order, :meth:`quadratic_bound` is
    :math:`\min(\sum_{ij} |A_{ij}|,\ m^{1-2/p}\rho(A))` (:math:`|\sigma_j| \le 1` and
    Hölder, :math:`\|\sigma\|_2 \le m^{1/2-1/p}\|\sigma\|_p`).

    Samples use the construction of Barthe, Guédon, Mendelson and Naor, "A probabilistic
    approach to the geometry of the :math:`\ell_p^n`-ball", Ann. Probab. 33(2), 2005:
    with :math:`y_i` i.i.d. of density :math:`\propto e^{-|y|^p}` and :math:`z \sim
    \mathrm{Exp}(1)` independent, :math:`y / (\|y\|_p^p + z)^{1/p}` is uniform in the
    unit :math:`\ell_p` ball (:math:`|y_i|^p \sim \Gamma(1/p, 1)`).
    """

    def __init__(self, semi_axes, p: float = 4.0):
        self.semi_axes = _semi_axes("semi_axes", semi_axes)
        self.p = _as_exponent(p)

    @property
    def q(self) -> float:
        """The dual exponent, :math:`1/p + 1/q = 1`."""
        return self.p / (self.p - 1.0)

    def radius(self, G, n=None) -> np.ndarray:
        """:math:`\\|D G^T n\\|_q` (see :meth:`UncertaintySet.radius`)."""
        z, single = self._mapped(G, n)
        radius = _lq_norm(z, self.q)
        return radius[..., 0] if single else radius

    def radius_casadi(self, G, n=None, epsilon: float = 0.0):
        r""":math:`(\sum_j ((a_j n^T G_j)^2 + e^2)^{q/2})^{1/q}`, :math:`e = \varepsilon m^{-1/q}`
        (Minkowski: :math:`0 \le \alpha_\varepsilon - \alpha \le \varepsilon`); for
        ``p = 2`` this is the ellipsoid's :math:`\sqrt{n^T K n + \varepsilon^2}`. With
        :math:`\varepsilon = 0`, :math:`(\sum_j |a_j n^T G_j|^q)^{1/q}`."""
        rows = self._casadi_rows(G, n)
        epsilon, q = self._epsilon(epsilon), self.q
        scaled = rows * ca.repmat(ca.DM(self.semi_axes).T, rows.shape[0], 1)
        if epsilon == 0:
            terms = ca.fabs(scaled) ** q
        else:
            e = epsilon * max(self.size, 1) ** (-1.0 / q)
            terms = (scaled**2 + e**2) ** (q / 2.0)
        return ca.sum2(terms) ** (1.0 / q)

    def worst_case(self, G, n) -> np.ndarray:
        """:math:`D\\sigma^*`, :math:`\\sigma^*_j = \\mathrm{sign}(z_j)(|z_j|/\\|z\\|_q)^{q-1}`, :math:`z = DG^Tn`."""
        z = self._single(G, n)
        scale = np.abs(z).max(initial=0.0)
        if scale == 0:
            return np.zeros(self.size)
        z = z / scale  # sigma* is scale-free; this keeps denormal z exact
        return np.sign(z) * (np.abs(z) / _lq_norm(z, self.q)) ** (self.q - 1.0) * self.semi_axes

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Uniform in the set, by the construction of Barthe et al. (2005) (see the class)."""
        rng, count = _check_rng(rng), as_count("count", count, minimum=0)
        active = self.semi_axes > 0
        d = int(active.sum())
        samples = np.zeros((count, self.size))
        if d == 0 or count == 0:
            return samples
        magnitude = rng.gamma(1.0 / self.p, 1.0, (count, d))  # |y_i|^p
        signs = rng.choice([-1.0, 1.0], (count, d))
        exponential = rng.exponential(1.0, count)
        denominator = (magnitude.sum(axis=1) + exponential) ** (1.0 / self.p)
        samples[:, active] = (signs * magnitude ** (1.0 / self.p) / denominator[:, None]
                              * self.semi_axes[active])
        return samples

    def norm(self, delta) -> np.ndarray:
        scaled = self._scaled(delta)
        finite = np.all(np.isfinite(scaled), axis=-1)
        return np.where(finite, _lq_norm(np.where(np.isfinite(scaled), scaled, 0.0), self.p),
                        np.inf)

    def project_normalised(self, sigma) -> np.ndarray:
        r"""The exact Euclidean projection onto the unit :math:`\ell_p` ball.

        Outside the ball the KKT conditions give :math:`x_j = \mathrm{sign}(y_j) t_j`,
        :math:`t_j + \lambda p\, t_j^{p-1} = |y_j|`, with :math:`\lambda > 0` such that
        :math:`\sum_j t_j^p = 1`. Each :math:`t_j(\lambda)` is the root of an increasing
        function on :math:`[0, |y_j|]`, and :math:`\sum_j t_j(\lambda)^p` decreases in
        :math:`\lambda`: nested bisections (60 halvings each, to round-off).
        """
        sigma = self._check_delta("sigma", sigma)
        y = np.abs(sigma)
        outside = _lq_norm(y, self.p) > 1.0
        if not np.any(outside):
            return sigma.copy()
        y_out, p = y[outside], self.p

        def magnitudes(lam):  # t_j(lambda) by bisection, lam (B, 1)
            low, high = np.zeros_like(y_out), y_out.copy()
            for _ in range(60):
                mid = 0.5 * (low + high)
                above = mid + lam * p * mid ** (p - 1.0) > y_out
                high, low = np.where(above, mid, high), np.where(above, low, mid)
            return 0.5 * (low + high)

        low = np.zeros((y_out.shape[0], 1))
        high = np.ones_like(low)
        while np.any(too_small := (magnitudes(high) ** p).sum(-1, keepdims=True) > 1.0):
            high = np.where(too_small, 2.0 * high, high)
        for _ in range(60):
            mid = 0.5 * (low + high)
            inside = (magnitudes(mid) ** p).sum(-1, keepdims=True) <= 1.0
            high, low = np.where(inside, mid, high), np.where(inside, low, mid)
        projected = sigma.copy()
        projected[outside] = np.sign(sigma[outside]) * magnitudes(high)
        return projected

    @property
    def euclidean_extent(self) -> float:
        r""":math:`m^{1/2 - 1/p}` (Hölder, attained at :math:`\sigma_j = \pm m^{-1/p}`), ``m`` the
        number of non-zero semi-axes."""
        m = self._active_count
        return m ** (0.5 - 1.0 / self.p) if m else 0.0

    def _quadratic_bound(self, A: np.ndarray) -> np.ndarray:
        r""":math:`\min(\sum_{ij} |A_{ij}|,\ m^{1-2/p}\rho(A))` over :math:`\|\sigma\|_p \le 1`.

        :math:`|\sigma_j| \le \|\sigma\|_p \le 1` gives the first term as for the
        :class:`Box`; Hölder, :math:`\|\sigma\|_2 \le m^{1/2-1/p}\|\sigma\|_p`, gives
        :math:`|\sigma^T A\sigma| \le \rho(A)\|\sigma\|_2^2 \le m^{1-2/p}\rho(A)`. For
        ``p = 2`` this is the ellipsoid's exact :math:`\rho(A)`; it grows to the box's bound
        as :math:`p \to \infty`."""
        return self._bound_of_spectrum(_spectral_radius(A), _entrywise(A))

    _SPECTRAL = True

    def _bound_of_spectrum(self, rho, entrywise):
        return np.minimum(entrywise, self._active_count ** (1.0 - 2.0 / self.p) * rho)

    def __repr__(self) -> str:
        return f"Superquadric({self.semi_axes.tolist()}, p={self.p:g})"
