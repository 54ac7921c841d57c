r"""The Monte Carlo validation of the position tubes (paper Sect. V-A, Fig. 2).

For each boundary-condition case the nominal closed loop is propagated with its
sensitivities, and three position tubes are built:

* ``proposed``: eq. (17) on :math:`\Gamma = [\Pi\ \Psi]` (Fig. 2a);
* ``without_initial_state``: eq. (17) on :math:`\Pi` only (Fig. 2b);
* ``legacy``: the radius of [11] on the ellipsoid of the whole state (Fig. 2c);
* ``legacy_position_ellipsoid``: the same radius on the 3-D ellipsoid of the position
  rows only. Not in the paper: it shows how much of the legacy underestimation comes
  from measuring the boundary of the thin whole-state ellipsoid (whose position axes
  are strongly correlated with velocity and attitude) rather than from the formula.

Perturbations :math:`(\Delta p, \Delta q_0)` drawn uniformly in the γ-ellipsoid are
simulated on the nonlinear closed loop (controller at the nominal parameters). A run is
*inside* a tube when all three position components stay within it at every grid time.

Uniform samples in 25 dimensions rarely come near the boundary (the radius of a
uniform point has :math:`P(\rho > 0.9) = 1 - 0.9^{25} \approx 0.93` but its projection
on any one direction is small), so the campaign also simulates the *linear worst
case*: at times :math:`t_k`, along each position axis and with both signs, the
perturbation :math:`\sigma^*` of :func:`sensitube.linear_worst_case` on the full set.
Its actual deviation divided by each tube's radius is ``worst_ratio``: near 1 says the
first-order tube is accurate, above 1 that the tube underestimates.

Ratios are taken where a radius is positive. A point with radius 0 and a non-zero
deviation (the Π-only tube at t = 0, when only the initial state is uncertain) counts
as outside in ``inside``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .campaign import Perturbations, sample_deviations, simulate_batches
from .system import ClosedLoopSystem
from .trajectory import Trajectory
from .tubes import Uncertainty, legacy_tube_radius, tube_radius

__all__ = ["TUBE_KINDS", "CaseResult", "position_tubes", "validate_case"]

#: The tubes compared: the three of Fig. 2, in the order of its panels, and a diagnostic.
TUBE_KINDS = ("proposed", "without_initial_state", "legacy", "legacy_position_ellipsoid")

_TOLERANCE = 1e-9


def position_tubes(nominal: Trajectory, uncertainty: Uncertainty,
                   axes: slice = slice(0, 3)) -> dict[str, np.ndarray]:
    """The tubes of :data:`TUBE_KINDS` for the state components ``axes``: ``(N+1, 3)`` each."""
    gamma = uncertainty.gamma(nominal)
    return {
        "proposed": uncertainty.state_tubes(nominal, radius=tube_radius)[:, axes],
        "without_initial_state":
            uncertainty.without_initial_state().state_tubes(nominal, radius=tube_radius)[:, axes],
        "legacy": uncertainty.state_tubes(nominal, radius=legacy_tube_radius)[:, axes],
        "legacy_position_ellipsoid": legacy_tube_radius(gamma[:, axes], uncertainty.W),
    }


def _ratio(deviation: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """``deviation / radius`` where the radius is positive, NaN elsewhere."""
    positive = radius > 1e-12
    return np.where(positive, deviation / np.where(positive, radius, 1.0), np.nan)


@dataclass(frozen=True)
class CaseResult:
    """Outcome of one boundary-condition case (the keys of ``summary.json``)."""

    nominal: Trajectory
    tubes: dict[str, np.ndarray]
    samples_q: np.ndarray
    worst_q: np.ndarray
    summary: dict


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
    scheduler: str | None = None,
    advance: Callable[[int], None] = lambda n: None,
    batch_size: int = 250,
) -> CaseResult:
    """Run one case: tubes, ``samples`` random perturbations and the linear worst cases.

    ``worst_case_times`` are in seconds and are rounded to the grid.
    """
    nominal = system.propagate(q0, nominal_parameters, reference, dt, n_steps)
    tubes = position_tubes(nominal, uncertainty, axes)
    centre = nominal.q[:, axes]

    d_p, d_q0 = sample_deviations(uncertainty, rng, samples)  # sample i: its own stream
    random_runs = Perturbations.around(q0, nominal_parameters, d_q0, d_p)
    steps = np.unique(np.clip(np.rint(np.asarray(worst_case_times) / dt).astype(int), 1, n_steps))
    n_axes = centre.shape[1]
    worst = [(k, axis, sign) for k in steps for axis in range(n_axes) for sign in (1.0, -1.0)]
    worst_dp, worst_dq0 = [], []
    for k, axis, sign in worst:
        direction = np.zeros(system.n_q)
        direction[np.arange(system.n_q)[axes][axis]] = sign
        d_p_k, d_q0_k = uncertainty.worst_case(nominal, k, direction)
        worst_dp.append(d_p_k)
        worst_dq0.append(d_q0_k)
    worst_runs = Perturbations.around(q0, nominal_parameters, np.array(worst_dq0), np.array(worst_dp))
    runs = Perturbations(*(np.concatenate([a, b]) for a, b in (
        (random_runs.q0, worst_runs.q0), (random_runs.p, worst_runs.p),
        (random_runs.p_controller, worst_runs.p_controller))))
    q, _ = simulate_batches(system, runs, reference, dt, n_steps, scheduler=scheduler,
                            advance=advance, batch_size=batch_size)
    samples_q, worst_q = q[:samples, :, axes], q[samples:, :, axes]

    deviation = np.abs(samples_q - centre)
    summary = {"samples": int(samples), "inside": {}, "worst_ratio": {},
               "sampled_worst_ratio": {}, "inside_fraction_of_points": {}}
    for kind, radius in tubes.items():
        within = deviation <= radius * (1 + _TOLERANCE) + 1e-12
        summary["inside"][kind] = int(np.all(within, axis=(1, 2)).sum())
        summary["inside_fraction_of_points"][kind] = float(within.mean())
        summary["sampled_worst_ratio"][kind] = float(np.nanmax(_ratio(deviation, radius)))
        signed = np.array([sign * (worst_q[i, k, axis] - centre[k, axis])
                           for i, (k, axis, sign) in enumerate(worst)])
        radii = np.array([radius[k, axis] for k, axis, _ in worst])
        summary["worst_ratio"][kind] = float(np.nanmax(_ratio(signed, radii)))
    summary["worst_case_times_s"] = [float(k * dt) for k in steps]
    return CaseResult(nominal=nominal, tubes=tubes, samples_q=samples_q, worst_q=worst_q,
                      summary=summary)


def run_validation(scenario: dict, out: str, *, quiet: bool = False,
                   scheduler: str | None = None) -> dict:
    """The Tilthex campaign of Sect. V-A for a resolved ``validate`` scenario.

    Writes ``out/summary.json`` and one figure per case (``out/case<i>.png``) through a
    staged folder, and returns the summary.
    """
    from .output import Stopwatch, run_metadata, staged_output, working_on, write_json
    from .progress import progress
    from .references import rest_to_rest
    from .report.validation import plot_case
    from .robots import tilthex

    watch = Stopwatch()
    with watch("build"):
        system = tilthex.make_system()
        nominal_parameters = tilthex.nominal_parameters()
        uncertainty = tilthex.physical_uncertainty(**scenario["uncertainty"])
    dt, duration = scenario["dt"], scenario["duration"]
    n_steps = int(round(duration / dt))
    if n_steps < 1 or abs(n_steps * dt - duration) > 1e-9 * duration:
        raise ValueError(f"duration {duration} s must be a whole number of steps dt = {dt} s")
    rng = np.random.default_rng(scenario["seed"])
    samples = scenario["samples"]
    cases, totals = [], {kind: 0 for kind in TUBE_KINDS}
    per_case = samples + 6 * len(scenario["worst_case_times"])
    with staged_output(out) as folder, progress("validate: simulations", per_case * len(scenario["case"]),
                                                quiet) as advance:
        for index, case in enumerate(scenario["case"]):
            working_on(f"case {index} ({case['start']} -> {case['goal']})")
            reference = rest_to_rest(case["start"], case["goal"], duration)
            q0 = tilthex.hover_state(case["start"][:3], case["start"][3:])
            with watch("campaign"):
                result = validate_case(
                    system, nominal_parameters, q0, reference, uncertainty, samples=samples,
                    rng=rng, dt=dt, n_steps=n_steps,
                    worst_case_times=np.array(scenario["worst_case_times"]),
                    scheduler=scheduler, advance=advance, batch_size=scenario["batch_size"])
            with watch("figures"):
                plot_case(result, folder / f"case{index}.png",
                          title=f"case {index}: {case['start']} -> {case['goal']}")
            cases.append({"start": case["start"], "goal": case["goal"], **result.summary})
            for kind in TUBE_KINDS:
                totals[kind] += result.summary["inside"][kind]
        summary = {
            "cases": cases,
            "totals": {"samples": samples * len(cases), "inside": totals},
            **run_metadata(scenario, scenario["seed"], watch.times),
        }
        write_json(folder / "summary.json", summary)
    return summary
