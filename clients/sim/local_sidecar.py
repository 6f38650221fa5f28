"""The sidecar a sim command starts for itself when it is not given ``--connect``.

``sim run`` and ``sim early-stop-eval`` serve a model (``--model``, else the pretrained default
that ``actprobe serve`` loads) from an ``actprobe serve`` subprocess started through the one
launcher, ``actprobe.sidecar.launcher.SidecarProcess``: on a free loopback port, ready when its
status answers. Its MCAP log goes to the run's log folder; its stderr and stdout are kept beside
that folder (``sidecar.stderr.log``, ``sidecar.stdout.log``), and its start-up line (id, model, tau,
endpoint) is what the command prints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ...clients.protocol import DEFAULT_PREFIX
from ...sidecar.config import DEFAULT_MODEL
from ...sidecar.launcher import SidecarProcess, SidecarStartError

__all__ = ["LocalSidecar", "SidecarStartError", "resolve_model", "start_local_sidecar"]


def resolve_model(model: str | os.PathLike | None) -> str:
    """The model folder to serve: ``model``, else the pretrained default; FileNotFoundError (with
    what to do) when it holds no artifact, before any process is started."""
    path = Path(model) if model else Path(DEFAULT_MODEL)
    if not (path / "model.json").exists():
        hint = "" if model else " (the pretrained default is not installed; pass --model FOLDER)"
        raise FileNotFoundError(f"no model artifact at {path}{hint}")
    return str(path)


@dataclass
class LocalSidecar:
    """A started sidecar subprocess and the line it printed when it started."""

    process: SidecarProcess
    banner: str

    @property
    def endpoint(self) -> str:
        return self.process.endpoint

    @property
    def model(self) -> str:
        return str(self.process.model)

    def stop(self) -> int | None:
        """SIGTERM, so that the MCAP log is finalised (SIGKILL after the launcher's grace)."""
        return self.process.stop()


def start_local_sidecar(model: str | os.PathLike | None, log_dir: str | os.PathLike, alpha: float | None,
                        say: str | None = None, prefix: str = DEFAULT_PREFIX) -> LocalSidecar:
    """Start ``actprobe serve`` with ``model`` (None = the pretrained default) logging to
    ``log_dir``, on the robots' key prefix; returns once it serves. Raises FileNotFoundError if
    there is no such model and SidecarStartError (a RuntimeError) if it does not start."""
    resolved = resolve_model(model)
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if say:
        print(f"{say} (model {resolved}) ...", flush=True)
    stdout_path = log_dir.parent / "sidecar.stdout.log"
    # exit_with_parent: a command killed outright (SIGKILL, a test's timeout) had left its sidecar serving
    process = SidecarProcess(resolved, log_dir=log_dir, alpha=alpha, prefix=prefix, stdout=stdout_path,
                             stderr_path=log_dir.parent / "sidecar.stderr.log", exit_with_parent=True).start()
    # The start-up line is printed before the serving loop answers the status the launcher waits for.
    lines = stdout_path.read_text().splitlines()
    return LocalSidecar(process, next((ln.strip() for ln in lines if "actprobe sidecar" in ln), ""))
