"""ActProbe: runtime failure detection for generative robot policies from their action chunks."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import os

    from .models.scoring import OfflineProbe

__version__ = "0.1.0"


def load_probe(model: str | os.PathLike[str] | None = None) -> OfflineProbe:
    """A model artifact for offline scoring (``models/scoring.py``; needs the server extra):
    ``actprobe.load_probe(MODEL).score_episode(chunks, task=..., stride=...)`` gives per-chunk
    ``p`` and ``p_max``, and the alert against the artifact's tau at an alpha. ``model``: an
    artifact folder (default: the shipped default model)."""
    from .models.default_model import default_model_dir
    from .models.scoring import load

    return load(default_model_dir() if model is None else model)
