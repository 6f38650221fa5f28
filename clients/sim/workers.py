"""Spread simulation jobs over worker processes.

robosuite and torch are CPU-bound and single-threaded per env, so the sim commands use one
process per core. Workers are *spawned*, never forked: a forked child would inherit the parent's
Zenoh session and torch thread pools, neither of which survives a fork.
"""

from __future__ import annotations

import os
from typing import Callable, Sequence, TypeVar

J = TypeVar("J")
R = TypeVar("R")


def single_threaded() -> None:
    """One torch thread in this process (called first in every worker): with one process per core,
    torch's own thread pool would only make the workers fight over the cores."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def map_in_processes(fn: Callable[[J], R], jobs: Sequence[J]) -> list[R]:
    """``[fn(job) for job in jobs]``, one spawned process per job (inline when there is one job).
    ``fn`` must be a module-level function and each job picklable (they cross a process pipe
    on this machine only)."""
    if len(jobs) <= 1:
        return [fn(j) for j in jobs]
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        return pool.map(fn, jobs, chunksize=1)
