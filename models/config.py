"""``TrainConfig``: the training recipe as a plain dataclass (torch-free, so the CLI can build
its flags without importing torch). The training itself is ``models/train.py``. ``NetConfig``:
the network's architecture (``models/network.py``), torch-free so that the serving probe
(``models/serving_probe.py``) reads an artifact without torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from .features import FeatureConfig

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
    # "q_auc": q-AUC at val_q (the paper); "mean_auc": mean of q-AUC at val_q, 0.5 and 1.0
    val_metric: str = "mean_auc"  # paper: "q_auc"
    use_lstm: bool = True  # False: the MLP-only baseline
    dropout: float = 0.4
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


@dataclass(frozen=True)
class NetConfig:
    embed_dim: int = 1024
    hidden: int = 32
    bottleneck: int = 16
    head: tuple[int, int] = (16, 8)
    dropout: float = 0.4
    use_lstm: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["head"] = list(self.head)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        d = dict(d)
        d["head"] = tuple(d.get("head", (16, 8)))
        return cls(**d)
