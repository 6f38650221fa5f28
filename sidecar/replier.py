"""The answers to queries (status documents, flush barriers), put from a thread of their own.

A query's reply goes with the querier's congestion control: zenoh-python ignores (and
deprecates) the replier's. A querier that asks with BLOCK and then stops reading (frozen, or
its link saturated) can hold a reply for Zenoh's ``wait_before_close``, 5 s. Answered on the
serving thread, that stalled every robot: a SIGSTOPped querier of 1.2 MB status documents froze
scoring for 5.4 and 5.7 s (fault-injection runs). Here only the other answers wait.

The serving loop decides what each answer says, and when (a flush barrier after everything
before it was handled); this thread only hands the answers to Zenoh, in order. What waits is
bounded by what the adapter admits (``MAX_PENDING_STATUS`` status queries, the flush rates).
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Any, Callable

log = logging.getLogger("actprobe.sidecar")


class QueryReplier:
    """``reply(query, key, payload, encoding, done)`` from any thread; the reply is put (and the
    query dropped, then ``done()`` called) on this object's thread."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="actprobe-replies", daemon=True)
        self._thread.start()

    def reply(self, query: Any, key: Any, payload: Any, encoding: Any, done: Callable[[], None] | None = None) -> None:
        self._queue.put((query, key, payload, encoding, done))

    def close(self, timeout: float = 2.0) -> None:
        """Stop after the answers queued so far (at most ``timeout`` s: a stopped querier may hold one)."""
        self._queue.put(None)
        self._thread.join(timeout)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            query, key, payload, encoding, done = item
            try:
                query.reply(key, payload, encoding=encoding)
            except Exception:  # noqa: BLE001 - the querier is gone, or the session is closing
                log.debug("cannot answer a query", exc_info=True)
            finally:
                try:
                    query.drop()
                except Exception:  # noqa: BLE001
                    pass
                if done is not None:
                    done()
