"""The episode table (DESIGN §6): one row ("slot") per open episode, stored column-wise in numpy
arrays so that the serving loop gathers and scatters the state of a whole micro-batch at once.

Per slot: step, D, LSTM (h, c) for every ensemble member, running max p, alert flag and first
alert step, index of the task embedding, timeout, counters and the last-activity time; the
previous chunk lives in ``PrevChunks`` (``sidecar/prev_chunks.py``: one block per chunk shape, so
an episode costs its own chunk's size, not the largest policy's). The table starts small and
doubles (up to ``max_episodes``). Besides the previous chunk a slot costs 2 x M x hidden x 4
bytes of LSTM state (256 B for one member) plus about 70 B of scalars. Python-side bookkeeping (keys, task text,
meta) lives in small per-episode ``EpisodeInfo`` records; the open episodes of one robot share one
copy of its name, and those of one task one copy of its text (each message decodes its own).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..clients.protocol import alerts
from .prev_chunks import PrevChunks


@dataclass(slots=True)
class EpisodeInfo:
    robot: str
    episode: str
    slot: int
    task: str | None
    task_embedding_given: bool
    meta: dict | None = None  # the step-0 meta; None when empty (an empty dict per episode is 64 B)
    base: str = ""  # "{prefix}/{shard}/{robot}/{episode}/": the keys below share it (one string per episode)
    score_kx: object = None  # score_key as a zenoh.KeyExpr
    start_t_ns: int | None = None  # t_ns of the step-0 chunk that opened it (tells a replay of it apart)
    start_actions: int = 0  # hash of that chunk's actions as float32 (a resend of it repeats them)

    @property
    def score_key(self) -> str:
        return self.base + "score"

    @property
    def alert_key(self) -> str:
        return self.base + "alert"

    @property
    def chunk_key(self) -> str:
        """The chunk key this episode was opened on (validated then)."""
        return self.base + "chunk"


class TableFull(RuntimeError):
    pass


class EpisodeTable:
    def __init__(self, members: int, hidden: int, max_episodes: int = 100_000, capacity: int = 64) -> None:
        self.members, self.hidden, self.max_episodes = members, hidden, max_episodes
        self.cap = 0
        self.prev = PrevChunks()  # the previous chunks, one block per chunk shape
        self.dim = np.zeros(0, np.int32)
        self.step = np.zeros(0, np.int64)  # the last step scored
        self.h = np.zeros((members, 0, hidden), np.float32)
        self.c = np.zeros((members, 0, hidden), np.float32)
        self.p_max = np.zeros(0, np.float64)
        self.p_last = np.zeros(0, np.float64)
        self.alerted = np.zeros(0, bool)
        self.first_alert = np.zeros(0, np.int64)
        self.emb_idx = np.zeros(0, np.int32)
        self.timeout = np.zeros(0, np.float64)  # T in chunks (0 = none)
        self.tau = np.zeros(0, np.float64)  # the episode's alert threshold: its task's own (k-shot) or the model's
        self.chunks = np.zeros(0, np.int64)
        self.last_seen = np.zeros(0, np.float64)  # monotonic seconds
        self.active = np.zeros(0, bool)
        self.free: list[int] = []
        self.info: dict[tuple[str, str], EpisodeInfo] = {}
        self.by_robot: dict[str, set[str]] = {}
        # task text -> [the one copy the open episodes of that task share, how many they are]: a
        # fleet runs a few tasks, and each step-0 message decodes its own copy (~70 B an episode)
        self._tasks: dict[str, list] = {}
        self._grow(capacity)

    def __len__(self) -> int:
        return len(self.info)

    def _grow(self, new_cap: int) -> None:
        new_cap = min(max(new_cap, 1), self.max_episodes)
        old = self.cap
        if new_cap <= old:
            return

        def ext(a: np.ndarray, axis: int = 0) -> np.ndarray:
            # np.zeros of a large block is pages the OS maps on first write: capacity not yet used
            # costs address space, not resident memory
            shape = list(a.shape)
            shape[axis] = new_cap
            out = np.zeros(shape, a.dtype)
            if axis == 0:
                out[:old] = a
            else:
                out[:, :old] = a
            return out

        self.prev.grow_slots(new_cap)
        for name in ("dim", "step", "p_max", "p_last", "alerted", "first_alert", "emb_idx", "timeout", "tau",
                     "chunks", "last_seen", "active"):
            setattr(self, name, ext(getattr(self, name)))
        self.h, self.c = ext(self.h, 1), ext(self.c, 1)
        self.free.extend(range(new_cap - 1, old - 1, -1))
        self.cap = new_cap

    def get(self, robot: str, episode: str) -> EpisodeInfo | None:
        return self.info.get((robot, episode))

    def open(self, robot: str, episode: str, task: str | None, embedding_given: bool, emb_idx: int,
             timeout: int | None, meta: dict, now: float, tau: float) -> EpisodeInfo:
        if not self.free:
            if self.cap >= self.max_episodes:
                raise TableFull(f"the sidecar already holds {self.cap} open episodes (max_episodes)")
            self._grow(self.cap * 2)
        slot = self.free.pop()
        self.dim[slot] = 0
        self.step[slot] = -1
        self.p_max[slot] = 0.0
        self.p_last[slot] = 0.0
        self.alerted[slot] = False
        self.first_alert[slot] = -1
        self.emb_idx[slot] = emb_idx
        self.timeout[slot] = timeout or 0
        self.tau[slot] = tau
        self.chunks[slot] = 0
        self.last_seen[slot] = now
        self.active[slot] = True
        others = self.by_robot.get(robot)
        if others:  # the robot's name as its open episodes hold it: one copy, not one per episode
            robot = self.info[(robot, next(iter(others)))].robot
        else:
            others = self.by_robot[robot] = set()
        others.add(episode)
        info = EpisodeInfo(robot, episode, slot, self._share_task(task), embedding_given, meta or None)
        self.info[(robot, episode)] = info
        return info

    def record_scores(self, idx: np.ndarray | slice, steps: np.ndarray, first: np.ndarray, p: np.ndarray,
                      h: np.ndarray, c: np.ndarray, dims: np.ndarray, tau: np.ndarray | float,
                      now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Write the state a scored round leaves: the one place where the Python scoring path makes
        a step's updates (the compiled round, ``sidecar/_round.c``, makes the same ones in C, and
        ``tests/test_compiled_round.py`` holds them equal). ``idx`` holds the round's slots (an index array, or a slice for
        a round of one); the chunks themselves were stored by the feature step. Applies the
        alert rule (running max >= tau, the first crossing is the alert) and returns
        (p_max, alert, new_alert)."""
        p_max = np.where(first, p, np.maximum(self.p_max[idx], p))
        was_alerted = self.alerted[idx] & ~first
        alert = alerts(p_max, tau)
        new_alert = alert & ~was_alerted
        self.h[:, idx] = h
        self.c[:, idx] = c
        self.p_max[idx] = p_max
        self.p_last[idx] = p
        self.alerted[idx] = alert | was_alerted
        self.first_alert[idx] = np.where(new_alert, steps, self.first_alert[idx])  # open() set it to -1
        self.step[idx] = steps
        self.dim[idx] = dims
        self.chunks[idx] += 1
        self.last_seen[idx] = now
        return p_max, alert, new_alert

    def close(self, robot: str, episode: str) -> EpisodeInfo | None:
        info = self.info.pop((robot, episode), None)
        if info is None:
            return None
        eps = self.by_robot.get(robot)
        if eps is not None:
            eps.discard(episode)
            if not eps:
                del self.by_robot[robot]
        if info.task is not None:
            shared = self._tasks[info.task]
            shared[1] -= 1
            if not shared[1]:
                del self._tasks[info.task]
        self.active[info.slot] = False
        self.prev.release(info.slot)
        self.free.append(info.slot)
        return info

    def _share_task(self, task: str | None) -> str | None:
        if task is None:
            return None
        shared = self._tasks.get(task)
        if shared is None:
            shared = self._tasks[task] = [task, 0]
        shared[1] += 1
        return shared[0]

    def idle(self, now: float, timeout: float) -> list[EpisodeInfo]:
        slots = set(np.flatnonzero(self.active & (now - self.last_seen > timeout)).tolist())
        if not slots:
            return []
        return [i for i in self.info.values() if i.slot in slots]

    def nbytes(self) -> int:
        return self.prev.nbytes + sum(getattr(self, n).nbytes for n in ("dim", "step", "h", "c", "p_max", "alerted",
                                                      "first_alert", "emb_idx", "timeout", "tau", "chunks", "last_seen", "active", "p_last"))
