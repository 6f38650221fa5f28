"""Wire protocol v1 (DESIGN §5): key expressions, shards, key-chunk rules, error codes and the
validation of chunk / end messages. Shared by the thin client and the sidecar: one source of truth.

Key expressions (``prefix`` defaults to ``actprobe``)::

    {prefix}/{shard}/{robot}/{episode}/chunk   policy -> sidecar   one action chunk
    {prefix}/{shard}/{robot}/{episode}/end     policy -> sidecar   the episode is over
    {prefix}/{shard}/{robot}/{episode}/score   sidecar -> policy   one reply per chunk
    {prefix}/{shard}/{robot}/{episode}/alert   sidecar -> policy   once, on first crossing
    {prefix}/@sidecar/{id}                     liveliness token of a sidecar
    {prefix}/@sidecar/{id}/status              queryable: JSON status
    {prefix}/@robot/{robot}                    liveliness token of a policy process
    {prefix}/{shard}/{robot}/@flush            queryable (sidecar): answered once the sidecar has
                                               handled what that robot sent before the query

``shard`` = two lowercase hex digits of ``crc32(robot utf-8) % 256``.

Extensions to DESIGN §5 (documented in docs/protocol.md): replies carry ``robot``, ``episode``
and ``sidecar`` (the replying sidecar's id, so a client notices a restarted sidecar); a replayed
chunk (``replay: true``) is answered only if it also carries ``want_score: true``, which the
client sets on the last resent chunk and on any resent chunk whose score it still awaits; an
``end`` with ``want_ack: true`` (and its ``t_ns``) is answered on the score key with status
``ended`` once taken, and the same end resent is acknowledged again but logged once.
"""

from __future__ import annotations

import json
import math
import re
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import msgpack
import numpy as np

from .msgpack_numpy import DecodeError, _ext_hook, decode_array, encode_array, is_array_map, packb

VERSION = 1
DEFAULT_PREFIX = "actprobe"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENCODING = "application/msgpack"
STATUS_ENCODING = "application/json"
MAX_PAYLOAD = 1 << 20  # bytes; the sidecar's default limit on a chunk message
# Largest |value| accepted in actions and embeddings. No robot command comes near it, and beyond
# it the squared differences of TCE overflow float32 in the LSTM input, so one finite but absurd
# chunk would leave the episode's state NaN (never alerting again).
MAX_ABS_VALUE = 1e6
MIN_TIMEOUT = 2  # an episode budget T of fewer chunks has no time input: it is k / (T - 1)
OUTCOMES = ("success", "failure", "unknown", "aborted")

# A replay batch (docs/protocol.md): at most this many chunk messages in one put, and the client
# starts a new batch past MAX_BATCH_BYTES of them (a bigger chunk goes alone)
MAX_BATCH_CHUNKS = 64
MAX_BATCH_BYTES = 256 * 1024


def max_message_bytes(max_payload: int = MAX_PAYLOAD) -> int:
    """The largest message a reader of chunks under ``max_payload`` needs to read (a sidecar, a
    router in front of sidecars): a replay batch, MAX_BATCH_BYTES past a first chunk of up to
    max_payload, with as much again of headroom, so a chunk somewhat over max_payload is still
    read and answered ``too_large``. What they read no more of: clients/session.set_max_message_size."""
    return 2 * max_payload + MAX_BATCH_BYTES


MAX_KEY_CHUNK = 64  # characters of a robot, episode or sidecar id
_CHUNK_RE = re.compile(rf"[A-Za-z0-9_.\-]{{1,{MAX_KEY_CHUNK}}}")
# Deepest nesting of a 'meta' map (maps and lists): logged as JSON, so it must stay shallow.
MAX_META_DEPTH = 16


def short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: error messages and log lines quote what was
    sent, and what was sent can be a 10 kB name."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 15]}... ({len(text)} chars)"


def printable(text: str) -> str:
    """``text`` with every character a terminal would act on (ANSI escapes, carriage returns,
    other control characters) written as its escape: names and task texts from a log or a peer
    are printed on an operator's terminal."""
    return text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


# Error codes in ``error.code`` (status "error") of a sidecar reply, and the one the client
# itself raises (``episode_ended``). Every ProtocolError / ProbeError code is one of these.
ERRORS = {
    "not_msgpack": "the payload is not msgpack",
    "not_a_map": "the payload is not a msgpack map",
    "bad_version": "the map's 'v' is not 1",
    "missing_field": "a required field is missing",
    "bad_field": "a field has the wrong type or value",
    "bad_dtype": "an array has a dtype other than <f2, <f4, <f8",
    "bad_shape": "the action chunk is not a non-empty 2-D (H, D) array, or its data does not match its shape",
    "dim_changed": "the action dimension D changed mid-episode",
    "not_finite": "the chunk (or task embedding) contains NaN or Inf",
    "too_large": "the payload is over the sidecar's size limit",
    "bad_step": "the step skips or repeats the episode's sequence",
    "bad_key": "robot or episode is not a valid key chunk, or the shard does not match the robot",
    "bad_embedding": "the task embedding has the wrong dimension",
    "unknown_task": "the task text cannot be embedded by this model (e.g. a table-only embedder)",
    "too_many_episodes": "the sidecar, or this robot, holds its maximum number of open episodes",
    "rate_limited": "this robot is over a rate quota of the sidecar (messages per second, new task texts, queued chunks)",
    "internal": "the sidecar failed on this chunk (a bug: please report it)",
    "episode_ended": "client side: the episode ended (end() was called) before this chunk was scored",
    "reply_lost": "client side: this chunk's score was lost in flight and the sidecar has scored later steps since",
    "client_closed": "client side: the client was closed before this chunk was scored (or before it was sent)",
}
CLIENT_ERRORS = ("episode_ended", "reply_lost", "client_closed")  # raised by the client itself, never in a sidecar's reply


class ProtocolError(ValueError):
    """Bad input, with the error code the sidecar reports for it."""

    def __init__(self, code: str, message: str, fields: dict | None = None) -> None:
        if code not in ERRORS:
            raise ValueError(f"unknown protocol error code {code!r} (add it to protocol.ERRORS)")
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message
        self.fields = fields or {}  # extra reply fields (bad_step: expected_step)

    def __reduce__(self):  # rebuilt from its fields: raised in a worker process, it reaches the parent
        return type(self), (self.code, self.message, self.fields)


SHARDS = 256  # a robot's shard: crc32 of its name mod SHARDS, two hex digits (DESIGN §5)


def shard(robot: str) -> str:
    return f"{zlib.crc32(robot.encode('utf-8')) % SHARDS:02x}"


def is_key_chunk(name: Any) -> bool:
    """Whether ``name`` is one valid key chunk ``[A-Za-z0-9_.-]{1,64}``."""
    return isinstance(name, str) and _CHUNK_RE.fullmatch(name) is not None


def check_key_chunk(name: Any, what: str = "name") -> str:
    """``name`` if it is a valid single key chunk ``[A-Za-z0-9_.-]{1,64}`` (so never ``@...``)."""
    if not is_key_chunk(name):
        raise ProtocolError("bad_key", f"{what} {short(name)} is not a valid key chunk ([A-Za-z0-9_.-]{{1,64}})")
    return name


def status_documents(payloads: Iterable[bytes]) -> list[dict]:
    """The status documents among query answers, sorted by sidecar id: JSON objects only. Anyone
    can answer the status key (without a fleet's ACL), so an answer that is not one is left out
    rather than allowed to fail the caller's whole query."""
    docs = []
    for payload in payloads:
        try:
            doc = json.loads(payload)
        except ValueError:  # not JSON, not UTF-8
            continue
        if isinstance(doc, dict):
            docs.append(doc)
    return sorted(docs, key=lambda d: str(d.get("id")))


def check_prefix(prefix: Any) -> str:
    """``prefix`` if it is one or more valid key chunks joined by ``/`` (``actprobe``,
    ``site-1/actprobe``): no wildcard, no empty chunk, nothing Zenoh would refuse or expand."""
    if not isinstance(prefix, str) or not all(is_key_chunk(part) for part in prefix.split("/")):
        raise ProtocolError("bad_key", f"prefix {short(prefix)} is not key chunks ([A-Za-z0-9_.-]{{1,64}}) joined by '/'")
    return prefix


def episode_key(prefix: str, robot: str, episode: str, kind: str) -> str:
    return f"{prefix}/{shard(robot)}/{robot}/{episode}/{kind}"


def robot_token_key(prefix: str, robot: str) -> str:
    return f"{prefix}/@robot/{robot}"


def sidecar_token_key(prefix: str, sidecar_id: str) -> str:
    return f"{prefix}/@sidecar/{sidecar_id}"


def status_key(prefix: str, sidecar_id: str = "*") -> str:
    return f"{prefix}/@sidecar/{sidecar_id}/status"


def chunk_and_end_key(prefix: str, shard: str = "*") -> str:
    """One key expression for the chunks and ends of every shard, or of one (``$*n$*`` matches
    the kinds ``chunk`` and ``end``, neither ``score`` nor ``alert``): the sidecar's
    subscriptions, which a fleet's access control must let through to the sidecar."""
    return f"{prefix}/{shard}/*/*/$*n$*"


def max_episode_key_len(prefix: str) -> int:
    """The longest valid chunk or end key under ``prefix``
    (``{prefix}/{shard}/{robot}/{episode}/chunk``): what a transport may drop unread beyond, before
    it holds the message (a key is as long as the sender likes)."""
    return len(prefix) + len("/00///chunk") + 2 * MAX_KEY_CHUNK


def flush_key(prefix: str, robot: str) -> str:
    """The robot's flush barrier: a query here is answered by each sidecar serving the robot's
    shard once it has handled everything the robot sent before (its ends included), without
    telling the robot anything about other robots."""
    return f"{prefix}/{shard(robot)}/{robot}/@flush"


def flush_queryable_keys(prefix: str, shards: list[str] | None = None) -> list[str]:
    """Key expressions of a sidecar's flush queryable: all shards or a set."""
    return [f"{prefix}/{s}/*/@flush" for s in (shards or ["*"])]


def flush_reply(sidecar: str) -> dict:
    """The answer to a flush query (its arrival is the message; it names the sidecar)."""
    return {"v": VERSION, "sidecar": sidecar}


def parse_episode_key(key: str, prefix: str) -> tuple[str, str, str, str]:
    """(shard, robot, episode, kind) of an episode key, validated; ProtocolError('bad_key')."""
    parts = key.split("/")
    pre = prefix.split("/")
    if len(parts) != len(pre) + 4 or parts[: len(pre)] != pre:
        raise ProtocolError("bad_key", f"key {short(key)} is not {prefix}/SHARD/ROBOT/EPISODE/KIND")
    sh, robot, episode, kind = parts[len(pre):]
    check_key_chunk(robot, "robot")
    check_key_chunk(episode, "episode")
    if sh != shard(robot):
        raise ProtocolError("bad_key", f"shard {short(sh)} does not match robot {robot!r} (expected {shard(robot)!r})")
    return sh, robot, episode, kind


_MISSING = object()


def get_field(msg: Any, name: str, default: Any = None) -> Any:
    """``msg[name]`` for a str or bytes key (str wins), ``default`` if absent or ``msg`` is not a
    map: msgpack maps from other implementations may carry bytes keys."""
    if not isinstance(msg, dict):
        return default
    v = msg.get(name, _MISSING)  # str keys (what ActProbe sends): the bytes key is looked up only when absent
    return msg.get(name.encode(), default) if v is _MISSING else v


def _has(msg: dict, name: str) -> bool:
    return name in msg or name.encode() in msg


INT64_MAX = 2**63 - 1  # integer fields are int64 on the wire and in the sidecar's table


def _int(msg: dict, name: str, minimum: int, required: bool = True) -> int | None:
    if not _has(msg, name):
        if required:
            raise ProtocolError("missing_field", f"field {name!r} is required")
        return None
    v = get_field(msg, name)
    if v is None and not required:
        return None
    if not isinstance(v, int) or isinstance(v, bool):
        raise ProtocolError("bad_field", f"field {name!r} must be an integer, got {type(v).__name__}")
    if v < minimum:
        raise ProtocolError("bad_field", f"field {name!r} must be >= {minimum}, got {v}")
    if v > INT64_MAX:
        raise ProtocolError("bad_field", f"field {name!r} must be <= {INT64_MAX} (int64), got {v}")
    return v


def int_arg(value: Any, name: str, minimum: int) -> int:
    """A caller's integer argument (stride, timeout) as the wire takes it: an int or a numpy
    integer, not a bool, in ``minimum..INT64_MAX``; else ``bad_field``. Refused where it is
    passed, because 1.5 would go out as 1 and 2**64 would fail to pack with the step taken."""
    if isinstance(value, (bool, np.bool_)) or not hasattr(value, "__index__"):
        raise ProtocolError("bad_field", f"{name} must be an integer, got {short(value)}")
    v = value.__index__()
    if not minimum <= v <= INT64_MAX:
        raise ProtocolError("bad_field", f"{name} must be in {minimum}..{INT64_MAX}, got {v}")
    return v


def meta_arg(meta: Any) -> dict:
    """A caller's ``meta`` as it will be sent: a map that msgpack packs and the sidecar takes
    (MAX_META_DEPTH levels at most); else ``bad_field``, before anything is sent."""
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ProtocolError("bad_field", f"meta must be a dict, got {type(meta).__name__}")
    _plain(meta)  # the sidecar's own depth rule
    try:
        packb(meta)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ProtocolError("bad_field", f"meta cannot be sent as msgpack ({exc})") from None
    return dict(meta)


def as_actions(value: Any, what: str = "actions") -> np.ndarray:
    """A (H, D) float array from an openpi ndarray (already decoded) or nested lists of numbers."""
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (list, tuple)):
        if not all(isinstance(row, (list, tuple)) for row in value) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for row in value for x in row
        ):
            raise ProtocolError("bad_shape", f"{what} as a list must be a list of lists of numbers")
        lengths = {len(row) for row in value}
        if len(lengths) > 1:
            raise ProtocolError("bad_shape", f"{what} rows have different lengths {sorted(lengths)}")
        arr = np.asarray(value, dtype=np.float64)
    else:
        raise ProtocolError("bad_field", f"field {what!r} must be an array, got {type(value).__name__}")
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ProtocolError("bad_shape", f"{what} must be a non-empty 2-D (H, D) array, got shape {list(arr.shape)}")
    if arr.dtype.kind not in "biuf":  # text, bytes, complex or objects: no action values
        raise ProtocolError("bad_field", f"{what} must be real numbers, got dtype {arr.dtype}")
    check_values(arr, what)
    return arr


# A float array whose sum of squares is at most this has every value within ±MAX_ABS_VALUE / 2:
# each square is at most the sum, and the sum's rounding (non-negative terms) is far inside the
# factor of 4 this leaves. NaN and Inf make the sum NaN or Inf, which fail the comparison.
_QUICK_SUM_OF_SQUARES = (MAX_ABS_VALUE / 2) ** 2


def within_bounds(arr: np.ndarray) -> bool:
    """Every value finite and within ±MAX_ABS_VALUE (an empty array: True), compared as a Python
    float (a numpy scalar's comparison costs more than the reduction here); NaN and Inf fail it.

    A float array is first tried with one BLAS call, its sum of squares (``np.vdot``): half the
    time of ``abs`` then ``max`` on a chunk, and what nearly every chunk passes; one it does not
    pass (large values, NaN, Inf) takes the exact test. Integer arrays are read by their largest
    and smallest values: their squares wrap around, and so does ``abs`` of the most negative one
    (``np.abs`` of int64's minimum is itself, which an ``abs`` then ``max`` took as in range)."""
    if not arr.size:
        return True
    if arr.dtype.kind != "f":
        return float(arr.max()) <= MAX_ABS_VALUE and float(arr.min()) >= -MAX_ABS_VALUE
    if float(np.vdot(arr, arr)) <= _QUICK_SUM_OF_SQUARES:
        return True
    return float(np.abs(arr).max()) <= MAX_ABS_VALUE


def check_values(arr: np.ndarray, what: str) -> None:
    """NaN/Inf -> not_finite; a finite value beyond ±MAX_ABS_VALUE -> bad_field."""
    if within_bounds(arr):
        return
    if not np.isfinite(arr).all():
        raise ProtocolError("not_finite", f"{what} contains NaN or Inf")
    raise ProtocolError("bad_field", f"{what} has values beyond ±{MAX_ABS_VALUE:g}")


@dataclass
class ChunkMsg:
    step: int
    actions: np.ndarray  # (H, D), finite
    stride: int
    t_ns: int | None = None
    replay: bool = False
    want_score: bool = False
    alerted: bool = False  # a replay's: the sender has had the episode's alert (none is sent again)
    task: str | None = None
    task_embedding: np.ndarray | None = None
    timeout: int | None = None
    meta: dict = field(default_factory=dict)


@dataclass
class EndMsg:
    outcome: str
    meta: dict = field(default_factory=dict)
    t_ns: int | None = None  # the sender's clock when it ended the episode: a resend carries the same
    want_ack: bool = False  # answer with an ``ended`` reply once taken (the sender resends until then)
    alerted: bool = False  # the sender got an alert for the episode (counted by a replica that does not hold it)


def decode_map(payload: bytes, max_bytes: int | None = MAX_PAYLOAD) -> dict:
    """The msgpack map of a v1 message, or ProtocolError (not_msgpack/not_a_map/bad_version/...).
    Its ndarray maps are left as maps: ``parse_chunk`` and ``parse_end`` decode the arrays of
    the fields they read (``_array``), so a map elsewhere costs no Python call."""
    try:
        from .msgpack_numpy import unpackb

        msg = unpackb(payload, max_bytes, arrays=False)
    except DecodeError as exc:
        raise ProtocolError(exc.code, exc.message) from None
    if isinstance(msg, list):  # (a well-formed replay batch is split before it gets here)
        raise ProtocolError("not_a_map", f"payload must be a msgpack map (on a chunk key, {BATCH_RULE})")
    if not isinstance(msg, dict):
        raise ProtocolError("not_a_map", f"payload must be a msgpack map, got {type(msg).__name__}")
    if not _has(msg, "v"):
        raise ProtocolError("missing_field", "field 'v' (protocol version) is required")
    v = get_field(msg, "v")
    if type(v) is not int or v != VERSION:  # an int, not a bool, a float or an array (whose == is elementwise)
        raise ProtocolError("bad_version", f"protocol version {short(v)} is not supported (this sidecar speaks v{VERSION})")
    return msg


def _array(value: Any) -> Any:
    """``value`` as an array when it is an ndarray map (ProtocolError with the decoder's code when
    the map is not an acceptable array), else as it is."""
    if type(value) is dict and is_array_map(value):
        try:
            return decode_array(value)
        except DecodeError as exc:
            raise ProtocolError(exc.code, exc.message) from None
    return value


def _bool(msg: dict, name: str) -> bool:
    v = get_field(msg, name) if _has(msg, name) else False
    if v is None:
        return False
    if not isinstance(v, bool):
        raise ProtocolError("bad_field", f"field {name!r} must be a boolean, got {type(v).__name__}")
    return v


def parse_chunk(msg: dict, max_meta_values: int | None = None) -> ChunkMsg:
    """Validate a chunk map's fields (episode-independent checks only); ``max_meta_values``: see ``_plain``."""
    step = _int(msg, "step", 0)
    stride = _int(msg, "stride", 1)
    if not _has(msg, "actions"):
        raise ProtocolError("missing_field", "field 'actions' is required")
    actions = as_actions(_array(get_field(msg, "actions")))
    t_ns = _int(msg, "t_ns", -(2**63), required=False)
    out = ChunkMsg(step=step, actions=actions, stride=stride, t_ns=t_ns,
                   replay=_bool(msg, "replay"), want_score=_bool(msg, "want_score"), alerted=_bool(msg, "alerted"))
    if step == 0:
        task = get_field(msg, "task") if _has(msg, "task") else None
        if task is not None and not isinstance(task, str):
            raise ProtocolError("bad_field", f"field 'task' must be a string, got {type(task).__name__}")
        emb = _array(get_field(msg, "task_embedding")) if _has(msg, "task_embedding") else None
        if emb is not None:
            if isinstance(emb, (list, tuple)) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in emb):
                emb = np.asarray(emb, dtype=np.float64)
            if not isinstance(emb, np.ndarray) or emb.ndim != 1 or emb.size == 0:
                raise ProtocolError("bad_embedding", "field 'task_embedding' must be a non-empty 1-D array of numbers")
            check_values(emb, "task_embedding")
        if not task and emb is None:
            raise ProtocolError("missing_field", "step 0 needs the episode header: 'task' or 'task_embedding'")
        out.task, out.task_embedding = task or None, emb
        out.timeout = _int(msg, "timeout", MIN_TIMEOUT, required=False)
        meta = _array(get_field(msg, "meta")) if _has(msg, "meta") else None
        if meta is not None and not isinstance(meta, dict):
            raise ProtocolError("bad_field", f"field 'meta' must be a map, got {type(meta).__name__}")
        out.meta = _plain(meta or {}, budget=None if max_meta_values is None else [max_meta_values])
    return out


# For each first byte of a msgpack value: (length-field bytes, fixed bytes after the header,
# children per counted unit: 0 for str/bin/ext/scalars, 1 for arrays, 2 for maps); None for 0xc1,
# which msgpack never uses. The one table of the format's layout: ``count_objects`` and the tap's
# walk over a frame (``taps/frames._skip``) read it.
def _msgpack_layout() -> list[tuple[int, int, int] | None]:
    table: list[tuple[int, int, int] | None] = [None] * 256
    for b in [*range(0x00, 0x80), *range(0xE0, 0x100), 0xC0, 0xC2, 0xC3]:
        table[b] = (0, 0, 0)
    for b in range(0x80, 0x90):
        table[b] = (0, b & 0x0F, 2)
    for b in range(0x90, 0xA0):
        table[b] = (0, b & 0x0F, 1)
    for b in range(0xA0, 0xC0):
        table[b] = (0, b & 0x1F, 0)
    for b, n in ((0xCA, 4), (0xCB, 8), (0xCC, 1), (0xCD, 2), (0xCE, 4), (0xCF, 8), (0xD0, 1), (0xD1, 2), (0xD2, 4),
                 (0xD3, 8), (0xD4, 2), (0xD5, 3), (0xD6, 5), (0xD7, 9), (0xD8, 17)):
        table[b] = (0, n, 0)
    for b, width in ((0xC4, 1), (0xC5, 2), (0xC6, 4), (0xD9, 1), (0xDA, 2), (0xDB, 4)):
        table[b] = (width, 0, 0)
    for b, width in ((0xC7, 1), (0xC8, 2), (0xC9, 4)):
        table[b] = (width, 1, 0)  # the ext type byte, then the data
    for b, width in ((0xDC, 2), (0xDD, 4)):
        table[b] = (width, 0, 1)
    for b, width in ((0xDE, 2), (0xDF, 4)):
        table[b] = (width, 0, 2)
    return table


MSGPACK_LAYOUT = _msgpack_layout()


def count_objects(payload: bytes, limit: int) -> int:
    """How many msgpack objects ``payload`` holds (every map key and value, array item and
    scalar, the outer one included), reading no further than the ``limit + 1``-th: a count over
    ``limit`` is returned as ``limit + 1``. -1 when it is not one whole msgpack object (the
    decoder then says why). Nothing is built, so this costs the objects it reads and no more.

    Why: decoding builds a Python object per msgpack object, and a payload of 1 MiB can hold a
    million of them (a million empty maps cost the decoder about 0.1 s, empty arrays 0.3 s), so
    the bytes limit alone does not bound what one message costs the serving thread.
    ``sidecar/_round.c`` has the same walk compiled (``tests/test_compiled_round.py``)."""
    n, pos, count, todo = len(payload), 0, 0, 1
    while todo:
        if pos >= n:
            return -1
        layout = MSGPACK_LAYOUT[payload[pos]]
        pos += 1
        count += 1
        if count > limit:
            return limit + 1
        todo -= 1
        if layout is None:
            return -1
        width, length, per = layout
        if width:
            if pos + width > n:
                return -1
            length += int.from_bytes(payload[pos:pos + width], "big")
            pos += width
        if per:
            todo += per * length
        else:
            pos += length
    return count if pos == n else -1


COUNTED_FROM_BYTES = 1024  # a payload this short holds at most this many objects: not counted
# The most msgpack objects a message ``fast_chunk`` takes holds: the map, its 8 keys, 7 scalar
# values, and the actions map (4 keys, 3 scalar values, a 2-item shape list)
FAST_CHUNK_OBJECTS = 1 + 8 + 7 + 1 + 4 + 3 + 1 + 2


def check_object_count(payload: bytes, limit: int,
                       count: Callable[[bytes, int], int] = count_objects) -> int | None:
    """ProtocolError ``too_large`` when ``payload`` holds more than ``limit`` msgpack objects
    (``count_objects``); else how many it holds, or None when it is too short to be worth
    counting (``COUNTED_FROM_BYTES``). A caller skips ``fast_chunk`` for a count above
    ``FAST_CHUNK_OBJECTS``, so a message is decoded once, not twice."""
    if len(payload) <= COUNTED_FROM_BYTES:
        return None
    n = count(payload, limit)
    if n > limit:
        raise ProtocolError("too_large", f"payload holds more than {limit} msgpack objects (this sidecar's limit, "
                                         f"which the largest valid message stays within)")
    return n


# "alerted" too: a failover's replays of episodes past their alert carry it, and they are most of
# what a new owner decodes while it rebuilds long episodes
_FAST_FIELDS = frozenset(("v", "step", "actions", "stride", "t_ns", "replay", "want_score", "alerted"))
_FAST_DTYPES = {name: np.dtype(name) for name in ("<f2", "<f4", "<f8")}
_INT64_MIN = -(2**63)


def _unpack_plain(payload: bytes, _unpackb=msgpack.unpackb, _ext=_ext_hook) -> Any:
    return _unpackb(payload, ext_hook=_ext, raw=False, strict_map_key=False, use_list=True)


def fast_chunk(payload: bytes, max_bytes: int | None = MAX_PAYLOAD) -> ChunkMsg | None:
    """The common chunk message (step >= 1, str field keys, one float ndarray, nothing else) decoded
    and validated in one pass, or None for anything else.

    None means "take the general path" (``decode_map`` + ``parse_chunk``), which gives the exact
    result or error; whenever this returns a ``ChunkMsg`` it equals what that path returns. It
    exists because the general path's per-map hooks and per-field helpers cost more than the
    rest of scoring a chunk.
    """
    if max_bytes is not None and len(payload) > max_bytes:
        return None
    try:
        msg = _unpack_plain(payload)
    except Exception:
        return None
    if type(msg) is not dict or len(msg) > 8:
        return None
    for k in msg:
        if k not in _FAST_FIELDS:
            return None
    v, step, stride = msg.get("v"), msg.get("step"), msg.get("stride")
    if type(v) is not int or v != 1 or type(step) is not int or not 1 <= step <= INT64_MAX or type(stride) is not int \
            or not 1 <= stride <= INT64_MAX:
        return None
    t_ns = msg.get("t_ns")
    if t_ns is not None and (type(t_ns) is not int or not _INT64_MIN <= t_ns <= INT64_MAX):
        return None  # parse_chunk answers it (bad_field)
    replay, want, alerted = msg.get("replay", False), msg.get("want_score", False), msg.get("alerted", False)
    if replay is None:
        replay = False
    if want is None:
        want = False
    if alerted is None:
        alerted = False
    if type(replay) is not bool or type(want) is not bool or type(alerted) is not bool:
        return None
    a = msg.get("actions")
    if type(a) is not dict or len(a) != 4:
        return None
    if a.get(b"__ndarray__") is True:  # openpi's layout (encode_array): all four keys bytes, or the general path
        name, shape, data = a.get(b"dtype"), a.get(b"shape"), a.get(b"data")
    elif a.get("__ndarray__") is True:
        name, shape, data = a.get("dtype"), a.get("shape"), a.get("data")
    else:
        return None
    dtype = _FAST_DTYPES.get(name) if type(name) is str else None
    if dtype is None or type(shape) is not list or len(shape) != 2 or type(data) is not bytes:
        return None
    h, d = shape
    if type(h) is not int or type(d) is not int or h < 1 or d < 1 or h * d * dtype.itemsize != len(data):
        return None
    arr = np.frombuffer(data, dtype=dtype).reshape(h, d)
    if not within_bounds(arr):  # NaN, Inf or out of range: the general path says which
        return None
    return ChunkMsg(step=step, actions=arr, stride=stride, t_ns=t_ns, replay=replay, want_score=want, alerted=alerted)


def parse_end(msg: dict, max_meta_values: int | None = None) -> EndMsg:
    if not _has(msg, "outcome"):
        raise ProtocolError("missing_field", "field 'outcome' is required")
    outcome = get_field(msg, "outcome")
    if type(outcome) is not str or outcome not in OUTCOMES:  # not an array, whose `in` is elementwise
        raise ProtocolError("bad_field", f"outcome must be one of {OUTCOMES}, got {short(outcome)}")
    meta = _array(get_field(msg, "meta")) if _has(msg, "meta") else None
    if meta is not None and not isinstance(meta, dict):
        raise ProtocolError("bad_field", f"field 'meta' must be a map, got {type(meta).__name__}")
    t_ns = _int(msg, "t_ns", -(2**63), required=False)
    return EndMsg(outcome=outcome, meta=_plain(meta or {}, budget=None if max_meta_values is None else [max_meta_values]),
                  t_ns=t_ns, want_ack=_bool(msg, "want_ack"), alerted=_bool(msg, "alerted"))


def end_wants_ack(payload: bytes) -> bool:
    """Whether an ``end`` payload asks to be acknowledged (False for one that is not a v1 map):
    such an end is resent by its sender until acknowledged, so a replica that must not log it
    (back from a freeze, ``sidecar/freeze.py``) can drop it without losing it."""
    try:
        msg = decode_map(payload)
        return _bool(msg, "want_ack")
    except ProtocolError:
        return False


# ---- encoders: every v1 message is built here, beside its parser ------------------------------
# They return the message map; the sender packs it (``msgpack_numpy.packb``, or a reused
# ``msgpack.Packer`` on the sidecar's hot path). Optional fields are left out when absent.

def chunk_message(step: int, actions: Any, stride: int, t_ns: int | None = None, *, replay: bool = False,
                  want_score: bool = False, task: str | None = None, task_embedding: Any = None,
                  timeout: int | None = None, meta: dict | None = None, alerted: bool = False) -> dict:
    """A ``chunk`` map. ``actions`` and ``task_embedding`` are numpy arrays (encoded here the
    openpi way) or already-encoded array maps (``msgpack_numpy.encode_array``, which a client
    keeps per step so that a replay does not encode again). The episode header fields are sent
    only at step 0. ``alerted`` (a replay's): the sender has had the episode's alert, so the
    sidecar it replays to sends (and logs) none again."""
    msg: dict[str, Any] = {"v": VERSION, "step": step, "actions": _wire_array(actions), "stride": stride, "t_ns": t_ns}
    if step == 0:
        if task is not None:
            msg["task"] = task
        if task_embedding is not None:
            msg["task_embedding"] = _wire_array(task_embedding)
        if timeout is not None:
            msg["timeout"] = int(timeout)
        if meta:
            msg["meta"] = meta
    if replay:
        msg["replay"] = True
        if want_score:
            msg["want_score"] = True
        if alerted:
            msg["alerted"] = True
    return msg


# A chunk message's ``"replay": true`` as msgpack writes it (a fixstr key, then true): what the
# sidecar looks for in a payload it has not decoded yet (``Engine._admitted``). A payload that
# holds these bytes elsewhere is taken for a replay, and pays its Python-path cost after scoring.
REPLAY_TRUE_BYTES = b"\xa6replay\xc3"


def end_message(outcome: str, meta: dict | None = None, t_ns: int | None = None, want_ack: bool = False,
                alerted: bool = False) -> dict:
    """An ``end`` map (``outcome`` in OUTCOMES). ``want_ack`` asks for an ``ended`` reply
    (``end_ack_message``); its ``t_ns`` tells a resend of this end from a later end of an
    episode of the same name. ``alerted``: the sender got the episode's alert, which a replica
    that takes the end without holding the episode (it moved there since its last chunk) cannot
    know otherwise, and counts in its metrics."""
    if outcome not in OUTCOMES:
        raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
    msg: dict[str, Any] = {"v": VERSION, "outcome": outcome}
    if meta:
        msg["meta"] = dict(meta)
    if t_ns is not None:
        msg["t_ns"] = int(t_ns)
    if want_ack:
        msg["want_ack"] = True
    if alerted:
        msg["alerted"] = True
    return msg


def end_ack_message(robot: str, episode: str, outcome: str, t_ns: int | None, sidecar: str) -> dict:
    """A ``score`` reply with status ``ended``: the sidecar has taken this end (logged it, or had
    logged it already: the same ``t_ns`` sent again)."""
    return {"v": VERSION, "robot": robot, "episode": episode, "status": "ended", "outcome": outcome, "t_ns": t_ns,
            "sidecar": sidecar}


def score_message(robot: str, episode: str, step: int, p: float, p_max: float, alert: bool, tau: float,
                  model: dict, t_ns: int | None, sidecar: str) -> dict:
    """A ``score`` reply with status ``ok``."""
    return {"v": VERSION, "robot": robot, "episode": episode, "step": step, "p": p, "p_max": p_max, "alert": alert,
            "tau": tau, "model": model, "t_ns": t_ns, "status": "ok", "sidecar": sidecar}


def alerts(p_max: np.ndarray | float, tau: float) -> np.ndarray | bool:
    """The alert rule, the one place it is written in Python: the running max of p has reached tau
    (DESIGN §3). An episode's alert is its first crossing, put once (``alert_message``). The
    compiled round (``sidecar/_round.c``) applies it in C, and tests/test_compiled_round.py holds
    the two equal."""
    return np.asarray(p_max) >= tau


def first_alert_step(p: np.ndarray, tau: float) -> int | None:
    """Index of the first step whose running max reaches tau, or None."""
    hit = np.flatnonzero(alerts(np.maximum.accumulate(np.asarray(p)), tau))
    return int(hit[0]) if hit.size else None


def alert_message(robot: str, episode: str, step: int, p: float, p_max: float, tau: float, task: str | None,
                  t_ns: int | None, sidecar: str) -> dict:
    """An ``alert`` (put once per episode, on its first crossing of tau)."""
    return {"v": VERSION, "robot": robot, "episode": episode, "step": step, "p": p, "p_max": p_max, "tau": tau,
            "task": task, "t_ns": t_ns, "sidecar": sidecar}


def error_message(robot: str, episode: str, step: int | None, t_ns: int | None, error: ProtocolError, tau: float,
                  model: dict, sidecar: str) -> dict:
    """A ``score`` reply with status ``error`` for a refused message (its extra fields, e.g.
    bad_step's ``expected_step``, ride along)."""
    return {"v": VERSION, "robot": robot, "episode": episode, "step": step, "t_ns": t_ns, "status": "error",
            "error": {"code": error.code, "message": error.message}, "tau": tau, "model": model, "sidecar": sidecar,
            **error.fields}


def resync_message(robot: str, episode: str, step: int, t_ns: int | None, expected_step: int, tau: float,
                   model: dict, sidecar: str) -> dict:
    """A ``score`` reply with status ``resync``: the sidecar holds no state for the episode at
    this step; the client replays from ``expected_step`` (in replay batches: ``replay_fields``)."""
    return {"v": VERSION, "robot": robot, "episode": episode, "step": step, "t_ns": t_ns, "status": "resync",
            **replay_fields(expected_step), "tau": tau, "model": model, "sidecar": sidecar}


def replay_fields(expected_step: int) -> dict:
    """What a reply that asks for a replay carries (a resync, a ``bad_step`` that skips ahead):
    where to start, and ``batch_max``, the most chunks this sidecar takes in one replay batch (an
    extension: a sender that does not know it replays chunk by chunk, as to an older sidecar)."""
    return {"expected_step": expected_step, "batch_max": MAX_BATCH_CHUNKS}


# ---- replay batches ---------------------------------------------------------------------------
# A replay rebuilds an episode's state on a sidecar that lacks it: hundreds of chunks at once
# after a failover. Put one by one, each costs a Zenoh message on both sides and a read of the
# sidecar's FIFO; a new owner rebuilding 54 episodes of 600 steps was busy on that for 1.5-3 s.
# A batch frames several chunk messages, each exactly the bytes it would be put alone, as one
# msgpack array of bin on the episode's chunk key; the sidecar splits it and handles each as if
# it had been put alone (same checks, same fair share, same quotas). A client sends batches only
# to a sidecar whose replay request carried ``batch_max``.
_ARRAY_HEADS = frozenset(range(0x90, 0xA0)) | {0xDC, 0xDD}
BATCH_RULE = (f"a replay batch must be an array of 1 to {MAX_BATCH_CHUNKS} chunk messages, each msgpack bin, "
              f"and nothing after it")
BATCH_HEADS = frozenset(bytes([b]) for b in _ARRAY_HEADS)  # a payload's first byte when it is a batch


def chunk_batch(payloads: list[bytes]) -> bytes:
    """The replay batch of ``payloads`` (1 to MAX_BATCH_CHUNKS chunk messages, in step order)."""
    if not 1 <= len(payloads) <= MAX_BATCH_CHUNKS:
        raise ValueError(f"a replay batch holds 1 to {MAX_BATCH_CHUNKS} chunk messages, got {len(payloads)}")
    return msgpack.packb(payloads, use_bin_type=True)


def split_chunk_batch(payload: bytes) -> list[bytes] | None:
    """The chunk messages of a replay batch, in order; None when ``payload`` is no batch (not a
    msgpack array: one message). ``not_a_map`` for an array that is not 1 to MAX_BATCH_CHUNKS
    bin elements with nothing after them. Reads only the framing (msgpack's own length limits
    refuse a longer array, or a map or str inside, before building them): each message is checked
    where it is handled, as if put alone."""
    if not payload or payload[0] not in _ARRAY_HEADS:
        return None
    try:
        parts = msgpack.unpackb(payload, max_array_len=MAX_BATCH_CHUNKS, max_map_len=0, max_str_len=0, max_ext_len=0)
    except Exception:  # too long, truncated, bytes after it
        parts = None
    if not parts or not all(type(part) is bytes for part in parts):
        raise ProtocolError("not_a_map", BATCH_RULE)
    return parts


def _wire_array(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return encode_array(value)
    return value


def _plain(obj: Any, depth: int = 0, budget: list[int] | None = None) -> Any:
    """meta as JSON-friendly values (bytes keys to str, arrays to lists, NaN to None), at most
    MAX_META_DEPTH levels deep (bad_field beyond: deeper input would exhaust the recursion).

    ``budget``, when given, is ``[n]``: at most n values (containers, scalars, array items) in
    all, else bad_field. A JSON value takes at least a byte, so a meta of more values than
    ``max_meta_bytes`` is over that limit anyway; counting them first refuses it before an array
    in it is made a list (a 1 MiB float16 array is 520,000 Python floats and 2.6 MB of JSON)."""
    obj = _array(obj)
    if budget is not None:
        budget[0] -= obj.size if isinstance(obj, np.ndarray) else 1
        if budget[0] < 0:
            raise ProtocolError("bad_field", "field 'meta' holds more values than its JSON size limit in bytes "
                                             "(max_meta_bytes) allows")
    if isinstance(obj, (dict, list, tuple, np.ndarray)) and depth >= MAX_META_DEPTH:
        raise ProtocolError("bad_field", f"field 'meta' is nested deeper than {MAX_META_DEPTH} levels")
    if isinstance(obj, dict):
        return {(k.decode("utf-8", "replace") if isinstance(k, bytes) else str(k)): _plain(v, depth + 1, budget)
                for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v, depth + 1, budget) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist(), depth)  # its items are counted above
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
