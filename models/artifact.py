"""Model artifact folders (DESIGN §8): ``model.json`` + ``weights.safetensors`` (+ ``embeddings.npz``
for a table embedder). Safetensors holds raw tensors only, so loading a model can never run
code; anything tampered, truncated or foreign is refused with an ``ArtifactError``: the weights
against the sha256 model.json records of them (``weights_sha256``; older artifacts have none),
every field of model.json for its type and range (``read_artifact``, ``NetConfig``,
``Normalizer.from_dict``, ``load_embedder``), so a damaged file never serves NaN or mirrored
scores, or a tau that never alerts.

One reader, ``read_artifact`` (numpy: ``safetensors.numpy``, no torch), checks a folder; the two
probes are built from what it returns: ``load_probe`` the torch ``Probe`` (training, offline
scoring), ``load_serving_probe`` the numpy ``ServingProbe`` that the sidecar serves.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..clients.protocol import short
from .config import NetConfig, check_default_timeout, is_int, is_number
from .embedders import Embedder, EmbeddingError, TableEmbedder, load_embedder
from .fast_step import FastStep, parameter_shapes, shapes_mismatch
from .features import FeatureConfig, Normalizer
from .serving_probe import ServingProbe

if TYPE_CHECKING:
    from .probe import Probe

FORMAT = "actprobe-model"
FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
TABLE = "embeddings.npz"
DIGEST = "weights_sha256"  # model.json's record of the weights file; artifacts saved before it load without
KNOWN_FIELDS = {"format", "format_version", "name", "version", "architecture", "members", "features",
                "default_timeout", "normalization", "embedder", "tau", "tau_per_task", DIGEST}


class ArtifactError(ValueError):
    """A model folder that cannot be loaded, with the reason."""


def file_sha256(path: Path) -> str:
    """sha256 of a file, read in 1 MiB blocks (a 2 GB file costs 1 MiB of memory, not 2 GB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_probe(probe: "Probe", folder: str | Path, embedder: Embedder | None = None) -> Path:
    """Write the model folder ``folder`` as a whole or not at all: the files are written to a
    new folder beside it, which then takes its place (``_replace_folder``). Written in place, a
    ``train`` or ``calibrate`` killed between the weights and model.json left the old model
    unloadable (its weights no longer those model.json records), and a symlinked file in the
    folder was written through to wherever it pointed. Other files of an existing folder are
    carried over."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ArtifactError(f"{folder}: exists and is not a folder")
    try:  # the loader's rules: a NaN tau (NaN validation scores) had been saved, and nothing loaded it
        _taus(probe.tau, "tau")
        _tau_per_task(probe.tau_per_task)
    except ValueError as exc:
        raise ArtifactError(f"{folder}: not saved: {exc}") from None
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.saving-", dir=folder.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # what mkdir would have made (mkdtemp makes it 0700)
    try:
        if folder.is_dir():
            _carry_over(folder, staging)
        _write_probe(probe, staging, embedder)
        _replace_folder(staging, folder)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # left only if something failed
    return folder


_OWN_FILES = ("model.json", WEIGHTS, TABLE)


def _carry_over(old: Path, new: Path) -> None:
    """What an existing model folder holds beside the model's own files (an operator's notes,
    plots), linked (else copied) into the folder that replaces it."""
    for entry in old.iterdir():
        if entry.name in _OWN_FILES:
            continue
        target = new / entry.name
        if entry.is_symlink():
            os.symlink(os.readlink(entry), target)
        elif entry.is_dir():
            shutil.copytree(entry, target, symlinks=True)
        elif entry.is_file():
            try:
                os.link(entry, target)
            except OSError:
                shutil.copy2(entry, target)


_RENAME_EXCHANGE = 2  # linux/fs.h


def _replace_folder(new: Path, folder: Path) -> None:
    """Put the folder ``new`` in ``folder``'s place. Where the OS can swap two names in one step
    (Linux ``renameat2(RENAME_EXCHANGE)``), a reader sees the old model or the new one, never
    neither; elsewhere the old folder is moved aside first, and a crash between the two renames
    leaves it beside, as ``.NAME.old-*``."""
    if not folder.exists():
        os.rename(new, folder)
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is not None:
        at_fdcwd = -100
        if renameat2(at_fdcwd, os.fsencode(new), at_fdcwd, os.fsencode(folder), _RENAME_EXCHANGE) == 0:
            shutil.rmtree(new, ignore_errors=True)  # now the old folder
            return
    aside = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old-", dir=folder.parent))
    os.rmdir(aside)
    os.rename(folder, aside)
    os.rename(new, folder)
    shutil.rmtree(aside, ignore_errors=True)


def _write_probe(probe: "Probe", folder: Path, embedder: Embedder | None) -> None:
    from safetensors.torch import save_file

    tensors = {
        f"member{m}.{name}": t.detach().contiguous().clone()
        for m, net in enumerate(probe.nets)
        for name, t in net.state_dict().items()
    }
    save_file(tensors, str(folder / WEIGHTS))
    digest = file_sha256(folder / WEIGHTS)
    if probe.embedder.get("kind") == "table":
        if not isinstance(embedder, TableEmbedder):
            raise ArtifactError("a model with a table embedder must be saved with its TableEmbedder")
        embedder.save(folder / TABLE)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": probe.name,
        "version": probe.version,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "architecture": probe.net_config.to_dict(),
        "members": len(probe.nets),
        "features": {"acm": probe.features.acm, "time_input": probe.features.time_input},
        "default_timeout": probe.default_timeout,
        "normalization": probe.normalizer.to_dict(),
        "embedder": probe.embedder,
        "tau": probe.tau,
        "tau_per_task": probe.tau_per_task,
        DIGEST: digest,
        **{k: v for k, v in probe.info.items() if k != DIGEST},
    }
    (folder / "model.json").write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n")


@dataclass
class Artifact:
    """A model folder as read and checked, without torch: what both probes are built from."""

    net_config: NetConfig
    members: list[dict[str, np.ndarray]]  # each member's state_dict, float32 numpy (parameter_shapes)
    fields: dict  # the probe's other fields: normalizer, features, embedder (spec), taus, name, ...
    embedder: Embedder


def read_artifact(folder: str | Path) -> Artifact:
    """Read and check ``folder`` (model.json, the weights through ``safetensors.numpy``, the
    embedder); ArtifactError with the reason if anything is bad. Imports no torch (unless the
    embedder itself needs it: a ``sentence-transformers`` folder)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    folder = Path(folder)
    meta_path = folder / "model.json"
    if not folder.exists():
        raise ArtifactError(f"{folder}: model artifact not found")
    if not meta_path.is_file():
        raise ArtifactError(f"{folder}: not a model folder (no model.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: also an int of 4,300+ digits
        raise ArtifactError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ArtifactError(f"{meta_path}: not an ActProbe model (format is not {FORMAT!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"{meta_path}: unsupported format_version {meta.get('format_version')!r}")
    try:
        net_config = NetConfig.from_dict(meta["architecture"])
        parameter_shapes(net_config)  # an architecture the network cannot take is a malformed field
        features = FeatureConfig(**meta["features"])
        normalizer = Normalizer.from_dict(meta["normalization"])
        members = meta["members"]
        if not is_int(members) or members < 1:
            raise ValueError(f"members must be a positive integer, got {members!r}")
        tau = _taus(meta["tau"], "tau")
        tau_per_task = _tau_per_task(meta.get("tau_per_task", {}))
        default_timeout = meta.get("default_timeout")
        check_default_timeout(default_timeout)
        digest = meta.get(DIGEST)
        if digest is not None and not isinstance(digest, str):
            raise ValueError(f"{DIGEST} must be a hex string, got {digest!r}")
        embedder_spec = meta["embedder"]
        if not isinstance(embedder_spec, dict):
            raise ValueError(f"embedder must be an object, got {embedder_spec!r}")
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactError(f"{meta_path}: missing or malformed field ({exc})") from None

    weights_path = folder / WEIGHTS
    if not weights_path.is_file():
        raise ArtifactError(f"{folder}: missing {WEIGHTS}")
    _check_weights_header(weights_path, net_config, members)  # before anything is loaded
    # safetensors cannot tell a flipped bit in a weight from a trained value: the digest can
    if digest is not None and file_sha256(weights_path) != digest.lower():
        raise ArtifactError(f"{weights_path}: the file is not the one this model.json was saved with "
                            f"(its sha256 differs from {DIGEST}): damaged or replaced")
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ArtifactError(f"{weights_path}: not a valid safetensors file ({exc})") from None

    params = []  # names, shapes and dtypes are those _check_weights_header accepted
    for m in range(members):
        prefix = f"member{m}."
        state = {k[len(prefix) :]: v.astype(np.float32, copy=False) for k, v in tensors.items() if k.startswith(prefix)}
        if not all(np.all(np.isfinite(v)) for v in state.values()):
            raise ArtifactError(f"{weights_path}: weights contain NaN or Inf")
        params.append(state)
    try:
        embedder = load_embedder(embedder_spec, folder)
    except EmbeddingError as exc:
        raise ArtifactError(f"{folder}: {exc}") from None
    if embedder.dim != net_config.embed_dim:
        raise ArtifactError(f"{folder}: embedder is {embedder.dim}-d but the network expects {net_config.embed_dim}-d")

    fields = dict(
        digest=artifact_digest(folder, digest),
        normalizer=normalizer,
        features=features,
        embedder=embedder_spec,
        tau=tau,
        tau_per_task=tau_per_task,
        default_timeout=default_timeout,
        name=str(meta.get("name", "actprobe")),
        version=str(meta.get("version", "0")),
        info={k: v for k, v in meta.items() if k not in KNOWN_FIELDS},
    )
    return Artifact(net_config, params, fields, embedder)


MAX_WEIGHTS_HEADER_BYTES = 1 << 20  # the default model's is 5 kB
_FLOAT_DTYPES = {"F16", "BF16", "F32", "F64"}


def _check_weights_header(path: Path, net_config: NetConfig, members: int) -> None:
    """The safetensors header of ``path`` holds exactly the tensors of ``members`` networks of
    ``net_config`` (``shapes_mismatch``, the one check), each of a float dtype; ArtifactError
    otherwise. Checked before the file is read: a valid header declaring one 2 GB tensor had
    taken 4.4 GB before the shapes were compared."""
    try:
        with open(path, "rb") as f:
            size = int.from_bytes(f.read(8), "little")
            if not 2 <= size <= MAX_WEIGHTS_HEADER_BYTES or size > path.stat().st_size - 8:
                raise ArtifactError(f"{path}: not a safetensors file of a probe (a header of {size} bytes)")
            header = json.loads(f.read(size))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        if isinstance(exc, ArtifactError):
            raise
        raise ArtifactError(f"{path}: not a valid safetensors file ({exc})") from None
    if not isinstance(header, dict):
        raise ArtifactError(f"{path}: not a valid safetensors file (its header is not an object)")
    tensors = {name: entry for name, entry in header.items() if name != "__metadata__"}
    for name, entry in tensors.items():
        dtype, shape = (entry.get("dtype"), entry.get("shape")) if isinstance(entry, dict) else (None, None)
        if dtype not in _FLOAT_DTYPES or not isinstance(shape, list) or len(shape) > 8 \
                or not all(type(d) is int for d in shape):
            raise ArtifactError(f"{path}: weights are not floating point tensors ({short(name)}: {short(entry, 200)})")
    for m in range(members):
        prefix = f"member{m}."
        wrong = shapes_mismatch({k[len(prefix):]: tuple(e["shape"]) for k, e in tensors.items() if k.startswith(prefix)},
                                net_config)
        if wrong is not None:
            raise ArtifactError(f"{path}: weights do not match the architecture (member {m}: {wrong})")
    extra = [k for k in tensors if not any(k.startswith(f"member{m}.") for m in range(members))]
    if extra:
        raise ArtifactError(f"{path}: unexpected tensors {[short(k) for k in extra[:3]]}")


def artifact_digest(folder: str | Path, weights_sha256: str | None = None) -> str:
    """sha256 of what a model folder serves: model.json (weights digest, taus, normalisation,
    embedder spec), the weights (``weights_sha256``, the model.json record that loading has
    checked, when given: the file is not read again) and the table embedder's file when there
    is one. Replicas on one prefix compare it (``sidecar/peer_settings.py``): a moved episode's
    scores are identical only when both serve the same files. An embedder outside the folder
    (MiniLM from its wheel, a sentence-transformers folder) is known by its spec only."""
    folder = Path(folder)
    h = hashlib.sha256()
    for name in ("model.json", WEIGHTS, TABLE):
        path = folder / name
        if name == WEIGHTS and weights_sha256 is not None:
            h.update(f"{name}\0sha256:{weights_sha256.lower()}\0".encode())
        elif path.is_file():
            data = path.read_bytes()
            if name == "model.json":  # its content, not its layout: a file re-indented is the same model
                data = json.dumps(json.loads(data), sort_keys=True, separators=(",", ":")).encode()
            h.update(f"{name}\0{len(data)}\0".encode())
            h.update(data)
    return h.hexdigest()


def load_probe(folder: str | Path) -> tuple["Probe", Embedder]:
    """The probe in ``folder`` (torch: training, offline scoring) and its embedder; ArtifactError
    with the reason if it is bad."""
    import torch

    from .network import ProbeNet
    from .probe import Probe

    art = read_artifact(folder)
    nets = []
    for state in art.members:
        net = ProbeNet(art.net_config)
        net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()}, strict=True)
        nets.append(net)
    return Probe(nets=nets, **art.fields), art.embedder


def load_serving_probe(folder: str | Path) -> tuple[ServingProbe, Embedder]:
    """The probe in ``folder`` as the sidecar serves it (numpy only, ``models/serving_probe.py``)
    and its embedder; ArtifactError with the reason if it is bad."""
    art = read_artifact(folder)
    return ServingProbe(FastStep(art.members, art.net_config), **art.fields), art.embedder


def _tau_per_task(block: object) -> dict[str, dict[str, float]]:
    """``tau_per_task`` of model.json ({task text: {alpha key: tau}}; absent in artifacts made
    before k-shot calibration, which load with none), each table checked as ``_taus``; else ValueError."""
    if not isinstance(block, dict) or not all(isinstance(v, dict) for v in block.values()):
        raise ValueError("tau_per_task must map task texts to {alpha: tau} objects")
    return {str(task): _taus(taus, f"tau_per_task[{task!r}]") for task, taus in block.items()}


def _taus(block: object, name: str) -> dict[str, float]:
    """An {alpha key: tau} table of model.json, checked (ValueError): each key an alpha in (0, 1),
    each tau a finite number. A calibrated tau is one success's max score, in [0, 1]; an operator
    may set one above 1 (never alert) or at 0 (always), but a NaN would silently never alert."""
    if not isinstance(block, dict):
        raise ValueError(f"{name} must map alpha values to taus, got {block!r}")
    out = {}
    for key, tau in block.items():
        try:
            alpha = float(key)
        except ValueError:
            alpha = math.nan
        if not 0.0 < alpha < 1.0:
            raise ValueError(f"{name}: key {key!r} is not an alpha in (0, 1)")
        if not is_number(tau):
            raise ValueError(f"{name}[{key!r}] must be a finite number, got {tau!r}")
        out[str(key)] = float(tau)
    return out
