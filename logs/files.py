"""Which files make up a log: rotation names, folders, and recovered copies.

The writer names files ``{prefix}-{UTC YYYYmmddTHHMMSSZ}-{seq:04d}.mcap`` so they sort in time
order; ``actprobe logs recover`` writes ``X.recovered.mcap`` beside a truncated ``X.mcap``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable

RECOVERED_SUFFIX = ".recovered.mcap"
STAMP_FORMAT = "%Y%m%dT%H%M%SZ"  # UTC, so names sort in time order
# A writer's file name, and the copies ``recover`` writes of one by default (``copies``: how many
# ``.recovered`` it carries): what ``log_file_name`` makes, read back.
LOG_FILE_NAME = re.compile(r"(?P<prefix>.+)-(?P<stamp>\d{8}T\d{6}Z)-(?P<seq>\d{4,})(?P<copies>(?:\.recovered)*)\.mcap")


def log_file_name(prefix: str, stamp: str, seq: int) -> str:
    """The name of a writer's ``seq``-th file (from 1), opened at ``stamp`` (``STAMP_FORMAT``)."""
    return f"{prefix}-{stamp}-{seq:04d}.mcap"


def recovered_path(src: str | Path) -> Path:
    """Where ``recover`` writes the finished copy of ``src`` by default: ``X.recovered.mcap``."""
    src = Path(src)
    stem = src.name[: -len(".mcap")] if src.name.endswith(".mcap") else src.name
    return src.with_name(stem + RECOVERED_SUFFIX)


def log_files(paths: Iterable[str | Path], prefer_recovered: bool = False) -> list[Path]:
    """The .mcap files named, with folders searched recursively, in name order per folder
    (rotation names sort by time).

    ``prefer_recovered``: leave out a file whose recovered copy is among the files, so a reader
    of episodes counts nothing twice (``logs ls`` lists both). That holds along a chain too: a
    recovered file recovered again (``X.recovered.recovered.mcap``, what ``logs recover`` writes
    by default for ``X.recovered.mcap``) replaces it, as it replaced ``X.mcap``."""
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():
            files.extend(sorted(path.rglob("*.mcap")))
        elif path.exists():
            files.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    if not prefer_recovered:
        return files
    names = {str(f) for f in files}
    return [f for f in files if str(recovered_path(f)) not in names]
