"""The pretrained default model ships inside the package and is what `actprobe serve` loads
when no --model is given, from any working directory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import actprobe.models  # noqa: E402
from actprobe.models.artifact import load_probe  # noqa: E402
from actprobe.sidecar.config import DEFAULT_MODEL, ServeConfig  # noqa: E402

PACKAGED = Path(actprobe.models.__file__).resolve().parent / "pretrained" / "default"


def test_serve_config_points_at_the_packaged_default(tmp_path, monkeypatch):
    assert Path(DEFAULT_MODEL).is_absolute()
    assert Path(DEFAULT_MODEL) == PACKAGED
    monkeypatch.chdir(tmp_path)  # not the repository: the default must not depend on the cwd
    cfg = ServeConfig()
    assert Path(cfg.model) == PACKAGED
    assert (Path(cfg.model) / "model.json").is_file()
    assert (Path(cfg.model) / "weights.safetensors").is_file()


def test_default_artifact_is_small_and_described():
    size = sum(f.stat().st_size for f in PACKAGED.iterdir() if f.is_file())
    assert size < 2_000_000, f"default model is {size} bytes"
    meta = json.loads((PACKAGED / "model.json").read_text())
    assert meta["format"] == "actprobe-model"
    assert meta["embedder"]["kind"] == "minilm" and meta["embedder"]["dim"] == 384


def test_default_artifact_loads_with_minilm_and_a_calibrated_tau(tmp_path, monkeypatch):
    pytest.importorskip("sentence_transformers")
    monkeypatch.chdir(tmp_path)
    probe, embedder = load_probe(ServeConfig().model)
    assert embedder.kind == "minilm" and embedder.dim == 384 == probe.embed_dim
    tau = probe.threshold(0.15)
    assert 0.0 < tau <= 1.0
    # an instruction it never saw still embeds and scores (the reason it ships with MiniLM)
    e = embedder.embed("put the blue block in the drawer")
    rng = np.random.default_rng(0)
    feats = np.stack([np.abs(rng.normal(size=6)), np.abs(rng.normal(size=6)), np.arange(6) / 100], axis=1)
    (p,) = probe.score([feats], np.asarray(e, np.float32)[None])
    assert p.shape == (6,) and np.all((p >= 0) & (p <= 1))
