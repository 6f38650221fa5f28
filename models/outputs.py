"""Where the offline commands write (``train``, ``calibrate``, ``eval``, ``score``): checked
before any work, so a wrong ``--out`` is one line at once rather than a traceback after an hour
of training, and written whole or not at all, so a failed run leaves what was there before."""

from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterator


class OutputError(ValueError):
    """An output path that cannot be written as asked, with the reason."""


def check_output_folder(path: str | Path) -> None:
    """``path`` can be made a folder: it is one, or it and its missing parents can be made."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{path}: {parent} is not a folder")
            break


def check_output_file(path: str | Path, data: str | Path | None = None) -> None:
    """``path`` can be written as a file, and is none of the files of ``data`` (a file, or a
    folder of logs or of the reference layout) that the command reads: ``score LOG.mcap --out
    LOG.mcap`` had replaced the log by its scores."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give a file name")
    if not path.parent.is_dir():
        raise OutputError(f"{path}: no folder {path.parent}")
    if data is None or not path.exists():
        return
    data = Path(data)
    if data.is_file():
        read = [data]
    else:
        read = list(data.rglob("*.mcap")) + list(data.glob("metrics_logs/*")) + list(data.glob("task_*"))
    if any(p.exists() and os.path.samefile(p, path) for p in read):
        raise OutputError(f"{path}: is one of the files it reads ({data}); write the output elsewhere")


@contextmanager
def replaced_on_success(path: str | Path, newline: str = "") -> Iterator[IO[str]]:
    """A text file that takes ``path``'s place only once the block ends without an error; on an
    error (a task the model cannot embed, halfway through) ``path`` is left as it was. A path
    that exists and is not a regular file (``/dev/null``, a FIFO, ``/dev/stdout``) is written
    through: replacing it put a regular file in its place, and ``score --out /dev/null`` run as
    root replaced the machine's /dev/null (later ``apt-get`` runs failed on it)."""
    path = Path(path)
    if path.exists() and not path.is_file():
        with open(path, "w", newline=newline) as f:
            yield f
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # what open() would have made (mkstemp makes it 0600)
    f = os.fdopen(fd, "w", newline=newline)
    try:
        yield f
        f.close()
        os.replace(tmp, path)
    except BaseException:
        f.close()
        os.unlink(tmp)
        raise


def write_json(value: Any, path: str | Path) -> Path:
    """``value`` as indented JSON at ``path``, its missing folders made (the benchmarks' ``--json``
    files)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=1) + "\n")
    return path


def finite_or_null(value: Any) -> Any:
    """``value`` (dicts, lists and tuples walked) with every NaN or infinite float as None: JSON
    has no NaN, and ``json.dumps`` writes a bare ``NaN`` no JSON reader takes (``eval.json``,
    the fleet page's API)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    return value

