"""A control loop is never held up by a missing sidecar: ``send`` never waits, ``score`` fails
fast (one grace per outage, not ``reply_timeout`` per chunk) with a message that says what is
wrong, and the episode goes on, resynced, once a sidecar comes. Real Zenoh on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from actprobe.clients import ProbeClient, ProbeTimeout
from actprobe.sidecar.launcher import free_endpoint

GRACE = 0.5
CHUNK = np.linspace(-1, 1, 8 * 7, dtype=np.float32).reshape(8, 7)


@pytest.fixture
def lonely_client():
    """A client whose endpoint no sidecar serves (yet); yields (client, endpoint)."""
    endpoint = free_endpoint()
    client = ProbeClient(endpoint, reply_timeout=10, sidecar_grace=GRACE)
    yield client, endpoint
    client.close()


def _timed(fn):
    t0 = time.monotonic()
    try:
        fn()
    except ProbeTimeout as exc:
        return time.monotonic() - t0, exc
    raise AssertionError("expected ProbeTimeout")


def test_score_without_a_sidecar_fails_within_the_grace_with_a_clear_message(lonely_client):
    client, _ = lonely_client
    ep = client.episode("arm-1", "ep-1", task="pick up the red block")
    elapsed, exc = _timed(lambda: ep.score(CHUNK))
    assert elapsed < GRACE + 1.0  # not reply_timeout (10 s)
    assert "no sidecar reachable" in str(exc) and "send()" in str(exc)


def test_after_the_grace_every_further_score_fails_at_once(lonely_client):
    client, _ = lonely_client
    ep = client.episode("arm-1", "ep-1", task="pick up the red block")
    _timed(lambda: ep.score(CHUNK))
    elapsed, _ = _timed(lambda: ep.score(CHUNK))
    assert elapsed < GRACE / 2  # not another grace


def test_send_returns_at_once_without_a_sidecar(lonely_client):
    client, _ = lonely_client
    ep = client.episode("arm-1", "ep-1", task="pick up the red block")
    t0 = time.monotonic()
    futures = [ep.send(CHUNK) for _ in range(20)]
    assert time.monotonic() - t0 < 2 * GRACE  # 20 sends, none waiting for the grace (that would be 10 s)
    assert not any(f.done() for f in futures) and ep.step == 20


def test_a_sidecar_that_comes_after_a_fast_failure_resyncs_the_episode(lonely_client, inproc_sidecar):
    client, endpoint = lonely_client
    ep = client.episode("arm-1", "ep-1", task="pick up the red block", stride=2)
    _timed(lambda: ep.score(CHUNK))  # step 0 failed fast, but is kept
    inproc_sidecar(endpoint=endpoint)
    assert client.wait_for_sidecar(20)
    score = ep.score(CHUNK * 0.5, timeout=20)
    assert score.step == 1 and 0.0 <= score.p <= 1.0
    assert ep.resyncs >= 1  # the sidecar got step 0 from the client's history


def _serve(tiny_model, endpoint):
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.server import Sidecar

    sidecar = Sidecar(ServeConfig(model=str(tiny_model), listen=[endpoint])).start()
    return sidecar, sidecar.run_in_thread()


def _stop(sidecar, thread) -> None:
    sidecar.stop()
    thread.join(5)
    sidecar.close()


def _wait_until_gone(client) -> None:
    deadline = time.monotonic() + 10
    while client.sidecars and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.sidecars == []


def test_score_fails_fast_once_the_only_sidecar_has_gone(tiny_model):
    endpoint = free_endpoint()
    sidecar, thread = _serve(tiny_model, endpoint)
    with ProbeClient(endpoint, reply_timeout=10, sidecar_grace=GRACE) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("arm-2", "ep-1", task="open the top drawer")
        assert ep.score(CHUNK, timeout=10).step == 0
        _stop(sidecar, thread)
        _wait_until_gone(client)
        elapsed, exc = _timed(lambda: ep.score(CHUNK))
        assert elapsed < GRACE + 1.0 and "no sidecar reachable" in str(exc)


def test_score_works_again_when_the_sidecar_restarts_mid_episode(tiny_model):
    endpoint = free_endpoint()
    sidecar, thread = _serve(tiny_model, endpoint)
    with ProbeClient(endpoint, reply_timeout=10, sidecar_grace=GRACE) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("arm-3", "ep-1", task="open the top drawer", stride=2)
        assert [ep.score(CHUNK * k, timeout=10).step for k in (1.0, 0.9)] == [0, 1]
        _stop(sidecar, thread)
        _wait_until_gone(client)
        _timed(lambda: ep.score(CHUNK * 0.8))  # step 2, while no sidecar runs
        sidecar, thread = _serve(tiny_model, endpoint)
        try:
            assert client.wait_for_sidecar(20)
            score = ep.score(CHUNK * 0.7, timeout=20)
            assert score.step == 3 and score.sidecar == sidecar.id
            assert ep.resyncs >= 1  # the new sidecar got steps 0..2 from the client's history
        finally:
            _stop(sidecar, thread)


def test_the_no_sidecar_message_says_how_long_the_call_looked(lonely_client):
    """A 0.05 s timeout right after the client started had said "within 2.0 s" (the grace)."""
    client, _ = lonely_client
    ep = client.episode("arm-1", "ep-1", task="pick up the red block")
    elapsed, exc = _timed(lambda: ep.score(CHUNK, timeout=0.05))
    assert elapsed < 0.5 and "looked 0.05 s" in str(exc), str(exc)


def test_a_chunk_waiting_for_its_score_when_the_client_closes_fails_at_once(lonely_client):
    from actprobe.clients import ProbeError

    client, _ = lonely_client
    fut = client.episode("arm-1", "e0", task="t", stride=5).send(CHUNK)
    client.close()  # its retry thread, which times chunks out, stops with it
    with pytest.raises(ProbeError) as err:
        fut.result(timeout=2)
    assert err.value.code == "client_closed" and err.value.step == 0


def test_a_chunk_sent_after_the_client_closed_is_refused_at_once(lonely_client):
    from actprobe.clients import ProbeError

    client, _ = lonely_client
    ep = client.episode("arm-1", "e0", task="t", stride=5)
    client.close()
    with pytest.raises(ProbeError) as err:
        ep.send(CHUNK)
    assert err.value.code == "client_closed"


NEVER_CLOSED = """
import numpy as np
from actprobe.clients import ProbeClient
client = ProbeClient({endpoint!r}, sidecar_grace=0.1)
client.episode("arm-1", "e0", task="t", stride=5).send(np.zeros((8, 7), np.float32))
print("done", flush=True)
"""


STILL_SENDING = """
import threading, time
import numpy as np
from actprobe.clients import ProbeClient
client = ProbeClient({endpoint!r}, sidecar_grace=0.1)

def work():
    ep = client.episode("arm-1", "e0", task="t", stride=5)
    for k in range(20):
        try:
            ep.send(np.zeros((8, 7), np.float32))
        except Exception as exc:
            print("worker failed after", k, "sends:", type(exc).__name__, exc, flush=True)
            return
        time.sleep(0.05)
    print("worker sent 20", flush=True)

threading.Thread(target=work).start()  # the main thread returns at once; this one goes on
"""


def test_a_client_left_open_is_closed_at_exit_only_after_the_programs_threads_are_done():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", STILL_SENDING.format(endpoint=free_endpoint())],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 0 and "worker sent 20" in done.stdout, (done.stdout, done.stderr)


def test_a_process_that_never_closes_its_client_still_exits():
    import subprocess
    import sys

    script = NEVER_CLOSED.format(endpoint=free_endpoint())
    try:
        done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        pytest.fail("the process hung at exit (Zenoh's callback threads are not daemons)")
    assert done.returncode == 0 and "done" in done.stdout, done.stderr
