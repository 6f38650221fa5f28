"""The compiled scoring of a round (``sidecar/_round.c``), and when the engine may use it.

``Engine._score_round`` has two implementations of one thing: the Python path (the definition:
``models/features`` for TCE, ACM and the time input, ``Normalizer``, ``models/fast_step.FastStep``
for the ensemble's step, ``EpisodeTable.record_scores`` for the alert rule) and this one, which
evaluates the same formulas in the same precision in one C call. The network is so small that
the Python path's time is the overhead of its ~250 numpy calls per round, not arithmetic.

``fast_chunk`` decodes the common chunk message in C the same way (``protocol.fast_chunk`` is
its definition and takes whatever it does not). ``CompiledRound.score_one`` is both for a batch
of one chunk (the latency path), from its payload to its row, checked as ``Engine._take_chunk``
checks an open episode's next step. ``score_encoder`` encodes a score reply in C, byte for byte
as ``msgpack`` packs ``protocol.score_message``; ``object_counter`` counts a payload's msgpack
objects as ``protocol.count_objects`` does.

The compiled path takes the common round only: every chunk of one (H, D), float32 or float64,
each episode's previous chunk of that shape (or none, at step 0). For anything else it writes
nothing and the engine takes the Python path. ``tests/test_compiled_round.py`` checks every reply
and table column of the two paths against each other.

The extension is optional at install (``setup.py``); ``available()`` says whether it was built,
and ``ServeConfig.compiled`` (``--no-compiled``) turns it off.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Callable

import msgpack
import numpy as np

from ..clients import protocol as proto

try:
    from . import _round
except ImportError:  # installed without a C compiler: the Python path serves
    _round = None

if TYPE_CHECKING:
    from ..models.serving_probe import ServingProbe
    from .episodes import EpisodeTable

ACM_CODES = {"rms_executed": 0, "l2_chunk": 1}
TIME_CODES = {"absolute": 0, "timeout": 1}
RESULT_COLUMNS = ("p", "p_max", "alert", "new_alert", "tce", "acm", "time", "tau")
_DTYPES = {"<f4": np.dtype("<f4"), "<f8": np.dtype("<f8")}


def fast_chunk(payload: bytes, max_bytes: int | None) -> proto.ChunkMsg | None:
    """``protocol.fast_chunk`` with its common case decoded in C (``_round.decode_chunk``, which
    takes what ``fast_chunk`` takes or less); anything it does not take goes to
    ``protocol.fast_chunk`` itself. Same result either way."""
    r = _round.decode_chunk(payload, -1 if max_bytes is None else max_bytes, proto.MAX_ABS_VALUE)
    if r is None:
        return proto.fast_chunk(payload, max_bytes)
    step, stride, t_ns, replay, want, alerted, dtype, h, d, data = r
    return proto.ChunkMsg(step, np.frombuffer(data, _DTYPES[dtype]).reshape(h, d), stride, t_ns, replay, want, alerted)


def object_counter(compiled: bool = True) -> Callable[[bytes, int], int]:
    """``protocol.count_objects`` (the definition, and what serves without the extension or with
    ``compiled`` False) or ``_round.count_objects``, which gives the same count."""
    return _round.count_objects if compiled and _round is not None else proto.count_objects


def score_encoder(model: dict, compiled: bool = True) -> Callable[..., bytes]:
    """``encode(robot, episode, step, p, p_max, alert, tau, t_ns, sidecar)``: a score reply's bytes,
    ``msgpack`` of ``protocol.score_message`` (the definition, and what serves when the extension
    is not built or ``compiled`` is False), or the same bytes from ``_round.encode_score``, which
    takes the model map packed once."""
    pack = msgpack.Packer(use_bin_type=True).pack
    if not compiled or _round is None:
        return lambda robot, episode, step, p, p_max, alert, tau, t_ns, sidecar: pack(proto.score_message(
            robot, episode, step, p, p_max, alert, tau, model, t_ns, sidecar))
    packed, encode = pack(model), _round.encode_score
    return lambda robot, episode, step, p, p_max, alert, tau, t_ns, sidecar: encode(
        robot, episode, step, p, p_max, alert, tau, packed, t_ns, sidecar)


def available() -> bool:
    """Whether the extension was built on this install."""
    return _round is not None


def supports(probe: ServingProbe) -> bool:
    """Whether the compiled round computes this probe's features and network: a feature variant
    or network it does not know (one added to ``models/`` and not to ``_round.c``) is served by
    the Python path, not refused."""
    return (probe.features.acm in ACM_CODES and probe.features.time_input in TIME_CODES and probe.members > 0
            and len(probe.net_config.head) == 2 and probe.normalizer.mean.shape == (2,))


class CompiledRound:
    """The compiled round for one probe: the weights ``FastStep`` stacked (``probe.fast_step``)."""

    def __init__(self, probe, max_payload: int | None = None, max_horizon: int = 1 << 30, max_dim: int = 1 << 30) -> None:
        """``max_payload``, ``max_horizon`` and ``max_dim``: what ``score_one`` takes (the serving
        config's limits; anything beyond goes to the engine's general path, which refuses it)."""
        if _round is None:
            raise RuntimeError("the compiled round (actprobe.sidecar._round) is not built on this install")
        fast = probe.fast_step
        self.weights = tuple(np.ascontiguousarray(a, np.float32) for a in (
            fast.w_x, fast.w_h, fast.b, fast.w1_h, fast.w1_x, fast.b1, fast.w2, fast.b2, fast.w3, fast.b3))
        self.use_lstm = fast.use_lstm
        norm = probe.normalizer
        self.norm = (float(norm.mean[0]), float(norm.mean[1]), float(norm.std[0]), float(norm.std[1]), float(norm.eps))
        self.acm = ACM_CODES[probe.features.acm]
        self.time = TIME_CODES[probe.features.time_input]
        self.out = np.empty((64, len(RESULT_COLUMNS)), np.float64)
        self._cache = _round.new_cache()  # the weights' and table columns' buffers, kept between calls
        # score_one(payload, slot, table, table.prev, h0, c0, now): a chunk of the open episode in
        # `slot` from its payload to its scored row, in one call: (step, stride, t_ns, dtype, h, d,
        # data_offset, row) with row its RESULT_COLUMNS as a tuple, the table written as `score`
        # would write it for a round of that one chunk. None when it is not the steady state the
        # engine's general path would score that way (not the episode's next step, a replay,
        # another shape, a message decode_chunk does not take, beyond the limits, ...): then
        # nothing was written and the general path takes the chunk, answering what is wrong with
        # it. `chunk_msg` makes the message of a scored chunk when one is needed (a log, an
        # alert). It is _round.score_one with its constants bound once: on the latency path a
        # Python frame and a 22-item tuple per chunk cost more than the binding.
        self.score_one = functools.partial(
            _round.score_one, _round.new_cache(), -1 if max_payload is None else max_payload, proto.MAX_ABS_VALUE,
            max_horizon, max_dim, self.weights, self.use_lstm, *self.norm, self.acm, self.time,
            np.empty((1, len(RESULT_COLUMNS)), np.float64))

    def score(self, msgs: list, infos: list, table: EpisodeTable, h0: np.ndarray, c0: np.ndarray, now: float) -> np.ndarray | None:
        """Score the round in place (features, step, the alert rule at each episode's ``table.tau``,
        previous chunks) and return its (n, 8) results (``RESULT_COLUMNS``); None when it is not
        the common round. Then nothing was written, except that step-0 episodes may have been given
        their row in the shape's block, which the Python path's ``PrevChunks.store`` would give them."""
        shape = msgs[0].actions.shape
        prev = table.prev
        if len(shape) != 2:
            return None
        b = prev.block_id(*shape)
        if b is None:
            return None
        n = len(msgs)
        if n > len(self.out):
            self.out = np.empty((2 * n, len(RESULT_COLUMNS)), np.float64)
        args = (self._cache, msgs, infos, table, prev, b, prev.blocks[b], self.weights, self.use_lstm, h0, c0, *self.norm,
                self.acm, self.time, now, self.out)
        r = _round.score_round(*args)
        if type(r) is list:  # step-0 episodes new to this shape's block: give them their row, again
            for slot in r:
                prev.move(slot, b)
            r = _round.score_round(*args)
        return None if r is None or type(r) is list else self.out[:n]

    @staticmethod
    def chunk_msg(payload: bytes, scored: tuple, actions: bool = True) -> proto.ChunkMsg:
        """The message of a chunk ``score_one`` scored; ``actions=False``: without its array (a view
        of the payload costs numpy calls only a log needs)."""
        step, stride, t_ns, dtype, h, d, offset, _row = scored
        chunk = np.frombuffer(payload, _DTYPES[dtype], h * d, offset).reshape(h, d) if actions else None
        return proto.ChunkMsg(step, chunk, stride, t_ns, False, False)
