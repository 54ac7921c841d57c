"""Peak memory of a Tilthex Monte Carlo campaign: materialised against reduced per batch.

Both modes compute what ``sensitube validate`` reports for one case and what its
figure needs: runs inside the proposed position tube, the largest deviation/radius
ratio, the envelope of the deviations, and the first ``--keep`` runs. ``materialise``
stacks every run (:func:`sensitube.core.campaign.simulate_batches`) and reduces afterwards;
``reduce`` hands each batch to a reducer (:func:`sensitube.core.campaign.reduce_batches`).
Run it under ``/usr/bin/time -v`` and read "Maximum resident set size"::

    /usr/bin/time -v python benchmarks/campaign_memory.py --mode reduce --samples 10000
    /usr/bin/time -v python benchmarks/campaign_memory.py --mode materialise \\
        --samples 200 --duration 200

The printed counts are the same in both modes (the runs are the same).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sensitube.core.campaign import Perturbations, reduce_batches, sample_deviations, simulate_batches
from sensitube.robots.tilthex.reference import rest_to_rest
from sensitube.robots.tilthex import model as tilthex


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("materialise", "reduce"), required=True)
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--duration", type=float, default=3.0, help="s (default 3: N = 300)")
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--batch-size", type=int, default=250)
    parser.add_argument("--keep", type=int, default=20, help="runs kept for a figure")
    args = parser.parse_args()

    began = time.perf_counter()
    n_steps = int(round(args.duration / args.dt))
    start, goal = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [2.0, 1.0, 2.0, 0.0, 0.0, 0.5]
    reference = rest_to_rest(start, goal, min(args.duration, 3.0))
    system = tilthex.make_system()
    p, q0 = tilthex.nominal_parameters(), tilthex.hover_state(start[:3], start[3:])
    uncertainty = tilthex.physical_uncertainty()
    nominal = system.propagate(q0, p, reference, args.dt, n_steps)
    centre = nominal.q[:, :3]
    radius = uncertainty.state_tubes(nominal)[:, :3]
    del nominal
    d_p, d_q0 = sample_deviations(uncertainty, np.random.default_rng(2024), args.samples)
    runs = Perturbations.around(q0, p, d_q0, d_p)

    totals = {"inside": 0, "worst_ratio": 0.0}
    envelope = np.zeros_like(centre)
    kept = []

    def reducer(first, q, u):
        deviation = np.abs(q[:, :, :3] - centre)
        totals["inside"] += int(np.all(deviation <= radius * (1 + 1e-9) + 1e-12, axis=(1, 2)).sum())
        positive = radius > 1e-12
        totals["worst_ratio"] = max(totals["worst_ratio"],
                                    float(np.max(deviation[:, positive] / radius[positive])))
        np.maximum(envelope, deviation.max(axis=0), out=envelope)
        kept.extend(q[: max(0, args.keep - len(kept)), :, :3].copy())

    if args.mode == "reduce":
        reduce_batches(system, runs, reference, args.dt, n_steps, reducer,
                       batch_size=args.batch_size)
    else:
        q, u = simulate_batches(system, runs, reference, args.dt, n_steps,
                                batch_size=args.batch_size)
        reducer(0, q, u)
    print(json.dumps({"mode": args.mode, "samples": args.samples, "n_steps": n_steps,
                      "batch_size": args.batch_size, **totals,
                      "envelope_max_m": float(envelope.max()), "kept": len(kept),
                      "wall_s": round(time.perf_counter() - began, 2)}))


if __name__ == "__main__":
    main()
