"""Task embeddings and the LSTM initial state they give, cached per distinct text (or vector),
least recently used evicted; new texts embedded off the serving thread.

Embedding a new instruction with the MiniLM sentence model takes 25-50 ms (a short text) to
0.3-0.6 s (4 kB and longer: 256 tokens) of one core on the test machine (docs/performance.md,
memory): on the serving thread that stalls every robot. So when a worker is enabled (the Zenoh
adapter enables it with a ``wake`` callable), a text the cache does not hold is handed to one
embedding thread and ``index`` raises ``EmbeddingPending``; the engine parks that episode's
messages until ``take_finished`` reports the text done, and meanwhile serves everyone else.
Table embedders and client-sent vectors cost microseconds and are resolved inline.

The worker takes the robots in turn, each robot's texts oldest first: a queue in arrival order
let one robot's 60 new 4 kB texts (its quota for a minute) hold another robot's new text 12.8 s
(a security test); now it waits for at most one text of each other robot.

Only the step-0 chunk of an episode reads its initial state, and only in the round it joins: a
row handed out since the last scored round is never evicted (``rounds_scored`` clears that).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict, deque
from typing import Callable

import numpy as np

from ..clients.protocol import ProtocolError
from ..models.embedders import EmbeddingError, TableEmbedder, resolve

log = logging.getLogger("actprobe.sidecar")

# Texts queued for the embedding thread, at most, whatever robots bring them: each robot's quota
# (max_new_tasks_per_minute) does not bound many names. 12,000 step-0 messages under 12,000 names
# had queued 11,999 texts (about 40 minutes of the thread's work, a reviewer measured), and kept
# them queued after their step 0 was refused. Beyond it a new text is refused ``rate_limited``.
MAX_QUEUED_TEXTS = 256


class EmbeddingPending(Exception):
    """The text is being embedded by the worker; its episode waits."""

    def __init__(self, text: str) -> None:
        super().__init__(text)
        self.text = text


class TaskCache:
    def __init__(self, probe, embedder, capacity: int = 1024, wake: Callable[[], None] | None = None) -> None:
        self.probe, self.embedder, self.capacity = probe, embedder, int(capacity)
        members, hidden = probe.members, probe.hidden
        self.h0 = np.zeros((members, self.capacity, hidden), np.float32)
        self.c0 = np.zeros_like(self.h0)
        self._index: OrderedDict[str | bytes, int] = OrderedDict()  # text or vector bytes -> row
        self._free = list(range(self.capacity - 1, -1, -1))
        self._in_round: set[int] = set()  # rows an unscored round may still read
        self._wake = wake
        self._worker = False
        self._jobs = threading.Condition()  # guards _waiting; the worker waits on it
        self._waiting: OrderedDict[str, deque[str]] = OrderedDict()  # robot -> its texts to embed, in turn
        self._queued: set[str] = set()
        self._done: deque = deque()  # (text, vector | ProtocolError), appended by the worker
        self._failed: dict[str, ProtocolError] = {}
        self.evictions = 0
        if wake is not None and not isinstance(embedder, TableEmbedder):
            self._worker = True
            threading.Thread(target=self._work, name="actprobe-embed", daemon=True).start()

    def __len__(self) -> int:
        return len(self._index)

    @property
    def pending(self) -> int:
        return len(self._queued)

    def holds(self, task: str | None, vector: np.ndarray | None) -> bool:
        return self.key_of(task, vector) in self._index

    @staticmethod
    def key_of(task: str | None, vector: np.ndarray | None) -> object:
        """What the cache knows a task by: its text, or its vector's bytes."""
        return task if vector is None else _vector_key(vector)

    def index(self, task: str | None, vector: np.ndarray | None, robot: str = "") -> int:
        """The cache row of this task's initial state: cached, computed now, or (a text, with
        the worker on) ``EmbeddingPending`` after queueing it in ``robot``'s turn. ProtocolError
        for a text or vector that cannot be embedded."""
        key = task if vector is None else _vector_key(vector)
        row = self._index.get(key)
        if row is not None:
            self._index.move_to_end(key)
            self._in_round.add(row)
            return row
        if vector is None and task in self._failed:
            raise self._failed.pop(task)
        if vector is None and self._worker:
            if task not in self._queued:
                if len(self._queued) >= MAX_QUEUED_TEXTS:
                    raise ProtocolError("rate_limited", f"{len(self._queued)} task texts are waiting to be embedded "
                                                        f"(the most this sidecar queues); send it again later")
                self._queued.add(task)
                with self._jobs:
                    mine = self._waiting.get(robot)
                    if mine is None:
                        mine = self._waiting[robot] = deque()
                    mine.append(task)
                    self._jobs.notify()
            raise EmbeddingPending(task)
        return self._insert(key, self._vector(task, vector))

    def cancel(self, task: str, robot: str = "") -> None:
        """No episode waits for ``task`` any more (its step 0 was refused): take it out of
        ``robot``'s turn unless the worker has it already."""
        with self._jobs:
            mine = self._waiting.get(robot)
            if mine is None or task not in mine:
                return  # being embedded, or done: it is cached when it finishes
            mine.remove(task)
            if not mine:
                del self._waiting[robot]
        self._queued.discard(task)

    def take_finished(self) -> list[str]:
        """Texts the worker has finished (now cached, or failed: their next ``index`` raises the
        error once). Serving thread only."""
        texts = []
        while self._done:
            text, result = self._done.popleft()
            self._queued.discard(text)
            if isinstance(result, ProtocolError):
                self._failed[text] = result
            else:
                try:
                    self._insert(text, result)
                except ProtocolError as exc:
                    self._failed[text] = exc
            texts.append(text)
        return texts

    def rounds_scored(self) -> None:
        """Every round that read an initial state has been scored: any row may be evicted again."""
        self._in_round.clear()

    # ---- internals ------------------------------------------------------------------------------
    def _vector(self, task: str | None, vector: np.ndarray | None) -> np.ndarray:
        try:
            v = resolve(self.embedder, text=task, vector=vector)
        except EmbeddingError as exc:
            raise ProtocolError("bad_embedding" if vector is not None else "unknown_task", str(exc)) from None
        except Exception as exc:
            raise ProtocolError("unknown_task", f"cannot embed task {task!r:.80}: {exc}") from None
        return np.array(v, np.float32).reshape(-1)  # a copy: the cache's array is the embedder's own

    def _insert(self, key: str | bytes, v: np.ndarray) -> int:
        if v.shape[0] != self.probe.embed_dim:
            raise ProtocolError("bad_embedding", f"embedding has dimension {v.shape[0]}, the model expects {self.probe.embed_dim}")
        if not self._free:
            victim = next((k for k, r in self._index.items() if r not in self._in_round), None)
            if victim is None:
                raise ProtocolError("rate_limited", f"more than {self.capacity} new task texts in one batch "
                                                    f"(task_cache_size)")
            self._free.append(self._index.pop(victim))
            self.evictions += 1
        row = self._free.pop()
        h0, c0 = self.probe.initial_state(v[None])
        self.h0[:, row], self.c0[:, row] = h0[:, 0], c0[:, 0]
        self._index[key] = row
        self._in_round.add(row)
        return row

    def _next_text(self) -> str:
        """The oldest text of the robot whose turn it is (it goes to the back of the line)."""
        with self._jobs:
            while not self._waiting:
                self._jobs.wait()
            robot, texts = next(iter(self._waiting.items()))
            text = texts.popleft()
            if texts:
                self._waiting.move_to_end(robot)
            else:
                del self._waiting[robot]
            return text

    def _work(self) -> None:
        while True:
            text = self._next_text()
            try:
                result = self._vector(text, None)
            except ProtocolError as exc:
                result = exc
            except Exception as exc:  # noqa: BLE001 - the worker must outlive a bad text
                result = ProtocolError("unknown_task", f"cannot embed task: {exc}")
            self._done.append((text, result))
            try:
                self._wake()
            except Exception:  # the transport is closing
                log.debug("embedding worker: wake failed", exc_info=True)


def _vector_key(vector: np.ndarray) -> bytes:
    return np.asarray(vector, np.float32).reshape(-1).tobytes()
