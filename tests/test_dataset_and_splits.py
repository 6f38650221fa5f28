"""Dataset loading (any reference-layout folder) and the two protocols' splits."""

import json

import numpy as np
import pytest

from actprobe.models.loaders import load_dataset
from actprobe.models.features import FeatureConfig
from actprobe.models.splits import held_out_tasks, inner_task_folds, make_split
from reference_data import PI0_LIBERO, requires_reference


def write_reference_layout(folder, tasks=("pour", "wipe", "stack", "fold"), per_task=20, seed=0):
    """A small folder in the reference release's layout, with other task names."""
    rng = np.random.default_rng(seed)
    (folder / "metrics_logs").mkdir(parents=True)
    for t in tasks:
        with open(folder / "metrics_logs" / f"{t}.jsonl", "w") as f:
            for i in range(per_task):
                fail = i % 3 == 0
                n = 60 if fail else int(rng.integers(25, 50))
                steps = [{"t": k, "chunk_mse": float(rng.gamma(2, 0.02 if not fail else 0.05) * (k > 0)),
                          "action_norm": float(rng.normal(0.4, 0.05))} for k in range(n)]
                f.write(json.dumps({"episode_id": i, "task_id": t, "task_description": f"{t} it",
                                    "success": not fail, "length": n, "steps": steps}) + "\n")
    np.savez(folder / "task_embeddings.npz", task_ids=np.array(tasks),
             instructions=np.array([f"{t} it" for t in tasks]),
             embeddings=rng.normal(size=(len(tasks), 32)).astype(np.float32))
    return folder


def test_a_reference_layout_folder_with_other_task_names_loads(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini"))
    assert ds.task_ids == ["fold", "pour", "stack", "wipe"]
    assert len(ds.episodes) == 80 and ds.embeddings["pour"].shape == (32,)
    e = ds.episodes[0]
    assert e.features(FeatureConfig()).shape == (e.length, 3)


def test_stored_features_cannot_give_another_acm_variant(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini"))
    with pytest.raises(ValueError, match="no raw chunks"):
        ds.episodes[0].features(FeatureConfig(acm="l2_chunk"))


def test_a_folder_that_is_no_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither"):
        load_dataset(tmp_path)


@requires_reference
def test_reference_release_loads_with_its_success_counts():
    ds = load_dataset(PI0_LIBERO)
    per_task = [sum(e.outcome == "success" for e in ds.episodes if e.task_id == f"task_{i}") for i in range(10)]
    assert per_task == [40, 49, 29, 47, 36, 42, 32, 50, 3, 38]
    assert all(e.tce[0] == 0.0 for e in ds.episodes)


def test_unseen_protocol_holds_out_the_papers_tasks_per_seed():
    tasks = [f"task_{i}" for i in range(10)]
    assert held_out_tasks(tasks, 0) == ["task_4", "task_5", "task_7"]
    assert held_out_tasks(tasks, 1) == ["task_2", "task_6", "task_9"]
    assert held_out_tasks(tasks, 2) == ["task_0", "task_4", "task_5"]
    assert len(held_out_tasks([f"t{i}" for i in range(24)], 0)) == 7  # round(0.3 * 24)


def test_seen_split_is_stratified_70_15_15_per_task_and_label(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini", per_task=40))
    sp = make_split(ds, "seen", 0)
    assert {id(e) for e in sp.train}.isdisjoint({id(e) for e in sp.test})
    for t in ds.task_ids:
        for fail in (True, False):
            n = sum(e.task_id == t and e.failed == fail for e in ds.episodes)
            n_train = sum(e.task_id == t and e.failed == fail for e in sp.train)
            assert abs(n_train - 0.7 * n) <= 1


def test_unseen_split_keeps_held_out_tasks_out_of_train_and_val(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(10)]))
    sp = make_split(ds, "unseen", 1)
    assert {e.task_id for e in sp.test} == set(sp.held_out_tasks)
    assert not {e.task_id for e in sp.train + sp.val} & set(sp.held_out_tasks)


def test_splits_are_reproducible_per_seed(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini"))
    a, b = make_split(ds, "seen", 3), make_split(ds, "seen", 3)
    assert [e.episode_id for e in a.test] == [e.episode_id for e in b.test]


def test_inner_task_folds_never_touch_the_unseen_splits_test_tasks(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(10)]))
    outer = make_split(ds, "unseen", 2)
    test_ids = {e.episode_id for e in outer.test}
    for fold in inner_task_folds(outer):
        used = {e.episode_id for e in fold.train + fold.val + fold.test}
        assert not used & test_ids
        assert not {e.task_id for e in fold.train + fold.val} & set(fold.held_out_tasks)
        assert {e.task_id for e in fold.test} == set(fold.held_out_tasks)


def test_inner_task_folds_hold_each_training_task_out_exactly_once(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(10)]))
    outer = make_split(ds, "unseen", 0)
    folds = inner_task_folds(outer)
    held = [t for fold in folds for t in fold.held_out_tasks]
    assert sorted(held) == sorted({e.task_id for e in outer.train + outer.val})
    assert sorted(len(f.held_out_tasks) for f in folds) == [2, 2, 3]  # 7 training tasks


def test_inner_task_folds_need_an_unseen_split(tmp_path):
    ds = load_dataset(write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(10)]))
    with pytest.raises(ValueError, match="unseen"):
        inner_task_folds(make_split(ds, "seen", 0))


def test_a_task_embedding_table_that_declares_more_than_it_may_hold_is_refused_before_it_is_read(tmp_path):
    import zipfile

    from actprobe.models.dataset import DatasetError

    write_reference_layout(tmp_path)
    with zipfile.ZipFile(tmp_path / "task_embeddings.npz", "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("task_ids.npy", "w") as f:
            np.lib.format.write_array(f, np.array(["pour"]))
        with z.open("embeddings.npy", "w") as f:  # the header alone: the declared size is refused before any data
            np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (1000, 10**9)})
    with pytest.raises(DatasetError, match=r"declares shape \(1000, 1000000000\)"):
        load_dataset(tmp_path)


def test_a_task_instructions_file_nested_too_deep_is_a_dataset_error(tmp_path):
    from actprobe.models.dataset import DatasetError

    write_reference_layout(tmp_path)
    (tmp_path / "task_instructions.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(tmp_path)


def test_a_reference_episode_given_twice_is_left_out_the_second_time_so_no_split_holds_it_twice(tmp_path):
    import shutil

    write_reference_layout(tmp_path)
    shutil.copy(tmp_path / "metrics_logs" / "pour.jsonl", tmp_path / "metrics_logs" / "pour_copy.jsonl")
    ds = load_dataset(tmp_path)
    ids = [e.episode_id for e in ds.episodes]
    assert len(ids) == len(set(ids)) == 80
    assert len(ds.left_out) == 20 and all("the same task and episode id as" in x.reason for x in ds.left_out)


def test_a_task_table_holding_a_nan_is_refused_before_training(tmp_path, capsys):
    from actprobe.cli import main

    data = write_reference_layout(tmp_path / "ref")
    with np.load(data / "task_embeddings.npz") as z:
        table = {k: z[k] for k in z.files}
    table["embeddings"][2, 0] = np.nan
    np.savez(data / "task_embeddings.npz", **table)
    assert main(["train", str(data), "--out", str(tmp_path / "m"), "--epochs", "2", "--ensemble", "1", "--quiet"]) == 2
    assert "NaN or Inf" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_an_unseen_split_of_one_task_says_it_leaves_no_task_to_train_on(tmp_path):
    from actprobe.models.splits import too_little_data

    ds = load_dataset(write_reference_layout(tmp_path / "one", tasks=("pour",), per_task=50))
    problem = too_little_data(make_split(ds, "unseen", 0))
    assert "too few tasks for --split unseen" in problem and "(pour)" in problem
