"""A SIGKILLed sidecar under load loses no acknowledged score from its log (issue 9, item 4):
every score the client received more than a second before the kill is in the recovered file,
and the episodes it left open are closed as aborted. A real ``actprobe serve`` process, a real
client over Zenoh on loopback, a real SIGKILL."""

from __future__ import annotations

import time

import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient
from actprobe.logs.reader import iter_records
from actprobe.logs.recover import recover
from actprobe.logs.schema import TOPIC_EPISODE, TOPIC_SCORE
from actprobe.sidecar.launcher import SidecarProcess

EPISODES = 100


@pytest.mark.slow
def test_every_score_received_a_second_before_a_sigkill_is_in_the_recovered_log(tiny_model, tmp_path):
    log_dir = tmp_path / "logs"
    chunks = random_walk_episode(np.random.default_rng(0), 200)
    received: dict[tuple[str, int], int] = {}  # (episode, step) -> wall-clock ns the score arrived
    with SidecarProcess(model=str(tiny_model), log_dir=str(log_dir)) as sidecar:
        with ProbeClient(sidecar.endpoint, reply_timeout=5) as client:
            eps = [client.episode("robot-d", f"e{i}", task=TASKS[f"task_{i % 3}"], stride=8) for i in range(EPISODES)]
            began = time.monotonic()
            k = 0
            while time.monotonic() - began < 4.0:  # a fleet's pace: 2 chunks/s per episode, so the
                round_began = time.monotonic()  # log's 256 kB chunks fill slowly and only the
                futures = [(i, ep.send(chunks[k % len(chunks)])) for i, ep in enumerate(eps)]
                for i, fut in futures:  # flush policy keeps the tail on disk
                    fut.result(5)
                    received[(f"e{i}", k)] = time.time_ns()
                k += 1
                time.sleep(max(0.0, 0.5 - (time.monotonic() - round_began)))
            killed_ns = time.time_ns()
            sidecar.kill()
    assert k >= 3, "too few rounds to mean anything"
    (path,) = log_dir.glob("*.mcap")
    result = recover(path, tmp_path / "recovered.mcap")
    logged = {(r.data["episode"], r.data["step"]) for r in iter_records(result.dst)
              if r.topic == TOPIC_SCORE and r.data["status"] == "ok"}
    acknowledged = {key for key, t in received.items() if t < killed_ns - 1_000_000_000}
    assert acknowledged, "no score was received a second before the kill"
    missing = sorted(acknowledged - logged)
    assert missing == [], f"{len(missing)} of {len(acknowledged)} acknowledged scores are not in the log"
    ends = [r.data for r in iter_records(result.dst) if r.topic == TOPIC_EPISODE and r.data["event"] == "end"]
    assert len(ends) == EPISODES and {e["outcome"] for e in ends} == {"aborted"}
    assert {e["reason"] for e in ends} == {"log_ended"}
