"""A small conditional flow-matching policy that emits action chunks.

Given the low-dimensional observation vector and the task, it samples a chunk of H actions
(H x 7) by integrating a learned velocity field from fresh Gaussian noise with a few Euler
steps (rectified flow: x_t = (1 - t) x0 + t x1, v = x1 - x0). Every query draws new noise, so
consecutive chunks disagree the way a real generative policy's do: that is what TCE and ACM
measure, not noise we add.

Weights: safetensors; config: JSON (no pickle anywhere). The shipped policy is not part of the
actprobe wheel: it is the small ``actprobe-sim-policy`` distribution (folder ``sim-policy/`` of
the repository, import package ``actprobe_sim_policy``), which the ``sim`` extra installs, so a
thin-client install carries no simulator weights. ``default_policy_dir()`` (and the module
attribute ``DEFAULT_DIR``) find its folder through that package.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .policy_files import POLICY_DISTRIBUTION, default_policy_dir, policy_config_path  # noqa: F401 (re-exported)
from .tasks import ACTION_DIM, OBS_DIM


def __getattr__(name: str):
    # DEFAULT_DIR is looked up when it is used, so importing this module never needs the weights.
    if name == "DEFAULT_DIR":
        return default_policy_dir()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass
class PolicyConfig:
    tasks: list[str]
    obs_dim: int = OBS_DIM
    action_dim: int = ACTION_DIM
    horizon: int = 16  # H: actions per chunk
    stride: int = 8  # s: actions executed before replanning (a default; rollouts may override)
    hidden: int = 256
    depth: int = 3
    task_dim: int = 16
    time_dim: int = 32
    flow_steps: int = 10
    obs_mean: list[float] = field(default_factory=list)
    obs_std: list[float] = field(default_factory=list)
    act_mean: list[float] = field(default_factory=list)
    act_std: list[float] = field(default_factory=list)
    train: dict = field(default_factory=dict)  # how it was trained (for the record)


def _time_features(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=t.dtype, device=t.device) / half)
    ang = t[:, None] * freqs[None, :] * 100.0
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class _Block(nn.Module):
    def __init__(self, width: int, cond: int):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(cond, 2 * width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, h, c):
        scale, shift = self.film(c).chunk(2, dim=-1)
        z = self.norm(h) * (1 + scale) + shift
        return h + self.fc2(torch.nn.functional.silu(self.fc1(torch.nn.functional.silu(z))))


class VelocityNet(nn.Module):
    """v(x_t, t | obs, task): residual MLP over the flattened chunk, FiLM-conditioned."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        n_out = cfg.horizon * cfg.action_dim
        cond = cfg.hidden
        self.task_emb = nn.Embedding(len(cfg.tasks), cfg.task_dim)
        self.cond = nn.Sequential(
            nn.Linear(cfg.obs_dim + cfg.task_dim + cfg.time_dim, cond), nn.SiLU(), nn.Linear(cond, cond), nn.SiLU()
        )
        self.inp = nn.Linear(n_out, cfg.hidden)
        self.blocks = nn.ModuleList([_Block(cfg.hidden, cond) for _ in range(cfg.depth)])
        self.out = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, n_out))

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        c = self.cond(torch.cat([obs, self.task_emb(task), _time_features(t, self.cfg.time_dim)], dim=-1))
        h = self.inp(x.reshape(b, -1))
        for blk in self.blocks:
            h = blk(h, c)
        return self.out(h).reshape(b, self.cfg.horizon, self.cfg.action_dim)


class FlowChunkPolicy:
    """Inference wrapper: normalisation, task lookup, Euler sampling from fresh noise."""

    def __init__(self, cfg: PolicyConfig, net: VelocityNet | None = None):
        self.cfg = cfg
        self.net = net or VelocityNet(cfg)
        self.net.eval()
        self._obs_mean = torch.tensor(cfg.obs_mean, dtype=torch.float32)
        self._obs_std = torch.tensor(cfg.obs_std, dtype=torch.float32)
        self._act_mean = torch.tensor(cfg.act_mean, dtype=torch.float32)
        self._act_std = torch.tensor(cfg.act_std, dtype=torch.float32)
        self.task_index = {t: i for i, t in enumerate(cfg.tasks)}

    # -- normalisation -------------------------------------------------------------------------
    def norm_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self._obs_mean) / self._obs_std

    def norm_act(self, act: torch.Tensor) -> torch.Tensor:
        return (act - self._act_mean) / self._act_std

    def denorm_act(self, act: torch.Tensor) -> torch.Tensor:
        return act * self._act_std + self._act_mean

    # -- sampling ------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_batch(self, obs: np.ndarray, tasks: list[str] | np.ndarray, generator: torch.Generator | None = None,
                     steps: int | None = None) -> np.ndarray:
        """(B, obs_dim) observations -> (B, H, 7) chunks, each from its own fresh noise."""
        steps = steps or self.cfg.flow_steps
        o = self.norm_obs(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        if len(tasks) and isinstance(tasks[0], (str, np.str_)):
            tid = torch.tensor([self.task_index[str(t)] for t in tasks], dtype=torch.long)
        else:
            tid = torch.as_tensor(np.asarray(tasks), dtype=torch.long)
        b = o.shape[0]
        x = torch.randn((b, self.cfg.horizon, self.cfg.action_dim), generator=generator)
        dt = 1.0 / steps
        for i in range(steps):
            t = torch.full((b,), i * dt)
            x = x + dt * self.net(x, t, o, tid)
        return self.denorm_act(x).clamp(-1.0, 1.0).numpy()

    def sample(self, obs: np.ndarray, task: str, generator: torch.Generator | None = None) -> np.ndarray:
        """One chunk (H, 7) for one observation vector."""
        return self.sample_batch(np.asarray(obs)[None], [task], generator)[0]

    # -- persistence ---------------------------------------------------------------------------
    def save(self, folder: str | os.PathLike) -> None:
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().contiguous() for k, v in self.net.state_dict().items()}
        save_file(state, str(folder / "policy.safetensors"), metadata={"format": "actprobe-sim-flow-policy-v1"})
        (folder / "policy.json").write_text(json.dumps(asdict(self.cfg), indent=1) + "\n")

    @classmethod
    def load(cls, folder: str | os.PathLike | None = None) -> "FlowChunkPolicy":
        """The policy saved in ``folder`` (default: the shipped one, ``default_policy_dir()``)."""
        from safetensors.torch import load_file

        cfg_path = policy_config_path(folder)
        cfg = PolicyConfig(**json.loads(cfg_path.read_text()))
        net = VelocityNet(cfg)
        net.load_state_dict(load_file(str(cfg_path.parent / "policy.safetensors")))
        return cls(cfg, net)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.net.parameters())
