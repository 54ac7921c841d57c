r"""Residual dynamics: bounds from the momentum observer and the flights of Sect. V-B
(Fig. 3): :func:`calibrate`, :func:`compare_flights` and :func:`run_residual`.

A truth model plays the robot (:func:`sensitube.robots.truths.truth_model`, through
:class:`~sensitube.studies.residual_setup.ResidualSetup`): calibration flights give the
bound on each component of :math:`W_{residual}` (eq. 24) as the largest estimate of the
momentum observer, and the test flights, with the controller's mass off, are compared
with three position tubes (W_residual a constant parameter, Fig. 3a; without it,
Fig. 3b; W_residual a bounded signal). The pipeline, the controller-mass versus
plant-mass bound, what the tubes can and cannot promise and the seeding are described in
``docs/residual.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..core.campaign import Perturbations, simulate_batches, within_tube
from ..core.sampling import sample_ellipsoid
from ..core.signals import BoundedSignal
from ..robots import get_robot
from ..robots.truths import truth_model
from .execution import ExecutionOptions, execution_options
from .input_limits import input_limit_report
from .residual_config import ResidualConfig
from .residual_setup import ResidualSetup, residual_defaults

__all__ = [
    "DEFAULT_CALIBRATION",
    "DEFAULT_FLIGHT",
    "DEFAULT_MASS_OFFSETS",
    "DEFAULT_SETTINGS",
    "Calibration",
    "FlightSettings",
    "FlightResult",
    "ResidualConfig",
    "ResidualResult",
    "calibrate",
    "compare_flights",
    "hand_over_residual_bounds",
    "identified_residual_bounds",
    "flight_tubes",
    "identify_residual_bounds",
    "residual_signal",
    "run_residual",
]

#: The defaults of the registry's default robot (the Tilthex, Sect. V-B:
#: :meth:`~sensitube.robots.base.ResidualRobot.residual_defaults`), those of the
#: functions below when they are given no robot.
_DEFAULTS = residual_defaults(get_robot())
#: Calibration trajectories [x, y, z, roll, pitch, yaw] (m, rad): other directions,
#: heights and yaw turns than the test flight, at similar speeds.
DEFAULT_CALIBRATION = _DEFAULTS.calibration
#: The test flight of Fig. 3 (the paper does not give its trajectory).
DEFAULT_FLIGHT = _DEFAULTS.flight
#: Controller mass offsets of the five flights (kg), Sect. V-B.
DEFAULT_MASS_OFFSETS = _DEFAULTS.mass_offsets
#: The tubes' plant-mass bound (kg): the plant equivalent of -150 g in the controller,
#: m_n 0.15 / (m_n - 0.15) = 161.5 g, the largest of the flown offsets (see below).
DEFAULT_MASS_BOUND = _DEFAULTS.mass_bound

DEFAULT_DURATION = _DEFAULTS.duration
DEFAULT_HOLD = _DEFAULTS.hold
DEFAULT_DT = _DEFAULTS.dt
DEFAULT_GAIN = _DEFAULTS.observer_gain
DEFAULT_INITIAL_POSITION = _DEFAULTS.initial_position
DEFAULT_REPEATS = 2
DEFAULT_SEED = 2024

_TOLERANCE = 1e-9
_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class FlightSettings:
    """What every flight of the study shares (SI units).

    ``duration`` is the reference's ``T`` (s), flown for ``hold`` s more at the goal;
    ``dt`` the RK4 step and observer sample time (s); ``observer_gain`` :math:`K_O`
    (1/s); ``initial_position`` the bound on each initial-position component (m; rad on
    each joint of an arm), used for the tubes and for drawing the flights' initial
    offsets; ``truth`` the simulated robot (default: the robot's
    :func:`~sensitube.robots.truths.truth_model`);
    ``robot`` the :class:`~sensitube.robots.base.Robot` (default: the registry's default
    robot, :func:`sensitube.robots.get_robot`, with ``gains`` when given, of the type of
    its own; a given robot brings its own gains, and ``gains`` becomes them), the same
    controller in the truth's loop and the tubes'; ``compile`` for every closed loop.
    """

    duration: float = DEFAULT_DURATION
    hold: float = DEFAULT_HOLD
    dt: float = DEFAULT_DT
    observer_gain: float = DEFAULT_GAIN
    initial_position: float = DEFAULT_INITIAL_POSITION
    truth: object = None
    gains: object = None
    robot: object = None
    compile: bool | None = None

    def __post_init__(self):
        for name in ("duration", "dt", "observer_gain"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("hold", "initial_position"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.robot is None:
            robot = get_robot()
            if self.gains is not None:
                if not isinstance(self.gains, type(robot.gains)):
                    raise TypeError(f"gains must be {type(robot.gains).__name__}, got "
                                    f"{type(self.gains).__name__}")
                robot = dataclasses.replace(robot, gains=self.gains)
            object.__setattr__(self, "robot", robot)
        object.__setattr__(self, "gains", self.robot.gains)
        if self.truth is None:
            object.__setattr__(self, "truth", truth_model(self.robot))
        for member in ("closed_loop", "initial_state", "measured", "residual", "as_dict"):
            if not callable(getattr(self.truth, member, None)):
                raise TypeError(f"truth must be a truth model (a TruthPlant), got "
                                f"{type(self.truth).__name__}")
        total = self.duration + self.hold
        if self.n_steps < 2 or abs(self.n_steps * self.dt - total) > 1e-9 * total:
            raise ValueError(f"duration + hold = {total} s must be a whole number (>= 2) of "
                             f"steps dt = {self.dt} s")

    @property
    def n_steps(self) -> int:
        return int(round((self.duration + self.hold) / self.dt))

    @cached_property
    def setup(self) -> ResidualSetup:
        """The robot, its truth and their closed loops (:class:`ResidualSetup`)."""
        return ResidualSetup(self.robot, self.truth, compile=self.compile)

    def reference(self, trajectory: dict):
        """The rest-to-rest reference of ``{"start": pose, "goal": pose}``."""
        return self.setup.reference(trajectory, self.duration)

    def truth_system(self):
        """The truth in closed loop with the nominal controller at these gains."""
        return self.setup.truth_system()

    def nominal_system(self, residual_wrench: bool = False):
        """The nominal robot in closed loop at these gains (with the residual parameters
        when ``residual_wrench``)."""
        return self.setup.nominal_system(residual_wrench)


DEFAULT_SETTINGS = FlightSettings()


def _offsets(rng: np.random.Generator, bound: float, count: int, size: int = 3) -> np.ndarray:
    """``count`` initial-position offsets ``(count, size)`` uniform in the ball of ``bound``."""
    return sample_ellipsoid(rng, np.full(size, bound), count)


@dataclass(frozen=True)
class Calibration:
    """The calibration flights and the bounds they give.

    ``estimates[j]`` and ``true[j]`` are ``(repeats, N+1, n_w)`` for trajectory ``j``
    (observer output and the truth's actual residual); ``bounds (n_w,)``;
    ``saturated_fraction[j]`` per flight, the share of grid times with a commanded
    input outside the actuator range; ``nominal_inputs[j]`` the
    :func:`~sensitube.studies.input_limits.input_limit_report` of trajectory ``j`` flown by the
    nominal model from its start; ``names`` and ``units`` those of the residual.
    """

    t: np.ndarray
    trajectories: tuple[dict, ...]
    initial_offsets: tuple[np.ndarray, ...]
    estimates: tuple[np.ndarray, ...]
    true: tuple[np.ndarray, ...]
    bounds: np.ndarray
    saturated_fraction: tuple[list, ...] = ()
    nominal_inputs: tuple[dict, ...] = ()
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()


def _fly(settings: FlightSettings, trajectory: dict, d_q0: np.ndarray, p_plant: np.ndarray,
         p_controller: np.ndarray, scheduler, advance):
    """Truth flights of ``trajectory`` from its start offset by ``d_q0 (B, k)`` on the
    initial-position rows, plants ``p_plant (B, n_p)`` and controllers
    ``p_controller (B, n_p)``; returns truth ``q (B, N+1, n_q)`` and ``u (B, N+1, n_u)``."""
    setup = settings.setup
    count = d_q0.shape[0]
    starts = np.tile(setup.start_state(trajectory["start"]), (count, 1))
    starts[:, setup.initial_rows] += d_q0
    runs = Perturbations(setup.truth.initial_state(setup.robot, starts), p_plant, p_controller)
    return simulate_batches(setup.truth_system(), runs, settings.reference(trajectory),
                            settings.dt, settings.n_steps, scheduler=scheduler, advance=advance)


def _input_report(setup: ResidualSetup, name: str, t, u, tube=None) -> dict:
    lower, upper = setup.robot.input_bounds()
    return input_limit_report(name, t, u, lower, upper, tube=tube, unit=setup.robot.input_unit)


def calibrate(
    seed: int = DEFAULT_SEED,
    *,
    settings: FlightSettings = DEFAULT_SETTINGS,
    calibration=DEFAULT_CALIBRATION,
    repeats: int = DEFAULT_REPEATS,
    velocity_noise: float = 0.0,
    angular_velocity_noise: float = 0.0,
    scheduler: str | None = None,
    advance: Callable[[int], None] = lambda n: None,
) -> Calibration:
    """Fly the calibration trajectories on the truth and run the observer on them.

    Each entry of ``calibration`` (``{"start": pose, "goal": pose}``, poses of the
    robot, for the Tilthex ``[x, y, z, roll, pitch, yaw]``) is flown ``repeats`` times
    with the nominal controller, from initial positions offset uniformly in the ball of
    radius ``settings.initial_position``. The observer sees the velocities with white
    Gaussian noise of standard deviation ``velocity_noise`` (m/s; rad/s on an arm's
    joints) and ``angular_velocity_noise`` (rad/s, the body rates of a flying robot)
    added, and the commanded inputs.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if not calibration:
        raise ValueError("calibration must list at least one trajectory")
    for name, value in (("velocity_noise", velocity_noise),
                        ("angular_velocity_noise", angular_velocity_noise)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    setup = settings.setup
    # Flight i of trajectory j draws its initial offset and its measurement noise from
    # its own stream, child (j, i) of the seed: the first k flights of a trajectory are
    # the same whatever ``repeats`` is.
    streams = np.random.SeedSequence(seed).spawn(2)[0].spawn(len(calibration))
    p = setup.nominal_parameters()
    velocity = setup.robot.velocity_rows
    twist = setup.robot.twist_rows
    angular = slice(velocity.stop, twist.stop)  # the body rates of a flying robot
    estimates, actual, offsets, saturated, inputs = [], [], [], [], []
    nominal_system = settings.nominal_system()
    for j, trajectory in enumerate(calibration):
        nominal = nominal_system.simulate(setup.start_state(trajectory["start"]), p,
                                          settings.reference(trajectory), settings.dt,
                                          settings.n_steps)
        inputs.append(_input_report(setup, f"residual calibration trajectory {j + 1}",
                                    nominal.t, nominal.u))
        flights = [np.random.default_rng(child) for child in streams[j].spawn(repeats)]
        d_q0 = np.array([_offsets(rng, settings.initial_position, 1, setup.initial_size)[0]
                         for rng in flights])
        q, u = _fly(settings, trajectory, d_q0, np.tile(p, (repeats, 1)),
                    np.tile(p, (repeats, 1)), scheduler, advance)
        measured = setup.truth.measured(q).copy()
        for i, rng in enumerate(flights):
            measured[i, :, velocity] += velocity_noise * rng.standard_normal(
                measured[i, :, velocity].shape)
            measured[i, :, angular] += (angular_velocity_noise
                                        * rng.standard_normal(measured[i, :, angular].shape))
        saturated.append([_saturated_fraction(setup, run) for run in u])
        estimates.append(setup.observe(measured, u, settings.dt, settings.observer_gain, p))
        actual.append(setup.true_residual(q, u, p))
        offsets.append(d_q0)
    bounds = np.max([np.abs(e).max(axis=(0, 1)) for e in estimates], axis=0)
    return Calibration(t=settings.dt * np.arange(settings.n_steps + 1),
                       trajectories=tuple(dict(f) for f in calibration),
                       initial_offsets=tuple(offsets), estimates=tuple(estimates),
                       true=tuple(actual), bounds=bounds, saturated_fraction=tuple(saturated),
                       nominal_inputs=tuple(inputs), names=setup.residual_names,
                       units=setup.residual_units)


def identify_residual_bounds(seed: int = DEFAULT_SEED, *,
                             settings: FlightSettings = DEFAULT_SETTINGS,
                             **options) -> np.ndarray:
    """Bounds ``(6,)`` on ``W_residual`` (N, N, N, N m, N m, N m): force in the world
    frame, torque in the body frame, the layout of ``tilthex.uncertainty(residual_wrench=)``
    (another robot's ``settings``: its residual's layout).

    Deterministic for a seed. ``options`` are those of :func:`calibrate`; the defaults
    fly the four :data:`DEFAULT_CALIBRATION` trajectories twice each (3 s + 1 s hold at
    dt = 0.01 s, K_O = 20 1/s, initial offsets within 5 mm, no measurement noise),
    about half a second of computation.
    """
    return calibrate(seed, settings=settings, **options).bounds


def identified_residual_bounds(seed: int, robot=None) -> tuple[np.ndarray, str]:
    """The W_residual bounds a study that is given none uses, and where they come from
    (for ``summary.json``): :func:`identify_residual_bounds` with ``seed`` on the
    default settings for the default robot (``robot`` ``None`` or of its name), else on
    ``robot``'s truth model with its default calibration flights
    (:func:`~sensitube.studies.residual_setup.residual_defaults`)."""
    if robot is None or robot.name == DEFAULT_SETTINGS.robot.name:
        return identify_residual_bounds(seed=seed), \
            f"sensitube.studies.residual.identify_residual_bounds(seed={seed})"
    defaults = residual_defaults(robot)
    settings = FlightSettings(duration=defaults.duration, hold=defaults.hold, dt=defaults.dt,
                              observer_gain=defaults.observer_gain,
                              initial_position=defaults.initial_position, robot=robot)
    return identify_residual_bounds(seed=seed, settings=settings,
                                    calibration=defaults.calibration), \
        (f"sensitube.studies.residual.identify_residual_bounds(seed={seed}) on the "
         f"{robot.name}'s truth model, its default calibration flights")


def hand_over_residual_bounds(plan_config, residual_bounds):
    """``plan_config`` (a plan or MPC configuration with ``uncertainty.residual_wrench``)
    with the W_residual bounds a residual study identified, unless it names its own:
    one calibration for a whole run of studies (the demo), so the plan's tubes and the
    report's bounds are the same numbers."""
    if plan_config.uncertainty.residual_wrench is not None:
        return plan_config
    return plan_config.replace(uncertainty=plan_config.uncertainty.replace(
        residual_wrench=[float(b) for b in residual_bounds]))


# --------------------------------------------------------------------------- flights
def _ratio(deviation: np.ndarray, radius: np.ndarray) -> np.ndarray:
    positive = radius > 1e-12
    return np.where(positive, deviation / np.where(positive, radius, 1.0), np.nan)


@dataclass(frozen=True)
class FlightResult:
    """The test flights against the tubes.

    ``nominal (N+1, 3)``: the nominal position (m); ``deviation (F, N+1, 3)``: flight
    position minus the nominal (m); ``tubes`` maps ``"with_residual"``,
    ``"without_residual"`` and ``"time_varying_residual"`` to ``(N+1, 3)`` radii (m);
    ``residual_only_tube`` and ``signal_only_tube``: the radius of W_residual alone as a
    constant parameter and as a bounded signal; ``estimates (F, N+1, n_w)``: the
    observer on each test flight; ``true_residual (F, N+1, n_w)``: the truth's actual
    residual; ``nominal_inputs``: :func:`~sensitube.studies.input_limits.input_limit_report`
    of the nominal flight.
    """

    t: np.ndarray
    nominal: np.ndarray
    deviation: np.ndarray
    tubes: dict
    residual_only_tube: np.ndarray
    signal_only_tube: np.ndarray
    estimates: np.ndarray
    true_residual: np.ndarray
    nominal_inputs: dict
    flights: list


def residual_signal(bounds, setup: ResidualSetup | None = None) -> BoundedSignal:
    r"""W_residual as a bounded signal, :math:`|W_j(t)| \le b_j`, on the residual
    parameters of ``setup``'s ``nominal_system(True)`` (default: those of the default
    settings' robot, :data:`DEFAULT_SETTINGS`; :class:`~sensitube.BoundedSignal`)."""
    setup = DEFAULT_SETTINGS.setup if setup is None else setup
    return BoundedSignal(list(setup.residual_indices), bounds)


def _gamma_norm(mass_offset, mass_bound, initial_offset, initial_bound) -> float | None:
    """:math:`\\|\\sigma\\|` of the known part of a flight's perturbation (plant-equivalent
    mass and initial position; W_residual is unknown): above 1, the flight lies outside
    the gamma-ellipsoid the tubes are built for. ``None`` where a zero bound is exceeded."""
    parts = [(mass_offset, mass_bound)] + [(d, initial_bound) for d in initial_offset]
    total = 0.0
    for value, bound in parts:
        if bound > 0:
            total += (value / bound) ** 2
        elif abs(value) > 0:
            return None
    return float(np.sqrt(total))


def flight_tubes(bounds, *, settings: FlightSettings = DEFAULT_SETTINGS,
                 flight=DEFAULT_FLIGHT, mass_bound: float = DEFAULT_MASS_BOUND):
    """The nominal flight and its position tubes.

    Returns ``(nominal, tubes, residual_only, signal_only, input_tube)``: the propagated
    nominal :class:`~sensitube.Trajectory` (with the residual parameters); a dict of
    ``(N+1, 3)`` radii (m): ``with_residual`` (Fig. 3a, W_residual a constant parameter
    in the ellipsoid), ``without_residual`` (Fig. 3b) and ``time_varying_residual``, the
    tube of the set the flights are drawn from: the mass in its interval, the initial
    position in its ball, W_residual a bounded signal (:func:`residual_signal`), each
    independent of the others. The support function of that product of sets is the sum
    of theirs, so the radius is the sum of the three; the paper's tubes take one
    ellipsoid over all the constants instead, which a flight with the mass at its bound
    *and* an initial offset leaves (``known_gamma_norm > 1``). Also returned: the
    radius of W_residual alone as a constant and as a signal, and the input tube
    ``(N+1, n_u)`` of the last kind.
    """
    if not (np.isfinite(mass_bound) and mass_bound >= 0):
        raise ValueError(f"mass_bound must be a finite number >= 0 (kg), got {mass_bound!r}")
    setup = settings.setup
    zeros = np.zeros(len(setup.residual_names))
    system = settings.nominal_system(residual_wrench=True)
    nominal = system.propagate(setup.start_state(flight["start"]),
                               setup.nominal_parameters(True), settings.reference(flight),
                               settings.dt, settings.n_steps)
    bound_q0 = settings.initial_position
    tube = setup.position_tube
    mass_only = setup.uncertainty(mass_bound, zeros, 0.0)
    initial_only = setup.uncertainty(0.0, zeros, bound_q0)
    signal = residual_signal(bounds, setup)
    signal_only = setup.signal_position_radius(signal, nominal)
    tubes = {"with_residual": tube(setup.uncertainty(mass_bound, bounds, bound_q0), nominal),
             "without_residual": tube(setup.uncertainty(mass_bound, zeros, bound_q0), nominal),
             "time_varying_residual": (tube(mass_only, nominal) + tube(initial_only, nominal)
                                       + signal_only)}
    input_tube = (mass_only.input_tubes(nominal) + initial_only.input_tubes(nominal)
                  + signal.input_radius(system, nominal))
    residual_only = tube(setup.uncertainty(0.0, bounds, 0.0), nominal)
    return nominal, tubes, residual_only, signal_only, input_tube


def _saturated_fraction(setup: ResidualSetup, u: np.ndarray) -> float:
    """Fraction of grid times at which a commanded input leaves the actuator range (the
    truth clips it, where it models the actuators; the tubes know nothing of it)."""
    lower, upper = setup.robot.input_bounds()
    return float(np.any((u < lower) | (u > upper), axis=-1).mean())


def _flight_row(t, deviation, tubes, estimate, true, bounds) -> dict:
    row = {}
    for kind, radius in tubes.items():
        ratio = _ratio(np.abs(deviation), radius)
        k, axis = np.unravel_index(np.nanargmax(ratio), ratio.shape)
        within = within_tube(deviation, radius)
        row[f"inside_{kind}"] = bool(within.all())
        row[f"worst_ratio_{kind}"] = float(ratio[k, axis])
        row[f"worst_{kind}_at"] = {"t_s": float(t[k]), "axis": _AXES[axis]}
        row[f"fraction_of_points_inside_{kind}"] = float(within.all(axis=1).mean())
        row[f"max_excess_{kind}_m"] = float(max(0.0, (np.abs(deviation) - radius).max()))
    row["max_abs_deviation_m"] = np.abs(deviation).max(axis=0).tolist()
    row["max_abs_residual_estimate"] = np.abs(estimate).max(axis=0).tolist()
    row["residual_estimate_within_bounds"] = bool(
        np.all(np.abs(estimate) <= bounds * (1 + _TOLERANCE) + 1e-12))
    row["max_abs_true_residual"] = np.abs(true).max(axis=0).tolist()
    row["true_residual_within_bounds"] = bool(
        np.all(np.abs(true) <= bounds * (1 + _TOLERANCE) + 1e-12))
    # the bounded-signal tube, under the name of the reported result
    row["inside_with_time_varying_residual"] = row["inside_time_varying_residual"]
    return row


def compare_flights(
    bounds,
    *,
    seed: int = DEFAULT_SEED,
    settings: FlightSettings = DEFAULT_SETTINGS,
    flight=DEFAULT_FLIGHT,
    mass_offsets=DEFAULT_MASS_OFFSETS,
    mass_bound: float = DEFAULT_MASS_BOUND,
    scheduler: str | None = None,
    advance: Callable[[int], None] = lambda n: None,
) -> FlightResult:
    """Fly ``flight`` once per mass offset (kg; the controller's mass of a flying robot,
    the plant's payload of an arm, :class:`~sensitube.studies.residual_setup.ResidualSetup`)
    on the truth and compare each flight with the tubes of :func:`flight_tubes` for the
    residual ``bounds (n_w,)``."""
    setup = settings.setup
    n_w = len(setup.residual_names)
    bounds = np.asarray(bounds, dtype=float).reshape(-1)
    if bounds.shape != (n_w,) or not np.all(np.isfinite(bounds)) or np.any(bounds < 0):
        raise ValueError(f"bounds must be {n_w} finite numbers >= 0, got {bounds}")
    offsets = setup.check_offsets(mass_offsets)
    nominal, tubes, residual_tube, signal_tube, input_tube = flight_tubes(
        bounds, settings=settings, flight=flight, mass_bound=mass_bound)
    inputs = _input_report(setup, "residual test flight", nominal.t, nominal.u, input_tube)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[1])
    d_q0 = _offsets(rng, settings.initial_position, offsets.size, setup.initial_size)
    p = setup.nominal_parameters()
    p_plant, p_controller, equivalents = setup.offset_parameters(offsets)
    q, u = _fly(settings, flight, d_q0, p_plant, p_controller, scheduler, advance)
    centre = setup.positions(nominal.q)
    measured = setup.truth.measured(q)
    deviation = setup.positions(measured) - centre
    estimates = setup.observe(measured, u, settings.dt, settings.observer_gain, p)
    true = np.stack([setup.true_residual(q[i], u[i], p_plant[i]) for i in range(offsets.size)])
    flights = []
    for i, offset in enumerate(offsets):
        equivalent = equivalents[i]
        flights.append({
            "mass_offset_kg": float(offset),
            "equivalent_plant_mass_offset_kg": float(equivalent),
            "initial_position_offset_m": d_q0[i].tolist(),
            "known_gamma_norm": _gamma_norm(equivalent, mass_bound, d_q0[i],
                                            settings.initial_position),
            "saturated_fraction": _saturated_fraction(setup, u[i]),
            **{key: value for key, value in inputs.items() if key.startswith("nominal_")},
            **_flight_row(nominal.t, deviation[i], tubes, estimates[i], true[i], bounds)})
    return FlightResult(t=nominal.t, nominal=centre, deviation=deviation, tubes=tubes,
                        residual_only_tube=residual_tube, signal_only_tube=signal_tube,
                        estimates=estimates, true_residual=true, nominal_inputs=inputs,
                        flights=flights)


# --------------------------------------------------------------------------- the study
@dataclass(frozen=True)
class ResidualResult:
    """What :func:`run_residual` computed, in memory (the report draws from it).

    ``config`` the :class:`ResidualConfig` it ran; ``robot`` the robot's name;
    ``calibration`` the :class:`Calibration` (its ``bounds`` are
    :attr:`residual_bounds`); ``flights`` the :class:`FlightResult` of the test
    flights; ``settings`` the :class:`FlightSettings`; ``timing_s`` the wall time of
    each stage (s).
    """

    config: ResidualConfig
    robot: str
    calibration: Calibration
    flights: FlightResult
    settings: FlightSettings
    timing_s: dict = field(default_factory=dict)

    @property
    def residual_bounds(self) -> np.ndarray:
        """The identified bounds ``(n_w,)`` on each component of W_residual."""
        return self.calibration.bounds

    def summary(self) -> dict:
        """The ``summary.json`` of the study (plain data)."""
        from ..report.output import run_metadata

        config, result, calibration = self.config, self.flights, self.calibration
        setup = self.settings.setup
        kinds = tuple(result.tubes)
        lower, upper = setup.robot.input_bounds()
        scenario = config.as_dict()
        summary = {
            "robot": self.robot,
            "residual_bounds": calibration.bounds.tolist(),
            "residual_bound_names": list(calibration.names),
            "residual_bound_units": list(calibration.units),
            "flights": result.flights,
            "totals": {"flights": len(result.flights),
                       **{f"inside_{kind}": sum(f[f"inside_{kind}"] for f in result.flights)
                          for kind in kinds},
                       "inside_with_time_varying_residual": sum(
                           f["inside_with_time_varying_residual"] for f in result.flights)},
            "tubes": {f"max_radius_{kind}_m": result.tubes[kind].max(axis=0).tolist()
                      for kind in kinds}
            | {"max_radius_residual_only_m": result.residual_only_tube.max(axis=0).tolist(),
               "max_radius_signal_only_m": result.signal_only_tube.max(axis=0).tolist(),
               "mass_bound_kg": config.mass_bound_kg,
               "initial_position_bound_m": config.initial_position},
            "calibration": {
                "flights": [
                    {"start": list(c["start"]), "goal": list(c["goal"]),
                     "initial_position_offsets_m": offsets.tolist(),
                     "max_abs_residual_estimate": np.abs(e).max(axis=(0, 1)).tolist(),
                     "max_abs_true_residual": np.abs(w).max(axis=(0, 1)).tolist(),
                     "saturated_fraction": saturated, **inputs}
                    for c, offsets, e, w, saturated, inputs in zip(
                        calibration.trajectories, calibration.initial_offsets,
                        calibration.estimates, calibration.true,
                        calibration.saturated_fraction, calibration.nominal_inputs)],
                "observer_gain_per_s": config.observer_gain,
            },
            "truth": self.settings.truth.as_dict(),
            "gains": dataclasses.asdict(self.settings.gains),
            "input_limits": [float(lower.min()), float(upper.max())],
            "test_flight_inputs": result.nominal_inputs,
            **run_metadata(scenario, config.seed, self.timing_s),
        }
        if self.robot != "tilthex":
            defaults = setup.defaults
            summary["mass_offset"] = {"parameter": defaults.offset_parameter,
                                      "applied_to": defaults.offset_in,
                                      "initial_position_unit": defaults.initial_position_unit,
                                      "position": ("tip of the arm (root frame)"
                                                   if setup.robot.position_rows is None
                                                   else "body origin (world frame)")}
        return summary

    def headline_rows(self) -> list[tuple[str, str]]:
        """``(what, result)``: the test flights inside the tube with W_residual, without
        it and with W_residual as a bounded signal."""
        flights = self.summary()["totals"]
        n = flights["flights"]
        return [("flights", f"flights inside with W: {flights['inside_with_residual']}/{n}, "
                            f"without W: {flights['inside_without_residual']}/{n}, W as "
                            f"bounded signal: {flights['inside_with_time_varying_residual']}"
                            f"/{n}")]


def _settings(config: ResidualConfig, robot) -> FlightSettings:
    """The :class:`FlightSettings` of a configuration for ``robot`` at its
    ``[controller]`` poles, with its ``[truth]`` values."""
    robot = config.controller.apply_to(robot)
    truth = truth_model(robot, **{k: (tuple(v) if isinstance(v, (list, tuple)) else v)
                                  for k, v in config.truth.values.items()})
    return FlightSettings(duration=config.duration, hold=config.hold, dt=config.dt,
                          observer_gain=config.observer_gain,
                          initial_position=config.initial_position, truth=truth, robot=robot,
                          compile=config.compile)


def run_residual(config, robot=None, out=None, *, execution: ExecutionOptions | None = None,
                 quiet: bool = False, scheduler: str | None = None):
    """The study of Sect. V-B for a :class:`ResidualConfig` on ``robot`` (a
    :class:`~sensitube.robots.base.ResidualRobot`: :math:`(M, h, F)`, a residual input
    and a truth model; default the robot of ``config.robot``, the Tilthex when it names
    none). Returns a :class:`ResidualResult`.

    With ``out`` it also writes ``out/summary.json``, ``out/residual_calibration.png``
    (the estimated :math:`W_{residual}(t)` with its bounds), ``out/fig3_tubes.png`` (all
    flights against each tube in metres: Fig. 3a, 3b and the bounded-signal tube),
    ``out/fig3_flights.png`` (the same as deviations in mm) and ``out/fig3_data.npz``
    (what the two figures draw: ``t``, ``nominal (N+1, 3)``, ``deviation (F, N+1, 3)``,
    ``tube_<kind> (N+1, 3)``, metres) through a staged folder. ``execution`` holds the
    run options (:class:`~sensitube.studies.execution.ExecutionOptions`; ``quiet=`` and
    ``scheduler=`` are still taken, with a :class:`DeprecationWarning`).
    """
    from ..report.output import (Stopwatch, check_output_folder, staged_output, working_on,
                                 write_json)
    from ..report.residual import plot_calibration, plot_flight_grid, plot_tubes
    from .progress import progress

    execution = execution_options(execution, "residual", quiet=quiet, scheduler=scheduler)
    quiet, scheduler = execution.silent, execution.scheduler
    if not isinstance(config, ResidualConfig):
        raise TypeError(f"config must be a ResidualConfig, got {type(config).__name__}")
    if robot is None:  # the config's [robot] table: the Tilthex when it names none
        robot = get_robot({k: v for k, v in config.robot.as_dict().items() if v is not None})
    if out is not None:
        check_output_folder(out)  # before the work: a bad folder costs nothing
    watch = Stopwatch()
    settings = _settings(config, robot)
    settings.setup.check_offsets(config.mass_offsets_kg)
    common = dict(settings=settings, scheduler=scheduler)
    noise = config.measurement_noise
    calibration_moves = tuple(c.as_dict() for c in config.calibration)
    n_calibration = len(calibration_moves) * config.calibration_repeats
    with progress("residual: calibration flights", n_calibration, quiet) as advance, \
            watch("calibration"):
        working_on("calibration flights")
        calibration = calibrate(
            config.seed, calibration=calibration_moves, repeats=config.calibration_repeats,
            velocity_noise=noise.velocity, angular_velocity_noise=noise.angular_velocity,
            advance=advance, **common)
    with progress("residual: test flights", len(config.mass_offsets_kg), quiet) as advance, \
            watch("flights"):
        working_on("test flights")
        flights = compare_flights(
            calibration.bounds, seed=config.seed, flight=config.flight.as_dict(),
            mass_offsets=config.mass_offsets_kg, mass_bound=config.mass_bound_kg,
            advance=advance, **common)
    result = ResidualResult(config=config, robot=robot.name, calibration=calibration,
                            flights=flights, settings=settings, timing_s=watch.times)
    if out is None:
        return result
    with staged_output(out) as folder:
        with watch("figures"):
            plot_calibration(calibration, folder / "residual_calibration.png")
            plot_tubes(flights, folder / "fig3_tubes.png", robot=robot.name)
            plot_flight_grid(flights, folder / "fig3_flights.png", robot=robot.name)
            np.savez(folder / "fig3_data.npz", t=flights.t, nominal=flights.nominal,
                     deviation=flights.deviation,
                     **{f"tube_{kind}": radius for kind, radius in flights.tubes.items()})
        write_json(folder / "summary.json", result.summary())
    return result
