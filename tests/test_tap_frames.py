"""The taps' frame helpers: read a few top-level values of a msgpack map, append one entry without
re-encoding the rest, and the openpi turn decoded with the project's validated array codec."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from actprobe.clients.msgpack_numpy import DecodeError
from actprobe.clients.taps.frames import append_entry, top_level_fields

openpi_numpy = pytest.importorskip("openpi_client.msgpack_numpy")


def openpi_turn(observation: bytes, response: bytes):
    """One openpi request's ``Turn`` as the tap makes it: the proxy reads the observation's and the
    response's fields, the reporter process builds the turn from them (``DecodeError`` for
    actions the codec refuses)."""
    from actprobe.clients.taps.openpi import observation_fields, response_fields
    from actprobe.clients.taps.reporter_process import turn_from_fields

    return turn_from_fields({**observation_fields(observation), **response_fields(response)})


def test_top_level_fields_returns_only_the_named_values_under_str_or_bytes_keys():
    frame = msgpack.packb({"observation/image": b"\x00" * 10_000, "prompt": "open the drawer", b"step": 3,
                           "nested": {"prompt": "not this one"}}, use_bin_type=True)
    assert top_level_fields(frame, ("prompt", "step", "missing")) == {"prompt": "open the drawer", "step": 3}


def test_top_level_fields_refuses_a_frame_that_is_not_a_map():
    with pytest.raises(ValueError):
        top_level_fields(msgpack.packb([1, 2, 3]), ("prompt",))


@pytest.mark.parametrize("entries", [0, 1, 15, 16, 65535])
def test_append_entry_adds_one_entry_and_keeps_every_original_byte(entries):
    original = {f"k{i}": i for i in range(entries)}
    frame = msgpack.packb(original, use_bin_type=True)
    header = 1 if entries < 16 else 3 if entries < 65536 else 5
    out = append_entry(frame, "actprobe", {"p": 0.25, "step": 7})
    assert msgpack.unpackb(out, raw=False) == {**original, "actprobe": {"p": 0.25, "step": 7}}
    new_header = 1 if entries + 1 < 16 else 3 if entries + 1 < 65536 else 5
    assert out[new_header : new_header + len(frame) - header] == frame[header:]


def test_an_appended_entry_is_read_by_openpis_own_decoder_beside_its_arrays():
    response = {"actions": np.arange(12, dtype=np.float32).reshape(4, 3), "state": np.arange(3)}
    out = openpi_numpy.unpackb(append_entry(openpi_numpy.packb(response), "actprobe", {"p": 0.5}))
    assert np.array_equal(out["actions"], response["actions"]) and np.array_equal(out["state"], response["state"])
    assert out["actprobe"] == {"p": 0.5}


def test_append_entry_refuses_a_frame_that_is_not_a_map():
    for frame in (b"", msgpack.packb([1]), msgpack.packb("text")):
        with pytest.raises(ValueError):
            append_entry(frame, "actprobe", {})


def test_the_openpi_turn_reads_prompt_marker_and_actions_from_openpi_frames():
    actions = np.random.default_rng(0).normal(size=(10, 7)).astype(np.float32)
    obs = openpi_numpy.packb({"prompt": "put the bowl on the plate", "actprobe/episode_end": "failure",
                              "observation/image": np.zeros((8, 8, 3), np.uint8)})
    turn = openpi_turn(obs, openpi_numpy.packb({"actions": actions, "state": np.arange(3)}))
    assert turn.prompt == "put the bowl on the plate" and turn.episode_end == "failure"
    assert turn.actions.dtype == np.float32 and np.array_equal(turn.actions, actions)


def test_the_openpi_turn_refuses_actions_the_codec_does_not_accept():
    obs = openpi_numpy.packb({"prompt": "x"})
    for bad in (openpi_numpy.packb({"actions": np.arange(14).reshape(2, 7)}),  # int64: not an action dtype
                msgpack.packb({"actions": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1, 1]}},
                              use_bin_type=True)):  # an object array: never built
        with pytest.raises(DecodeError) as info:
            openpi_turn(obs, bad)
        assert info.value.code == "bad_dtype"
    lying = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<f4", b"shape": [4, 7]}  # 8 bytes for 112
    with pytest.raises(DecodeError) as info:
        openpi_turn(obs, msgpack.packb({"actions": lying}, use_bin_type=True))
    assert info.value.code == "bad_shape"


def _masked_parts(payload: bytes, key: bytes, cuts: list[int]) -> list[tuple[bytes, bytes]]:
    """``payload`` masked with ``key`` (as a client sends it), cut at ``cuts``, each part with the
    key rotated to its offset (as ``Frame.view_parts`` gives them)."""
    masked = bytes(b ^ key[i & 3] for i, b in enumerate(payload))
    bounds = [0, *cuts, len(payload)]
    return [(masked[lo:hi], key[lo & 3:] + key[: lo & 3]) for lo, hi in zip(bounds, bounds[1:])]


@pytest.mark.parametrize("masked", [False, True], ids=["server", "client"])
def test_a_view_over_many_parts_reads_what_the_joined_payload_holds(masked):
    from actprobe.clients.taps.frames import View

    rng = np.random.default_rng(0)
    payload = rng.integers(0, 256, 9000, dtype=np.uint8).tobytes()
    cuts = sorted(rng.integers(0, len(payload), 600).tolist() + [100, 100, 100])  # empty parts too
    parts = _masked_parts(payload, b"\x11\x22\x33\x44", cuts) if masked else \
        [(payload[lo:hi], None) for lo, hi in zip([0, *cuts], [*cuts, len(payload)])]
    view = View(parts)
    for pos, n in [(0, 0), (0, 9000), (100, 1), (99, 2), (8999, 1), *rng.integers(0, 4500, (300, 2)).tolist()]:
        assert view.read(pos, n) == payload[pos : pos + n], (pos, n)


def test_a_frame_fed_a_byte_at_a_time_is_held_in_few_chunks():
    """Each chunk held costs some 200 bytes of objects: held one per byte, a frame trickled a byte
    at a time took 60 times its size in the tap (a review's run: +76 MB for 1.2 MB sent)."""
    from actprobe.clients.taps.frames import OP_BINARY, FrameScanner

    payload = msgpack.packb({"pad": b"\x07" * 20_000, "prompt": "wipe"}, use_bin_type=True)
    wire = bytes((0x80 | OP_BINARY, 127)) + len(payload).to_bytes(8, "big") + payload  # unmasked, as a server sends
    scanner = FrameScanner(limit=1 << 20)
    frames = [f for i in range(len(wire)) for f in scanner.feed(wire[i : i + 1])]
    (frame,) = frames
    assert frame.raw == wire
    assert len(frame.parts) <= len(wire) // 256, len(frame.parts)  # (it was one a byte)
