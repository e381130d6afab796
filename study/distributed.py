"""Monte Carlo lanes on a Dask distributed cluster (``dstr sweep --dask ADDRESS``).

One task per block of lanes: each task runs :func:`study.sampled.run_batch` on a worker with the
same system (pickled: config, design, plant, effects and trace travel with it) and returns the
block's :class:`study.sampled.BatchResult`. A lane's numbers depend only on its config and seed,
never on the block or the machine it ran in, so the results equal a local run bit for bit (on
workers with the same NumPy, numba and libm). Dask is imported only here, when the option is used.
"""

from __future__ import annotations

__all__ = ["dask_runner", "CONNECT_TIMEOUT_S", "run_block"]

#: How long to wait for the scheduler to answer (s).
CONNECT_TIMEOUT_S = 30.0


def run_block(sys, lanes, duration):
    """One task: a block of lanes on a worker."""
    from study.sampled import run_batch

    return run_batch(sys, lanes, duration)


def dask_runner(sys, address: str, duration: float):
    """``(runner, client)``: ``runner(blocks)`` submits one task per block to the scheduler at
    ``address`` and gathers the results in order; the caller closes ``client``.

    Raises
    ------
    ValueError
        Dask is not installed, or the scheduler cannot be reached within :data:`CONNECT_TIMEOUT_S`.
    """
    try:
        from dask.distributed import Client
    except ImportError:
        raise ValueError("sweep.dask needs Dask: pip install 'dask[distributed]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"sweep.dask: cannot reach the Dask scheduler at {address!r} within "
                         f"{CONNECT_TIMEOUT_S:g} s: {exc}") from None

    def runner(blocks):
        futures = [client.submit(run_block, sys, b, duration, pure=False) for b in blocks]
        return client.gather(futures)

    return runner, client
