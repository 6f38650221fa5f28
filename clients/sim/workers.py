"""Spread simulation jobs over worker processes.

robosuite and torch are CPU-bound and single-threaded per env, so the sim commands use one
process per core. Workers are *spawned*, never forked: a forked child would inherit the parent's
Zenoh session and torch thread pools, neither of which survives a fork.
"""

from __future__ import annotations

import os
import queue
from typing import Any, Callable, Sequence, TypeVar

J = TypeVar("J")
R = TypeVar("R")

# Where report_progress() sends its counts: the parent's queue in a worker process, a direct
# call when the job runs inline, nothing when nobody follows the progress.
_progress_sink: Any = None


class _Inline:
    def __init__(self, on_progress: Callable[[int], Any]) -> None:
        self.put = on_progress


def _set_progress_sink(sink: Any) -> None:  # the pool's initializer, in each worker
    global _progress_sink
    _progress_sink = sink


_reported = 0  # what this worker's current job has put on the sink (see _run_counted)


def report_progress(n: int = 1) -> None:
    """Tell the parent that ``n`` more items of this job are done (for its progress bar)."""
    global _reported
    if _progress_sink is not None:
        _progress_sink.put(n)
        _reported += n


def _run_counted(fn_and_job: tuple) -> tuple[Any, int]:
    """A job in a worker, with the progress it reported: a queue's put is flushed by a feeder
    thread, so a job's last counts can reach the parent after its result does; the parent waits
    for this many."""
    global _reported
    fn, job = fn_and_job
    _reported = 0
    result = fn(job)
    return result, _reported


def single_threaded() -> None:
    """One torch thread in this process (called first in every worker): with one process per core,
    torch's own thread pool would only make the workers fight over the cores."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def map_in_processes(fn: Callable[[J], R], jobs: Sequence[J], on_progress: Callable[[int], Any] | None = None) -> list[R]:
    """``[fn(job) for job in jobs]``, one spawned process per job (inline when there is one job).
    ``fn`` must be a module-level function and each job picklable (they cross a process pipe
    on this machine only). ``on_progress(n)`` is called in this process for every
    ``report_progress(n)`` of a job."""
    global _progress_sink
    if len(jobs) <= 1:
        _progress_sink = _Inline(on_progress) if on_progress is not None else None
        try:
            return [fn(j) for j in jobs]
        finally:
            _progress_sink = None
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    sink = ctx.Queue() if on_progress is not None else None
    with ctx.Pool(len(jobs), initializer=_set_progress_sink, initargs=(sink,)) as pool:
        result = pool.map_async(_run_counted, [(fn, j) for j in jobs], chunksize=1)
        got = 0
        while sink is not None and not result.ready():
            try:
                n = sink.get(timeout=0.2)
            except queue.Empty:
                continue
            on_progress(n)
            got += n
        out = result.get()
        reported = sum(count for _, count in out)
        while sink is not None and got < reported:  # counts still in the queue's pipe
            n = sink.get(timeout=30)
            on_progress(n)
            got += n
        return [r for r, _ in out]
