"""Define your own robot and controller, get its tubes, and check them by Monte Carlo.

A unicycle (x, y, heading, speed) with uncertain mass and drag tracks a circle with a
feedback-linearising controller (dynamic extension: the speed is a state, the inputs
are force and turn rate). Run: ``python examples/own_robot.py [OUT_DIR]``.
"""

import sys
from pathlib import Path

import casadi as ca
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sensitube as st  # noqa: E402


def dynamics(q, u, p):
    """q = (x, y, theta, v); u = (force, turn rate); p = (mass, drag coefficient)."""
    mass, drag = p[0], p[1]
    return ca.vertcat(q[3] * ca.cos(q[2]), q[3] * ca.sin(q[2]), u[1],
                      (u[0] - drag * q[3]) / mass)


def control(q, xi, r, p):
    """Feedback linearisation of (x, y) with the nominal mass and drag.

    r = (x_r, y_r, vx_r, vy_r, ax_r, ay_r); the commanded acceleration
    a = a_r + K_D (v_r - v) + K_P (p_r - p) is realised by
    [v' ; v theta'] = Rot(-theta) a.
    """
    mass, drag = p[0], p[1]
    c, s = ca.cos(q[2]), ca.sin(q[2])
    velocity = ca.vertcat(q[3] * c, q[3] * s)
    a = r[4:6] + 4.0 * (r[2:4] - velocity) + 4.0 * (r[0:2] - q[0:2])
    along = c * a[0] + s * a[1]
    across = -s * a[0] + c * a[1]
    return ca.vertcat(mass * along + drag * q[3], across / q[3])


def circle(t):
    w, radius = 0.5, 2.0
    return ca.vertcat(radius * ca.sin(w * t), radius * (1 - ca.cos(w * t)),
                      radius * w * ca.cos(w * t), radius * w * ca.sin(w * t),
                      -radius * w**2 * ca.sin(w * t), radius * w**2 * ca.cos(w * t))


def main(out: Path) -> None:
    system = st.ClosedLoopSystem(dynamics, control, n_q=4, n_u=2, n_p=2, n_r=6,
                                 state_names=["x", "y", "theta", "v"],
                                 parameter_names=["mass", "drag"])
    p_nominal = np.array([10.0, 2.0])                       # kg, N s/m
    q0 = np.array([0.0, 0.0, 0.0, 1.0])                     # on the circle, at speed
    dt, n_steps = 0.02, 500                                 # 10 s
    nominal = system.propagate(q0, p_nominal, circle, dt, n_steps)

    uncertainty = st.Uncertainty(parameter_bounds=[2.0, 0.5],            # +-2 kg, +-0.5 N s/m
                                 initial_state_bounds=[0.1, 0.1, 0.0, 0.0])  # +-10 cm
    tubes = uncertainty.state_tubes(nominal)                 # (N+1, 4), eq. (18)

    rng = np.random.default_rng(0)
    d_p, d_q0 = uncertainty.sample(rng, 200)
    runs = system.simulate(q0 + d_q0, p_nominal + d_p, circle, dt, n_steps,
                           p_controller=p_nominal)
    inside = np.all(np.abs(runs.q[:, :, :2] - nominal.q[:, :2]) <= tubes[:, :2] + 1e-12,
                    axis=(1, 2))
    # First-order tubes pinch to zero where a row of Gamma crosses zero (here the mass
    # and drag effects change sign around the circle); there the second-order remainder
    # of the nonlinear runs pokes out by millimetres. See docs/concepts.md.
    print(f"{inside.sum()} of {inside.size} perturbed runs stay inside the x-y tubes")

    figure, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for i, name in enumerate(("x", "y")):
        axes[i].plot(nominal.t, (runs.q[:, :, i] - nominal.q[:, i]).T, color="tab:blue",
                     alpha=0.2, lw=0.6)
        axes[i].plot(nominal.t, tubes[:, i], "k--", nominal.t, -tubes[:, i], "k--")
        axes[i].set_ylabel(f"{name} − {name}$_n$ [m]")
        axes[i].grid(alpha=0.3)
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("Unicycle: perturbed runs (blue) and sensitivity tubes (dashed)")
    out.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(out / "own_robot.png", dpi=100)
    print(f"wrote {out / 'own_robot.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("sensitube-out/examples"))
