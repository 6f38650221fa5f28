"""Train the flow-matching chunk policy on expert demonstrations (CPU, minutes)."""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from .demos import DemoSet
from .flow_policy import FlowChunkPolicy, PolicyConfig, VelocityNet


def chunk_targets(ds: DemoSet, horizon: int) -> np.ndarray:
    """(N, H, 7): for each demo step t, actions t..t+H-1 of the same episode, padded at the end
    by repeating the episode's last action."""
    out = np.empty((len(ds.actions), horizon, ds.actions.shape[1]), np.float32)
    starts = np.flatnonzero(np.r_[True, ds.episode[1:] != ds.episode[:-1]])
    ends = np.r_[starts[1:], len(ds.episode)]
    for s, e in zip(starts, ends):
        idx = np.minimum(np.arange(s, e)[:, None] + np.arange(horizon)[None, :], e - 1)
        out[s:e] = ds.actions[idx]
    return out


def train(ds: DemoSet, horizon: int = 16, stride: int = 8, hidden: int = 256, depth: int = 3, steps: int = 4000,
          batch: int = 256, lr: float = 1e-3, seed: int = 0,
          log: Callable[[str], object] = print) -> FlowChunkPolicy:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    obs_std = ds.obs.std(0)
    obs_std = np.where(obs_std < 1e-4, 1.0, obs_std)
    act_std = np.maximum(ds.actions.std(0), 1e-2)
    cfg = PolicyConfig(
        tasks=list(ds.tasks), obs_dim=ds.obs.shape[1], action_dim=ds.actions.shape[1], horizon=horizon, stride=stride,
        hidden=hidden, depth=depth, obs_mean=ds.obs.mean(0).tolist(), obs_std=obs_std.tolist(),
        act_mean=ds.actions.mean(0).tolist(), act_std=act_std.tolist(),
    )
    net = VelocityNet(cfg)
    policy = FlowChunkPolicy(cfg, net)
    obs = policy.norm_obs(torch.from_numpy(ds.obs))
    tgt = policy.norm_act(torch.from_numpy(chunk_targets(ds, horizon)))
    tid = torch.from_numpy(ds.task_id.astype(np.int64))
    n = len(obs)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    # one cycle with a 5 % warm-up; under 40 steps the warm-up is under two steps, and torch's
    # schedule divides by zero when it is exactly one (--steps 20): a constant rate then
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05) if steps >= 40 else None
    net.train()
    t0 = time.time()
    running = None
    for it in range(steps):
        idx = torch.from_numpy(rng.integers(0, n, batch))
        x1 = tgt[idx]
        x0 = torch.randn_like(x1)
        t = torch.rand(batch)
        xt = (1 - t)[:, None, None] * x0 + t[:, None, None] * x1
        loss = torch.mean((net(xt, t, obs[idx], tid[idx]) - (x1 - x0)) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()
        if sched is not None:
            sched.step()
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        if (it + 1) % max(steps // 10, 1) == 0:
            log(f"  step {it + 1:>6}/{steps}  loss {running:.4f}  {time.time() - t0:.0f} s")
    net.eval()
    cfg.train = {"steps": steps, "batch": batch, "lr": lr, "seed": seed, "samples": int(n),
                 "demos": int(len(np.unique(ds.episode))), "final_loss": round(float(running), 5),
                 "seconds": round(time.time() - t0, 1)}
    return policy
