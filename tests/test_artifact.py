"""Model artifact: round trip, and refusal of anything tampered, truncated or foreign."""

import json
import pickle

import numpy as np
import pytest
import torch

from actprobe.models.artifact import ArtifactError, load_probe, save_probe
from actprobe.models.embedders import TableEmbedder
from actprobe.models.features import FeatureConfig, Normalizer
from actprobe.models.network import NetConfig, ProbeNet
from actprobe.models.probe import Probe


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    nets = [ProbeNet(NetConfig(embed_dim=8)) for _ in range(2)]
    probe = Probe(nets, Normalizer(np.array([0.1, 1.0]), np.array([0.2, 0.5])), FeatureConfig(acm="l2_chunk"),
                  {"kind": "table", "dim": 8}, tau={"0.1500": 0.42})
    table = TableEmbedder({"task_a": np.ones(8, np.float32)}, {"pick the cube": "task_a"})
    folder = save_probe(probe, tmp_path / "model", table)
    return probe, folder


def test_round_trip_keeps_weights_features_normalisation_and_taus(saved):
    probe, folder = saved
    loaded, embedder = load_probe(folder)
    assert loaded.features == probe.features and loaded.tau == probe.tau and len(loaded.nets) == 2
    feats = [np.random.default_rng(0).normal(size=(30, 3))]
    emb = embedder.embed("pick the cube")[None]
    np.testing.assert_allclose(loaded.score(feats, emb)[0], probe.score(feats, emb)[0], atol=1e-7)


def test_model_json_is_readable_and_names_the_embedder(saved):
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    assert meta["format"] == "actprobe-model" and meta["embedder"] == {"kind": "table", "dim": 8}


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ArtifactError, match="no model.json"):
        load_probe(tmp_path / "nothing")


def test_truncated_weights_are_refused(saved):
    _, folder = saved
    w = folder / "weights.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    with pytest.raises(ArtifactError, match="safetensors"):
        load_probe(folder)


def test_a_pickle_in_place_of_the_weights_is_refused_never_unpickled(saved, tmp_path):
    _, folder = saved
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (folder / "weights.safetensors").write_bytes(pickle.dumps(Evil()))
    with pytest.raises(ArtifactError):
        load_probe(folder)
    assert not marker.exists()


def test_weights_of_another_architecture_are_refused(saved, tmp_path):
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    meta["architecture"]["hidden"] = 16
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="do not match"):
        load_probe(folder)


def test_a_foreign_json_is_refused(saved):
    _, folder = saved
    (folder / "model.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ArtifactError, match="not an ActProbe model"):
        load_probe(folder)


def test_tampered_json_is_refused(saved):
    _, folder = saved
    (folder / "model.json").write_text('{"format": "actprobe-model", ')
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_probe(folder)


def test_embedder_dimension_mismatch_is_refused(saved):
    _, folder = saved
    TableEmbedder({"task_a": np.ones(4, np.float32)}).save(folder / "embeddings.npz")
    with pytest.raises(ArtifactError, match="4-d"):
        load_probe(folder)
