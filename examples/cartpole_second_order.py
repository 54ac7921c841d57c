"""Second-order tubes on a cart-pole: where the first-order tube pinches, runs leave it.

A cart-pole balances upright under LQR while its cart tracks a sine. The cart mass M,
the pole mass m and the pole length l are known to +-10 %, the initial pole angle to
+-0.05 rad (one ellipsoid over the four, eq. 13). The initial-angle error is corrected
in about 0.13 s: the angle's sensitivity to it, Psi_theta_theta, crosses zero there, so
the first-order theta tube pinches to the small contribution of the parameters. But
when that zero crossing happens depends on the pole length, and the runs with a longer
or shorter pole and an initial-angle error leave the pinched tube by the second-order
cross term d2theta/dl dtheta0 dl dtheta0 (about 2e-3 rad). The second-order tube
(``order=2``) adds the set's bound on the second-order term and holds those runs, up to
the third-order remainder it neglects (docs/second_order.md has the figures).

Run: ``python examples/cartpole_second_order.py [OUT_DIR]`` (default ``docs/figures``)
writes ``cartpole_second_order.png`` and prints the figures of :func:`main`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

import sensitube as st

G = 9.81  # m/s^2

#: Nominal parameters: cart mass M (kg), pole mass m (kg), pole length l (m).
P_NOMINAL = np.array([1.0, 0.1, 0.5])
#: Relative parameter bound and initial-angle bound (rad).
PARAMETER_BOUND, ANGLE_BOUND = 0.10, 0.05
#: The pole tip tracks y(t) = A sin(w t); the cart then follows a sine of amplitude
#: A (1 + l w^2 / g) = 0.25 m at 0.5 Hz (see reference_state).
AMPLITUDE, OMEGA = 0.25 / (1.0 + 0.5 * np.pi**2 / G), np.pi  # m, rad/s
DT, DURATION = 0.01, 4.0  # s
#: LQR weights by Bryson's rule: 0.1 m, 0.05 rad, 0.5 m/s, 0.5 rad/s and 10 N acceptable.
Q_LQR = np.diag([1 / 0.1**2, 1 / 0.05**2, 1 / 0.5**2, 1 / 0.5**2])
R_LQR = np.array([[1 / 10.0**2]])


def dynamics(q, u, p):
    """The cart-pole, q = (x, theta, x_dot, theta_dot), u = (F,), p = (M, m, l).

    A point mass m at the end of a massless pole of length l (the full length, not a
    half length) hinged on a cart of mass M driven by the horizontal force F, no
    friction: the model of R. Tedrake, *Underactuated Robotics*, ch. 3 "Acrobots,
    Cart-Poles, and Quadrotors" (eqs. for the cart-pole), with the angle measured from
    the upright, theta = 0 up and the tip at (x + l sin theta, l cos theta); Tedrake's
    angle, 0 hanging down, is pi - theta. From the Lagrangian
    (M + m) x'' + m l cos(theta) theta'' - m l sin(theta) theta'^2 = F and
    cos(theta) x'' + l theta'' = g sin(theta).
    """
    M, m, l = p[0], p[1], p[2]
    s, c = ca.sin(q[1]), ca.cos(q[1])
    denominator = M + m * s**2
    x_ddot = (u[0] + m * l * s * q[3] ** 2 - m * G * s * c) / denominator
    theta_ddot = ((M + m) * G * s - u[0] * c - m * l * q[3] ** 2 * s * c) / (l * denominator)
    return ca.vertcat(q[2], q[3], x_ddot, theta_ddot)


def linearisation(p):
    """``(A, B)`` of the cart-pole at the upright rest, for parameters ``p`` (numpy)."""
    M, m, l = p
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2, 1] = -m * G / M
    A[3, 1] = (M + m) * G / (M * l)
    B = np.array([[0.0], [0.0], [1.0 / M], [-1.0 / (M * l)]])
    return A, B


def lqr_gain(A, B, Q, R):
    """The continuous-time LQR gain K = R^-1 B^T P, P from the stable invariant subspace
    of the Hamiltonian matrix (numpy only; the test checks it against scipy)."""
    n = A.shape[0]
    R_inv = np.linalg.inv(R)
    hamiltonian = np.block([[A, -B @ R_inv @ B.T], [-Q, -A.T]])
    values, vectors = np.linalg.eig(hamiltonian)
    stable = vectors[:, values.real < 0]
    P = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    return R_inv @ B.T @ (0.5 * (P + P.T))


K_LQR = lqr_gain(*linearisation(P_NOMINAL), Q_LQR, R_LQR)


def reference(t):
    """r = (y, y', y'', y''', y'''') of the tip's sine y(t) = A sin(w t) (CasADi or float)."""
    s, c = ca.sin(OMEGA * t), ca.cos(OMEGA * t)
    return ca.vertcat(*(AMPLITUDE * OMEGA**k * v for k, v in
                        enumerate((s, c, -s, -c, s))))


def reference_state(r, p):
    """The state and force along the reference for the model linearised upright, at the
    parameters ``p``: the tip position y = x + l theta is a flat output
    (x'' + l theta'' = g theta gives theta = y''/g, x = y - l y''/g and
    F = (M + m) y'' - M l y''''/g)."""
    M, m, l = p[0], p[1], p[2]
    state = ca.vertcat(r[0] - l * r[2] / G, r[2] / G, r[1] - l * r[3] / G, r[3] / G)
    return state, (M + m) * r[2] - M * l * r[4] / G


def control(q, xi, r, p_n):
    """Feed-forward along the reference plus LQR on the error, both at the nominal p_n."""
    state, force = reference_state(r, p_n)
    return force - ca.mtimes(ca.DM(K_LQR), q - state)


def build_system(**options) -> st.ClosedLoopSystem:
    return st.ClosedLoopSystem(dynamics, control, n_q=4, n_u=1, n_p=3, n_r=5,
                               state_names=["x", "theta", "x_dot", "theta_dot"],
                               input_names=["F"], parameter_names=["M", "m", "l"],
                               **options)


def initial_state() -> np.ndarray:
    """On the reference at t = 0: (x, theta, x_dot, theta_dot)."""
    state, _ = reference_state(reference(0.0), P_NOMINAL)
    return np.array(ca.DM(state)).reshape(-1)


def uncertainty() -> st.Uncertainty:
    """M, m, l +-10 %, the initial angle +-0.05 rad, one ellipsoid."""
    return st.Uncertainty(parameter_bounds=PARAMETER_BOUND * P_NOMINAL,
                          initial_state_bounds=[0.0, ANGLE_BOUND, 0.0, 0.0])


def inside(deviation, tube):
    """Per run, whether |deviation| <= tube at every step: ``(B, N+1)`` against ``(N+1,)``."""
    return np.all(np.abs(deviation) <= tube * (1 + 1e-9) + 1e-12, axis=1)


def boundary_points(bounds: st.Uncertainty, rng: np.random.Generator, count: int):
    """``count`` points uniform on the boundary of the ellipsoid (normalised Gaussian
    directions scaled by the semi-axes): ``(dp, dq0)``."""
    a = bounds.semi_axes
    z = rng.standard_normal((count, a.size)) * (a > 0)
    sigma = z / np.linalg.norm(z, axis=1, keepdims=True)
    return sigma[:, : bounds.n_p] * a[: bounds.n_p], sigma[:, bounds.n_p :] * a[bounds.n_p :]


def main(samples: int = 500, out: Path | None = None, seed: int = 0,
         boundary: int = 20000) -> dict:
    """Monte Carlo of ``samples`` runs against the first- and second-order tubes.

    Returns a dict: runs inside the first-order theta and x tubes at every step
    (``inside_first_theta``, ``inside_first_x``), inside the second-order ones
    (``inside_second_theta``, ``inside_second_x``), where the first-order theta tube
    pinches (``pinch_time_s``, ``pinch_first_rad``, ``pinch_second_rad``, the largest
    deviation of the runs there ``pinch_envelope_rad``), the medians over t > 0 of
    second-order tube / Monte Carlo envelope (the largest |deviation| over the runs) for
    theta and x (``median_ratio_theta``, ``median_ratio_x``; ``median_ratio_first_theta``
    and ``median_ratio_first_x`` for the first-order tubes), the largest |F| of the
    nominal and of all runs (``nominal_max_force_N``, ``max_force_N``) and warm timings
    (``propagate_order1_ms``, ``propagate_order2_ms``, ``tubes_order1_ms``,
    ``tubes_order2_ms``). With ``boundary > 0`` also the largest deviation over that many
    runs on the ellipsoid's boundary divided by the second-order tube, over time
    (``boundary_worst_ratio_theta``, ``boundary_worst_ratio_x``, and its time
    ``boundary_worst_time_s``): a lower bound on the true worst case, against the tube.
    With ``out``, draws ``out/cartpole_second_order.png``.
    """
    system = build_system()
    n_steps = int(round(DURATION / DT))
    q0, p = initial_state(), P_NOMINAL
    bounds = uncertainty()
    columns = dict(parameters=bounds.parameter_bounds > 0,
                   initial_states=bounds.initial_state_bounds > 0)
    stages = system.reference_stages(reference, DT, n_steps)

    nominal = system.propagate(q0, p, stages, DT, n_steps, order=2, **columns)
    first = bounds.state_tubes(nominal)                # (N+1, 4), eq. (18)
    second = bounds.state_tubes(nominal, order=2)      # + 1/2 max |dg^T H dg| over the set

    timings = {}
    for name, call in (
            ("propagate_order1_ms", lambda: system.propagate(q0, p, stages, DT, n_steps,
                                                             **columns)),
            ("propagate_order2_ms", lambda: system.propagate(q0, p, stages, DT, n_steps,
                                                             order=2, **columns)),
            ("tubes_order1_ms", lambda: system.tubes(q0, p, stages, DT, n_steps, bounds)),
            ("tubes_order2_ms", lambda: system.tubes(q0, p, stages, DT, n_steps, bounds,
                                                     order=2))):
        call()
        start = time.perf_counter()
        for _ in range(5):
            call()
        timings[name] = (time.perf_counter() - start) / 5 * 1e3

    rng = np.random.default_rng(seed)
    d_p, d_q0 = bounds.sample(rng, samples)
    runs = system.simulate(q0 + d_q0, p + d_p, stages, DT, n_steps, p_controller=p)
    deviation = runs.q - nominal.q                     # (B, N+1, 4)
    t = nominal.t
    X, THETA = 0, 1

    # The pinch: the first local minimum of the first-order theta tube, where the
    # initial-angle error has been corrected.
    theta1 = first[:, THETA]
    minima = np.flatnonzero((theta1[1:-1] < theta1[:-2]) & (theta1[1:-1] <= theta1[2:])) + 1
    pinch = int(minima[0]) if minima.size else int(np.argmin(theta1[1:]) + 1)
    envelope = np.abs(deviation).max(axis=0)           # (N+1, 4)
    later = envelope > 0                               # x is known exactly at t = 0
    later[0] = False
    leaves_first = ~inside(deviation[:, :, THETA], first[:, THETA])
    leaves_second = ~inside(deviation[:, :, THETA], second[:, THETA])

    figures = dict(
        samples=int(samples), seed=int(seed),
        inside_first_theta=int((~leaves_first).sum()),
        inside_first_x=int(inside(deviation[:, :, X], first[:, X]).sum()),
        inside_second_theta=int((~leaves_second).sum()),
        inside_second_x=int(inside(deviation[:, :, X], second[:, X]).sum()),
        pinch_time_s=float(t[pinch]),
        pinch_first_rad=float(first[pinch, THETA]),
        pinch_second_rad=float(second[pinch, THETA]),
        pinch_envelope_rad=float(envelope[pinch, THETA]),
        median_ratio_theta=float(np.median(second[later[:, THETA], THETA]
                                           / envelope[later[:, THETA], THETA])),
        median_ratio_x=float(np.median(second[later[:, X], X] / envelope[later[:, X], X])),
        median_ratio_first_theta=float(np.median(first[later[:, THETA], THETA]
                                                 / envelope[later[:, THETA], THETA])),
        median_ratio_first_x=float(np.median(first[later[:, X], X] / envelope[later[:, X], X])),
        max_force_N=float(np.abs(runs.u).max()),
        nominal_max_force_N=float(np.abs(nominal.u).max()),
        **timings,
    )
    if boundary:
        b_p, b_q0 = boundary_points(bounds, np.random.default_rng(seed + 1), boundary)
        edge = system.simulate(q0 + b_q0, p + b_p, stages, DT, n_steps, p_controller=p)
        worst = np.abs(edge.q - nominal.q).max(axis=0) / np.where(second > 0, second, np.inf)
        figures.update(boundary=int(boundary),
                       boundary_worst_ratio_theta=float(worst[:, THETA].max()),
                       boundary_worst_time_s=float(t[np.argmax(worst[:, THETA])]),
                       boundary_worst_ratio_x=float(worst[:, X].max()))
    if out is not None:
        draw(Path(out), t, deviation[:, :, THETA], first[:, THETA], second[:, THETA],
             leaves_first, leaves_second, pinch, figures)
    return figures


def draw(out: Path, t, deviation, first, second, leaves_first, leaves_second, pinch,
         figures) -> Path:
    """Theta deviations of the runs against both tubes: the whole run, and the pinch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(12, 4.6), gridspec_kw=dict(width_ratios=[3, 2]))
    # The zoom: +-4 times the second-order tube at the pinch, over the steps where the
    # second-order tube fits in it.
    height = 4.0 * second[pinch]
    low = pinch - np.argmax(second[pinch::-1] > height)
    high = pinch + np.argmax(second[pinch:] > height)
    window = slice(max(low - 1, 0), high + 2)
    groups = ((~leaves_first, dict(color="0.55", lw=0.4, alpha=0.5)),
              (leaves_first & ~leaves_second, dict(color="tab:red", lw=0.4, alpha=0.35)),
              (leaves_second, dict(color="black", lw=1.2, alpha=1.0)))
    for ax, span, marker in ((axes[0], slice(None), None), (axes[1], window, ".")):
        for rows, style in groups:
            if rows.any():
                ax.plot(t[span], deviation[rows, span].T, **style)
        for sign in (1, -1):  # the tubes are defined at the grid times (markers)
            ax.plot(t[span], sign * first[span], "--", color="tab:orange", lw=1.6,
                    marker=marker, label="first-order tube" if sign > 0 else None)
            ax.plot(t[span], sign * second[span], color="tab:blue", lw=1.6,
                    marker=marker, label="second-order tube" if sign > 0 else None)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    n = figures["samples"]
    out_first, out_second = n - figures["inside_first_theta"], n - figures["inside_second_theta"]
    axes[0].plot([], [], color="0.55", lw=1, label=f"runs inside the first-order tube "
                                                   f"({n - out_first})")
    axes[0].plot([], [], color="tab:red", lw=1, label=f"runs leaving it ({out_first})")
    axes[0].plot([], [], color="black", lw=1.2,
                 label=f"runs leaving the second-order tube ({out_second})")
    axes[0].set_ylabel(r"pole angle deviation $\theta - \theta_n$ [rad]")
    axes[0].set_title(f"Cart-pole, {n} runs (M, m, l ±10 %, θ(0) ±0.05 rad, one ellipsoid)",
                      fontsize=10)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].axvspan(t[window][0], t[window][-1], color="tab:green", alpha=0.15)
    axes[1].set_xlim(t[window][0], t[window][-1])
    axes[1].set_ylim(-height, height)
    axes[1].set_title(f"zoom on the green band: the pinch at t = {figures['pinch_time_s']:.2f} s\n"
                      f"tubes {figures['pinch_first_rad']:.1e} rad (first order), "
                      f"{figures['pinch_second_rad']:.1e} rad (second)", fontsize=9.5)
    axes[1].set_ylabel(r"$\theta - \theta_n$ [rad]")
    axes[1].ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    figure.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "cartpole_second_order.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


if __name__ == "__main__":
    default = Path(__file__).resolve().parent.parent / "docs" / "figures"
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else default
    result = main(out=folder)
    for key, value in result.items():
        print(f"{key:>26}: {value:.4g}" if isinstance(value, float) else f"{key:>26}: {value}")
    print(f"wrote {folder / 'cartpole_second_order.png'}")
