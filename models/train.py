"""Training the probe (DESIGN §3): per-step BCE with the episode label, AdamW, cosine schedule,
gradient clipping, validation q-AUC every few epochs, early stopping, best checkpoint, seeded.

Model selection and calibration use the validation episodes only; test data never enters here.

Default recipe (``TrainConfig()``) versus the paper's (``TrainConfig.paper()``): the same network
and optimiser, but an ensemble of 3 independently seeded members (probabilities averaged) and
checkpoint selection on the mean of the validation q-AUCs at q = 0.25, 0.5 and 1.0. Both were
chosen by leave-tasks-out cross-validation inside each seed's training tasks, pooled over seeds
(not nested per seed: a seed's test tasks are another's training tasks); the evidence is in
``docs/results/recipe.md``.
"""

from __future__ import annotations

import copy
from typing import Sequence

import numpy as np
import torch
from torch import nn

from .calibrate import ALPHA_GRID
from .config import LABELS, TrainConfig
from .dataset import Dataset, Episode, episodes_features
from .embedders import Embedder, embedding_matrix
from .evaluation import success_max_scores
from .features import Normalizer, first_non_finite_step
from .metrics import q_auc
from .network import NetConfig, ProbeNet
from .probe import Probe, pad_features
from .progress import progress_bar


def _targets(lengths: Sequence[int], labels: np.ndarray, t_max: int, mode: str) -> np.ndarray:
    y = np.zeros((len(lengths), t_max), dtype=np.float32)
    for i, (L, lab) in enumerate(zip(lengths, labels)):
        if mode == "uniform":
            y[i, :L] = lab
        elif mode == "ramp":
            y[i, :L] = lab * np.arange(L) / max(L - 1, 1)
        else:
            raise ValueError(f"unknown label strategy {mode!r}; expected one of {LABELS}")
    return y


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))


def _val_metric(cfg: TrainConfig, scores: list[np.ndarray], labels: np.ndarray, tasks: list[str]) -> float:
    if cfg.val_metric == "q_auc":
        return q_auc(scores, labels, tasks, cfg.val_q)
    if cfg.val_metric == "mean_auc":
        return float(np.mean([q_auc(scores, labels, tasks, q) for q in (cfg.val_q, 0.5, 1.0)]))
    raise ValueError(f"unknown val_metric {cfg.val_metric!r}; expected q_auc or mean_auc")


class _Batch:
    """Padded, normalised tensors of a set of episodes, with labels, targets and loss weights."""

    def __init__(self, episodes, features, embeddings, normalizer, cfg: TrainConfig) -> None:
        self.x, self.lengths = pad_features([normalizer(f) for f in features])
        self.emb = torch.from_numpy(np.asarray(embeddings, np.float32))
        self.labels = np.array([e.failed for e in episodes], dtype=int)
        self.tasks = [e.task_id for e in episodes]
        self.y = torch.from_numpy(_targets(self.lengths, self.labels.astype(np.float32), self.x.shape[1], cfg.label))
        mask = np.arange(self.x.shape[1])[None, :] < np.array(self.lengths)[:, None]
        self.mask = torch.from_numpy(mask.astype(np.float32))


def _train_member(
    cfg: TrainConfig,
    seed: int,
    net_config: NetConfig,
    tr: _Batch,
    va: _Batch,
    progress=None,
) -> tuple[ProbeNet, dict]:
    x_train, mask_train, y_train, emb_train = tr.x, tr.mask, tr.y, tr.emb
    x_val, emb_val, val_lengths, val_labels, val_tasks = va.x, va.emb, va.lengths, va.labels, va.tasks
    _seed_everything(seed)
    net = ProbeNet(net_config)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs)
    loss_fn = nn.BCEWithLogitsLoss(reduction="none")
    gen = torch.Generator().manual_seed(seed)
    n = x_train.shape[0]
    best_auc, best_epoch, best_state = -np.inf, 0, copy.deepcopy(net.state_dict())
    history = []
    for epoch in range(1, cfg.epochs + 1):
        net.train()
        order = torch.randperm(n, generator=gen)
        total = 0.0
        for start in range(0, n, cfg.batch_size):
            idx = order[start : start + cfg.batch_size]
            m = mask_train[idx]
            logits = net(x_train[idx], emb_train[idx])
            loss = (loss_fn(logits, y_train[idx]) * m).sum() / m.sum()
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        if epoch % cfg.eval_every == 0 or epoch == cfg.epochs:
            net.eval()
            with torch.no_grad():
                p = torch.sigmoid(net(x_val, emb_val)).numpy()
            scores = [p[i, :L] for i, L in enumerate(val_lengths)]
            auc = _val_metric(cfg, scores, val_labels, val_tasks)
            auc = -np.inf if np.isnan(auc) else auc
            history.append({"epoch": epoch, "loss": total / n, "val_auc": float(auc)})
            if auc > best_auc + cfg.min_delta:
                best_auc, best_epoch, best_state = auc, epoch, copy.deepcopy(net.state_dict())
            elif epoch - best_epoch >= cfg.patience:
                break
        if progress is not None:
            progress.update(1)
            progress.set_postfix(best_val_auc=f"{best_auc:.3f}")
    if best_epoch == 0:  # no evaluation gave a finite metric: there is no checkpoint to keep
        raise ValueError("the validation q-AUC was undefined at every evaluation (NaN scores?): "
                         "no checkpoint can be selected")
    net.load_state_dict(best_state)
    net.eval()
    return net, {"best_epoch": best_epoch, "best_val_auc": float(best_auc), "history": history}


def train_probe(
    dataset: Dataset,
    train: Sequence[Episode],
    val: Sequence[Episode],
    cfg: TrainConfig = TrainConfig(),
    embedder: Embedder | None = None,
    embedder_spec: dict | None = None,
    alphas: Sequence[float] = ALPHA_GRID,
) -> Probe:
    """Train, keep the epoch with the best validation ``cfg.val_metric`` (mean per-task AUC by
    default, q-AUC in the paper's setting), and calibrate tau on the validation successes."""
    torch.set_num_threads(cfg.threads)
    train = [e for e in train if e.labelled]
    val = [e for e in val if e.labelled]
    if not train or not val:
        raise ValueError("training needs labelled train and validation episodes")
    if not any(e.outcome == "success" for e in val):
        raise ValueError("calibration needs at least one successful validation episode")
    if not any(e.failed for e in val):
        raise ValueError("model selection needs at least one failed validation episode (the validation "
                         "q-AUC is undefined without one); use more episodes or another split")

    timeout = cfg.default_timeout
    f_train = episodes_features(train, cfg.features, timeout)
    f_val = episodes_features(val, cfg.features, timeout)
    for e, f in zip([*train, *val], [*f_train, *f_val]):
        if first_non_finite_step(f) is not None:
            raise ValueError(f"episode {e.episode_id}: its features are not finite (Dataset.usable leaves such "
                             "episodes out)")
    normalizer = Normalizer.fit(f_train)
    emb_train_np = embedding_matrix(dataset, train, embedder)
    emb_val_np = embedding_matrix(dataset, val, embedder)

    net_config = NetConfig(embed_dim=emb_train_np.shape[1], dropout=cfg.dropout, use_lstm=cfg.use_lstm)
    progress = None
    if cfg.progress:
        progress = progress_bar(total=cfg.epochs * cfg.ensemble, desc="train", unit="epoch")
    tr = _Batch(train, f_train, emb_train_np, normalizer, cfg)
    va = _Batch(val, f_val, emb_val_np, normalizer, cfg)
    nets, members = [], []
    for m in range(cfg.ensemble):
        seed = cfg.seed * 1000 + m
        net, info = _train_member(cfg, seed, net_config, tr, va, progress)
        nets.append(net)
        members.append({k: v for k, v in info.items() if k != "history"})
    if progress is not None:
        progress.close()

    spec = embedder_spec or (embedder.spec() if embedder is not None else {"kind": "table", "dim": net_config.embed_dim})
    probe = Probe(
        nets=nets,
        normalizer=normalizer,
        features=cfg.features,
        embedder=spec,
        default_timeout=timeout,
        info={
            "training": {
                "config": cfg.to_dict(),
                "dataset": dataset.summary(),
                "train_episodes": len(train),
                "val_episodes": len(val),
                "members": members,
            }
        },
    )
    probe.calibrate(success_max_scores(probe.score(f_val, emb_val_np), val), alphas)
    return probe
