"""Reading ``.npz`` tables (a model's ``embeddings.npz``, the reference layout's
``task_embeddings.npz``) with what they may cost bounded before anything is read.

An ``.npz`` is a zip of ``.npy`` arrays, and each ``.npy`` header declares its array's shape. A
3.9 MB file of deflated zeros declaring a 4 GB array had ``train`` take 24 GB and the machine's
OOM killer; a 392 KB one declaring a 10 x 10,000,000 table trained a 1 GB model. So each array's
header is read first and its size checked (``MAX_TABLE_BYTES`` for the whole table), object
arrays (pickles) are refused, and only then is the array read.
"""

from __future__ import annotations

import math
import stat
import zipfile
from pathlib import Path
from typing import Iterable

import numpy as np

MAX_TABLE_BYTES = 256 << 20  # 10,000 tasks of 768 float32 are 31 MB
MAX_EMBED_DIM = 8192  # the widest task vector taken (MiniLM's is 384; large text encoders' 4,096)


class TableFileError(ValueError):
    """An ``.npz`` table that is not one, or declares more than it may hold; the message says why."""


def load_npz_arrays(path: str | Path, names: Iterable[str], optional: Iterable[str] = (),
                    max_bytes: int = MAX_TABLE_BYTES) -> dict[str, np.ndarray]:
    """The arrays ``names`` (each required) and ``optional`` (read when present) of the ``.npz``
    at ``path``, after every one's declared size was checked; TableFileError otherwise."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        raise TableFileError(f"cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):  # a FIFO would block the reader for good
        raise TableFileError("not a regular file")
    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
            wanted = [(n, True) for n in names] + [(n, False) for n in optional]
            declared = 0
            for name, required in wanted:
                if f"{name}.npy" not in members:
                    if required:
                        raise TableFileError(f"no array {name!r}")
                    continue
                with archive.open(f"{name}.npy") as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = read_header(f)
                if dtype.hasobject:
                    raise TableFileError(f"array {name!r} holds Python objects (a pickle); refused")
                declared += math.prod(shape) * dtype.itemsize
                if declared > max_bytes:
                    raise TableFileError(f"array {name!r} declares shape {shape} of {dtype}: the table would take "
                                         f"over {max_bytes >> 20} MiB")
                with archive.open(f"{name}.npy") as f:
                    arrays[name] = np.lib.format.read_array(f, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        if isinstance(exc, TableFileError):
            raise
        raise TableFileError(f"not a valid .npz ({exc})") from None
    return arrays


def check_embedding_table(vecs: np.ndarray) -> None:
    """Task vectors a probe can take: 2-D, at most ``MAX_EMBED_DIM`` wide (the network's input
    grows with the width: a 10,000,000-wide table had made a 1 GB model), all finite (one NaN in
    a dataset's table had trained a model with NaN thresholds, which training reported as a
    success and nothing could load)."""
    if vecs.ndim != 2 or not 1 <= vecs.shape[1] <= MAX_EMBED_DIM:
        raise TableFileError(f"embeddings of shape {vecs.shape}: want (tasks, width) with width 1 to {MAX_EMBED_DIM}")
    if not np.all(np.isfinite(vecs)):
        raise TableFileError("embeddings hold NaN or Inf")
