"""The MCAP log's layout (DESIGN §7): its topics, their encodings and the JSON schemas.

Topics are fixed; robot and episode live inside each message, so one channel per topic serves a
whole fleet and Foxglove can filter by field:

- ``/actprobe/chunk``: the raw action chunk, ``protobuf`` message ``actprobe.Chunk``
  (``chunk_proto.py``: the actions as a flat packed float list beside their shape and dtype),
  exactly the chunk that came over the wire. Logs written before it hold ``msgpack`` records
  (the array as openpi's ``{"__ndarray__": true, ...}`` map); the reader reads both;
- ``/actprobe/features``, ``/actprobe/score``, ``/actprobe/alert``, ``/actprobe/episode``: ``json``
  with ``jsonschema`` schemas (``SCHEMAS``) so Foxglove can list and plot their fields.

Every channel opens in Foxglove (DESIGN §13): the JSON schemas keep to what Foxglove's schema
reader takes (``parseJsonSchema`` in foxglove/studio: an object has ``properties``; every field
has exactly one ``type``, a string; enums are typed strings; array items are typed), so a value
the sidecar does not have is an absent field, never ``null`` (earlier logs wrote ``null``, and
their schemas used ``["number", "null"]``: they read here as before). ``tests/test_foxglove_logs.py``
applies those rules to every channel the sidecar writes.

Every record's MCAP ``log_time`` is the sidecar's wall clock when it logged it; ``publish_time``
is the sender's ``t_ns`` when the message carries one. This module is the layout's one source:
the writer, the reader, ``recover`` and the episode loader all take their names from here.
"""

from __future__ import annotations

from typing import Any

from ..clients.protocol import ERRORS, INT64_MAX, MIN_TIMEOUT, short
from ..clients.protocol import OUTCOMES as EPISODE_OUTCOMES  # what an end record's outcome can be
from . import chunk_proto

MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_CHUNK = "/actprobe/chunk"
TOPIC_FEATURES = "/actprobe/features"
TOPIC_SCORE = "/actprobe/score"
TOPIC_ALERT = "/actprobe/alert"
TOPIC_EPISODE = "/actprobe/episode"

# End-record reasons that do not end the episode: the sidecar closed it without the client's
# end, and the client may go on with it (a resync replays it there or elsewhere). "moved": a
# replica gave the episode's shard to another replica; "log_ended": ``recover`` closed an episode
# a killed sidecar left open; "liveliness": the robot's token went (a router restart, a link
# blip: the robot may come back within seconds); "idle": no chunk for ``idle_timeout``. A later
# record of the same episode (in any file) supersedes them; if none does, their outcome stands.
END_MESSAGE = "end"  # the robot's own end message (final)
END_RESTART = "restart"  # a new step 0 under the same name closed the one before (final)
END_MOVED = "moved"
END_LOG_ENDED = "log_ended"
END_LIVELINESS = "liveliness"
END_IDLE = "idle"
PROVISIONAL_END_REASONS = (END_MOVED, END_LOG_ENDED, END_LIVELINESS, END_IDLE)

# The chunk channel: protobuf, schema = the binary FileDescriptorSet of actprobe.Chunk.
CHUNK_MESSAGE_ENCODING = "protobuf"
CHUNK_SCHEMA_ENCODING = "protobuf"
CHUNK_SCHEMA_NAME = chunk_proto.SCHEMA_NAME

_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_KEY = {"type": "string", "minLength": 1}
_T_NS = {"type": "integer", "description": "the sender's clock (ns), when it sent one"}
_EPISODE_KEYS = {"robot": _KEY, "episode": _KEY, "step": {"type": "integer", "minimum": 0}}


def _enum(values) -> dict:
    return {"type": "string", "enum": list(values)}


def _when(field: str, value: str, required: list[str]) -> dict:
    """jsonschema's conditional requirement (Foxglove ignores it; draft-07 validators check it)."""
    return {"if": {"properties": {field: {"const": value}}, "required": [field]}, "then": {"required": required}}


def _object(title: str, properties: dict, required: list[str], **extra: Any) -> dict:
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": required,
        **extra,
    }


# Schema name -> JSON schema, per JSON topic.
SCHEMAS: dict[str, tuple[str, dict]] = {
    TOPIC_FEATURES: (
        "actprobe.Features",
        _object(
            "Un-normalised probe inputs of one decision step (a value that is not finite is absent)",
            {**_EPISODE_KEYS, "tce": _NUMBER, "acm": _NUMBER, "time": _NUMBER},
            ["robot", "episode", "step"],
        ),
    ),
    TOPIC_SCORE: (
        "actprobe.Score",
        _object(
            "The sidecar's reply to one chunk (p and p_max only when status is ok)",
            {
                **_EPISODE_KEYS,
                "p": _NUMBER,
                "p_max": _NUMBER,
                "alert": _BOOL,
                "tau": _NUMBER,
                "t_ns": _T_NS,
                "status": _enum(["ok", "resync", "error"]),
                "error_code": _enum(sorted(ERRORS)),
            },
            ["robot", "episode", "step", "alert", "tau", "status"],
            allOf=[_when("status", "ok", ["p", "p_max"]), _when("status", "error", ["error_code"])],
        ),
    ),
    TOPIC_ALERT: (
        "actprobe.Alert",
        _object(
            "An episode's first alert",
            {**_EPISODE_KEYS, "p": _NUMBER, "p_max": _NUMBER, "tau": _NUMBER, "task": _STR, "t_ns": _T_NS},
            ["robot", "episode", "step", "p", "p_max", "tau"],
        ),
    ),
    TOPIC_EPISODE: (
        "actprobe.Episode",
        _object(
            "An episode's start (header) or end (summary)",
            {
                "event": _enum(["start", "end"]),
                "robot": _KEY,
                "episode": _KEY,
                "task": _STR,
                "meta": {"type": "object", "properties": {}, "description": "the client's meta map, logged as is"},
                # start
                "task_embedding_given": _BOOL,
                "task_embedding": {"type": "array", "items": _NUMBER},
                "timeout": _INT,
                "stride": _INT,
                "t_ns": _T_NS,
                # end
                "outcome": _enum(EPISODE_OUTCOMES),
                "steps": {"type": "integer", "minimum": 0},
                "p_max": _NUMBER,
                "alerted": _BOOL,
                "first_alert_step": _INT,
                "reason": _STR,
            },
            ["event", "robot", "episode", "meta"],
            allOf=[_when("event", "start", ["task_embedding_given", "stride"]),
                   _when("event", "end", ["outcome", "steps", "alerted", "reason"])],
        ),
    ),
}


_F32_MAX = 3.4028234663852886e38  # an embedding is read as float32: finite there


def episode_record_problem(record: Any) -> str | None:
    """Why an ``/actprobe/episode`` record cannot be read (None when it can): the fields the
    readers use (``episodes.py``, ``summary.py``, ``recover.py``) must have the types the writer
    gives them; absent or null optional fields are fine (earlier logs wrote ``null``). A record the
    sidecar cannot have written (a hand-made or damaged log's) is left out by the readers, not
    trusted: a robot that is not a string, an unknown outcome, meta that is not an object, ..."""
    if not isinstance(record, dict):
        return f"not a JSON object ({type(record).__name__})"
    event = record.get("event")
    if event != "start" and event != "end":
        return f"event {short(event, 40)} is neither start nor end"
    for name in ("robot", "episode"):
        if not isinstance(record.get(name), str):
            return f"{name} {short(record.get(name), 40)} is not a string"
    meta = record.get("meta")
    if meta is not None and not isinstance(meta, dict):
        return f"meta {short(meta, 40)} is not an object"
    if event == "end":
        outcome = record.get("outcome")
        if not isinstance(outcome, str) or outcome not in EPISODE_OUTCOMES:
            return f"outcome {short(outcome, 40)} is not one of {', '.join(EPISODE_OUTCOMES)}"
        return None
    task, timeout, embedding = record.get("task"), record.get("timeout"), record.get("task_embedding")
    if task is not None and not isinstance(task, str):
        return f"task {short(task, 40)} is not a string"
    if timeout is not None and (type(timeout) is not int or timeout < MIN_TIMEOUT):  # the protocol's bound
        return f"timeout {short(timeout, 40)} is not an integer of at least {MIN_TIMEOUT}"
    if embedding is not None and not (
        isinstance(embedding, list) and embedding
        and all(type(x) in (int, float) and -_F32_MAX <= x <= _F32_MAX for x in embedding)  # (NaN compares False)
    ):
        return "task_embedding is not a list of finite numbers"
    return None


def _is_step(value: Any) -> bool:
    return type(value) is int and 0 <= value <= INT64_MAX


def score_record_problem(record: Any) -> str | None:
    """``episode_record_problem`` for an ``/actprobe/score`` or ``/actprobe/alert`` record (what
    ``recover`` and ``actprobe plot`` read of it): robot and episode strings, the step an integer
    in the protocol's range, p, p_max and tau numbers when present."""
    if not isinstance(record, dict):
        return f"not a JSON object ({type(record).__name__})"
    for name in ("robot", "episode"):
        if not isinstance(record.get(name), str):
            return f"{name} {short(record.get(name), 40)} is not a string"
    if not _is_step(record.get("step")):
        return f"step {short(record.get('step'), 40)} is not a step"
    for name in ("p", "p_max", "tau"):
        if record.get(name) is not None and type(record[name]) not in (int, float):
            return f"{name} {short(record[name], 40)} is not a number"
    return None
