"""Helper threads for compiled loops that release the GIL (the renderer's shading, the memory's projection).

:func:`run_split` runs ``work(g, groups)`` for ``g = 0 .. groups - 1``: group 0 on the calling
thread, the others on this process's helper pool, and returns once every group is done, so no
helper still writes into the caller's arrays when it returns or raises.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable

__all__ = ["helper_pool", "run_split", "cores"]

_POOLS: dict[int, tuple[ThreadPoolExecutor, int]] = {}


def cores() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def helper_pool(workers: int) -> ThreadPoolExecutor:
    """This process's helper threads: at least ``workers`` of them, kept for the next call (one pool a
    process, replaced by a larger one when more are asked).

    Keyed by the process id: a forked child (a DataLoader worker) inherits its parent's pool object
    but not its threads, so it makes its own.
    """
    pid = os.getpid()
    pool, size = _POOLS.get(pid, (None, 0))
    if pool is None or size < workers:
        if pool is not None:
            pool.shutdown(wait=False)  # its threads end once idle; tasks already queued still run
        pool = ThreadPoolExecutor(workers, thread_name_prefix="posenoise-helper")
        _POOLS[pid] = (pool, workers)
    return pool


def run_split(work: Callable[[int, int], None], groups: int) -> None:
    """``work(g, groups)`` for every group ``g`` (``groups >= 1``), group 0 here and the rest on
    :func:`helper_pool`. Every group finishes before anything is raised; the calling thread's own
    error takes precedence over a helper's."""
    helpers = [helper_pool(groups - 1).submit(work, g, groups) for g in range(1, groups)]
    try:
        work(0, groups)
    finally:
        wait(helpers)  # every helper done before anything is raised or read: none still writes
    for f in helpers:
        f.result()
