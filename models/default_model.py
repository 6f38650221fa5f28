"""Where the pretrained default model is: ``models/pretrained/default`` of the installed package,
so ``actprobe serve`` (and everything that starts a sidecar with the default) finds it from any
working directory. Torch-free: the serving configuration imports it to fill its defaults."""

from __future__ import annotations

from pathlib import Path


def default_model_dir() -> Path:
    """The folder of the shipped default model artifact (absolute)."""
    return Path(__file__).resolve().parent / "pretrained" / "default"
