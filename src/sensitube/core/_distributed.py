"""Campaign batches on a dask.distributed cluster (``--scheduler ADDRESS``).

:func:`iterate_batches` is what :func:`sensitube.core.campaign.reduce_batches` (and so
:func:`~sensitube.core.campaign.simulate_batches`) calls when it is given a scheduler. The system is pickled once (its traced CasADi functions and
sizes, see :meth:`ClosedLoopSystem.__getstate__`) and scattered to every worker with
the stage references; each task then carries only its rows of perturbations. A worker
builds the C kernels on first use, loading them from its own cache directory (or
compiling them once), so results are those of an in-process run with the same seed:
runs do not interact, and the kernels are the same generated code.

Given an address, each call opens a client and closes it when its batches are back
(a campaign makes a few calls, each of seconds or more); given a ``distributed.Client``,
it uses that one and leaves it open.

It keeps at most ``window`` batches submitted or waiting to be handed over in order,
so a campaign reduced batch by batch holds O(window x batch) results, not all of them.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from .._engine import environment

__all__ = ["iterate_batches", "connect", "check_address"]


def _import_distributed():
    try:
        import distributed
    except ImportError as error:  # the optional extra is missing
        raise RuntimeError(
            "a scheduler was given but dask.distributed is not installed: "
            "pip install 'sensitube[dask]' (or run without --scheduler)"
        ) from error
    return distributed


def check_address(address: str) -> str:
    """``address`` if it reads as a scheduler address (``tcp://host:port``, ``host:port``,
    ...), else a ``ValueError`` naming it; connects to nothing. Checked before a client
    is built, since a client built on a malformed address fails only when it is
    garbage-collected, after a 60 s timeout."""
    _import_distributed()
    from distributed.comm.addressing import get_address_host_port, normalize_address

    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"--scheduler {address!r}: expected an address such as tcp://host:8786")
    try:
        normal = normalize_address(address)
        if normal.split("://", 1)[0] in ("tcp", "tls", "ws", "wss"):
            get_address_host_port(normal)
    except ValueError as error:
        raise ValueError(f"--scheduler {address!r}: not a scheduler address such as "
                         f"tcp://host:8786 ({error})") from None
    return address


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
    check_address(scheduler)
    try:
        client = distributed.Client(scheduler, set_as_default=False,
                                    timeout=environment.dask_timeout())
    except (OSError, TimeoutError) as error:
        raise ValueError(f"cannot reach the dask scheduler at {scheduler!r}: {error}") from None
    try:
        yield client
    finally:
        client.close()


def iterate_batches(run_batch, system, perturbations, bounds, stages, dt, n_steps, advance,
                    scheduler, window: int | None = None):
    """Yield ``(index, (q, u))`` for the batches of ``bounds`` in their order, computed on
    the cluster with at most ``window`` batches (default: twice the workers' threads, at
    least 2) submitted but not yet yielded. Each worker calls
    ``run_batch(system, q0, p, p_controller, stages, dt, n_steps, offset)``
    (:func:`sensitube.core.campaign.simulate_rows`), a module-level function that dask
    pickles by reference."""
    from . import interrupts

    distributed = _import_distributed()
    with connect(scheduler) as client:
        if window is None:
            window = max(2, 2 * sum(client.nthreads().values()))
        shared_system, shared_stages = client.scatter([system, np.asarray(stages)],
                                                      broadcast=True, hash=False)
        submitted = {}
        pending = distributed.as_completed(loop=client.loop)
        done = {}
        following, next_to_submit = 0, 0
        try:
            while following < len(bounds):
                while next_to_submit < len(bounds) and len(submitted) + len(done) < window:
                    start, stop = bounds[next_to_submit]
                    runs = perturbations.rows(start, stop)
                    future = client.submit(run_batch, shared_system, runs.q0, runs.p,
                                           runs.p_controller, shared_stages, float(dt),
                                           int(n_steps), start, pure=False)
                    submitted[future] = next_to_submit
                    pending.add(future)
                    next_to_submit += 1
                future = next(pending)
                index = submitted.pop(future)
                done[index] = future.result()
                start, stop = bounds[index]
                advance(stop - start)
                interrupts.checkpoint()
                while following in done:
                    yield following, done.pop(following)
                    following += 1
        finally:
            client.cancel(list(submitted) + [shared_system, shared_stages])
