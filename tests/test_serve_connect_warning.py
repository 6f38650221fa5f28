"""``actprobe serve --connect`` says when nothing answers there: a mistyped router address was
silent, and the start line said "connected to" while Zenoh retried in the background."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import zenoh

from actprobe.clients.session import zenoh_config
from actprobe.sidecar.cli import UNCONNECTED_WARNING_S
from actprobe.sidecar.launcher import free_endpoint

from conftest import ROOT


def _serve_until(tiny_model, connect: str, done, timeout: float = 60.0) -> tuple[str, str]:
    """Run ``serve --connect connect`` until ``done(out, err, seconds since its start line)``."""
    proc = subprocess.Popen([sys.executable, "-m", "actprobe.cli", "serve", "--model", str(tiny_model), "--listen",
                             free_endpoint(), "--connect", connect], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: dict[str, list[str]] = {"out": [], "err": []}
    readers = [threading.Thread(target=lambda f=f, k=k: lines[k].extend(f), daemon=True)
               for k, f in (("out", proc.stdout), ("err", proc.stderr))]
    for r in readers:
        r.start()
    started, end = None, time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            out, err = "".join(lines["out"]), "".join(lines["err"])
            if started is None and "connecting to" in out:
                started = time.monotonic()
            if started is not None and done(out, err, time.monotonic() - started):
                break
            time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(20)
        for r in readers:
            r.join(5)
    return "".join(lines["out"]), "".join(lines["err"])


def test_serve_warns_when_no_router_answers_at_its_connect_endpoint(tiny_model):
    nobody = free_endpoint()
    out, err = _serve_until(tiny_model, nobody, lambda out, err, t: "warning" in err or t > UNCONNECTED_WARNING_S + 10)
    assert f"connecting to {nobody}" in out and "connected to" not in out
    assert f"warning: no peer or router reached at {nobody} after" in err, err


def test_serve_does_not_warn_once_linked_to_its_router(tiny_model):
    endpoint = free_endpoint()
    router = zenoh.open(zenoh_config("router", [endpoint], (), False, None))
    try:
        out, err = _serve_until(tiny_model, endpoint, lambda out, err, t: t > UNCONNECTED_WARNING_S + 2)
    finally:
        router.close()
    assert f"connecting to {endpoint}" in out
    assert "no peer or router reached" not in err, err
