"""What the caller hands the thin client: a bad argument is refused at once with a ValueError
(``ProtocolError``, with the code the sidecar would answer) and changes nothing, so the
episode's next good chunk is scored as the step it is. Real sidecar, real Zenoh on loopback."""

from __future__ import annotations

import numpy as np
import pytest

from actprobe.clients import ProbeClient, ProtocolError

CHUNK = np.linspace(-1, 1, 8 * 7, dtype=np.float32).reshape(8, 7)
TASK = "pick up the red block"


@pytest.fixture
def client(inproc_sidecar):
    _, endpoint = inproc_sidecar()
    with ProbeClient(endpoint, reply_timeout=10) as c:
        assert c.wait_for_sidecar(10)
        yield c


def _scores_from_step_0(ep) -> None:
    """The episode is as if nothing bad had been passed: its chunks are steps 0 and 1, both ok."""
    assert ep.step == 0
    assert [ep.score(CHUNK).step, ep.score(CHUNK).step] == [0, 1]


@pytest.mark.parametrize("stride", [1.5, "2", True, 2**64, -1, None], ids=repr)
def test_an_episode_with_a_stride_that_is_not_a_positive_integer_is_refused(client, stride):
    with pytest.raises(ValueError, match="stride"):
        client.episode("arm-1", "ep-1", task=TASK, stride=stride)


@pytest.mark.parametrize("stride", [1.5, "2", True, 2**64, 0], ids=repr)
def test_a_chunk_with_a_bad_stride_is_refused_and_the_episode_goes_on_from_the_same_step(client, stride):
    ep = client.episode("arm-1", "ep-1", task=TASK, stride=8)
    with pytest.raises(ValueError, match="stride"):
        ep.send(CHUNK, stride=stride)
    _scores_from_step_0(ep)


def test_a_numpy_integer_stride_is_taken(client):
    ep = client.episode("arm-1", "ep-1", task=TASK, stride=np.int64(8))
    assert ep.score(CHUNK, stride=np.int32(4)).step == 0


@pytest.mark.parametrize("timeout", [1, 0, 2.5, "x", True, 2**64], ids=repr)
def test_an_episode_with_a_timeout_that_is_not_an_integer_of_at_least_2_is_refused(client, timeout):
    with pytest.raises(ValueError, match="timeout"):
        client.episode("arm-1", "ep-1", task=TASK, timeout=timeout)


@pytest.mark.parametrize("meta", ["x", [1, 2], {"a": object()}, {"a": 2**64}, {1: {2: {3: set()}}}], ids=repr)
def test_an_episode_with_meta_that_cannot_be_sent_is_refused(client, meta):
    with pytest.raises(ValueError, match="meta"):
        client.episode("arm-1", "ep-1", task=TASK, meta=meta)


@pytest.mark.parametrize("task", [5, b"pick", ["pick"]], ids=repr)
def test_an_episode_with_a_task_that_is_not_text_is_refused(client, task):
    with pytest.raises(ValueError, match="task"):
        client.episode("arm-1", "ep-1", task=task)


@pytest.mark.parametrize("actions", [np.array([["a", "b"]]), np.zeros((2, 2), complex), np.zeros((2, 2), object),
                                     np.array([[b"x"]])], ids=lambda a: str(a.dtype))
def test_actions_that_are_not_real_numbers_are_refused_and_the_episode_goes_on(client, actions):
    ep = client.episode("arm-1", "ep-1", task=TASK)
    with pytest.raises(ProtocolError, match="actions"):
        ep.send(actions)
    _scores_from_step_0(ep)


@pytest.mark.parametrize("meta", ["x", {"a": object()}], ids=repr)
def test_an_end_with_meta_that_cannot_be_sent_is_refused_and_the_episode_can_still_end(client, meta):
    ep = client.episode("arm-1", "ep-1", task=TASK)
    fut = ep.send(CHUNK)
    with pytest.raises(ValueError, match="meta"):
        ep.end("success", meta=meta)
    assert fut.result(10).step == 0  # still the episode's: its score is delivered
    ep.end("success", meta={"note": "ok"})
    assert client.flush(5)
