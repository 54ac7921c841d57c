r"""One quadrotor move under three controllers: the figure and numbers of
``docs/sampled_data.md``.

Run: ``PYTHONPATH=src python3 examples/quadrotor_indi_figure.py [OUT_DIR]`` (writes
``OUT_DIR/quadrotor_indi.png`` and ``OUT_DIR/quadrotor_indi_figure.json``; default
``sensitube-out/examples``; ``docs/figures/quadrotor_indi.png`` is its figure).

The move is the quadrotor's first validation case, (0, 0, 1 m, yaw 0) -> (1, 0.5, 1.5 m,
yaw 0.5 rad) in 3 s (:attr:`~sensitube.robots.quadrotor.QuadrotorRobot.default_cases`),
with the quadrotor's uncertainty preset (16 parameters and the initial position, 19
tracked columns). It is flown by

- the continuous geometric controller (position PID, attitude PD, triple poles at 2 and
  6 rad/s; RK4 of the closed loop, dt = 0.01 s), ``[controller] kind = "continuous"``;
- INDI (:mod:`sensitube.robots.quadrotor_indi`, clss-py's gains: double poles at
  sqrt 5 and sqrt 150 rad/s) at 50 Hz, the plant stepped by one Euler step per period,
  ``kind = "indi"`` at its defaults;
- the same INDI with the plant stepped by four RK4 sub-steps per period
  (``integrator = "rk4"``, ``substeps = 4``).

For each it draws the nominal states (x, z, pitch) and the first-order tube of x
(eq. 17 on the rows of :math:`\Gamma = [\Pi\ \Psi]`), with the largest |x deviation| of
``RUNS`` perturbed runs sampled in the uncertainty ellipsoid. It also prints how Π of
a zero-order-hold loop approaches the continuous loop's as the period shrinks (the same
geometric law, sampled): the difference is O(T).
"""

import json
import sys
from pathlib import Path

import numpy as np

from sensitube import ClosedLoopSystem
from sensitube.core.campaign import Perturbations, simulate_batches
from sensitube.robots import get_robot, quadrotor as quad, with_controller

DURATION, DT, RUNS, SEED = 3.0, 0.01, 30, 2024
LOOPS = {
    "continuous geometric, RK4, dt = 0.01 s": ("continuous", {}),
    "INDI 50 Hz, Euler": ("indi", {}),
    "INDI 50 Hz, RK4 x 4 sub-steps": ("indi", {"integrator": "rk4", "substeps": 4}),
}
COLOURS = ("tab:blue", "tab:red", "tab:green")
#: Sample periods (s) of the O(T) table, and the continuous loop's step for it.
PERIODS, FINE_DT = (0.02, 0.01, 0.005, 0.0025), 0.0025


def fly(label: str) -> dict:
    """The nominal trajectory, its x tube and the sampled runs' x deviations of one loop."""
    kind, settings = LOOPS[label]
    quadrotor = get_robot("quadrotor")
    robot = with_controller(quadrotor, kind, **settings)
    system = robot.make_system()
    dt = DT if system.sample_period is None else system.sample_period
    n_steps = int(round(DURATION / dt))
    case = robot.default_cases[0]
    reference = robot.reference(case["start"], case["goal"], DURATION)
    q0, p = robot.initial_state(case["start"]), robot.nominal_parameters()
    uncertainty = robot.uncertainty()
    nominal = system.propagate(q0, p, reference, dt, n_steps,
                               parameters=uncertainty.parameter_bounds > 0,
                               initial_states=uncertainty.initial_state_bounds > 0)
    tubes = uncertainty.state_tubes(nominal)
    d_p, d_q0 = uncertainty.sample(np.random.default_rng(SEED), RUNS)
    runs, _ = simulate_batches(system, Perturbations.around(q0, p, d_q0, d_p), reference, dt,
                               n_steps)
    deviation = np.abs(runs[:, :, 0] - nominal.q[None, :, 0]).max(axis=0)
    R = nominal.q[:, 3:12].reshape(-1, 3, 3, order="F")
    return {"t": nominal.t, "q": nominal.q, "tube_x": tubes[:, 0], "deviation_x": deviation,
            "pitch": -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0)), "dt": dt,
            "reference": np.array([reference(t)[0:3] for t in nominal.t]),
            "inside": int(np.sum(np.all(np.abs(runs[:, :, 0] - nominal.q[None, :, 0])
                                        <= tubes[None, :, 0] + 1e-12, axis=1)))}


def indi_tube_at_poles(position_pole: float, attitude_pole: float) -> float:
    """The median tube of x (m, t >= 0.5 s) of INDI (50 Hz, Euler) with double poles at
    ``position_pole`` and ``attitude_pole`` (rad/s): how much of INDI's smaller tube is
    its gains."""
    robot = with_controller(get_robot("quadrotor"), "indi", position_pole=position_pole,
                            attitude_pole=attitude_pole)
    system, case, uncertainty = robot.make_system(), robot.default_cases[0], robot.uncertainty()
    n_steps = int(round(DURATION / robot.sample_period))
    nominal = system.propagate(robot.initial_state(case["start"]), robot.nominal_parameters(),
                               robot.reference(case["start"], case["goal"], DURATION),
                               robot.sample_period, n_steps,
                               parameters=uncertainty.parameter_bounds > 0,
                               initial_states=uncertainty.initial_state_bounds > 0)
    return float(np.median(uncertainty.state_tubes(nominal)[nominal.t >= 0.5 - 1e-9, 0]))


def sampled_geometric(period: float) -> ClosedLoopSystem:
    """The quadrotor's geometric law held over each ``period`` (zero-order hold), its
    position integral stepped as xi + T e_p, the plant by one RK4 step per period."""
    n = quad.N_PARAMETERS

    def memory(q, xi, u, y, r, p):
        return xi + period * quad.controller_dynamics(q, xi, r, p[:n])

    return ClosedLoopSystem(
        quad.dynamics, lambda q, xi, r, p: quad.control(q, xi, r, p[:n]), quad.N_STATES,
        quad.N_INPUTS, n, quad.REFERENCE_SIZE, n_xi=quad.DEFAULT_GAINS.n_integrators,
        controller_update=memory, sample_period=period, integrator="rk4", substeps=1)


def zoh_convergence() -> list[dict]:
    """max |Π_T - Π| / max |Π| over the position rows and the 16 parameters, on the 0.02 s
    grid, of the sampled loop at each period T against the continuous loop."""
    robot = get_robot("quadrotor")
    case = robot.default_cases[0]
    reference = robot.reference(case["start"], case["goal"], DURATION)
    q0, p = robot.initial_state(case["start"]), robot.nominal_parameters()

    def position_pi(system, dt):
        nominal = system.propagate(q0, p, reference, dt, int(round(DURATION / dt)))
        every = int(round(PERIODS[0] / dt))
        return nominal.Pi[::every, 0:3, :]

    continuous = position_pi(robot.make_system(), FINE_DT)
    scale = np.abs(continuous).max()
    return [{"sample_period_s": period,
             "relative_difference": float(np.abs(position_pi(sampled_geometric(period), period)
                                                 - continuous).max() / scale)}
            for period in PERIODS]


def plot(flights: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    (ax_x, ax_z), (ax_pitch, ax_tube) = axes
    first = next(iter(flights.values()))
    for ax, row in ((ax_x, 0), (ax_z, 2)):
        ax.plot(first["t"], first["reference"][:, row], "k--", lw=1, label="reference")
    for (label, flight), colour in zip(flights.items(), COLOURS):
        t, q, tube = flight["t"], flight["q"], flight["tube_x"]
        ax_x.fill_between(t, q[:, 0] - tube, q[:, 0] + tube, color=colour, alpha=0.07, lw=0)
        for sign in (-1.0, 1.0):
            ax_x.plot(t, q[:, 0] + sign * tube, color=colour, lw=0.8, ls="--",
                      label=f"{label}: ± tube" if sign > 0 else None)
        ax_x.plot(t, q[:, 0], color=colour, label=f"{label}: nominal")
        ax_z.plot(t, q[:, 2], color=colour, label=label)
        ax_pitch.plot(t, np.degrees(flight["pitch"]), color=colour, label=label)
        ax_tube.plot(t, 100 * tube, color=colour, label=f"{label}: tube radius")
        ax_tube.plot(t, 100 * flight["deviation_x"], color=colour, ls=":",
                     label=f"largest |deviation| of {RUNS} runs ({flight['inside']}/{RUNS} "
                           "inside)")
    ax_x.set(ylabel="x [m]", title="(a) x, nominal and first-order tube (eq. 17)")
    ax_z.set(ylabel="z [m]", title="(b) z, nominal")
    ax_pitch.set(ylabel="pitch [deg]", xlabel="t [s]", title="(c) pitch angle, nominal")
    ax_tube.set(ylabel="x tube radius, |x - x_nominal| [cm]", xlabel="t [s]",
                title=f"(d) tube of x against {RUNS} perturbed runs")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    ax_x.legend(fontsize=6.5, loc="upper left")
    ax_z.legend(fontsize=7, loc="lower right")
    ax_tube.legend(fontsize=6.5, loc="upper right", ncol=1)
    figure.suptitle("Quadrotor, (0, 0, 1) -> (1, 0.5, 1.5) m in 3 s, 16 uncertain parameters "
                    "and 0.15 m initial position: continuous loop vs sampled-data INDI",
                    fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(out: Path = Path("sensitube-out/examples")) -> dict:
    """Draw ``out/quadrotor_indi.png``, write ``out/quadrotor_indi_figure.json``; returns
    its numbers."""
    flights = {label: fly(label) for label in LOOPS}
    numbers = {"loops": {label: {
        "dt_s": flight["dt"],
        "x_tube_median_m": float(np.median(flight["tube_x"][flight["t"] >= 0.5 - 1e-9])),
        "x_tube_final_m": float(flight["tube_x"][-1]),
        "x_deviation_max_m": float(flight["deviation_x"].max()),
        "runs_inside_x_tube": flight["inside"], "runs": RUNS,
        "distance_to_reference_max_m": float(np.linalg.norm(
            flight["q"][:, 0:3] - flight["reference"], axis=1).max()),
    } for label, flight in flights.items()}, "zoh_pi_convergence": zoh_convergence(),
        "indi_x_tube_median_m_at_double_poles": {
            f"{lp:g}, {la:g} rad/s": indi_tube_at_poles(lp, la)
            for lp, la in ((2.0, 6.0), (2.0, 150.0**0.5), (5.0**0.5, 150.0**0.5))}}
    out.mkdir(parents=True, exist_ok=True)
    plot(flights, out / "quadrotor_indi.png")
    (out / "quadrotor_indi_figure.json").write_text(json.dumps(numbers, indent=2) + "\n")
    for label, values in numbers["loops"].items():
        print(f"{label:40s} tube of x: median {100 * values['x_tube_median_m']:.2f} cm "
              f"(t >= 0.5 s), at T {100 * values['x_tube_final_m']:.2f} cm, "
              f"runs inside {values['runs_inside_x_tube']}/{RUNS}, distance to the "
              f"reference {100 * values['distance_to_reference_max_m']:.1f} cm")
    for poles, median in numbers["indi_x_tube_median_m_at_double_poles"].items():
        print(f"INDI with double poles at {poles}: tube of x, median {100 * median:.2f} cm")
    print("Pi of the sampled geometric loop vs the continuous loop (position rows):")
    for row in numbers["zoh_pi_convergence"]:
        print(f"  T = {row['sample_period_s']:<7g} s: {row['relative_difference']:.4f}")
    return numbers


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("sensitube-out/examples"))
