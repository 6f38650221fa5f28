"""Every channel the sidecar writes opens in Foxglove (DESIGN §7, §13).

The rules are Foxglove's own reader, written down from its source (foxglove/studio,
``packages/mcap-support/src``):

- ``parseChannel.ts`` (commit 6f5297d): the message encodings it decodes and the schema
  encoding each needs: ``json`` with a ``jsonschema`` schema (or none), ``protobuf`` with a
  ``protobuf`` schema, ``flatbuffer``, ``ros1`` (``ros1msg``), ``cdr`` (``ros2msg``, ``ros2idl``,
  ``omgidl``); anything else, msgpack included, is "Unsupported encoding";
- ``parseJsonSchema.ts`` (commit 9abf665, ``addFieldsRecursive``): the root and every nested
  object must be ``"type": "object"`` with ``properties``; a field with ``oneOf`` must have only
  numeric ``const`` alternatives; otherwise its ``type`` must be one string of boolean, string
  (``contentEncoding`` absent or base64), number, integer, object (recursively) or array, whose
  ``items`` must have a ``type`` of boolean, string (no contentEncoding), number, integer or
  object; ``null``, a missing type and a list of types throw;
- ``parseProtobufSchema.ts`` (commit 1567f5a): the schema data is a binary
  ``FileDescriptorSet``, the schema name a fully-qualified message in it
  (``root.lookupType(schemaName)``), and each message decodes with that type. Foxglove uses
  protobufjs; here the reference protobuf library (``google.protobuf``) plays that part.

A check that cannot fail is worth nothing: the same rules reject the schemas and the chunk
encoding of a log written before this layout (``tests/data/log_v0_1.mcap``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap")
jsonschema = pytest.importorskip("jsonschema")
pytest.importorskip("google.protobuf")
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from actprobe.bench.synthetic import TASKS, random_walk_episode  # noqa: E402
from actprobe.clients import protocol as proto  # noqa: E402
from actprobe.clients.msgpack_numpy import packb  # noqa: E402
from actprobe.logs.chunk_proto import decode_chunk, encode_chunk  # noqa: E402
from actprobe.logs.reader import LogStream, decode_message  # noqa: E402
from actprobe.logs.schema import SCHEMAS, TOPIC_CHUNK  # noqa: E402
from actprobe.models.artifact import load_probe  # noqa: E402
from actprobe.sidecar.config import ServeConfig  # noqa: E402
from actprobe.sidecar.engine import CHUNK, END, ROBOT_GONE, Engine  # noqa: E402

OLD_LOG = Path(__file__).parent / "data" / "log_v0_1.mcap"

# parseChannel.ts: message encoding -> the schema encodings it accepts (None: no schema)
FOXGLOVE_ENCODINGS = {"json": {"jsonschema", None}, "protobuf": {"protobuf"}, "flatbuffer": {"flatbuffer"},
                      "ros1": {"ros1msg"}, "cdr": {"ros2msg", "ros2idl", "omgidl"}}
_SCALARS = ("boolean", "string", "number", "integer")


def json_schema_errors(schema: object, where: str) -> list[str]:
    """What Foxglove's parseJsonSchema would throw on (addFieldsRecursive), every problem listed."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f'{where}: expected "type": "object", got {schema.get("type") if isinstance(schema, dict) else schema!r}']
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{where}: an object without properties"]
    errors = []
    for name, field in props.items():
        at = f"{where}.{name}"
        if isinstance(field.get("oneOf"), list):
            if not all(isinstance(alt, dict) and isinstance(alt.get("const"), (int, float)) for alt in field["oneOf"]):
                errors.append(f"{at}: oneOf alternatives must have number values")
            continue
        kind = field.get("type")
        if kind in ("boolean", "number", "integer"):
            continue
        if kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                errors.append(f"{at}: unsupported contentEncoding {field['contentEncoding']!r}")
        elif kind == "object":
            errors += json_schema_errors(field, at)
        elif kind == "array":
            items = field.get("items")
            item_kind = items.get("type") if isinstance(items, dict) else None
            if item_kind == "object":
                errors += json_schema_errors(items, at + "[]")
            elif item_kind not in _SCALARS or (item_kind == "string" and items.get("contentEncoding") is not None):
                errors.append(f"{at}: unsupported type {item_kind!r} for array items")
        else:
            errors.append(f"{at}: unsupported type {kind!r}")
    return errors


def protobuf_type(schema_name: str, schema_data: bytes):
    """parseProtobufSchema: the FileDescriptorSet decoded, the schema name looked up."""
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema_data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def foxglove_errors(schema, channel) -> list[str]:
    """Why Foxglove could not open this channel (parseChannel), if it could not."""
    encoding = schema.encoding if schema is not None else None
    accepted = FOXGLOVE_ENCODINGS.get(channel.message_encoding)
    if accepted is None:
        return [f"{channel.topic}: unsupported message encoding {channel.message_encoding!r}"]
    if encoding not in accepted:
        return [f"{channel.topic}: message encoding {channel.message_encoding} with schema encoding {encoding!r}"]
    if channel.message_encoding == "json" and schema is not None and schema.data:
        return json_schema_errors(json.loads(schema.data), schema.name)
    if channel.message_encoding == "protobuf":
        try:
            protobuf_type(schema.name, schema.data)
        except Exception as exc:  # what lookupType / FileDescriptorSet.decode would throw
            return [f"{channel.topic}: {exc}"]
    return []


# ---- the rules catch what they must ------------------------------------------------------------------

def test_the_rules_reject_the_previous_layout():
    channels = {}
    for schema, channel, _ in LogStream(OLD_LOG).raw():
        channels[channel.topic] = foxglove_errors(schema, channel)
    assert channels[TOPIC_CHUNK] == ["/actprobe/chunk: unsupported message encoding 'msgpack'"]
    found = "\n".join(e for errs in channels.values() for e in errs)
    assert "actprobe.Score.p: unsupported type ['number', 'null']" in found
    assert "actprobe.Score.status: unsupported type None" in found  # an enum with no type
    assert "actprobe.Episode.meta: an object without properties" in found
    assert all(channels[topic] for topic in SCHEMAS)  # every JSON channel had a problem


def test_the_rules_accept_what_foxglove_reads():
    ok = {"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "string", "contentEncoding": "base64"},
        "c": {"type": "array", "items": {"type": "object", "properties": {"x": {"type": "integer"}}}},
        "d": {"oneOf": [{"title": "A", "const": 1}, {"title": "B", "const": 2}]},
        "e": {"type": "object", "properties": {}}}}
    assert json_schema_errors(ok, "T") == []
    assert json_schema_errors({"type": "object", "properties": {"f": {"type": "array"}}}, "T") == \
        ["T.f: unsupported type None for array items"]


# ---- every channel a sidecar writes ------------------------------------------------------------------

def _chunk(robot, episode, step, actions, **extra):
    key = proto.episode_key("actprobe", robot, episode, "chunk")
    return CHUNK, key, packb(proto.chunk_message(step, actions, 8, 1_000 + step, **extra)), time.perf_counter_ns()


def _end(robot, episode, outcome):
    return END, proto.episode_key("actprobe", robot, episode, "end"), packb(proto.end_message(outcome, {"n": 1})), 0


def sidecar_log(tiny_model, folder: Path) -> Path:
    """A log with every kind of record: text and embedding tasks, float16/32/64 chunks, an
    alert, an error reply, a resync, a replay, a restart, an end and a lost robot."""
    probe, embedder = load_probe(str(tiny_model))
    engine = Engine(ServeConfig(model=str(tiny_model), listen=[], log_dir=str(folder), alpha=0.95), probe, embedder,
                    "foxglove-test")
    rng = np.random.default_rng(3)
    vector = rng.normal(size=probe.embed_dim).astype(np.float32)
    events = []
    for k, c in enumerate(random_walk_episode(rng, 12, fail=True)):  # alerts at tau(0.95)
        events.append(_chunk("arm-1", "e1", k, c, **({"task": TASKS["task_0"]} if k == 0 else {})))
    events.append(_end("arm-1", "e1", "failure"))
    for k, c in enumerate(random_walk_episode(rng, 4)):
        events.append(_chunk("arm-2", "e1", k, c.astype(np.float16),
                             **({"task_embedding": vector, "meta": {"site": "lab", "none": None}} if k == 0 else {})))
    bad = random_walk_episode(rng, 1)[0].astype(np.float64)
    bad[0, 0] = np.nan
    events.append(_chunk("arm-2", "e1", 4, bad))  # error reply: not_finite
    events.append(_chunk("arm-3", "e9", 5, bad[1:]))  # resync: no state for it
    for k, c in enumerate(random_walk_episode(rng, 3)):
        events.append(_chunk("arm-4", "e1", k, c.astype(np.float64), **({"task": TASKS["task_1"]} if k == 0 else {})))
    events.append(_chunk("arm-4", "e1", 0, random_walk_episode(rng, 1)[0], task=TASKS["task_1"]))  # restart
    events.append((ROBOT_GONE, "arm-4", None, 0))
    for event in events:
        engine.process([event])
    chunks = random_walk_episode(rng, 3)  # the client's replay after a sidecar restart
    engine.process([_chunk("arm-5", "e1", k, c, replay=True, want_score=k == 2,
                           **({"task": TASKS["task_2"]} if k == 0 else {})) for k, c in enumerate(chunks)])
    engine.process([_end("arm-2", "e1", "success")])
    engine.close()
    (path,) = folder.glob("*.mcap")
    return path


def test_every_channel_the_sidecar_writes_opens_in_foxglove(tiny_model, tmp_path):
    path = sidecar_log(tiny_model, tmp_path)
    seen: dict[str, int] = {}
    kinds = set()
    for schema, channel, message in LogStream(path).raw():
        if channel.topic not in seen:
            assert foxglove_errors(schema, channel) == [], channel.topic
            seen[channel.topic] = 0
        seen[channel.topic] += 1
        record = decode_message(channel, message.data)
        if channel.message_encoding == "json":
            raw = json.loads(message.data)
            assert None not in raw.values(), (channel.topic, raw)  # absent, never null
            jsonschema.validate(raw, json.loads(schema.data))
            kinds.add((channel.topic, raw.get("status") or raw.get("event") or ""))
        else:
            parsed = protobuf_type(schema.name, schema.data).FromString(message.data)  # what Foxglove decodes
            values = parsed.actions_f64 if record["actions"].dtype == np.float64 else parsed.actions
            assert (parsed.robot, parsed.episode, parsed.step, parsed.stride, parsed.replay) == \
                (record["robot"], record["episode"], record["step"], record["stride"], record["replay"])
            assert list(parsed.shape) == list(record["actions"].shape) and parsed.dtype == record["actions"].dtype.str
            np.testing.assert_array_equal(np.asarray(values, record["actions"].dtype), record["actions"].ravel())
            assert parsed.t_ns == record["t_ns"] and parsed.HasField("t_ns")
            kinds.add((channel.topic, parsed.dtype))
    assert set(seen) == {TOPIC_CHUNK, *SCHEMAS}
    assert {("/actprobe/score", s) for s in ("ok", "error", "resync")} <= kinds
    assert {("/actprobe/episode", "start"), ("/actprobe/episode", "end"), ("/actprobe/alert", "")} <= kinds
    assert {(TOPIC_CHUNK, d) for d in ("<f2", "<f4", "<f8")} <= kinds


# ---- the chunk record ------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("t_ns", [None, -(2**63), 0, 2**63 - 1])
def test_a_chunk_record_gives_back_the_chunk_exactly(dtype, t_ns):
    actions = np.random.default_rng(1).normal(size=(5, 3)).astype(dtype)
    record = decode_chunk(encode_chunk("r-1", "é", 2**40, actions, 2**33, t_ns, True))
    assert record["actions"].dtype == actions.dtype and np.array_equal(record["actions"], actions)
    assert (record["robot"], record["episode"], record["step"], record["stride"], record["t_ns"], record["replay"]) == \
        ("r-1", "é", 2**40, 2**33, t_ns, True)


def test_a_chunk_serialised_by_another_protobuf_writer_reads_the_same(tmp_path):
    """Fields in number order, as protobuf libraries write them (not the writer's fast order)."""
    from actprobe.logs.chunk_proto import SCHEMA_NAME, descriptor_set

    actions = np.arange(8, dtype=np.float32).reshape(2, 4)
    message = protobuf_type(SCHEMA_NAME, descriptor_set())(
        robot="r", episode="e", step=7, shape=[2, 4], dtype="<f4", actions=actions.ravel().tolist(), stride=3)
    record = decode_chunk(message.SerializeToString())
    assert np.array_equal(record["actions"], actions) and record["t_ns"] is None and record["step"] == 7
    assert (record["stride"], record["replay"]) == (3, False)
