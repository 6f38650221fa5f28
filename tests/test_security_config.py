"""A Zenoh config file is honoured as written by every command that opens a session, and a flag
overrides only what it names (DESIGN §11): mode, listen, connect, multicast scouting and TLS.
Real sessions on loopback; the TLS test uses certificates made here by the fleet generator."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import zenoh

from actprobe.bench.synthetic import TASKS, random_walk_episode
from actprobe.clients import ProbeClient
from actprobe.clients.protocol import DEFAULT_ENDPOINT
from actprobe.clients.session import endpoints, zenoh_config

from conftest import free_endpoint

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


@pytest.fixture
def serve(tiny_model):
    """An in-process sidecar from ServeConfig settings as given (no listen endpoint imposed)."""
    from actprobe.sidecar.config import ServeConfig
    from actprobe.sidecar.server import Sidecar

    made = []

    def start(**settings):
        sc = Sidecar(ServeConfig(model=str(tiny_model), **settings)).start()
        made.append((sc, sc.run_in_thread()))
        return sc

    yield start
    for sc, thread in made:
        sc.stop()
        thread.join(5)
        sc.close()


def write_config(path: Path, **sections) -> str:
    path.write_text(json.dumps(sections))
    return str(path)


def mode_of(config: "zenoh.Config") -> str:
    return json.loads(config.get_json("mode"))


# ---- the rules, on the config object -----------------------------------------------------------

def test_the_file_mode_is_kept_unless_a_mode_is_named(tmp_path):
    f = write_config(tmp_path / "z.json5", mode="client")
    assert mode_of(zenoh_config(config_file=f, default_mode="peer")) == "client"
    assert mode_of(zenoh_config("router", config_file=f, default_mode="peer")) == "router"
    assert mode_of(zenoh_config(config_file=None, default_mode="peer")) == "peer"


def test_the_file_listen_endpoints_are_kept_unless_listen_is_named(tmp_path):
    f = write_config(tmp_path / "z.json5", mode="peer", listen={"endpoints": ["tls/127.0.0.1:7999"]})
    assert endpoints(zenoh_config(config_file=f, default_listen=[DEFAULT_ENDPOINT]), "listen") == ["tls/127.0.0.1:7999"]
    named = zenoh_config(listen=["tcp/127.0.0.1:7001"], config_file=f, default_listen=[DEFAULT_ENDPOINT])
    assert endpoints(named, "listen") == ["tcp/127.0.0.1:7001"]
    assert endpoints(zenoh_config(default_mode="peer", default_listen=[DEFAULT_ENDPOINT]), "listen") == [DEFAULT_ENDPOINT]


def test_the_deploy_router_config_listens_where_it_says_not_on_loopback():
    # what `serve --router --zenoh-config deploy/zenoh-router.json5` builds (no --listen named)
    config = zenoh_config("router", None, None, None, str(DEPLOY / "zenoh-router.json5"),
                          default_mode="peer", default_listen=[DEFAULT_ENDPOINT])
    assert endpoints(config, "listen") == ["tcp/0.0.0.0:7447"]


def test_the_file_connect_endpoints_are_kept_unless_connect_is_named(tmp_path):
    f = write_config(tmp_path / "z.json5", connect={"endpoints": ["tls/10.1.2.3:7447"]})
    assert endpoints(zenoh_config(config_file=f, default_connect=[DEFAULT_ENDPOINT]), "connect") == ["tls/10.1.2.3:7447"]
    named = zenoh_config(connect=["tcp/127.0.0.1:7002"], config_file=f, default_connect=[DEFAULT_ENDPOINT])
    assert endpoints(named, "connect") == ["tcp/127.0.0.1:7002"]
    assert endpoints(zenoh_config(default_connect=[DEFAULT_ENDPOINT]), "connect") == [DEFAULT_ENDPOINT]


def test_multicast_scouting_is_off_unless_the_file_or_the_flag_turns_it_on(tmp_path):
    on = write_config(tmp_path / "on.json5", scouting={"multicast": {"enabled": True}})
    off = write_config(tmp_path / "off.json5", mode="peer")

    def enabled(config):
        return json.loads(config.get_json("scouting/multicast/enabled"))

    assert enabled(zenoh_config(config_file=off)) is False
    assert enabled(zenoh_config(config_file=on)) is True
    assert enabled(zenoh_config(multicast_scouting=False, config_file=on)) is False


def test_the_rest_of_the_file_is_untouched(tmp_path):
    f = write_config(tmp_path / "z.json5", transport={"auth": {"usrpwd": {"user": "arm-1", "password": "pw"}}},
                     queries_default_timeout=1234)
    config = zenoh_config(mode="client", listen=[], connect=[DEFAULT_ENDPOINT], config_file=f)
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "arm-1"
    assert json.loads(config.get_json("queries_default_timeout")) == 1234


# ---- the commands, over real sessions --------------------------------------------------------------

def test_serve_listens_on_the_files_endpoint_when_no_listen_flag_is_given(serve, tmp_path):
    endpoint = free_endpoint()
    f = write_config(tmp_path / "sidecar.json5", listen={"endpoints": [endpoint]})
    sc = serve(zenoh_config=f)
    assert sc.listen == [endpoint] and sc.mode == "peer"
    with ProbeClient(endpoint) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("robot-f", "e1", task=TASKS["task_0"], stride=8)
        assert ep.score(random_walk_episode(np.random.default_rng(0), 1)[0], timeout=10).step == 0


def test_a_listen_flag_replaces_only_the_files_listen_endpoints(serve, tmp_path):
    in_file, flag = free_endpoint(), free_endpoint()
    f = write_config(tmp_path / "sidecar.json5", mode="router", listen={"endpoints": [in_file]})
    sc = serve(listen=[flag], zenoh_config=f)
    assert sc.mode == "router"  # the file's, kept
    assert sc.listen == [flag]
    with ProbeClient(flag) as client:
        assert client.wait_for_sidecar(10)


def test_status_reaches_the_sidecar_named_in_an_operator_config_file(inproc_sidecar, tmp_path):
    from actprobe.cli import main

    sc, endpoint = inproc_sidecar()
    f = write_config(tmp_path / "operator.json5", mode="client", connect={"endpoints": [endpoint]})
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["status", "--zenoh-config", f, "--json"]) == 0
    assert json.loads(out.getvalue())["id"] == sc.id


def test_a_probe_client_uses_the_connect_endpoints_of_its_config_file(inproc_sidecar, tmp_path):
    sc, endpoint = inproc_sidecar()
    f = write_config(tmp_path / "robot.json5", connect={"endpoints": [endpoint]})
    with ProbeClient(zenoh_config_file=f) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("robot-c", "e1", task=TASKS["task_0"], stride=8)
        assert ep.score(random_walk_episode(np.random.default_rng(2), 1)[0], timeout=10).step == 0


def tls_listener_file(tmp_path: Path, **tls_settings) -> tuple[str, str, dict]:
    """A peer file listening on TLS at a free loopback port, with certificates made here: (the
    file, its endpoint, the TLS settings a robot needs to reach it)."""
    pytest.importorskip("cryptography")
    from actprobe.deploy.secure import _Authority

    ca = _Authority(days=2)
    cert, key = ca.issue("sidecar", ["127.0.0.1"])
    for name, data in (("ca.pem", ca.pem(ca.cert)), ("cert.pem", cert), ("key.pem", key)):
        (tmp_path / name).write_bytes(data)
    endpoint = "tls/127.0.0.1:" + free_endpoint().rsplit(":", 1)[1]
    tls = {"root_ca_certificate": str(tmp_path / "ca.pem")}
    f = write_config(tmp_path / "sidecar.json5", listen={"endpoints": [endpoint]},
                     transport={"link": {"tls": {**tls, "listen_certificate": str(tmp_path / "cert.pem"),
                                                 "listen_private_key": str(tmp_path / "key.pem"), **tls_settings}}})
    return f, endpoint, tls


def test_tls_listener_of_a_file_stays_tls_and_serves_a_tls_robot(serve, tmp_path):
    f, endpoint, tls = tls_listener_file(tmp_path)
    port = endpoint.rsplit(":", 1)[1]
    sc = serve(zenoh_config=f)
    assert sc.listen == [f"tls/127.0.0.1:{port}"]
    robot = write_config(tmp_path / "robot.json5", connect={"endpoints": [f"tls/127.0.0.1:{port}"]},
                         transport={"link": {"tls": tls}})
    with ProbeClient(zenoh_config_file=robot) as client:
        assert client.wait_for_sidecar(10)
        ep = client.episode("robot-t", "e1", task=TASKS["task_1"], stride=8)
        assert ep.score(random_walk_episode(np.random.default_rng(1), 1)[0], timeout=10).step == 0
    with pytest.raises(zenoh.ZError):  # plain TCP to that port finds no Zenoh on it
        zenoh.open(zenoh_config("client", [], [f"tcp/127.0.0.1:{port}"]))


def test_the_shipped_toml_keeps_a_zenoh_files_listen_endpoints(serve, tmp_path):
    """deploy/README's secure sidecar is ``serve --config actprobe.toml --zenoh-config FILE``:
    the TOML named a loopback TCP listener, which replaced a TLS-only file's and refused to start."""
    import dataclasses

    from actprobe.sidecar.config import ServeConfig

    f, endpoint, _ = tls_listener_file(tmp_path)
    shipped = ServeConfig.from_toml(DEPLOY / "actprobe.toml")
    settings = {k: v for k, v in dataclasses.asdict(shipped).items() if k not in ("model", "log_dir")}
    sc = serve(**{**settings, "zenoh_config": f})
    assert sc.listen == [endpoint]


def test_a_files_security_settings_are_named_and_a_plain_file_has_none(tmp_path):
    from actprobe.clients.session import read_config_file, security_settings

    plain = write_config(tmp_path / "plain.json5", mode="peer", listen={"endpoints": ["tcp/127.0.0.1:7447"]})
    assert security_settings(read_config_file(plain)) == []
    tls = write_config(tmp_path / "tls.json5", listen={"endpoints": ["tls/127.0.0.1:7447"]})
    assert security_settings(read_config_file(tls)) == ["tls endpoints"]
    per_mode = write_config(tmp_path / "modes.json5", listen={"endpoints": {"router": ["tls/127.0.0.1:7447"],
                                                                           "peer": ["tcp/127.0.0.1:7447"]}})
    assert security_settings(read_config_file(per_mode)) == ["tls endpoints"]  # the router's, though peer is the default
    secured = write_config(tmp_path / "auth.json5", transport={"auth": {"usrpwd": {"user": "s", "password": "p"}}},
                           access_control={"enabled": True, "default_permission": "deny"})
    assert security_settings(read_config_file(secured)) == ["user/password authentication", "access control"]


def test_serve_workers_refuses_a_tls_peer_file_whose_workers_would_listen_in_plain_tcp(tiny_model, tmp_path):
    """With a file that is not a client's, the parent's router takes the file and each worker
    listened on a plain loopback TCP port of its own: any local process, with no certificate,
    scored chunks there beside the file's mutual-TLS listener (a review's attack). Refused now,
    before anything starts."""
    import subprocess
    import sys

    f, _, _ = tls_listener_file(tmp_path, enable_mtls=True)
    proc = subprocess.run([sys.executable, "-m", "actprobe.cli", "serve", "--model", str(tiny_model), "--workers", "2",
                           "--zenoh-config", f], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "plain loopback TCP listener" in proc.stderr and "tls endpoints" in proc.stderr
    assert "actprobe secure init" in proc.stderr and "Traceback" not in proc.stderr
