"""Run one episode of the chunk policy in robosuite.

The policy is queried every ``stride`` env steps; the first ``stride`` actions of each chunk
are executed, then it replans from the new observation with fresh noise. Every chunk (H x 7)
and its stride are recorded, with the outcome from ``env._check_success()`` and which
perturbations were on.

Perturbations (all off by default; each episode records its settings and what happened):

- ``obs_noise``: std of Gaussian noise added to the observation vector the policy sees
  (all feature dims; positions are in metres).
- ``action_noise``: std of Gaussian noise added to the executed arm deltas (dims 0-5).
- ``push``: magnitude (N) of a horizontal force on the end-effector for ``push_steps`` env
  steps at a random time in the first 60 % of the episode.
- ``obj_shift``: half-range (m) of a uniform x/y shift of the task's main object right after
  reset, beyond the default placement randomisation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from ..protocol import MIN_TIMEOUT
from .tasks import TaskSpec, get_task, make_env, seed_env

if TYPE_CHECKING:
    from robosuite.environments.base import MujocoEnv


@dataclass
class Perturbations:
    obs_noise: float = 0.0
    action_noise: float = 0.0
    push: float = 0.0
    push_steps: int = 5
    obj_shift: float = 0.0

    def any(self) -> bool:
        return bool(self.obs_noise or self.action_noise or self.push or self.obj_shift)

    def as_dict(self) -> dict:
        return {"obs_noise": self.obs_noise, "action_noise": self.action_noise, "push": self.push,
                "push_steps": self.push_steps, "obj_shift": self.obj_shift}


@dataclass
class EpisodeResult:
    task: str
    instruction: str
    seed: int
    success: bool
    steps: int  # env steps executed
    chunks: list[np.ndarray] = field(default_factory=list)  # each (H, 7) float32
    strides: list[int] = field(default_factory=list)  # s_k: actions of the previous chunk executed before chunk k
    perturbations: dict = field(default_factory=dict)  # settings and what was applied
    seconds: float = 0.0
    stopped_early: bool = False

    @property
    def outcome(self) -> str:
        return "success" if self.success else "failure"


def _main_object(env):
    for attr in ("cube", "cubeA"):
        if hasattr(env, attr):
            return getattr(env, attr)
    if hasattr(env, "nuts"):
        return env.nuts[env.nut_id]
    if hasattr(env, "objects") and hasattr(env, "object_id"):
        return env.objects[env.object_id]
    raise ValueError("no main object for this env")


def _shift_object(env, rng, half_range: float) -> list[float]:
    obj = _main_object(env)
    joint = obj.joints[0]
    qpos = np.array(env.sim.data.get_joint_qpos(joint))
    d = rng.uniform(-half_range, half_range, 2)
    qpos[:2] += d
    env.sim.data.set_joint_qpos(joint, qpos)
    env.sim.forward()
    return d.round(4).tolist()


class EpisodeRunner:
    """Holds one env per task so consecutive episodes reuse it (resets are ~1 ms)."""

    def __init__(self, policy, stride: int | None = None, horizon_scale: float = 1.0):
        self.policy = policy
        self.stride = int(stride or policy.cfg.stride)
        if not 1 <= self.stride <= policy.cfg.horizon:
            raise ValueError(f"stride must be in 1..{policy.cfg.horizon}")
        self.horizon_scale = horizon_scale
        self.envs: dict[str, object] = {}

    def env(self, spec: TaskSpec) -> MujocoEnv:
        if spec.name not in self.envs:
            self.envs[spec.name] = make_env(spec)
        return self.envs[spec.name]

    def budget(self, spec: TaskSpec) -> int:
        """Episode budget in env steps."""
        return int(round(spec.horizon * self.horizon_scale))

    def timeout_chunks(self, spec: TaskSpec) -> int:
        """Episode budget in chunks (T in the wire protocol; at least its MIN_TIMEOUT: a --max-steps
        of one chunk had every episode refused bad_field)."""
        return max(MIN_TIMEOUT, -(-self.budget(spec) // self.stride))

    def run(self, task: str, seed: int, perturb: Perturbations | None = None,
            on_chunk: Callable[[int, np.ndarray, int], bool] | None = None) -> EpisodeResult:
        """One episode. ``on_chunk(k, chunk, stride) -> bool`` is called for every chunk before it
        is executed; returning True stops the episode there (e.g. on an alert)."""
        spec = get_task(task)
        env = self.env(spec)
        perturb = perturb or Perturbations()
        rng = np.random.default_rng([seed, 7])
        gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
        t0 = time.time()
        seed_env(env, seed)
        obs = env.reset()
        applied: dict = {}
        if perturb.obj_shift > 0:
            applied["obj_shift_xy"] = _shift_object(env, rng, perturb.obj_shift)
            obs = env._get_observations(force_update=True)
        budget = self.budget(spec)
        push_at = int(rng.integers(0, max(int(0.6 * budget), 1))) if perturb.push > 0 else -1
        if push_at >= 0:
            ang = rng.uniform(0, 2 * np.pi)
            push_force = perturb.push * np.array([np.cos(ang), np.sin(ang), 0.0])
            applied["push_step"] = push_at
            applied["push_force"] = push_force.round(3).tolist()
            hand = env.sim.model.body_name2id(env.robots[0].robot_model.eef_name["right"])
        res = EpisodeResult(task, spec.instruction, seed, False, 0, perturbations={**perturb.as_dict(), **applied})
        step = 0
        k = 0
        while step < budget:
            o = spec.obs_vector(obs)
            if perturb.obs_noise > 0:
                o = o + rng.normal(0.0, perturb.obs_noise, o.shape).astype(np.float32)
            chunk = self.policy.sample(o, spec.name, gen).astype(np.float32)
            stride = self.stride if k > 0 else 0
            res.chunks.append(chunk)
            res.strides.append(stride)
            if on_chunk is not None and on_chunk(k, chunk, stride):
                res.stopped_early = True
                break
            k += 1
            for a in chunk[: self.stride]:
                a = a.astype(np.float64)
                if perturb.action_noise > 0:
                    a[:6] += rng.normal(0.0, perturb.action_noise, 6)
                if push_at >= 0:
                    on = push_at <= step < push_at + perturb.push_steps
                    env.sim.data.xfrc_applied[hand, :3] = push_force if on else 0.0
                obs, _, _, _ = env.step(np.clip(a, -1.0, 1.0))
                step += 1
                if env._check_success():
                    res.success = True
                    break
                if step >= budget:
                    break
            if res.success:
                break
        if push_at >= 0:
            env.sim.data.xfrc_applied[hand, :3] = 0.0
        res.steps = step
        res.seconds = time.time() - t0
        return res

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()
