"""The log reader's compiled walk (``logs/_chunk_decode.c``) against the Python walk, its
definition: the same records, values, dtypes, flags, errors and truncation on sidecar logs and on
thousands of chunks whose records were corrupted behind a valid CRC (the only way a corrupt
record reaches the decoders), and the package reading logs without the extension.
"""

from __future__ import annotations

import io
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actprobe.logs import reader
from actprobe.logs.chunk_proto import SCHEMA_NAME, descriptor_set, encode_chunk
from actprobe.logs.mcap_writer import ChunkWriter
from actprobe.logs.reader import LogStream, iter_records
from actprobe.logs.schema import CHUNK_MESSAGE_ENCODING, CHUNK_SCHEMA_ENCODING, TOPIC_CHUNK, TOPIC_EPISODE, TOPIC_SCORE
from actprobe.logs.writer import McapLog

# A corrupted float16 record can hold float32 values beyond float16's range: numpy warns on the cast.
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
compiled = pytest.mark.skipif(not reader.compiled_available(),
                              reason="actprobe.logs._chunk_decode was not built (no C compiler)")


def _value(v):
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes(), v.flags.writeable, v.flags.c_contiguous)
    if isinstance(v, dict):
        return ("dict", tuple((k, _value(x)) for k, x in v.items()))  # key order too
    return (type(v).__name__, v)


def _outcome(path: Path, compiled: bool, topics, pairs: bool):
    """Everything a reader sees: each item, then the error or the truncation state."""
    stream = LogStream(path, topics, compiled=compiled)
    items = []
    try:
        if pairs:
            for topic, data in stream.decoded():
                items.append((topic, _value(data)))
        else:
            for r in stream:
                items.append((type(r).__name__, r.topic, r.log_time, r.publish_time, _value(r.data)))
    except Exception as exc:  # noqa: BLE001 - the error itself is what is compared
        return items, (type(exc).__name__, str(exc))
    return items, (stream.truncated, stream.error)


def _same(path: Path, topics=None, pairs: bool = False):
    python = _outcome(path, False, topics, pairs)
    assert _outcome(path, True, topics, pairs) == python
    return python


def _sidecar_log(folder: Path) -> Path:
    rng = np.random.default_rng(3)
    with McapLog(folder, max_bytes=1 << 40, max_seconds=1e9, flush_seconds=1e9) as log:
        for e, (h, d, dtype) in enumerate([(16, 7, np.float32), (10, 14, np.float64), (4, 2, np.float16),
                                           (16, 7, np.float32), (1, 1, np.float64), (100, 14, np.float32)]):
            robot, name = ("röbot-ü" if e == 1 else f"robot-{e}"), f"ep-{e}"
            log.episode_start(robot, name, "pick", False, None, 4, {}, 10)
            for k in range(30):
                log.chunk(robot, name, k, rng.standard_normal((h, d)).astype(dtype), 4, None if k % 3 else -5 - k,
                          k % 7 == 0)
                log.score(robot, name, k, 0.5, 0.5, False, 0.5, 10 + k, "ok")
            log.episode_end(robot, name, "success", 30, 0.5, False, None, "end", {}, "pick")
    (path,) = sorted(folder.glob("*.mcap"))
    return path


@compiled
def test_compiled_walk_reads_a_sidecar_log_as_the_python_walk(tmp_path):
    path = _sidecar_log(tmp_path)
    for topics in (None, (TOPIC_CHUNK,), (TOPIC_CHUNK, TOPIC_EPISODE), (TOPIC_SCORE,)):
        for pairs in (False, True):
            items, end = _same(path, topics, pairs)
            assert end == (False, None) and items
    assert sum(1 for _ in iter_records(path, (TOPIC_CHUNK,))) == 180


@compiled
def test_compiled_walk_reads_a_cut_log_as_the_python_walk(tmp_path):
    path = _sidecar_log(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in range(0, len(data), max(1, len(data) // 97)):
        cut.write_bytes(data[:n])
        _same(cut, (TOPIC_CHUNK, TOPIC_EPISODE), pairs=n % 2 == 0)


# ---- corrupt records behind a valid CRC ------------------------------------------------------------

def _prefix() -> bytes:
    """An MCAP file's header, the chunk schema and three channels (ids 1: chunk, 2: episode
    JSON, 3: score JSON), as the sidecar's writer starts a file."""
    buf = io.BytesIO()
    w = ChunkWriter(buf)
    schema = w.register_schema(SCHEMA_NAME, CHUNK_SCHEMA_ENCODING, descriptor_set())
    w.register_channel(TOPIC_CHUNK, CHUNK_MESSAGE_ENCODING, schema)
    w.register_channel(TOPIC_EPISODE, "json", 0)
    w.register_channel(TOPIC_SCORE, "json", 0)
    return buf.getvalue()


def _message(channel: int, payload: bytes, t: int = 7) -> bytes:
    return struct.pack("<BQHIQQ", 0x05, 22 + len(payload), channel, 0, t, t + 1) + payload


def _chunk_record(records: bytes) -> bytes:
    """An uncompressed chunk record holding ``records``, CRC 0 (not checked)."""
    body = struct.pack("<QQQII", 0, 0, len(records), 0, 0) + struct.pack("<Q", len(records)) + records
    return struct.pack("<BQ", 0x06, len(body)) + body


_PREFIX = _prefix()


def _payloads(rng) -> list[bytes]:
    out = []
    for h, d, dtype in [(16, 7, "<f4"), (10, 14, "<f8"), (4, 2, "<f2"), (1, 1, "<f4"), (3, 5, "<f8")]:
        a = rng.standard_normal((h, d)).astype(dtype)
        for t_ns in (None, -3, 1 << 62):
            out.append(encode_chunk(rng.choice(["r", "röbot", "x" * 127, "x" * 130]), "ep-1", int(rng.integers(0, 1 << 40)),
                                    a, int(rng.integers(0, 40)), t_ns, bool(rng.integers(0, 2))))
    return out


def _mutate(rng, b: bytes) -> bytes:
    b = bytearray(b)
    kind = rng.integers(0, 7)
    if kind == 0:  # a few bytes set anywhere
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
    elif kind == 1:  # a byte of the fixed head or of a length/tag
        pos = int(rng.choice([0, 9, 18, 19, 20, 21, 22, 26, 30, 31, 32, 33, 34, 35, 36, 44, 45, 46]))
        if pos < len(b):
            b[pos] = rng.integers(0, 256)
    elif kind == 2:  # cut
        del b[rng.integers(0, len(b)):]
    elif kind == 3:  # bytes appended
        b += rng.integers(0, 256, rng.integers(1, 5)).astype(np.uint8).tobytes()
    elif kind == 4:  # a byte inserted or removed
        pos = rng.integers(0, len(b))
        if rng.integers(0, 2):
            b.insert(pos, rng.integers(0, 256))
        else:
            del b[pos]
    elif kind == 5:  # an invalid UTF-8 byte in the names at the end
        b[len(b) - rng.integers(1, 8)] = 0xFF
    else:  # H or D changed
        pos = 22 if rng.integers(0, 2) else 26
        b[pos : pos + 4] = struct.pack("<I", int(rng.choice([0, 1, 2, 7, 16, 1 << 20, 0xFFFFFFFF])))
    return bytes(b)


@compiled
def test_compiled_walk_matches_the_python_walk_on_thousands_of_corrupt_chunk_records(tmp_path):
    rng = np.random.default_rng(0)
    payloads = _payloads(rng)
    path = tmp_path / "corrupt.mcap"
    episode = json.dumps({"event": "start"}).encode()
    outcomes = set()
    for i in range(2500):
        good = payloads[rng.integers(0, len(payloads))]
        bad = _mutate(rng, payloads[rng.integers(0, len(payloads))])
        records = _message(1, good) + _message(3, b"{}") + _message(1, bad) + _message(2, episode) + _message(1, good)
        path.write_bytes(_PREFIX + _chunk_record(records))
        items, end = _same(path, (TOPIC_CHUNK, TOPIC_EPISODE) if i % 3 else None, pairs=i % 2 == 0)
        outcomes.add(end[0])
    assert outcomes >= {True, "LogReadError"}  # the corruptions reached both ends


@compiled
def test_compiled_walk_matches_the_python_walk_on_corrupt_record_headers_inside_a_chunk(tmp_path):
    rng = np.random.default_rng(1)
    payloads = _payloads(rng)
    path = tmp_path / "corrupt.mcap"
    records = b"".join(_message(1 + i % 3, p if i % 3 == 0 else b"{}") for i, p in enumerate(payloads))
    outcomes = set()
    for i in range(1500):
        b = bytearray(records)
        for _ in range(rng.integers(1, 3)):
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
        if i % 5 == 0:
            del b[rng.integers(0, len(b)):]
        path.write_bytes(_PREFIX + _chunk_record(bytes(b)))
        items, end = _same(path, (TOPIC_CHUNK,) if i % 2 else None, pairs=i % 3 == 0)
        outcomes.add(end[0])
    assert outcomes == {True, "LogReadError"}  # read to the end, or a LogReadError (never a bare struct.error)


def test_the_package_reads_logs_without_the_compiled_walk(tmp_path):
    path = _sidecar_log(tmp_path)
    code = (
        "import sys; sys.modules['actprobe.logs._chunk_decode'] = None\n"  # as if it was never built
        "from actprobe.logs import reader\n"
        "from actprobe.logs.schema import TOPIC_CHUNK\n"
        "assert not reader.compiled_available()\n"
        f"print(sum(1 for _ in reader.iter_records({str(path)!r}, (TOPIC_CHUNK,))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "180"


@compiled
def test_the_compiled_walk_itself_takes_the_chunk_records_of_a_sidecar_log(tmp_path, monkeypatch):
    """The equality tests would pass if the compiled walk took nothing (the Python walk reads
    what it leaves): here it is shown to decode the sidecar's chunk records itself."""
    path = _sidecar_log(tmp_path)
    real = reader._chunk_decode
    taken = []

    class Counting:
        walk_groups = real.walk_groups

        @staticmethod
        def walk(*args):
            items, pos = real.walk(*args)
            taken.append(len(items))
            return items, pos

    monkeypatch.setattr(reader, "_chunk_decode", Counting)
    assert sum(1 for _ in iter_records(path, (TOPIC_CHUNK,))) == 180
    assert sum(taken) > 180 // 2  # all but the records of layouts it leaves to Python (150 of 180 today)
