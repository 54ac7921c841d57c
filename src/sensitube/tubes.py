r"""Tubes from sensitivities (paper Sect. III).

The uncertain quantities :math:`\gamma = (p, q_0)` deviate by
:math:`\Delta\gamma = W^{1/2}\sigma` with :math:`\|\sigma\| \le 1` (eq. 13),
:math:`W = \mathrm{diag}(\Delta\gamma_{\max}^2)`. To first order a quantity with
sensitivity :math:`G` (e.g. :math:`\Gamma = [\Pi\ \Psi]`) deviates by
:math:`G W^{1/2} \sigma` (eq. 14), which fills the ellipsoid with kernel
:math:`K = G W G^T` (eq. 15).

* :func:`tube_radius` is eq. (17): :math:`\alpha = \sqrt{n^T K n}`, the largest
  :math:`n^T \Delta q` over the ellipsoid, i.e. the distance from the centre to the
  supporting plane with normal :math:`n`.
* :func:`legacy_tube_radius` is our reading of [11] in Fig. 1: the distance from the
  centre to the ellipsoid's boundary *along* :math:`n`, :math:`1/\sqrt{n^T K^\dagger n}`.
* :class:`Uncertainty` holds the bounds and the set they describe (the ellipsoid by
  default; a box or a superquadric, :mod:`sensitube.sets`) and returns the tubes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field, replace

import numpy as np

from ._validation import as_finite_array, as_index, as_nonnegative_vector, as_weights
from .trajectory import OutputSensitivity, Trajectory

__all__ = ["tube_radius", "legacy_tube_radius", "Uncertainty"]

def _check_sensitivity(G) -> np.ndarray:
    G = as_finite_array("G", G)
    if G.ndim < 2:
        raise ValueError(f"G must have shape (..., rows, m), got {G.shape}")
    return G


def _directions(n, rows: int) -> np.ndarray | None:
    if n is None:
        return None
    n = as_finite_array("n", n)
    if n.shape[-1] != rows or n.ndim > 2:
        raise ValueError(f"n must have shape ({rows},) or (k, {rows}), got {n.shape}")
    return n


def kernel(G, W) -> np.ndarray:
    """The ellipsoid kernel ``K = G W G^T`` (eq. 15), shape ``(..., rows, rows)``."""
    G = _check_sensitivity(G)
    W = as_weights("W", W, G.shape[-1])
    if W.ndim == 1:
        return np.einsum("...im,m,...jm->...ij", G, W, G)
    return G @ W @ np.swapaxes(G, -1, -2)


def tube_radius(G, W, n=None) -> np.ndarray:
    r"""Tube radius :math:`\alpha = \sqrt{n^T G W G^T n}` (eq. 17).

    Parameters
    ----------
    G : array (..., rows, m)
        Sensitivity of the ``rows`` quantities to the ``m`` uncertain ones; leading
        axes (time, batch) broadcast.
    W : array (m,) or (m, m)
        Squared maximum deviations (diagonal), or a PSD matrix.
    n : array (rows,) or (k, rows), optional
        One direction or a stack of them. ``None`` gives one radius per row, along the
        canonical basis (eq. 18).

    Returns
    -------
    array (..., rows) for ``n=None``, (...,) for one direction, (..., k) for a stack.
    """
    G = _check_sensitivity(G)
    W = as_weights("W", W, G.shape[-1])
    n = _directions(n, G.shape[-2])
    if n is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            G = np.einsum("...im,ki->...km", G, np.atleast_2d(n))
    with np.errstate(over="ignore", invalid="ignore"):
        radius = _radius(G, W)
    if not np.all(np.isfinite(radius)):  # a square overflowed: scale each row first
        radius = _scaled_radius(G, W)
    return radius[..., 0] if n is not None and n.ndim == 1 else radius


def _radius(G: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``sqrt(diag(G W G^T))`` row by row (eq. 17 along the rows of ``G``)."""
    if W.ndim == 1:
        return np.sqrt(np.einsum("...km,m,...km->...k", G, W, G))
    return np.sqrt(np.maximum(np.einsum("...km,mj,...kj->...k", G, W, G), 0.0))


def _scaled_radius(G: np.ndarray, W: np.ndarray) -> np.ndarray:
    """:func:`_radius` with each row of ``G`` and ``W`` scaled to a largest entry of 1,
    for sensitivities or bounds whose squares overflow; a ``ValueError`` when the
    radius itself exceeds the largest float."""
    if not np.all(np.isfinite(G)):
        raise ValueError("tube_radius: n^T G overflows float64 (G and n are too large); "
                         "rescale the units")
    row_scale = np.abs(G).max(axis=-1, keepdims=True)
    weight_scale = float(np.abs(W).max(initial=0.0)) or 1.0
    unit_rows = G / np.where(row_scale > 0, row_scale, 1.0)
    with np.errstate(over="ignore"):
        radius = row_scale[..., 0] * np.sqrt(weight_scale) * _radius(unit_rows, W / weight_scale)
    if not np.all(np.isfinite(radius)):
        raise ValueError(f"tube_radius overflows float64: G up to {row_scale.max():.3g} and "
                         f"W up to {weight_scale:.3g} give a radius beyond "
                         f"{np.finfo(float).max:.3g}; rescale the units")
    return radius


def legacy_tube_radius(G, W, n=None, rcond: float = 1e-9) -> np.ndarray:
    r"""The radius of [11], as we read Fig. 1: :math:`1/\sqrt{n^T K^\dagger n}`.

    It is the distance from the centre of the ellipsoid
    :math:`\{\Delta q : \Delta q^T K^\dagger \Delta q \le 1,\ \Delta q \in \mathrm{range}\,K\}`
    to its boundary along the unit direction :math:`n`, computed on the ellipsoid of
    all ``rows`` of ``G`` (the whole state, as Sect. III builds it) and then evaluated
    along the directions of interest. Directions are normalised. By Cauchy-Schwarz,
    :math:`(n^T K n)(n^T K^\dagger n) \ge (n^T P n)^2 = 1` for ``n`` in the range of
    ``K`` (``P`` its projector), so it never exceeds :func:`tube_radius`. A direction
    with a component outside the range leaves the (flat) ellipsoid at once: radius 0.
    The radius is not differentiable where ``K`` changes rank.

    ``rcond`` is the relative eigenvalue threshold below which ``K`` is taken singular.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        K = kernel(G, W)
    if not np.all(np.isfinite(K)):
        raise ValueError("legacy_tube_radius: the kernel G W G^T overflows float64 (G and W "
                         "are too large); rescale the units")
    rows = K.shape[-1]
    n = _directions(n, rows)
    directions = np.eye(rows) if n is None else np.atleast_2d(n)
    lengths = np.linalg.norm(directions, axis=-1, keepdims=True)
    if np.any(lengths == 0):
        raise ValueError(f"n must be non-zero directions, got a zero direction at index "
                         f"{int(np.argmin(lengths[:, 0]))}")
    directions = directions / lengths
    eigenvalues, vectors = np.linalg.eigh(K)
    in_range = eigenvalues > rcond * np.maximum(eigenvalues[..., -1:], 0.0)
    with np.errstate(over="ignore", divide="ignore"):  # denormal eigenvalues: radius 0
        inverse = np.where(in_range, 1.0 / np.where(in_range, eigenvalues, 1.0), 0.0)
    coordinates = np.einsum("...ij,ki->...kj", vectors, directions)  # (..., k, rows)
    quadratic = np.einsum("...kj,...j,...kj->...k", coordinates, inverse, coordinates)
    outside = np.einsum("...kj,...j->...k", coordinates**2, ~in_range)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        radius = np.where((outside < 1e-12) & (quadratic > 0), 1.0 / np.sqrt(quadratic), 0.0)
    return radius[..., 0] if n is not None and n.ndim == 1 else radius


Radius = Callable[..., np.ndarray]

#: The ``set`` names of :class:`Uncertainty`.
SET_KINDS = ("ellipsoid", "box", "superquadric")


def _set_kind(name: str, kind) -> str:
    if not isinstance(kind, str) or kind not in SET_KINDS:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, SET_KINDS))}, got {kind!r}")
    return kind


@dataclass(frozen=True)
class Uncertainty:
    r"""Bounds on the uncertain quantities, the set they describe, and the tubes it gives.

    Parameters
    ----------
    parameter_bounds : array (n_p,)
        :math:`\Delta p_{\max}` (>= 0; 0 for an exactly known parameter).
    initial_state_bounds : array (n_q,)
        :math:`\Delta q_{0,\max}` (>= 0).
    include_initial_state : bool
        Whether tubes include :math:`\Psi`. ``False`` gives the tubes of Fig. 2b
        (parameters only). Sampling and worst cases always cover the full set.
    set : {"ellipsoid", "box", "superquadric"}, keyword-only
        The set of :math:`\Delta\gamma = (\Delta p, \Delta q_0)` with semi-axes
        :math:`(\Delta p_{\max}, \Delta q_{0,\max})` (:mod:`sensitube.sets`): the paper's
        ellipsoid (eq. 13, the default: every result is as before), the hyperbox of the
        intervals, or the :math:`\ell_p` superquadric with exponent ``p``.
    p : float, keyword-only
        The superquadric's exponent (finite, >= 2); checked whatever ``set`` is.
    initial_state_set : {"ellipsoid", "box", "superquadric"} or None, keyword-only
        ``None`` (default): one set of kind ``set`` over all of γ. Otherwise the
        parameters lie in a set of kind ``set`` and, independently, the initial state
        in one of this kind (a :class:`~sensitube.ProductSet`): the radii add.

    Notes
    -----
    :math:`\Gamma = [\Pi\ \Psi]` and, for the ellipsoid, :math:`W = \mathrm{diag}(\Delta
    p_{\max}^2, \Delta q_{0,\max}^2)` (Sect. III, end). Every tube is the support
    function of :attr:`tube_set` mapped by the sensitivities (eq. 17 for the ellipsoid).
    """

    parameter_bounds: np.ndarray
    initial_state_bounds: np.ndarray
    include_initial_state: bool = True
    _: KW_ONLY
    set: str = "ellipsoid"
    p: float = 4.0
    initial_state_set: str | None = None
    _sets: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        from .sets import _as_exponent  # sets build on the radius formulas of this module

        p = as_finite_array("parameter_bounds", self.parameter_bounds).reshape(-1)
        q = as_finite_array("initial_state_bounds", self.initial_state_bounds).reshape(-1)
        object.__setattr__(self, "parameter_bounds", as_nonnegative_vector("parameter_bounds", p, p.size))
        object.__setattr__(self, "initial_state_bounds",
                           as_nonnegative_vector("initial_state_bounds", q, q.size))
        _set_kind("set", self.set)
        if self.initial_state_set is not None:
            _set_kind("initial_state_set", self.initial_state_set)
        object.__setattr__(self, "p", _as_exponent(self.p))
        object.__setattr__(self, "_sets", (self._make_set(True), self._make_set(False)))

    def _make_set(self, full: bool):
        from .sets import Box, Ellipsoid, ProductSet, Superquadric

        def make(kind: str, semi_axes: np.ndarray):
            if kind == "ellipsoid":
                return Ellipsoid(semi_axes)
            if kind == "box":
                return Box(semi_axes)
            return Superquadric(semi_axes, self.p)

        if not full and not self.include_initial_state:
            return make(self.set, self.parameter_bounds)
        if self.initial_state_set is None:
            return make(self.set, self.semi_axes)
        return ProductSet(make(self.set, self.parameter_bounds),
                          make(self.initial_state_set, self.initial_state_bounds))

    @property
    def n_p(self) -> int:
        return self.parameter_bounds.size

    @property
    def n_q(self) -> int:
        return self.initial_state_bounds.size

    @property
    def semi_axes(self) -> np.ndarray:
        """:math:`\\Delta\\gamma_{\\max} = (\\Delta p_{\\max}, \\Delta q_{0,\\max})`."""
        return np.concatenate([self.parameter_bounds, self.initial_state_bounds])

    @property
    def W(self) -> np.ndarray:
        """Diagonal of the ellipsoid's W for the tubes (initial-state entries dropped when
        excluded). It describes the set only for ``set="ellipsoid"``."""
        if self.include_initial_state:
            return self.semi_axes**2
        return self.parameter_bounds**2

    @property
    def uncertainty_set(self):
        """The set of the full :math:`\\Delta\\gamma = (\\Delta p, \\Delta q_0)`, for
        :meth:`sample`, :meth:`worst_case` and :func:`sensitube.nonlinear_worst_case`."""
        return self._sets[0]

    @property
    def tube_set(self):
        """The set whose support function the tubes are: :attr:`uncertainty_set`, or
        its parameter part when ``include_initial_state`` is ``False``."""
        return self._sets[1]

    def without_initial_state(self) -> "Uncertainty":
        """The same bounds, with tubes that leave Ψ out (Fig. 2b)."""
        return replace(self, include_initial_state=False)

    def _check(self, trajectory: Trajectory, purpose: str):
        trajectory.require_sensitivities(purpose)
        n_q, n_p = trajectory.Psi.shape[-1], trajectory.Pi.shape[-1]
        if (n_p, n_q) != (self.n_p, self.n_q):
            raise ValueError(
                f"Uncertainty has {self.n_p} parameter and {self.n_q} initial-state bounds, "
                f"but the trajectory has n_p = {n_p} and n_q = {n_q}"
            )

    def _join(self, d_p: np.ndarray, d_q0: np.ndarray) -> np.ndarray:
        return np.concatenate([d_p, d_q0], axis=-1) if self.include_initial_state else d_p

    def _tubes(self, G: np.ndarray, directions, radius: Radius | None) -> np.ndarray:
        """Every tube of this class: the support function of :attr:`tube_set` mapped by
        the sensitivities ``G`` of the constant quantities (or an explicit ellipsoid
        ``radius`` formula of ``(G, W, n)``). Time-varying bounded signals will add
        their own term here."""
        if radius is None:
            return self.tube_set.radius(G, directions)
        if self.set != "ellipsoid" or self.initial_state_set is not None:
            raise ValueError(f"radius= takes a formula of the ellipsoid's W, but set = "
                             f"{self.set!r}: leave radius out to use the set's own radius")
        return radius(G, self.W, directions)

    def gamma(self, trajectory: Trajectory) -> np.ndarray:
        """:math:`\\Gamma = [\\Pi\\ \\Psi]` ``(N+1, n_q, n_p + n_q)`` (or Π alone)."""
        self._check(trajectory, "Uncertainty.gamma")
        return self._join(trajectory.Pi, trajectory.Psi)

    def input_gamma(self, trajectory: Trajectory) -> np.ndarray:
        """:math:`[\\Theta\\ \\Phi]` ``(N+1, n_u, n_p + n_q)`` (or Θ alone)."""
        self._check(trajectory, "Uncertainty.input_gamma")
        return self._join(trajectory.Theta, trajectory.Phi)

    def state_tubes(self, trajectory: Trajectory, directions=None,
                    radius: Radius | None = None) -> np.ndarray:
        """State tube radii ``(N+1, n_q)`` (eq. 18), or along ``directions``.

        By default the radius of :attr:`tube_set` (eq. 17 for the ellipsoid). For the
        ellipsoid, ``radius`` may pick another formula of ``(G, W, n)``:
        :func:`tube_radius` or :func:`legacy_tube_radius`.
        """
        return self._tubes(self.gamma(trajectory), directions, radius)

    def input_tubes(self, trajectory: Trajectory, radius: Radius | None = None) -> np.ndarray:
        """Input tube radii ``(N+1, n_u)`` from :math:`[\\Theta\\ \\Phi]`."""
        return self._tubes(self.input_gamma(trajectory), None, radius)

    def output_tubes(self, output: OutputSensitivity, radius: Radius | None = None) -> np.ndarray:
        """Output tube radii ``(N+1, n_y)`` from :math:`[\\Pi_y\\ \\Psi_y]` (eqs. 6, 27)."""
        if output.Pi_y is None:
            raise ValueError("output has no sensitivities: evaluate it on a propagated trajectory")
        return self._tubes(self._join(output.Pi_y, output.Psi_y), None, radius)

    def sample(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` perturbations uniform in :attr:`uncertainty_set` (the γ-ellipsoid by
        default): ``(Δp (count, n_p), Δq0 (count, n_q))``."""
        samples = self.uncertainty_set.sample(rng, count)
        return samples[:, : self.n_p], samples[:, self.n_p :]

    def worst_case(self, trajectory: Trajectory, step: int, direction) -> tuple[np.ndarray, np.ndarray]:
        """The linear worst case along ``direction`` (state space) at grid ``step``.

        Returns ``(Δp, Δq0)``, the extreme point of :attr:`uncertainty_set` for
        :math:`\\Gamma(t_k)^T n` (Ψ included even when tubes leave it out); for the
        ellipsoid :math:`\\sigma^* = W^{1/2}\\Gamma^T n / \\|W^{1/2}\\Gamma^T n\\|`.
        """
        trajectory.require_sensitivities("Uncertainty.worst_case")
        step = as_index("step", step, trajectory.Pi.shape[0])
        G = np.concatenate([trajectory.Pi[step], trajectory.Psi[step]], axis=-1)
        delta = self.uncertainty_set.worst_case(G, direction)
        return delta[: self.n_p], delta[self.n_p :]
