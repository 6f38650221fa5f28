"""Per-chunk features from raw action chunks: TCE, ACM and the time input (DESIGN §2).

This module is the single source of truth for the feature formulas. Training, offline
evaluation and the sidecar all call the batched functions below:

- ``tce_batch`` / ``acm_batch`` work on B (prev, cur) pairs padded to a common horizon, so the
  sidecar can compute the features of every ready episode in one vectorised call;
- ``episode_features`` feeds a whole episode through the same functions at once, and
  ``raw_features_of_episodes`` many episodes (offline scoring of a large log);
- ``StreamingFeatures`` feeds one chunk at a time through them (B = 1).

Only numpy is used, so this module is importable without torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from operator import attrgetter
from typing import Sequence

import numpy as np

ACM_VARIANTS = ("rms_executed", "l2_chunk")
MAX_NORMALIZER_SCALE = 1e12  # largest |mean| / (std + eps) or 1 / (std + eps) a stored normaliser may have
TIME_VARIANTS = ("absolute", "timeout")
# The reference code's absolute time input divides the step by this constant.
ABSOLUTE_TIME_SCALE = 100.0
NUM_FEATURES = 3  # (TCE, ACM, time)


@dataclass(frozen=True)
class FeatureConfig:
    """Which feature variants a model uses (stored in its artifact)."""

    acm: str = "rms_executed"  # what the reference code computed for the released data
    time_input: str = "absolute"  # k / 100; "timeout" is k / (T - 1)

    def __post_init__(self) -> None:
        if self.acm not in ACM_VARIANTS:
            raise ValueError(f"acm must be one of {ACM_VARIANTS}, got {self.acm!r}")
        if self.time_input not in TIME_VARIANTS:
            raise ValueError(f"time_input must be one of {TIME_VARIANTS}, got {self.time_input!r}")


def tce_batch(
    prev: np.ndarray,
    prev_len: np.ndarray,
    cur: np.ndarray,
    cur_len: np.ndarray,
    stride: np.ndarray,
) -> np.ndarray:
    """Temporal consistency error of B (previous, current) chunk pairs.

    ``prev`` and ``cur`` are (B, H, D) arrays padded along H; ``prev_len`` / ``cur_len`` hold
    each chunk's real horizon and ``stride`` how many actions of the previous chunk were
    executed before the current one was produced. The overlap ``prev[s:]`` vs
    ``cur[:H_prev - s]``, truncated to the shorter of the two, is compared by the mean of
    squared differences over time and action dimensions. With no overlap (s >= H_prev, e.g.
    H = s = 1) it is ``mean((cur[0] - prev[-1])**2)``.
    """
    # Written for the sidecar's hot path (a round of one chunk) and for whole logs (offline):
    # plain indexing and ufunc reductions, the squares summed over D by `einsum` (a reduction
    # over the short D axis was most of the time on large batches; the values move by rounding).
    prev = np.asarray(prev, dtype=np.float64)
    cur = np.asarray(cur, dtype=np.float64)
    prev_len = np.asarray(prev_len, dtype=np.int64)
    cur_len = np.asarray(cur_len, dtype=np.int64)
    stride = np.asarray(stride, dtype=np.int64)
    batch, horizon, dim = cur.shape
    overlap = np.minimum(prev_len - stride, cur_len)  # (B,)
    i = np.arange(horizon)
    prev_idx = np.minimum(np.maximum(stride[:, None] + i, 0), prev.shape[1] - 1)  # (B, H)
    rows = np.arange(batch)
    diff = prev[rows[:, None], prev_idx]
    np.subtract(diff, cur, out=diff)  # (B, H, D): prev[s + i] vs cur[i]
    sq = np.einsum("bhd,bhd->bh", diff, diff) / dim  # (B, H): mean over D
    sq[i >= overlap[:, None]] = 0.0  # outside the overlap (finite chunks: no 0 * inf)
    overlapping = np.add.reduce(sq, axis=1) / np.maximum(overlap, 1)
    last = cur[:, 0] - prev[rows, np.maximum(prev_len - 1, 0)]  # (B, D)
    no_overlap = np.add.reduce(last * last, axis=1) / dim
    return np.where(overlap > 0, overlapping, no_overlap)


def acm_batch(cur: np.ndarray, cur_len: np.ndarray, stride: np.ndarray, variant: str) -> np.ndarray:
    """Action chunk magnitude of B chunks (padded (B, H, D)).

    ``rms_executed``: root mean square of the executed part ``cur[:s]`` (reference code);
    ``l2_chunk``: L2 norm of the whole chunk flattened (paper text).
    """
    cur = np.asarray(cur, dtype=np.float64)
    cur_len = np.asarray(cur_len, dtype=np.int64)
    dim = cur.shape[2]
    i = np.arange(cur.shape[1])[None, :]
    sq = np.einsum("bhd,bhd->bh", cur, cur)  # (B, H): summed over D (see tce_batch)
    if variant == "l2_chunk":
        return np.sqrt((sq * (i < cur_len[:, None])).sum(axis=1))
    if variant == "rms_executed":
        executed = np.clip(np.asarray(stride, dtype=np.int64), 1, cur_len)
        total = (sq * (i < executed[:, None])).sum(axis=1)
        return np.sqrt(total / (executed * dim))
    raise ValueError(f"unknown ACM variant {variant!r}; expected one of {ACM_VARIANTS}")


def time_feature(step: np.ndarray, variant: str, timeout: np.ndarray | float | None) -> np.ndarray:
    """Time input of decision step k: ``k / 100`` (absolute) or ``k / (T - 1)`` (timeout)."""
    step = np.asarray(step, dtype=np.float64)
    if variant == "absolute":
        return step / ABSOLUTE_TIME_SCALE
    if variant == "timeout":
        if timeout is None:
            raise ValueError("the 'timeout' time input needs the episode budget T (in chunks)")
        t = np.asarray(timeout, dtype=np.float64)
        if np.any(t < 2):
            raise ValueError("the episode timeout T must be at least 2 chunks")
        return step / (t - 1.0)
    raise ValueError(f"unknown time input {variant!r}; expected one of {TIME_VARIANTS}")


def _pad(chunks: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    dims = [c.shape[1] for c in chunks]
    if min(dims) != max(dims):  # (a hand-made log's: the sidecar refuses such a chunk, dim_changed)
        k = next(k for k, d in enumerate(dims) if d != dims[0])
        raise ValueError(f"the action dimension changes within the episode: D={dims[0]} at step 0, "
                         f"D={dims[k]} at step {k}")
    lengths = np.array([c.shape[0] for c in chunks], dtype=np.int64)
    out = np.zeros((len(chunks), int(lengths.max()), chunks[0].shape[1]), dtype=np.float64)
    for j, c in enumerate(chunks):
        out[j, : c.shape[0]] = c
    return out, lengths


def raw_episode_features(
    chunks: Sequence[np.ndarray], strides: Sequence[int] | int, acm: str
) -> tuple[np.ndarray, np.ndarray]:
    """(TCE, ACM) of every step of one episode, vectorised over the steps."""
    if len(chunks) == 0:
        return np.zeros(0), np.zeros(0)
    padded, lengths = _checked_stack(chunks)
    s = np.broadcast_to(np.asarray(strides, dtype=np.int64), (len(chunks),))
    if s.min() < 1:  # a stride of 0 or -3 had given the features of 1, silently
        raise ValueError(f"stride must be >= 1 (actions executed per chunk), got {int(s.min())}")
    tce = np.zeros(len(chunks))
    if len(chunks) > 1:
        tce[1:] = tce_batch(padded[:-1], lengths[:-1], padded[1:], lengths[1:], s[1:])
    return tce, acm_batch(padded, lengths, s, acm)


# Steps per call of the batched formulas when many episodes are computed at once: about a MB of
# float64 temporaries per call for 16 x 7 chunks (they stay in cache), ~100 calls per 100,000 steps.
MANY_BLOCK = 1024


def raw_features_of_episodes(
    episodes: Sequence[tuple[Sequence[np.ndarray], np.ndarray]], acm: str
) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """``raw_episode_features`` of many (chunks, strides) episodes at once, the same values.

    Episodes whose chunks are finite float ndarrays of one (H, D) and dtype, with one integer
    stride per chunk, are taken together with the others of that shape through ``tce_batch`` and
    ``acm_batch``, ``MANY_BLOCK`` steps per call (the formulas work row by row: a row does not
    see its neighbours, so the values are the ones each episode's own call gives). Any other
    episode gets None: the caller computes it with ``raw_episode_features``, which gives its
    exact error, in its place in the order."""
    out: list = [None] * len(episodes)
    groups: dict[tuple, list[int]] = {}
    shape_dtype = attrgetter("shape", "dtype")
    for i, (chunks, strides) in enumerate(episodes):
        if not len(chunks) or not (isinstance(strides, np.ndarray) and strides.shape == (len(chunks),)
                                   and strides.dtype.kind in "iu" and strides.min() >= 1):
            continue
        kinds = set(map(shape_dtype, chunks)) if set(map(type, chunks)) == {np.ndarray} else ()
        if len(kinds) == 1:
            ((shape, dtype),) = kinds
            if len(shape) == 2 and shape[0] >= 1 and shape[1] >= 1 and dtype.kind == "f":
                groups.setdefault(shape, []).append(i)
    for shape, members in groups.items():
        _of_one_shape(episodes, members, shape, acm, out)
    return out


def _of_one_shape(episodes, members: list[int], shape: tuple[int, int], acm: str, out: list) -> None:
    """The features of the episodes ``members`` (chunks of one float shape) into ``out``; an
    episode with a non-finite value is left as None."""
    flat = [c for i in members for c in episodes[i][0]]
    lengths = np.array([len(episodes[i][0]) for i in members], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    s = np.concatenate([episodes[i][1] for i in members]).astype(np.int64, copy=False)
    n = len(flat)
    full = np.full(min(n, MANY_BLOCK), shape[0], dtype=np.int64)
    tce, acm_all, finite = np.zeros(n), np.empty(n), np.empty(n, dtype=bool)
    for a in range(0, n, MANY_BLOCK):  # a block of steps and the chunk before it, in float64
        b = min(a + MANY_BLOCK, n)
        lo = max(a - 1, 0)
        block = np.concatenate(flat[lo:b]).reshape(-1, *shape)
        finite[lo:b] = np.isfinite(block).all(axis=(1, 2))
        block = block.astype(np.float64, copy=False)  # exact from float16/32: as each episode's own astype
        with np.errstate(invalid="ignore"):  # a non-finite episode's values are thrown away below
            acm_all[a:b] = acm_batch(block[a - lo :], full[: b - a], s[a:b], acm)
            if b - 1 > lo:  # the tce of step j compares chunk j - 1 with chunk j
                j = max(a, 1)
                tce[j:b] = tce_batch(block[j - 1 - lo : b - 1 - lo], full[: b - j], block[j - lo :], full[: b - j], s[j:b])
    tce[starts] = 0.0  # an episode's first step has no previous chunk
    ok = np.logical_and.reduceat(finite, starts)
    for i, a, k, good in zip(members, starts, lengths, ok):
        if good:
            out[i] = (tce[a : a + k].copy(), acm_all[a : a + k].copy())


def episode_features(
    chunks: Sequence[np.ndarray],
    strides: Sequence[int] | int,
    config: FeatureConfig,
    timeout: float | None = None,
) -> np.ndarray:
    """Un-normalised (K, 3) feature matrix [TCE, ACM, time] of a whole episode."""
    tce, acm = raw_episode_features(chunks, strides, config.acm)
    return stack_features(tce, acm, config, timeout)


def stack_features(
    tce: np.ndarray, acm: np.ndarray, config: FeatureConfig, timeout: float | None = None
) -> np.ndarray:
    """Join per-step TCE and ACM with the time input into a (K, 3) matrix."""
    steps = np.arange(len(tce))
    t = time_feature(steps, config.time_input, timeout)
    return np.stack([np.asarray(tce, float), np.asarray(acm, float), t], axis=1)


def _checked_stack(chunks: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Checked chunks padded to (K, H_max, D) with their lengths. The common case (every chunk a
    numeric array of one shape) is stacked and checked once; anything else goes chunk by chunk
    through ``check_chunk``, which gives the exact error."""
    shape = getattr(chunks[0], "shape", None)
    if shape is not None and len(shape) == 2 and all(getattr(c, "shape", None) == shape for c in chunks):
        arr = np.stack(chunks)
        if arr.dtype.kind in "fiu" and arr.size and np.isfinite(arr).all():
            return arr.astype(np.float64, copy=False), np.full(len(chunks), shape[0], dtype=np.int64)
    checked = []
    for step, c in enumerate(chunks):
        try:
            checked.append(check_chunk(c))
        except ValueError as exc:  # say which chunk: a dataset's episode is left out with this reason
            raise ValueError(f"step {step}: {exc}") from None
    return _pad(checked)


def first_non_finite_step(features: np.ndarray) -> int | None:
    """The first step whose (K, 3) features hold NaN or Inf (finite chunks can still overflow),
    or None: one such value makes every weight and tau trained on it NaN."""
    bad = ~np.isfinite(features).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def check_chunk(chunk: np.ndarray, dim: int | None = None) -> np.ndarray:
    """A chunk as a finite float (H, D) array, or a ValueError saying what is wrong."""
    arr = np.asarray(chunk)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"action chunk must be numeric, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"action chunk must be a non-empty 2-D (H, D) array, got shape {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise ValueError(f"action dimension changed mid-episode: expected D={dim}, got {arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("action chunk contains NaN or Inf")
    return arr.astype(np.float64, copy=False)


class StreamingFeatures:
    """Features of one episode, one chunk at a time, through the same batched formulas."""

    def __init__(self, config: FeatureConfig, timeout: float | None = None) -> None:
        self.config = config
        self.timeout = timeout
        self.prev: np.ndarray | None = None
        self.step = 0

    def push(self, chunk: np.ndarray, stride: int) -> np.ndarray:
        """The (3,) un-normalised feature vector of the next chunk."""
        cur = check_chunk(chunk, None if self.prev is None else self.prev.shape[1])
        cur_b, cur_len = cur[None], np.array([cur.shape[0]])
        s = np.array([stride])
        if self.prev is None:
            tce = 0.0
        else:
            prev_len = np.array([self.prev.shape[0]])
            tce = float(tce_batch(self.prev[None], prev_len, cur_b, cur_len, s)[0])
        acm = float(acm_batch(cur_b, cur_len, s, self.config.acm)[0])
        t = float(time_feature(self.step, self.config.time_input, self.timeout))
        self.prev = cur
        self.step += 1
        return np.array([tce, acm, t])


@dataclass
class Normalizer:
    """z-score of the (TCE, ACM) features fitted on the training split; time is left as is."""

    mean: np.ndarray
    std: np.ndarray
    eps: float = 1e-7

    @classmethod
    def fit(cls, features: Sequence[np.ndarray]) -> "Normalizer":
        pooled = np.concatenate([f[:, :2] for f in features], axis=0)
        return cls(mean=pooled.mean(axis=0), std=pooled.std(axis=0))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = np.array(x, dtype=np.float64, copy=True)
        out[..., :2] = (out[..., :2] - self.mean) / (self.std + self.eps)
        return out

    def to_dict(self) -> dict:
        return {"mean": [float(v) for v in self.mean], "std": [float(v) for v in self.std], "eps": self.eps}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        """The stored normaliser, checked (ValueError): a NaN, a negative spread or a missing
        feature would make every served p NaN or mirrored, with nothing to show for it."""
        try:
            mean, std = np.asarray(d["mean"], float), np.asarray(d["std"], float)
            eps = d.get("eps", 1e-7)
            eps = float(eps) if not isinstance(eps, bool) else math.nan
        except (TypeError, ValueError) as exc:
            raise ValueError(f"normalization is not numbers ({exc})") from None
        if mean.shape != (2,) or std.shape != (2,):
            raise ValueError(f"normalization needs mean and std of the 2 features, got {mean.shape} and {std.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and math.isfinite(eps)):
            raise ValueError("normalization holds NaN or Inf")
        if np.any(std < 0) or eps < 0 or np.any(std + eps <= 0):
            raise ValueError(f"normalization needs std >= 0, eps >= 0 and std + eps > 0, got std {std.tolist()}, eps {eps}")
        # a fitted normaliser (eps 1e-7) scales by at most ~1e7; far beyond, ordinary features
        # overflow to inf and every p is NaN
        with np.errstate(over="ignore"):  # an overflow here is inf, which the comparison refuses
            too_large = np.any(np.maximum(1.0, np.abs(mean)) / (std + eps) > MAX_NORMALIZER_SCALE)
        if too_large:
            raise ValueError(f"normalization scales features by more than {MAX_NORMALIZER_SCALE:g} (mean {mean.tolist()}, "
                             f"std {std.tolist()}, eps {eps})")
        return cls(mean=mean, std=std, eps=eps)
