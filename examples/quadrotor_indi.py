r"""clss-py's INDI quadrotor, rebuilt, against the numbers clss-py publishes.

Run: ``PYTHONPATH=src python3 examples/quadrotor_indi.py [OUT_DIR]`` (writes
``OUT_DIR/quadrotor_indi.json``; default ``sensitube-out/examples``).

The loop is the one of the authors' public scripts (A. Afifi et al.,
github.com/amr-nader/clss-py, ``tests/quadrotor_indi_validate.py`` with
``robots/quadrotor_indi.py``): a quadrotor under INDI
(:mod:`sensitube.robots.quadrotor_indi`: Smeur, Chu and de Croon, JGCD 39(2), 2016;
Tal and Karaman, CDC 2018) at 50 Hz, explicit Euler steps of dt = 1/50 s, 125 steps
(T = 2.5 s), the quintic rest-to-rest move (0, 0, 0) -> (0.5, 0, 0.5) m in 2 s at yaw 0,
gains kp = 5, kd = 2 sqrt 5, kR = 150, k_omega = 2 sqrt 150, the platform
``CLSS_PY_MODEL`` (0.5 kg, J = 0.1 I kg m^2, k_f = 6.7e-5 N/(rad/s)^2,
k_tau = 1e-6 N m/(rad/s)^2, arm 0.155 m, inputs the squared rotor speeds). The
reference values are issue 22's, from running clss-py at T = 2.5 s. Each period: the
input from the state and INDI's memory, the sensor (linear and angular acceleration of
the true plant), one Euler step of the plant with the input held, the memory updated.

Here it is the sampled-data :class:`~sensitube.ClosedLoopSystem` of
:func:`sensitube.robots.quadrotor_indi.make_system` (``integrator="euler"``,
``substeps=1``, ``sample_period=1/50``), and the numbers come from ``system.propagate``:
its Π is the exact derivative of the discrete loop,
:math:`S_{k+1} = \partial x_{k+1}/\partial x_k\, S_k + \partial x_{k+1}/\partial p`
with :math:`x = (q, \xi)`, which is what clss-py's scripts propagate too
(``docs/sampled_data.md``).

Result: the 12-state Euler-angle loop reproduces the six numbers to better than 5e-6
relative (the reference is given to five digits). The differences of model:

- **Attitude state.** clss-py steps the Z-Y-X Euler angles; the quadrotor of
  :mod:`sensitube.robots.quadrotor` stores :math:`\mathrm{vec}(R)` (18 states). The
  example flies ``attitude="euler"`` (12 states, :func:`~sensitube.robots.
  quadrotor_indi.euler_dynamics`) to reproduce the numbers, and prints the vec(R) loop
  beside it: x, dx/dm and dx/dk_f move by at most 1.3e-4, but z by 2e-3 relative and
  dz/dm, dz/dk_f by a third (-0.00616 and 46.13 instead of -0.00929 and 69.67). An Euler
  step :math:`R + dt\, R[\omega]_\times` leaves SO(3) at order :math:`(\omega\, dt)^2`
  and the orthonormalisation term (:math:`k_R = 2`) pulls it back only slowly; that
  stretches the thrust axis and the gravity in body coordinates, and the z sensitivities
  are small (INDI rejects a mass or thrust error through the measured acceleration), so
  that small absolute change is a large fraction of them. With one RK4 step per period
  the two states give the same loop (z = 0.498520, dz/dm = -0.008621 on both, within
  1e-6 relative), which is also 7 % from the Euler loop in dz/dm: clss-py's numbers are
  those of its Euler scheme.
- **One k_f.** clss-py has one thrust coefficient for the four rotors; here each rotor
  has its own (``k_f1..k_f4``, likewise ``k_tau``), so clss-py's dx/dk_f is the sum of
  the four columns of Pi.
- **Angle rates and the gyroscopic term.** clss-py maps the body rates to angle rates
  with the world-rate matrix (its ``rpyDerivative``) where the body-rate map
  (:func:`~sensitube.robots.quadrotor_indi.euler_rates`) belongs, and its skew helper
  has :math:`+v_x` where :math:`-v_x` belongs in the second row (used in
  :math:`\omega\times J\omega` and the CoM terms; with :math:`r_c = 0` its inertia about
  the centre is also an element-wise product). All of these vanish along this move: it
  stays in the x-z plane (roll, yaw, :math:`\omega_x`, :math:`\omega_z` and their m and
  k_f sensitivities stay zero) with :math:`r_c = 0`. Other moves, or the r_c columns of
  Pi, would differ.
- **INDI's memory at t = 0.** clss-py starts from :math:`a_0 = -g e_3`, :math:`u_0 = 0`;
  here :math:`\xi = 0` is the nominal hover (:math:`a_0 = 0`, :math:`u_0 = \bar u`).
  Both give the same first input, hence the same loop (``tests/test_quadrotor_indi.py``).
"""

import json
import sys
from pathlib import Path

import numpy as np

from sensitube.robots import quadrotor as quad
from sensitube.robots import quadrotor_indi as qi

DT, N_STEPS = 1.0 / 50.0, 125
START, GOAL, DURATION = (0.0, 0.0, 0.0, 0.0), (0.5, 0.0, 0.5, 0.0), 2.0
#: issue 22's table: clss-py at T = 2.5 s
REFERENCE = {"x": 0.48441, "z": 0.49968, "dx/dm": -0.083451, "dx/dk_f": 611.79,
             "dz/dm": -0.0092925, "dz/dk_f": 69.671}
LABELS = {"x": "x(T) [m]", "z": "z(T) [m]", "dx/dm": "dx/dm [m/kg]",
          "dx/dk_f": "dx/dk_f [m/(N/(rad/s)^2)]", "dz/dm": "dz/dm [m/kg]",
          "dz/dk_f": "dz/dk_f [m/(N/(rad/s)^2)]"}


def loop_numbers(attitude: str) -> dict:
    """The six quantities of the table for the loop on the ``attitude`` state."""
    p = quad.nominal_parameters(model=qi.CLSS_PY_MODEL)
    q0 = np.zeros(12) if attitude == "euler" else quad.hover_state()
    reference = qi.QuinticReference(START, GOAL, DURATION)
    system = qi.make_system(model=qi.CLSS_PY_MODEL, gains=qi.CLSS_PY_GAINS,
                            sample_period=DT, integrator="euler", substeps=1,
                            attitude=attitude)
    trajectory = system.propagate(q0, p, reference, DT, N_STEPS)
    q, Pi = trajectory.q, trajectory.Pi
    thrust = quad.PARAMETER_SLICES["thrust_coefficients"]
    x, z = 0, 2
    return {"x": float(q[-1, x]), "z": float(q[-1, z]),
            "dx/dm": float(Pi[-1, x, 0]), "dx/dk_f": float(Pi[-1, x, thrust].sum()),
            "dz/dm": float(Pi[-1, z, 0]), "dz/dk_f": float(Pi[-1, z, thrust].sum())}


def main(out: Path = Path("sensitube-out/examples")) -> dict:
    """Print the table and write ``out/quadrotor_indi.json``; returns its numbers:
    ``{"reference": ..., "euler": ..., "matrix": ..., "path": ...}``."""
    numbers = {"reference": REFERENCE, "euler": loop_numbers("euler"),
               "matrix": loop_numbers("matrix"),
               "path": "ClosedLoopSystem.propagate"}
    print(f"clss-py's INDI loop at T = {N_STEPS * DT:g} s ({numbers['path']})")
    print(f"{'quantity':27s} {'clss-py':>10s} {'Euler angles':>13s} {'rel. diff':>10s} "
          f"{'vec(R)':>11s} {'rel. diff':>10s}")
    for key, expected in REFERENCE.items():
        euler, matrix = numbers["euler"][key], numbers["matrix"][key]
        print(f"{LABELS[key]:27s} {expected:10.5g} {euler:13.7g} {euler / expected - 1:10.1e} "
              f"{matrix:11.6g} {matrix / expected - 1:10.1e}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "quadrotor_indi.json").write_text(json.dumps(numbers, indent=2) + "\n")
    return numbers


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("sensitube-out/examples"))
