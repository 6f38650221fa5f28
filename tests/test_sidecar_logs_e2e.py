"""End to end over the MCAP logs: serve -> stream episodes with outcomes -> train on the log
folder -> serve the new model; and what a SIGKILL leaves behind.

Every test runs ``actprobe serve`` as a subprocess with ``--log-dir``, attaches the thin client
over real Zenoh on loopback, and reads the real MCAP files the sidecar wrote:

- SIGTERM finalises the file (``mcap.reader.make_reader`` reads its summary), ``actprobe logs ls``
  counts the episodes and outcomes the client sent, ``load_dataset`` rebuilds them chunk for chunk;
- ``actprobe train LOGDIR --embedder minilm`` (the logs carry task texts) writes a model that
  detects failures on new synthetic episodes, and ``actprobe serve --model`` it scores a new
  episode exactly as the new model's offline ``Probe.score`` does (1e-5);
- a log of clients that send ``task_embedding`` instead of text trains too (a table model);
- SIGKILL mid-stream: the file is truncated, ``actprobe logs recover`` makes it valid and loses at
  most about a second of score records (flush interval 0.5 s), the recovered folder loads the
  finished episodes;
- SIGKILL mid-episode and restart on the same log folder: the client resyncs by itself, scores
  equal an uninterrupted run, and after ``recover`` the two runs' logs load as complete episodes
  (the replayed chunks fill the records the first run lost).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
from mcap.reader import make_reader  # noqa: E402

from actprobe.cli import main  # noqa: E402
from actprobe.clients import ProbeClient  # noqa: E402
from actprobe.models.artifact import load_probe  # noqa: E402
from actprobe.models.loaders import load_dataset  # noqa: E402
from actprobe.models.features import episode_features  # noqa: E402
from actprobe.models.metrics import roc_auc  # noqa: E402
from actprobe.logs.reader import LogStream, iter_records  # noqa: E402
from actprobe.logs.schema import TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_SCORE  # noqa: E402
from actprobe.bench.synthetic import TASKS, random_walk_episode, task_table  # noqa: E402

from actprobe.sidecar.launcher import SidecarProcess  # noqa: E402

from conftest import ROOT  # noqa: E402

STRIDE = 8
STEPS = 20
N_EPISODES = 40
FLUSH_SECONDS = 0.5  # the sidecar's default log flush interval (ServeConfig.log_flush_seconds)
TASK_LIST = [TASKS[f"task_{i}"] for i in range(len(TASKS))]


# ---- helpers ------------------------------------------------------------------------------------
def _env() -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


def actprobe(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """The ``actprobe`` command in a subprocess."""
    return subprocess.run([sys.executable, "-m", "actprobe.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=_env(), cwd=ROOT)


def actprobe_here(*args: str) -> subprocess.CompletedProcess:
    """The same command run in this process (``actprobe.cli.main``): no second torch import."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


class Sidecars:
    """``actprobe serve`` subprocesses started by the sidecar launcher (ready when the status
    answers); whatever is still running is killed at teardown."""

    def __init__(self) -> None:
        self.started: list[SidecarProcess] = []

    def start(self, model: Path, endpoint: str | None = None, *extra: str) -> tuple[SidecarProcess, str]:
        sc = SidecarProcess(model, endpoint=endpoint, extra=extra, cwd=ROOT)
        self.started.append(sc)
        sc.start()
        return sc, sc.endpoint

    def close(self) -> None:
        for sc in self.started:
            sc.kill()
            sc.cleanup()


@pytest.fixture(scope="module")
def sidecars():
    s = Sidecars()
    yield s
    s.close()


def synthetic_episodes(seed: int, n: int, steps: int = STEPS) -> list[tuple[str, str, bool, list[np.ndarray]]]:
    """(name, task, failed, chunks): failures hesitate (their chunks disagree more and more)."""
    rng = np.random.default_rng(seed)
    return [(f"ep{i:03d}", TASK_LIST[i % len(TASK_LIST)], bool(i % 2), random_walk_episode(rng, steps, fail=bool(i % 2)))
            for i in range(n)]


def stream(endpoint: str, episodes, robots: int = 2, embeddings: dict | None = None) -> int:
    """Stream every episode (chunks pipelined, then ``end(outcome)``); returns score replies."""
    replies = 0
    with ProbeClient(endpoint, reply_timeout=20) as client:
        assert client.wait_for_sidecar(10)
        for i, (name, task, failed, chunks) in enumerate(episodes):
            if embeddings is None:
                ep = client.episode(f"robot-{i % robots}", name, task=task, stride=STRIDE)
            else:
                ep = client.episode(f"robot-{i % robots}", name, task_embedding=embeddings[task], stride=STRIDE)
            futures = [ep.send(c) for c in chunks]
            steps = [f.result(20).step for f in futures]
            assert steps == list(range(len(chunks))), f"{name}: replies for steps {steps}"  # one per chunk, in order
            replies += len(steps)
            ep.end("failure" if failed else "success")
        time.sleep(0.2)  # the end messages reach the sidecar before it is told to stop
    return replies


def offline_scores(model: Path, episodes, embeddings: dict | None = None) -> list[np.ndarray]:
    probe, embedder = load_probe(model)
    feats = [episode_features(chunks, STRIDE, probe.features) for _, _, _, chunks in episodes]
    emb = np.stack([embeddings[task] if embeddings else embedder.embed(task) for _, task, _, _ in episodes])
    return probe.score(feats, emb)


def score_live(endpoint: str, episodes, embeddings: dict | None = None) -> list[list]:
    out = []
    with ProbeClient(endpoint, reply_timeout=20) as client:
        assert client.wait_for_sidecar(10)
        for name, task, failed, chunks in episodes:
            kw = {"task_embedding": embeddings[task]} if embeddings else {"task": task}
            ep = client.episode("robot-new", name, stride=STRIDE, **kw)
            out.append([f.result(20) for f in [ep.send(c) for c in chunks]])
            ep.end("failure" if failed else "success")
    return out


def log_dir_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.mcap"))


# ---- serve -> stream -> SIGTERM -> logs ls / load_dataset -> train -> serve the new model ----------
@pytest.fixture(scope="module")
def streamed_log(tmp_path_factory, tiny_model, sidecars):
    """40 synthetic episodes (20 failures, 3 tasks) streamed through a logging sidecar, then SIGTERM."""
    log_dir = tmp_path_factory.mktemp("logs")
    proc, endpoint = sidecars.start(tiny_model, None, "--log-dir", str(log_dir))
    episodes = synthetic_episodes(seed=1, n=N_EPISODES)
    replies = stream(endpoint, episodes)
    rc = proc.stop()
    return {"dir": log_dir, "episodes": episodes, "replies": replies, "rc": rc, "stderr": proc.stderr_text()}


@pytest.fixture(scope="module")
def log_trained_model(streamed_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("trained") / "from-logs"
    t0 = time.perf_counter()
    r = actprobe("train", streamed_log["dir"], "--out", out, "--embedder", "minilm", "--epochs", "60", "--quiet",
                 "--name", "from-logs", "--version", "2")
    elapsed = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr
    print(f"\nactprobe train on {N_EPISODES} logged episodes: {elapsed:.1f} s (MiniLM load included)")
    return out, json.loads(r.stdout)


def test_sigterm_finalises_the_log_file_with_every_record(streamed_log):
    assert streamed_log["rc"] == 0, streamed_log["stderr"]
    files = log_dir_files(streamed_log["dir"])
    assert len(files) == 1
    with files[0].open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        n_read = sum(1 for _ in reader.iter_messages())
    n_chunks = N_EPISODES * STEPS
    assert counts[TOPIC_CHUNK] == counts[TOPIC_SCORE] == n_chunks == streamed_log["replies"]
    assert counts[TOPIC_EPISODE] == 2 * N_EPISODES  # a start and an end per episode
    assert n_read == summary.statistics.message_count


def test_logs_ls_reports_episode_and_outcome_counts(streamed_log):
    r = actprobe_here("logs", "ls", "--json", streamed_log["dir"])
    assert r.returncode == 0, r.stderr
    (doc,) = json.loads(r.stdout)
    assert doc["finished"] is True
    assert doc["episodes"] == N_EPISODES and doc["open"] == 0 and doc["robots"] == 2
    assert doc["outcomes"] == {"success": N_EPISODES // 2, "failure": N_EPISODES // 2}
    table = actprobe_here("logs", "ls", streamed_log["dir"])
    assert table.returncode == 0 and "finished" in table.stdout


def test_load_dataset_rebuilds_the_streamed_episodes_from_the_log(streamed_log):
    ds = load_dataset(streamed_log["dir"])
    by_name = {e.episode_id.split("/")[1]: e for e in ds.episodes}
    assert len(ds.episodes) == N_EPISODES
    for name, task, failed, chunks in streamed_log["episodes"]:
        e = by_name[name]
        assert e.task == task and e.task_id == task
        assert e.outcome == ("failure" if failed else "success")
        assert len(e.chunks) == len(chunks)
        for got, sent in zip(e.chunks, chunks):
            np.testing.assert_array_equal(got, sent)
        assert list(e.strides) == [STRIDE] * len(chunks)


def test_train_on_the_log_folder_writes_a_minilm_model(log_trained_model):
    model, summary = log_trained_model
    meta = json.loads((model / "model.json").read_text())
    assert meta["embedder"] == {"kind": "minilm", "dim": 384}
    assert meta["architecture"]["embed_dim"] == 384
    assert summary["train"] + summary["val"] == N_EPISODES
    probe, embedder = load_probe(model)
    assert (probe.name, probe.version) == ("from-logs", "2") and embedder.kind == "minilm"


def test_model_trained_from_logs_detects_failures_on_new_episodes(log_trained_model):
    model, _ = log_trained_model
    held_out = synthetic_episodes(seed=99, n=40)
    scores = offline_scores(model, held_out)
    labels = [int(failed) for _, _, failed, _ in held_out]
    auc_whole = roc_auc([float(s.max()) for s in scores], labels)
    auc_q25 = roc_auc([float(s[: int(np.ceil(0.25 * STEPS))].max()) for s in scores], labels)
    print(f"\nmodel trained from logs, 40 held-out synthetic episodes: AUC {auc_whole:.3f}, q=0.25 AUC {auc_q25:.3f}")
    assert auc_whole >= 0.9


def test_serve_with_the_model_trained_from_logs_scores_like_offline(log_trained_model, sidecars):
    model, _ = log_trained_model
    proc, endpoint = sidecars.start(model)
    new = synthetic_episodes(seed=7, n=2, steps=25)
    live = score_live(endpoint, new)
    proc.stop()
    for got, p_off in zip(live, offline_scores(model, new)):
        assert [s.step for s in got] == list(range(len(p_off)))
        assert all(s.model == {"name": "from-logs", "version": "2"} for s in got)
        np.testing.assert_allclose([s.p for s in got], p_off, atol=1e-5)
        np.testing.assert_allclose([s.p_max for s in got], np.maximum.accumulate(p_off), atol=1e-5)


def test_logs_of_clients_that_send_embeddings_train_a_servable_model(tmp_path, tiny_model, sidecars):
    table = task_table()  # the tiny model's 8-d task vectors, sent by the client instead of text
    vectors = {TASK_LIST[i]: table[f"task_{i}"] for i in range(len(TASK_LIST))}
    log_dir = tmp_path / "logs"
    proc, endpoint = sidecars.start(tiny_model, None, "--log-dir", str(log_dir))
    stream(endpoint, synthetic_episodes(seed=3, n=24), embeddings=vectors)
    assert proc.stop() == 0
    starts = [r.data for r in iter_records(log_dir_files(log_dir)[0], [TOPIC_EPISODE]) if r.data["event"] == "start"]
    assert len(starts) == 24 and all("task" not in s and s["task_embedding_given"] for s in starts)
    np.testing.assert_allclose(starts[0]["task_embedding"], vectors[TASK_LIST[0]], rtol=1e-6)

    model = tmp_path / "from-embeddings"
    r = actprobe_here("train", log_dir, "--out", model, "--epochs", "10", "--quiet")  # default: the logged vectors
    assert r.returncode == 0, r.stderr
    assert json.loads((model / "model.json").read_text())["embedder"] == {"kind": "table", "dim": 8}

    proc, endpoint = sidecars.start(model)
    new = synthetic_episodes(seed=8, n=1, steps=15)
    (got,) = score_live(endpoint, new, embeddings=vectors)
    proc.stop()
    np.testing.assert_allclose([s.p for s in got], offline_scores(model, new, vectors)[0], atol=1e-5)


# ---- SIGKILL -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def killed_log(tmp_path_factory, tiny_model, sidecars):
    """Finished episodes, then four long episodes streaming when the sidecar gets SIGKILL."""
    log_dir = tmp_path_factory.mktemp("killed")
    proc, endpoint = sidecars.start(tiny_model, None, "--log-dir", str(log_dir))
    finished = synthetic_episodes(seed=4, n=10)
    rng = np.random.default_rng(5)
    running = [(f"long{i}", TASK_LIST[i % 3], False, random_walk_episode(rng, 4000)) for i in range(4)]
    received: list = []  # Score replies of the running episodes
    sent = [0] * len(running)
    with ProbeClient(endpoint, reply_timeout=20) as client:
        assert client.wait_for_sidecar(10)
        for i, (name, task, failed, chunks) in enumerate(finished):
            ep = client.episode("robot-done", name, task=task, stride=STRIDE)
            received += [f.result(20) for f in [ep.send(c) for c in chunks]]
            ep.end("failure" if failed else "success")
        eps = [client.episode(f"robot-{i}", name, task=task, stride=STRIDE) for i, (name, task, _, _) in enumerate(running)]
        killed = threading.Event()

        def pump() -> None:  # a steady stream, a chunk per episode every ~2 ms, until the sidecar dies
            for k in range(4000):
                futures = []
                for i, ep in enumerate(eps):
                    futures.append(ep.send(running[i][3][k]))
                    sent[i] += 1
                for f in futures:
                    try:
                        received.append(f.result(3))
                    except Exception:
                        return
                if killed.is_set():
                    return
                time.sleep(0.002)

        t = threading.Thread(target=pump)
        t.start()
        time.sleep(1.6)
        os.kill(proc.pid, signal.SIGKILL)
        killed.set()
        proc.wait(10)
        t.join(10)
        last_reply_t = max(s.t_ns for s in received)
    n_running = len(received) - len(finished) * STEPS
    return {"dir": log_dir, "finished": finished, "running": running, "sent": sent, "received": received,
            "last_reply_t": last_reply_t, "rate": n_running / 1.6}


def test_sigkill_mid_stream_recover_loses_at_most_about_a_second(killed_log):
    (src,) = log_dir_files(killed_log["dir"])
    stream_ = LogStream(src)
    sum(1 for _ in stream_.raw())
    assert stream_.truncated  # no summary, no footer
    with src.open("rb") as f, pytest.raises(Exception):
        list(make_reader(f).iter_messages())
    ls = json.loads(actprobe_here("logs", "ls", "--json", src).stdout)[0]
    assert ls["finished"] is False

    r = actprobe_here("logs", "recover", src)
    assert r.returncode == 0, r.stderr
    assert "truncated" in r.stdout
    dst = src.with_name(src.stem + ".recovered.mcap")
    with dst.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        scores = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=[TOPIC_SCORE])]
    ok = [s for s in scores if s["status"] == "ok"]
    received = killed_log["received"]
    lost = len(received) - len(ok)
    # the score records lost are the replies of the last moments: their sender times (echoed t_ns)
    lost_seconds = (killed_log["last_reply_t"] - max(s["t_ns"] for s in ok)) / 1e9
    rate = killed_log["rate"]  # score replies per second while streaming
    print(f"\nSIGKILL: {len(received)} score replies received, {len(ok)} score records recovered, "
          f"{lost} lost = {max(lost, 0) / rate:.3f} s of traffic; newest recovered record {lost_seconds:.3f} s "
          f"before the newest reply (flush interval {FLUSH_SECONDS} s)")
    assert len(ok) >= len(received) * 0.3  # the file really held the stream
    assert lost_seconds <= 2 * FLUSH_SECONDS + 0.1
    assert lost <= rate * (2 * FLUSH_SECONDS + 0.1)
    # what was recovered is exactly what was answered, record for record
    answered = {(s.step, s.t_ns): s.p for s in received}
    unanswered = [(s["step"], s["t_ns"]) for s in ok if (s["step"], s["t_ns"]) not in answered]
    assert not unanswered, f"{len(unanswered)} of {len(ok)} recovered records were never answered: {unanswered[:5]}"
    for s in ok:
        assert s["p"] == pytest.approx(answered[(s["step"], s["t_ns"])], abs=1e-7)


def test_load_dataset_on_the_recovered_folder_yields_the_finished_episodes(killed_log):
    (src,) = [f for f in log_dir_files(killed_log["dir"]) if not f.name.endswith(".recovered.mcap")]
    dst = src.with_name(src.stem + ".recovered.mcap")
    if not dst.exists():
        assert actprobe_here("logs", "recover", src).returncode == 0
    ds = load_dataset(killed_log["dir"])  # the original is skipped in favour of its recovered copy
    labelled = {e.episode_id.split("/")[1]: e for e in ds.labelled().episodes}
    assert sorted(labelled) == [name for name, *_ in killed_log["finished"]]
    for name, task, failed, chunks in killed_log["finished"]:
        e = labelled[name]
        assert e.outcome == ("failure" if failed else "success") and e.task == task
        assert len(e.chunks) == len(chunks)
        np.testing.assert_array_equal(np.stack(e.chunks), np.stack(chunks))
    cut = {e.episode_id.split("/")[1]: e for e in ds.episodes if not e.labelled}
    assert sorted(cut) == [name for name, *_ in killed_log["running"]]
    for i, (name, _, _, chunks) in enumerate(killed_log["running"]):
        e = cut[name]
        # recover closed them as aborted (reason log_ended): the sidecar was killed, nothing ended them
        assert e.outcome == "aborted" and 0 < len(e.chunks) <= killed_log["sent"][i]
        np.testing.assert_array_equal(np.stack(e.chunks), np.stack(chunks[: len(e.chunks)]))


def test_sigkill_restart_resyncs_and_the_logs_rebuild_complete_episodes(tmp_path, tiny_model, sidecars):
    log_dir = tmp_path / "logs"
    proc, endpoint = sidecars.start(tiny_model, None, "--log-dir", str(log_dir))
    episodes = synthetic_episodes(seed=6, n=3, steps=24)
    kill_at = 10
    with ProbeClient(endpoint, reply_timeout=30) as client:
        assert client.wait_for_sidecar(10)
        eps = [client.episode("robot-k", name, task=task, stride=STRIDE) for name, task, _, _ in episodes]
        futures: list[list] = [[] for _ in eps]
        for k in range(kill_at):
            for i, ep in enumerate(eps):
                futures[i].append(ep.send(episodes[i][3][k]))
        for fs in futures:
            for f in fs:
                f.result(10)
        os.kill(proc.pid, signal.SIGKILL)  # right after the replies: the last records are not flushed yet
        proc.wait(10)
        for i, ep in enumerate(eps):  # sent while no sidecar runs: lost on the wire, replayed later
            futures[i].append(ep.send(episodes[i][3][kill_at]))
        proc2, _ = sidecars.start(tiny_model, endpoint, "--log-dir", str(log_dir))
        for k in range(kill_at + 1, 24):
            for i, ep in enumerate(eps):
                futures[i].append(ep.send(episodes[i][3][k]))
        scores = [[f.result(30) for f in fs] for fs in futures]
        for ep, (_, _, failed, _) in zip(eps, episodes):
            ep.end("failure" if failed else "success")
        assert sum(ep.resyncs for ep in eps) >= len(eps)
        time.sleep(0.2)
    assert proc2.stop() == 0
    assert len({s.sidecar for ss in scores for s in ss}) == 2
    for ss, p_off in zip(scores, offline_scores(tiny_model, episodes)):  # as if never interrupted
        assert [s.step for s in ss] == list(range(len(p_off)))
        np.testing.assert_allclose([s.p for s in ss], p_off, atol=1e-5)
        np.testing.assert_allclose([s.p_max for s in ss], np.maximum.accumulate(p_off), atol=1e-5)

    first, second = log_dir_files(log_dir)
    truncated = LogStream(first)
    n_first = sum(1 for _ in truncated.raw())
    assert truncated.truncated
    print(f"\nSIGKILL right after {kill_at * len(eps)} replies: the first run's file holds {n_first} records")
    assert actprobe_here("logs", "recover", first).returncode == 0
    ds = load_dataset(log_dir)
    assert sorted(e.episode_id for e in ds.episodes) == [f"robot-k/{name}" for name, *_ in episodes]
    for name, task, failed, chunks in episodes:
        (e,) = [e for e in ds.episodes if e.episode_id == f"robot-k/{name}"]
        assert e.outcome == ("failure" if failed else "success") and e.task == task
        np.testing.assert_array_equal(np.stack(e.chunks), np.stack(chunks))
