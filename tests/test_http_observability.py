"""``actprobe serve --http``: real HTTP against a real sidecar with real traffic (DESIGN §13).

- ``/metrics`` (Prometheus text) counts the chunks a ProbeClient sends, by status, the errors by
  code, the episodes by outcome, and the processing-time histogram has one observation per score;
- ``/healthz`` and ``/readyz`` are 200 on a serving sidecar; ``/readyz`` turns 503, naming
  ``log_writable``, when the log cannot be written (a real EFBIG: the sidecar runs under
  ``prlimit --fsize``, as tests/test_mcap_log.py provokes disk errors: CI runs as root, so a
  read-only folder would not stop the writes); ``/healthz`` is 503 when the serving loop does
  not run;
- snapshots are taken on the serving thread; the fleet history and the bucket counts are bounded.
"""

from __future__ import annotations

import json
import shutil
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("prometheus_client")
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from actprobe.bench.synthetic import TASKS, random_walk_episode  # noqa: E402
from actprobe.clients import ProbeClient  # noqa: E402
from actprobe.clients import protocol as proto  # noqa: E402
from actprobe.clients.session import open_session  # noqa: E402
from actprobe.sidecar.config import ConfigError, ServeConfig  # noqa: E402
from actprobe.sidecar.fleet import FleetHistory, documents  # noqa: E402
from actprobe.sidecar.launcher import SidecarProcess, free_endpoint  # noqa: E402
from actprobe.sidecar.status import Histogram  # noqa: E402

from conftest import ROOT, wait_until  # noqa: E402
from fleet_history_helpers import Info as _Info, score as _score  # noqa: E402

STRIDE = 8


def free_http() -> str:
    return "127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]


def get(base: str, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(base + path, timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def samples(base: str) -> dict[tuple[str, tuple], float]:
    """Every sample of /metrics: (name, sorted labels) -> value."""
    status, text = get(base, "/metrics")
    assert status == 200
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


def value(metrics: dict, name: str, **labels: str) -> float:
    return metrics.get((name, tuple(sorted(labels.items()))), 0.0)


@pytest.fixture
def http_sidecar(tiny_model, tmp_path):
    """``actprobe serve --http`` in a subprocess; yields (process, base URL)."""
    started = []

    def start(*extra: str, command=None, log_dir=None):
        address = free_http()
        sc = SidecarProcess(tiny_model, extra=["--http", address, *extra], cwd=ROOT, log_dir=log_dir, command=command)
        started.append(sc)
        sc.start(timeout=60)
        return sc, f"http://{address}"

    yield start
    for sc in started:
        sc.stop(grace=10)
        sc.cleanup()


def stream(client: ProbeClient, robot: str, episode: str, steps: int, outcome: str, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    ep = client.episode(robot, episode, task=TASKS["task_0"], stride=STRIDE)
    scores = [ep.score(c) for c in random_walk_episode(rng, steps, fail=outcome == "failure")]
    ep.end(outcome)
    return scores


def test_chunk_counters_follow_the_chunks_sent(http_sidecar):
    sc, base = http_sidecar()
    before = samples(base)
    assert value(before, "actprobe_chunks_total", status="ok") == 0
    assert value(before, "actprobe_open_episodes") == 0
    assert value(before, "actprobe_owned_shards") == 256
    with ProbeClient(sc.endpoint, reply_timeout=10) as client:
        assert client.wait_for_sidecar(10)
        stream(client, "r1", "e1", 12, "success")
        m = samples(base)
        assert value(m, "actprobe_chunks_total", status="ok") == 12
        assert value(m, "actprobe_processing_seconds_count") == 12
        assert value(m, "actprobe_processing_seconds_bucket", le="+Inf") == 12
        stream(client, "r2", "e1", 7, "failure", seed=1)
        assert wait_until(lambda: value(samples(base), "actprobe_episodes_closed_total", outcome="failure", reason="end") == 1)
        m = samples(base)
        assert value(m, "actprobe_chunks_total", status="ok") == 19
        assert value(m, "actprobe_score_replies_total") == 19
        assert value(m, "actprobe_episodes_opened_total") == 2
        assert value(m, "actprobe_episodes_closed_total", outcome="success", reason="end") == 1
        buckets = sorted((float(dict(k[1])["le"]), v) for k, v in m.items() if k[0] == "actprobe_processing_seconds_bucket")
        assert [v for _, v in buckets] == sorted(v for _, v in buckets)  # cumulative
        assert buckets[-1][1] == 19 and 0 < value(m, "actprobe_processing_seconds_sum") < 19

    # every error code is a series from the start, at 0 (so rate() sees the first error)
    from actprobe.sidecar.http import SIDECAR_ERRORS

    assert all(m.get(("actprobe_errors_total", (("code", code),))) == 0 for code in SIDECAR_ERRORS)
    assert ("actprobe_errors_total", (("code", "episode_ended"),)) not in m  # the client's own code
    raw = open_session(mode="client", connect=[sc.endpoint])
    try:
        raw.put(proto.episode_key("actprobe", "r3", "e1", "chunk"), b"\xc1")  # not msgpack
        assert wait_until(lambda: value(samples(base), "actprobe_errors_total", code="not_msgpack") == 1)
    finally:
        raw.close()
    assert value(samples(base), "actprobe_chunks_total", status="ok") == 19  # a refused chunk is not scored


def test_healthz_and_readyz_are_200_on_a_serving_sidecar(http_sidecar, tmp_path):
    sc, base = http_sidecar(log_dir=tmp_path / "logs")
    status, body = get(base, "/healthz")
    assert status == 200 and json.loads(body)["alive"] is True
    status, body = get(base, "/readyz")
    doc = json.loads(body)
    assert status == 200 and doc["ready"] is True and doc["failed"] == []
    assert set(doc["checks"]) == {"model_loaded", "subscriptions_declared", "log_writable"}
    assert doc["checks"]["log_writable"]["logging"] is True


@pytest.mark.skipif(shutil.which("prlimit") is None, reason="needs prlimit (util-linux)")
def test_readyz_turns_503_when_the_log_cannot_be_written(http_sidecar, tmp_path):
    limit = 64_000  # bytes per file; CPython ignores SIGXFSZ, so a write past it fails with EFBIG
    command = ["prlimit", f"--fsize={limit}", sys.executable, "-m", "actprobe.cli", "serve"]
    sc, base = http_sidecar("--log-max-bytes", str(10 * limit), command=command, log_dir=tmp_path / "logs")
    assert get(base, "/readyz")[0] == 200
    stop = threading.Event()

    def robot() -> None:
        with ProbeClient(sc.endpoint, reply_timeout=10) as client:
            assert client.wait_for_sidecar(10)
            i = 0
            while not stop.is_set() and i < 200:  # ~1 kB of log per chunk: past the limit in ~60 chunks
                ep = client.episode("r1", f"e{i}", task=TASKS["task_0"], stride=STRIDE)
                for c in random_walk_episode(np.random.default_rng(i), 20):
                    ep.score(c)
                ep.end("success")
                i += 1

    t = threading.Thread(target=robot, daemon=True)
    t.start()
    try:
        seen: list = []

        def unready() -> bool:
            status, body = get(base, "/readyz")
            seen.append((status, json.loads(body)))
            return status == 503

        assert wait_until(unready, timeout=60, interval=0.1), seen[-1]
        doc = seen[-1][1]
        assert doc["ready"] is False and doc["failed"] == ["log_writable"]
        assert "File too large" in doc["checks"]["log_writable"]["last_error"]
        m = samples(base)
        assert value(m, "actprobe_log_write_errors_total") >= 1
        # what could not be written is held for the next file (or, past its bound, dropped)
        assert {"actprobe_log_held_records", "actprobe_log_dropped_records_total"} <= {name for name, _ in m}
        assert get(base, "/healthz")[0] == 200  # alive: scoring goes on without the log
    finally:
        stop.set()
        t.join(30)


def test_healthz_is_503_when_the_serving_loop_does_not_run(tiny_model):
    from actprobe.sidecar.http import ObservabilityServer
    from actprobe.sidecar.server import Sidecar

    address = free_http()
    sc = Sidecar(ServeConfig(model=str(tiny_model), listen=[free_endpoint()])).start()  # no serve_forever
    web = ObservabilityServer(sc, address, snapshot_timeout=0.3).start()
    try:
        status, body = get(f"http://{address}", "/healthz")
        assert status == 503 and json.loads(body)["alive"] is False
        status, body = get(f"http://{address}", "/readyz")
        assert status == 503 and json.loads(body)["failed"] == ["serving_loop"]
    finally:
        web.close()
        sc.close()


def test_snapshots_are_taken_on_the_serving_thread(inproc_sidecar):
    sc, _ = inproc_sidecar(http=free_http())
    assert sc.run_on_serving_thread(lambda: threading.current_thread().name) == "actprobe-serve"
    with pytest.raises(ZeroDivisionError):  # the caller gets the error; the loop goes on
        sc.run_on_serving_thread(lambda: 1 / 0)
    assert sc.run_on_serving_thread(lambda: 42) == 42


def test_page_and_its_assets_are_served_from_the_package(inproc_sidecar):
    sc, _ = inproc_sidecar(http=free_http())
    host, port = sc.http_address
    base = f"http://{host}:{port}"
    status, html = get(base, "/")
    assert status == 200 and "fleet.js" in html and "fleet.css" in html
    assert "http://" not in html and "https://" not in html  # no external asset
    for asset in ("/fleet.js", "/fleet.css"):
        status, text = get(base, asset)
        assert status == 200 and "http://" not in text and "https://" not in text
    assert get(base, "/nope")[0] == 404


def test_http_setting_must_be_host_and_port():
    assert ServeConfig(http="127.0.0.1:9464").http == "127.0.0.1:9464"
    assert ServeConfig(http="[::1]:0").http == "[::1]:0"
    for bad in ("9464", "localhost", "127.0.0.1:99999", "http://127.0.0.1:9464", ""):
        with pytest.raises(ConfigError):
            ServeConfig(http=bad)


@pytest.mark.parametrize("workers", [1, 2])
def test_serve_with_http_on_a_busy_port_exits_with_the_reason(tiny_model, workers):
    """Before, the sidecar printed the reason and then hung for good with its Zenoh session and
    threads alive, serving nothing (a systemd unit showed it active); workers were restarted
    again and again."""
    import socket

    from actprobe.sidecar.launcher import SidecarStartError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        host, port = busy.getsockname()
        sc = SidecarProcess(tiny_model, extra=["--http", f"{host}:{port}", "--workers", str(workers)], cwd=ROOT)
        t0 = time.monotonic()
        try:
            with pytest.raises(SidecarStartError) as err:
                sc.start(timeout=60)
        finally:
            sc.kill()
            sc.cleanup()
    assert err.value.returncode == 2 and "Address already in use" in str(err.value), str(err.value)
    assert time.monotonic() - t0 < 30


# ---- the parts, without a sidecar ------------------------------------------------------------------

def test_histogram_counts_cumulative_buckets_with_le_semantics():
    h = Histogram([0.001, 0.01, 0.1])
    h.add_many([0.0005, 0.001, 0.002, 0.05, 3.0])
    h.add_many([])
    assert h.cumulative() == [(0.001, 2), (0.01, 3), (0.1, 4), (float("inf"), 5)]
    assert h.count == 5 and h.sum == pytest.approx(3.0535)
    with pytest.raises(ValueError):
        Histogram([0.1, 0.01])


def test_histogram_counts_the_same_one_value_at_a_time_as_in_bulk():
    values = np.concatenate([np.random.default_rng(0).uniform(0, 0.2, 300), [0.001, 0.01, 0.1, np.nan]])
    bulk, small = Histogram([0.001, 0.01, 0.1]), Histogram([0.001, 0.01, 0.1])
    bulk.add_many(values)  # the numpy path
    for i in range(0, len(values), 3):
        small.add_many(values[i:i + 3])  # the serving loop's small batches: bisect
    assert bulk.cumulative() == small.cumulative() and bulk.count == small.count == len(values)
    assert bulk.sum == pytest.approx(small.sum)


def test_fleet_history_keeps_a_long_episode_whole_within_max_points():
    h = FleetHistory(max_episodes=4, max_points=16)
    for k in range(1000):
        _score(h, "r", "e", k, k / 1000, alert=k == 777)
    (doc,) = documents(h.snapshot(0))["changed"]
    assert len(doc["steps"]) <= 16
    assert doc["steps"][0] == 0 and doc["steps"][-1] >= 1000 - 1000 // 16  # the whole length, decimated
    assert doc["steps"] == sorted(doc["steps"])
    assert doc["step"] == 999 and doc["alert_step"] == 777  # the last score and the alert are exact


def test_fleet_history_keeps_at_most_max_episodes_and_counts_every_outcome():
    h = FleetHistory(max_episodes=3, max_points=8)
    for e in range(10):
        _score(h, "r", f"e{e}", 0, 0.9, alert=e % 2 == 0)
        h.closed(_Info("r", f"e{e}"), "success" if e < 6 else "failure", "end", 1, 0.9, e % 2 == 0)
    kept = documents(h.snapshot(0))
    assert len(kept["kept"]) == 3 and [d["episode"] for d in kept["changed"]] == ["e7", "e8", "e9"]
    s = h.summary()
    assert s["episodes_finished"] == 10 and s["by_outcome"] == {"failure": 4, "success": 6}
    assert s["false_alerts_on_successes"] == 3 and s["false_alert_rate"] == pytest.approx(0.5)
    assert s["failures_caught"] == 2 and s["alert_rate"] == pytest.approx(0.5)
    assert documents(h.snapshot(h.seq))["changed"] == []  # nothing changed since


def test_an_episode_moved_to_another_replica_is_counted_as_moved_not_as_closed():
    """Its new owner counts its end. Counted as closed here too (outcome unknown), every rebalance
    added a finished episode per moved one: a review's join of a third replica under 16 episodes
    gave 23 closed across the fleet, and the old owner's alert rate 0.22 for a true 1.0."""
    h = FleetHistory(max_episodes=8, max_points=8)
    for e in ("moves", "stays"):
        _score(h, "r", e, 0, 0.9, alert=True)
    h.closed(_Info("r", "moves"), "unknown", "moved", 1, 0.9, True)
    h.closed(_Info("r", "stays"), "failure", "end", 1, 0.9, True)
    s = h.summary()
    assert h.moved_count == 1 and s["episodes_finished"] == 1 and s["by_outcome"] == {"failure": 1}
    assert s["alert_rate"] == 1.0


def test_a_fresh_sidecar_serves_its_close_and_alert_series_at_zero(inproc_sidecar):
    """Prometheus convention, as for the error codes: a series that appears only with its first
    event makes increase() and the dashboard's rates miss that event (and show "No data")."""
    sc, _ = inproc_sidecar(http=free_http())
    host, port = sc.http_address
    m = samples(f"http://{host}:{port}")
    for outcome in ("success", "failure", "unknown", "aborted"):
        assert m[("actprobe_episodes_closed_total", (("outcome", outcome), ("reason", "end")))] == 0
        assert m[("actprobe_episodes_alerted_total", (("outcome", outcome),))] == 0
    for reason in ("liveliness", "idle", "restart"):
        assert m[("actprobe_episodes_closed_total", (("outcome", "aborted"), ("reason", reason)))] == 0
    assert m[("actprobe_episodes_moved_total", ())] == 0


def test_every_metric_the_grafana_dashboard_queries_is_served(inproc_sidecar, tmp_path):
    import re

    dashboard = json.loads((ROOT / "deploy" / "grafana" / "actprobe-dashboard.json").read_text())
    exprs = [t["expr"] for p in dashboard["panels"] for t in p["targets"]]
    exprs += [v["query"] for v in dashboard["templating"]["list"] if v["type"] == "query"]
    queried = {name for e in exprs for name in re.findall(r"\b((?:actprobe|process)_[a-z_]+)\b", e)}
    assert len(queried) >= 10
    sc, _ = inproc_sidecar(http=free_http(), log_dir=str(tmp_path / "logs"))
    host, port = sc.http_address
    served = {name for name, _ in samples(f"http://{host}:{port}")}
    # counters and histograms are served as their samples (_total, _bucket); count the family
    # names too, for any labelled family without a sample yet
    _, text = get(f"http://{host}:{port}", "/metrics")
    families = set(re.findall(r"^# TYPE (\S+) ", text, re.M))
    served |= {f + "_total" for f in families} | {f + "_bucket" for f in families} | families
    assert queried <= served, queried - served


def test_each_worker_replica_serves_http_on_its_own_port():
    from actprobe.sidecar.workers import worker_http

    assert [worker_http("127.0.0.1:9464", i) for i in range(3)] == ["127.0.0.1:9464", "127.0.0.1:9465", "127.0.0.1:9466"]
    assert worker_http("[::1]:9000", 1) == "[::1]:9001" and worker_http("0.0.0.0:0", 5) == "0.0.0.0:0"


def test_messages_dropped_without_a_reply_are_counted_by_cause(inproc_sidecar):
    """A robot over its rate: one refusal a second is answered (actprobe_errors_total), the rest
    are dropped unanswered, which only the status document had counted."""
    sc, endpoint = inproc_sidecar(http=free_http(), robot_rate=20.0)
    host, port = sc.http_address
    base = f"http://{host}:{port}"
    m = samples(base)
    for cause in ("over_quota", "backlog", "waiting_for_embedding", "intake", "long_key", "unheld_end"):
        assert m[("actprobe_dropped_messages_total", (("cause", cause),))] == 0
    raw = open_session(mode="client", connect=[endpoint])
    try:
        chunk = random_walk_episode(np.random.default_rng(0), 1)[0]
        for i in range(300):  # step 0 of 300 episodes at once: 40 (2 s of burst) go in
            raw.put(proto.episode_key("actprobe", "r-flood", f"e{i}", "chunk"),
                    proto.packb(proto.chunk_message(0, chunk, STRIDE, task=TASKS["task_0"])))
        assert wait_until(lambda: value(samples(base), "actprobe_dropped_messages_total", cause="over_quota") > 0)
    finally:
        raw.close()
    # once the flood is all taken (each of its 300 chunks scored, refused or dropped), the two agree
    assert wait_until(lambda: value(samples(base), "actprobe_dropped_messages_total", cause="over_quota")
                      == sc.status_document(0)["quota_drops"])
    assert value(samples(base), "actprobe_errors_total", code="rate_limited") >= 1


@pytest.mark.parametrize("path, status", [("/healthz", 200), ("/readyz", 200), ("/metrics", 200), ("/events", 405)])
def test_a_head_request_gets_the_get_answers_headers_without_a_body(inproc_sidecar, path, status):
    sc, _ = inproc_sidecar(http=free_http())
    host, port = sc.http_address
    request = urllib.request.Request(f"http://{host}:{port}{path}", method="HEAD")
    try:
        with urllib.request.urlopen(request, timeout=10) as r:
            got, body, length = r.status, r.read(), r.headers.get("Content-Length")
    except urllib.error.HTTPError as e:
        got, body, length = e.code, e.read(), e.headers.get("Content-Length")
    assert got == status and body == b""
    if status == 200:
        assert int(length) > 0  # GET's length, for a body not sent


def test_a_get_after_a_head_on_one_keep_alive_connection_gets_its_body(inproc_sidecar):
    import http.client

    sc, _ = inproc_sidecar(http=free_http())
    host, port = sc.http_address
    conn = http.client.HTTPConnection(host, port, timeout=5)
    try:
        conn.request("HEAD", "/healthz")
        head = conn.getresponse()
        assert head.status == 200 and head.read() == b""
        conn.request("GET", "/healthz")
        get = conn.getresponse()
        assert get.status == 200 and json.loads(get.read())["alive"] is True
    finally:
        conn.close()
