"""The residual study's configuration (:class:`ResidualConfig`): every default of
``sensitube residual`` in one place, the robot-dependent ones from
:func:`sensitube.studies.residual_setup.residual_defaults` (``schema(robot)``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields

from ..robots import CONTINUOUS
from .config import ControllerConfig, RobotConfig, StudyConfig, open_table, setting, table, tables
from .residual_setup import TILTHEX_DEFAULTS, residual_defaults
from .scenario import Field, ScenarioError, TableList, check_steps

__all__ = ["CalibrationMove", "FlightMove", "MeasurementNoise", "ResidualConfig",
           "TruthConfig"]

_T = TILTHEX_DEFAULTS


def _defaults(robot):
    return _T if robot is None else residual_defaults(robot)


def _pose(robot, **options) -> Field:
    size = 6 if robot is None else robot.pose_size
    what = "[x, y, z, roll, pitch, yaw] in m and rad" if robot is None or robot.name == "tilthex" \
        else f"{size} numbers: a pose of the {robot.name}"
    return Field("vector", length=size, help=what, **options)


@dataclass(frozen=True)
class CalibrationMove(StudyConfig):
    """One ``[[calibration]]`` trajectory: rest-to-rest from ``start`` to ``goal``."""

    start: tuple[float, ...] = setting(length=6)
    goal: tuple[float, ...] = setting(length=6)

    @classmethod
    def schema(cls, robot=None) -> dict:
        return {"start": _pose(robot, required=True), "goal": _pose(robot, required=True)}


@dataclass(frozen=True)
class FlightMove(StudyConfig):
    """The ``[flight]`` table: the test trajectory of Fig. 3."""

    start: tuple[float, ...] = setting(tuple(_T.flight["start"]), length=6)
    goal: tuple[float, ...] = setting(tuple(_T.flight["goal"]), length=6)

    @classmethod
    def schema(cls, robot=None) -> dict:
        flight = _defaults(robot).flight
        return {"start": _pose(robot, default=list(flight["start"])),
                "goal": _pose(robot, default=list(flight["goal"]))}


@dataclass(frozen=True)
class MeasurementNoise(StudyConfig):
    """``[measurement_noise]``: white noise on the velocities the observer sees."""

    velocity: float = setting(0.0, minimum=0.0, help="m/s (rad/s on an arm's joints), std "
                                                     "seen by the observer")
    angular_velocity: float = setting(0.0, minimum=0.0, help="rad/s, std (body rates)")


_STRICTLY_POSITIVE = ("motor_time_constant", "time_constant_up", "time_constant_down",
                      "stribeck_velocity", "smoothing_velocity")


@dataclass(frozen=True)
class TruthConfig(StudyConfig):
    """``[truth]``: the fields of the robot's truth model (:func:`~sensitube.robots.truths.
    truth_model`), each
    defaulting to the model's value; the truth's switches (booleans) are not
    configurable."""

    values: dict = open_table()

    @classmethod
    def open_schema(cls, robot=None) -> dict:
        if robot is None:
            from ..robots.tilthex.truth import DEFAULT_TRUTH as truth
        else:
            from ..robots.truths import truth_model

            truth = truth_model(robot)
        schema = {}
        for item in fields(truth):
            value = getattr(truth, item.name)
            if isinstance(value, bool):
                continue
            minimum = None if item.name.startswith("disturbance") else 0.0
            exclusive = item.name in _STRICTLY_POSITIVE
            if isinstance(value, tuple):
                schema[item.name] = Field("vector", list(value), minimum=minimum,
                                          length=len(value))
            else:
                schema[item.name] = Field("float", value, minimum=minimum, exclusive=exclusive)
        return schema


@dataclass(frozen=True)
class ResidualConfig(StudyConfig):
    """The residual study of Sect. V-B (:func:`sensitube.studies.residual.run_residual`).

    The defaults are the Tilthex's; :meth:`schema` with a robot gives that robot's
    (:func:`~sensitube.studies.residual_setup.residual_defaults`), so
    ``ResidualConfig.load(path, robot=robot)`` reads a scenario for it.
    """

    robot: RobotConfig = table(RobotConfig)
    controller: ControllerConfig = table(ControllerConfig)
    compile: bool | None = setting(None, help="generated C kernels (default: when a compiler "
                                              "is found); false: CasADi's virtual machine")
    duration: float = setting(_T.duration, minimum=0.0, exclusive=True,
                              help="reference duration T in s")
    hold: float = setting(_T.hold, minimum=0.0, help="s flown after T, holding the goal")
    dt: float = setting(_T.dt, minimum=0.0, exclusive=True, help="RK4 step in s")
    seed: int = setting(2024, minimum=0)
    observer_gain: float = setting(_T.observer_gain, minimum=0.0, exclusive=True,
                                   help="K_O in 1/s")
    initial_position: float = setting(_T.initial_position, minimum=0.0,
                                      help="bound on each initial-position component (m; "
                                           "rad on each joint of an arm)")
    mass_bound_kg: float = setting(_T.mass_bound, minimum=0.0,
                                   help="tube's plant-mass bound; Tilthex default: the plant "
                                        "equivalent of -150 g in the controller, 161.5 g")
    mass_offsets_kg: tuple[float, ...] = setting(_T.mass_offsets,
                                                 help="mass offset of each test flight (the "
                                                      "controller's; an arm's payload)")
    calibration_repeats: int = setting(2, minimum=1, help="flights per calibration trajectory")
    measurement_noise: MeasurementNoise = table(MeasurementNoise)
    calibration: tuple[CalibrationMove, ...] = tables(CalibrationMove, _T.calibration)
    flight: FlightMove = table(FlightMove)
    truth: TruthConfig = table(TruthConfig)

    @classmethod
    def schema(cls, robot=None) -> dict:
        schema = super().schema(robot)
        defaults = _defaults(robot)
        for key, value in (("duration", defaults.duration), ("hold", defaults.hold),
                           ("dt", defaults.dt), ("observer_gain", defaults.observer_gain),
                           ("initial_position", defaults.initial_position),
                           ("mass_bound_kg", defaults.mass_bound),
                           ("mass_offsets_kg", list(defaults.mass_offsets))):
            schema[key] = dataclasses.replace(schema[key], default=value)
        schema["calibration"] = TableList(schema["calibration"].schema,
                                          default=tuple(defaults.calibration))
        return schema

    @classmethod
    def check(cls, resolved: dict, source: str) -> None:
        """At least one test flight; ``duration + hold`` a whole number of steps ``dt``;
        the robot's continuous controller (the truth plants of
        :mod:`sensitube.robots.truths` fly it, not a sampled-data one)."""
        kind = resolved["controller"]["kind"]
        if kind != CONTINUOUS:
            raise ScenarioError(f"{source}: key 'controller.kind': the residual study flies "
                                f"the robot's continuous controller (its truth plants have "
                                f"no sampled-data loop); kind = {kind!r} is for validate and "
                                f"plan")
        if not resolved["mass_offsets_kg"]:
            raise ScenarioError(f"{source}: key 'mass_offsets_kg': give at least one flight")
        check_steps(resolved, None if source == "<defaults>" else source, ("duration", "hold"))

    @property
    def n_steps(self) -> int:
        """Grid steps of every flight, ``(duration + hold) / dt``."""
        return int(round((self.duration + self.hold) / self.dt))
