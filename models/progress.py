"""The one progress bar of long work (train, score, sim collect, bench paper, speed benchmarks).

A tqdm bar on stderr when stderr is a terminal, nothing otherwise or with ``quiet`` (the
commands' ``--quiet``): logs and pipes stay clean, and a person at a terminal sees progress.
"""

from __future__ import annotations

import sys
from typing import Any, Iterable, TextIO


def progress_bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "", unit: str = "it",
                 quiet: bool = False, leave: bool = False, stream: TextIO | None = None) -> Any:
    """A ``tqdm`` bar (``update``, ``set_postfix``, ``close``, iteration), disabled when
    ``quiet`` or when ``stream`` (stderr) is not a terminal."""
    from tqdm import tqdm

    stream = sys.stderr if stream is None else stream
    shown = not quiet and bool(getattr(stream, "isatty", lambda: False)())
    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave, file=stream, disable=not shown,
                dynamic_ncols=True)
