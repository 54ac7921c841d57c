"""The residual study's configuration (:class:`ResidualConfig`): every key of
``sensitube residual``. The robot's defaults are written once, in its
:class:`~sensitube.robots.base.ResidualDefaults`
(:func:`~sensitube.studies.residual_setup.residual_defaults`); a key left out is derived
from them and from the keys the user set (:meth:`ResidualConfig.derived_values`): the
step divides the user's ``duration + hold``, and the tubes' mass bound holds the user's
``mass_offsets_kg``."""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..robots import CONTINUOUS
from .config import (ControllerConfig, RobotConfig, StudyConfig, open_table, schema_robot,
                     setting, table, tables)
from .residual_setup import residual_defaults
from .scenario import Field, ScenarioError, TableList, check_steps, fitted_step

__all__ = ["CalibrationMove", "FlightMove", "MeasurementNoise", "ResidualConfig",
           "TruthConfig"]


def _defaults(robot):
    """The :class:`~sensitube.robots.base.ResidualDefaults` of ``robot`` (``None``: the
    registry's default robot, :func:`~sensitube.studies.config.schema_robot`)."""
    return residual_defaults(schema_robot(robot))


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

    start: tuple[float, ...] | None = setting(None, length=6)
    goal: tuple[float, ...] | None = setting(None, length=6)

    @classmethod
    def schema(cls, robot=None) -> dict:
        return {"start": _pose(robot), "goal": _pose(robot)}

    @classmethod
    def derived_values(cls, values, robot=None) -> dict:
        """The poses left out: the robot's test flight."""
        flight = _defaults(robot).flight
        return {key: tuple(flight[key]) for key in ("start", "goal") if values.get(key) is None}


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
        from ..robots.truths import truth_model

        truth = truth_model(schema_robot(robot))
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

    The keys left out (``None`` here) are the robot's
    (:func:`~sensitube.studies.residual_setup.residual_defaults`; the Tilthex's without
    a robot) or follow the keys the user set (:meth:`derived_values`), so
    ``ResidualConfig.load(path)`` reads a scenario for the robot of its ``[robot]``
    table.
    """

    robot: RobotConfig = table(RobotConfig)
    controller: ControllerConfig = table(ControllerConfig)
    compile: bool | None = setting(None, help="generated C kernels (default: when a compiler "
                                              "is found); false: CasADi's virtual machine")
    duration: float | None = setting(None, minimum=0.0, exclusive=True,
                                     help="reference duration T in s (default the robot's, 3)")
    hold: float | None = setting(None, minimum=0.0,
                                 help="s flown after T, holding the goal (default the "
                                      "robot's, 1)")
    dt: float | None = setting(None, minimum=0.0, exclusive=True,
                               help="RK4 step in s (default the robot's, 0.01, an arm's 0.005; "
                                    "or the largest step below that divides duration + hold)")
    seed: int = setting(2024, minimum=0)
    observer_gain: float | None = setting(None, minimum=0.0, exclusive=True,
                                          help="K_O in 1/s (default the robot's: 20, an arm's "
                                               "25)")
    initial_position: float | None = setting(None, minimum=0.0,
                                             help="bound on each initial-position component "
                                                  "(m; rad on each joint of an arm)")
    mass_bound_kg: float | None = setting(None, minimum=0.0,
                                          help="tube's plant-mass bound (default: the smallest "
                                               "that holds every flight of mass_offsets_kg; the "
                                               "Tilthex's -150 g in the controller: 161.5 g)")
    mass_offsets_kg: tuple[float, ...] | None = setting(
        None, help="mass offset of each test flight (the controller's; an arm's payload)")
    calibration_repeats: int = setting(2, minimum=1, help="flights per calibration trajectory")
    measurement_noise: MeasurementNoise = table(MeasurementNoise)
    calibration: tuple[CalibrationMove, ...] = tables(CalibrationMove,
                                                      _defaults(None).calibration)
    flight: FlightMove = table(FlightMove)
    truth: TruthConfig = table(TruthConfig)

    @classmethod
    def schema(cls, robot=None) -> dict:
        """The fields' schema with ``robot``'s calibration moves as the default."""
        schema = super().schema(robot)
        schema["calibration"] = TableList(schema["calibration"].schema,
                                          default=tuple(_defaults(robot).calibration))
        return schema

    @classmethod
    def derived_values(cls, values, robot=None) -> dict:
        """The keys left out: the robot's ``duration``, ``hold``, ``observer_gain``,
        ``initial_position`` and ``mass_offsets_kg``; its ``dt``, or the largest step below
        it that divides ``duration + hold``
        (:func:`~sensitube.studies.scenario.fitted_step`); ``mass_bound_kg`` the smallest
        bound that holds every flight of ``mass_offsets_kg``
        (:meth:`~sensitube.studies.residual_setup.ResidualDefaults.mass_bound_for`)."""
        defaults = _defaults(robot)
        own = {"duration": defaults.duration, "hold": defaults.hold,
               "observer_gain": defaults.observer_gain,
               "initial_position": defaults.initial_position,
               "mass_offsets_kg": tuple(defaults.mass_offsets)}
        derived = {key: value for key, value in own.items() if values.get(key) is None}
        full = {**values, **derived}
        if values.get("dt") is None:
            derived["dt"] = fitted_step(defaults.dt, full["duration"] + full["hold"])
        if values.get("mass_bound_kg") is None:
            derived["mass_bound_kg"] = defaults.mass_bound_for(full["mass_offsets_kg"])
        return derived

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
