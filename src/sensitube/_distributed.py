"""Campaign batches on a dask.distributed cluster (``--scheduler ADDRESS``).

:func:`map_batches` is what :func:`sensitube.campaign.simulate_batches` calls when it
is given a scheduler. The system is pickled once (its traced CasADi functions and
sizes, see :meth:`ClosedLoopSystem.__getstate__`) and scattered to every worker with
the stage references; each task then carries only its rows of perturbations. A worker
builds the C kernels on first use, loading them from its own cache directory (or
compiling them once), so results are those of an in-process run with the same seed:
runs do not interact, and the kernels are the same generated code.

Given an address, each call opens a client and closes it when its batches are back
(a campaign makes a few calls, each of seconds or more); given a ``distributed.Client``,
it uses that one and leaves it open.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np

__all__ = ["map_batches", "connect"]


def _import_distributed():
    try:
        import distributed
    except ImportError as error:  # the optional extra is missing
        raise RuntimeError(
            "a scheduler was given but dask.distributed is not installed: "
            "pip install 'sensitube[dask]' (or run without --scheduler)"
        ) from error
    return distributed


@contextmanager
def connect(scheduler):
    """A ``distributed.Client`` for ``scheduler``: an address (opened and closed here,
    waiting up to ``$SENSITUBE_DASK_TIMEOUT``, default 30 s) or a Client (used as it is)."""
    distributed = _import_distributed()
    if isinstance(scheduler, distributed.Client):
        yield scheduler
        return
    if not isinstance(scheduler, str):
        raise TypeError(f"scheduler must be an address string or a distributed.Client, "
                        f"got {type(scheduler).__name__}")
    try:
        client = distributed.Client(scheduler, set_as_default=False,
                                    timeout=os.environ.get("SENSITUBE_DASK_TIMEOUT", "30s"))
    except (OSError, TimeoutError) as error:
        raise ValueError(f"cannot reach the dask scheduler at {scheduler!r}: {error}") from None
    try:
        yield client
    finally:
        client.close()


def _run_batch(system, q0, p, p_controller, stages, dt, n_steps, offset):
    from .campaign import simulate_rows

    return simulate_rows(system, q0, p, p_controller, stages, dt, n_steps, offset)


def map_batches(system, perturbations, bounds, stages, dt, n_steps, advance, scheduler):
    """Simulate the batches ``perturbations.rows(start, stop)`` for ``(start, stop)`` in
    ``bounds`` on the cluster; their ``(q, u)`` in the order of ``bounds``."""
    distributed = _import_distributed()
    with connect(scheduler) as client:
        shared_system, shared_stages = client.scatter([system, np.asarray(stages)],
                                                      broadcast=True, hash=False)
        futures = {}
        for index, (start, stop) in enumerate(bounds):
            runs = perturbations.rows(start, stop)
            future = client.submit(_run_batch, shared_system, runs.q0, runs.p,
                                   runs.p_controller, shared_stages, float(dt), int(n_steps),
                                   start, pure=False)
            futures[future] = index
        results = [None] * len(bounds)
        try:
            for future in distributed.as_completed(list(futures), loop=client.loop):
                index = futures[future]
                results[index] = future.result()
                start, stop = bounds[index]
                advance(stop - start)
        finally:
            client.cancel(list(futures) + [shared_system, shared_stages])
    return results
