"""``ProbedPolicy`` below openpi's ``ActionChunkBroker``, in front of the real openpi client talking
to an openpi-protocol server, with a real sidecar (helpers shared with test_tap_openpi)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

from openpi_client.action_chunk_broker import ActionChunkBroker  # noqa: E402
from openpi_client.websocket_client_policy import WebsocketClientPolicy  # noqa: E402

from actprobe.bench.openpi_server import OpenpiProtocolServer  # noqa: E402
from actprobe.clients import ProbeClient  # noqa: E402
from actprobe.clients.taps import ProbedPolicy  # noqa: E402

from conftest import wait_until  # noqa: E402
from test_tap_openpi import BANK, PROMPTS, STRIDE, offline_p, sidecar, wire  # noqa: E402,F401

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")


@pytest.fixture
def server():
    """Answers with the chunk only (ActionChunkBroker slices every array of a response by step)."""
    with OpenpiProtocolServer(lambda obs: {"actions": BANK[obs["prompt"]][int(obs["step"])], "info": {"n": 1}}) as s:
        yield s


@pytest.fixture
def client(wire, sidecar):
    with ProbeClient(wire.endpoint) as c:
        assert c.wait_for_sidecar(15)
        yield c


def env_steps(broker, prompt: str, chunks: int) -> list[np.ndarray]:
    """What a control loop does: one observation and one action per env step."""
    actions = []
    for t in range(chunks * STRIDE):
        actions.append(broker.infer({"prompt": prompt, "step": t // STRIDE, "observation/state": np.zeros(8)})["actions"])
    return actions


def test_below_the_broker_each_chunk_is_sent_once_and_scored_like_offline(server, client, wire, tiny_model):
    probed = ProbedPolicy(WebsocketClientPolicy(server.url), "arm-p", stride=STRIDE, client=client)
    broker = ActionChunkBroker(probed, action_horizon=STRIDE)
    actions = env_steps(broker, PROMPTS[1], 12)
    assert np.array_equal(np.stack(actions), np.concatenate([c[:STRIDE] for c in BANK[PROMPTS[1]][:12]]))
    assert wait_until(lambda: len(wire.episodes("arm-p")) == 1, 10)
    (_r, episode), = wire.episodes("arm-p")
    assert wait_until(lambda: len(wire.scores("arm-p", episode)) == 12, 10)
    assert [m["step"] for _r, e, m in wire.of("chunk", "arm-p")] == list(range(12))
    scores = wire.scores("arm-p", episode)
    np.testing.assert_allclose([scores[k]["p"] for k in range(12)], offline_p(tiny_model, BANK[PROMPTS[1]][:12], PROMPTS[1]),
                               atol=1e-5)
    assert probed.last_score is not None and probed.last_score.step == 11
    probed.close()


def test_the_response_is_the_wrapped_policys_own_object_even_with_no_sidecar():
    class Local:
        def infer(self, obs):
            self.last = {"actions": BANK[PROMPTS[0]][obs["step"]], "extra": object()}
            return self.last

    inner = Local()
    with ProbeClient("tcp/127.0.0.1:9") as nowhere:  # nothing listens there
        probed = ProbedPolicy(inner, "arm-x", stride=STRIDE, client=nowhere)
        for k in range(5):
            assert probed.infer({"prompt": PROMPTS[0], "step": k}) is inner.last
        assert probed.reporter.drain()
        assert probed.stats()["chunks_sent"] == 5 and "scores" not in probed.stats()
        probed.close()


def test_reset_ends_the_episode_and_the_next_chunk_opens_another(server, client, wire):
    probed = ProbedPolicy(WebsocketClientPolicy(server.url), "arm-r", stride=STRIDE, client=client)
    broker = ActionChunkBroker(probed, action_horizon=STRIDE)
    env_steps(broker, PROMPTS[0], 3)
    broker.reset()  # what openpi's runtime does at every episode start
    env_steps(broker, PROMPTS[0], 2)
    assert wait_until(lambda: len(wire.episodes("arm-r")) == 2 and wire.ends("arm-r"), 10)
    first, _second = wire.episodes("arm-r")
    assert wire.ends("arm-r")[first]["meta"]["ended_by"] == "reset"
    probed.close()


def test_end_episode_sends_its_outcome(server, client, wire):
    probed = ProbedPolicy(WebsocketClientPolicy(server.url), "arm-e", stride=STRIDE, client=client)
    env_steps(ActionChunkBroker(probed, action_horizon=STRIDE), PROMPTS[2], 2)
    probed.end_episode("failure")
    assert wait_until(lambda: wire.ends("arm-e"), 10)
    (end,) = wire.ends("arm-e").values()
    assert end["outcome"] == "failure"
    probed.close()


class SlowPolicy:
    """A local policy whose inference takes longer than the idle gap."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def infer(self, obs: dict) -> dict:
        import time

        time.sleep(self.seconds)
        return {"actions": BANK[obs["prompt"]][int(obs["step"])]}


def test_a_policy_slower_than_the_idle_gap_keeps_its_calls_in_one_episode(client, wire):
    probed = ProbedPolicy(SlowPolicy(0.4), "arm-slow", stride=STRIDE, client=client, idle_gap=0.3)
    for k in range(4):  # back to back: the robot never pauses, the policy takes 0.4 s a call
        probed.infer({"prompt": PROMPTS[1], "step": k})
    assert wait_until(lambda: len(wire.of("chunk", "arm-slow")) == 4, 10)
    assert len(wire.episodes("arm-slow")) == 1 and probed.stats().get("episodes_ended_idle_gap", 0) == 0
    probed.close()
