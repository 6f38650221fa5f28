"""What a newcomer reads when a Zenoh session cannot be opened: one line that names the file or
the endpoint, without the Rust source locations Zenoh appends (``at /root/.cargo/...rs:61.``)."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest
import zenoh

from actprobe.cli import main
from actprobe.clients import ProbeClient, ProbeConnectError
from actprobe.clients.session import ZenohConfigError
from actprobe.sidecar.launcher import free_endpoint

from conftest import ROOT


@pytest.fixture
def busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_a_client_given_a_missing_zenoh_file_names_it(tmp_path):
    missing = tmp_path / "fleet.json5"
    with pytest.raises(ZenohConfigError, match=f"zenoh config {missing}: no such file"):
        ProbeClient(zenoh_config_file=str(missing))


def test_a_client_session_with_no_router_says_so_without_rust_locations():
    nobody = free_endpoint()
    with pytest.raises(ProbeConnectError) as raised:
        ProbeClient(connect=nobody, mode="client")
    message = str(raised.value)
    assert nobody in message and "is the router running there" in message and ".rs:" not in message, message
    assert isinstance(raised.value, zenoh.ZError)  # what callers caught before


def test_serve_given_a_missing_zenoh_file_names_it_in_one_line(tiny_model, tmp_path, capsys):
    missing = tmp_path / "fleet.json5"
    assert main(["serve", "--model", str(tiny_model), "--listen", free_endpoint(), "--zenoh-config", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"actprobe serve: cannot open the Zenoh session: zenoh config {missing}: no such file", err


def test_serve_on_a_port_in_use_names_the_endpoint_without_rust_locations(tiny_model, busy_port, capsys):
    endpoint = f"tcp/127.0.0.1:{busy_port}"
    assert main(["serve", "--model", str(tiny_model), "--listen", endpoint]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"listen ['{endpoint}']" in err and "Address already in use" in err, err
    assert ".rs:" not in err and "/root/.cargo" not in err, err


def test_serve_that_cannot_open_its_session_leaves_no_log_file(tiny_model, busy_port, tmp_path, capsys):
    """Under systemd's Restart=always a sidecar that cannot start is started each second: each
    attempt had left an empty MCAP file in the log folder."""
    logs = tmp_path / "logs"
    assert main(["serve", "--model", str(tiny_model), "--listen", f"tcp/127.0.0.1:{busy_port}",
                 "--log-dir", str(logs)]) == 2
    assert "Address already in use" in capsys.readouterr().err
    assert list(logs.iterdir()) == []


def test_serve_whose_http_port_is_busy_leaves_no_log_file(tiny_model, busy_port, tmp_path, capsys):
    logs = tmp_path / "logs"
    assert main(["serve", "--model", str(tiny_model), "--listen", free_endpoint(), "--http", f"127.0.0.1:{busy_port}",
                 "--log-dir", str(logs)]) == 2
    assert "cannot serve HTTP" in capsys.readouterr().err
    assert list(logs.iterdir()) == []


def test_the_router_given_a_missing_zenoh_file_exits_2_in_one_line(tmp_path):
    missing = tmp_path / "router.json5"
    run = subprocess.run([sys.executable, "-m", "actprobe.sidecar.router", "--listen", free_endpoint(),
                          "--zenoh-config", str(missing)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert run.stderr.strip() == f"zenoh router: cannot open the session: zenoh config {missing}: no such file", run.stderr
