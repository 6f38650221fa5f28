"""The engine under garbage: a seeded fuzz of the transport-free engine, kept as a regression guard.

Well-behaved episodes of three robots (chunks from 1x3 to 50x14, float16/32/64, some as lists;
restarts and ends, so table slots and previous-chunk rows are reused across shapes) among garbage:
random, truncated and bit-flipped payloads, fields of the wrong type or value (NaN, inf, huge,
negative, t_ns >= 2**63), steps skipped, resent and replayed, copies of good chunks, shape changes,
odd keys (short END keys too), ends before any chunk, robots gone mid-batch. An event's t_recv is
its id, so a score reply names the message it answers. Quotas are raised and the embedding worker
works between batches only: no reply depends on the clock. Found by it (fixed since): a stale
previous-chunk row on a reused slot, a step 0 resumed after its embedding never answered, t_ns >=
2**63 taken by the fast decoders (a log write then failed the round), an END on a short key
answered internal, copies of a step answered differently by the one-chunk and batched paths.
"""

from __future__ import annotations

import logging
import random
import threading
import time
import zlib
from collections import defaultdict
from functools import partial

import msgpack
import numpy as np
import pytest

from actprobe.bench.synthetic import TASKS
from actprobe.clients import protocol as proto
from actprobe.clients.msgpack_numpy import encode_array, packb
from actprobe.sidecar.engine import CHUNK, EMBEDDED, END, ROBOT_GONE

from conftest import make_engine

SHAPES = [(16, 7), (16, 7), (10, 7), (8, 4), (1, 3), (50, 14)]
DTYPES = [np.float32, np.float32, np.float64, np.float16]
TEXTS = list(TASKS.values())
GOOD, BAD = ["g0", "g1", "g2"], [f"bad{i}" for i in range(6)]
ODD = [-1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63), 1.5, float("nan"), float("inf"), "1", b"1", True, None, [1], {}]
QUIET = dict(robot_rate=1e9, max_new_tasks_per_minute=10**6)  # quotas the clock cannot reach
key = partial(proto.episode_key, "actprobe")


class Stream:
    """``batches`` of events ``(kind, key, payload, id)``; ``good``: id -> score key of each
    well-behaved chunk; ``reference()``: the same batches without the garbage."""

    def __init__(self, seed: int, embed_dim: int, episodes_per_robot: int = 24) -> None:
        self.r, self.nr, self.dim, self.garbage_eps = random.Random(seed), np.random.default_rng(seed), embed_dim, {}
        self.sent: dict[str, list[dict]] = {}  # chunk key -> its episode's chunks after step 0, in earlier batches
        queues = [self._episode(robot, f"ep{j}") for robot in GOOD for j in range(episodes_per_robot)]
        stream, active = [], []  # (kind, key, payload, the map of a well-behaved message or None)
        while queues or active:
            while queues and (len(active) < 4 or self.r.random() < 0.03):
                active.append(queues.pop(self.r.randrange(len(queues))))
            stream += [(*self._garbage(), None) for _ in range(self.nr.poisson(3.0))]
            q = self.r.choice(active)
            kind, k, msg = q.pop(0)
            stream.append((kind, k, packb(msg), msg))
            if not q:
                active.remove(q)
        self.batches, self.good, self.ids, i = [], {}, set(), 0
        while i < len(stream):  # batches of 1 to 200 events, half of them of 1 to 4
            n = self.r.randint(1, 200) if self.r.random() < 0.5 else self.r.randint(1, 4)
            batch = list(enumerate(self._with_copies(stream[i:i + n]), sum(map(len, self.batches)) + 1))
            self.ids |= {j for j, e in batch if e[3] is not None}
            self.good |= {j: e[1][:-5] + "score" for j, e in batch if e[3] is not None and e[0] == CHUNK}
            self.batches.append([(kind, k, payload, j) for j, (kind, k, payload, _m) in batch])
            i += n

    def reference(self) -> list[list]:
        return [[e for e in b if e[3] in self.ids] for b in self.batches]

    def _with_copies(self, batch: list) -> list:
        """The batch with copies of good chunks, resent or replayed: of some of its own, later in it,
        and of earlier batches'; each before its episode's restart or end."""
        out, r = list(batch), self.r

        def copy(k, msg, first, since):  # inserted from out[first] on, before the episode restarts or ends
            replay = r.random() < 0.5 or msg["step"] == 0  # (step 0 resent is a restart)
            end = next((e for e in batch[since:] if e[1] == k[:-5] + "end" or e[1] == k and e[3]["step"] == 0), None)
            at = r.randint(first, out.index(end) if end else len(out))
            copied = {**msg, "replay": True, "want_score": r.random() < 0.3} if replay else msg
            out.insert(at, (CHUNK, k, packb(copied), None))

        for i, (kind, k, _p, msg) in enumerate(batch):
            if kind == CHUNK and msg is not None and r.random() < 0.15:
                copy(k, msg, out.index(batch[i]) + 1, i + 1)
        earlier = sorted(k for k, msgs in self.sent.items() if msgs)
        for k in r.sample(earlier, min(len(earlier), r.randint(0, 3))):  # mostly the last, often behind its successor
            ahead = next((e for e in batch if e[1] == k), None)
            first = out.index(ahead) + 1 if ahead and ahead[3]["step"] and r.random() < 0.7 else 0
            copy(k, self.sent[k][-1] if r.random() < 0.7 else r.choice(self.sent[k]), first, 0)
        for kind, k, _p, msg in batch:
            if msg is not None and kind == END:
                self.sent.pop(k[:-3] + "chunk", None)
            elif msg is not None:
                self.sent[k] = self.sent.get(k, []) + [msg] if msg["step"] else []
        return out

    def _actions(self, h, d, dtype, scale=0.3):
        limit = 6e4 if dtype == np.float16 else 1e6
        return self.nr.normal(0, scale, (h, d)).clip(-limit, limit).astype(dtype)

    def _header(self) -> dict:
        r = self.r
        if r.random() < 0.2:
            return {"task_embedding": self.nr.normal(0, 1, self.dim).astype(np.float32)}
        task = r.choice(TEXTS) if r.random() < 0.5 else f"{r.choice(TEXTS)}, then task {r.randrange(10**6)}"  # or new
        return {"task": task, **({"meta": {"operator": "x", "n": 3}} if r.random() < 0.3 else {})}

    def _episode(self, robot, episode) -> list:
        r = self.r
        (h, d), dtype, n, t0 = r.choice(SHAPES), r.choice(DTYPES), r.randint(3, 30), r.randrange(10**12)
        stride, steps, as_lists = r.choice([1, max(1, h // 2), h]), list(range(n)), r.random() < 0.1
        if r.random() < 0.2:  # a restart: step 0 again on the same key
            steps = steps[: r.randint(1, n - 1)] + steps
        out = []
        for i, step in enumerate(steps):
            actions = self._actions(h, d, dtype)
            msg = proto.chunk_message(step, actions, stride, t0 + i, **(self._header() if step == 0 else {}))
            if as_lists:
                msg["actions"] = self._actions(h, d, np.float64).tolist()
            out.append((CHUNK, key(robot, episode, "chunk"), msg))
        if r.random() < 0.8:
            out.append((END, key(robot, episode, "end"), proto.end_message(r.choice(proto.OUTCOMES))))
        return out

    def _garbage(self) -> tuple:
        r = self.r
        robot, episode = r.choice(BAD + GOOD), f"x{r.randrange(8)}"  # never a well-behaved episode's name
        k = key(robot, episode, "chunk") if r.random() > 0.08 else r.choice([  # or an odd key
            "chunk", "a/chunk", "/chunk", f"other/00/{robot}/{episode}/chunk", f"actprobe/zz/{robot}/{episode}/chunk",
            f"actprobe/{proto.shard(robot)}/{robot}/chunk", key("@r", episode, "chunk"),
            key("r" * 65, episode, "chunk"), key(robot, "e" * 65, "chunk"), key(robot, episode, "xchunk")])
        x = r.random()
        if x < 0.45:
            return self._garbage_episode(robot, episode, k)
        actions = self._actions(16, 7, np.float32)
        valid = bytearray(packb(proto.chunk_message(r.choice([0, 1, 3]), actions, 8, 5, task=TEXTS[0])))
        if x < 0.52:
            return CHUNK, k, self.nr.integers(0, 256, r.randrange(200), dtype=np.uint8).tobytes()
        if x < 0.58:
            return CHUNK, k, bytes(valid[: r.randrange(len(valid))])
        if x < 0.64:
            for _ in range(r.randint(1, 4)):
                valid[r.randrange(len(valid))] = r.randrange(256)
            return CHUNK, k, bytes(valid)
        if x < 0.80:
            return CHUNK, k, self._wrong_field()
        if x < 0.90:
            return END, k[:-5] + "end", r.choice([b"", b"\xc1", packb({"v": 1, "outcome": "win"}), packb([1]),
                                                   packb(proto.end_message("success"))])
        if x < 0.96:
            return ROBOT_GONE, r.choice(BAD + ["", "nobody", "a/b"]), None
        if x < 0.97:
            return EMBEDDED, None, None
        return CHUNK, k, msgpack.packb(r.choice([[1, 2], 5, "str", None, 1.5]))  # not a map

    def _wrong_field(self) -> bytes:
        """A chunk map with one field of a wrong type or value (sometimes one missing too)."""
        r, step = self.r, self.r.choice([0, 1, 2])
        msg = proto.chunk_message(step, self._actions(16, 7, np.float32), 8, 7, **(self._header() if step == 0 else {}))
        values, deep = self._actions(16, 7, np.float64), {}
        values.flat[r.randrange(values.size)] = r.choice([np.nan, np.inf, -np.inf, 1e300, 1e6 + 1, 5e-324])
        for _ in range(40):
            deep = {"x": deep}
        array = {**msg["actions"], r.choice([b"dtype", b"shape", b"data"]): r.choice(["<i4", ">f4", [16], [7, 16],
                                                                                      [2**32] * 2, b"", None])}
        embedding = r.choice([encode_array(np.zeros(self.dim + 1, np.float32)), [1, 2], "x",
                              encode_array(np.full(self.dim, np.nan, np.float32))])
        name, value = r.choice([
            ("actions", array), ("actions", encode_array(values)), ("actions", r.choice([[], [[1], [2, 3]]])),
            ("task_embedding", embedding), ("meta", r.choice([5, deep, {"big": "x" * 5000}, {1: 2}])),
            ("task", r.choice(["", "t" * 5000, 5])),
            *((f, r.choice(ODD)) for f in ("v", "step", "stride", "t_ns", "replay", "want_score", "timeout"))])
        msg[name] = value
        if r.random() < 0.1:
            msg.pop(r.choice(["v", "step", "stride", "actions", "t_ns"]))
        return msgpack.packb(msg, use_bin_type=True)

    def _garbage_episode(self, robot, episode, k) -> tuple:
        """The next message of a garbage episode: mostly its next step, often something else."""
        r, ekey = self.r, (robot, episode)
        st = self.garbage_eps.setdefault(ekey, [-1, *r.choice(SHAPES + [(129, 7), (16, 65)]), r.choice(DTYPES)])
        x, step, t_ns, extra = r.random(), st[0] + 1, 10**9 + st[0], {}
        if x < 0.08:  # an end (before any chunk, when the episode never opened)
            del self.garbage_eps[ekey]
            return END, k[:-5] + "end", packb(proto.end_message("failure"))
        if x < 0.13:
            step += r.randint(1, 3)  # skipped
        elif x < 0.20:
            step = max(0, step - r.randint(1, 3))  # resent: the last step or an earlier one
        elif x < 0.26:
            step, extra = max(0, step - r.randint(1, 3)), {"replay": True, "want_score": r.random() < 0.5}
        elif x < 0.32:
            st[1 + (r.random() < 0.5)] = r.choice([1, 2, 4, 7, 14, 32])  # a horizon or dimension change
        elif x < 0.36:
            step = 0  # a restart
        elif x < 0.42:
            t_ns = r.choice([2**63, 2**63 + 5, 2**64 - 1, -(2**63), -1, None])
        if step == 0 and not extra:
            extra = {"task": r.choice(TEXTS + [f"random task {r.randrange(50)}"])}
        actions = self._actions(st[1], st[2], st[3], r.choice([0.3, 0.3, 1e3, 1e6 / 1.0001]))
        st[0] = st[0] if extra.get("replay") else step
        return CHUNK, k, packb(proto.chunk_message(step, actions, r.choice([8, 8, 1, 2**32 + 1]), t_ns, **extra))


class TextEmbedder:
    """Any text embeds (the table's vector, else one from its hash), as a sentence model would. Not
    a TableEmbedder, so with ``wake`` the engine embeds on its worker thread, which here embeds
    only while ``between_batches`` is set: what a batch finds embedded never depends on its speed."""

    def __init__(self, table) -> None:
        self.table, self.dim, self.between_batches = table, table.dim, threading.Event()

    def embed(self, text: str) -> np.ndarray:
        assert self.between_batches.wait(10)
        if text in TEXTS:
            return self.table.embed(text)
        return np.random.default_rng(zlib.crc32(text.encode())).normal(0, 1, self.dim).astype(np.float32)


CONFIGS = {  # "worker": the embedding worker on, as the Zenoh adapter runs it (EMBEDDED events)
    "compiled, chunk by chunk": dict(compiled=True),
    "compiled, batched rounds": dict(compiled=True, chunk_by_chunk=False),
    "python": dict(compiled=False),
    "compiled, logged": dict(compiled=True, log=True),
    "python, logged": dict(compiled=False, log=True),
    "compiled, worker": dict(compiled=True, worker=True),
    "python, logged, worker": dict(compiled=False, log=True, worker=True),
}


def serve(model, batches, compiled, log_dir=None, chunk_by_chunk=True, worker=False) -> dict:
    """The batches through a fresh engine, then until nothing waits: its replies (key, t_recv,
    decoded), what process raised and the ERROR records logged."""
    embedder = TextEmbedder(model[2])
    engine = make_engine(model, embedder=embedder, wake=(lambda: None) if worker else None, compiled=compiled,
                         log_dir=log_dir, **QUIET)
    engine.chunk_by_chunk = chunk_by_chunk
    assert (engine._compiled is not None) == compiled
    out = {"replies": [], "raised": [], "logged": [], "engine": engine}
    handler = logging.Handler(logging.ERROR)
    handler.emit = out["logged"].append
    logging.getLogger("actprobe").addHandler(handler)
    todo = list(batches)
    try:
        for _ in range(len(batches) + 100):
            if not (todo or engine.backlog or engine.tasks.pending):
                break
            embedder.between_batches.set()  # the worker embeds what was queued, then waits for the next batch
            deadline = time.monotonic() + 10
            while worker and len(engine.tasks._done) < engine.tasks.pending and time.monotonic() < deadline:
                time.sleep(0.0005)
            if worker:
                embedder.between_batches.clear()
            batch = todo.pop(0) if todo else [(EMBEDDED, None, None, 0)]  # what the transport sends when woken
            try:
                out["replies"] += [(str(k), t, msgpack.unpackb(p, raw=False)) for k, p, t in engine.process(batch)]
            except Exception as exc:  # noqa: BLE001 - reported by the test that forbids it
                out["raised"].append(repr(exc))
    finally:
        logging.getLogger("actprobe").removeHandler(handler)
        engine.close()
    return out


@pytest.fixture(scope="module")
def stream(model) -> Stream:
    return Stream(seed=7, embed_dim=model[1].embed_dim)


@pytest.fixture(scope="module")
def served(model, stream, tmp_path_factory):
    """``served(config, garbage=True)``: the stream (or its reference) served on that
    configuration, once per module."""
    cache = {}

    def get(config: str, garbage: bool = True) -> dict:
        if (config, garbage) not in cache:
            opts = dict(CONFIGS[config])
            log_dir = str(tmp_path_factory.mktemp("log")) if opts.pop("log", False) else None
            batches = stream.batches if garbage else stream.reference()
            cache[config, garbage] = serve(model, batches, log_dir=log_dir, **opts)
        return cache[config, garbage]
    return get


def code(reply: dict) -> str:
    return reply["error"]["code"] if reply.get("status") == "error" else str(reply.get("status"))


def by_key(replies, keep=lambda k, t: True) -> dict:
    """Replies per key as ((t_recv, code, step, expected_step, alert), (p, p_max)) in a canonical
    order (the one-chunk path answers at once, a batched round after the batch's refusals)."""
    out = defaultdict(list)
    for k, t, m in replies:
        if keep(k, t):
            out[k].append(((t, code(m), m.get("step"), m.get("expected_step"), m.get("alert")),
                           (m.get("p") or 0.0, m.get("p_max") or 0.0)))
    return {k: sorted(v, key=lambda rec: repr(rec[0])) for k, v in out.items()}


def assert_same_replies(a: dict, b: dict) -> None:
    """The same replies on every key, p and p_max to float32 precision."""
    assert {k: [rec[0] for rec in v] for k, v in a.items()} == {k: [rec[0] for rec in v] for k, v in b.items()}
    floats = lambda d: [f for k in sorted(d) for rec in d[k] for f in rec[1]]  # noqa: E731
    assert floats(a) == pytest.approx(floats(b), abs=1e-6)


@pytest.mark.parametrize("config", CONFIGS)
def test_no_message_is_answered_internal_or_logs_an_error(served, config):
    """Bad input is refused with the code that names what is wrong; ``internal`` and an ERROR log
    mean a bug (a stale row, a failed log write and a short END key each gave them)."""
    run = served(config)
    assert run["raised"] == []
    internal = [(k, m.get("step")) for k, _t, m in run["replies"] if code(m) == "internal"]
    assert internal == [], f"{len(internal)} answered internal, the first: {internal[:3]}"
    assert [r.getMessage() for r in run["logged"]] == [] and run["engine"].stats.errors["internal"] == 0


@pytest.mark.parametrize("garbage", [True, False], ids=["with garbage", "alone"])
@pytest.mark.parametrize("config", CONFIGS)
def test_every_well_behaved_chunk_is_answered_ok_exactly_once(served, stream, config, garbage):
    """Nothing around a good chunk may lose, refuse or repeat its reply (a step 0 resumed after its
    text's embedding was once never answered)."""
    answers = defaultdict(list)
    for k, t, m in served(config, garbage)["replies"]:
        if t in stream.good:
            answers[t].append((k, code(m)))
    wrong = {t: answers.get(t, []) for t, k in stream.good.items() if answers.get(t) != [(k, "ok")]}
    assert wrong == {}, f"{len(wrong)} of {len(stream.good)} not answered ok once, e.g. {list(wrong.items())[:3]}"


@pytest.mark.parametrize("config", CONFIGS)
def test_garbage_beside_well_behaved_episodes_changes_none_of_their_replies(served, stream, config):
    """Isolation: the good episodes' scores and alerts are those of the stream without the garbage."""
    good_keys = set(stream.good.values()) | {k[: -len("score")] + "alert" for k in stream.good.values()}
    keep = lambda k, t: k in good_keys and (t in stream.good or k.endswith("/alert"))  # noqa: E731 - not the copies'
    assert_same_replies(by_key(served(config)["replies"], keep), by_key(served(config, garbage=False)["replies"], keep))


@pytest.mark.parametrize("config", [c for c in CONFIGS if c.startswith("compiled")])
def test_the_compiled_and_python_paths_give_the_same_replies_under_garbage(served, config):
    """The Python path defines the compiled ones (one chunk at a time, batched rounds): every
    reply, the garbage's too, is the same (copies of a step once were not)."""
    python = "python, logged, worker" if "worker" in config else "python"
    assert_same_replies(by_key(served(config)["replies"]), by_key(served(python)["replies"]))


def test_the_garbage_reaches_every_refusal(served):
    """The stream exercises what it claims: each kind of bad input is answered with its code."""
    codes = {code(m) for _k, _t, m in served("python")["replies"]}
    assert {"ok", "resync", "not_msgpack", "not_a_map", "bad_field", "missing_field", "bad_version", "bad_key",
            "bad_step", "bad_shape", "dim_changed", "bad_dtype", "not_finite", "bad_embedding"} <= codes, codes
