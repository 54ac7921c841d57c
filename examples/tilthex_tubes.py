"""Tubes of the Tilthex along one rest-to-rest flight, with the paper's uncertainty set.

Propagates the closed loop with its sensitivities once, prints the position and input
tube radii at a few times, and checks them against a handful of perturbed flights.
Run: ``python examples/tilthex_tubes.py [OUT_DIR]``.
"""

import sys
from pathlib import Path

import numpy as np

import sensitube as st
from sensitube.robots.tilthex.reference import rest_to_rest
from sensitube.robots.tilthex import model as tilthex


def main(out: Path) -> None:
    system = tilthex.make_system()
    p = tilthex.nominal_parameters()
    start, goal = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [1.5, -0.5, 1.8, 0.0, 0.0, 0.6]
    reference = rest_to_rest(start, goal, duration=3.0)
    q0 = tilthex.hover_state(start[:3], start[3:])
    nominal = system.propagate(q0, p, reference, dt=0.01, n_steps=300)

    uncertainty = tilthex.physical_uncertainty()        # Sect. V-A: 22 parameters + 3
    position = uncertainty.state_tubes(nominal)[:, :3]   # m
    inputs = uncertainty.input_tubes(nominal)            # rad^2/s^2
    for k in (0, 50, 150, 300):
        print(f"t = {nominal.t[k]:.1f} s: position tube {np.round(1000 * position[k], 3)} mm, "
              f"largest input tube {inputs[k].max():.0f} rad^2/s^2")

    d_p, d_q0 = uncertainty.sample(np.random.default_rng(1), 50)
    runs = system.simulate(q0 + d_q0, p + d_p, reference, 0.01, 300, p_controller=p)
    inside = np.all(np.abs(runs.q[:, :, :3] - nominal.q[:, :3]) <= position + 1e-12, axis=(1, 2))
    print(f"{inside.sum()} of {inside.size} perturbed flights stay inside the position tubes")

    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "tilthex_tubes.npz", t=nominal.t, position=nominal.q[:, :3],
             position_tube=position, input_tube=inputs)
    print(f"wrote {out / 'tilthex_tubes.npz'}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("sensitube-out/examples"))
