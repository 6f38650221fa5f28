"""Collect scripted-expert demonstrations into an ``.npz``: per env step the policy's observation
vector, the expert's action, the task id and the episode id. Only successful demos are kept.

A little action noise is executed (not recorded) so demos also show how the expert recovers
from small deviations (DART-style), which keeps the cloned policy from falling apart at once.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from .tasks import TASK_NAMES, TaskSpec, get_task, make_env, seed_env

if TYPE_CHECKING:
    from robosuite.environments.base import MujocoEnv

    from .experts import Expert


@dataclass
class DemoSet:
    obs: np.ndarray  # (N, OBS_DIM) float32
    actions: np.ndarray  # (N, 7) float32
    task_id: np.ndarray  # (N,) int16, index into tasks
    episode: np.ndarray  # (N,) int32, global demo index
    tasks: tuple[str, ...]

    def save(self, path: str) -> None:
        np.savez_compressed(path, obs=self.obs, actions=self.actions, task_id=self.task_id,
                            episode=self.episode, tasks=np.array(self.tasks))

    @classmethod
    def load(cls, path: str) -> "DemoSet":
        z = np.load(path, allow_pickle=False)
        return cls(z["obs"], z["actions"], z["task_id"], z["episode"], tuple(str(t) for t in z["tasks"]))


def run_expert_episode(env: MujocoEnv, expert: Expert, spec: TaskSpec, seed: int, exec_noise: float = 0.0,
                       rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, bool, int]:
    """One expert episode from ``seed``. Returns (obs_vectors, actions, success, steps)."""
    rng = rng or np.random.default_rng(seed)
    seed_env(env, seed)
    obs = env.reset()
    expert.reset()
    obs_v, acts = [], []
    ok = False
    for _ in range(spec.horizon):
        a = expert.act(obs)
        obs_v.append(spec.obs_vector(obs))
        acts.append(a.astype(np.float32))
        executed = a.copy()
        if exec_noise > 0:
            executed[:6] += rng.normal(0.0, exec_noise, 6)
        obs, _, _, _ = env.step(np.clip(executed, -1, 1))
        if env._check_success():
            ok = True
            break
    return np.stack(obs_v), np.stack(acts), ok, len(acts)


def _collect_task(args) -> dict:
    task, n, seed0, exec_noise = args
    from .experts import make_expert

    spec = get_task(task)
    env = make_env(task)
    expert = make_expert(task, env)
    out_obs, out_act, lengths = [], [], []
    tried = 0
    t0 = time.time()
    seed = seed0
    while len(lengths) < n and tried < 3 * n:
        o, a, ok, steps = run_expert_episode(env, expert, spec, seed, exec_noise=exec_noise)
        tried += 1
        seed += 1
        if ok:
            out_obs.append(o)
            out_act.append(a)
            lengths.append(steps)
    env.close()
    print(f"  ... {task}: {len(lengths)} demos from {tried} tries in {time.time() - t0:.0f} s", flush=True)
    return {"task": task, "obs": out_obs, "actions": out_act, "lengths": lengths, "tried": tried,
            "seconds": time.time() - t0}


def collect(tasks: Sequence[str] = TASK_NAMES, per_task: int | dict | None = None, seed: int = 1000, exec_noise: float = 0.1,
            workers: int = 2, log: Callable[[str], object] = print) -> tuple[DemoSet, dict]:
    """Demos for every task; tasks are spread over ``workers`` processes (longest first).
    ``per_task``: one count for all, a {task: count} map, or None for each task's default."""

    def count(t: str) -> int:
        if per_task is None:
            return get_task(t).demos
        if isinstance(per_task, dict):
            return int(per_task.get(t, get_task(t).demos))
        return int(per_task)

    jobs = [(t, count(t), seed + 100_000 * i, exec_noise) for i, t in enumerate(tasks)]
    order = sorted(range(len(jobs)), key=lambda i: -jobs[i][1] * get_task(jobs[i][0]).horizon)
    if workers > 1:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(jobs))) as pool:
            done = pool.map(_collect_task, [jobs[i] for i in order], chunksize=1)
        results = [None] * len(jobs)
        for i, r in zip(order, done):
            results[i] = r
    else:
        results = [_collect_task(j) for j in jobs]
    obs, acts, tid, ep = [], [], [], []
    stats = {}
    e = 0
    for i, r in enumerate(results):
        for o, a in zip(r["obs"], r["actions"]):
            obs.append(o)
            acts.append(a)
            tid.append(np.full(len(o), i, np.int16))
            ep.append(np.full(len(o), e, np.int32))
            e += 1
        n_ok = len(r["lengths"])
        stats[r["task"]] = {"demos": n_ok, "tried": r["tried"], "expert_success": n_ok / max(r["tried"], 1),
                            "mean_steps": float(np.mean(r["lengths"])) if n_ok else 0.0,
                            "seconds": round(r["seconds"], 1)}
        log(f"  demos {r['task']:>7}: {n_ok}/{r['tried']} successful, "
            f"{stats[r['task']]['mean_steps']:.0f} steps mean, {r['seconds']:.0f} s")
    ds = DemoSet(np.concatenate(obs), np.concatenate(acts), np.concatenate(tid), np.concatenate(ep), tuple(tasks))
    return ds, stats
