"""The MCAP log's layout (DESIGN §7): its topics, their encodings and the JSON schemas.

Topics are fixed; robot and episode live inside each message, so one channel per topic serves a
whole fleet and Foxglove can filter by field:

- ``/actprobe/chunk``: the raw action chunk, ``msgpack`` (an MCAP well-known encoding), with the
  array encoded by the project's one array codec (``actprobe.clients.msgpack_numpy``: openpi's
  ``{"__ndarray__": true, ...}`` map, little-endian, C order, float16/32/64), exactly the chunk
  that came over the wire;
- ``/actprobe/features``, ``/actprobe/score``, ``/actprobe/alert``, ``/actprobe/episode``: ``json``
  with ``jsonschema`` schemas (``SCHEMAS``) so Foxglove can list and plot their fields.

Every record's MCAP ``log_time`` is the sidecar's wall clock when it logged it; ``publish_time``
is the sender's ``t_ns`` when the message carries one. This module is the layout's one source:
the writer, the reader, ``recover`` and the episode loader all take their names from here.
"""

from __future__ import annotations

from typing import Any

from ..clients.protocol import OUTCOMES as EPISODE_OUTCOMES  # what an end record's outcome can be

MCAP_MAGIC = b"\x89MCAP0\r\n"

TOPIC_CHUNK = "/actprobe/chunk"
TOPIC_FEATURES = "/actprobe/features"
TOPIC_SCORE = "/actprobe/score"
TOPIC_ALERT = "/actprobe/alert"
TOPIC_EPISODE = "/actprobe/episode"

# End-record reasons that do not end the episode: it went on elsewhere, or may have. "moved": a
# replica gave the episode's shard to another replica; "log_ended": ``recover`` closed an episode
# a killed sidecar left open. A later record of the same episode (in any file) supersedes them.
END_MOVED = "moved"
END_LOG_ENDED = "log_ended"
PROVISIONAL_END_REASONS = (END_MOVED, END_LOG_ENDED)

_NUMBER = {"type": "number"}
_OPT_NUMBER = {"type": ["number", "null"]}  # null: absent, or not finite
_INT = {"type": "integer"}
_OPT_INT = {"type": ["integer", "null"]}
_OPT_STR = {"type": ["string", "null"]}
_KEY = {"type": "string", "minLength": 1}
_EPISODE_KEYS = {"robot": _KEY, "episode": _KEY, "step": {"type": "integer", "minimum": 0}}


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
            "Un-normalised probe inputs of one decision step",
            {**_EPISODE_KEYS, "tce": _OPT_NUMBER, "acm": _OPT_NUMBER, "time": _OPT_NUMBER},
            ["robot", "episode", "step", "tce", "acm", "time"],
        ),
    ),
    TOPIC_SCORE: (
        "actprobe.Score",
        _object(
            "The sidecar's reply to one chunk",
            {
                **_EPISODE_KEYS,
                "p": _OPT_NUMBER,
                "p_max": _OPT_NUMBER,
                "alert": {"type": "boolean"},
                "tau": _OPT_NUMBER,
                "t_ns": _OPT_INT,
                "status": {"enum": ["ok", "resync", "error"]},
                "error_code": _OPT_STR,
            },
            ["robot", "episode", "step", "p", "p_max", "alert", "tau", "t_ns", "status"],
        ),
    ),
    TOPIC_ALERT: (
        "actprobe.Alert",
        _object(
            "An episode's first alert",
            {**_EPISODE_KEYS, "p": _NUMBER, "p_max": _NUMBER, "tau": _NUMBER, "task": _OPT_STR, "t_ns": _OPT_INT},
            ["robot", "episode", "step", "p", "p_max", "tau", "task", "t_ns"],
        ),
    ),
    TOPIC_EPISODE: (
        "actprobe.Episode",
        _object(
            "An episode's start (header) or end (summary)",
            {
                "event": {"enum": ["start", "end"]},
                "robot": _KEY,
                "episode": _KEY,
                "task": _OPT_STR,
                "meta": {"type": "object"},
                # start
                "task_embedding_given": {"type": "boolean"},
                "task_embedding": {"type": ["array", "null"], "items": _NUMBER},
                "timeout": _OPT_INT,
                "stride": _INT,
                "t_ns": _OPT_INT,
                # end
                "outcome": {"enum": list(EPISODE_OUTCOMES)},
                "steps": {"type": "integer", "minimum": 0},
                "p_max": {"type": ["number", "null"]},
                "alerted": {"type": "boolean"},
                "first_alert_step": _OPT_INT,
                "reason": {"type": "string"},
            },
            ["event", "robot", "episode", "task", "meta"],
            allOf=[
                {
                    "if": {"properties": {"event": {"const": "start"}}},
                    "then": {"required": ["task_embedding_given", "timeout", "stride", "t_ns"]},
                },
                {
                    "if": {"properties": {"event": {"const": "end"}}},
                    "then": {"required": ["outcome", "steps", "p_max", "alerted", "first_alert_step", "reason"]},
                },
            ],
        ),
    ),
}
