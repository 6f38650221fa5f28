"""The probe network, exactly as the paper's Appendix A (DESIGN §3).

task embedding (E) -> Linear(E, 16) + ReLU -> two Linear(16, 32) giving the LSTM's h0 and c0;
LSTM(3 -> 32) over the per-chunk features; dropout 0.4 on its output; MLP on [h_k; x_k] (35)
-> 16 -> ReLU -> 8 -> ReLU -> 1 -> sigmoid. With E = 1024 that is 22,945 parameters.

The same weights run two ways: ``forward`` over whole padded sequences (training, offline
evaluation) and ``step`` one chunk at a time carrying (h, c) (the sidecar). They agree to 1e-5;
``tests/test_network.py`` checks it.

``use_lstm=False`` gives the MLP-only baseline: the same head fed [h0; x_k], i.e. the task-
conditioned initial state but no recurrence.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import NetConfig  # torch-free (models/config.py): the serving side reads it without torch
from .features import NUM_FEATURES


class ProbeNet(nn.Module):
    def __init__(self, config: NetConfig = NetConfig()) -> None:
        super().__init__()
        self.config = config
        self.lang = nn.Sequential(nn.Linear(config.embed_dim, config.bottleneck), nn.ReLU())
        self.to_h0 = nn.Linear(config.bottleneck, config.hidden)
        self.to_c0 = nn.Linear(config.bottleneck, config.hidden)
        self.lstm = nn.LSTM(NUM_FEATURES, config.hidden, num_layers=1, batch_first=True)
        self.dropout = nn.Dropout(config.dropout)
        h1, h2 = config.head
        self.head = nn.Sequential(
            nn.Linear(config.hidden + NUM_FEATURES, h1),
            nn.ReLU(),
            nn.Linear(h1, h2),
            nn.ReLU(),
            nn.Linear(h2, 1),
        )

    def initial_state(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(h0, c0), each (B, hidden), from (B, E) task embeddings."""
        if embedding.shape[-1] != self.config.embed_dim:
            raise ValueError(
                f"task embedding has dimension {embedding.shape[-1]}, the model expects {self.config.embed_dim}"
            )
        z = self.lang(embedding)
        return self.to_h0(z), self.to_c0(z)

    def forward(self, x: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Logits (B, T) for normalised features x (B, T, 3); padding after an episode's end is
        harmless because the LSTM only looks back."""
        h0, c0 = self.initial_state(embedding)
        if self.config.use_lstm:
            out, _ = self.lstm(x, (h0[None].contiguous(), c0[None].contiguous()))
        else:
            out = h0[:, None, :].expand(-1, x.shape[1], -1)
        out = self.dropout(out)
        return self.head(torch.cat([out, x], dim=-1)).squeeze(-1)

    def step(
        self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One decision step for B episodes: x (B, 3), h and c (B, hidden) -> (logit (B,), h, c)."""
        if self.config.use_lstm:
            out, (h1, c1) = self.lstm(x[:, None, :], (h[None].contiguous(), c[None].contiguous()))
            h1, c1, out = h1[0], c1[0], out[:, 0]
        else:
            h1, c1, out = h, c, h
        logit = self.head(torch.cat([self.dropout(out), x], dim=-1)).squeeze(-1)
        return logit, h1, c1


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
