"""What the logs say of an episode the sidecar stopped holding before the client ended it: the
dataset (``logs.episodes.read_episodes``) still has one episode, each step once, with the
outcome the client sent. Engines with real MCAP logs, no Zenoh (the replicas tests drive the
same paths through real processes)."""

from __future__ import annotations

import numpy as np

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb
from actprobe.logs.episodes import read_episodes
from actprobe.sidecar.engine import CHUNK, END, ROBOT_GONE

from conftest import make_engine

CHUNKS = random_walk_episode(np.random.default_rng(3), 8)
ROBOT, EPISODE = "arm-1", "ep-1"


def chunk(step: int, replay: bool = False) -> tuple:
    msg = proto.chunk_message(step, CHUNKS[step], 8, 1000 + step, replay=replay, task=TASKS["task_0"])
    return CHUNK, proto.episode_key("actprobe", ROBOT, EPISODE, "chunk"), packb(msg), 0


def end(outcome: str) -> tuple:
    return END, proto.episode_key("actprobe", ROBOT, EPISODE, "end"), packb(proto.end_message(outcome)), 0


def test_an_end_reaching_a_replica_that_never_held_the_episode_gives_the_dataset_its_outcome(model, tmp_path):
    """The episode's shard moved (or its replica died) after its last chunk: the end, sent once,
    reaches a replica with no state for it. It logs the end, and the merged logs end the episode
    with it; before, the outcome was lost (``unknown``)."""
    old = make_engine(model, log_dir=str(tmp_path / "old"))
    new = make_engine(model, log_dir=str(tmp_path / "new"))
    for k in range(5):
        old.process([chunk(k)])
    assert old.release_shards([proto.shard(ROBOT)]) == 1  # logged as moved: provisional
    assert new.process([end("failure")]) == []  # nothing held here, nothing to answer
    old.close()
    new.close()
    (ep,) = read_episodes(tmp_path).episodes
    assert (ep.episode_id, ep.outcome, len(ep.chunks)) == (f"{ROBOT}/{EPISODE}", "failure", 5)


def test_an_episode_closed_when_its_robot_vanished_and_then_replayed_is_one_episode(model, tmp_path):
    """A router restart takes the robot's liveliness token away for a moment: the sidecar closes
    its episodes (``aborted``, reason ``liveliness``), and the client, seeing a resync, replays
    and goes on. The log holds one episode with each step once and the client's outcome; before,
    two (a 5-step ``aborted`` one and the whole one)."""
    engine = make_engine(model, log_dir=str(tmp_path))
    for k in range(5):
        engine.process([chunk(k)])
    engine.process([(ROBOT_GONE, ROBOT, None, 0)])
    for k in range(5):
        engine.process([chunk(k, replay=True)])
    for k in range(5, 8):
        engine.process([chunk(k)])
    engine.process([end("success")])
    engine.close()
    (ep,) = read_episodes(tmp_path).episodes
    assert (ep.outcome, len(ep.chunks)) == ("success", 8)
    assert all(np.array_equal(a, np.asarray(c, np.float32)) for a, c in zip(ep.chunks, CHUNKS))


def test_an_episode_closed_when_its_robot_vanished_for_good_stays_aborted(model, tmp_path):
    engine = make_engine(model, log_dir=str(tmp_path))
    for k in range(3):
        engine.process([chunk(k)])
    engine.process([(ROBOT_GONE, ROBOT, None, 0)])
    engine.close()
    (ep,) = read_episodes(tmp_path).episodes
    assert (ep.outcome, len(ep.chunks)) == ("aborted", 3)


def test_every_end_of_a_robots_moved_episodes_is_logged_at_once(model, tmp_path):
    """A robot with many episodes open between chunks when their shard moves (a replica joins
    or dies) ends them all at the new owner, which holds none of them. Every outcome is logged:
    a robot may have ``max_episodes_per_robot`` episodes to end this way at once. Before, 20 were
    logged and the rest lost (the merged logs had 20 of 40 ``unknown``, or ``aborted``)."""
    from actprobe.logs.reader import iter_records
    from actprobe.logs.schema import TOPIC_EPISODE

    engine = make_engine(model, log_dir=str(tmp_path), max_episodes_per_robot=100)
    ends = [(END, proto.episode_key("actprobe", ROBOT, f"moved-{i}", "end"), packb(proto.end_message("success")), 0)
            for i in range(100)]
    engine.process(ends)
    while engine.has_work:
        engine.process([])
    engine.close()
    logged = [r for f in tmp_path.glob("*.mcap") for r in iter_records(f) if r.topic == TOPIC_EPISODE]
    assert (len(logged), engine.stats.unheld_ends_not_logged) == (100, 0)


def test_ends_of_episodes_not_held_are_logged_at_a_bounded_rate_per_robot(model, tmp_path):
    """Each such end is logged with its meta (up to max_meta_bytes): a robot's 4,500 a second,
    within its message rate, wrote 18 MB of log a second. Moved episodes explain at most as many
    as the robot may have open at once (``max_episodes_per_robot``), then a few a second."""
    from actprobe.logs.reader import iter_records
    from actprobe.logs.schema import TOPIC_EPISODE
    from actprobe.sidecar.quotas import UNHELD_ENDS_PER_SECOND

    engine = make_engine(model, log_dir=str(tmp_path), max_episodes_per_robot=64)  # the burst: all it may have open
    meta = {"note": "x" * 3000}
    ends = [(END, proto.episode_key("actprobe", ROBOT, f"never-{i}", "end"), packb(proto.end_message("failure", meta)), 0)
            for i in range(500)]
    assert engine.process(ends) == []
    while engine.has_work:  # the robot's fair share of a batch is 32 KiB: the rest waits its turn
        assert engine.process([]) == []
    engine.close()
    logged = [r for f in tmp_path.glob("*.mcap") for r in iter_records(f) if r.topic == TOPIC_EPISODE]
    assert 64 <= len(logged) <= 64 + UNHELD_ENDS_PER_SECOND + 1
    assert engine.stats.unheld_ends_not_logged == 500 - len(logged)


def test_a_v1_end_sent_twice_is_one_episode_with_the_first_outcome_in_the_log(model, tmp_path):
    """The copy of an end for an episode this sidecar closed by its end is not logged: it had been
    taken for the end of an episode held elsewhere, and ``logs ls`` counted 2 episodes, one of
    them with the copy's outcome."""
    from actprobe.logs.summary import summarize

    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(k) for k in range(3)])
    engine.process([end("success")])
    engine.process([end("failure")])  # the same end again, its outcome misread by the sender
    engine.close()
    (path,) = tmp_path.glob("*.mcap")
    summary = summarize(path)
    assert (summary.episodes, summary.outcomes) == (1, {"success": 1})
    assert engine.stats.duplicate_ends == 1


def test_an_end_after_the_name_began_a_new_episode_here_ends_that_one(model, tmp_path):
    from actprobe.logs.summary import summarize

    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(k) for k in range(2)])
    engine.process([end("success")])
    engine.process([chunk(k) for k in range(2)])  # the name used again: a new episode
    engine.process([end("failure")])
    engine.close()
    (path,) = tmp_path.glob("*.mcap")
    assert summarize(path).outcomes == {"success": 1, "failure": 1}
    assert engine.stats.duplicate_ends == 0


def test_an_end_after_the_names_shard_was_elsewhere_is_logged_not_taken_for_a_copy(model, tmp_path):
    """The name may have begun a new episode on the shard's other owner meanwhile: its end, sent
    once, must reach the log."""
    from actprobe.logs.summary import summarize

    engine = make_engine(model, log_dir=str(tmp_path))
    engine.process([chunk(k) for k in range(2)])
    engine.process([end("success")])
    engine.release_shards([proto.shard(ROBOT)])  # the shard moves away, and comes back
    engine.process([end("failure")])  # the end of the name's next episode, which ran elsewhere
    engine.close()
    (path,) = tmp_path.glob("*.mcap")
    assert summarize(path).outcomes == {"success": 1, "failure": 1} and engine.stats.duplicate_ends == 0
