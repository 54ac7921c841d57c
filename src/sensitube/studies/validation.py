r"""The Monte Carlo validation of the position tubes (paper Sect. V-A, Fig. 2).

For each boundary-condition case the nominal closed loop is propagated with its
sensitivities, and the position tubes of :data:`TUBE_KINDS` are built:

* ``proposed``: eq. (17) on the position rows of :math:`\Gamma = [\Pi\ \Psi]` (Fig. 2a);
* ``without_initial_state``: eq. (17) on :math:`\Pi` only (Fig. 2b);
* ``legacy``: the radius of [11] as Fig. 1 draws it (Fig. 2c): the distance
  :math:`1/\sqrt{n^T K^\dagger n}` from the centre to the boundary, along each position
  axis :math:`n`, of the ellipsoid of the bounded quantity, the position, with kernel
  :math:`K = \Gamma_{pos} W \Gamma_{pos}^T` (eq. 15 on the three position rows);
* ``legacy_whole_state``: a diagnostic, the same radius on the ellipsoid of the whole
  state (all 18 rows of :math:`\Gamma`), evaluated along the position axes. That
  ellipsoid is thin along a pure position axis (position deviations come with
  correlated velocity and attitude deviations), so it underestimates far more.

``legacy_position_ellipsoid``, the key under which the first release reported the
position-row reading as a diagnostic, is kept in ``summary.json`` as a copy of ``legacy``.

Perturbations :math:`(\Delta p, \Delta q_0)` drawn uniformly in the γ-ellipsoid are
simulated on the nonlinear closed loop (controller at the nominal parameters). A run is
*inside* a tube when all three position components stay within it at every grid time.

Uniform samples in 25 dimensions rarely come near the boundary (the radius of a
uniform point has :math:`P(\rho > 0.9) = 1 - 0.9^{25} \approx 0.93` but its projection
on any one direction is small), so the campaign also simulates the *linear worst
case*: at times :math:`t_k`, along each position axis and with both signs, the
perturbation :math:`\sigma^*` of :func:`sensitube.linear_worst_case` on the full set.
Its actual deviation divided by each tube's radius is ``worst_ratio`` (the largest over
these points; ``worst_ratio_min`` the smallest): near 1 says the first-order tube is
accurate, above 1 that the tube underestimates.

Ratios are taken where a radius is positive (above 1e-12 m). A point with radius 0 and
a non-zero deviation (the Π-only tube at t = 0, when only the initial state is
uncertain) counts as outside in ``inside``. When every radius a ratio would divide by
is 0 (on a long horizon with integral action the position sensitivities decay to 0),
the ratio is ``null`` and ``undefined_ratio_reasons`` says why.

Any :class:`~sensitube.robots.base.Robot` can be validated: the position is its
position rows, or (an arm's tip) its output :math:`y = f_y(q, p)` with the tubes of
:math:`[\Pi_y\ \Psi_y]` (eqs. 6, 27; :func:`output_position_tubes`) and the worst cases
along the output axes.

With ``input_limits`` each case also reports the nominal inputs and the input tube of
:math:`[\Theta\ \Phi]` against the actuator limits
(:func:`sensitube.studies.input_limits.input_limit_report`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ..core.campaign import Perturbations, sample_deviations, simulate_batches
from .input_limits import input_limit_report
from ..core.system import ClosedLoopSystem
from ..core.trajectory import OutputSensitivity, Trajectory, output_sensitivity
from ..core.tubes import legacy_tube_radius, tube_radius
from ..core.uncertainty import Uncertainty

__all__ = ["FIGURE_KINDS", "TUBE_KINDS", "CaseResult", "output_position_tubes",
           "position_tubes", "validate_case", "run_validation"]

#: The tubes compared: the three of Fig. 2, in the order of its panels, and a diagnostic.
TUBE_KINDS = ("proposed", "without_initial_state", "legacy", "legacy_whole_state")
#: The tubes of Fig. 2's panels (a), (b) and (c).
FIGURE_KINDS = TUBE_KINDS[:3]
#: Keys of earlier summaries kept as copies of the kind they now equal: before issue 10
#: ``legacy`` was the whole-state reading and this key held the position-row one.
_KEPT_ALIASES = {"legacy_position_ellipsoid": "legacy"}
#: Tube medians are taken from this time on (s): the initial-position bound dominates
#: the first half second.
MEDIAN_FROM_S = 0.5

_TOLERANCE = 1e-9
_ZERO_RADIUS = 1e-12


def position_tubes(nominal: Trajectory, uncertainty: Uncertainty,
                   axes: slice = slice(0, 3)) -> dict[str, np.ndarray]:
    """The tubes of :data:`TUBE_KINDS` for the state components ``axes``: ``(N+1, 3)`` each."""
    gamma = uncertainty.gamma(nominal)
    W = uncertainty.W
    without_psi = uncertainty.without_initial_state()
    return {
        "proposed": tube_radius(gamma[:, axes], W),
        "without_initial_state": tube_radius(without_psi.gamma(nominal)[:, axes], without_psi.W),
        "legacy": legacy_tube_radius(gamma[:, axes], W),
        "legacy_whole_state": legacy_tube_radius(gamma, W)[:, axes],
    }


def output_position_tubes(output: OutputSensitivity, nominal: Trajectory,
                          uncertainty: Uncertainty) -> dict[str, np.ndarray]:
    r"""The tubes of :data:`TUBE_KINDS` for a position output ``y (N+1, k)`` with
    :math:`[\Pi_y\ \Psi_y]` (eqs. 6, 27): :func:`position_tubes` with :math:`\Gamma_y` in
    place of the position rows of :math:`\Gamma`. ``legacy_whole_state`` is the legacy
    radius along the output axes of the ellipsoid of the whole state and the output
    together (rows :math:`[\Gamma;\ \Gamma_y]`). For an output of the state alone
    (:math:`\partial y/\partial p = 0`, an arm's tip) that ellipsoid is flat along every
    pure output axis (an output deviation always comes with its state deviation), so this
    diagnostic radius is 0 and its ratios are undefined."""
    gamma_y = uncertainty._join(output.Pi_y, output.Psi_y)
    stacked = np.concatenate([uncertainty.gamma(nominal), gamma_y], axis=1)
    W_p = uncertainty.without_initial_state().W
    return {
        "proposed": tube_radius(gamma_y, uncertainty.W),
        "without_initial_state": tube_radius(output.Pi_y, W_p),
        "legacy": legacy_tube_radius(gamma_y, uncertainty.W),
        "legacy_whole_state": legacy_tube_radius(stacked, uncertainty.W)[:, -gamma_y.shape[1]:],
    }


@dataclass(frozen=True)
class _ValidatedPosition:
    """The position a case validates: state rows ``axes`` or an output ``y = output(q, p)``;
    its nominal value ``centre (N+1, k)``, its tubes, the linear worst cases along its
    axes and its value along perturbed runs."""

    centre: np.ndarray
    tubes: dict
    nominal: Trajectory
    axes: slice
    output: Callable | None
    sensitivity: OutputSensitivity | None

    @classmethod
    def of(cls, nominal: Trajectory, uncertainty: Uncertainty, axes: slice,
           output: Callable | None) -> "_ValidatedPosition":
        if output is None:
            return cls(nominal.q[:, axes], position_tubes(nominal, uncertainty, axes), nominal,
                       axes, None, None)
        sensitivity = output_sensitivity(nominal, output)
        return cls(sensitivity.y, output_position_tubes(sensitivity, nominal, uncertainty),
                   nominal, axes, output, sensitivity)

    def worst_case(self, uncertainty: Uncertainty, k: int, axis: int, sign: float):
        """``(Δp, Δq0)`` of the linear worst case along ``sign`` times position axis
        ``axis`` at grid step ``k``."""
        if self.output is None:
            direction = np.zeros(self.nominal.q.shape[1])
            direction[np.arange(direction.size)[self.axes][axis]] = sign
            return uncertainty.worst_case(self.nominal, k, direction)
        G = np.concatenate([self.sensitivity.Pi_y[k], self.sensitivity.Psi_y[k]], axis=-1)
        direction = np.zeros(G.shape[0])
        direction[axis] = sign
        delta = uncertainty.uncertainty_set.worst_case(G, direction)
        return delta[: uncertainty.n_p], delta[uncertainty.n_p:]

    def along(self, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The position ``(B, N+1, k)`` along runs ``q (B, N+1, n_q)`` with plant
        parameters ``p (B, n_p)``."""
        if self.output is None:
            return q[:, :, self.axes]
        runs = Trajectory(t=self.nominal.t, q=q, xi=None, u=None, p=p, p_controller=p)
        return output_sensitivity(runs, self.output).y


def _within(deviation: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Whether each ``|deviation| (B, N+1, k)`` is within ``radius (N+1, k)`` (relative
    tolerance 1e-9, absolute 1e-12 m)."""
    return np.abs(deviation) <= radius * (1 + _TOLERANCE) + _ZERO_RADIUS


def _largest_ratio(deviation: np.ndarray, radius: np.ndarray) -> float | None:
    """``max(deviation / radius)`` over the points with a positive radius; ``None`` if none."""
    deviation, radius = np.broadcast_arrays(deviation, radius)
    positive = radius > _ZERO_RADIUS
    if not np.any(positive):
        return None
    return float(np.max(deviation[positive] / radius[positive]))


@dataclass(frozen=True)
class CaseResult:
    """Outcome of one boundary-condition case (the keys of ``summary.json``).

    ``inside_runs[kind]`` flags each random run ``(samples,)`` that stays in that tube;
    ``samples_q`` and ``worst_q`` are the validated position along the runs, ``centre``
    its nominal value.
    """

    nominal: Trajectory
    tubes: dict[str, np.ndarray]
    samples_q: np.ndarray
    worst_q: np.ndarray
    summary: dict
    inside_runs: dict[str, np.ndarray]
    centre: np.ndarray | None = None

    @property
    def nominal_position(self) -> np.ndarray:
        """The nominal value ``(N+1, 3)`` of the validated position (``centre``; by
        default the first three state rows)."""
        return self.nominal.q[:, :3] if self.centre is None else self.centre

    @property
    def figure_kinds(self) -> list[str]:
        """The tube kinds drawn in Fig. 2 (:data:`FIGURE_KINDS` that this case has)."""
        return [kind for kind in FIGURE_KINDS if kind in self.tubes]


def validate_case(
    system: ClosedLoopSystem,
    nominal_parameters: np.ndarray,
    q0: np.ndarray,
    reference,
    uncertainty: Uncertainty,
    *,
    samples: int,
    rng: np.random.Generator,
    dt: float,
    n_steps: int,
    worst_case_times: np.ndarray,
    axes: slice = slice(0, 3),
    output: Callable | None = None,
    input_limits: tuple | None = None,
    name: str = "case",
    scheduler: str | None = None,
    advance: Callable[[int], None] = lambda n: None,
    batch_size: int = 250,
) -> CaseResult:
    """Run one case: tubes, ``samples`` random perturbations and the linear worst cases.

    ``worst_case_times`` are in seconds and are rounded to the grid. ``input_limits``
    ``(lower, upper)`` adds the input figures of :func:`input_limit_report` (``name``
    is the case's name in its warning line), the extremes of the sampled runs' inputs and
    how many sampled runs keep every input inside the limits (the simulator itself does
    not saturate). ``output(q, p)`` (3 entries, CasADi) replaces the state rows ``axes``
    as the validated position (an arm's tip): its tubes come from :math:`[\\Pi_y\\ \\Psi_y]`
    (:func:`output_position_tubes`) and its worst cases are along its axes.
    """
    nominal = system.propagate(q0, nominal_parameters, reference, dt, n_steps)
    position = _ValidatedPosition.of(nominal, uncertainty, axes, output)
    tubes, centre = position.tubes, position.centre

    d_p, d_q0 = sample_deviations(uncertainty, rng, samples)  # sample i: its own stream
    random_runs = Perturbations.around(q0, nominal_parameters, d_q0, d_p)
    steps = np.unique(np.clip(np.rint(np.asarray(worst_case_times) / dt).astype(int), 1, n_steps))
    n_axes = centre.shape[1]
    worst = [(k, axis, sign) for k in steps for axis in range(n_axes) for sign in (1.0, -1.0)]
    worst_dp, worst_dq0 = [], []
    for k, axis, sign in worst:
        d_p_k, d_q0_k = position.worst_case(uncertainty, k, axis, sign)
        worst_dp.append(d_p_k)
        worst_dq0.append(d_q0_k)
    worst_runs = Perturbations.around(q0, nominal_parameters, np.array(worst_dq0), np.array(worst_dp))
    runs = Perturbations(*(np.concatenate([a, b]) for a, b in (
        (random_runs.q0, worst_runs.q0), (random_runs.p, worst_runs.p),
        (random_runs.p_controller, worst_runs.p_controller))))
    q, u = simulate_batches(system, runs, reference, dt, n_steps, scheduler=scheduler,
                            advance=advance, batch_size=batch_size)
    y = position.along(q, runs.p)
    samples_q, worst_q = y[:samples], y[samples:]

    deviation = np.abs(samples_q - centre)
    signed = np.array([sign * (worst_q[i, k, axis] - centre[k, axis])
                       for i, (k, axis, sign) in enumerate(worst)])
    late = nominal.t >= MEDIAN_FROM_S - 1e-9 * dt
    summary = {"samples": int(samples), "inside": {}, "worst_ratio": {}, "worst_ratio_min": {},
               "sampled_worst_ratio": {}, "inside_fraction_of_points": {},
               "position_tube_median_m": float(np.median(tubes["proposed"][late]))
               if late.any() else None}
    reasons, inside_runs = {}, {}
    for kind, radius in tubes.items():
        within = _within(deviation, radius)
        inside_runs[kind] = np.all(within, axis=(1, 2))
        summary["inside"][kind] = int(inside_runs[kind].sum())
        summary["inside_fraction_of_points"][kind] = float(within.mean())
        summary["sampled_worst_ratio"][kind] = _largest_ratio(deviation, radius)
        radii = np.array([radius[k, axis] for k, axis, _ in worst])
        summary["worst_ratio"][kind] = _largest_ratio(signed, radii)
        summary["worst_ratio_min"][kind] = (None if summary["worst_ratio"][kind] is None
                                            else -_largest_ratio(-signed, radii))
        if summary["worst_ratio"][kind] is None:
            reasons[f"worst_ratio.{kind}"] = (
                "the tube radius is 0 at every worst-case time; deviations are counted in "
                "'inside' only")
        if summary["sampled_worst_ratio"][kind] is None:
            reasons[f"sampled_worst_ratio.{kind}"] = "the tube radius is 0 at every grid time"
    for alias, kind in _KEPT_ALIASES.items():
        for key in ("inside", "worst_ratio", "worst_ratio_min", "sampled_worst_ratio",
                    "inside_fraction_of_points"):
            summary[key][alias] = summary[key][kind]
    if reasons:
        summary["undefined_ratio_reasons"] = reasons
    summary["worst_case_times_s"] = [float(k * dt) for k in steps]
    if input_limits is not None:
        lower, upper = input_limits
        summary.update(input_limit_report(name, nominal.t, nominal.u, lower, upper,
                                          tube=uncertainty.input_tubes(nominal)))
        sampled_u = u[:samples]
        summary["sampled_input_min"] = float(sampled_u.min())
        summary["sampled_input_max"] = float(sampled_u.max())
        summary["sampled_runs_within_input_limits"] = int(np.all(
            (sampled_u >= lower) & (sampled_u <= upper), axis=(1, 2)).sum())
    return CaseResult(nominal=nominal, tubes=tubes, samples_q=samples_q, worst_q=worst_q,
                      summary=summary, inside_runs=inside_runs, centre=centre)


def run_validation(scenario: dict, out: str, *, quiet: bool = False,
                   scheduler: str | None = None, robot=None) -> dict:
    """The campaign of Sect. V-A for a resolved ``validate`` scenario, on any robot.

    ``robot`` is a :class:`~sensitube.robots.base.Robot` (default: the scenario's
    ``[robot]`` table through :func:`~sensitube.robots.get_robot`, else the Tilthex); its
    controller takes the poles of the scenario's ``[controller]`` table
    (:meth:`Robot.with_poles`), its cases and ``[uncertainty]`` bounds come from the
    scenario (whose defaults are the robot's). The validated position is the robot's
    position rows, or its :meth:`Robot.position` output when it has none (an arm's tip).
    Writes ``out/summary.json`` and two figures per case (``out/case<i>.png``, positions
    with the tubes on linear axes as Fig. 2; ``out/case<i>_deviation.png``, deviations on
    a symmetric-log axis) through a staged folder, and returns the summary.
    """
    from ..report.output import Stopwatch, run_metadata, staged_output, working_on, write_json
    from .progress import progress
    from ..report.validation import plot_case, plot_deviation
    from ..robots import get_robot

    watch = Stopwatch()
    with watch("build"):
        if robot is None:
            robot = get_robot(scenario.get("robot"))
        robot = robot.with_poles(**scenario["controller"])
        gains = robot.gains
        system = robot.make_system(compile=scenario.get("compile"))
        nominal_parameters = robot.nominal_parameters()
        uncertainty = robot.uncertainty(**scenario["uncertainty"])
        lower, upper = robot.input_bounds()
        if robot.position_rows is None:
            axes, output = slice(0, 3), robot.position
        else:
            axes, output = robot.position_rows, None
    dt, duration = scenario["dt"], scenario["duration"]
    n_steps = int(round(duration / dt))
    if n_steps < 1 or abs(n_steps * dt - duration) > 1e-9 * duration:
        raise ValueError(f"duration {duration} s must be a whole number of steps dt = {dt} s")
    rng = np.random.default_rng(scenario["seed"])
    samples = scenario["samples"]
    cases, totals = [], {kind: 0 for kind in (*TUBE_KINDS, *_KEPT_ALIASES)}
    per_case = samples + 6 * len(scenario["worst_case_times"])
    with staged_output(out) as folder, progress("validate: simulations", per_case * len(scenario["case"]),
                                                quiet) as advance:
        for index, case in enumerate(scenario["case"]):
            working_on(f"case {index} ({case['start']} -> {case['goal']})")
            reference = robot.reference(case["start"], case["goal"], duration)
            q0 = robot.initial_state(case["start"])
            with watch("campaign"):
                result = validate_case(
                    system, nominal_parameters, q0, reference, uncertainty, samples=samples,
                    rng=rng, dt=dt, n_steps=n_steps,
                    worst_case_times=np.array(scenario["worst_case_times"]),
                    axes=axes, output=output, input_limits=(lower, upper), name=f"validate case {index}",
                    scheduler=scheduler, advance=advance, batch_size=scenario["batch_size"])
            with watch("figures"):
                title = f"case {index}: {case['start']} -> {case['goal']}"
                plot_case(result, folder / f"case{index}.png", title=title)
                plot_deviation(result, folder / f"case{index}_deviation.png", title=title)
            cases.append({"start": case["start"], "goal": case["goal"], **result.summary})
            for kind in totals:
                totals[kind] += result.summary["inside"][kind]
        summary = {
            "robot": robot.name,
            "cases": cases,
            "tube_kinds": list(TUBE_KINDS),
            "figure_kinds": list(FIGURE_KINDS),
            "totals": {"samples": samples * len(cases), "inside": totals},
            "controller": {**scenario["controller"], "gains": asdict(gains)},
            "input_limits": [float(lower.min()), float(upper.max())],
            "input_limits_unit": robot.input_unit,
            **run_metadata(scenario, scenario["seed"], watch.times),
        }
        write_json(folder / "summary.json", summary)
    return summary
