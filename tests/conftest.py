"""Shared fixtures for the sidecar / client / protocol tests.

- ``free_endpoint()``: a tcp/127.0.0.1 endpoint on a free port (loopback only);
- ``tiny_model``: a small probe trained in a few seconds on synthetic random-walk chunk
  episodes (``actprobe.bench.synthetic``), so these tests never need ../shared;
- ``inproc_sidecar``: a Sidecar with its serving loop in a thread, over real Zenoh on loopback;
- ``start_sidecar_process``: ``actprobe serve`` in a subprocess (for two-process tests).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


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
        cfg = ServeConfig(model=str(tiny_model), listen=[endpoint], **overrides)
        sc = Sidecar(cfg).start()
        thread = sc.run_in_thread()
        made.append((sc, thread))
        return sc, endpoint

    yield make
    for sc, thread in made:
        sc.stop()
        thread.join(5)
        sc.close()


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def start_sidecar_process(tiny_model):
    """Start ``actprobe serve`` in a subprocess; returns (Popen, endpoint). Killed at teardown."""
    procs = []

    def start(endpoint: str | None = None, *extra: str, model: Path | None = None, wait: bool = True):
        endpoint = endpoint or free_endpoint()
        cmd = [sys.executable, "-m", "actprobe.cli", "serve", "--model", str(model or tiny_model),
               "--listen", endpoint, *extra]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
        procs.append(proc)
        if wait:
            line = proc.stdout.readline()
            if "actprobe sidecar" not in line:
                proc.kill()
                raise RuntimeError(f"sidecar did not start: {line!r} {proc.stderr.read()}")
        return proc, endpoint

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(5)
        for f in (p.stdout, p.stderr):
            if f:
                f.close()


def wait_until(pred, timeout: float = 10.0, interval: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval)
    return pred()
