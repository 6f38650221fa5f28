"""Model artifact: round trip, and refusal of anything tampered, truncated or foreign."""

import json
import math
import pickle

import numpy as np
import pytest
import torch

from actprobe.models.artifact import ArtifactError, load_probe, load_serving_probe, save_probe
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


# A save killed at its worst moment: the weights written, model.json not yet (a SIGKILL, an OOM
# kill, a power cut while `train` or `calibrate` writes over a model).
KILLED_AFTER_THE_WEIGHTS = """
import os, sys, numpy as np, torch, safetensors.torch as st
from actprobe.models.artifact import load_probe, save_probe
from actprobe.models.embedders import TableEmbedder
probe, table = load_probe(sys.argv[1])
for net in probe.nets:
    torch.nn.init.constant_(next(net.parameters()), 0.5)  # another model: different weights
write = st.save_file
st.save_file = lambda *a, **k: (write(*a, **k), os.kill(os.getpid(), 9))
save_probe(probe, sys.argv[1], table)
"""


def test_a_save_killed_midway_leaves_the_model_it_was_replacing_whole(saved):
    import subprocess
    import sys

    probe, folder = saved
    run = subprocess.run([sys.executable, "-c", KILLED_AFTER_THE_WEIGHTS, str(folder)], capture_output=True, timeout=120)
    assert run.returncode == -9, run.stderr.decode()
    again, _ = load_probe(folder)  # the old model, whole: its weights are the ones its model.json records
    for a, b in zip(probe.nets, again.nets):
        assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_saving_over_a_folder_does_not_write_through_its_symlinked_table(saved, tmp_path):
    probe, folder = saved
    elsewhere = tmp_path / "other_model_table.npz"
    (folder / "embeddings.npz").rename(elsewhere)
    (folder / "embeddings.npz").symlink_to(elsewhere)
    before = elsewhere.read_bytes()
    save_probe(probe, folder, TableEmbedder({"task_b": np.ones(8, np.float32)}, {"stack": "task_b"}))
    assert elsewhere.read_bytes() == before and not (folder / "embeddings.npz").is_symlink()


def test_saving_over_a_folder_keeps_its_other_files(saved):
    probe, folder = saved
    (folder / "NOTES.md").write_text("trained on the March data")
    save_probe(probe, folder, TableEmbedder({"task_a": np.ones(8, np.float32)}, {"pick the cube": "task_a"}))
    assert (folder / "NOTES.md").read_text() == "trained on the March data"
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]  # nothing left beside it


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


def test_a_missing_folder_is_not_found(tmp_path):
    with pytest.raises(ArtifactError, match="model artifact not found"):
        load_probe(tmp_path / "nothing")


def test_a_folder_without_model_json_is_not_a_model_folder(tmp_path):
    with pytest.raises(ArtifactError, match="no model.json"):
        load_probe(tmp_path)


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

    payload = pickle.dumps(Evil())
    pickle.loads(payload)  # the attack: unpickling it runs its code
    assert marker.exists()
    marker.unlink()
    (folder / "weights.safetensors").write_bytes(payload)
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


def _edit_meta(folder, path, value):
    """model.json with the field at ``path`` (keys from the top) set to ``value``."""
    meta = json.loads((folder / "model.json").read_text())
    block = meta
    for key in path[:-1]:
        block = block[key]
    block[path[-1]] = value
    (folder / "model.json").write_text(json.dumps(meta))


MALFORMED_FIELDS = [
    (("members",), float("inf"), "members"),
    (("members",), True, "members"),
    (("members",), 1.5, "members"),
    (("members",), "2", "members"),
    (("tau",), "x", "tau"),
    (("tau",), 0.4, "tau"),
    (("tau", "0.1500"), float("nan"), "tau"),
    (("tau", "0.1500"), float("inf"), "tau"),
    (("tau", "0.1500"), "0.4", "tau"),
    (("tau", "0.1500"), True, "tau"),
    (("tau", "0.1500"), [0.4], "tau"),
    (("tau",), {"0.1500": 0.4, "often": 0.4}, "alpha"),
    (("tau",), {"0.1500": 0.4, "1.5000": 0.4}, "alpha"),
    (("tau_per_task",), {"pick the cube": {"0.1500": float("nan")}}, "tau"),
    (("embedder", "dim"), "x", "dim"),
    (("embedder", "dim"), None, "dim"),
    (("embedder", "dim"), [8], "dim"),
    (("embedder",), "table", "embedder"),
    (("normalization", "std"), [float("nan"), 0.5], "normalization"),
    (("normalization", "std"), [None, 0.5], "normalization"),
    (("normalization", "std"), [-0.2, 0.5], "normalization"),
    (("normalization", "std"), [], "normalization"),
    (("normalization", "eps"), float("nan"), "normalization"),
    (("normalization", "eps"), -1.0, "normalization"),
    (("normalization", "mean"), [1e308, 0.5], "normalization"),
    (("default_timeout",), "x", "default_timeout"),
    (("default_timeout",), 1, "default_timeout"),
    (("default_timeout",), 100.0, "default_timeout"),
    (("default_timeout",), True, "default_timeout"),
    (("default_timeout",), {}, "default_timeout"),
    (("architecture", "use_lstm"), "yes", "use_lstm"),
    (("architecture", "use_lstm"), 1, "use_lstm"),
    (("architecture", "dropout"), 1.5, "dropout"),
    (("architecture", "dropout"), "x", "dropout"),
    (("architecture", "hidden"), 32.0, "hidden"),
    (("architecture", "head"), [16], "head"),
]


@pytest.mark.parametrize("path,value,match", MALFORMED_FIELDS, ids=[f"{'.'.join(p)}={v!r}" for p, v, _ in MALFORMED_FIELDS])
def test_a_malformed_model_json_field_is_refused_naming_it(saved, path, value, match):
    _, folder = saved
    _edit_meta(folder, path, value)
    with pytest.raises(ArtifactError, match=match):
        load_serving_probe(folder)


def test_weights_changed_after_saving_are_refused(saved):
    _, folder = saved
    w = folder / "weights.safetensors"
    data = bytearray(w.read_bytes())
    data[-3] ^= 0x10  # one bit of the last float: still a valid safetensors file of finite weights
    w.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="sha256"):
        load_serving_probe(folder)


def test_an_artifact_saved_before_weight_digests_still_loads(saved):
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    assert "weights_sha256" in meta
    del meta["weights_sha256"]
    (folder / "model.json").write_text(json.dumps(meta))
    probe, _ = load_serving_probe(folder)
    assert probe.threshold(0.15) == pytest.approx(0.42)


def test_an_embedding_table_with_fewer_vectors_than_keys_is_refused(saved):
    _, folder = saved
    np.savez(folder / "embeddings.npz", keys=np.array(["task_a", "task_b"]), texts=np.array(["", ""]),
             embeddings=np.ones((1, 8), np.float32))
    with pytest.raises(ArtifactError, match="embedding table"):
        load_serving_probe(folder)


def test_an_embedding_table_with_nan_vectors_is_refused(saved):
    _, folder = saved
    np.savez(folder / "embeddings.npz", keys=np.array(["task_a"]), texts=np.array([""]),
             embeddings=np.full((1, 8), np.nan, np.float32))
    with pytest.raises(ArtifactError, match="embedding table"):
        load_serving_probe(folder)


FUZZ_VALUES = [None, True, -1, 0, 1, 2, 2**63, 1e308, float("nan"), float("inf"), -0.5, 0.5, "x", "", [], {}, [1, 2],
               {"a": 1}, "0.15", 3.5]


def _field_paths(block, path=()):
    yield path
    items = block.items() if isinstance(block, dict) else enumerate(block) if isinstance(block, list) else ()
    for key, value in items:
        yield from _field_paths(value, path + (key,))


def test_random_corruptions_load_a_sane_probe_or_raise_artifact_error(saved, tmp_path):
    """A seeded fuzz of model.json values and weight bytes: every outcome is an ArtifactError or a
    probe that scores in [0, 1] against a finite tau, never another exception or a NaN."""
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    weights = (folder / "weights.safetensors").read_bytes()
    table = (folder / "embeddings.npz").read_bytes()
    paths = [p for p in _field_paths(meta) if p and p[0] not in ("created", "name", "version", "format")]
    rng = np.random.default_rng(7)
    refused = 0
    for trial in range(300):
        edited = json.loads(json.dumps(meta))
        for _ in range(int(rng.integers(1, 4))):
            path = paths[int(rng.integers(len(paths)))]
            block = edited
            try:
                for key in path[:-1]:
                    block = block[key]
                block[path[-1]] = FUZZ_VALUES[int(rng.integers(len(FUZZ_VALUES)))]
            except (KeyError, IndexError, TypeError):
                pass  # an earlier edit replaced a parent of this path
        data = bytearray(weights)
        if rng.random() < 0.3:
            data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        f = tmp_path / f"m{trial}"
        f.mkdir()
        (f / "model.json").write_text(json.dumps(edited))
        (f / "weights.safetensors").write_bytes(bytes(data))
        (f / "embeddings.npz").write_bytes(table)
        try:
            probe, embedder = load_serving_probe(f)
        except ArtifactError:
            refused += 1
            continue
        tau = probe.threshold(0.15)
        h, c = probe.initial_state(embedder.embed("pick the cube")[None])
        p, _, _ = probe.step(np.array([[0.1, 0.4, 0.05]]), h, c)
        assert math.isfinite(tau) and np.all((p >= 0) & (p <= 1)), (trial, edited)
    assert 0 < refused < 300


def _write_npz_bomb(path, name: str, shape: tuple[int, ...]) -> None:
    """A real .npz whose array ``name`` is all zeros of ``shape`` (float32), deflated: a few
    hundred kB on disk for hundreds of MB in memory."""
    import zipfile

    header = {"descr": "<f4", "fortran_order": False, "shape": shape}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for other in ("keys", "texts"):
            with z.open(f"{other}.npy", "w") as f:
                np.lib.format.write_array(f, np.array(["task_a"]))
        with z.open(f"{name}.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, header)
            left, block = int(np.prod(shape)) * 4, bytes(1 << 20)
            while left:
                f.write(block[:left])
                left -= min(left, len(block))


LOAD_AND_REPORT_MEMORY = """
import resource, sys
from actprobe.models.artifact import ArtifactError, load_serving_probe
from actprobe.models.embedders import EmbeddingError
try:
    load_serving_probe(sys.argv[1])
    print("loaded")
except (ArtifactError, EmbeddingError) as exc:
    print(exc)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)
"""


def _load_in_a_process(folder) -> tuple[str, int]:
    """``load_serving_probe(folder)`` in a fresh process: its message ("loaded" or the error) and
    its peak RSS in MB, to be compared with the same process loading a sound model."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", LOAD_AND_REPORT_MEMORY, str(folder)], capture_output=True, text=True,
                         timeout=120)
    message, peak_mb = run.stdout.strip().rsplit("\n", 1)
    return message, int(peak_mb)


def test_an_embedding_table_that_declares_more_than_it_may_hold_is_refused_before_it_is_read(saved):
    _, folder = saved
    loaded, reference_mb = _load_in_a_process(folder)  # the same model with its real table: the process's own size
    assert loaded == "loaded"
    _write_npz_bomb(folder / "embeddings.npz", "embeddings", (1, 80_000_000))  # 320 MB of zeros
    assert (folder / "embeddings.npz").stat().st_size < 2_000_000
    message, peak_mb = _load_in_a_process(folder)
    assert "declares shape (1, 80000000)" in message and "256 MiB" in message
    assert peak_mb < reference_mb + 100  # the table was never read (it alone is 320 MB)


def test_an_embedding_table_wider_than_a_probe_takes_is_refused(saved):
    _, folder = saved
    np.savez(folder / "embeddings.npz", keys=np.array(["task_a"]), texts=np.array(["pick the cube"]),
             embeddings=np.zeros((1, 9000), np.float32))
    with pytest.raises(ArtifactError, match="width 1 to 8192"):
        load_serving_probe(folder)


@pytest.mark.parametrize("text, says", [("[" * 100_000 + "]" * 100_000, "not valid JSON"),
                                        ('{"format": "actprobe-model", "members": ' + "9" * 5000 + "}", "not valid JSON")])
def test_a_model_json_too_deep_or_with_a_huge_integer_is_an_artifact_error(saved, text, says):
    _, folder = saved
    (folder / "model.json").write_text(text)
    with pytest.raises(ArtifactError, match=says):
        load_serving_probe(folder)


@pytest.mark.parametrize("path", [None, 5, ""])
def test_a_sentence_transformers_embedder_without_a_path_string_is_an_artifact_error(saved, path):
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    meta["embedder"] = {"kind": "sentence-transformers"} if path is None else {"kind": "sentence-transformers", "path": path}
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="needs its folder as a non-empty string"):
        load_serving_probe(folder)


def test_a_relative_sentence_transformers_path_is_looked_up_in_the_model_folder_not_the_cwd(saved, tmp_path,
                                                                                           monkeypatch):
    _, folder = saved
    meta = json.loads((folder / "model.json").read_text())
    meta["embedder"] = {"kind": "sentence-transformers", "path": "stmodel"}
    (folder / "model.json").write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ArtifactError, match=f"folder not found: {folder / 'stmodel'}"):
        load_serving_probe(folder)


def test_weights_whose_header_declares_a_huge_tensor_are_refused_before_they_are_loaded(saved):
    _, folder = saved
    loaded, reference_mb = _load_in_a_process(folder)
    assert loaded == "loaded"
    meta = json.loads((folder / "model.json").read_text())
    meta.pop("weights_sha256")  # so that nothing but the header stands in the way
    (folder / "model.json").write_text(json.dumps(meta))
    n = 500_000_000  # a 500 MB tensor, sparse on disk
    header = json.dumps({"member0.lang.0.weight": {"dtype": "F32", "shape": [5, n // 20],
                                                  "data_offsets": [0, n]}}).encode()
    with open(folder / "weights.safetensors", "wb") as f:
        f.write(len(header).to_bytes(8, "little") + header)
        f.truncate(8 + len(header) + n)
    message, peak_mb = _load_in_a_process(folder)
    assert peak_mb < reference_mb + 100  # the 500 MB were never read
    assert "weights do not match the architecture (member 0:" in message and "('lang.0.weight', (5, 25000000)" in message


def test_a_model_with_a_nan_tau_is_not_saved(tmp_path):
    probe = Probe([ProbeNet(NetConfig(embed_dim=8))], Normalizer(np.zeros(2), np.ones(2)), FeatureConfig(),
                  {"kind": "table", "dim": 8}, tau={"0.1500": float("nan")})
    table = TableEmbedder({"task_a": np.ones(8, np.float32)}, {"pick the cube": "task_a"})
    with pytest.raises(ArtifactError, match="not saved.*finite number"):
        save_probe(probe, tmp_path / "model", table)
    assert not (tmp_path / "model").exists()
