"""k-shot calibration of a new task (issue 13, item 3): a task's own tau in the artifact, the one
threshold rule (the task's tau if it has one, else the global one), ``actprobe calibrate
--per-task``, and the k-shot rows of ``bench`` (the calibration episodes leave the test set)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from actprobe.cli import main
from actprobe.models.artifact import ArtifactError, load_probe, save_probe
from actprobe.models.calibrate import ALPHA_GRID, DEFAULT_ALPHA, tau_by_alpha, threshold
from actprobe.models.dataset import Episode
from actprobe.models.embedders import TableEmbedder
from actprobe.models.evaluation import (SplitScores, evaluate_kshot, kshot_split, probe_scores,
                                        success_max_scores)
from actprobe.models.features import FeatureConfig, Normalizer
from actprobe.models.loaders import load_dataset
from actprobe.models.network import NetConfig, ProbeNet
from actprobe.models.probe import Probe
from test_dataset_and_splits import write_reference_layout

GLOBAL = {"0.1500": 0.42, "0.5000": 0.3}
OWN = {"0.1500": 0.8, "0.5000": 0.6}


def _probe(**kw) -> Probe:
    return Probe([ProbeNet(NetConfig(embed_dim=8))], Normalizer(np.zeros(2), np.ones(2)), FeatureConfig(),
                 {"kind": "table", "dim": 8}, tau=dict(GLOBAL), **kw)


def _save(probe: Probe, folder):
    return save_probe(probe, folder, TableEmbedder({"task_a": np.ones(8, np.float32)}, {"pick the cube": "task_a"}))


# ---- the artifact and the rule ------------------------------------------------------------------

def test_per_task_taus_round_trip_through_model_json(tmp_path):
    folder = _save(_probe(tau_per_task={"pick the cube": dict(OWN)}), tmp_path / "m")
    meta = json.loads((folder / "model.json").read_text())
    assert meta["tau_per_task"] == {"pick the cube": OWN} and meta["tau"] == GLOBAL
    loaded, _ = load_probe(folder)
    assert loaded.tau_per_task == {"pick the cube": OWN} and loaded.tau == GLOBAL
    assert "tau_per_task" not in loaded.info  # read as a field, not carried as free-form info


def test_an_artifact_without_per_task_taus_loads_with_none(tmp_path):
    folder = _save(_probe(), tmp_path / "m")
    meta = json.loads((folder / "model.json").read_text())
    del meta["tau_per_task"]  # a model.json written before k-shot calibration
    (folder / "model.json").write_text(json.dumps(meta))
    loaded, _ = load_probe(folder)
    assert loaded.tau_per_task == {} and loaded.threshold(0.15, "pick the cube") == 0.42


@pytest.mark.parametrize("bad", [{"pick the cube": 0.8}, {"pick the cube": {"0.1500": "high"}},
                                 {"pick the cube": {"0.1500": float("nan")}}, ["pick the cube"]])
def test_a_malformed_per_task_block_is_refused(tmp_path, bad):
    folder = _save(_probe(), tmp_path / "m")
    meta = json.loads((folder / "model.json").read_text())
    meta["tau_per_task"] = bad
    (folder / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match="tau_per_task|malformed"):
        load_probe(folder)


def test_a_task_with_its_own_tau_uses_it_and_every_other_task_the_global_one():
    probe = _probe(tau_per_task={"pick the cube": dict(OWN)})
    assert probe.threshold(0.15, "pick the cube") == 0.8 and probe.threshold(0.5, "pick the cube") == 0.6
    assert probe.threshold(0.15, "open the drawer") == 0.42
    assert probe.threshold(0.15) == 0.42 and probe.threshold(0.15, None) == 0.42


def test_an_alpha_the_task_was_not_calibrated_at_is_an_error_not_the_global_tau():
    probe = _probe(tau_per_task={"pick the cube": {"0.1500": 0.8}})
    with pytest.raises(ValueError, match="not calibrated for task 'pick the cube'"):
        probe.threshold(0.5, "pick the cube")
    assert probe.threshold(0.5, "open the drawer") == 0.3


def test_a_tasks_own_tau_is_the_global_conformal_rule_on_its_successes():
    probe = _probe()
    scores = [0.31, 0.12, 0.55, 0.2, 0.4, 0.7, 0.05, 0.33, 0.6, 0.25]
    probe.calibrate_task("pick the cube", scores)
    assert probe.tau_per_task["pick the cube"] == tau_by_alpha(scores, ALPHA_GRID)
    assert probe.tau == GLOBAL  # the global tau is kept


def test_with_fewer_successes_than_the_rank_needs_a_tasks_tau_is_the_largest_score():
    # k < 2 / alpha - 1: ceil((k + 1)(1 - alpha)) >= k, the rank saturates at the max (documented)
    for k in (3, 5, 10):
        scores = list(np.linspace(0.1, 0.5, k))
        assert threshold({}, {"t": tau_by_alpha(scores)}, DEFAULT_ALPHA, "t") == 0.5


# ---- actprobe calibrate --per-task --------------------------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(data folder, model folder): a small reference-layout dataset and a probe trained on it."""
    tmp = tmp_path_factory.mktemp("kshot")
    data = write_reference_layout(tmp / "ref", per_task=12)
    model = tmp / "model"
    assert main(["train", str(data), "--out", str(model), "--epochs", "2", "--ensemble", "1", "--quiet"]) == 0
    return data, model


def test_calibrate_per_task_writes_each_named_tasks_tau_from_its_first_k_successes(trained, tmp_path, capsys):
    data, model = trained
    out = tmp_path / "kshot_model"
    before, embedder = load_probe(model)
    assert main(["calibrate", "--model", str(model), "--data", str(data), "--out", str(out), "--per-task",
                 "--tasks", "pour it", "wipe it", "--k", "3"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tasks"]["pour it"]["successes"] == 3 and report["tasks"]["pour it"]["saturated"]
    after, _ = load_probe(out)
    assert set(after.tau_per_task) == {"pour it", "wipe it"}
    assert after.tau == before.tau  # the global tau is not recalibrated from one task's episodes
    dataset = load_dataset(data)
    for task in ("pour it", "wipe it"):
        first3 = [e for e in dataset.episodes if e.task == task and e.outcome == "success"][:3]
        maxima = success_max_scores(probe_scores(before, dataset, first3, embedder), first3)
        assert after.tau_per_task[task] == pytest.approx(tau_by_alpha(maxima, ALPHA_GRID), abs=1e-6)
        assert after.threshold(0.15, task) == pytest.approx(max(maxima), abs=1e-6)
    assert after.threshold(0.15, "stack it") == before.threshold(0.15)
    assert after.info["calibration_per_task"]["pour it"]["successes"] == 3


def test_calibrate_per_task_of_a_task_the_data_lacks_is_an_error(trained, tmp_path, capsys):
    data, model = trained
    assert main(["calibrate", "--model", str(model), "--data", str(data), "--out", str(tmp_path / "m"),
                 "--per-task", "--tasks", "juggle it"]) == 1
    assert "juggle it" in capsys.readouterr().err


# ---- the k-shot rows of bench -------------------------------------------------------------------

def _episode(i: int, task: str, outcome: str) -> Episode:
    return Episode(f"{task}/{i}", task, task, outcome, "test", tce=np.zeros(4), acm=np.zeros(4),
                   acm_variant="rms_executed")


def _test_set():
    """Task A: 3 successes (max scores 0.1, 0.2, 0.4) and 2 failures (0.45, 0.05); task B (one
    success, so no k = 3 tau of its own): a success at 0.2 and a failure at 0.6."""
    rows = [("A", "success", 0.1), ("A", "failure", 0.45), ("A", "success", 0.2), ("A", "success", 0.4),
            ("A", "failure", 0.05), ("B", "success", 0.2), ("B", "failure", 0.6)]
    test = [_episode(i, t, o) for i, (t, o, _) in enumerate(rows)]
    return test, [np.array([0.0, p, p / 2]) for _, _, p in rows]


def test_kshot_split_takes_k_successes_of_each_task_out_of_the_test_set():
    test, _ = _test_set()
    ks = kshot_split(test, 3, seed=0)
    assert set(ks.calibration) == {"A"} and ks.uncalibrated == ["B"]
    assert all(e.task == "A" and e.outcome == "success" for e in ks.calibration["A"])
    assert not {id(e) for e in ks.calibration["A"]} & {id(e) for e in ks.test}
    assert len(ks.test) == len(test) - 3


def test_kshot_split_is_drawn_by_the_seed_and_nested_in_k():
    test = [_episode(i, "A", "success") for i in range(20)] + [_episode(20, "A", "failure")]
    ids = lambda ks: [e.episode_id for e in ks.calibration["A"]]  # noqa: E731
    assert ids(kshot_split(test, 5, 1)) == ids(kshot_split(test, 5, 1))
    assert ids(kshot_split(test, 5, 1)) != ids(kshot_split(test, 5, 2))
    assert ids(kshot_split(test, 10, 1))[:5] == ids(kshot_split(test, 5, 1))


def test_kshot_rows_score_the_test_set_without_the_calibration_episodes():
    test, scores = _test_set()
    val = [_episode(100, "C", "success")]
    split_scores = SplitScores([np.array([0.5])], scores)  # global tau: 0.5 at every alpha
    row = evaluate_kshot(split_scores, val, test, kshot_split(test, 3, seed=0))
    # A's own tau is its successes' max (0.4); all its successes calibrated it and left the test set
    assert row["kshot"]["tau"] == {"A": 0.4} and row["global"]["tau"] == 0.5
    assert row["test_episodes"] == 4 and row["test_successes"] == 1  # B's success only
    # k-shot: A's failures 0.45 (alert) and 0.05 (none); B at the global 0.5: its failure alerts,
    # its success does not. Had A's calibration successes stayed, the one at 0.4 would alert.
    assert row["kshot"]["f1"] == pytest.approx(2 * 2 / (2 * 2 + 0 + 1))
    assert row["kshot"]["false_alert_rate"] == 0.0 and row["kshot"]["tpr"] == pytest.approx(2 / 3)
    # global tau on the same four episodes: only B's failure alerts
    assert row["global"]["f1"] == pytest.approx(2 * 1 / (2 * 1 + 0 + 2))
    assert row["global"]["false_alert_rate"] == 0.0


def test_bench_unseen_jobs_carry_kshot_rows_on_reduced_test_sets(tmp_path):
    data = write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(4)], per_task=24)
    out = tmp_path / "bench.json"
    assert main(["bench", str(data), "--seeds", "0", "1", "--protocols", "unseen", "--methods", "stac_single",
                 "--workers", "1", "--quiet", "--kshot", "3", "5", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for job in r["jobs"]:
        tested = job["split"]["test"]["episodes"]
        for k in ("3", "5"):
            ks = job["kshot"][k]
            assert set(ks["calibration"]) and all(len(ids) == int(k) for ids in ks["calibration"].values())
            removed = sum(len(ids) for ids in ks["calibration"].values())
            assert ks["test"]["episodes"] == tested - removed
            assert job["methods"]["stac_single"]["kshot"][k]["test_episodes"] == tested - removed
        assert set(job["kshot"]["3"]["calibration"]) <= {f"{t} it" for t in job["split"]["held_out_tasks"]}
    row = r["kshot"]["3"]["methods"]["stac_single"]
    assert len(row["kshot"]["f1"]["per_seed"]) == 2 and "f1" in row["paired"]


# ---- what the sidecar will call -----------------------------------------------------------------

def test_the_episode_table_applies_each_slots_own_tau():
    """The engine keeps one tau per episode (``Probe.threshold(alpha, task)`` at step 0) and hands
    the round's taus to ``record_scores``: the same p alerts against a low tau, not a high one."""
    from actprobe.sidecar.episodes import EpisodeTable

    probe = _probe(tau_per_task={"pick the cube": dict(OWN)})
    table = EpisodeTable(1, 4)
    slots = [table.open("arm", ep, task, False, 0, None, {}, 0.0, probe.threshold(0.15, task)).slot
             for ep, task in (("e1", "pick the cube"), ("e2", "open the drawer"))]
    taus = table.tau[np.array(slots)]
    assert taus.tolist() == [probe.threshold(0.15, "pick the cube"), probe.threshold(0.15, "open the drawer")]
    state = np.zeros((1, 2, 4), np.float32)
    _, alert, new = table.record_scores(np.array(slots), np.zeros(2, np.int64), np.ones(2, bool), np.array([0.5, 0.5]),
                                        state, state, np.full(2, 7), taus, 0.0)
    assert alert.tolist() == [False, True] and new.tolist() == [False, True]


def test_bench_kshot_without_a_value_leaves_the_kshot_rows_out(tmp_path):
    data = write_reference_layout(tmp_path / "mini", tasks=[f"job{i}" for i in range(4)], per_task=24)
    out = tmp_path / "bench.json"
    assert main(["bench", str(data), "--seeds", "0", "--protocols", "unseen", "--methods", "stac_single",
                 "--workers", "1", "--quiet", "--kshot", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["kshot"] == {} and "kshot" not in r["jobs"][0] and "kshot" not in r["jobs"][0]["methods"]["stac_single"]


def _with_own_tau(model, folder, task: str, tau: float):
    """A copy of ``model`` whose ``task`` has its own tau, ``tau`` at every alpha (an operator's
    setting; a model trained for 2 epochs gives every task the same calibrated tau)."""
    import shutil

    shutil.copytree(model, folder)
    meta = json.loads((folder / "model.json").read_text())
    meta["tau_per_task"] = {task: {key: tau for key in meta["tau"]}}
    (folder / "model.json").write_text(json.dumps(meta))
    return folder


def test_actprobe_score_judges_each_episode_by_its_tasks_own_tau_as_the_sidecar_does(trained, tmp_path, capsys):
    data, model = trained
    kshot = _with_own_tau(model, tmp_path / "kshot_model", "pour it", 0.0)  # every episode of it alerts
    probe, _ = load_probe(kshot)
    out = tmp_path / "scores.jsonl"
    capsys.readouterr()
    assert main(["score", str(data), "--model", str(kshot), "--out", str(out), "--quiet"]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    episodes = [r for r in rows if r["record"] == "episode"]
    for row in episodes:
        assert row["tau"] == pytest.approx(probe.threshold(0.15, row["task"]))
        assert row["alert"] == (row["p_max"] >= row["tau"])
    pour = [r for r in episodes if r["task"] == "pour it"]
    assert pour and all(r["alert"] and r["tau"] == 0.0 for r in pour) and len(pour) < len(episodes)
    assert f"{len(pour)} judged by their task's own tau" in capsys.readouterr().err


def test_score_episode_judges_by_the_tasks_own_tau(trained, tmp_path):
    import actprobe

    data, model = trained
    scorer = actprobe.load_probe(_with_own_tau(model, tmp_path / "kshot_model", "pour it", 0.0))
    chunks = [np.full((4, 2), 0.1 * k, np.float32) for k in range(6)]
    own = scorer.score_episode(chunks, "pour it", stride=2)
    other = scorer.score_episode(chunks, "wipe it", stride=2)
    assert own.tau == 0.0 and own.alert
    assert other.tau == pytest.approx(scorer.probe.threshold(0.15)) and other.tau > 0.0
