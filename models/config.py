"""``TrainConfig``: the training recipe as a plain dataclass (torch-free, so the CLI can build
its flags without importing torch). The training itself is ``models/train.py``. ``NetConfig``:
the network's architecture (``models/network.py``), torch-free so that the serving probe
(``models/serving_probe.py``) reads an artifact without torch."""

from __future__ import annotations

import math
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

    def __post_init__(self) -> None:
        # checked here, where the architecture is defined, because an artifact's model.json is
        # read into this: a 1 for use_lstm or a 32.0 for hidden would otherwise build a network
        # nobody trained (ValueError: the artifact reader reports it as a malformed field)
        sizes = {"embed_dim": self.embed_dim, "hidden": self.hidden, "bottleneck": self.bottleneck}
        sizes.update({f"head[{i}]": n for i, n in enumerate(self.head)})
        for name, n in sizes.items():
            if not is_int(n) or n < 1:
                raise ValueError(f"{name} must be a positive integer, got {n!r}")
        if len(self.head) != 2:
            raise ValueError(f"head must be two layer sizes, got {list(self.head)!r}")
        if not is_number(self.dropout) or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be a number in [0, 1), got {self.dropout!r}")
        if not isinstance(self.use_lstm, bool):
            raise ValueError(f"use_lstm must be true or false, got {self.use_lstm!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["head"] = list(self.head)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        d = dict(d)
        d["head"] = tuple(d.get("head", (16, 8)))
        return cls(**d)


def is_int(value: object) -> bool:
    """An integer that is not a bool (JSON's true is no layer size); numpy's integers count."""
    return not isinstance(value, bool) and hasattr(value, "__index__")


def is_number(value: object) -> bool:
    """A finite int or float that is not a bool."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
