r"""The uncertainty of a closed loop: bounds on :math:`\gamma = (p, q_0)`, the set they
describe, and the tubes they give (paper Sect. III, eqs. 13-18).

:class:`Uncertainty` holds the bounds :math:`\Delta\gamma_{\max}` and the set over
them (the ellipsoid of eq. 13 by default; a box or a superquadric of
:mod:`sensitube.core.sets`), and maps the sensitivities of a :class:`Trajectory`
(:math:`\Gamma = [\Pi\ \Psi]`, :math:`[\Theta\ \Phi]`, :math:`[\Pi_y\ \Psi_y]`) to
state, input and output tubes with the set's support function (eq. 17 for the
ellipsoid, :func:`sensitube.core.tubes.tube_radius`). With ``signals``, a
:class:`~sensitube.BoundedSignal`, the listed parameters are time-varying signals
instead of constants, and their first-order radius adds to every tube.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field, replace

import numpy as np

from ._checks import as_finite_array, as_index, as_nonnegative_vector, as_order
from .product_set import ProductSet
from .sets import Box, Ellipsoid, Superquadric, _as_exponent
from .signals import BoundedSignal
from .trajectory import OutputSensitivity, Trajectory

__all__ = ["SET_KINDS", "Uncertainty", "uncertainty_for"]

#: A radius formula with the signature of :func:`sensitube.core.tubes.tube_radius`.
Radius = Callable[..., np.ndarray]


SET_KINDS = ("ellipsoid", "box", "superquadric")


def _set_kind(name: str, kind) -> str:
    if not isinstance(kind, str) or kind not in SET_KINDS:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, SET_KINDS))}, got {kind!r}")
    return kind


def _second_order(order, trajectory: Trajectory, method: str, field: str):
    """``None`` for ``order=1``; for ``order=2`` the ``(H, columns)`` of ``trajectory``
    (a ValueError that says how to get them when it has none)."""
    if as_order(order) == 1:
        return None
    trajectory.require_second_order(f"Uncertainty.{method}")
    return getattr(trajectory, field), trajectory.hessian_columns


def _read_only_copy(array: np.ndarray) -> np.ndarray:
    copy = np.array(array, dtype=float)
    copy.setflags(write=False)
    return copy


@dataclass(frozen=True)
class Uncertainty:
    r"""Bounds on the uncertain quantities, the set they describe, and the tubes it gives.

    Parameters
    ----------
    parameter_bounds : array (n_p,)
        :math:`\Delta p_{\max}` (>= 0; 0 for an exactly known parameter).
    initial_state_bounds : array (n_q,) or None
        :math:`\Delta q_{0,\max}` (>= 0). ``None`` (default): no initial state is
        uncertain, whatever ``n_q``: the bounds are zeros of the size of the system or
        trajectory it is used with (:meth:`sized`; the tube methods, ``system.tubes``,
        Monte Carlo and worst cases size it themselves).
    include_initial_state : bool
        Whether tubes include :math:`\Psi`. ``False`` gives the tubes of Fig. 2b
        (parameters only). Sampling and worst cases always cover the full set.
    set : {"ellipsoid", "box", "superquadric"}, keyword-only
        The set of :math:`\Delta\gamma = (\Delta p, \Delta q_0)` with semi-axes
        :math:`(\Delta p_{\max}, \Delta q_{0,\max})` (:mod:`sensitube.core.sets`): the paper's
        ellipsoid (eq. 13, the default: every result is as before), the hyperbox of the
        intervals, or the :math:`\ell_p` superquadric with exponent ``p``.
    p : float, keyword-only
        The superquadric's exponent (finite, >= 2); checked whatever ``set`` is.
    initial_state_set : {"ellipsoid", "box", "superquadric"} or None, keyword-only
        ``None`` (default): one set of kind ``set`` over all of γ. Otherwise the
        parameters lie in a set of kind ``set`` and, independently, the initial state
        in one of this kind (a :class:`~sensitube.ProductSet`): the radii add.
    signals : BoundedSignal or None, keyword-only
        Parameters that are unknown signals :math:`|w_j(t)| \le b_j` (a residual wrench),
        not constants. They leave the constant set: their entries of
        ``parameter_bounds`` are set to 0 (so :meth:`sample`, :meth:`worst_case` and
        :attr:`W` ignore them), and every state, input and output tube adds the signal
        radius of :meth:`BoundedSignal.state_radius`, :meth:`~BoundedSignal.input_radius`
        or :meth:`~BoundedSignal.output_radius`. Those need the closed loop: the tube
        methods then take ``system=`` (a ValueError names it when it is missing).

    Notes
    -----
    The bounds are copied and read-only (the object is frozen): for other bounds, make
    another :class:`Uncertainty`, e.g. ``dataclasses.replace(u, parameter_bounds=...)``.

    :math:`\Gamma = [\Pi\ \Psi]` and, for the ellipsoid, :math:`W = \mathrm{diag}(\Delta
    p_{\max}^2, \Delta q_{0,\max}^2)` (Sect. III, end). Every tube is the support
    function of :attr:`tube_set` mapped by the sensitivities (eq. 17 for the ellipsoid),
    plus, with ``signals``, the signal radius: the radii of independent constant and
    time-varying quantities add (the support function of a Minkowski sum).
    """

    parameter_bounds: np.ndarray
    initial_state_bounds: np.ndarray | None = None
    include_initial_state: bool = True
    _: KW_ONLY
    set: str = "ellipsoid"
    p: float = 4.0
    initial_state_set: str | None = None
    signals: BoundedSignal | None = None
    _sets: tuple = field(init=False, repr=False, compare=False)
    _sized: dict = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self):

        p = as_finite_array("parameter_bounds", self.parameter_bounds).reshape(-1)
        object.__setattr__(self, "parameter_bounds", as_nonnegative_vector("parameter_bounds", p, p.size))
        if self.initial_state_bounds is not None:
            q = as_finite_array("initial_state_bounds", self.initial_state_bounds).reshape(-1)
            object.__setattr__(self, "initial_state_bounds",
                               as_nonnegative_vector("initial_state_bounds", q, q.size))
        _set_kind("set", self.set)
        if self.initial_state_set is not None:
            _set_kind("initial_state_set", self.initial_state_set)
        object.__setattr__(self, "p", _as_exponent(self.p))
        if self.signals is not None:
            if not isinstance(self.signals, BoundedSignal):
                raise TypeError(f"signals must be a BoundedSignal or None, got "
                                f"{type(self.signals).__name__}")
            if max(self.signals.parameters) >= p.size:
                raise ValueError(f"signals: parameters {list(self.signals.parameters)} must "
                                 f"be indices into parameter_bounds ({p.size} entries)")
            constant = self.parameter_bounds.copy()
            constant[list(self.signals.parameters)] = 0.0  # they leave the constant set
            object.__setattr__(self, "parameter_bounds", constant)
        # The sets below are built from the bounds once: the bounds are this object's
        # own copies, read-only, so that neither an edit in place nor an edit of the
        # caller's array can leave the sets (and state_tubes) stale while W and
        # ClosedLoopSystem.tubes see the new bounds.
        object.__setattr__(self, "parameter_bounds", _read_only_copy(self.parameter_bounds))
        if self.initial_state_bounds is None:  # sized where it is used (see sized)
            object.__setattr__(self, "_sets", None)
            return
        object.__setattr__(self, "initial_state_bounds",
                           _read_only_copy(self.initial_state_bounds))
        object.__setattr__(self, "_sets", (self._make_set(True), self._make_set(False)))

    def __setstate__(self, state):  # unpickled arrays are writeable again
        self.__dict__.update(state)
        for name in ("parameter_bounds", "initial_state_bounds"):
            if self.__dict__[name] is not None:
                self.__dict__[name] = _read_only_copy(self.__dict__[name])

    @property
    def is_sized(self) -> bool:
        """Whether the number of initial states is known (``initial_state_bounds`` given)."""
        return self.initial_state_bounds is not None

    def sized(self, n_q: int) -> "Uncertainty":
        """This uncertainty for a system of ``n_q`` states: itself when its
        ``initial_state_bounds`` are given, else the same bounds with
        ``initial_state_bounds`` zeros ``(n_q,)`` (no initial state is uncertain; made
        once per ``n_q``)."""
        if self.is_sized:
            return self
        n_q = int(n_q)
        if n_q not in self._sized:
            self._sized[n_q] = replace(self, initial_state_bounds=np.zeros(n_q))
        return self._sized[n_q]

    def _for(self, trajectory: Trajectory | None = None, rows=None) -> "Uncertainty":
        """Sized against a propagated trajectory's ``Psi`` (or the initial-state columns
        ``rows`` of an output's ``Psi_y``); itself when already sized."""
        if self.is_sized:
            return self
        source = rows if rows is not None else getattr(trajectory, "Psi", None)
        if source is None:
            return self
        return self.sized(np.shape(source)[-1])

    def _require_size(self, what: str) -> None:
        if not self.is_sized:
            raise ValueError(
                f"Uncertainty.{what} needs the number of initial states, but "
                f"initial_state_bounds is None: use uncertainty.sized(n_q) (ClosedLoopSystem"
                f".tubes, the tube methods, Monte Carlo and worst cases size it themselves)")

    def _kind_set(self, kind: str, semi_axes: np.ndarray):
        if kind == "ellipsoid":
            return Ellipsoid(semi_axes)
        if kind == "box":
            return Box(semi_axes)
        return Superquadric(semi_axes, self.p)

    def _make_set(self, full: bool, columns: np.ndarray | None = None):
        """:attr:`uncertainty_set` (``full``) or :attr:`tube_set`, or that set over the
        columns ``columns`` of γ alone (sorted, parameters first)."""
        semi_axes = self.semi_axes if columns is None else self.semi_axes[columns]
        parameters = self.n_p if columns is None else int(np.count_nonzero(columns < self.n_p))
        if not full and not self.include_initial_state:
            return self._kind_set(self.set, semi_axes[:parameters])
        if self.initial_state_set is None:
            return self._kind_set(self.set, semi_axes)
        return ProductSet(self._kind_set(self.set, semi_axes[:parameters]),
                          self._kind_set(self.initial_state_set, semi_axes[parameters:]))

    @property
    def n_p(self) -> int:
        return self.parameter_bounds.size

    @property
    def n_q(self) -> int | None:
        """The number of initial-state bounds (``None`` while not :meth:`sized`)."""
        return None if self.initial_state_bounds is None else self.initial_state_bounds.size

    @property
    def semi_axes(self) -> np.ndarray:
        """:math:`\\Delta\\gamma_{\\max} = (\\Delta p_{\\max}, \\Delta q_{0,\\max})`."""
        self._require_size("semi_axes")
        return np.concatenate([self.parameter_bounds, self.initial_state_bounds])

    @property
    def W(self) -> np.ndarray:
        """Diagonal of the ellipsoid's W for the tubes (initial-state entries dropped when
        excluded). It describes the set only for ``set="ellipsoid"``."""
        if self.include_initial_state:
            self._require_size("W")
            return self.semi_axes**2
        return self.parameter_bounds**2

    @property
    def uncertainty_set(self):
        """The set of the full :math:`\\Delta\\gamma = (\\Delta p, \\Delta q_0)`, for
        :meth:`sample`, :meth:`worst_case` and :func:`sensitube.nonlinear_worst_case`."""
        self._require_size("uncertainty_set")
        return self._sets[0]

    @property
    def tube_set(self):
        """The set whose support function the tubes are: :attr:`uncertainty_set`, or
        its parameter part when ``include_initial_state`` is ``False``."""
        self._require_size("tube_set")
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

    def _tubes(self, G: np.ndarray, directions, radius: Radius | None,
               signal_radius: Callable[[], np.ndarray] | None = None,
               second_order: tuple | None = None) -> np.ndarray:
        """Every tube of this class: the support function of :attr:`tube_set` mapped by
        the sensitivities ``G`` of the constant quantities (or an explicit ellipsoid
        ``radius`` formula of ``(G, W, n)``), plus, for ``second_order = (H, columns)``,
        the set's bound on the second-order term (:meth:`_second_order_radius`), plus
        ``signal_radius()``, the bounded signals' radius of the same rows, when
        :attr:`signals` is set."""
        if second_order is not None and radius is not None:
            raise ValueError("radius= takes a first-order formula; with order=2 leave it out "
                             "(the set's own radius is used)")
        if radius is None:
            constant = self.tube_set.radius(G, directions)
            if second_order is not None:
                constant = constant + self._second_order_radius(*second_order, directions)
        elif self.set != "ellipsoid" or self.initial_state_set is not None:
            raise ValueError(f"radius= takes a formula of the ellipsoid's W, but set = "
                             f"{self.set!r}: leave radius out to use the set's own radius")
        else:
            constant = radius(G, self.W, directions)
        if self.signals is None:
            return constant
        return constant + signal_radius()

    def _second_order_radius(self, H: np.ndarray, columns: np.ndarray, directions) -> np.ndarray:
        r"""The bound on the second-order term of the tubes,
        :math:`\tfrac12 \max_{\Delta\gamma} |\Delta\gamma^T H_n \Delta\gamma|` over
        :attr:`tube_set` (:meth:`UncertaintySet.second_order_radius`), from the
        second-order sensitivities ``H (..., rows, m, m)`` over the γ columns
        ``columns (m,)`` (those of the trajectory); a ValueError when a quantity with a
        non-zero bound in the tubes has no second-order sensitivity."""
        tube_set, kept = self._second_order_set(columns)
        if kept is not None:
            H = H[..., kept, :][..., kept]
        return tube_set.second_order_radius(H, directions)

    def _packed_second_order_radius(self, packed: np.ndarray, columns: np.ndarray, rows: int,
                                    submit=None, parts: int = 1) -> np.ndarray:
        """:meth:`_second_order_radius` (one bound per row) from packed Hessians ``(...,
        R, m (m + 1) / 2)`` of the first ``rows`` rows
        (:meth:`UncertaintySet.packed_second_order_radius`), ``columns`` as the tubes
        take them (sorted, every bounded one)."""
        tube_set, kept = self._second_order_set(columns)
        if kept is not None:
            raise ValueError("packed Hessians must be over the tubes' columns, sorted")
        return tube_set.packed_second_order_radius(packed, rows, submit, parts)

    def _second_order_set(self, columns: np.ndarray):
        """``(set, kept)``: :attr:`tube_set` over the γ columns ``columns`` of some
        second-order sensitivities, and the indices of those columns it takes, in its
        order (``None``: all, as they are)."""
        bounded = np.flatnonzero(self.semi_axes > 0)
        kept = np.arange(columns.size)
        if not self.include_initial_state:
            kept = kept[columns < self.n_p]
            bounded = bounded[bounded < self.n_p]
        missing = np.setdiff1d(bounded, columns[kept])
        if missing.size:
            raise ValueError(
                f"the trajectory's second-order sensitivities leave out the γ columns "
                f"{missing.tolist()}, which have non-zero bounds: propagate with order=2 and "
                f"parameters=, initial_states= covering them (e.g. parameter_bounds > 0)")
        kept = kept[np.argsort(columns[kept], kind="stable")]
        tube_set = self._make_set(False, columns[kept])
        return tube_set, (None if np.array_equal(kept, np.arange(columns.size)) else kept)

    def _require_system(self, system, method: str):
        if self.signals is not None and system is None:
            raise ValueError(f"Uncertainty.{method}: system must be given (the closed loop of "
                             f"the trajectory) when signals are set")

    def gamma(self, trajectory: Trajectory) -> np.ndarray:
        """:math:`\\Gamma = [\\Pi\\ \\Psi]` ``(N+1, n_q, n_p + n_q)`` (or Π alone)."""
        self = self._for(trajectory)
        self._check(trajectory, "Uncertainty.gamma")
        return self._join(trajectory.Pi, trajectory.Psi)

    def input_gamma(self, trajectory: Trajectory) -> np.ndarray:
        """:math:`[\\Theta\\ \\Phi]` ``(N+1, n_u, n_p + n_q)`` (or Θ alone)."""
        self = self._for(trajectory)
        self._check(trajectory, "Uncertainty.input_gamma")
        return self._join(trajectory.Theta, trajectory.Phi)

    def state_tubes(self, trajectory: Trajectory, directions=None,
                    radius: Radius | None = None, *, system=None, order: int = 1) -> np.ndarray:
        """State tube radii ``(N+1, n_q)`` (eq. 18), or along ``directions``.

        ``order=2`` adds to the first-order radius the set's bound on the second-order
        term, :math:`\\tfrac12\\max|\\Delta\\gamma^T H_n \\Delta\\gamma|` with
        :math:`H_n = \\sum_i n_i\\,\\partial^2 q_i/\\partial\\gamma^2` (docs/second_order.md);
        it needs a trajectory of ``propagate(..., order=2)`` (a ValueError says so).

        By default the radius of :attr:`tube_set` (eq. 17 for the ellipsoid). For the
        ellipsoid, ``radius`` may pick another formula of ``(G, W, n)``:
        :func:`tube_radius` or :func:`legacy_tube_radius`. With :attr:`signals`,
        ``system`` (the :class:`~sensitube.ClosedLoopSystem` that propagated
        ``trajectory``) is required and :meth:`BoundedSignal.state_radius` is added;
        ``directions`` is, as for the set's radius, one ``(n_q,)`` direction or ``(D, n_q)``
        directions at every time (result ``(N+1, D)``).
        """
        self = self._for(trajectory)
        self._require_system(system, "state_tubes")
        second = _second_order(order, trajectory, "state_tubes", "state_hessian")
        return self._tubes(self.gamma(trajectory), directions, radius,
                           lambda: self._signal_state_radius(system, trajectory, directions),
                           second)

    def _signal_state_radius(self, system, trajectory: Trajectory, directions) -> np.ndarray:
        if directions is None:
            return self.signals.state_radius(system, trajectory)
        n = np.asarray(directions, dtype=float)
        if n.ndim == 1:
            return self.signals.state_radius(system, trajectory, n)
        C = np.zeros((n.shape[0], system.n_x))  # (D, n_q): the same D directions at every time
        C[:, : system.n_q] = n
        return self.signals.radius(system, trajectory, C)

    def input_tubes(self, trajectory: Trajectory, radius: Radius | None = None, *,
                    system=None, order: int = 1) -> np.ndarray:
        """Input tube radii ``(N+1, n_u)`` from :math:`[\\Theta\\ \\Phi]`, plus
        :meth:`BoundedSignal.input_radius` with :attr:`signals` (``system`` required);
        ``order=2`` as in :meth:`state_tubes`, with :math:`\\partial^2 u/\\partial\\gamma^2`."""
        self = self._for(trajectory)
        self._require_system(system, "input_tubes")
        second = _second_order(order, trajectory, "input_tubes", "input_hessian")
        return self._tubes(self.input_gamma(trajectory), None, radius,
                           lambda: self.signals.input_radius(system, trajectory), second)

    def output_tubes(self, output: OutputSensitivity, radius: Radius | None = None, *,
                     system=None, trajectory: Trajectory | None = None,
                     output_function: Callable | None = None, order: int = 1) -> np.ndarray:
        """Output tube radii ``(N+1, n_y)`` from :math:`[\\Pi_y\\ \\Psi_y]` (eqs. 6, 27).

        ``order=2`` as in :meth:`state_tubes`, with the output's second-order
        sensitivities (``output.hessian``, from :func:`~sensitube.output_sensitivity` of a
        trajectory of ``propagate(..., order=2)``).

        With :attr:`signals`, :meth:`BoundedSignal.output_radius` is added; it needs
        ``system``, the ``trajectory`` the output was evaluated on and the traceable
        ``output_function(q, p)`` that gave ``output``.
        """
        if output.Pi_y is None:
            raise ValueError("output has no sensitivities: evaluate it on a propagated trajectory")
        self = self._for(rows=output.Psi_y)
        self._require_system(system, "output_tubes")
        if self.signals is not None and (trajectory is None or output_function is None):
            raise ValueError("Uncertainty.output_tubes: trajectory and output_function must "
                             "be given when signals are set")
        second = None
        if as_order(order) == 2:
            if output.hessian is None:
                raise ValueError("output_tubes with order=2 needs the output's second-order "
                                 "sensitivities: evaluate output_sensitivity on a trajectory "
                                 "of system.propagate(..., order=2)")
            second = (output.hessian, output.hessian_columns)
        return self._tubes(self._join(output.Pi_y, output.Psi_y), None, radius,
                           lambda: self.signals.output_radius(system, trajectory,
                                                              output_function), second)

    def sample(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` perturbations uniform in :attr:`uncertainty_set` (the γ-ellipsoid by
        default): ``(Δp (count, n_p), Δq0 (count, n_q))``; it needs the bounds sized
        (:meth:`sized`)."""
        samples = self.uncertainty_set.sample(rng, count)
        return samples[:, : self.n_p], samples[:, self.n_p :]

    def worst_case(self, trajectory: Trajectory, step: int, direction) -> tuple[np.ndarray, np.ndarray]:
        """The linear worst case along ``direction`` (state space) at grid ``step``.

        Returns ``(Δp, Δq0)``, the extreme point of :attr:`uncertainty_set` for
        :math:`\\Gamma(t_k)^T n` (Ψ included even when tubes leave it out); for the
        ellipsoid :math:`\\sigma^* = W^{1/2}\\Gamma^T n / \\|W^{1/2}\\Gamma^T n\\|`.
        """
        trajectory.require_sensitivities("Uncertainty.worst_case")
        self = self._for(trajectory)
        step = as_index("step", step, trajectory.Pi.shape[0])
        G = np.concatenate([trajectory.Pi[step], trajectory.Psi[step]], axis=-1)
        delta = self.uncertainty_set.worst_case(G, direction)
        return delta[: self.n_p], delta[self.n_p :]


def uncertainty_for(uncertainty, system) -> Uncertainty:
    """``uncertainty`` sized for ``system`` (:meth:`Uncertainty.sized`), or a TypeError /
    ValueError naming the argument when it is not an :class:`Uncertainty` of the
    system's ``n_p`` parameters and ``n_q`` states."""
    if not isinstance(uncertainty, Uncertainty):
        raise TypeError(f"uncertainty must be an Uncertainty, got {type(uncertainty).__name__}")
    uncertainty = uncertainty.sized(system.n_q)
    if (uncertainty.n_p, uncertainty.n_q) != (system.n_p, system.n_q):
        raise ValueError(f"uncertainty has {uncertainty.n_p} parameter and {uncertainty.n_q} "
                         f"initial-state bounds, but the system has n_p = {system.n_p} and "
                         f"n_q = {system.n_q}")
    return uncertainty
