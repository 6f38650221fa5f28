"""Who may speak (DESIGN §11, docs/security.md), over real TLS on loopback.

Two fleets of the same software: ``open`` is a sidecar in router mode on plain TCP (the
multi-machine setup without the secure config), where the attacker is any Zenoh client on the
network; ``secure`` is what ``actprobe secure init`` writes (certificates made here): a router
(a Python session in router mode) with TLS, mutual TLS, user/password and the access control list,
the sidecar and the robots its clients. In both the attacker is robot ``arm-2`` (in the secure
fleet with its own valid credentials) attacking robot ``arm-1``. Each attack is shown to succeed
in the open fleet (so these tests can fail) and to be blocked in the secure one.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient, ProbeTimeout
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import packb

from conftest import free_endpoint, wait_until

pytest.importorskip("cryptography")

P = proto.DEFAULT_PREFIX
VICTIM, ATTACKER = "arm-1", "arm-2"
ALPHA = 0.02  # the tiny model's highest tau: the chunks below never alert by themselves
CHUNKS = random_walk_episode(np.random.default_rng(0), 8)
FORGED_CHUNK = random_walk_episode(np.random.default_rng(99), 1)[0]


def json5(path: Path) -> dict:
    """A generated config: ``//`` comment lines, then JSON."""
    return json.loads("".join(line for line in path.read_text().splitlines(True) if not line.startswith("//")))


class Fleet:
    """One running fleet: its sidecar, and ProbeClients for its robots."""

    def __init__(self, name: str, sidecar, robot_config, attacker_config) -> None:
        self.name, self.sidecar, self._robot_config, self._attacker_config = name, sidecar, robot_config, attacker_config
        self.secure = name == "secure"
        self._n = 0
        with self.robot(VICTIM) as ref:  # the victim's scores when nobody interferes
            ep = ref.episode(VICTIM, "reference", task=TASKS["task_0"], stride=8)
            self.reference = [ep.score(c, timeout=10).p for c in CHUNKS]
            ep.end("success")

    def robot(self, name: str) -> ProbeClient:
        client = ProbeClient(**self._robot_config(name), reply_timeout=10)
        assert client.wait_for_sidecar(10)
        return client

    def attacker(self) -> ProbeClient:
        """Robot arm-2's process (in the open fleet a Zenoh client, as any program can be)."""
        client = ProbeClient(**self._attacker_config(), reply_timeout=10)
        assert client.wait_for_sidecar(10)
        return client

    def episode_id(self, what: str) -> str:
        self._n += 1
        return f"{what}-{self.name}-{self._n}"

    def is_open(self, robot: str, episode: str) -> bool:
        return self.sidecar.run_on_serving_thread(lambda: self.sidecar.table.get(robot, episode) is not None)


def start_sidecar(model, **settings):
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.server import Sidecar

    sc = Sidecar(ServeConfig(model=str(model), alpha=ALPHA, **settings)).start()
    thread = sc.run_in_thread()

    def close() -> None:
        sc.stop()
        thread.join(5)
        sc.close()

    return sc, close


@pytest.fixture(scope="module")
def fleet_files(tmp_path_factory) -> Path:
    from actprobe.deploy.secure import Fleet as FleetSpec, init

    out = tmp_path_factory.mktemp("fleet")
    port = int(free_endpoint().rsplit(":", 1)[1])
    spec = FleetSpec(robots=[VICTIM, ATTACKER], sidecars=["sidecar-1", "sidecar-2"], operators=["ops"],
                     router={"hosts": ["127.0.0.1"], "port": port, "listen": "127.0.0.1"})
    init(spec, out)
    return out


@pytest.fixture(scope="module")
def open_fleet(tiny_model):
    endpoint = free_endpoint()
    sc, close = start_sidecar(tiny_model, listen=[endpoint], router=True)
    fleet = Fleet("open", sc, lambda name: {"connect": endpoint}, lambda: {"connect": endpoint, "mode": "client"})
    yield fleet
    close()


@pytest.fixture(scope="module")
def secure_fleet(tiny_model, fleet_files):
    router = zenoh.open(zenoh.Config.from_file(str(fleet_files / "router" / "zenoh.json5")))
    sc, close = start_sidecar(tiny_model, zenoh_config=str(fleet_files / "sidecars" / "sidecar-1" / "zenoh.json5"))

    def robot_config(name):
        return {"zenoh_config_file": str(fleet_files / "robots" / name / "zenoh.json5")}

    fleet = Fleet("secure", sc, robot_config, lambda: robot_config(ATTACKER))
    yield fleet
    close()
    router.close()


@pytest.fixture(scope="module", params=["open", "secure"])
def fleet(request) -> Fleet:
    return request.getfixturevalue(f"{request.param}_fleet")


def barrier(attacker: ProbeClient, ep) -> None:
    """The attacker's own chunk, scored: the sidecar has handled what the attacker put before it
    (same session, same link, in order), whatever the router let through."""
    ep.score(random_walk_episode(np.random.default_rng(ep.step + 7), 1)[0], timeout=10)


# ---- the attacks of issue 10 ------------------------------------------------------------------------

def test_a_forged_alert_fires_on_alert_only_without_the_secure_config(fleet):
    fired = threading.Event()
    eid = fleet.episode_id("alert")
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8, on_alert=lambda alert: fired.set())
        assert not ep.score(CHUNKS[0]).alert
        step, t_ns = 0, ep._history[0][2]  # the attacker knows the step and t_ns (see the sniffing test)
        forged = proto.alert_message(VICTIM, eid, step, 0.99, 0.99, 0.5, "stop", t_ns, "forger")
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "alert"), packb(forged))
        assert fired.wait(1.0 if fleet.secure else 5.0) is (not fleet.secure)


def test_another_robots_chunks_can_be_read_only_without_the_secure_config(fleet):
    eid = fleet.episode_id("sniff")
    seen = []
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        sub = attacker.session.declare_subscriber(proto.episode_key(P, VICTIM, eid, "chunk"),
                                                  lambda sample: seen.append(sample.payload.to_bytes()))
        time.sleep(0.3)  # the subscription reaches the router
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        ep.score(CHUNKS[0])
        if fleet.secure:
            time.sleep(0.5)
            assert seen == []
        else:
            assert wait_until(lambda: seen, 5)
            assert msgpack.unpackb(seen[0], raw=False)["t_ns"] == ep._history[0][2]
        sub.undeclare()


def test_a_forged_end_closes_another_robots_episode_only_without_the_secure_config(fleet):
    eid = fleet.episode_id("end")
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        ep.score(CHUNKS[0])
        own = attacker.episode(ATTACKER, eid, task=TASKS["task_1"], stride=8)
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "end"), packb(proto.end_message("failure")))
        barrier(attacker, own)
        assert fleet.is_open(VICTIM, eid) is fleet.secure  # open fleet: closed, logged as "failure"


def test_a_forged_step_0_corrupts_another_robots_scores_only_without_the_secure_config(fleet):
    eid = fleet.episode_id("step0")
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        p = [ep.score(c).p for c in CHUNKS[:3]]
        own = attacker.episode(ATTACKER, eid, task=TASKS["task_1"], stride=8)
        forged = proto.chunk_message(0, FORGED_CHUNK, 8, time.time_ns(), task=TASKS["task_0"])
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "chunk"), packb(forged))
        barrier(attacker, own)
        p += [ep.score(c).p for c in CHUNKS[3:6]]  # no error either way: the victim cannot tell
        assert np.allclose(p, fleet.reference[:6], rtol=0, atol=1e-6) is fleet.secure


def test_a_forged_end_then_step_0_takes_over_another_robots_episode_only_without_the_secure_config(fleet):
    eid = fleet.episode_id("takeover")
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        for c in CHUNKS[:3]:
            ep.score(c)
        own = attacker.episode(ATTACKER, eid, task=TASKS["task_1"], stride=8)
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "end"), packb(proto.end_message("failure")))
        forged = proto.chunk_message(0, FORGED_CHUNK, 8, time.time_ns(), task=TASKS["task_0"])
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "chunk"), packb(forged))
        barrier(attacker, own)
        later = []
        for c in CHUNKS[3:7]:
            try:
                later.append(ep.score(c, timeout=3).p)
            except ProbeTimeout:
                later.append(None)
        # open fleet: the episode is the attacker's (scores of its step 0, or none at all)
        assert (later == pytest.approx(fleet.reference[3:7], abs=1e-6)) is fleet.secure


def test_a_robot_reads_the_fleet_status_only_without_the_secure_config(fleet):
    eid = fleet.episode_id("status")
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8).score(CHUNKS[0])
        replies = attacker.session.get(proto.status_key(P) + "?episodes=1000", timeout=2)
        docs = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        rows = {(row["robot"], row["episode"]) for d in docs for row in d.get("episode_list", [])}
        if fleet.secure:
            assert docs == [] and attacker.status() == []
        else:
            assert (VICTIM, eid) in rows


def test_a_robot_announces_a_fake_sidecar_only_without_the_secure_config(fleet):
    with fleet.robot(VICTIM) as victim, fleet.attacker() as attacker:
        token = attacker.session.liveliness().declare_token(proto.sidecar_token_key(P, "impostor"))
        seen = wait_until(lambda: "impostor" in victim.sidecars, 1.0 if fleet.secure else 5.0)
        token.undeclare()
        assert seen is (not fleet.secure)


# ---- defence in depth in the client (no access control) ---------------------------------------------

def test_a_score_for_a_step_never_sent_is_dropped_and_counted(open_fleet):
    eid = open_fleet.episode_id("unsent")
    with open_fleet.robot(VICTIM) as victim, open_fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        real = ep.score(CHUNKS[0])
        forged = proto.score_message(VICTIM, eid, 5, 0.99, 0.99, True, 0.5, {}, 123, "forger")
        attacker.session.put(proto.episode_key(P, VICTIM, eid, "score"), packb(forged))
        assert wait_until(lambda: victim.dropped["score_unsent_step"] == 1, 5)
        assert ep.last_score == real and not ep.alerted


def test_an_alert_for_a_step_never_sent_is_dropped_and_does_not_fire(open_fleet):
    fired = threading.Event()
    eid = open_fleet.episode_id("alert-unsent")
    with open_fleet.robot(VICTIM) as victim, open_fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8, on_alert=lambda alert: fired.set())
        ep.score(CHUNKS[0])
        key = proto.episode_key(P, VICTIM, eid, "alert")
        attacker.session.put(key, packb(proto.alert_message(VICTIM, eid, 3, 0.99, 0.99, 0.5, "stop", 1, "forger")))
        attacker.session.put(key, packb(proto.alert_message(VICTIM, eid, 0, 0.99, 0.99, 0.5, "stop", 1, "forger")))
        assert wait_until(lambda: victim.dropped["alert_unsent_step"] == 2, 5)
        assert not fired.is_set() and not ep.alerted


def test_a_second_alert_is_dropped_and_counted(open_fleet):
    calls = []
    eid = open_fleet.episode_id("alert-twice")
    with open_fleet.robot(VICTIM) as victim, open_fleet.attacker() as attacker:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8, on_alert=calls.append)
        ep.score(CHUNKS[0])
        forged = packb(proto.alert_message(VICTIM, eid, 0, 0.99, 0.99, 0.5, "stop", ep._history[0][2], "forger"))
        for _ in range(2):
            attacker.session.put(proto.episode_key(P, VICTIM, eid, "alert"), forged)
        assert wait_until(lambda: victim.dropped["second_alert"] == 1, 5)
        assert wait_until(lambda: len(calls) == 1, 2) and len(calls) == 1


def test_an_alert_for_an_episode_the_client_does_not_hold_is_dropped_and_counted(open_fleet):
    eid = open_fleet.episode_id("alert-unknown")
    with open_fleet.robot(VICTIM) as victim, open_fleet.attacker() as attacker:
        victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8).score(CHUNKS[0])
        other = "never-opened"
        msg = proto.alert_message(VICTIM, other, 0, 0.99, 0.99, 0.5, "stop", 1, "forger")
        attacker.session.put(proto.episode_key(P, VICTIM, other, "alert"), packb(msg))
        assert wait_until(lambda: victim.dropped["alert_unknown_episode"] == 1, 5)


# ---- identities and roles of the secure fleet -------------------------------------------------------

def test_a_robot_with_its_credentials_is_served_and_flushes_without_reading_the_status(secure_fleet):
    sc = secure_fleet.sidecar
    eid = secure_fleet.episode_id("served")
    ends = sc.stats.episodes_closed["end"]
    with secure_fleet.robot(VICTIM) as victim:
        ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        assert [ep.score(c).step for c in CHUNKS[:4]] == [0, 1, 2, 3]
        assert victim.status() == []  # the fleet status is the operators'
        ep.end("success")
    # close() flushed through the robot's own barrier: the end was handled before the token went
    assert sc.stats.episodes_closed["end"] == ends + 1 and not secure_fleet.is_open(VICTIM, eid)


def _variant(fleet_files: Path, tmp_path: Path, name: str, change) -> str:
    config = json5(fleet_files / "robots" / VICTIM / "zenoh.json5")
    change(config)
    path = tmp_path / f"{name}.json5"
    path.write_text(json.dumps(config))
    return str(path)


def test_a_wrong_password_is_refused(secure_fleet, fleet_files, tmp_path):
    def wrong(config):
        config["transport"]["auth"]["usrpwd"]["password"] += "x"

    with pytest.raises(zenoh.ZError):
        ProbeClient(zenoh_config_file=_variant(fleet_files, tmp_path, "wrong-password", wrong))


def test_a_robot_without_a_certificate_is_refused(secure_fleet, fleet_files, tmp_path):
    def no_certificate(config):
        tls = config["transport"]["link"]["tls"]
        del tls["connect_certificate"], tls["connect_private_key"]

    with pytest.raises(zenoh.ZError):
        ProbeClient(zenoh_config_file=_variant(fleet_files, tmp_path, "no-certificate", no_certificate))


def test_another_robots_certificate_with_this_robots_password_is_served_nothing(secure_fleet, fleet_files, tmp_path):
    def borrowed(config):  # arm-1's user and password, arm-2's certificate
        tls = config["transport"]["link"]["tls"]
        for field in ("connect_certificate", "connect_private_key"):
            tls[field] = tls[field].replace(f"/{VICTIM}/", f"/{ATTACKER}/")

    eid = secure_fleet.episode_id("borrowed")
    with ProbeClient(zenoh_config_file=_variant(fleet_files, tmp_path, "borrowed", borrowed), reply_timeout=2) as client:
        assert not client.wait_for_sidecar(1.0)  # it matches no identity of the ACL: denied everything
        ep = client.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
        with pytest.raises(ProbeTimeout):
            ep.score(CHUNKS[0])
    assert not secure_fleet.is_open(VICTIM, eid)


def test_sidecars_see_every_replica_token_and_robots_only_the_sidecars(secure_fleet, fleet_files):
    """Replicas follow each other's tokens below {prefix}/@sidecar/** (DESIGN §10)."""
    seen: dict[str, set] = {"sidecar-2": set(), ATTACKER: set()}
    sessions = []
    try:
        for identity, role in (("sidecar-2", "sidecars"), (ATTACKER, "robots")):
            session = zenoh.open(zenoh.Config.from_file(str(fleet_files / role / identity / "zenoh.json5")))
            sessions.append(session)
            session.liveliness().declare_subscriber(f"{P}/@sidecar/**", lambda s, i=identity: seen[i].add(str(s.key_expr)),
                                                    history=True)
        token = proto.sidecar_token_key(P, secure_fleet.sidecar.id)
        assert wait_until(lambda: token in seen["sidecar-2"], 5)
        assert seen[ATTACKER] == set()  # a robot may watch {prefix}/@sidecar/* (what the client does), no more
    finally:
        for session in sessions:
            session.close()


def test_the_sidecar_is_a_client_of_the_router_with_no_listener(secure_fleet):
    assert secure_fleet.sidecar.mode == "client" and secure_fleet.sidecar.listen == []


def test_an_operator_reads_the_fleet_status_and_watches_it(secure_fleet, fleet_files):
    from actprobe.cli import main

    operator = str(fleet_files / "operators" / "ops" / "zenoh.json5")
    eid = secure_fleet.episode_id("watched")
    with secure_fleet.robot(VICTIM) as victim:
        victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8).score(CHUNKS[0])
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["status", "--zenoh-config", operator, "--json"]) == 0
        assert json.loads(out.getvalue())["id"] == secure_fleet.sidecar.id
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["watch", "--zenoh-config", operator, "--once", "--limit", "1000"]) == 0
        assert eid in out.getvalue()


def test_an_operator_cannot_speak_for_a_robot(secure_fleet, fleet_files):
    eid = secure_fleet.episode_id("operator")
    operator = zenoh.open(zenoh.Config.from_file(str(fleet_files / "operators" / "ops" / "zenoh.json5")))
    try:
        with secure_fleet.robot(VICTIM) as victim:
            ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
            ep.score(CHUNKS[0])
            operator.put(proto.episode_key(P, VICTIM, eid, "end"), packb(proto.end_message("failure")))
            time.sleep(0.5)
            assert ep.score(CHUNKS[1]).step == 1 and secure_fleet.is_open(VICTIM, eid)
    finally:
        operator.close()


def test_the_sidecar_can_be_the_fleets_router_where_there_is_no_zenohd(tiny_model, tmp_path):
    from actprobe.deploy.secure import Fleet as FleetSpec, init

    port = int(free_endpoint().rsplit(":", 1)[1])
    init(FleetSpec(robots=[VICTIM, ATTACKER], sidecars=["sidecar-1"], operators=["ops"],
                   router={"hosts": ["127.0.0.1"], "port": port, "listen": "127.0.0.1"}), tmp_path / "f")
    sc, close = start_sidecar(tiny_model, zenoh_config=str(tmp_path / "f" / "router" / "zenoh.json5"))
    try:
        assert sc.mode == "router" and sc.listen == [f"tls/127.0.0.1:{port}"]
        eid = "own-router"
        robot = str(tmp_path / "f" / "robots" / VICTIM / "zenoh.json5")
        with ProbeClient(zenoh_config_file=robot) as victim, \
                ProbeClient(zenoh_config_file=str(tmp_path / "f" / "robots" / ATTACKER / "zenoh.json5")) as attacker:
            assert victim.wait_for_sidecar(10) and attacker.wait_for_sidecar(10)
            ep = victim.episode(VICTIM, eid, task=TASKS["task_0"], stride=8)
            assert ep.score(CHUNKS[0]).step == 0
            own = attacker.episode(ATTACKER, eid, task=TASKS["task_1"], stride=8)
            attacker.session.put(proto.episode_key(P, VICTIM, eid, "end"), packb(proto.end_message("failure")))
            barrier(attacker, own)
            assert sc.run_on_serving_thread(lambda: sc.table.get(VICTIM, eid) is not None)
            assert victim.status() == []
    finally:
        close()


@pytest.mark.slow
@pytest.mark.parametrize("identity", ["certificate", "password"])
def test_a_fleet_identified_by_certificate_or_password_alone_serves_its_robots(tiny_model, tmp_path, identity):
    from actprobe.deploy.secure import Fleet as FleetSpec, init

    port = int(free_endpoint().rsplit(":", 1)[1])
    init(FleetSpec(robots=[VICTIM, ATTACKER], sidecars=["sidecar-1"], identity=identity,
                   router={"hosts": ["127.0.0.1"], "port": port, "listen": "127.0.0.1"}), tmp_path / "f")
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "f" / "router" / "zenoh.json5")))
    sc, close = start_sidecar(tiny_model, zenoh_config=str(tmp_path / "f" / "sidecars" / "sidecar-1" / "zenoh.json5"))
    try:
        with ProbeClient(zenoh_config_file=str(tmp_path / "f" / "robots" / VICTIM / "zenoh.json5")) as victim, \
                ProbeClient(zenoh_config_file=str(tmp_path / "f" / "robots" / ATTACKER / "zenoh.json5")) as attacker:
            assert victim.wait_for_sidecar(10) and attacker.wait_for_sidecar(10)
            ep = victim.episode(VICTIM, "alone", task=TASKS["task_0"], stride=8)
            assert ep.score(CHUNKS[0]).step == 0
            own = attacker.episode(ATTACKER, "alone", task=TASKS["task_1"], stride=8)
            attacker.session.put(proto.episode_key(P, VICTIM, "alone", "end"), packb(proto.end_message("failure")))
            barrier(attacker, own)
            assert sc.run_on_serving_thread(lambda: sc.table.get(VICTIM, "alone") is not None)
            assert victim.status() == []
    finally:
        close()
        router.close()


def test_the_launcher_starts_a_secure_fleets_sidecar_and_an_operator_sees_it_ready(secure_fleet, fleet_files,
                                                                                   tiny_model):
    """``SidecarProcess(config_file=..., probe_config_file=...)``: an ``actprobe serve`` subprocess
    with the sidecar identity's config (no listener of its own, TLS to the router), seen ready
    through the operator identity's session (a robot's could not read its status)."""
    from actprobe.sidecar.launcher import SidecarProcess, SidecarStartError

    sidecar_config = fleet_files / "sidecars" / "sidecar-2" / "zenoh.json5"
    with SidecarProcess(model=str(tiny_model), config_file=sidecar_config,
                        probe_config_file=fleet_files / "operators" / "ops" / "zenoh.json5") as sc:
        assert sc.ready_seconds is not None and sc.endpoint is None
        assert "--listen" not in sc.argv
    robot_probe = SidecarProcess(model=str(tiny_model), config_file=sidecar_config,
                                 probe_config_file=fleet_files / "robots" / VICTIM / "zenoh.json5")
    with pytest.raises(SidecarStartError, match="did not answer"):
        robot_probe.start(timeout=8)  # a robot may not query a sidecar's status


@pytest.mark.slow
def test_serve_workers_in_a_secure_fleet_uses_the_sidecar_identity_file_as_written(secure_fleet, fleet_files,
                                                                                   tiny_model, tmp_path):
    """``serve --workers 2 --zenoh-config <a sidecar's file>``: no router of its own and no
    listener; both workers reach the fleet's router with the sidecar identity and serve robots."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "actprobe.cli", "serve", "--workers", "2", "--model", str(tiny_model),
           "--alpha", str(ALPHA), "--id", "pool", "--zenoh-config",
           str(fleet_files / "sidecars" / "sidecar-2" / "zenoh.json5")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    try:
        lines = []  # the workers' start-up lines, then the parent's once every worker's status answered
        while not any("2 workers pool, pool-1" in x for x in lines):
            line = proc.stdout.readline()
            assert line, "".join(lines)  # the parent ended before its workers were ready
            lines.append(line)
        ops = zenoh.open(zenoh.Config.from_file(str(fleet_files / "operators" / "ops" / "zenoh.json5")))
        try:
            from actprobe.sidecar.status import fetch_status

            ids = {d["id"] for d in fetch_status(ops, P, timeout=3.0)}
        finally:
            ops.close()
        assert {"pool", "pool-1"} <= ids
        with secure_fleet.robot(VICTIM) as client:
            ep = client.episode(VICTIM, secure_fleet.episode_id("workers"), task=TASKS["task_0"], stride=8)
            assert [ep.score(c, timeout=10).step for c in CHUNKS[:3]] == [0, 1, 2]
            ep.end("success")
    finally:
        proc.terminate()
        proc.wait(30)
