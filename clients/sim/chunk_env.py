"""A robosuite task of the simulated deployment as a chunk-level environment (gymnasium API,
without gymnasium): the action is a whole chunk, of which ``step`` executes the first ``stride``
actions; what ``actprobe.clients.EarlyStop`` wraps in ``sim early-stop-eval``.

obs = the policy's observation vector; reward 1 on success; terminated on success; truncated at
the task's budget (``info["capped"]`` when ``max_steps`` cut it below the task's own budget: the
outcome is then not known).
"""

from __future__ import annotations

import numpy as np

from ..protocol import MIN_TIMEOUT
from .tasks import get_task, make_env, seed_env


class ChunkEnv:
    """A sim task whose action is a chunk (H x 7); ``step`` executes its first ``stride`` actions.

    ``reset(seed)`` seeds the initial state; ``reset()`` without a seed takes the next seed of the
    sequence started at ``seed`` (so auto-reset rollouts are reproducible)."""

    def __init__(self, task: str, stride: int = 8, seed: int = 0, max_steps: int | None = None):
        self.spec = get_task(task)
        self.task = self.spec.name
        self.instruction = self.spec.instruction
        self.stride = int(stride)
        self.budget = min(self.spec.horizon, int(max_steps)) if max_steps else self.spec.horizon
        self.env = make_env(self.spec)
        self._next_seed = int(seed)
        self.seed: int | None = None
        self.t = 0
        self._obs = None

    @property
    def timeout_chunks(self) -> int:
        """Episode budget in chunks, at least the protocol's MIN_TIMEOUT (as EpisodeRunner's)."""
        return max(MIN_TIMEOUT, -(-self.budget // self.stride))

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        self.seed = self._next_seed if seed is None else int(seed)
        self._next_seed = self.seed + 1
        seed_env(self.env, self.seed)
        self._obs = self.env.reset()
        self.t = 0
        return self.spec.obs_vector(self._obs), {"seed": self.seed, "task": self.task}

    def step(self, chunk: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        chunk = np.asarray(chunk, dtype=np.float64)
        success = False
        n = 0
        for a in chunk[: self.stride]:
            self._obs, _, _, _ = self.env.step(np.clip(a, -1.0, 1.0))
            self.t += 1
            n += 1
            if self.env._check_success():
                success = True
                break
            if self.t >= self.budget:
                break
        truncated = not success and self.t >= self.budget
        info = {"is_success": success, "env_steps": n, "t": self.t, "seed": self.seed,
                # cut by max_steps before the task's own budget: the outcome is not known
                "capped": truncated and self.budget < self.spec.horizon}
        return self.spec.obs_vector(self._obs), float(success), success, truncated, info

    def close(self) -> None:
        self.env.close()
