"""The thin client reads a score reply whatever the type of its map keys: the sidecar writes str
keys, a sidecar in another language may write bin (bytes) keys as openpi does, and where one map
has a name both ways, the str key counts (DESIGN §5). A real Zenoh session on loopback plays that
other sidecar."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from actprobe.clients import ProbeClient
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import unpackb
from actprobe.clients.session import open_session
from actprobe.sidecar.launcher import free_endpoint

SIDECAR = "other-lang"


def _other_sidecar(endpoint: str, write):
    """A session that answers every chunk with ``write(score_message_map)`` packed as msgpack."""
    s = open_session(mode="peer", listen=[endpoint], connect=(), multicast_scouting=False)
    token = s.liveliness().declare_token(proto.sidecar_token_key(proto.DEFAULT_PREFIX, SIDECAR))

    def answer(sample) -> None:
        key = str(sample.key_expr)
        _, robot, episode, _ = proto.parse_episode_key(key, proto.DEFAULT_PREFIX)
        chunk = unpackb(sample.payload.to_bytes())
        reply = proto.score_message(robot, episode, chunk["step"], 0.25, 0.25, False, 0.5, {"name": "x"},
                                    chunk["t_ns"], SIDECAR)
        s.put(key[: -len("chunk")] + "score", msgpack.packb(write(reply), use_bin_type=True))

    sub = s.declare_subscriber(proto.chunk_and_end_key(proto.DEFAULT_PREFIX), answer)
    return s, [sub, token]


def _score_one_chunk(write) -> object:
    endpoint = free_endpoint()
    s, decls = _other_sidecar(endpoint, write)
    try:
        with ProbeClient(endpoint, reply_timeout=2) as client:
            assert client.wait_for_sidecar(10)
            ep = client.episode("robot-1", "ep-1", task="pick up the red block")
            return ep.score(np.zeros((4, 2), np.float32))
    finally:
        for d in decls:
            d.undeclare()
        s.close()


@pytest.mark.parametrize("keys", ["str", "bytes"])
def test_a_score_reply_is_read_with_str_or_bytes_keys(keys):
    score = _score_one_chunk(lambda m: m if keys == "str" else {k.encode(): v for k, v in m.items()})
    assert (score.step, score.p, score.p_max, score.alert, score.tau, score.sidecar) == (0, 0.25, 0.25, False, 0.5, SIDECAR)


def test_a_str_key_wins_over_the_same_name_as_bytes():
    score = _score_one_chunk(lambda m: {**{k.encode(): (0.9 if k == "p" else v) for k, v in m.items()}, **m})
    assert score.p == 0.25
