"""The early-stop wrapper (clients/early_stop.py): a gymnasium-style 5-tuple env wrapper that
streams every chunk to a real sidecar subprocess and truncates the episode on alert.

The wrapped env is a small numpy chunk env (no robosuite), so these run in a few seconds; the
sidecar serves the tests' tiny synthetic model with its tau rewritten so that it surely alerts
(tau 0: every p >= 0) or never does (tau 2). The last test runs ``sim early-stop-eval`` on real
robosuite episodes (capped at two chunks).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actprobe.clients import ProbeClient
from actprobe.bench.synthetic import TASKS, random_walk_episode


from conftest import ROOT

TASK = TASKS["task_0"]
STRIDE = 8


def with_tau(model: Path, dst: Path, tau: float) -> Path:
    """A copy of a model artifact whose tau is ``tau`` at every alpha."""
    shutil.copytree(model, dst)
    meta = json.loads((dst / "model.json").read_text())
    meta["tau"] = {k: float(tau) for k in meta["tau"]}
    (dst / "model.json").write_text(json.dumps(meta))
    return dst


class FakeChunkEnv:
    """Chunk-level env: obs = [episode seed, env steps so far]; success after ``success_after``
    chunks (if set), truncated at ``budget`` env steps."""

    def __init__(self, budget: int = 40, success_after: int | None = None, seed: int = 0):
        self.budget, self.success_after = budget, success_after
        self.stride = STRIDE
        self.timeout_chunks = -(-budget // STRIDE)
        self.instruction = TASK
        self._next = seed
        self.steps_executed = 0  # total env steps ever executed (a cut chunk must not count)
        self.resets: list[int] = []
        self.rng = np.random.default_rng(0)

    def reset(self, seed=None, options=None):
        self.seed = self._next if seed is None else int(seed)
        self._next = self.seed + 1
        self.t, self.k = 0, 0
        self.resets.append(self.seed)
        return np.array([self.seed, 0.0]), {"seed": self.seed}

    def step(self, chunk):
        assert np.asarray(chunk).shape == (16, 7)
        n = min(self.stride, self.budget - self.t)
        self.t += n
        self.k += 1
        self.steps_executed += n
        success = self.success_after is not None and self.k >= self.success_after
        truncated = not success and self.t >= self.budget
        return np.array([self.seed, float(self.t)]), float(success), success, truncated, \
            {"is_success": success, "env_steps": n}


def chunks(n: int, seed: int = 0):
    return random_walk_episode(np.random.default_rng(seed), n)


@pytest.fixture
def sidecar_with_tau(start_sidecar_process, tiny_model, tmp_path):
    """start(tau) -> (proc, endpoint, log_dir)."""

    def start(tau: float):
        model = with_tau(tiny_model, tmp_path / f"model-tau{tau}", tau)
        log_dir = tmp_path / f"logs-tau{tau}"
        proc, endpoint = start_sidecar_process(None, "--log-dir", str(log_dir), model=model)
        return proc, endpoint, log_dir

    return start


def episode_records(proc, log_dir: Path) -> list[dict]:
    from actprobe.logs.files import log_files
    from actprobe.logs.reader import iter_records

    proc.send_signal(signal.SIGTERM)
    proc.wait(20)
    return [r.data for f in log_files([log_dir]) for r in iter_records(f, ["/actprobe/episode"])]


def test_truncates_on_alert_without_executing_the_chunk(sidecar_with_tau):
    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(0.0)
    env = FakeChunkEnv(budget=40)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot", autoreset=False)
        obs, info = w.reset(seed=5)
        assert info["seed"] == 5 and obs[0] == 5
        obs2, reward, terminated, truncated, info = w.step(chunks(1)[0])
        assert truncated and not terminated and reward == 0.0
        assert info["stopped_on_alert"] and info["actprobe"]["stopped"] and info["actprobe"]["alert"]
        assert info["actprobe"]["step"] == 0 and info["actprobe"]["first_alert"] == 0
        assert env.steps_executed == 0  # the alerting chunk was not executed
        assert np.array_equal(obs2, obs)
        assert w.ep is None  # the sidecar episode is closed
        with pytest.raises(RuntimeError):
            w.step(chunks(1)[0])  # no auto-reset: the caller resets
        obs3, info3 = w.reset()
        assert info3["seed"] == 6
        w.close()
        client.flush()
    recs = episode_records(proc, log_dir)
    ends = [r for r in recs if r["event"] == "end"]
    assert ends[0]["episode"] == "ep00000" and ends[0]["outcome"] == "unknown"
    assert ends[0]["meta"]["stopped_on_alert"] is True and ends[0]["alerted"]
    starts = [r for r in recs if r["event"] == "start"]
    assert starts[0]["stride"] == STRIDE and starts[0]["task"] == TASK and starts[0]["timeout"] == 5
    assert len(ends) == 1  # the second episode never sent a chunk: the sidecar never opened it


def test_a_sidecar_outage_leaves_the_rollout_running_unmonitored(sidecar_with_tau):
    import time

    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(2.0)  # never alerts
    env = FakeChunkEnv(budget=80)
    stream = chunks(6)
    with ProbeClient(endpoint, reply_timeout=1.0) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot", autoreset=False)
        w.reset(seed=3)
        _, _, _, _, info = w.step(stream[0])
        assert "p_max" in info["actprobe"]
        proc.kill()  # the sidecar dies mid-episode
        proc.wait(10)
        _, _, terminated, truncated, info = w.step(stream[1])  # waits one reply_timeout, does not raise
        assert "ProbeTimeout" in info["actprobe"]["error"] and not (terminated or truncated)
        t0 = time.monotonic()
        _, _, _, _, info = w.step(stream[2])  # the rest of the episode is not sent: no second wait
        # not a second reply_timeout (1 s)
        assert time.monotonic() - t0 < client.reply_timeout / 2 and "not scored" in info["actprobe"]["error"]
        assert env.steps_executed == 3 * STRIDE  # every chunk was executed
        w.close()


def test_a_chunk_the_client_refuses_is_executed_and_the_rollout_goes_on(sidecar_with_tau):
    """strict=False: a monitor must not crash training. A NaN chunk had raised ProtocolError out
    of step()."""
    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(2.0)
    env = FakeChunkEnv(budget=80)
    stream = chunks(3)
    stream[1] = stream[1].copy()
    stream[1][0, 0] = np.nan
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot", autoreset=False)
        w.reset(seed=1)
        w.step(stream[0])
        _, _, terminated, truncated, info = w.step(stream[1])
        assert "not_finite" in info["actprobe"]["error"] and not (terminated or truncated)
        assert env.steps_executed == 2 * STRIDE
        _, _, _, _, info = w.step(stream[2])
        assert "p_max" in info["actprobe"]  # still monitored after a refused chunk
        w.close()


def test_an_episode_with_an_unscored_chunk_ends_unknown_with_its_env_outcome(sidecar_with_tau):
    """Its log misses that chunk (after a timeout, every later one): labelled success or failure,
    it would train and calibrate the probe on a part of the episode."""
    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(2.0)
    env = FakeChunkEnv(budget=80, success_after=3)
    stream = chunks(3)
    stream[1] = stream[1].copy()
    stream[1][2, 3] = 2e6  # past the protocol's bound: refused by the client
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot", autoreset=False)
        w.reset(seed=1)
        for chunk in stream:
            _, _, terminated, _, info = w.step(chunk)
        assert terminated and info["is_success"]
        w.close()
        client.flush()
    ends = [r for r in episode_records(proc, log_dir) if r["event"] == "end"]
    assert [(e["outcome"], e["meta"]["unscored_from"], e["meta"]["env_outcome"]) for e in ends] == \
        [("unknown", 1, "success")]


def test_autoreset_runs_consecutive_episodes_to_their_end(sidecar_with_tau):
    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(2.0)  # never alerts
    env = FakeChunkEnv(budget=40, success_after=3, seed=10)
    stream = chunks(20)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot")
        obs, info = w.reset()
        assert info["seed"] == 10
        done = []
        for i in range(9):  # 3 episodes of 3 chunks each
            obs, reward, terminated, truncated, info = w.step(stream[i])
            assert not truncated
            if terminated:
                done.append(info)
                assert info["episode_done"] and info["final_info"]["is_success"]
                assert info["final_observation"][1] == 24  # 3 chunks x s executed
                assert obs[1] == 0 and obs[0] == info["seed"]  # the next episode's first observation
            else:
                assert info["actprobe"]["p_max"] < 2.0 and not info["actprobe"]["stopped"]
        assert len(done) == 3 and env.resets == [10, 11, 12, 13]
        assert w.episodes == 4 and env.steps_executed == 72
        w.close()
        client.flush()
    ends = [r for r in episode_records(proc, log_dir) if r["event"] == "end"]
    assert [(e["episode"], e["outcome"], e["steps"]) for e in ends[:3]] == [
        ("ep00000", "success", 3), ("ep00001", "success", 3), ("ep00002", "success", 3)]
    assert ends[0]["meta"]["env_steps"] == 24 and ends[0]["meta"]["seed"] == 10


def test_stop_false_reports_alerts_but_never_cuts(sidecar_with_tau):
    from actprobe.clients import EarlyStop

    proc, endpoint, log_dir = sidecar_with_tau(0.0)  # always alerts
    env = FakeChunkEnv(budget=24)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        w = EarlyStop(env, client, "rl-robot", stop=False)
        w.reset(seed=0)
        results = [w.step(c) for c in chunks(3)]
        assert [r[3] for r in results] == [False, False, True]  # truncated only by the budget
        assert all(r[4]["actprobe"]["alert"] for r in results[:2])
        assert results[2][4]["final_info"]["actprobe"]["first_alert"] == 0
        assert env.steps_executed == 24
        w.close()
        client.flush()
    ends = [r for r in episode_records(proc, log_dir) if r["event"] == "end"]
    assert ends[0]["outcome"] == "failure" and ends[0]["alerted"] and ends[0]["first_alert_step"] == 0


def test_metrics_pair_the_two_passes():
    from actprobe.clients.sim.early_stop_eval import early_stop_metrics

    full = [{"task": "lift", "seed": s, "steps": st, "success": ok, "cut": False}
            for s, st, ok in ((0, 120, False), (1, 40, True), (2, 120, False), (3, 60, True))]
    cut = [{"task": "lift", "seed": s, "steps": st, "success": ok, "cut": c}
           for s, st, ok, c in ((0, 32, False, True), (1, 40, True, False), (2, 120, False, False), (3, 16, False, True))]
    m = early_stop_metrics(full, cut)
    assert m["steps_saved_per_failed_episode"] == (88 + 0) / 2
    assert m["fraction_successes_wrongly_cut"] == 0.5
    assert m["steps_per_success_full"] == 340 / 2 and m["steps_per_success_with_stop"] == 208 / 1
    assert m["outcome_mismatches"] == []


@pytest.mark.timeout(120)
def test_early_stop_eval_command_on_robosuite(tiny_model, tmp_path):
    pytest.importorskip("robosuite")
    from actprobe.clients.sim.tasks import TASKS as SIM_TASKS

    model = tmp_path / "sim-model"
    shutil.copytree(tiny_model, model)
    # the tiny model's table knows only the synthetic tasks: map the sim instruction to one of them
    from actprobe.models.embedders import TableEmbedder

    meta = json.loads((model / "model.json").read_text())
    table = next(p for p in model.iterdir() if p.suffix == ".npz")
    emb = TableEmbedder.load(table)
    vec = emb.embed(TASK)
    TableEmbedder({SIM_TASKS["lift"].instruction: vec}).save(table)
    meta["tau"] = {k: 0.0 for k in meta["tau"]}
    (model / "model.json").write_text(json.dumps(meta))
    out = tmp_path / "es.json"
    cmd = [sys.executable, "-m", "actprobe.cli", "sim", "early-stop-eval", "--tasks", "lift", "--episodes", "2",
           "--max-steps", "16", "--model", str(model), "--log-dir", str(tmp_path / "logs"), "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=110)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "env steps saved per failed episode" in res.stdout
    doc = json.loads(out.read_text())
    m = doc["metrics"]
    assert m["episodes"] == 2
    assert all(r["cut"] and r["steps"] == 0 for r in doc["with_stop"])  # tau 0: cut at the first chunk
    assert all(not r["cut"] and 0 < r["steps"] <= 16 for r in doc["full"])
    # --max-steps 16 ends every episode that does not succeed before its task's budget: unknown
    assert all(r["capped"] or r["success"] for r in doc["full"])
    assert m["unknown"] + m["successes"] == 2 and m["failures"] == 0
    assert m["successes_with_stop"] == 0


def test_an_episode_cut_by_max_steps_is_neither_a_failure_nor_a_success():
    """--max-steps ends an episode before its task's budget: the log says unknown, and so do the
    metrics (it had been counted a failure)."""
    from actprobe.clients.sim.early_stop_eval import early_stop_metrics

    full = [{"task": "lift", "seed": 0, "steps": 60, "success": False, "cut": False, "capped": True},
            {"task": "lift", "seed": 1, "steps": 40, "success": True, "cut": False, "capped": False}]
    cut = [{**full[0], "cut": False}, {**full[1]}]
    m = early_stop_metrics(full, cut)
    assert (m["episodes"], m["unknown"], m["failures"], m["successes"]) == (2, 1, 0, 1)
    assert m["per_task"]["lift"]["failures"] == 0 and m["per_task"]["lift"]["episodes"] == 2


def test_counterfactual_replays_a_threshold_on_the_full_pass():
    from actprobe.clients.sim.early_stop_eval import counterfactual, early_stop_metrics, sweep

    # trace: (env steps before the chunk, p_max after it)
    full = [{"task": "t", "seed": 0, "steps": 24, "success": False, "cut": False, "trace": [(0, .1), (8, .5), (16, .7)]},
            {"task": "t", "seed": 1, "steps": 20, "success": True, "cut": False, "trace": [(0, .2), (8, .3), (16, .45)]}]
    cf = counterfactual(full, 0.5)
    assert cf[0]["cut"] and cf[0]["steps"] == 8 and not cf[1]["cut"] and cf[1]["success"]
    m = early_stop_metrics(full, cf)
    assert m["steps_saved_per_failed_episode"] == 16 and m["successes_wrongly_cut"] == 0
    rows = sweep(full, {"0.1000": 0.65, "0.5000": 0.25})
    assert [r["alpha"] for r in rows] == [0.1, 0.5]
    assert rows[0]["steps_saved_per_failed_episode"] == 8 and rows[0]["successes_wrongly_cut"] == 0
    assert rows[1]["steps_saved_per_failed_episode"] == 16 and rows[1]["successes_wrongly_cut"] == 1


def test_the_replay_of_a_per_task_calibrated_model_cuts_each_task_at_its_own_tau():
    """The served-tau replay took the first episode's tau for every task: with taus calibrated
    per task it disagreed with the real stopped pass (1 success wrongly cut against 2)."""
    from actprobe.clients.sim.early_stop_eval import counterfactual, served_taus

    full = [{"task": "can", "seed": 0, "steps": 24, "success": True, "cut": False, "tau": 0.40,
             "trace": [(0, .1), (8, .42), (16, .43)]},
            {"task": "lift", "seed": 0, "steps": 24, "success": True, "cut": False, "tau": 0.45,
             "trace": [(0, .1), (8, .42), (16, .44)]}]
    assert served_taus(full) == {"can": 0.40, "lift": 0.45}
    cf = counterfactual(full, served_taus(full))
    assert [(r["task"], r["cut"]) for r in cf] == [("can", True), ("lift", False)]


def test_the_sweep_replays_each_tasks_own_tau_at_every_alpha(tiny_model, tmp_path):
    from actprobe.clients.sim.early_stop_eval import model_taus
    from actprobe.clients.sim.tasks import get_task

    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    meta = json.loads((model / "model.json").read_text())
    meta["tau_per_task"] = {get_task("lift").instruction: {k: 0.9 for k in meta["tau"]}}
    (model / "model.json").write_text(json.dumps(meta))
    taus = model_taus(model, ["lift", "can"])
    assert set(taus) == set(meta["tau"])
    for alpha, per_task in taus.items():
        assert per_task == {"lift": 0.9, "can": float(meta["tau"][alpha])}


def test_the_sweep_leaves_out_an_alpha_a_tasks_own_table_lacks(tiny_model, tmp_path):
    """The sidecar serves such a model at the alphas the task has; the sweep had raised after both
    passes, before --json was written."""
    from actprobe.clients.sim.early_stop_eval import model_taus
    from actprobe.clients.sim.tasks import get_task

    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    meta = json.loads((model / "model.json").read_text())
    kept = sorted(meta["tau"])[0]
    meta["tau_per_task"] = {get_task("lift").instruction: {kept: 0.9}}
    (model / "model.json").write_text(json.dumps(meta))
    assert model_taus(model, ["lift", "can"]) == {kept: {"lift": 0.9, "can": float(meta["tau"][kept])}}


def _raise_in_a_worker(kind: str) -> None:
    from actprobe.clients import ProbeError
    from actprobe.clients.protocol import ProtocolError

    raise ProbeError("busy", "try later", 3) if kind == "probe" else ProtocolError("bad_step", "no", {"expected_step": 2})


@pytest.mark.parametrize("kind", ["probe", "protocol"])
def test_a_refusal_raised_in_an_eval_worker_reaches_the_parent_whole(kind):
    """early-stop-eval's workers are a spawn pool: a ProbeError or ProtocolError raised in one
    could not be rebuilt in the parent, and the pool hung until killed."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:
        with pytest.raises(Exception) as raised:
            pool.apply_async(_raise_in_a_worker, (kind,)).get(timeout=60)
    exc = raised.value
    assert (exc.code, exc.message) == (("busy", "try later") if kind == "probe" else ("bad_step", "no"))
    assert (exc.step if kind == "probe" else exc.fields) == (3 if kind == "probe" else {"expected_step": 2})
