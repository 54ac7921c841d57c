"""Robust planning for a planar 2-link arm whose forearm must pass a circular obstacle.

The arm moves in a vertical plane (gravity along -y) under computed torque + PID at the
nominal model, with an unknown payload, uncertain link masses and forearm length, and an
uncertain initial posture. A rest-to-rest joint reference (7th order, two free
coefficients per joint) is planned twice with :class:`sensitube.RobustTrajectoryProblem`:
nominally (the forearm grazes the obstacle) and robustly (the forearm keeps the tube
clear), and both are flown on perturbed arms drawn from the uncertainty set.
Run: ``python examples/arm_planning.py [OUT_DIR]``.
"""

import sys
import time
from pathlib import Path

import casadi as ca
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sensitube as st  # noqa: E402

GRAVITY = 9.81
L1 = 0.5                                              # upper-arm length (m), known
P_NOMINAL = np.array([2.0, 1.5, 0.5, 0.5, 0.3])       # m1, m2, payload (kg), l2 (m), friction (N m s)
BOUNDS = np.array([0.3, 0.3, 0.5, 0.005, 0.0])        # +-15 % / 20 % link masses, payload 0..1 kg, 5 mm
Q0_BOUNDS = np.array([0.01, 0.01, 0.0, 0.0])          # initial joint angles +-0.01 rad
OBSTACLE, OBSTACLE_RADIUS = np.array([-0.22, 0.88]), 0.10   # m
START, GOAL = np.array([0.35, 1.0]), np.array([1.95, 0.9])  # joint angles (rad)
DURATION, DT, N_STEPS = 1.5, 0.01, 200                # 1.5 s move, 0.5 s hold
TORQUE_LIMITS = np.array([60.0, 25.0])                # N m
POLE = 8.0                                            # rad/s, triple pole of the PID error loop


def arm_terms(q, p):
    """Mass matrix M, Coriolis/centrifugal C(q, qdot) qdot + friction, and gravity G."""
    m1, m2, mp, l2, friction = p[0], p[1], p[2], p[3], p[4]
    c2, s2 = ca.cos(q[1]), ca.sin(q[1])
    lc1, lc2 = L1 / 2, l2 / 2
    i1, i2 = m1 * L1**2 / 12, m2 * l2**2 / 12
    m11 = (i1 + m1 * lc1**2 + i2 + m2 * (L1**2 + lc2**2 + 2 * L1 * lc2 * c2)
           + mp * (L1**2 + l2**2 + 2 * L1 * l2 * c2))
    m12 = i2 + m2 * (lc2**2 + L1 * lc2 * c2) + mp * (l2**2 + L1 * l2 * c2)
    m22 = i2 + m2 * lc2**2 + mp * l2**2
    M = ca.vertcat(ca.horzcat(m11, m12), ca.horzcat(m12, m22))
    h = (m2 * lc2 + mp * l2) * L1 * s2
    w1, w2 = q[2], q[3]
    C = ca.vertcat(-h * (2 * w1 * w2 + w2**2), h * w1**2) + friction * q[2:4]
    outer = (m2 * lc2 + mp * l2) * GRAVITY * ca.cos(q[0] + q[1])
    G = ca.vertcat((m1 * lc1 + (m2 + mp) * L1) * GRAVITY * ca.cos(q[0]) + outer, outer)
    return M, C, G


def dynamics(q, u, p):
    """q = (theta1, theta2, omega1, omega2); u = joint torques (N m)."""
    M, C, G = arm_terms(q, p)
    return ca.vertcat(q[2:4], ca.solve(M, u - C - G))


def control(q, xi, r, p):
    """Computed torque at the nominal model with PID on the joint error; r = (th, w, a)."""
    M, C, G = arm_terms(q, p)
    acceleration = (r[4:6] + 3 * POLE * (r[2:4] - q[2:4]) + 3 * POLE**2 * (r[0:2] - q[0:2])
                    + POLE**3 * xi)
    return ca.mtimes(M, acceleration) + C + G


def integral(q, xi, r, p):
    return r[0:2] - q[0:2]


def forearm_points(q, p, fractions=(0.5, 1.0)):
    """Points of the forearm (2 x k): the elbow plus ``fractions`` of l2 (1.0: the tip)."""
    elbow = ca.vertcat(L1 * ca.cos(q[0]), L1 * ca.sin(q[0]))
    along = ca.vertcat(ca.cos(q[0] + q[1]), ca.sin(q[0] + q[1]))
    return ca.horzcat(*[elbow + f * p[3] * along for f in fractions])


def clearance(q, p):
    """Distances (m) of the forearm points to the obstacle centre."""
    offsets = forearm_points(q, p) - ca.repmat(ca.DM(OBSTACLE), 1, 2)
    return ca.sqrt(ca.sum1(offsets**2)).T


def joint_speed(q, u, p):
    """Running cost: squared joint speeds (rad^2/s^2); its integral is smallest for the
    shortest, most even joint path (the straight line in joint space, nearly)."""
    return ca.sumsqr(q[2:4])


def fly(system, plan, d_p, d_q0):
    """The plan on perturbed arms: forearm clearances (B, N+1, 2)."""
    q0 = np.concatenate([START, [0.0, 0.0]])
    runs = system.simulate(q0 + d_q0, P_NOMINAL + d_p, plan.reference, DT, N_STEPS,
                           p_controller=np.broadcast_to(P_NOMINAL, d_p.shape))
    return st.output_sensitivity(runs, clearance).y


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    system = st.ClosedLoopSystem(dynamics, control, n_q=4, n_u=2, n_p=5, n_r=6,
                                 controller_dynamics=integral, n_xi=2,
                                 state_names=["theta1", "theta2", "omega1", "omega2"],
                                 input_names=["tau1", "tau2"],
                                 parameter_names=["m1", "m2", "payload", "l2", "friction"])
    uncertainty = st.Uncertainty(parameter_bounds=BOUNDS, initial_state_bounds=Q0_BOUNDS)
    reference = st.PolynomialReference(START, GOAL, DURATION, order=7, n_free=2)
    q0 = np.concatenate([START, [0.0, 0.0]])
    problem = st.RobustTrajectoryProblem(system, reference, P_NOMINAL, q0, uncertainty,
                                         dt=DT, n_steps=N_STEPS)
    problem.minimise(joint_speed)
    problem.output_constraint(clearance, lower=OBSTACLE_RADIUS, name="clearance")
    problem.input_constraint(lower=-TORQUE_LIMITS, upper=TORQUE_LIMITS)

    began = time.perf_counter()
    nominal = problem.solve(robust=False)
    robust = problem.solve(robust=True, start=nominal)
    print(f"plans in {time.perf_counter() - began:.1f} s (setup + solve)")
    rng = np.random.default_rng(7)
    d_p, d_q0 = uncertainty.sample(rng, 300)
    runs = {}
    for name, plan in (("nominal", nominal), ("robust", robust)):
        runs[name] = fly(system, plan, d_p, d_q0)
        worst = (runs[name] - OBSTACLE_RADIUS).min(axis=(1, 2))
        print(f"{name:8s}: converged={plan.converged} iterations={plan.iterations} "
              f"setup={plan.setup_s:.2f} s solve={plan.solve_time_s:.2f} s "
              f"cost={plan.cost:.3f} rad^2/s  margin={plan.margin * 1e3:+.1f} mm "
              f"(nominal clearance {plan.nominal_margins[:, :2].min() * 1e3:+.1f} mm)  "
              f"max |tau| + tube = {np.max(np.abs(plan.trajectory.u) + plan.input_tubes):.1f} N m; "
              f"Monte Carlo: {np.sum(worst < 0)}/{worst.size} runs hit the obstacle "
              f"(closest {worst.min() * 1e3:+.1f} mm)")
    plot(nominal, robust, runs, out / "arm_planning.png")


def plot(nominal, robust, runs, path: Path) -> None:
    fig, (arm, gap) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1, 1.3]})
    zoom = arm.inset_axes([0.58, 0.04, 0.4, 0.36])
    t = nominal.trajectory.t
    colours = {"nominal": "tab:red", "robust": "tab:blue"}
    for name, plan in (("nominal", nominal), ("robust", robust)):
        q = plan.trajectory.q
        elbow = L1 * np.stack([np.cos(q[:, 0]), np.sin(q[:, 0])], axis=1)
        tip = elbow + P_NOMINAL[3] * np.stack([np.cos(q[:, 0] + q[:, 1]),
                                               np.sin(q[:, 0] + q[:, 1])], axis=1)
        arm.plot(tip[:, 0], tip[:, 1], color=colours[name], label=f"{name} plan: tip path")
        zoom.plot(tip[:, 0], tip[:, 1], color=colours[name])
        for k in np.linspace(0, len(t) - 1, 6).astype(int):
            arm.plot([0, elbow[k, 0], tip[k, 0]], [0, elbow[k, 1], tip[k, 1]], "-o",
                     color=colours[name], alpha=0.25, lw=2, ms=3)
        y, tube = plan.outputs[0], plan.output_tubes[0]
        clear = runs[name] - OBSTACLE_RADIUS
        for b in range(min(60, clear.shape[0])):
            gap.plot(t, 1e3 * clear[b].min(axis=1), color=colours[name], alpha=0.08, lw=0.8,
                     label=f"{name}: perturbed runs" if b == 0 else None)
        nearest = np.argmin(y, axis=1)
        rows = np.arange(len(t))
        gap.plot(t, 1e3 * (y[rows, nearest] - OBSTACLE_RADIUS), color=colours[name], lw=2,
                 label=f"{name}: nominal clearance")
        gap.fill_between(t, 1e3 * (y[rows, nearest] - tube[rows, nearest] - OBSTACLE_RADIUS),
                         1e3 * (y[rows, nearest] + tube[rows, nearest] - OBSTACLE_RADIUS),
                         color=colours[name], alpha=0.2, label=f"{name}: tube (eq. 17)")
    arm.add_patch(plt.Circle(OBSTACLE, OBSTACLE_RADIUS, color="0.4", alpha=0.6, label="obstacle"))
    zoom.add_patch(plt.Circle(OBSTACLE, OBSTACLE_RADIUS, color="0.4", alpha=0.6))
    zoom.set(xlim=OBSTACLE[0] + np.array([-0.16, 0.16]), ylim=OBSTACLE[1] + np.array([-0.16, 0.0]),
             aspect="equal", xticks=[], yticks=[], title="zoom: tip paths at the obstacle")
    zoom.title.set_fontsize(7)
    arm.plot(0, 0, "ks")
    arm.set(aspect="equal", xlabel="x (m)", ylabel="y (m), gravity along -y",
            title="2-link arm: forearm must clear the obstacle")
    arm.legend(loc="lower left", fontsize=8)
    gap.axhline(0.0, color="k", lw=1)
    gap.set(xlabel="t (s)", ylabel="forearm clearance to obstacle (mm)",
            title="closest pass: nominal, tube and 60 of 300 perturbed runs",
            xlim=(0.4, 1.2), ylim=(-25, 80))
    gap.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("."))
