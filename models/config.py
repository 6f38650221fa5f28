"""``TrainConfig``: the training recipe as a plain dataclass (torch-free, so the CLI can build
its flags without importing torch). The training itself is ``models/train.py``. ``NetConfig``:
the network's architecture (``models/network.py``), torch-free so that the serving probe
(``models/serving_probe.py``) reads an artifact without torch."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from ..clients.protocol import MIN_TIMEOUT
from .features import FeatureConfig

LABELS = ("uniform", "ramp")
VAL_METRICS = ("q_auc", "mean_auc")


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

    def __post_init__(self) -> None:
        # checked here rather than where each is used: --ensemble 0 ended in a torch traceback
        # ("stack expects a non-empty TensorList"), --epochs 0 in "q-AUC undefined (NaN scores?)"
        for name in ("epochs", "batch_size", "eval_every", "ensemble", "threads"):
            n = getattr(self, name)
            if not is_int(n) or n < 1:
                raise ValueError(f"{name} must be a positive integer, got {n!r}")
        if not is_int(self.patience) or self.patience < 0:
            raise ValueError(f"patience must be an integer >= 0, got {self.patience!r}")
        for name in ("lr", "weight_decay", "grad_clip", "min_delta"):
            x = getattr(self, name)
            positive = name in ("lr", "grad_clip")  # a clip of 0 zeroes every gradient: nothing is learnt
            if not is_number(x) or x < 0 or (positive and x == 0):
                raise ValueError(f"{name} must be a number {'> 0' if positive else '>= 0'}, got {x!r}")
        if not is_number(self.val_q) or not 0.0 < self.val_q <= 1.0:
            raise ValueError(f"val_q must be a number in (0, 1], got {self.val_q!r}")
        if self.label not in LABELS:
            raise ValueError(f"label must be one of {', '.join(LABELS)}, got {self.label!r}")
        if self.val_metric not in VAL_METRICS:
            raise ValueError(f"val_metric must be one of {', '.join(VAL_METRICS)}, got {self.val_metric!r}")
        check_dropout(self.dropout)
        check_default_timeout(self.default_timeout)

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
        check_dropout(self.dropout)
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


def check_dropout(value: object) -> None:
    """The one rule of a dropout rate, for the recipe (``TrainConfig``) and the network it builds."""
    if not is_number(value) or not 0.0 <= value < 1.0:
        raise ValueError(f"dropout must be a number in [0, 1), got {value!r}")


def check_default_timeout(value: object) -> None:
    """The one rule of an episode budget T for the "timeout" time input, k / (T - 1), for the
    recipe and the model file: None or at least 2 chunks (training had taken 1 and written a
    model no command could load)."""
    if value is not None and (not is_int(value) or value < MIN_TIMEOUT):
        raise ValueError(f"default_timeout must be null or an integer >= {MIN_TIMEOUT} (chunks), got {value!r}")


def is_int(value: object) -> bool:
    """An integer that is not a bool (JSON's true is no layer size); numpy's integers count."""
    return not isinstance(value, bool) and hasattr(value, "__index__")


def is_number(value: object) -> bool:
    """A finite int or float that is not a bool."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
