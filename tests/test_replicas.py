"""Replicas (DESIGN §10, issue 9): automatic shard ownership, failover, a joining replica, a
router restart, ``serve --workers``. Real ``actprobe serve`` processes, real Zenoh on loopback
(multicast scouting off, explicit endpoints), clients in their own processes where it matters
(``actprobe.bench.fleet_load``), scores compared with an undisturbed transport-free run."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import zenoh

from actprobe.bench import fleet_load
from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.bench.failover import analyse, replica_shards, undisturbed_scores, wait_split
from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.clients.session import zenoh_config
from actprobe.models.artifact import load_serving_probe
from actprobe.sidecar.launcher import SidecarProcess, SidecarStartError, free_endpoint
from actprobe.sidecar.shards import ALL_SHARDS, owned_shards
from actprobe.sidecar.status import format_status

from conftest import ROOT, wait_until



@pytest.fixture
def replicas(tiny_model):
    """Start replica processes: ``start(id, connect=[...])``; all killed at teardown."""
    started: list[SidecarProcess] = []

    def start(sidecar_id: str, *extra: str) -> SidecarProcess:
        sc = SidecarProcess(tiny_model, sidecar_id=sidecar_id, extra=extra, cwd=ROOT)
        started.append(sc)
        return sc.start()

    yield start
    for sc in started:
        sc.kill()
        sc.cleanup()


def run_loads(endpoints: list[str], groups: list[range], steps: int, period: float, during=None) -> list[dict]:
    """Fleet loads in their own processes (one per robot group); ``during()`` runs meanwhile."""
    with tempfile.TemporaryDirectory() as d:
        procs = [fleet_load.start(endpoints, g, steps, period, f"{d}/{j}.json", cwd=ROOT) for j, g in enumerate(groups)]
        extra = during() if during is not None else None
        for p in procs:
            assert p.wait(120) == 0
        results = [json.loads(Path(f"{d}/{j}.json").read_text()) for j in range(len(groups))]
    return results, extra


# ---- ownership ------------------------------------------------------------------------------------

def test_three_replicas_own_disjoint_shard_sets_covering_all_256(replicas):
    a = replicas("rep-a")
    replicas("rep-b", "--connect", a.endpoint)
    replicas("rep-c", "--connect", a.endpoint)
    ids = ["rep-a", "rep-b", "rep-c"]
    shards = wait_split(a.endpoint, ids)
    for rid, owned in shards.items():
        assert owned == sorted(owned)
        assert owned == owned_shards(rid, ids)  # every replica computes the same function
    assert sorted(s for owned in shards.values() for s in owned) == list(ALL_SHARDS)


def test_a_lone_replica_lists_every_shard_not_all(inproc_sidecar):
    sc, _ = inproc_sidecar(sidecar_id="alone")
    assert sc.status_document()["shards"] == list(ALL_SHARDS)


def test_a_pinned_replica_serves_its_pins_and_the_others_leave_it_out(inproc_sidecar):
    auto, endpoint = inproc_sidecar(sidecar_id="auto")
    pinned, _ = inproc_sidecar(sidecar_id="pinned", connect=[endpoint], shards=["07", "03"])
    time.sleep(0.5)  # the auto replica sees the pinned one's tokens
    assert pinned.status_document()["shards"] == ["03", "07"]
    assert auto.status_document()["shards"] == list(ALL_SHARDS)


def test_replicas_serve_chunks_of_their_own_shards_only(replicas):
    a = replicas("own-a")
    replicas("own-b", "--connect", a.endpoint)
    shards = wait_split(a.endpoint, ["own-a", "own-b"])
    results, _ = run_loads([a.endpoint], [range(0, 12)], steps=5, period=0.0)
    (res,) = results
    assert res["answered"] == res["sent"] and not res["errors"]
    for robot, rows in res["scores"].items():
        owner = next(rid for rid, owned in shards.items() if proto.shard(robot) in owned)
        assert {row[4] for row in rows} == {owner}


# ---- settings that must agree ---------------------------------------------------------------------

def _differ(sc) -> dict:
    return sc.status_document()["replica_settings_differ"]


def test_a_replica_at_another_alpha_is_listed_by_the_others_with_what_differs(inproc_sidecar, caplog):
    """A moved episode is scored the same only by a replica serving the same settings: one at
    another alpha is listed (and warned about), both ways, while it lives."""
    caplog.set_level("WARNING", logger="actprobe.sidecar")
    a, endpoint = inproc_sidecar(sidecar_id="set-a", http="127.0.0.1:0")
    b, _ = inproc_sidecar(sidecar_id="set-b", connect=[endpoint], alpha=0.02)
    assert wait_until(lambda: "set-b" in _differ(a) and "set-a" in _differ(b), 10)
    assert set(_differ(a)["set-b"]) == {"alpha", "tau"}
    assert _differ(a)["set-b"]["alpha"] == {"here": 0.15, "there": 0.02}
    assert _differ(b)["set-a"]["alpha"] == {"here": 0.02, "there": 0.15}
    assert any("set-b" in r.getMessage() and "other settings" in r.getMessage() for r in caplog.records)
    assert "REPLICAS WITH OTHER SETTINGS: set-b (alpha, tau)" in format_status(a.status_document())
    host, port = a.http_address
    metrics = urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=10).read().decode()
    assert "actprobe_replicas_with_other_settings 1.0" in metrics.splitlines()


def test_a_replica_with_the_same_model_and_settings_is_not_listed(inproc_sidecar):
    a, endpoint = inproc_sidecar(sidecar_id="same-a")
    inproc_sidecar(sidecar_id="same-c", connect=[endpoint])
    inproc_sidecar(sidecar_id="same-b", connect=[endpoint], alpha=0.02)
    assert wait_until(lambda: "same-b" in _differ(a) and "same-c" in a._peers.compared(), 10)
    assert "same-c" not in _differ(a)


def test_a_replica_serving_other_model_files_is_listed_by_their_digest(inproc_sidecar, tiny_model, tmp_path):
    other = tmp_path / "retrained"
    shutil.copytree(tiny_model, other)
    meta = json.loads((other / "model.json").read_text())
    meta["version"] = "retrained"
    (other / "model.json").write_text(json.dumps(meta))
    a, endpoint = inproc_sidecar(sidecar_id="dig-a")
    inproc_sidecar(sidecar_id="dig-b", connect=[endpoint], model=str(other))
    assert wait_until(lambda: "dig-b" in _differ(a), 10)
    assert set(_differ(a)["dig-b"]) == {"model_digest"}
    assert a.status_document()["settings"]["model_digest"] == load_serving_probe(tiny_model)[0].digest != ""


def test_a_replica_serving_a_reformatted_copy_of_the_model_is_not_listed(inproc_sidecar, tiny_model, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_model, copy)
    (copy / "model.json").write_text(json.dumps(json.loads((copy / "model.json").read_text()), indent=1))
    a, endpoint = inproc_sidecar(sidecar_id="fmt-a")
    inproc_sidecar(sidecar_id="fmt-b", connect=[endpoint], model=str(copy))
    assert wait_until(lambda: "fmt-b" in a._peers.compared(), 10)
    assert "fmt-b" not in _differ(a)


def test_a_fake_replicas_huge_or_odd_status_answer_is_not_kept(inproc_sidecar):
    """Any peer can declare a replica token and answer its status: a 500 MB answer had been kept
    and written into every status answer of the replica that asked (2.3 s of its serving thread
    each); a deeply nested value raised RecursionError in the Zenoh callback."""
    from actprobe.sidecar.peer_settings import NOT_A_SETTING

    a, endpoint = inproc_sidecar(sidecar_id="real-a")
    fake = zenoh.open(zenoh_config("peer", [], [endpoint], False))
    answers = {
        "fake-big": json.dumps({"id": "fake-big", "settings": {"alpha": "x" * 300_000}}),
        "fake-odd": json.dumps({"id": "fake-odd", "settings": {**a.status_document()["settings"],
                                                                "alpha": "[" * 50 + "]" * 50, "tau": [[1] * 1000]}}),
    }
    decls = []
    try:
        for rid, text in answers.items():
            decls.append(fake.declare_queryable(proto.status_key("actprobe", rid),
                                                lambda q, text=text: q.reply(q.key_expr, text)))
            decls.append(fake.liveliness().declare_token(proto.sidecar_token_key("actprobe", rid)))
        assert wait_until(lambda: "fake-odd" in _differ(a), 10)
        assert _differ(a)["fake-odd"]["tau"]["there"] == NOT_A_SETTING
        assert "fake-big" not in a._peers.compared() and "fake-big" not in _differ(a)
        assert len(json.dumps(a.status_document())) < 20_000
    finally:
        for d in decls:
            d.undeclare()
        fake.close()


def test_a_listed_replica_that_stops_is_no_longer_listed(inproc_sidecar):
    a, endpoint = inproc_sidecar(sidecar_id="gone-a")
    b, _ = inproc_sidecar(sidecar_id="gone-b", connect=[endpoint], alpha=0.02)
    assert wait_until(lambda: "gone-b" in _differ(a), 10)
    b.stop()
    b.close()
    assert wait_until(lambda: _differ(a) == {}, 15)


# ---- failover -------------------------------------------------------------------------------------

def test_a_frozen_replicas_shards_are_served_by_the_other_within_the_failover_target(inproc_sidecar, replicas):
    """A SIGSTOPped replica (or a hung or vanished machine) keeps its TCP links open: only the
    transport lease ends them. With Zenoh's default (10 s) the other replica took its shards
    after 10.0 s; the sidecar announces a 1.5 s lease (``--lease``)."""
    a, endpoint = inproc_sidecar(sidecar_id="thaw-a")
    b = replicas("thaw-b", "--connect", endpoint)
    assert wait_until(lambda: len(a.status_document()["shards"]) < len(ALL_SHARDS), 10)
    os.kill(b.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        assert wait_until(lambda: a.status_document()["shards"] == list(ALL_SHARDS), 15)
        took = time.monotonic() - t0
    finally:
        os.kill(b.pid, signal.SIGCONT)
    assert took <= 2.5, f"the frozen replica's shards were served again after {took:.2f} s"


def test_a_chunk_sent_as_its_replica_froze_is_scored_by_the_other_within_the_failover_target(inproc_sidecar, replicas):
    """Resent at its backoff only (0.2, 0.6, 1.4, 2.4 s by default), a copy sent just before the
    frozen replica's 1.5 s lease ran out was lost, and the survivor first saw the chunk at the next
    one (a review's runs: 2.5-2.6 s). The client sends its pending chunks again as soon as a
    replica's token goes. Here with a 1 s backoff (copies at 1, 3, 7 s) the test shows it whatever
    the lease's timing: on the backoff alone, the chunk would be scored after 3 s."""
    a, endpoint = inproc_sidecar(sidecar_id="cold-a")
    b = replicas("cold-b", "--connect", endpoint)
    assert wait_until(lambda: len(a.status_document()["shards"]) < len(ALL_SHARDS), 10)
    owned_by_b = set(ALL_SHARDS) - set(a.status_document()["shards"])
    robot = next(r for r in (f"arm-{i}" for i in range(1000)) if proto.shard(r) in owned_by_b)
    chunks = random_walk_episode(np.random.default_rng(0), 3)
    with ProbeClient(endpoint, reply_timeout=10, retry_interval=1.0, retry_max_interval=10.0) as client:
        assert client.wait_for_sidecar(10) and wait_until(lambda: len(client._visible_appearances()) == 2, 10)
        ep = client.episode(robot, "e0", task=TASKS["task_0"], stride=8)
        assert ep.score(chunks[0], timeout=10).sidecar == "cold-b"
        os.kill(b.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        try:
            score = ep.score(chunks[1], timeout=10)
            took = time.monotonic() - t0
        finally:
            os.kill(b.pid, signal.SIGCONT)
    # the lease (1.5 s), 0.1 s, the survivor's replay; the backoff alone made it 3.2 s in 3 of 3 runs
    assert score.sidecar == "cold-a" and took <= 2.5, f"scored by {score.sidecar} after {took:.2f} s"


@pytest.mark.slow
def test_sigkill_of_a_replica_under_load_moves_its_shards_and_every_score_stays_exact(replicas, tiny_model):
    a = replicas("kill-a")
    b = replicas("kill-b", "--connect", a.endpoint)
    wait_split(a.endpoint, ["kill-a", "kill-b"])
    groups, steps = [range(0, 8), range(8, 16)], 80
    reference, tau = undisturbed_scores(str(tiny_model), fleet_load.fleet_episodes(range(16), steps))

    def kill_b():
        time.sleep(1.2)
        t = time.time()
        b.kill()
        return t

    results, kill_time = run_loads([a.endpoint, b.endpoint], groups, steps, 0.04, during=kill_b)
    res = analyse(results, reference, tau, kill_time, "kill-b")
    assert res["moved_episodes"] > 0
    assert res["answered"] == res["sent"] and res["errors"] == 0, res["first_errors"]
    assert res["failover_s"] <= 2.0
    assert res["max_abs_dp"] <= 1e-6
    assert res["duplicate_alerts"] == 0 and res["alert_mismatch"] == 0
    assert replica_shards(a.endpoint, ["kill-a"])["kill-a"] == list(ALL_SHARDS)


@pytest.mark.slow
def test_after_a_sigkill_with_long_histories_each_moved_episode_is_replayed_once(replicas, tiny_model):
    """The survivor rebuilds every moved episode from the client's history at once, which takes
    it longer than a replay's wait: a replay it is still taking in is not sent again, and none of
    its chunks is dropped (before: 74 replays for 44 moved episodes of 600 steps, and the last
    served again after 3.7-4.0 s)."""
    a = replicas("long-a")
    b = replicas("long-b", "--connect", a.endpoint)
    wait_split(a.endpoint, ["long-a", "long-b"])
    groups, steps = [range(0, 30), range(30, 60)], 700

    def kill_b():
        time.sleep(6.0)  # about 550 steps into every episode
        t = time.time()
        b.kill()
        return t

    results, kill_time = run_loads([a.endpoint, b.endpoint], groups, steps, 0.01, during=kill_b)
    res = analyse(results, {f"robot-{i:03d}": [(0.0, 0.0)] * steps for i in range(60)}, 1.0, kill_time, "long-b")
    assert res["moved_episodes"] > 0 and res["answered"] == res["sent"] and res["errors"] == 0
    assert res["resyncs"] == res["moved_episodes"], res


@pytest.mark.slow
def test_a_replica_joining_under_load_takes_shards_and_every_score_stays_exact(replicas, tiny_model):
    a = replicas("join-a")
    groups, steps = [range(0, 8), range(8, 16)], 150
    reference, tau = undisturbed_scores(str(tiny_model), fleet_load.fleet_episodes(range(16), steps))

    def join_b():
        time.sleep(0.5)
        replicas("join-b", "--connect", a.endpoint)
        return wait_split(a.endpoint, ["join-a", "join-b"])

    results, shards = run_loads([a.endpoint], groups, steps, 0.05, during=join_b)
    res = analyse(results, reference, tau, None, None)
    assert res["answered"] == res["sent"] and res["errors"] == 0, res["first_errors"]
    assert res["max_abs_dp"] <= 1e-6
    assert res["duplicate_alerts"] == 0 and res["alert_mismatch"] == 0
    served_by_b = {robot for r in results for robot, rows in r["scores"].items() if rows[-1][4] == "join-b"}
    assert served_by_b and all(proto.shard(robot) in shards["join-b"] for robot in served_by_b)


@pytest.mark.slow
def test_serve_workers_is_one_endpoint_and_restarts_a_killed_worker(tiny_model):
    endpoint = free_endpoint()
    parent = _serve_two_workers(tiny_model, endpoint)
    try:
        shards = wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        res = fleet_load.run([endpoint], range(0, 10), steps=4, period=0.0)
        assert res["answered"] == res["sent"] and not res["errors"]
        assert {row[4] for rows in res["scores"].values() for row in rows} == {"wk", "wk-1"}
        pid = _worker_pid(parent.pid, "wk-1")
        os.kill(pid, signal.SIGKILL)
        assert wait_until(lambda: replica_shards(endpoint, ["wk"]).get("wk") == list(ALL_SHARDS), 5)
        assert wait_split(endpoint, ["wk", "wk-1"], timeout=90) == shards  # restarted, same id, same share
    finally:
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(60) == 0


@pytest.mark.slow
def test_a_worker_killed_while_it_starts_is_restarted_and_the_supervisor_serves_on(tiny_model):
    """A signal during a worker's start (SIGKILL, the OOM killer) is no setting that cannot work:
    the worker is started again, as after any later death. Before, the supervisor took it for a
    worker that cannot start at all and exited 2, stopping the other (3 of 6 fault runs)."""
    endpoint = free_endpoint()
    parent = _serve_two_workers(tiny_model, endpoint)
    try:
        assert wait_until(lambda: _starting_worker_pid(parent.pid, "wk-1") is not None, 30, 0.005)
        os.kill(_starting_worker_pid(parent.pid, "wk-1"), signal.SIGKILL)  # still importing: long before it is ready
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        assert parent.poll() is None
    finally:
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(60) == 0


@pytest.mark.slow
def test_a_supervisor_stopped_while_a_worker_waits_to_restart_exits_0(tiny_model):
    """The worker's death was reported when it happened; a SIGTERM then is a clean stop. Before,
    the dead worker's -9 made the supervisor exit 1 (3 of 3 fault runs)."""
    endpoint = free_endpoint()
    parent = _serve_two_workers(tiny_model, endpoint)
    try:
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        os.kill(_worker_pid(parent.pid, "wk-1"), signal.SIGKILL)
        time.sleep(0.3)  # seen dead (the supervisor looks every 0.2 s), its restart 0.5 s away
    finally:
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(60) == 0


@pytest.mark.slow
def test_a_worker_that_keeps_dying_is_restarted_after_doubling_delays(tiny_model):
    endpoint = free_endpoint()
    parent = _serve_two_workers(tiny_model, endpoint)
    try:
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        gaps = []
        for _ in range(3):
            pid = _worker_pid(parent.pid, "wk-1")
            os.kill(pid, signal.SIGKILL)
            killed = time.monotonic()
            assert wait_until(lambda: _worker_pid(parent.pid, "wk-1", missing_ok=True) not in (None, pid), 30, 0.01)
            gaps.append(time.monotonic() - killed)
            wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        assert gaps[0] >= 0.5 and gaps[1] >= 1.0 and gaps[2] >= 2.0, gaps
    finally:
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(60) == 0


@pytest.mark.slow
def test_a_worker_that_cannot_be_restarted_is_retried_after_doubling_delays_and_comes_back(tiny_model, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(tiny_model, model)
    endpoint = free_endpoint()
    stderr = tmp_path / "stderr.txt"
    with open(stderr, "w") as err:
        parent = _serve_two_workers(model, endpoint, stderr=err)
    try:
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        model.rename(tmp_path / "model-away")  # the model's volume is gone: a new worker cannot load it
        os.kill(_worker_pid(parent.pid, "wk-1"), signal.SIGKILL)
        waits = lambda: [float(w) for w in re.findall(r"cannot restart worker wk-1 \(retrying in ([0-9.]+) s\)",  # noqa: E731
                                                      stderr.read_text())]
        assert wait_until(lambda: len(waits()) >= 3, 60), stderr.read_text()[-2000:]
        assert waits()[:3] == [1.0, 2.0, 4.0]  # after the first 0.5 s: each failure doubles the wait
        assert wait_until(lambda: replica_shards(endpoint, ["wk"]).get("wk") == list(ALL_SHARDS), 10)  # wk serves all
        (tmp_path / "model-away").rename(model)
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)  # back at its next attempt
    finally:
        parent.send_signal(signal.SIGTERM)
        parent.wait(60)


def _serve_two_workers(model, endpoint: str, **popen) -> subprocess.Popen:
    """``actprobe serve --workers 2 --id wk`` on ``endpoint``: workers wk and wk-1."""
    return subprocess.Popen([sys.executable, "-m", "actprobe.cli", "serve", "--workers", "2", "--model", str(model),
                             "--listen", endpoint, "--id", "wk"], cwd=ROOT, stdout=subprocess.DEVNULL, **popen)


def _children(parent: int) -> list[str]:
    """The child pids of every thread of ``parent``: a worker is the child of the supervisor
    thread that started it (a starting thread's, until that thread ends and the kernel hands its
    children to another; a CI run looked while it had not)."""
    out: list[str] = []
    for task in Path(f"/proc/{parent}/task").iterdir():
        try:
            out += (task / "children").read_text().split()
        except (FileNotFoundError, ProcessLookupError):  # the thread has just ended
            continue
    return out


def _worker_pid(parent: int, worker_id: str, missing_ok: bool = False) -> int | None:
    for child in _children(parent):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_text()
        except (FileNotFoundError, ProcessLookupError):  # it has just exited (its /proc entry goes, or
            continue                                      # reading it fails with ESRCH: a CI run saw both)
        if f"\0{worker_id}\0" in cmdline:
            return int(child)
    if missing_ok:
        return None
    raise AssertionError(f"no worker {worker_id} under {parent}")


def _starting_worker_pid(parent: int, worker_id: str) -> int | None:
    """A worker of ``parent`` by its id, found by its parent pid in every process's stat (a
    worker still being started, looked for in a tight loop)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if ppid == parent and f"\0{worker_id}\0" in (stat.parent / "cmdline").read_text():
                return int(stat.parent.name)
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
    return None


# ---- router faults --------------------------------------------------------------------------------

def _listening(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=0.2).close()
        return True
    except OSError:
        return False


@pytest.mark.slow
def test_a_router_killed_and_restarted_mid_stream_loses_no_chunk(replicas):
    """Every session on its defaults: the chunks in flight when the router dies are answered
    well under a second after it listens again (the sessions' connect retry, then the client's
    resend), not after reply_timeout. On Zenoh's own retry schedule (1 s, doubling) a router down
    for 1.2 s was reached again 1.6 s after it was back (3 of 3 runs); now 0.45 s."""
    router_ep = free_endpoint()
    router_cmd = [sys.executable, "-m", "actprobe.sidecar.router", "--listen", router_ep]
    router = subprocess.Popen(router_cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        replicas("behind-router", "--connect", router_ep)
        session = zenoh.open(zenoh_config("client", None, [router_ep], False, None))  # all through the router
        client = ProbeClient(session=session, reply_timeout=10.0)
        try:
            assert client.wait_for_sidecar(10)
            rng = np.random.default_rng(3)
            eps = [client.episode(f"rr-{i}", "e", task="pick up the red block", stride=8) for i in range(4)]
            answered, back = 0, None
            for k in range(60):
                futs = [ep.send(rng.normal(0, 0.1, (16, 7)).astype(np.float32)) for ep in eps]
                if k == 20:  # chunks are in flight now
                    router.kill()
                    router.wait()
                    time.sleep(1.2)  # a restart by a supervisor: Zenoh's own retries are 1 s apart by then
                    router = subprocess.Popen(router_cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
                    assert wait_until(lambda: _listening(router_ep), 10, interval=0.005)
                    back = time.monotonic()
                for fut in futs:
                    fut.result(10.0)
                    answered += 1
                if k == 20:
                    after_back = time.monotonic() - back
            assert answered == 240
            assert after_back < 1.0, f"the chunks in flight were answered {after_back:.2f} s after the router was back"
            assert sum(ep.resends for ep in eps) > 0
        finally:
            client.close()
            session.close()
    finally:
        router.kill()
        router.wait()


def _pid_gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state == "Z"  # exited, not yet reaped by its (new) parent


@pytest.mark.slow
def test_workers_stop_when_their_supervisor_is_killed(tiny_model):
    """A SIGKILLed supervisor cannot forward a signal: its workers see EOF on the stdin it held
    and stop. Orphaned, they had served on, and a restarted supervisor's new workers of the
    same ids then made two replicas of each (every chunk scored twice, episodes logged twice)."""
    endpoint = free_endpoint()
    parent = _serve_two_workers(tiny_model, endpoint)
    try:
        wait_split(endpoint, ["wk", "wk-1"], timeout=90)
        workers = [_worker_pid(parent.pid, wid) for wid in ("wk", "wk-1")]
        parent.kill()
        parent.wait(10)
        assert wait_until(lambda: all(_pid_gone(pid) for pid in workers), 30), "a worker outlived its supervisor"
    finally:
        for pid in workers:
            if not _pid_gone(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_sidecar_does_not_start_with_the_id_of_a_live_one(tiny_model):
    """Two replicas of one id each count themselves alone and serve all 256 shards: the second
    is refused, with the reason, and the first serves on."""
    first = SidecarProcess(tiny_model, sidecar_id="twin").start(60)
    try:
        twin = SidecarProcess(tiny_model, sidecar_id="twin", extra=["--connect", first.endpoint])
        with pytest.raises(SidecarStartError, match="exited with code 2"):
            twin.start(60)  # the first one's status answer is not the twin's readiness
        assert "already in use" in twin.stderr_text()
        assert replica_shards(first.endpoint, ["twin"]).get("twin") == list(ALL_SHARDS)
    finally:
        first.stop()
        twin.cleanup()
