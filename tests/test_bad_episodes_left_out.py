"""One episode the offline pipeline cannot use (a NaN action, a line that is not JSON, missing
steps, ...) is left out and named, not the whole dataset: ``train``, ``calibrate``, ``eval``,
``score`` and ``bench`` go on with the others and say what they left out and why; ``--strict``
refuses the data instead. Real MCAP logs written by the sidecar's writer, real reference-layout
folders."""

import json

import numpy as np
import pytest

from actprobe.cli import main
from actprobe.logs.writer import McapLog
from actprobe.models.dataset import episodes_features
from actprobe.models.features import FeatureConfig
from actprobe.models.loaders import load_dataset
from conftest import chunk_offsets
from test_dataset_and_splits import write_reference_layout

STEPS = 12


def write_log(folder, bad=None, episodes=40, spoiled=(7,), chunk_per_episode=False):
    """A real MCAP log of ``episodes`` episodes (odd ones failures, two tasks); ``bad(k, a)``
    gives the chunk of step ``k`` that the ``spoiled`` episodes send instead of ``a``;
    ``chunk_per_episode``: each episode in its own MCAP chunk (flushed after it)."""
    rng = np.random.default_rng(0)
    with McapLog(folder) as log:
        for i in range(episodes):
            fail, ep, task = i % 2 == 1, f"e{i}", "pick" if i % 4 < 2 else "place"
            log.episode_start("r", ep, task, False, None, 4, {}, 1000 + i)
            for k in range(STEPS):
                a = rng.normal(size=(8, 3)) * (3 if fail else 1)
                if bad is not None and i in spoiled:
                    a = bad(k, a)
                log.chunk("r", ep, k, a, 4, 10_000 + i * 100 + k, False)
            log.episode_end("r", ep, "failure" if fail else "success", STEPS, 0.5, False, None, None, {}, task)
            if chunk_per_episode:
                log.flush()
    return folder


def nan_at_step_5(k, a):
    if k == 5:
        a[0, 0] = np.nan
    return a


def train(data, out, *extra):
    return main(["train", str(data), "--out", str(out), "--epochs", "2", "--ensemble", "1", "--quiet", *extra])


def test_a_logged_episode_with_a_nan_action_is_left_out_of_training_and_named(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", nan_at_step_5)
    assert train(logs, tmp_path / "model") == 0
    err = capsys.readouterr().err
    assert "left out: 1 of 40 episodes" in err and "r/e7" in err and "step 5: action chunk contains NaN" in err
    left = json.loads((tmp_path / "model" / "model.json").read_text())["training"]["left_out"]
    assert left["count"] == 1 and left["episodes"][0]["episode"] == "r/e7"
    assert left["episodes"][0]["source"].endswith(".mcap")


def test_strict_refuses_data_with_a_bad_episode_and_writes_no_model(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", nan_at_step_5)
    assert train(logs, tmp_path / "model", "--strict") == 2
    assert "refused (--strict): 1 of 40 episodes" in capsys.readouterr().err
    assert not (tmp_path / "model").exists()


def test_an_episode_whose_action_dimension_changes_is_left_out(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", lambda k, a: a[:, :2] if k == 3 else a)
    assert train(logs, tmp_path / "model") == 0
    assert "dimension changes within the episode" in capsys.readouterr().err


def test_actions_too_large_for_finite_features_are_left_out(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", lambda k, a: a * 1e300)
    assert train(logs, tmp_path / "model") == 0
    err = capsys.readouterr().err
    assert "r/e7" in err and "not finite from step 0" in err


def test_a_clean_dataset_leaves_nothing_out_and_keeps_its_features(tmp_path):
    logs = write_log(tmp_path / "logs")
    usable = load_dataset(logs).usable(FeatureConfig())
    fresh = load_dataset(logs)  # not touched by usable
    assert usable.left_out == [] and [e.episode_id for e in usable.episodes] == [e.episode_id for e in fresh.episodes]
    for a, b in zip(episodes_features(usable.episodes, FeatureConfig()), episodes_features(fresh.episodes, FeatureConfig())):
        np.testing.assert_array_equal(a, b)


def spoil_reference_line(folder, task, line, new):
    path = folder / "metrics_logs" / f"{task}.jsonl"
    lines = path.read_text().splitlines()
    lines[line] = new(json.loads(lines[line]))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("spoil, reason", [
    (lambda row: '{"episode_id": 3, "task_id": "pour", "succ', "not valid JSON"),
    (lambda row: json.dumps(row | {"steps": row["steps"][:4] + row["steps"][5:]}), "missing or repeated steps"),
    (lambda row: json.dumps({k: v for k, v in row.items() if k != "success"}), "no 'success' field"),
    (lambda row: json.dumps(row | {"success": "false"}), "success must be true or false"),
    (lambda row: json.dumps(row | {"steps": [s | {"chunk_mse": float("nan")} for s in row["steps"]]}), "not finite"),
    (lambda row: "[1, 2]", "not a JSON object"),
    (lambda row: json.dumps(row)[:-1] + ', "x": 1' + "0" * 5000 + "}", "not JSON the loader reads (ValueError"),
    (lambda row: "[" * 100_000, "not JSON the loader reads (RecursionError"),
    (lambda row: json.dumps(row | {"steps": [s | {"chunk_mse": 10 ** 400} for s in row["steps"]]}), "too large"),
], ids=["not-json", "missing-step", "no-success", "success-a-string", "nan-feature", "not-an-object", "huge-int",
        "deep-nesting", "int-past-float64"])
def test_a_bad_reference_line_is_left_out_not_the_file(tmp_path, capsys, spoil, reason):
    data = write_reference_layout(tmp_path / "mini", per_task=20)
    spoil_reference_line(data, "pour", 3, spoil)
    assert train(data, tmp_path / "model") == 0
    err = capsys.readouterr().err
    assert "left out: 1 of 80 episodes" in err and reason in err and "pour.jsonl:4" in err


def test_eval_calibrate_and_score_leave_out_the_same_episode(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", nan_at_step_5)
    assert train(logs, tmp_path / "model") == 0
    model = str(tmp_path / "model")
    capsys.readouterr()
    assert main(["eval", "--model", model, "--data", str(logs), "--out", str(tmp_path / "eval")]) == 0
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["left_out"]["count"] == 1
    assert main(["calibrate", "--model", model, "--data", str(logs), "--out", str(tmp_path / "recal")]) == 0
    assert json.loads((tmp_path / "recal" / "model.json").read_text())["calibration"]["left_out"]["count"] == 1
    assert main(["score", str(logs), "--model", model, "--out", str(tmp_path / "s.jsonl"), "--quiet"]) == 0
    scored = {json.loads(line)["episode"] for line in (tmp_path / "s.jsonl").read_text().splitlines()}
    assert len(scored) == 39 and "r/e7" not in scored
    err = capsys.readouterr().err
    assert err.count("r/e7") == 3  # each command named it


@pytest.mark.parametrize("command", ["eval", "calibrate", "score", "bench"])
def test_strict_refuses_the_bad_episode_in_every_offline_command(command, tmp_path, capsys):
    logs = write_log(tmp_path / "logs", nan_at_step_5)
    assert train(write_log(tmp_path / "clean"), tmp_path / "model") == 0
    model = str(tmp_path / "model")
    argv = {"eval": ["eval", "--model", model, "--data", str(logs), "--out", str(tmp_path / "eval")],
            "calibrate": ["calibrate", "--model", model, "--data", str(logs)],
            "score": ["score", str(logs), "--model", model, "--quiet"],
            "bench": ["bench", str(logs), "--seeds", "0", "--workers", "1"]}[command]
    before = (tmp_path / "model" / "model.json").read_bytes()
    capsys.readouterr()
    assert main(argv + ["--strict"]) == 2
    assert "refused (--strict): 1 of 40 episodes" in capsys.readouterr().err
    assert (tmp_path / "model" / "model.json").read_bytes() == before and not (tmp_path / "eval").exists()


def test_a_dataset_with_no_usable_episode_is_an_error_that_gives_the_reasons(tmp_path, capsys):
    data = write_log(tmp_path / "logs", nan_at_step_5, episodes=8, spoiled=range(8))
    assert train(data, tmp_path / "model") == 2
    err = capsys.readouterr().err
    assert "none usable: 8 of 8 episodes" in err
    assert "  8 episodes (r/e0, r/e1, r/e2, ...): step 5: action chunk contains NaN or Inf" in err  # one line per reason
    assert not (tmp_path / "model").exists()



def test_training_refuses_non_finite_features_it_is_given_directly(tmp_path):
    """train_probe called from Python, without Dataset.usable: an error, not a model of NaN."""
    from actprobe.models.splits import make_split
    from actprobe.models.train import TrainConfig, train_probe

    data = write_reference_layout(tmp_path / "mini", per_task=20)
    spoil_reference_line(data, "pour", 3, lambda row: json.dumps(
        row | {"steps": [s | {"chunk_mse": float("nan")} for s in row["steps"]]}))
    ds = load_dataset(data)
    split = make_split(ds, "deploy", 0)
    with pytest.raises(ValueError, match="pour/3: its features are not finite"):
        train_probe(ds, split.train + split.val, split.val, TrainConfig(epochs=1, ensemble=1, progress=False))


def only_file(folder):
    (path,) = folder.glob("*.mcap")
    return path


def test_a_log_damaged_midway_is_reported_as_read_in_part_and_strict_refuses_it(tmp_path, capsys):
    """The readers stop at damage as at a cut tail: a finished log overwritten in its middle
    trained on the episodes before the damage, and nothing said that the rest was missing."""
    logs = write_log(tmp_path / "logs", chunk_per_episode=True)
    path = only_file(logs)
    data = bytearray(path.read_bytes())
    middle = int(len(data) * 0.75)
    data[middle:middle + 64] = b"\xaa" * 64
    path.write_bytes(bytes(data))
    assert train(logs, tmp_path / "model") == 0
    err = capsys.readouterr().err
    assert f"read in part: {path}: " in err and "bytes not read" in err and "logs recover" in err
    assert train(logs, tmp_path / "strict", "--strict") == 2
    assert "refused (--strict)" in capsys.readouterr().err and not (tmp_path / "strict").exists()


def test_a_damaged_chunk_in_a_killed_logs_middle_is_reported_though_the_file_is_small_and_unfinished(tmp_path, capsys):
    """A whole chunk that fails its CRC is damage: a killed writer's tail ends inside a record."""
    logs = write_log(tmp_path / "logs", chunk_per_episode=True)
    path = only_file(logs)
    data = bytearray(path.read_bytes()[: int(path.stat().st_size * 0.9)])  # killed: no summary, no footer
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    assert train(logs, tmp_path / "model") == 0
    assert f"read in part: {path}: " in capsys.readouterr().err


def test_a_hit_length_field_in_a_small_killed_log_is_reported_as_damage(tmp_path, capsys):
    """A chunk whose length field was overwritten reads as a record cut by the kill: with the
    file unfinished and under 1 MiB left unread, nothing said the chunks after it were lost."""
    logs = write_log(tmp_path / "logs", chunk_per_episode=True)
    path = only_file(logs)
    data = bytearray(path.read_bytes()[: int(path.stat().st_size * 0.9)])  # killed: no summary, no footer
    chunks = chunk_offsets(bytes(data))
    hit = chunks[len(chunks) // 2]
    data[hit + 1:hit + 9] = (len(data) * 2).to_bytes(8, "little")  # now it runs past the end of the file
    path.write_bytes(bytes(data))
    assert len(chunks) > 4 and len(data) - hit < 1 << 20
    assert train(logs, tmp_path / "model") == 0
    assert f"read in part: {path}: " in capsys.readouterr().err


def test_a_killed_sidecars_cut_tail_is_not_reported_as_damage(tmp_path, capsys):
    logs = write_log(tmp_path / "logs", chunk_per_episode=True)
    path = only_file(logs)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.9)])  # no summary, no footer, the last chunk cut
    assert train(logs, tmp_path / "model") == 0
    assert "read in part" not in capsys.readouterr().err


def test_a_reference_line_that_is_not_utf8_is_left_out(tmp_path, capsys):
    data = write_reference_layout(tmp_path / "mini", per_task=20)
    path = data / "metrics_logs" / "pour.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[3] = b'{"episode_id": 3, "task_id": "pour \xff\xfe"}'
    path.write_bytes(b"\n".join(lines))
    assert train(data, tmp_path / "model") == 0
    err = capsys.readouterr().err
    assert "left out: 1 of 80 episodes" in err and "pour.jsonl:4" in err and "not UTF-8" in err


@pytest.mark.parametrize("name, content, says", [
    ("task_embeddings.npz", b"PK\x03\x04 not a zip", "not a task embedding table"),
    ("task_instructions.json", b"{not json", "not valid JSON"),
    ("task_instructions.json", b'["a list"]', "not an object of task id"),
])
def test_a_damaged_table_beside_the_episodes_is_one_line_and_exit_2(tmp_path, capsys, name, content, says):
    data = write_reference_layout(tmp_path / "mini", per_task=20)
    (data / name).write_bytes(content)
    assert train(data, tmp_path / "model") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"actprobe train: {data / name}: {says}")


def test_chunks_the_log_reader_leaves_out_are_reported_and_strict_refuses_them(tmp_path, capsys):
    """The MCAP reader cuts an episode at a missing step; that was said only in a log warning,
    and --strict trained on the cut episode."""
    logs = tmp_path / "logs"
    write_log(logs)
    with McapLog(logs) as log:  # a second file: an episode whose step 3 never came
        log.episode_start("r", "gap", "pick", False, None, 4, {}, 5)
        for k in (0, 1, 2, 4, 5):
            log.chunk("r", "gap", k, np.ones((8, 3)) * k, 4, 50 + k, False)
        log.episode_end("r", "gap", "success", 6, 0.5, False, None, None, {}, "pick")
    assert train(logs, tmp_path / "model") == 0
    assert "left out: records of the logs that cannot be used: 2 chunks after a missing step" in capsys.readouterr().err
    assert train(logs, tmp_path / "strict", "--strict") == 2
    assert "refused (--strict): records of the logs" in capsys.readouterr().err


def test_an_episode_training_would_not_use_anyway_is_not_counted_against_it(tmp_path, capsys):
    logs = tmp_path / "logs"
    write_log(logs)
    with McapLog(logs) as log:  # aborted, and without a task: left out by the loader, unlabelled
        log.episode_start("r", "odd", None, False, None, 4, {}, 5)
        log.chunk("r", "odd", 0, np.ones((8, 3)), 4, 50, False)
        log.episode_end("r", "odd", "aborted", 1, 0.5, False, None, None, {}, None)
    assert train(logs, tmp_path / "model", "--strict") == 0
    assert "r/odd" not in capsys.readouterr().err


def test_a_task_the_embedding_table_lacks_is_one_error_naming_it_not_its_episodes_left_out(tmp_path, capsys):
    data = write_reference_layout(tmp_path / "mini", per_task=20)
    with np.load(data / "task_embeddings.npz") as z:  # a stale table: "fold" is missing
        keep = [i for i, t in enumerate(z["task_ids"]) if t != "fold"]
        np.savez(data / "task_embeddings.npz", task_ids=z["task_ids"][keep], embeddings=z["embeddings"][keep])
    assert train(data, tmp_path / "model") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "no embedding for task ids ['fold'] (20 lines use them" in line


def test_a_left_out_episodes_name_is_printed_with_its_control_characters_escaped(tmp_path, capsys):
    rng = np.random.default_rng(0)
    with McapLog(tmp_path / "logs") as log:  # a hostile log: no sidecar takes such a name, a file can hold it
        for i in range(8):
            ep = "e\x1b[2J\x1b[31mgone" if i == 3 else f"e{i}"
            log.episode_start("r", ep, "pick", False, None, 4, {}, 1000 + i)
            for k in range(STEPS):
                a = rng.normal(size=(8, 3))
                if i == 3 and k == 5:
                    a[0, 0] = np.nan
                log.chunk("r", ep, k, a, 4, 10_000 + i * 100 + k, False)
            log.episode_end("r", ep, "failure" if i % 2 else "success", STEPS, 0.5, False, None, None, {}, "pick")
    main(["score", str(tmp_path / "logs"), "--quiet", "--out", str(tmp_path / "s.jsonl")])
    err = capsys.readouterr().err
    assert "\x1b" not in err and "r/e\\x1b[2J\\x1b[31mgone" in err
