"""Training: a fast smoke test on real data, learning on synthetic data, and the offline CLI."""

import json

import numpy as np
import pytest

from actprobe.cli import main
from actprobe.models.dataset import Dataset, Episode
from actprobe.models.embedders import embedding_matrix
from actprobe.models.loaders import load_dataset
from actprobe.models.metrics import q_auc
from actprobe.models.splits import make_split
from actprobe.models.train import TrainConfig, train_probe
from reference_data import PI0_LIBERO, requires_reference
from test_dataset_and_splits import write_reference_layout


def synthetic_chunk_dataset(n=80, seed=0) -> Dataset:
    """Episodes of raw chunks where failing policies hesitate (consecutive chunks disagree)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        fail = i % 3 == 0
        k = 40 if fail else int(rng.integers(20, 35))
        target = rng.normal(size=7)
        chunks = [np.tile(target * 0.1, (8, 1)) + rng.normal(scale=0.3 if fail else 0.05, size=(8, 7)) for _ in range(k)]
        eps.append(Episode(f"ep{i}", f"task{i % 2}", f"task {i % 2}", "failure" if fail else "success", "synthetic",
                           chunks=chunks, strides=np.full(k, 4)))
    table = {f"task{j}": np.eye(8, dtype=np.float32)[j] for j in range(2)}
    return Dataset("synthetic", eps, table)


def test_training_learns_to_separate_hesitating_policies_from_chunks():
    ds = synthetic_chunk_dataset()
    sp = make_split(ds, "seen", 0)
    probe = train_probe(ds, sp.train, sp.val, TrainConfig(epochs=30, eval_every=5, ensemble=1))
    scores = probe.score([e.features(probe.features) for e in sp.test], embedding_matrix(ds, sp.test))
    assert q_auc(scores, [e.failed for e in sp.test], [e.task_id for e in sp.test]) > 0.9
    assert 0.0 < probe.threshold(0.15) < 1.0


def test_a_validation_set_without_failures_is_a_clear_error_not_an_untrained_probe():
    import pytest

    ds = synthetic_chunk_dataset(n=40)
    sp = make_split(ds, "seen", 1)
    val = [e for e in sp.val if not e.failed]
    with pytest.raises(ValueError, match="failed validation episode"):
        train_probe(ds, sp.train, val, TrainConfig(epochs=5, ensemble=1))


def test_training_is_reproducible_for_a_seed():
    ds = synthetic_chunk_dataset(n=40)
    sp = make_split(ds, "seen", 1)
    a = train_probe(ds, sp.train, sp.val, TrainConfig(epochs=5, seed=1, ensemble=1))
    b = train_probe(ds, sp.train, sp.val, TrainConfig(epochs=5, seed=1, ensemble=1))
    assert a.tau == b.tau


@requires_reference
def test_training_smoke_on_a_subset_of_the_reference_data():
    ds = load_dataset(PI0_LIBERO)
    ds = ds.subset([e for e in ds.episodes if e.task_id in ("task_0", "task_2", "task_6")])
    sp = make_split(ds, "seen", 0)
    probe = train_probe(ds, sp.train, sp.val, TrainConfig(epochs=15, ensemble=1))
    scores = probe.score([e.features(probe.features) for e in sp.test], embedding_matrix(ds, sp.test))
    assert all(np.all((s >= 0) & (s <= 1)) for s in scores)
    assert probe.info["training"]["members"][0]["best_epoch"] > 0


def test_cli_train_eval_calibrate_on_a_reference_layout_folder(tmp_path, capsys):
    data = write_reference_layout(tmp_path / "mini", per_task=30)
    model = tmp_path / "model"
    assert main(["train", str(data), "--out", str(model), "--epochs", "10", "--ensemble", "1", "--quiet"]) == 0
    meta = json.loads((model / "model.json").read_text())
    assert meta["embedder"]["kind"] == "table" and "0.1500" in meta["tau"]
    out = tmp_path / "eval"
    assert main(["eval", "--model", str(model), "--data", str(data), "--out", str(out)]) == 0
    report = json.loads((out / "eval.json").read_text())
    assert set(report["methods"]) == {"actprobe", "stac_single", "acm_only"}
    assert (out / "f1_tdet.png").stat().st_size > 1000 and (out / "roc.png").stat().st_size > 1000
    assert main(["calibrate", "--model", str(model), "--data", str(data)]) == 0
    assert "stac_single" in capsys.readouterr().out


def test_cli_bench_writes_the_documented_json_layout(tmp_path):
    data = write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(4)], per_task=24)
    out = tmp_path / "bench.json"
    assert main(["bench", str(data), "--seeds", "0", "--epochs", "5", "--ensemble", "1", "--workers", "1",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["benchmark"] == "mini" and r["q"] == 0.25 and r["left_out"] == {"count": 0, "episodes": []}
    for proto in ("seen", "unseen"):
        for method in ("actprobe", "stac_single", "acm_only", "mlp_only"):
            entry = r["results"][proto][method]
            for key in ("q25_auc", "q50_auc", "ep_auc", "hypervolume"):
                assert 0.0 <= entry[key]["mean"] <= 1.0 and len(entry[key]["per_seed"]) == 1


def test_cli_bench_reports_the_paired_difference_with_stac_single(tmp_path):
    data = write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(4)], per_task=24)
    out = tmp_path / "bench.json"
    assert main(["bench", str(data), "--seeds", "0", "1", "--protocols", "unseen", "--methods", "actprobe",
                 "stac_single", "--epochs", "5", "--ensemble", "1", "--workers", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for key in ("q25_auc", "q25_auc_task_mean"):
        d = r["paired"]["unseen"][key]
        per = [a - b for a, b in zip(r["results"]["unseen"]["actprobe"][key]["per_seed"],
                                     r["results"]["unseen"]["stac_single"][key]["per_seed"])]
        assert d["per_seed"] == per and d["seeds"] == 2
        assert d["ci95"][0] <= d["mean"] <= d["ci95"][1]
    for job in r["jobs"]:
        per_task = job["methods"]["actprobe"]["q25_auc_per_task"]
        assert per_task and set(per_task) <= set(job["split"]["held_out_tasks"])
        assert job["methods"]["actprobe"]["q25_auc_task_mean"] == pytest.approx(np.mean(list(per_task.values())))


def test_cli_bench_unseen_cv_scores_only_the_training_tasks(tmp_path):
    data = write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(10)], per_task=15)
    out = tmp_path / "cv.json"
    assert main(["bench", str(data), "--seeds", "0", "--protocols", "unseen-cv", "--methods", "actprobe",
                 "stac_single", "--epochs", "5", "--ensemble", "1", "--workers", "1", "--json", str(out)]) == 0
    (job,) = json.loads(out.read_text())["jobs"]
    test_tasks = set(job["split"]["held_out_tasks"])
    assert len(job["folds"]) == 3
    for fold in job["folds"]:
        assert not set(fold["split"]["held_out_tasks"]) & test_tasks
    mean = np.mean([f["methods"]["stac_single"]["q25_auc"] for f in job["folds"]])
    assert job["methods"]["stac_single"]["q25_auc"] == pytest.approx(mean)


# ---- the evaluation pipeline (models/evaluation.py), written once -----------------------------

def _small_probe(ds):
    sp = make_split(ds, "seen", 0)
    return sp, train_probe(ds, sp.train, sp.val, TrainConfig(epochs=5, ensemble=1))


def test_probe_calibrate_is_the_conformal_tau_by_alpha():
    from actprobe.models.calibrate import ALPHA_GRID, tau_by_alpha

    _, probe = _small_probe(synthetic_chunk_dataset(n=40))
    scores = list(np.linspace(0.05, 0.9, 17))
    probe.calibrate(scores, ALPHA_GRID)
    assert probe.tau == tau_by_alpha(scores, ALPHA_GRID)


def test_calibration_ranks_the_max_scores_of_the_successes_only():
    from actprobe.models.calibrate import tau_by_alpha
    from actprobe.models.evaluation import calibrate_probe, probe_scores

    ds = synthetic_chunk_dataset(n=40)
    _, probe = _small_probe(ds)
    successes = [e for e in ds.episodes if e.outcome == "success"]
    assert calibrate_probe(probe, ds, ds.episodes, None) == len(successes)
    by_hand = tau_by_alpha([float(s.max()) for s in probe_scores(probe, ds, successes, None)])
    assert probe.tau == by_hand
    failures = [e for e in ds.episodes if e.failed]
    import pytest

    with pytest.raises(ValueError, match="successful episode"):
        calibrate_probe(probe, ds, failures, None)


def test_evaluate_split_calibrates_on_the_validation_successes_and_scores_the_test_episodes():
    from actprobe.models.calibrate import conformal_tau
    from actprobe.models.evaluation import evaluate_split, method_scores
    from actprobe.models.metrics import detection_at

    ds = synthetic_chunk_dataset(n=40)
    sp, probe = _small_probe(ds)
    scores = method_scores(probe, ds, sp.val, sp.test)
    m = evaluate_split(scores, sp.val, sp.test, [0.2])
    val_success = [float(s.max()) for s, e in zip(scores.val, sp.val) if e.outcome == "success"]
    labels = [int(e.failed) for e in sp.test]
    assert m["sweep"][0] == {**detection_at(scores.test, labels, conformal_tau(val_success, 0.2)), "alpha": 0.2}
    assert m["q25_auc"] == q_auc(scores.test, labels, [e.task_id for e in sp.test])
    assert m["roc_scores"] == [float(s.max()) for s in scores.test]
    stac = method_scores("stac_single", ds, sp.val, sp.test, features=probe.features)
    assert [s.tolist() for s in stac.test] == [np.cumsum(e.features(probe.features)[:, 0]).tolist() for e in sp.test]


def test_cli_train_reports_tau_at_the_default_alpha(tmp_path, capsys, monkeypatch):
    import actprobe.models.calibrate as calibrate

    alpha = calibrate.ALPHA_GRID[2]  # any calibrated alpha other than 0.15 shows what is read
    monkeypatch.setattr(calibrate, "DEFAULT_ALPHA", alpha)
    data = write_reference_layout(tmp_path / "mini", per_task=30)
    model = tmp_path / "model"
    capsys.readouterr()
    assert main(["train", str(data), "--out", str(model), "--epochs", "5", "--ensemble", "1", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    tau = json.loads((model / "model.json").read_text())["tau"]
    assert summary[f"tau@{alpha:g}"] == tau[calibrate.alpha_key(alpha)] and "tau@0.15" not in summary


@pytest.mark.parametrize("command", [
    ["train", "{missing}", "--out", "{tmp}/model"],
    ["calibrate", "--model", "{model}", "--data", "{missing}"],
    ["calibrate", "--model", "{missing}", "--data", "{missing}"],
    ["eval", "--model", "{model}", "--data", "{missing}"],
    ["eval", "--model", "{tmp}", "--data", "{missing}"],
    ["bench", "{missing}", "--seeds", "0"],
], ids=lambda c: " ".join(c[:3]))
def test_a_missing_model_or_dataset_is_one_line_and_exit_code_2(command, tmp_path, tiny_model, capsys):
    argv = [a.format(missing=tmp_path / "nothing", tmp=tmp_path, model=tiny_model) for a in command]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"actprobe {command[0]}: ") and len(err.splitlines()) == 1, err
    assert "nothing" in err or "model.json" in err


@pytest.mark.parametrize("flags, says", [
    (["--ensemble", "0"], "ensemble must be a positive integer"),  # was a torch traceback
    (["--epochs", "0"], "epochs must be a positive integer"),  # was "q-AUC undefined (NaN scores?)"
    (["--lr", "-1"], "lr must be a number > 0"),
    (["--grad-clip", "0"], "grad_clip must be a number > 0"),
    (["--label", "linear"], "label must be one of uniform, ramp"),
    (["--val-q", "2"], "val_q must be a number in (0, 1]"),
    (["--default-timeout", "1"], "default_timeout must be null or an integer >= 2"),  # was a model nothing loaded
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_a_training_setting_that_cannot_work_is_one_line_and_exit_code_2(flags, says, tmp_path, capsys):
    for command in (["train", str(tmp_path), "--out", str(tmp_path / "model")], ["bench", str(tmp_path), "--seeds", "0"]):
        assert main([*command, *flags]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"actprobe {command[0]}") and says in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "model").exists()


def test_a_boolean_training_flag_refuses_a_word_that_is_not_true_or_false(tmp_path, capsys):
    """``--use-lstm ture`` had trained the MLP-only baseline: any unknown word read as false."""
    with pytest.raises(SystemExit) as exit_:
        main(["train", str(tmp_path), "--out", str(tmp_path / "model"), "--use-lstm", "ture"])
    assert exit_.value.code == 2
    assert "--use-lstm: expected true or false, got 'ture'" in capsys.readouterr().err
    assert not (tmp_path / "model").exists()


@pytest.fixture(scope="module")
def seen_model(tmp_path_factory):
    """(data, model folder) of a model trained on the seen split, seed 0, of a small folder."""
    tmp = tmp_path_factory.mktemp("seen")
    data = write_reference_layout(tmp / "mini", per_task=30)
    model = tmp / "model"
    assert main(["train", str(data), "--out", str(model), "--split", "seen", "--seed", "0", "--epochs", "5",
                 "--ensemble", "1", "--quiet"]) == 0
    return data, model


def test_the_test_hypervolume_train_records_is_the_one_eval_reports_on_that_split(seen_model, tmp_path, capsys):
    data, model = seen_model
    recorded = json.loads((model / "model.json").read_text())["test_metrics"]
    assert main(["eval", "--model", str(model), "--data", str(data), "--split", "seen", "--seed", "0",
                 "--out", str(tmp_path / "eval")]) == 0
    report = json.loads((tmp_path / "eval" / "eval.json").read_text())["methods"]["actprobe"]
    assert recorded["hypervolume"] == pytest.approx(report["hypervolume"])  # the 20-alpha sweep, not one point
    assert recorded["at_default_alpha"]["alpha"] == pytest.approx(0.15)
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("split", [["--split", "seen", "--seed", "1"], ["--split", "unseen", "--seed", "0"], []],
                         ids=["another seed", "another protocol", "all"])
def test_eval_on_another_split_than_the_models_warns_that_its_test_may_hold_training_data(seen_model, tmp_path,
                                                                                           capsys, split):
    data, model = seen_model
    assert main(["eval", "--model", str(model), "--data", str(data), *split, "--out", str(tmp_path / "eval")]) == 0
    err = capsys.readouterr().err
    assert "actprobe eval: warning:" in err
    assert ("--split all calibrates tau on the episodes it then scores" in err) == (not split)
