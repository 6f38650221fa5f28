"""Training the probe (DESIGN §3): per-step BCE with the episode label, AdamW, cosine schedule,
gradient clipping, validation q-AUC every few epochs, early stopping, best checkpoint, seeded.

Model selection and calibration use the validation episodes only; test data never enters here.

Default recipe (``TrainConfig()``) versus the paper's (``TrainConfig.paper()``): the same network
and optimiser, but an ensemble of 3 independently seeded members (probabilities averaged) and
checkpoint selection on the mean of the validation q-AUCs at q = 0.25, 0.5 and 1.0 instead of
q = 0.25 alone. Both were chosen without test data, by leave-tasks-out cross-validation inside
the unseen protocol's seen tasks (π0+LIBERO, seeds 0-2, 3 task folds each: train on the other
tasks, score whole held-out tasks; mean q25-AUC over the 9 folds) and the seen protocol's
validation q-AUC:

    paper (1 member, q_auc)            LTO 0.756   seen val 0.863
    3 members, q_auc                   LTO 0.806   seen val 0.860
    5 members, q_auc                   LTO 0.800   seen val 0.858
    3 members, mean_auc (default)      LTO 0.825   seen val 0.844 (*)
    3 members, nll                     LTO 0.815   seen val 0.840 (*), ~3x slower
    3 members, emb_drop 0.3            LTO 0.820   seen val 0.862
    3 members, mean_auc, emb_drop 0.3  LTO 0.820   seen val 0.844 (*)
    1 member: ramp 0.709, emb_noise 1/3 0.734/0.750, emb_drop 0.3 0.755, weight decay 1e-2 0.754,
    task-agnostic (emb_drop 1, emb_shrink 0) 0.738 (seen val 0.819)

(*) the seen val q25-AUC is the metric the q_auc rows selected on, so it flatters those rows.
The fold-to-fold spread is large (sd 0.1-0.2 over folds); the one clear effect is ensembling,
which removes the single-seed failures.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np
import torch
from torch import nn

from .calibrate import ALPHA_GRID
from .dataset import Dataset, Episode, embedding_matrix
from .features import FeatureConfig, Normalizer
from .metrics import q_auc
from .network import NetConfig, ProbeNet
from .probe import Probe, pad_features

LABELS = ("uniform", "ramp")


@dataclass
class TrainConfig:
    epochs: int = 400
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 64
    grad_clip: float = 1.0
    eval_every: int = 5
    patience: int = 50  # epochs without a validation gain larger than min_delta
    min_delta: float = 1e-4
    seed: int = 0
    label: str = "uniform"  # "uniform": y at every step; "ramp": y * k / (T - 1) (paper App. D)
    ensemble: int = 3  # independently seeded members whose probabilities are averaged (paper: 1)
    val_q: float = 0.25  # model selection metric: q-AUC (taskmax) at this q on validation
    # "q_auc": q-AUC at val_q (the paper); "mean_auc": mean of q-AUC at val_q, 0.5 and 1.0;
    # "nll": minus the validation per-step BCE (uniform labels)
    val_metric: str = "mean_auc"  # paper: "q_auc"
    # "none": every episode weighs the same (the paper); "task_label": per-episode loss weights so
    # that each (task, label) group of the training set weighs the same in total
    balance: str = "none"
    use_lstm: bool = True  # False: the MLP-only baseline
    dropout: float = 0.4
    # training-time regularisation of the task-embedding input (0 = the paper's recipe):
    emb_noise: float = 0.0  # Gaussian noise, in units of the per-dimension spread across training tasks
    emb_drop: float = 0.0  # probability of replacing an episode's embedding by the training-task mean
    # shrink the embedding toward the training-task mean at inference, e -> mu + a (e - mu), folded
    # exactly into the first Linear layer's weights (the architecture is unchanged); 1 = none
    emb_shrink: float = 1.0
    features: FeatureConfig = field(default_factory=FeatureConfig)
    default_timeout: int | None = None  # T for the "timeout" time input when episodes carry none
    threads: int = 1
    progress: bool = False

    @classmethod
    def paper(cls, **overrides) -> "TrainConfig":
        """The plain recipe of the paper's Appendix A: one member, selection on q25-AUC."""
        return cls(**{"ensemble": 1, "val_metric": "q_auc", "label": "uniform", **overrides})

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("progress")
        d.pop("threads")
        return d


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
    if cfg.val_metric == "nll":
        eps = 1e-6
        per_ep = [
            -np.mean(y * np.log(np.clip(s, eps, 1)) + (1 - y) * np.log(np.clip(1 - s, eps, 1)))
            for s, y in zip(scores, labels)
        ]
        return -float(np.mean(per_ep))
    raise ValueError(f"unknown val_metric {cfg.val_metric!r}; expected q_auc, mean_auc or nll")


@torch.no_grad()
def fold_shrink(net: ProbeNet, mean: torch.Tensor, a: float) -> None:
    """W (mu + a (e - mu)) + b = (a W) e + (b + (1 - a) W mu): same layer, new weights."""
    lin = net.lang[0]
    lin.bias.add_((1.0 - a) * (lin.weight @ mean))
    lin.weight.mul_(a)


def _train_member(
    cfg: TrainConfig,
    seed: int,
    net_config: NetConfig,
    x_train: torch.Tensor,
    mask_train: torch.Tensor,
    y_train: torch.Tensor,
    emb_train: torch.Tensor,
    x_val: torch.Tensor,
    emb_val: torch.Tensor,
    val_lengths: list[int],
    val_labels: np.ndarray,
    val_tasks: list[str],
    progress=None,
) -> tuple[ProbeNet, dict]:
    _seed_everything(seed)
    net = ProbeNet(net_config)
    uniq = torch.unique(emb_train, dim=0)
    emb_mean = uniq.mean(0, keepdim=True)
    emb_spread = uniq.std(0, keepdim=True) if len(uniq) > 1 else torch.full_like(emb_mean, 1e-2)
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
            emb = emb_train[idx]
            if cfg.emb_drop > 0:
                drop = torch.rand(len(idx), 1, generator=gen) < cfg.emb_drop
                emb = torch.where(drop, emb_mean.expand_as(emb), emb)
            if cfg.emb_noise > 0:
                emb = emb + cfg.emb_noise * emb_spread * torch.randn(emb.shape, generator=gen)
            logits = net(x_train[idx], emb)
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
    net.load_state_dict(best_state)
    if cfg.emb_shrink != 1.0:
        fold_shrink(net, emb_mean[0], cfg.emb_shrink)
    net.eval()
    return net, {"best_epoch": best_epoch, "best_val_auc": float(best_auc), "history": history}


def train_probe(
    dataset: Dataset,
    train: Sequence[Episode],
    val: Sequence[Episode],
    cfg: TrainConfig = TrainConfig(),
    embedder=None,
    embedder_spec: dict | None = None,
    alphas: Sequence[float] = ALPHA_GRID,
) -> Probe:
    """Train, select on validation q-AUC, and calibrate tau on the validation successes."""
    torch.set_num_threads(cfg.threads)
    train = [e for e in train if e.labelled]
    val = [e for e in val if e.labelled]
    if not train or not val:
        raise ValueError("training needs labelled train and validation episodes")
    if not any(e.outcome == "success" for e in val):
        raise ValueError("calibration needs at least one successful validation episode")

    timeout = cfg.default_timeout
    f_train = [e.features(cfg.features, timeout) for e in train]
    f_val = [e.features(cfg.features, timeout) for e in val]
    normalizer = Normalizer.fit(f_train)
    emb_train_np = embedding_matrix(dataset, train, embedder)
    emb_val_np = embedding_matrix(dataset, val, embedder)

    x_train, len_train = pad_features([normalizer(f) for f in f_train])
    x_val, len_val = pad_features([normalizer(f) for f in f_val])
    labels_train = np.array([e.failed for e in train], dtype=np.float32)
    y_train = torch.from_numpy(_targets(len_train, labels_train, x_train.shape[1], cfg.label))
    mask_np = (np.arange(x_train.shape[1])[None, :] < np.array(len_train)[:, None]).astype(np.float32)
    if cfg.balance == "task_label":
        groups = [(e.task_id, e.failed) for e in train]
        counts = {g: groups.count(g) for g in set(groups)}
        w = np.array([1.0 / counts[g] for g in groups])
        mask_np *= (w / w.mean()).astype(np.float32)[:, None]
    elif cfg.balance != "none":
        raise ValueError(f"unknown balance {cfg.balance!r}; expected 'none' or 'task_label'")
    mask_train = torch.from_numpy(mask_np)
    emb_train = torch.from_numpy(emb_train_np)
    emb_val = torch.from_numpy(emb_val_np)
    val_labels = np.array([e.failed for e in val], dtype=int)
    val_tasks = [e.task_id for e in val]

    net_config = NetConfig(embed_dim=emb_train_np.shape[1], dropout=cfg.dropout, use_lstm=cfg.use_lstm)
    progress = None
    if cfg.progress:
        from tqdm import tqdm

        progress = tqdm(total=cfg.epochs * cfg.ensemble, desc="train", unit="epoch", leave=False)
    nets, members = [], []
    for m in range(cfg.ensemble):
        net, info = _train_member(
            cfg, cfg.seed * 1000 + m, net_config, x_train, mask_train, y_train, emb_train,
            x_val, emb_val, len_val, val_labels, val_tasks, progress,
        )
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
    val_scores = probe.score(f_val, emb_val_np)
    probe.calibrate([float(s.max()) for s, e in zip(val_scores, val) if e.outcome == "success"], alphas)
    return probe
