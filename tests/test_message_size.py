"""No message costs more memory than the configuration allows (issue 9: memory bounded for any
input): a sidecar, its workers' router and ``python -m actprobe.sidecar.router`` read no Zenoh
message over ``protocol.max_message_bytes`` of their max_payload, nor does a thin client's own
session. Zenoh's own limit is 1 GiB a message, and a message is reassembled, queued and copied
whole before the sidecar can refuse it.

Real processes over real Zenoh on loopback; each attack is first shown to succeed with the
limit raised (through the Zenoh file that then wins, or the router's flag), so the tests can fail.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.clients.client import _batches
from actprobe.clients.session import MAX_MESSAGE_SIZE, SHARED_MEMORY, set_max_message_size, zenoh_config
from actprobe.sidecar.config import ServeConfig

from conftest import ROOT, free_endpoint, wait_until

BIG = 64 << 20  # one oversized message: 64 MiB, far over the limit and far under Zenoh's 1 GiB
SENT = 6  # of them, one after another
RAISED = 512 << 20  # the limit raised: the attack gets through


def resident_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def peak_growth_mb(pids: list[int], attack) -> dict[int, float]:
    """How far above its resident size before ``attack()`` each process went during it and the
    second after (sampled every 5 ms)."""
    before = {pid: resident_mb(pid) for pid in pids}
    peak = dict(before)
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            for pid in pids:
                peak[pid] = max(peak[pid], resident_mb(pid))
            time.sleep(0.005)

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        attack()
        time.sleep(1.0)
    finally:
        done.set()
        sampler.join()
    return {pid: peak[pid] - before[pid] for pid in pids}


def put_oversized(session: "zenoh.Session", key: str = proto.episode_key(proto.DEFAULT_PREFIX, "hostile", "e", "chunk")) -> None:
    payload = b"\x00" * BIG
    for _ in range(SENT):
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def calm_robot_is_served(endpoint: str) -> None:
    """A well-behaved robot gets its scores after the attack (the link and the sidecar went on)."""
    rng = np.random.default_rng(0)
    with ProbeClient(endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("calm", "e", task="pick up the red block")
        scores = [ep.score(rng.normal(0, 0.1, (16, 7)).astype(np.float32)) for _ in range(10)]
        ep.end("success")
    assert [s.step for s in scores] == list(range(10))


def sees_a_sidecar(session: "zenoh.Session") -> bool:
    replies = session.liveliness().get(f"{proto.DEFAULT_PREFIX}/@sidecar/*", timeout=1.0)
    return any(reply.ok is not None for reply in replies)


def open_peer(endpoint: str) -> "zenoh.Session":
    return zenoh.open(zenoh_config("peer", (), [endpoint], False))


# ---- the limit ------------------------------------------------------------------------------------

def test_the_limit_is_a_full_replay_batch_with_headroom():
    for max_payload in (4096, proto.MAX_PAYLOAD, 8 << 20):
        limit = ServeConfig(model="m", max_payload=max_payload).max_message_bytes()
        assert limit == proto.max_message_bytes(max_payload) == 2 * max_payload + proto.MAX_BATCH_BYTES
        # the biggest batch the client makes: a first chunk of max_payload, then up to MAX_BATCH_BYTES more
        payloads = [b"\x01" * max_payload] + [b"\x02" * 4000] * 200
        biggest = max(len(proto.chunk_batch(g)) for g in _batches(payloads, proto.MAX_BATCH_CHUNKS))
        assert biggest + proto.max_episode_key_len(proto.DEFAULT_PREFIX) < limit


def test_the_limit_is_set_on_a_config_that_names_none():
    config = set_max_message_size(zenoh.Config(), 3 << 20)
    assert config.get_json(MAX_MESSAGE_SIZE) == str(3 << 20)


def test_a_zenoh_file_that_sets_the_size_wins(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text("{ transport: { link: { rx: { max_message_size: %d } } } }" % RAISED)
    config = set_max_message_size(zenoh_config("peer", config_file=str(path)), 3 << 20)
    assert config.get_json(MAX_MESSAGE_SIZE) == str(RAISED)


def test_shared_memory_is_off_whatever_the_file_says(tmp_path):
    assert set_max_message_size(zenoh.Config(), 3 << 20).get_json(SHARED_MEMORY) == "false"
    path = tmp_path / "z.json5"
    path.write_text("{ transport: { shared_memory: { enabled: true } } }")
    assert set_max_message_size(zenoh_config("peer", config_file=str(path)), 3 << 20).get_json(SHARED_MEMORY) == "false"


def _big_messages_through_shared_memory(endpoint: str, key: str) -> None:
    """Three 12 MiB chunk messages from a same-machine client session with Zenoh's shared memory
    on (its default): put through its segment, a message is a small descriptor on the wire."""
    import msgpack

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        time.sleep(0.5)
        for _ in range(3):
            session.put(key, msgpack.packb({"v": 1, "step": 0, "pad": b"x" * (12 << 20)}))
            time.sleep(1.0)
    finally:
        session.close()


def test_shared_memory_carries_a_message_past_the_size_limit_of_a_session_that_allows_it():
    """Why the sidecar's sessions turn it off (the attack, on a bare session with the sidecar's
    size limit): a review's client-mode session had 2-5 MB chunks answered too_large."""
    endpoint = free_endpoint()
    conf = zenoh_config("peer", [endpoint], [], multicast_scouting=False)
    conf.insert_json5(MAX_MESSAGE_SIZE, str(proto.max_message_bytes()))
    for shared_memory, expected in (("true", 1), ("false", 0)):
        conf.insert_json5(SHARED_MEMORY, shared_memory)
        receiver = zenoh.open(conf)
        got: list = []
        try:
            sub = receiver.declare_subscriber("big/chunk", lambda s: got.append(len(s.payload.to_bytes())))
            _big_messages_through_shared_memory(endpoint, "big/chunk")
            sub.undeclare()
        finally:
            receiver.close()
        assert (len(got) >= 1) == bool(expected), (shared_memory, got)


@pytest.mark.slow
def test_a_sidecar_reads_no_big_message_put_through_shared_memory(start_sidecar_process):
    import msgpack

    _, endpoint = start_sidecar_process()
    key = f"{proto.DEFAULT_PREFIX}/{proto.shard('shm-robot')}/shm-robot/e1"
    watcher = zenoh.open(zenoh_config("peer", [], [endpoint], multicast_scouting=False))
    replies: list = []
    try:
        sub = watcher.declare_subscriber(key + "/score", lambda s: replies.append(msgpack.unpackb(s.payload.to_bytes())))
        _big_messages_through_shared_memory(endpoint, key + "/chunk")
        time.sleep(0.5)
        sub.undeclare()
    finally:
        watcher.close()
    assert replies == []  # not read: a message the sidecar reads is answered (too_large here)


# ---- a sidecar ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_an_oversized_message_costs_a_sidecar_nothing_and_its_link_goes_on(start_sidecar_process, tmp_path):
    raised = tmp_path / "raised.json5"
    raised.write_text("{ transport: { link: { rx: { max_message_size: %d } } } }" % RAISED)
    open_sc, open_ep = start_sidecar_process(None, "--zenoh-config", str(raised))
    limited_sc, limited_ep = start_sidecar_process()
    for sc, endpoint in ((open_sc, open_ep), (limited_sc, limited_ep)):
        session = open_peer(endpoint)
        try:
            time.sleep(0.5)  # the link is up and the sidecar's subscription known
            sc.growth = peak_growth_mb([sc.pid], lambda: put_oversized(session))[sc.pid]
        finally:
            session.close()
        calm_robot_is_served(endpoint)
    assert open_sc.growth > BIG / 2**20, f"the attack did not get through with the limit raised ({open_sc.growth:.0f} MB)"
    assert limited_sc.growth < 32, f"the sidecar grew {limited_sc.growth:.0f} MB on messages it cannot serve"


# ---- a router in front of a sidecar ---------------------------------------------------------------

@pytest.mark.slow
def test_a_router_reads_no_oversized_message_and_routes_on(start_sidecar_process):
    growth = {}
    for name, flags in (("raised", ["--max-message-bytes", str(RAISED)]), ("default", [])):
        router_ep = free_endpoint()
        router = subprocess.Popen([sys.executable, "-m", "actprobe.sidecar.router", "--listen", router_ep, *flags],
                                  cwd=ROOT, stdout=subprocess.DEVNULL)
        try:
            sc, _ = start_sidecar_process(None, "--connect", router_ep)
            session = zenoh.open(zenoh_config("client", None, [router_ep], False))
            try:
                assert wait_until(lambda: sees_a_sidecar(session), 10)
                time.sleep(0.5)  # the sidecar's subscription known to the router
                growth[name] = peak_growth_mb([router.pid, sc.pid], lambda: put_oversized(session))
            finally:
                session.close()
            calm_robot_is_served(router_ep)
        finally:
            router.terminate()
            router.wait(10)
    raised, default = growth["raised"], growth["default"]
    assert max(raised.values()) > BIG / 2**20, f"the attack did not get through the raised router: {raised}"
    assert max(default.values()) < 32, f"the router or the sidecar behind it grew (MB by pid): {default}"


# ---- a thin client --------------------------------------------------------------------------------

HOSTILE = """
import sys, time, zenoh
from actprobe.clients.session import zenoh_config
session = zenoh.open(zenoh_config("client", None, [sys.argv[1]], False))
time.sleep(0.5)
payload = bytes(%d)
for _ in range(%d):
    session.put(sys.argv[2], payload, congestion_control=zenoh.CongestionControl.BLOCK)
session.close()
""" % (BIG, SENT)


@pytest.mark.slow
def test_a_client_reads_no_oversized_message_put_on_its_reply_key(tmp_path):
    """Through a router that passes them (its limit raised), messages put on a robot's score key
    reach its client's session: with the client's limit raised they are read whole in the robot's
    process, with its own limit not at all."""
    raised = tmp_path / "raised.json5"
    raised.write_text("{ transport: { link: { rx: { max_message_size: %d } } } }" % RAISED)
    router_ep = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "actprobe.sidecar.router", "--listen", router_ep,
                               "--max-message-bytes", str(RAISED)], cwd=ROOT, stdout=subprocess.DEVNULL)
    growth, oversized = {}, {}
    try:
        for name, zfile in (("raised", str(raised)), ("default", None)):
            with ProbeClient(router_ep, zenoh_config_file=zfile, reply_timeout=10) as client:
                ep = client.episode(f"robot-{name}", "e", task="pick up the red block")
                key = proto.episode_key(proto.DEFAULT_PREFIX, ep.robot, ep.episode, "score")

                def attack() -> None:
                    subprocess.run([sys.executable, "-c", HOSTILE, router_ep, key], cwd=ROOT, check=True, timeout=60)

                growth[name] = peak_growth_mb([os.getpid()], attack)[os.getpid()]
                if name == "raised":  # each read whole, then refused by its size
                    wait_until(lambda: client.dropped["oversized"] >= SENT, 10)
                oversized[name] = client.dropped["oversized"]
    finally:
        router.terminate()
        router.wait(10)
    assert growth["raised"] > BIG / 2**20, f"the messages did not reach the client with its limit raised: {growth}"
    assert growth["default"] < 32, f"the client's process grew on messages it cannot use: {growth}"
    assert oversized == {"raised": SENT, "default": 0}, oversized  # with its own limit none was even read


# ---- an operator's command ------------------------------------------------------------------------

HOSTILE_STATUS = """
import sys, time, zenoh
from actprobe.clients.session import zenoh_config

def answer(query):  # every status query gets %d replies of %d bytes
    for _ in range(%d):
        query.reply(query.key_expr, bytes(%d))

session = zenoh.open(zenoh_config("client", None, [sys.argv[1]], False))
queryable = session.declare_queryable("actprobe/@sidecar/hostile/status", answer)
print("ready", flush=True)
sys.stdin.read()
session.close()
""" % (SENT, BIG, SENT, BIG)


@pytest.mark.slow
def test_actprobe_status_reads_no_oversized_status_reply_and_shows_the_sidecar(start_sidecar_process, tmp_path, capsys):
    """A peer that answers status queries with 64 MiB replies (through a router that passes them):
    with the command's limit raised they are read whole in the operator's process, with its own
    limit not at all, and the real sidecar is listed either way."""
    from actprobe.cli import main

    raised = tmp_path / "raised.json5"
    raised.write_text("{ transport: { link: { rx: { max_message_size: %d } } } }" % RAISED)
    router_ep = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "actprobe.sidecar.router", "--listen", router_ep,
                               "--max-message-bytes", str(RAISED)], cwd=ROOT, stdout=subprocess.DEVNULL)
    hostile = None
    try:
        sc, _ = start_sidecar_process(None, "--connect", router_ep)
        hostile = subprocess.Popen([sys.executable, "-c", HOSTILE_STATUS, router_ep], cwd=ROOT, text=True,
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert hostile.stdout.readline().strip() == "ready"
        time.sleep(0.5)  # the queryable known to the router
        growth, shown = {}, {}
        for name, flags in (("raised", ["--zenoh-config", str(raised)]), ("default", [])):
            capsys.readouterr()
            growth[name] = peak_growth_mb([os.getpid()], lambda: main(["status", "--connect", router_ep, *flags]))[os.getpid()]
            shown[name] = capsys.readouterr().out
    finally:
        if hostile is not None:
            hostile.stdin.close()
            hostile.wait(10)
        router.terminate()
        router.wait(10)
    # half a reply's size says it reached the process (the protected case grows by ~0 MB): the
    # resident size is sampled every 5 ms, and a loaded CI run's peak caught 62.2 of its 64 MiB
    assert growth["raised"] > BIG / 2**21, f"the replies did not reach the command with its limit raised: {growth}"
    assert growth["default"] < 32, f"the operator's process grew on replies it cannot use: {growth}"
    for name, out in shown.items():
        assert f"sidecar {sc.sidecar_id}" in out, (name, out)


# ---- a flood of messages just under the limit ------------------------------------------------------

NEAR_LIMIT = 2_300_000  # bytes of junk: under max_message_bytes (2.25 MiB = 2,359,296), over max_payload


def flood_near_the_limit(endpoint: str, seconds: float, sessions: int = 2) -> None:
    """``sessions`` peers, each a robot name, putting chunk messages of NEAR_LIMIT bytes as fast
    as they can for ``seconds``."""
    from actprobe.clients.msgpack_numpy import packb

    payload = packb({"v": 1, "step": 1, "stride": 1, "actions": [[0.0]], "junk": b"\x00" * NEAR_LIMIT})
    peers = [open_peer(endpoint) for _ in range(sessions)]

    def put_all(session, i: int) -> None:
        key, end = proto.episode_key(proto.DEFAULT_PREFIX, f"big{i}", "e", "chunk"), time.monotonic() + seconds
        while time.monotonic() < end:
            session.put(key, payload)

    threads = [threading.Thread(target=put_all, args=(s, i)) for i, s in enumerate(peers)]
    time.sleep(0.5)  # the links are up
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        for s in peers:
            s.close()


@pytest.mark.slow
def test_a_flood_of_messages_just_under_the_limit_holds_a_turns_worth_not_hundreds(start_sidecar_process):
    """A serving turn's messages are copied before the per-robot bounds apply: a turn of
    max_batch (512) of them held 512 x 2.3 MB. This test before the turn's byte bound: +2.76 GB
    (with it: +182 MB)."""
    sc, endpoint = start_sidecar_process()
    growth = peak_growth_mb([sc.pid], lambda: flood_near_the_limit(endpoint, 6.0))[sc.pid]
    calm_robot_is_served(endpoint)
    assert growth < 512, f"the sidecar grew {growth:.0f} MB under the flood"
