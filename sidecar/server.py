"""The sidecar process: Zenoh session, subscriptions, serving loop and batched scoring.

Where things happen (one serving thread does all of it, in order):

1. A chunk enters in ``_serve_fifo``: with all shards served, chunks and ends arrive in order on
   one Rust-side FIFO that the serving thread reads itself (with a shard set, per-shard callbacks
   ``on_chunk`` / ``on_end`` copy the payload into the queue that ``serve_forever`` drains;
   callbacks never block). Either way they are taken in micro-batches to ``process``.
2. ``_take_chunk`` decodes and validates each chunk (``clients/protocol.py``,
   ``models/features.check_chunk``) against its episode's state in ``sidecar/episodes.py``;
   bad input is answered with an error and changes nothing.
3. ``_score_round`` computes the features of every ready episode at once with
   ``models/features.tce_batch`` / ``acm_batch`` / ``time_feature``, runs one batched LSTM step
   (``Probe.step``), updates running max and alert flags, and puts the score replies (and the
   first alert) back on Zenoh.

A round holds at most one chunk per episode: a batch's second chunk of an episode goes into the
next round, so every episode's steps are scored in order (see ``process``).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field

import msgpack
import numpy as np

from ..clients import protocol as proto
from ..clients.protocol import ProtocolError
from ..clients.session import zenoh_config
from ..models.embedders import EmbeddingError, resolve
from ..models.features import acm_batch, check_chunk, tce_batch, time_feature
from .config import ServeConfig
from .episodes import EpisodeInfo, EpisodeTable, TableFull
from .status import Stats

log = logging.getLogger("actprobe.sidecar")

CHUNK, END, ROBOT_GONE, STATUS, WAKE = range(5)
FIFO_CAPACITY = 1 << 13  # samples (2 x max_batch); when full, Zenoh holds the senders back instead of dropping (and a
# deeper FIFO only holds more memory: 65536 cost 50 MB of RSS in the 100k-episode benchmark)
TICK_SECONDS = 0.05
_ONE = np.ones(1)


class SidecarError(RuntimeError):
    """The sidecar cannot start (bad model, bad config), with the reason."""


@dataclass
class Round:
    infos: list[EpisodeInfo] = field(default_factory=list)
    msgs: list[proto.ChunkMsg] = field(default_factory=list)
    t_recv: list[int] = field(default_factory=list)

    def add(self, info: EpisodeInfo, msg: proto.ChunkMsg, t_recv: int) -> None:
        self.infos.append(info)
        self.msgs.append(msg)
        self.t_recv.append(t_recv)

    def __len__(self) -> int:
        return len(self.infos)


def load_model(path: str):
    """(Probe, embedder) from an artifact folder, or SidecarError with a clear message."""
    from pathlib import Path

    from ..models.artifact import ArtifactError, load_probe

    if not Path(path).exists():
        raise SidecarError(
            f"model artifact not found: {path} (pass --model FOLDER with a trained model; "
            f"train one with `actprobe train`)"
        )
    try:
        return load_probe(path)
    except ArtifactError as exc:
        raise SidecarError(f"cannot load model artifact: {exc}") from None


def _step_and_t_ns(raw: dict) -> tuple[int | None, int | None]:
    """The step and t_ns of a decoded chunk map, where they are integers (for an error reply
    that the client can match to its send)."""
    out = []
    for name in ("step", "t_ns"):
        v = raw.get(name, raw.get(name.encode()))
        out.append(v if isinstance(v, int) and not isinstance(v, bool) else None)
    return out[0], out[1]


class Sidecar:
    def __init__(self, config: ServeConfig, probe=None, embedder=None) -> None:
        self.config = config
        if probe is None:
            probe, embedder = load_model(config.model)
        self.probe, self.embedder = probe, embedder
        try:
            self.tau = float(probe.threshold(config.alpha))
        except ValueError as exc:
            raise SidecarError(str(exc)) from None
        if probe.features.time_input == "timeout" and probe.default_timeout is None:
            log.info("model uses the 'timeout' time input: every episode must send 'timeout' at step 0")
        import torch

        torch.set_num_threads(max(1, config.torch_threads))
        self.id = config.sidecar_id or uuid.uuid4().hex[:12]
        proto.check_key_chunk(self.id, "sidecar id")
        self.prefix = config.prefix
        self.model_info = {"name": probe.name, "version": probe.version}
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.table = EpisodeTable(len(probe.nets), probe.hidden, config.max_episodes)
        self.stats = Stats()
        self._emb_by_text: dict[str, int] = {}
        self._emb_by_vec: dict[bytes, int] = {}
        self._h0 = np.zeros((len(probe.nets), 0, probe.hidden), np.float32)
        self._c0 = np.zeros_like(self._h0)
        self._emb_count = 0
        self._stop = threading.Event()
        self._session = None
        self._fifo = None  # the chunk/end FIFO subscriber (all-shards mode)
        self._nudge = None
        self._decls: list = []
        self._token = None
        self._pack = msgpack.Packer(use_bin_type=True).pack
        self.mcap = None
        if config.log_dir:
            from .mcap_log import McapLog

            self.mcap = McapLog(config.log_dir, max_bytes=config.log_max_bytes, max_seconds=config.log_max_seconds,
                                flush_seconds=config.log_flush_seconds, prefix=config.prefix.replace("/", "_"))
        self._last_sweep = time.monotonic()

    # ---- session --------------------------------------------------------------------------------
    def start(self) -> "Sidecar":
        import zenoh

        cfg = self.config
        mode = "router" if cfg.router else "peer"
        try:
            zconf = zenoh_config(mode, cfg.listen, cfg.connect, cfg.multicast_scouting, cfg.zenoh_config)
            self._session = zenoh.open(zconf)
        except Exception as exc:  # zenoh raises ZError for bad endpoints / ports in use
            raise SidecarError(f"cannot open the Zenoh session (mode {mode}, listen {cfg.listen}, "
                               f"connect {cfg.connect}): {exc}") from None
        self._encoding = zenoh.Encoding(proto.ENCODING)
        self._block = zenoh.CongestionControl.BLOCK  # replies are never dropped silently
        self._json_encoding = zenoh.Encoding(proto.STATUS_ENCODING)
        s = self._session
        q = self.queue
        # How a callback hands an event to the serving loop: a plain queue put, or (all-shards
        # mode, below) a queue put plus a nudge on the FIFO the serving loop is blocked on.
        put = q.put
        perf = time.perf_counter_ns

        def on_chunk(sample) -> None:
            put((CHUNK, str(sample.key_expr), sample.payload.to_bytes(), perf()))

        def on_end(sample) -> None:
            put((END, str(sample.key_expr), sample.payload.to_bytes(), perf()))

        if not cfg.shards:
            # All shards: chunks and ends arrive, in order, on one Rust-side FIFO that the serving
            # thread reads itself (no Python callback, no GIL hand-off per message). "$*n$*"
            # matches the kinds "chunk" and "end" and neither "score" nor "alert". Events that
            # still come by callback (liveliness, status queries, stop) go on the queue and nudge
            # the FIFO with a session-local put, so the serving thread wakes up in order.
            self._nudge_key = f"{self.prefix}/_/_/{self.id}/nudge"
            self._fifo = s.declare_subscriber(f"{self.prefix}/*/*/*/$*n$*", zenoh.handlers.FifoChannel(FIFO_CAPACITY))
            self._decls.append(self._fifo)
            local = zenoh.Locality.SESSION_LOCAL
            nudge_key = zenoh.KeyExpr(self._nudge_key)
            session_put = s.put

            def nudge() -> None:
                try:
                    session_put(nudge_key, b"", allowed_destination=local)
                except Exception:  # the session is closing
                    pass

            self._nudge = nudge

            def put_and_nudge(item) -> None:
                q.put(item)
                nudge()

            put = put_and_nudge

            def tick() -> None:  # idle work (log flush, idle sweep) and signal handling need a beat
                while not self._stop.wait(TICK_SECONDS):
                    nudge()

            threading.Thread(target=tick, name="actprobe-tick", daemon=True).start()

        def on_robot(sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                put((ROBOT_GONE, str(sample.key_expr).rsplit("/", 1)[-1], None, perf()))

        def on_status(query) -> None:
            put((STATUS, query, None, perf()))

        if cfg.shards:  # a set of shards: one callback subscription per shard and kind
            for key in proto.subscription_keys(self.prefix, "chunk", cfg.shards):
                self._decls.append(s.declare_subscriber(key, on_chunk))
            for key in proto.subscription_keys(self.prefix, "end", cfg.shards):
                self._decls.append(s.declare_subscriber(key, on_end))
        self._decls.append(s.liveliness().declare_subscriber(f"{self.prefix}/@robot/*", on_robot))
        self._decls.append(s.declare_queryable(proto.status_key(self.prefix, self.id), on_status))
        self._token = s.liveliness().declare_token(proto.sidecar_token_key(self.prefix, self.id))
        log.info("sidecar %s serving %s (alpha %.4g, tau %.4f) on %s %s, listen %s, connect %s",
                 self.id, self.config.model, cfg.alpha, self.tau, mode, self.prefix, cfg.listen, cfg.connect)
        return self

    def stop(self) -> None:
        """Ask the serving loop to finish (safe from any thread or a signal handler)."""
        self._stop.set()
        self.queue.put((WAKE, None, None, 0))
        if self._nudge is not None:
            self._nudge()

    def close(self) -> None:
        self._stop.set()  # ends the tick thread
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self._decls = []
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
            self._token = None
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None

    def __enter__(self) -> "Sidecar":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
        self.close()

    # ---- serving loop ---------------------------------------------------------------------------
    def serve_forever(self) -> None:
        if self._fifo is not None:
            self._serve_fifo()
            return
        q = self.queue
        max_batch = self.config.max_batch
        while not self._stop.is_set():
            try:
                item = q.get(timeout=0.05)
            except queue.Empty:
                self._idle()
                continue
            items = [item]
            try:
                while len(items) < max_batch:
                    items.append(q.get_nowait())
            except queue.Empty:
                pass
            self.process(items)
            now = time.monotonic()
            if now - self._last_sweep > 1.0:
                self._sweep(now)

    def _serve_fifo(self) -> None:
        """The serving loop when chunks and ends come on the FIFO: block on it, then take what
        else is there (up to max_batch); a nudge brings in the queued callback events."""
        fifo, q = self._fifo, self.queue
        recv, try_recv = fifo.recv, fifo.try_recv
        max_batch = self.config.max_batch
        nudge_key = self._nudge_key
        perf = time.perf_counter_ns
        last_work = time.monotonic()
        while not self._stop.is_set():
            try:
                sample = recv()
            except Exception:  # the subscriber was undeclared (close)
                break
            items: list = []
            while sample is not None:
                key = str(sample.key_expr)
                if key.endswith("/chunk"):
                    items.append((CHUNK, key, sample.payload.to_bytes(), perf()))
                elif key.endswith("/end"):
                    items.append((END, key, sample.payload.to_bytes(), perf()))
                elif key == nudge_key:
                    try:
                        while True:
                            items.append(q.get_nowait())
                    except queue.Empty:
                        pass
                if len(items) >= max_batch:
                    break
                sample = try_recv()
            now = time.monotonic()
            if items:
                self.process(items)
                last_work = now
            elif now - last_work > 0.05:
                self._idle()
                last_work = now
            if now - self._last_sweep > 1.0:
                self._sweep(now)

    def run_in_thread(self) -> threading.Thread:
        t = threading.Thread(target=self.serve_forever, name="actprobe-serve", daemon=True)
        t.start()
        return t

    def _idle(self) -> None:
        if self.mcap is not None:
            self.mcap.flush()
        self._sweep(time.monotonic())

    def _sweep(self, now: float) -> None:
        self._last_sweep = now
        for info in self.table.idle(now, self.config.idle_timeout):
            self._close_episode(info, "aborted", "idle", {})

    def process(self, items: list) -> None:
        """Handle one drained batch of queue items, in order.

        Chunks go into rounds: an episode's first chunk in this batch into round 0, its second
        into round 1, and so on, each validated against the state its predecessors will leave
        (``self._pending``). An end, a lost robot or a step-0 restart of an episode with chunks
        still in the rounds scores the rounds first, so every episode's order is kept.
        """
        self._rounds: list[Round] = []
        self._pending: dict[tuple[str, str], tuple[EpisodeInfo, int, int, int]] = {}
        for kind, a, b, t in items:
            try:
                if kind == CHUNK:
                    self._take_chunk(a, b, t)
                elif kind == END:
                    self._take_end(a, b)
                elif kind == ROBOT_GONE:
                    self._flush()
                    self._robot_gone(a)
                elif kind == STATUS:
                    self._answer_status(a)
            except Exception:  # a bug must never take the sidecar down
                log.exception("internal error on a %s item", kind)
                if kind in (CHUNK, END) and isinstance(a, str):
                    parts = a.split("/")
                    try:
                        step, t_ns = _step_and_t_ns(proto.decode_map(b, None))
                    except Exception:  # noqa: BLE001 - undecodable: an unmatched error reply
                        step = t_ns = None
                    self._reply_error(a.rsplit("/", 1)[0] + "/score", parts[-3], parts[-2], step, t_ns,
                                      ProtocolError("internal", "the sidecar failed on this message"))
                else:
                    self.stats.errors["internal"] += 1
        self._flush()

    def _flush(self) -> None:
        """Score the pending rounds in order (one batched LSTM step each)."""
        rounds, self._rounds, self._pending = self._rounds, [], {}
        for rnd in rounds:
            try:
                self._score_round(rnd)
            except Exception:
                log.exception("internal error while scoring a round of %d chunks", len(rnd))
                for info, msg in zip(rnd.infos, rnd.msgs):
                    self._reply_error(info.score_key, info.robot, info.episode, msg.step, msg.t_ns,
                                      ProtocolError("internal", "the sidecar failed to score this chunk"))

    # ---- one chunk in ---------------------------------------------------------------------------
    def _take_chunk(self, key: str, payload: bytes, t_recv: int) -> None:
        base = key[: -len("chunk")]
        score_key = base + "score"
        parts = key.split("/")
        robot, episode = (parts[-3], parts[-2]) if len(parts) >= 3 else ("", "")
        step = t_ns = None
        ekey = (robot, episode)
        known = self.table.info.get(ekey)
        try:
            if known is None or known.base != base:  # an open episode's key was checked when it opened
                proto.parse_episode_key(key, self.prefix)
            msg = proto.fast_chunk(payload, self.config.max_payload)  # the common case, or None
            if msg is None:
                raw = proto.decode_map(payload, self.config.max_payload)
                step, t_ns = _step_and_t_ns(raw)
                msg = proto.parse_chunk(raw)
            hh, d = msg.actions.shape
            if hh > self.config.max_horizon or d > self.config.max_dim:
                raise ProtocolError("bad_shape", f"chunk of {hh}x{d} exceeds this sidecar's limit of "
                                                 f"{self.config.max_horizon}x{self.config.max_dim} (max_horizon x max_dim)")
            try:
                self.table.ensure_shape(hh, d)  # here, so that a failure refuses this chunk only
            except MemoryError:
                raise ProtocolError("too_large", f"no memory to hold {hh}x{d} chunks for every episode") from None
        except ProtocolError as exc:
            self._refused(known, score_key, robot, episode, step, t_ns, exc)
            return
        pend = self._pending.get(ekey)
        if msg.replay:
            held = pend[0] if pend is not None else known
            if held is not None:
                next_step = pend[1] if pend is not None else int(self.table.step[held.slot]) + 1
                if (msg.step == 0 and msg.t_ns == held.start_t_ns) or 0 < msg.step < next_step:
                    # A replay of steps this sidecar already holds (the client replays to every
                    # sidecar when a new one appears): the originals were or will be answered.
                    self.stats.duplicate_replays += 1
                    return
        try:
            if msg.step == 0:
                if pend is not None:
                    self._flush()
                info = self._start_episode(robot, episode, msg, self.table.get(robot, episode), score_key, base)
                r = 0
            else:
                if pend is not None:
                    info, expected, dim, r = pend
                    r += 1
                else:
                    info = known
                    if info is None:
                        self._reply_resync(score_key, robot, episode, msg)
                        return
                    expected, dim, r = int(self.table.step[info.slot]) + 1, int(self.table.dim[info.slot]), 0
                if msg.step != expected:
                    what = "repeats" if msg.step < expected else "skips ahead of"
                    raise ProtocolError("bad_step", f"step {msg.step} {what} the episode: expected step {expected}",
                                        {"expected_step": expected})
                if msg.actions.shape[1] != dim:  # parse_chunk has checked everything else check_chunk checks
                    self._check_actions(msg.actions, dim)
        except ProtocolError as exc:
            self._refused(known, score_key, robot, episode, msg.step, msg.t_ns, exc)
            return
        while len(self._rounds) <= r:
            self._rounds.append(Round())
        self._rounds[r].add(info, msg, t_recv)
        self._pending[ekey] = (info, msg.step + 1, msg.actions.shape[1], r)

    @staticmethod
    def _check_actions(actions: np.ndarray, dim: int | None) -> None:
        try:
            check_chunk(actions, dim)
        except ValueError as exc:
            text = str(exc)
            code = "dim_changed" if "dimension changed" in text else "not_finite" if "NaN" in text else "bad_shape"
            raise ProtocolError(code, text) from None

    def _start_episode(self, robot, episode, msg, info, score_key, base) -> EpisodeInfo:
        """Validate a step-0 header and open (or restart) the episode. Raises before any change."""
        self._check_actions(msg.actions, None)
        timeout = msg.timeout if msg.timeout is not None else self.probe.default_timeout
        if self.probe.features.time_input == "timeout" and timeout is None:
            raise ProtocolError("missing_field", "this model's time input is k/(T-1): step 0 must carry 'timeout' (T, in chunks)")
        emb_idx = self._embedding(msg.task, msg.task_embedding)
        if info is not None:
            self._close_episode(info, "aborted", "restart", {})
        try:
            info = self.table.open(robot, episode, msg.task, msg.task_embedding is not None, emb_idx,
                                   timeout, msg.meta, time.monotonic())
        except TableFull as exc:
            raise ProtocolError("too_many_episodes", str(exc)) from None
        info.base = base
        info.score_kx = self._key_expr(score_key)
        info.start_t_ns = msg.t_ns
        self.stats.episodes_opened += 1
        log.info("episode open %s/%s task=%r", robot, episode, msg.task)
        if self.mcap is not None:
            self.mcap.episode_start(robot, episode, msg.task, msg.task_embedding is not None, msg.timeout,
                                    msg.stride, msg.meta, msg.t_ns, task_embedding=msg.task_embedding)
        return info

    def _key_expr(self, key: str):
        """A declared-once ``zenoh.KeyExpr`` for an episode's reply key (a put skips re-parsing it)."""
        try:
            import zenoh

            return zenoh.KeyExpr(key)
        except Exception:
            return key

    def _embedding(self, task: str | None, vector: np.ndarray | None) -> int:
        """Index of the task's cached embedding and initial LSTM state (computed once per text)."""
        if vector is None and task in self._emb_by_text:
            return self._emb_by_text[task]
        try:
            v = resolve(self.embedder, text=task, vector=vector)
        except EmbeddingError as exc:
            code = "bad_embedding" if vector is not None else "unknown_task"
            raise ProtocolError(code, str(exc)) from None
        except Exception as exc:
            raise ProtocolError("unknown_task", f"cannot embed task {task!r}: {exc}") from None
        v = np.asarray(v, np.float32).reshape(-1)
        if v.shape[0] != self.probe.embed_dim:
            raise ProtocolError("bad_embedding", f"embedding has dimension {v.shape[0]}, the model expects {self.probe.embed_dim}")
        if vector is not None:
            k = v.tobytes()
            if k in self._emb_by_vec:
                return self._emb_by_vec[k]
        h0, c0 = self.probe.initial_state(v[None])
        idx = self._emb_count
        if idx >= self._h0.shape[1]:
            grow = max(16, self._h0.shape[1])
            self._h0 = np.concatenate([self._h0, np.zeros((self._h0.shape[0], grow, self._h0.shape[2]), np.float32)], 1)
            self._c0 = np.concatenate([self._c0, np.zeros((self._c0.shape[0], grow, self._c0.shape[2]), np.float32)], 1)
        self._h0[:, idx], self._c0[:, idx] = h0[:, 0], c0[:, 0]
        self._emb_count += 1
        if vector is not None:
            self._emb_by_vec[v.tobytes()] = idx
        else:
            self._emb_by_text[task] = idx
        return idx

    # ---- the batched step -----------------------------------------------------------------------
    def _score_round(self, rnd: Round) -> None:
        n = len(rnd)
        if n == 0:
            return
        if n == 1:
            self._score_one(rnd)
            return
        tb = self.table
        msgs = rnd.msgs
        slots = np.array([i.slot for i in rnd.infos], np.int64)
        steps = np.array([m.step for m in msgs], np.int64)
        strides = np.array([m.stride for m in msgs], np.int64)
        shapes = np.array([m.actions.shape for m in msgs], np.int64).reshape(n, 2)
        hs, ds = shapes[:, 0], shapes[:, 1]
        first = steps == 0
        h_all, d_all = int(hs.max()), int(ds.max())  # the table was widened when each chunk was taken
        feats = np.zeros((n, 3), np.float64)
        uniform = h_all == int(hs.min()) and d_all == int(ds.min())  # the usual case: one (H, D)
        for d in ([d_all] if uniform else np.unique(ds)):
            idx = np.arange(n) if uniform or len(ds) == 1 else np.flatnonzero(ds == d)
            h_max = h_all if uniform else int(hs[idx].max())
            if uniform:  # the same float64 values as filling a zero block chunk by chunk
                cur = np.stack([m.actions for m in msgs]).astype(np.float64, copy=False)
            else:
                cur = np.zeros((len(idx), h_max, int(d)), np.float64)
                for j, i in enumerate(idx):
                    a = msgs[i].actions
                    cur[j, : a.shape[0]] = a
            s = slots[idx]
            prev_len = tb.prev_len[s].astype(np.int64)
            prev = tb.prev[s, : max(int(prev_len.max()), 1), : int(d)]
            tce = tce_batch(prev, prev_len, cur, hs[idx], strides[idx])
            feats[idx, 0] = np.where(first[idx], 0.0, tce)
            feats[idx, 1] = acm_batch(cur, hs[idx], strides[idx], self.probe.features.acm)
            tb.prev[s, :h_max, : int(d)] = cur
        if self.probe.features.time_input == "timeout":
            feats[:, 2] = time_feature(steps, "timeout", tb.timeout[slots])
        else:
            feats[:, 2] = time_feature(steps, self.probe.features.time_input, None)
        h = tb.h[:, slots]
        c = tb.c[:, slots]
        if first.any():
            e = tb.emb_idx[slots[first]]
            h[:, first] = self._h0[:, e]
            c[:, first] = self._c0[:, e]
        p, h1, c1 = self.probe.step(feats, h, c)
        tb.h[:, slots] = h1
        tb.c[:, slots] = c1
        p_max = np.where(first, p, np.maximum(tb.p_max[slots], p))
        was_alerted = tb.alerted[slots] & ~first
        alert = p_max >= self.tau
        new_alert = alert & ~was_alerted
        tb.p_max[slots] = p_max
        tb.p_last[slots] = p
        tb.alerted[slots] = alert | was_alerted
        tb.first_alert[slots[new_alert]] = steps[new_alert]
        tb.step[slots] = steps
        tb.prev_len[slots] = hs
        tb.dim[slots] = ds
        tb.chunks[slots] += 1
        tb.last_seen[slots] = time.monotonic()
        self.stats.chunks += n
        self.stats.batches += 1
        self.stats.batch_sizes.add_many(np.array([n]))
        self._publish(rnd, p, p_max, alert, new_alert, feats)

    def _score_one(self, rnd: Round) -> None:
        """``_score_round`` for a round of one chunk (one robot, or a quiet fleet): the same
        features (``tce_batch`` / ``acm_batch`` / ``time_feature`` with B = 1), the same
        ``Probe.step`` and the same state updates, with scalar reads and writes of the table
        instead of gathers and scatters (each numpy call costs microseconds at B = 1)."""
        tb = self.table
        info, msg = rnd.infos[0], rnd.msgs[0]
        slot, step, stride = info.slot, msg.step, msg.stride
        hh, d = msg.actions.shape
        first = step == 0
        cur = msg.actions.astype(np.float64)[None]
        lens, strides = np.array([hh], np.int64), np.array([stride], np.int64)
        if first:
            tce = 0.0
        else:
            prev_len = int(tb.prev_len[slot])
            prev = tb.prev[slot : slot + 1, : max(prev_len, 1), :d]
            tce = float(tce_batch(prev, np.array([prev_len], np.int64), cur, lens, strides)[0])
        acm = float(acm_batch(cur, lens, strides, self.probe.features.acm)[0])
        steps = np.array([step], np.int64)
        if self.probe.features.time_input == "timeout":
            t = float(time_feature(steps, "timeout", tb.timeout[slot : slot + 1])[0])
        else:
            t = float(time_feature(steps, self.probe.features.time_input, None)[0])
        tb.prev[slot, :hh, :d] = cur[0]
        feats = np.array([[tce, acm, t]], np.float64)
        if first:
            e = int(tb.emb_idx[slot])
            h, c = self._h0[:, e : e + 1], self._c0[:, e : e + 1]
        else:
            h, c = tb.h[:, slot : slot + 1], tb.c[:, slot : slot + 1]
        p, h1, c1 = self.probe.step(feats, h, c)
        tb.h[:, slot] = h1[:, 0]
        tb.c[:, slot] = c1[:, 0]
        pj = float(p[0])
        pm = pj if first else max(float(tb.p_max[slot]), pj)
        was_alerted = bool(tb.alerted[slot]) and not first
        alert = pm >= self.tau
        new_alert = alert and not was_alerted
        tb.p_max[slot] = pm
        tb.p_last[slot] = pj
        tb.alerted[slot] = alert or was_alerted
        if new_alert:
            tb.first_alert[slot] = step
        tb.step[slot] = step
        tb.prev_len[slot] = hh
        tb.dim[slot] = d
        tb.chunks[slot] += 1
        tb.last_seen[slot] = time.monotonic()
        self.stats.chunks += 1
        self.stats.batches += 1
        self.stats.batch_sizes.add_many(_ONE)
        self._publish(rnd, (pj,), (pm,), (alert,), (new_alert,), feats)

    def _publish(self, rnd: Round, p, p_max, alert, new_alert, feats) -> None:
        session_put = self._session.put
        enc = self._encoding
        block = self._block

        def put(key, payload, encoding):
            session_put(key, payload, encoding=encoding, congestion_control=block)

        pack = self._pack
        tau, model, sid = self.tau, self.model_info, self.id
        mcap = self.mcap
        lat = []
        perf = time.perf_counter_ns
        for j, (info, msg) in enumerate(zip(rnd.infos, rnd.msgs)):
            pj, pm, al = float(p[j]), float(p_max[j]), bool(alert[j])
            answer = not msg.replay or msg.want_score
            if mcap is not None:
                mcap.chunk(info.robot, info.episode, msg.step, msg.actions, msg.stride, msg.t_ns, msg.replay)
                mcap.features(info.robot, info.episode, msg.step, feats[j, 0], feats[j, 1], feats[j, 2])
                mcap.score(info.robot, info.episode, msg.step, pj, pm, al, tau, msg.t_ns, "ok")
            if msg.replay:
                self.stats.replays += 1
            if answer:
                put(info.score_kx, pack({
                    "v": 1, "robot": info.robot, "episode": info.episode, "step": msg.step, "p": pj, "p_max": pm,
                    "alert": al, "tau": tau, "model": model, "t_ns": msg.t_ns, "status": "ok", "sidecar": sid,
                }), encoding=enc)
                lat.append(perf() - rnd.t_recv[j])
            if new_alert[j]:
                self.stats.alerts += 1
                log.info("ALERT %s/%s step %d p %.3f p_max %.3f tau %.3f", info.robot, info.episode, msg.step, pj, pm, tau)
                if mcap is not None:
                    mcap.alert(info.robot, info.episode, msg.step, pj, pm, tau, info.task, msg.t_ns)
                if answer:
                    put(info.alert_key, pack({
                        "v": 1, "robot": info.robot, "episode": info.episode, "step": msg.step, "p": pj, "p_max": pm,
                        "tau": tau, "task": info.task, "t_ns": msg.t_ns, "sidecar": sid,
                    }), encoding=enc)
        self.stats.replies += len(lat)
        if lat:
            self.stats.latency_ms.add_many(np.asarray(lat, np.float64) / 1e6)

    # ---- replies that are not scores ------------------------------------------------------------
    def _refused(self, known: EpisodeInfo | None, score_key, robot, episode, step, t_ns, exc: ProtocolError) -> None:
        """A refused chunk: the error reply; its open episode stays as it was, but is not idle
        (its robot is still sending)."""
        if known is not None and self.table.get(robot, episode) is known:
            self.table.last_seen[known.slot] = time.monotonic()
        self._reply_error(score_key, robot, episode, step, t_ns, exc)

    def _reply_error(self, score_key, robot, episode, step, t_ns, exc: ProtocolError) -> None:
        self.stats.errors[exc.code] += 1
        log.warning("bad input on %s: [%s] %s", score_key, exc.code, exc.message)
        if self.mcap is not None and robot and episode and isinstance(step, int) and step >= 0:
            try:
                self.mcap.score(robot, episode, step, None, None, False, self.tau, t_ns, "error", exc.code)
            except Exception:
                log.exception("cannot log an error reply")
        try:
            self._session.put(score_key, self._pack({
                "v": 1, "robot": robot, "episode": episode, "step": step, "t_ns": t_ns, "status": "error",
                "error": {"code": exc.code, "message": exc.message}, "tau": self.tau, "model": self.model_info,
                "sidecar": self.id, **exc.fields,
            }), encoding=self._encoding, congestion_control=self._block)
        except Exception as put_exc:  # e.g. a key that is not a valid key expression
            log.warning("cannot reply on %r: %s", score_key, put_exc)

    def _reply_resync(self, score_key, robot, episode, msg: proto.ChunkMsg) -> None:
        self.stats.resyncs += 1
        if self.mcap is not None:
            self.mcap.score(robot, episode, msg.step, None, None, False, self.tau, msg.t_ns, "resync")
        self._session.put(score_key, self._pack({
            "v": 1, "robot": robot, "episode": episode, "step": msg.step, "t_ns": msg.t_ns, "status": "resync",
            "expected_step": 0, "tau": self.tau, "model": self.model_info, "sidecar": self.id,
        }), encoding=self._encoding, congestion_control=self._block)

    # ---- episode end, liveliness, idle ----------------------------------------------------------
    def _take_end(self, key: str, payload: bytes) -> None:
        score_key = key[: -len("end")] + "score"
        parts = key.split("/")
        robot, episode = parts[-3], parts[-2]
        try:
            proto.parse_episode_key(key, self.prefix)
            end = proto.parse_end(proto.decode_map(payload, self.config.max_payload))
        except ProtocolError as exc:
            self._reply_error(score_key, robot, episode, None, None, exc)
            return
        if (robot, episode) in self._pending:
            self._flush()
        info = self.table.get(robot, episode)
        if info is None:
            log.info("end for unknown episode %s/%s (%s): nothing to free", robot, episode, end.outcome)
            return
        self._close_episode(info, end.outcome, "end", end.meta)

    def _close_episode(self, info: EpisodeInfo, outcome: str, reason: str, meta: dict) -> None:
        tb, s = self.table, info.slot
        steps, p_max, alerted = int(tb.chunks[s]), float(tb.p_max[s]), bool(tb.alerted[s])
        first = int(tb.first_alert[s])
        self.table.close(info.robot, info.episode)
        self.stats.episodes_closed[reason] += 1
        log.info("episode closed %s/%s outcome=%s reason=%s steps=%d p_max=%.3f alerted=%s",
                 info.robot, info.episode, outcome, reason, steps, p_max, alerted)
        if self.mcap is not None:
            self.mcap.episode_end(info.robot, info.episode, outcome, steps, p_max, alerted,
                                  first if first >= 0 else None, reason, {**(info.meta or {}), **(meta or {})}, info.task)

    def _robot_gone(self, robot: str) -> None:
        for episode in sorted(self.table.by_robot.get(robot, ())):
            info = self.table.get(robot, episode)
            if info is not None:
                self._close_episode(info, "aborted", "liveliness", {})

    # ---- status ---------------------------------------------------------------------------------
    def status_document(self, episodes: int = 0) -> dict:
        doc = self.stats.document(
            id=self.id, model={**self.model_info, "path": self.config.model}, alpha=self.config.alpha, tau=self.tau,
            prefix=self.prefix, shards=self.config.shards or "all", open_episodes=len(self.table),
            task_embeddings_cached=self._emb_count, table_bytes=self.table.nbytes(), protocol=proto.VERSION,
            log=self.mcap.health() if self.mcap is not None else None,
        )
        if episodes:
            tb = self.table
            rows = []
            infos = list(tb.info.values())
            if len(infos) > episodes:  # the highest running max first: what an operator watches for
                pm = tb.p_max[[i.slot for i in infos]]
                top = np.argpartition(-pm, int(episodes) - 1)[: int(episodes)]
                infos = [infos[j] for j in top]
            for info in infos:
                s = info.slot
                rows.append({"robot": info.robot, "episode": info.episode, "step": int(tb.step[s]),
                             "p": float(tb.p_last[s]), "p_max": float(tb.p_max[s]), "alert": bool(tb.alerted[s])})
            doc["episode_list"] = rows
        return doc

    def _answer_status(self, query) -> None:
        try:
            n = 0
            try:
                v = query.parameters.get("episodes")
                n = int(v) if v else 0
            except (ValueError, TypeError, AttributeError):
                n = 0
            doc = self.status_document(n)
            query.reply(proto.status_key(self.prefix, self.id), json.dumps(doc), encoding=self._json_encoding)
        finally:
            query.drop()
