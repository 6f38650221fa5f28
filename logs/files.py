"""Which files make up a log: rotation names, folders, and recovered copies.

The writer names files ``{prefix}-{UTC YYYYmmddTHHMMSSZ}-{seq:04d}.mcap`` so they sort in time
order; ``actprobe logs recover`` writes ``X.recovered.mcap`` beside a truncated ``X.mcap``.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import BinaryIO, Iterable

try:
    import fcntl
except ImportError:  # not POSIX: files are not locked, and none is seen as being written
    fcntl = None

# A log file's rotation and flush defaults (``McapLog``'s and ``ServeConfig``'s log_max_bytes,
# log_max_seconds, log_flush_seconds): a file is closed at 256 MiB or after an hour, and what a
# SIGKILL can lose is the last half second of records.
DEFAULT_MAX_BYTES = 256 * 2**20
DEFAULT_MAX_SECONDS = 3600.0
DEFAULT_FLUSH_SECONDS = 0.5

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
    """The .mcap files named, with folders searched recursively for regular files, in name order
    per folder (rotation names sort by time); FileNotFoundError for a path that is missing or
    is no regular file.

    ``prefer_recovered``: leave out a file whose recovered copy is among the files, so a reader
    of episodes counts nothing twice (``logs ls`` lists both). That holds along a chain too: a
    recovered file recovered again (``X.recovered.recovered.mcap``, what ``logs recover`` writes
    by default for ``X.recovered.mcap``) replaces it, as it replaced ``X.mcap``."""
    files: list[Path] = []
    for path in map(Path, paths):
        if path.is_dir():  # only regular files: a folder, a FIFO (which blocks its reader for good)
            # or a dangling link named *.mcap is no log, and was a traceback in `logs ls` and `score`
            files.extend(p for p in sorted(path.rglob("*.mcap")) if p.is_file())
        elif path.is_file():
            files.append(path)
        elif path.exists():
            raise FileNotFoundError(f"{path}: not a regular file (a FIFO or a device is no log)")
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    if not prefer_recovered:
        return files
    names = {str(f) for f in files}
    return [f for f in files if str(recovered_path(f)) not in names]


# A log holds robots' task texts, actions and meta: readable by its owner and group (the service's
# log readers), not by every user of the machine (the umask can take more away).
LOG_FILE_MODE = 0o640


def create_log_file(path: str | Path) -> BinaryIO:
    """Create ``path`` for writing (FileExistsError if it exists) with ``LOG_FILE_MODE``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), LOG_FILE_MODE)
    return os.fdopen(fd, "wb")


def hold_while_writing(file: BinaryIO) -> bool:
    """Lock ``file`` (just created by the writer) for as long as it is open: ``being_written``
    then tells a file a live sidecar is writing from one a killed sidecar left. The lock is the
    process's own (``flock``): closing the file or the process's death, SIGKILL included,
    releases it. It waits for a ``being_written`` probe's shared lock (held for microseconds).
    False where the filesystem has no locks (the file is written unlocked then)."""
    if fcntl is None:
        return False
    try:
        fcntl.flock(file.fileno(), fcntl.LOCK_EX)
    except OSError:  # ENOLCK, EOPNOTSUPP (some network filesystems): no lock, but the log goes on
        return False
    return True


def being_written(path: str | Path) -> bool:
    """Whether a live writer holds ``path`` (``hold_while_writing``). Recovering such a file
    would close its open episodes as aborted and, read in its place, hide what the writer adds
    after (``log_files(prefer_recovered=True)``)."""
    if fcntl is None:
        return False
    try:
        with open(path, "rb") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
    except OSError:
        return False
    return False


def prune_log_folder(folder: str | Path, keep_bytes: int, spare: Iterable[str | Path] = ()) -> list[Path]:
    """Delete the oldest log files directly in ``folder`` (writer-named ``.mcap`` files and their
    recovered copies, by modification time) until the rest take at most ``keep_bytes``; the
    files in ``spare`` (the writer's current one) and any file a live writer holds
    (``being_written``: another replica's, in a shared folder) are never deleted, and count.
    Returns the files deleted. Other files, and subfolders, are left alone: the folder may hold
    an operator's own. A file that vanishes or cannot be deleted meanwhile is passed over."""
    spared = {Path(p).resolve() for p in spare}
    entries = []
    for path in Path(folder).glob("*.mcap"):
        try:
            st = path.stat()
        except OSError:
            continue
        if stat.S_ISREG(st.st_mode) and LOG_FILE_NAME.fullmatch(path.name):
            entries.append((st.st_mtime_ns, path.name, path, st.st_size))
    total = sum(e[3] for e in entries)
    deleted: list[Path] = []
    for _mtime, _name, path, size in sorted(entries):
        if total <= keep_bytes:
            break
        if path.resolve() in spared or being_written(path):
            continue
        try:
            path.unlink()
        except OSError:
            continue
        total -= size
        deleted.append(path)
    return deleted

