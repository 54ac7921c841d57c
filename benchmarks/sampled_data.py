"""Sampled-data loops (issue 22) against the continuous loop: kernel build times and run
times per step, on the quadrotor of ``sensitube.robots.quadrotor``.

    PYTHONPATH=src python3 benchmarks/sampled_data.py [--runs N] [--steps N]

The sampled-data loops hold the quadrotor's geometric controller over each period
(zero-order hold) with its integral action as a memory, ``xi[k+1] = xi[k] + T e_p``, and
integrate the plant with Euler or RK4 sub-steps; the continuous loop is the robot's own
(RK4 of plant and controller). Same plant, same law, same uncertain columns: the
differences are the scheme's. Build times are cold (an empty kernel cache in a temporary
folder): the map kernels of one sensitivity layout plus the simulation kernel. One JSON
object per line; medians of wall-clock runs.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np

from sensitube.cli.bench import median
from sensitube.core.system import ClosedLoopSystem
from sensitube.robots import quadrotor as quad

PERIOD = 0.01


def sampled_quadrotor(integrator: str, substeps: int, compile=None) -> ClosedLoopSystem:
    """The quadrotor's plant and geometric law, sampled with a zero-order hold."""
    n, gains = quad.N_PARAMETERS, quad.DEFAULT_GAINS

    def law(q, xi, r, p):
        return quad.control(q, xi, r, p[:n], gains=gains)

    def memory(q, xi, u, y, r, p):
        return xi + PERIOD * (q[0:3] - r[0:3])

    return ClosedLoopSystem(
        quad.dynamics, law, quad.N_STATES, quad.N_INPUTS, n, quad.REFERENCE_SIZE,
        n_xi=gains.n_integrators, controller_update=memory, sample_period=PERIOD,
        integrator=integrator, substeps=substeps, compile=compile)


def report(**row):
    print(json.dumps(row), flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    n_steps = args.steps
    q0 = quad.hover_state((0.0, 0.0, 1.0, 0.0))
    p = quad.nominal_parameters()
    reference = quad.reference((0.0, 0.0, 1.0, 0.0), (1.0, 0.5, 1.5, 0.5), PERIOD * n_steps)
    uncertainty = quad.physical_uncertainty()
    tracked = dict(parameters=uncertainty.parameter_bounds > 0,
                   initial_states=uncertainty.initial_state_bounds > 0)
    loops = {"continuous rk4": lambda: quad.make_system(),
             "sampled euler x1": lambda: sampled_quadrotor("euler", 1),
             "sampled rk4 x1": lambda: sampled_quadrotor("rk4", 1),
             "sampled rk4 x4": lambda: sampled_quadrotor("rk4", 4)}
    for label, build in loops.items():
        with tempfile.TemporaryDirectory() as cache:
            os.environ["SENSITUBE_CACHE_DIR"] = cache
            start = time.perf_counter()
            system = build()
            system.simulate(q0, p, reference, PERIOD, 2)  # the simulation kernel
            system.propagate(q0, p, reference, PERIOD, 2, **tracked)  # one layout
            system.tubes(q0, p, reference, PERIOD, 2, uncertainty)  # the same layout
            build_s = time.perf_counter() - start
            stages = system.reference_stages(reference, PERIOD, n_steps)
            prop = median(lambda: system.propagate(q0, p, stages, PERIOD, n_steps, **tracked),
                          args.runs)
            tube = median(lambda: system.tubes(q0, p, stages, PERIOD, n_steps, uncertainty,
                                               threads=1), args.runs)
            Q0 = np.repeat(q0[None], 256, axis=0)
            P = np.repeat(p[None], 256, axis=0)
            sim = median(lambda: system.simulate(Q0, P, stages, PERIOD, n_steps), 5)
            per_step = 1e6 / n_steps
            report(loop=label, columns=int(sum(map(np.count_nonzero, tracked.values()))),
                   steps=n_steps, build_s=round(build_s, 2),
                   propagate_us_per_step=round(prop * per_step, 3),
                   tubes_us_per_step=round(tube * per_step, 3),
                   simulate_256_us_per_step=round(sim * per_step, 2),
                   uses_kernels=system.uses_kernels)
    os.environ.pop("SENSITUBE_CACHE_DIR", None)


if __name__ == "__main__":
    main()
