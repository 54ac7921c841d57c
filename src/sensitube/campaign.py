"""Perturbed nonlinear simulations in batches: in-process, or on a dask cluster.

A campaign is a list of perturbations ``(q0, p, p_controller)`` simulated along one
reference. :func:`simulate_batches` evaluates the reference once at the RK4 stage
times, cuts the runs into batches, simulates each batch in one call
(:meth:`ClosedLoopSystem.simulate_stages`) and stacks the results in the original
order. Each run is computed on its own (batches only group calls), so the outcome does
not depend on the batch size or on where the batches ran: with ``scheduler`` set, the
batches go to the workers of a dask.distributed cluster (see
:mod:`sensitube._distributed` and ``docs/performance.md``) and come back identical.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .system import ClosedLoopSystem, DivergenceError

__all__ = ["Perturbations", "simulate_batches"]


@dataclass(frozen=True)
class Perturbations:
    """``B`` runs: plant initial states ``q0 (B, n_q)``, plant parameters ``p (B, n_p)``
    and controller parameters ``p_controller (B, n_p)``."""

    q0: np.ndarray
    p: np.ndarray
    p_controller: np.ndarray

    def __post_init__(self):
        sizes = {self.q0.shape[0], self.p.shape[0], self.p_controller.shape[0]}
        if len(sizes) != 1:
            raise ValueError(f"q0, p and p_controller must have one row per run, got {sizes}")

    def __len__(self) -> int:
        return self.q0.shape[0]

    def rows(self, start: int, stop: int) -> "Perturbations":
        return Perturbations(self.q0[start:stop], self.p[start:stop], self.p_controller[start:stop])

    @classmethod
    def around(cls, q0, p, d_q0, d_p, p_controller=None) -> "Perturbations":
        """Nominal ``q0, p`` plus sampled deviations; the controller keeps ``p`` by default."""
        d_q0, d_p = np.atleast_2d(d_q0), np.atleast_2d(d_p)
        controller = np.broadcast_to(p if p_controller is None else p_controller, d_p.shape)
        return cls(q0 + d_q0, p + d_p, np.array(controller))


def simulate_batches(
    system: ClosedLoopSystem,
    perturbations: Perturbations,
    reference,
    dt: float,
    n_steps: int,
    batch_size: int = 250,
    scheduler=None,
    advance: Callable[[int], None] = lambda n: None,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate every run; returns ``q (B, N+1, n_q)`` and ``u (B, N+1, n_u)``.

    ``reference`` is anything :meth:`ClosedLoopSystem.reference_stages` takes; it is
    evaluated here, once, and only the stage array travels. ``scheduler`` is the
    address of a dask.distributed scheduler (``"tcp://host:8786"``) or a
    ``distributed.Client``; ``None`` runs in this process. ``advance(n)`` is called as
    batches finish (for progress bars).

    Raises
    ------
    DivergenceError
        For the first diverging batch; ``sample`` is the run's index in
        ``perturbations``.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    stages = system.reference_stages(reference, dt, n_steps)
    bounds = [(i, min(i + batch_size, len(perturbations)))
              for i in range(0, len(perturbations), batch_size)]
    if scheduler:
        from ._distributed import map_batches

        results = map_batches(system, perturbations, bounds, stages, dt, n_steps, advance,
                              scheduler)
    else:
        results = []
        for start, stop in bounds:
            runs = perturbations.rows(start, stop)
            results.append(simulate_rows(system, runs.q0, runs.p, runs.p_controller, stages,
                                         dt, n_steps, start))
            advance(stop - start)
    q = np.concatenate([r[0] for r in results]) if results else np.zeros((0, n_steps + 1, system.n_q))
    u = np.concatenate([r[1] for r in results]) if results else np.zeros((0, n_steps + 1, system.n_u))
    return q, u


def simulate_rows(system: ClosedLoopSystem, q0, p, p_controller, stages, dt, n_steps,
                  offset: int = 0):
    """One batch: ``q (b, N+1, n_q)``, ``u (b, N+1, n_u)`` from arrays only (this is what
    a dask worker runs). A divergence names the run as ``offset`` + its row."""
    q0 = np.atleast_2d(q0)
    x0 = np.hstack([q0, np.zeros((q0.shape[0], system.n_xi))])
    try:
        x, u = system.simulate_stages(x0, p, p_controller, stages, dt, n_steps)
    except DivergenceError as error:
        raise DivergenceError(error.step, error.time, offset + (error.sample or 0),
                              error.quantity) from None
    return np.ascontiguousarray(x[..., : system.n_q]), u
