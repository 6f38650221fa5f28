"""Shared fixtures for the sidecar / client / protocol tests.

- ``free_endpoint()``: a tcp/127.0.0.1 endpoint on a free port (loopback only);
- ``tiny_model``: a small probe trained in a few seconds on synthetic random-walk chunk
  episodes (``actprobe.bench.synthetic``), so these tests never need ../shared;
- ``inproc_sidecar``: a Sidecar with its serving loop in a thread, over real Zenoh on loopback;
- ``start_sidecar_process``: ``actprobe serve`` in a subprocess (for two-process tests), started
  by the one sidecar launcher (``actprobe.sidecar.launcher``): ready when its status answers;
- ``hiding_env(folder, "torch,...")``: the environment of a subprocess in which those top-level
  modules cannot be imported, as if they were not installed.
"""

from __future__ import annotations

import os
import textwrap
import time
from pathlib import Path

import pytest

from actprobe.sidecar.launcher import SidecarProcess, free_endpoint  # noqa: F401 - tests import it from here

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    from actprobe.bench.synthetic import train_tiny_model

    folder = tmp_path_factory.mktemp("model") / "tiny"
    train_tiny_model(folder)
    return folder


@pytest.fixture
def inproc_sidecar(tiny_model, tmp_path):
    """A running in-process sidecar; yields (sidecar, endpoint)."""
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.server import Sidecar

    made = []

    def make(**overrides):
        endpoint = overrides.pop("endpoint", None) or free_endpoint()
        cfg = ServeConfig(**{"model": str(tiny_model), "listen": [endpoint], **overrides})
        sc = Sidecar(cfg).start()
        thread = sc.run_in_thread()
        made.append((sc, thread))
        return sc, endpoint

    yield make
    for sc, thread in made:
        sc.stop()
        thread.join(5)
        sc.close()


@pytest.fixture
def start_sidecar_process(tiny_model):
    """Start ``actprobe serve`` in a subprocess; returns (SidecarProcess, endpoint) once its status
    answers (``pid``, ``wait``, ``send_signal``, ``kill``, ``stop``, ``stderr_text``). Killed at
    teardown."""
    started: list[SidecarProcess] = []

    def start(endpoint: str | None = None, *extra: str, model: Path | None = None) -> tuple[SidecarProcess, str]:
        sc = SidecarProcess(model or tiny_model, endpoint=endpoint, extra=extra, cwd=ROOT)
        started.append(sc)
        sc.start()
        return sc, sc.endpoint

    yield start
    for sc in started:
        sc.kill()
        sc.cleanup()


@pytest.fixture(scope="session")
def model(tiny_model):
    """(path, probe, embedder) of the tiny model, loaded once: what an ``Engine`` is built from."""
    from actprobe.models.artifact import load_probe

    probe, embedder = load_probe(str(tiny_model))
    return str(tiny_model), probe, embedder


def make_engine(model, embedder=None, wake=None, **overrides):
    """A transport-free ``Engine`` serving the tiny model (``ServeConfig`` fields as overrides)."""
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.engine import Engine

    path, probe, table = model
    return Engine(ServeConfig(model=path, listen=[], **overrides), probe, embedder or table, "test-engine", wake=wake)


def wait_until(pred, timeout: float = 10.0, interval: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval)
    return pred()


HIDER = textwrap.dedent('''
    import os, sys
    HIDDEN = frozenset(filter(None, os.environ["ACTPROBE_TEST_HIDE"].split(",")))

    class _Blind:
        """A finder that does not see the hidden top-level modules: as if they were not installed."""
        def __init__(self, inner):
            self._inner = inner
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in HIDDEN:
                return None
            find = getattr(self._inner, "find_spec", None)
            return find(name, path, target) if find else None
        def __getattr__(self, attr):
            return getattr(self._inner, attr)

    sys.meta_path[:] = [_Blind(f) for f in sys.meta_path]
''')


def hiding_env(folder: Path, hidden: str) -> dict:
    """``os.environ`` plus a ``sitecustomize`` in ``folder`` that hides the comma-separated
    top-level modules ``hidden`` from every import of a subprocess started with it."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(HIDER)
    return {**os.environ, "ACTPROBE_TEST_HIDE": hidden,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(folder), os.environ.get("PYTHONPATH")]))}


def chunk_offsets(data: bytes) -> list[int]:
    """Where the top-level chunk records of an MCAP file start (opcode 0x06; magic, then
    records of opcode, u64 length, body)."""
    at, found = 8, []
    while at + 9 <= len(data):
        opcode, length = data[at], int.from_bytes(data[at + 1:at + 9], "little")
        if opcode == 0x06:
            found.append(at)
        at += 9 + length
    return found
