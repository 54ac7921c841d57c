"""Tubes against Monte Carlo for the quadrotor and the UR5 (the figures of docs/robots.md).

For each robot: the nominal closed loop and its sensitivities, the tube of eq. (17) on
the output's Gamma_y = [Pi_y Psi_y] (quadrotor: its position; UR5: the tool0 position),
``--samples`` perturbations drawn uniformly in the uncertainty ellipsoid, and the linear
worst cases (sensitube.linear_worst_case) along +-x, +-y, +-z at four times. It prints
one JSON summary and writes ``<robot>_tubes.png`` to OUT_DIR. Also the propagate + tubes
timing (median) for ``sensitube bench``.

    PYTHONPATH=src python3 benchmarks/robot_tubes.py docs/figures --samples 300
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sensitube as st  # noqa: E402
from sensitube.studies.input_limits import input_limit_report  # noqa: E402

DT = 0.01
WORST_CASE_TIMES = (1.0, 2.0, 3.0, 4.0)


def quadrotor_case():
    from sensitube.robots import quadrotor

    start, goal, duration = (0.0, 0.0, 1.0, 0.0), (3.0, 2.0, 2.0, np.pi / 2), 4.0
    return dict(
        name="quadrotor", system=quadrotor.make_system(), p=quadrotor.nominal_parameters(),
        q0=quadrotor.hover_state(start), reference=quadrotor.reference(start, goal, duration),
        uncertainty=quadrotor.physical_uncertainty(), horizon=5.0,
        output=lambda q, p: q[0:3], bounds=quadrotor.input_bounds(),
        title=f"Quadrotor (RotorS Hummingbird), {start[:3]} -> {goal[:3]} m, yaw 0 -> 90 deg"
              f" in {duration:g} s",
        label="position")


def ur5_case():
    from sensitube.robots import urdf

    system, robot = urdf.make_ur5_system()
    start = np.array([0.0, -1.2, 1.2, -1.57, -1.57, 0.0])
    goal = np.array([1.2, -0.6, 0.8, -1.2, -1.57, 0.5])
    return dict(
        name="ur5", system=system, p=robot.nominal_parameters(), q0=robot.rest_state(start),
        reference=robot.reference(start, goal, 3.0), uncertainty=robot.default_uncertainty(),
        horizon=4.0, output=robot.point_position(), bounds=robot.input_bounds(),
        positions=robot.positions,
        title="UR5 (example-robot-data), computed-torque PID, joint rest-to-rest in 3 s",
        label="tool0 position")


def run_case(case: dict, samples: int, rng: np.random.Generator, timing_runs: int) -> dict:
    system, p, q0, reference = case["system"], case["p"], case["q0"], case["reference"]
    uncertainty, n_steps = case["uncertainty"], int(round(case["horizon"] / DT))
    stages = system.reference_stages(reference, DT, n_steps)
    columns = dict(parameters=uncertainty.parameter_bounds > 0,
                   initial_states=uncertainty.initial_state_bounds > 0)
    began = time.perf_counter()
    nominal = system.propagate(q0, p, stages, DT, n_steps, **columns)
    build_s = time.perf_counter() - began

    def propagate_and_tubes():
        trajectory = system.propagate(q0, p, stages, DT, n_steps, **columns)
        return uncertainty.state_tubes(trajectory), uncertainty.input_tubes(trajectory)

    times = []
    for _ in range(timing_runs):
        began = time.perf_counter()
        propagate_and_tubes()
        times.append(time.perf_counter() - began)

    out = st.output_sensitivity(nominal, case["output"])
    G = np.concatenate([out.Pi_y, out.Psi_y], axis=-1)
    tube = st.tube_radius(G, uncertainty.W)                       # (N+1, 3), eq. (17)
    d_p, d_q0 = uncertainty.sample(rng, samples)
    worst = [(int(round(t / DT)), axis, sign) for t in WORST_CASE_TIMES for axis in range(3)
             for sign in (1.0, -1.0)]
    for k, axis, sign in worst:
        direction = np.zeros(3)
        direction[axis] = sign
        delta = st.linear_worst_case(G[k], uncertainty.W, direction).delta
        d_p = np.vstack([d_p, delta[: uncertainty.n_p]])
        d_q0 = np.vstack([d_q0, delta[uncertainty.n_p:]])
    runs = system.simulate(q0 + d_q0, p + d_p, stages, DT, n_steps, p_controller=p)
    y = st.output_sensitivity(runs, case["output"]).y if "positions" not in case \
        else case["positions"](runs.q)
    deviation = y - out.y
    random, worst_runs = deviation[:samples], deviation[samples:]
    inside = np.all(np.abs(random) <= tube * (1 + 1e-9) + 1e-12, axis=(1, 2))
    ratios = [sign * worst_runs[i, k, axis] / tube[k, axis]
              for i, (k, axis, sign) in enumerate(worst)]
    sampled = np.abs(random) / np.where(tube > 1e-12, tube, np.nan)
    limits = input_limit_report(case["name"], nominal.t, nominal.u, *case["bounds"],
                                tube=uncertainty.input_tubes(nominal))
    plot(case, nominal.t, tube, random, worst_runs, worst)
    return {
        "uncertain_quantities": int(np.count_nonzero(uncertainty.semi_axes)),
        "parameters": int(np.count_nonzero(uncertainty.parameter_bounds)),
        "initial_state_components": int(np.count_nonzero(uncertainty.initial_state_bounds)),
        "samples": samples, "inside": int(inside.sum()),
        "sampled_worst_ratio": float(np.nanmax(sampled)),
        "linear_worst_case_ratio": float(max(ratios)),
        "linear_worst_case_ratio_min": float(min(ratios)),
        "linear_worst_case_ratio_by_time": {
            f"{t:g}": float(max(r for r, (k, _, _) in zip(ratios, worst)
                                if k == int(round(t / DT)))) for t in WORST_CASE_TIMES},
        "linear_worst_case_by_axis_at_worst": [
            {"t_s": worst[i][0] * DT, "axis": "xyz"[worst[i][1]], "sign": worst[i][2],
             "tube_mm": 1e3 * tube[worst[i][0], worst[i][1]]}
            for i in [int(np.argmax(ratios))]][0],
        "tube_max_m": tube.max(axis=0).round(5).tolist(),
        "tube_final_m": tube[-1].round(6).tolist(),
        "propagate_tubes_ms_median": 1e3 * float(np.median(times)),
        "propagate_tubes_runs": timing_runs,
        "first_propagate_s": build_s,
        "nominal_inputs_within_limits": limits["nominal_inputs_within_limits"],
        "input_tubes_within_limits": limits["input_tubes_within_limits"],
    }


def plot(case, t, tube, random, worst_runs, worst):
    figure, axes = plt.subplots(3, 1, figsize=(8, 6.4), sharex=True)
    for axis, name in enumerate("xyz"):
        ax = axes[axis]
        ax.fill_between(t, 1e3 * random[:, :, axis].min(0), 1e3 * random[:, :, axis].max(0),
                        color="tab:blue", alpha=0.25, lw=0)
        ax.plot(t, 1e3 * random[:40, :, axis].T, color="tab:blue", alpha=0.5, lw=0.4)
        ax.plot(t, 1e3 * tube[:, axis], "k--", lw=1.2, label="tube (eq. 17)")
        ax.plot(t, -1e3 * tube[:, axis], "k--", lw=1.2)
        hits = [(k, worst_runs[i, k, axis]) for i, (k, a, _) in enumerate(worst) if a == axis]
        ax.plot([t[k] for k, _ in hits], [1e3 * value for _, value in hits], "o",
                color="tab:red", ms=4, label="linear worst cases (at their time)")
        ax.set_ylabel(f"{name} − {name}$_n$ [mm]")
        ax.grid(alpha=0.3)
    axes[0].fill_between([], [], [], color="tab:blue", alpha=0.25,
                         label=f"envelope of {random.shape[0]} perturbed runs (40 drawn)")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(f"{case['title']}\n{case['label']}: deviation from nominal", fontsize=10)
    figure.tight_layout()
    figure.savefig(Path(case["out"]) / f"{case['name']}_tubes.png", dpi=80)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--timing-runs", type=int, default=7)
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--robot", choices=("quadrotor", "ur5"), action="append")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    summary = {}
    for name in args.robot or ("quadrotor", "ur5"):
        case = {"quadrotor": quadrotor_case, "ur5": ur5_case}[name]()
        case["out"] = args.out
        summary[name] = run_case(case, args.samples, rng, args.timing_runs)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
