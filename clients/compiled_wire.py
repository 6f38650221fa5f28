"""The thin client's compiled codec (``clients/_wire.c``), and when the client uses it.

Two per-chunk messages have a compiled form: the chunk the client sends after step 0
(``encode_chunk``: checked, encoded and packed in one call) and the status ``ok`` score reply it
gets back (``decode_score``: decoded and its fields read in one call). In a blocking round trip
the client's Python runs cold, at 3-5x its hot cost, so these calls take tens of µs off every
``score()`` (docs/performance.md, thirteenth session).

The Python path stays the definition and the fallback: each compiled call takes the common case
only and returns None for anything else (step 0, a list, float16, a value out of bounds, an error
or resync reply, bytes keys, ...), and the Python path then takes it and says what is wrong with
it. ``tests/test_compiled_wire.py`` compares the two. The extension is optional at install
(``setup.py``): without a C compiler the client runs in pure Python; ``ProbeClient(compiled=False)``
turns it off (an A/B of the two).
"""

from __future__ import annotations

from typing import Callable

try:
    from . import _wire
except ImportError:  # installed without a C compiler: the Python path serves
    _wire = None


def available() -> bool:
    """Whether the extension was built."""
    return _wire is not None


def chunk_encoder(compiled: bool = True) -> Callable | None:
    """``_wire.encode_chunk(arr, step, stride, t_ns, dim, max_abs) -> (payload, array map) | None``,
    or None when the client encodes in Python."""
    return _wire.encode_chunk if compiled and _wire is not None else None


def score_decoder(compiled: bool = True) -> Callable[[bytes], tuple | None] | None:
    """``_wire.decode_score(payload) -> (step, t_ns, sidecar, p, p_max, tau, model, alert) | None``,
    or None when the client decodes in Python."""
    return _wire.decode_score if compiled and _wire is not None else None
