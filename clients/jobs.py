"""One worker thread per client or tap: where the work that must not run on a Zenoh thread (or in
the caller's control loop) goes. Zenoh's callbacks and the caller only queue ``(fn, args)``; a
failing job is logged and the worker goes on, since one bad reply or turn must not stop the rest.
A daemon thread, so a put blocked under back-pressure can never keep the process from exiting.
"""

from __future__ import annotations

import logging
import queue
import threading
STOP = (None, ())  # queue this to end the worker


def start_worker(jobs: queue.SimpleQueue, name: str, log: logging.Logger) -> threading.Thread:
    """A daemon thread running the ``(fn, args)`` jobs of ``jobs`` in order until ``STOP``."""

    def work() -> None:
        while True:
            fn, args = jobs.get()
            if fn is None:
                return
            try:
                fn(*args)
            except Exception:  # noqa: BLE001 - the worker must outlive any one bad job
                log.exception("%s: job %s failed", name, getattr(fn, "__name__", fn))

    thread = threading.Thread(target=work, name=name, daemon=True)
    thread.start()
    return thread

