"""deploy/: the router configuration loads (as zenohd would read it) and routes chunks and scores
between a client and a sidecar on different sessions; the sidecar's --router mode uses it; the
TOML example is a valid ServeConfig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zenoh

from actprobe.clients import ProbeClient
from actprobe.sidecar.config import ServeConfig
from actprobe.bench.synthetic import TASKS, random_walk_episode

from conftest import free_endpoint

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_router_config_routes_between_client_and_sidecar(inproc_sidecar):
    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert json.loads(cfg.get_json("mode")) == "router"
    router_ep = free_endpoint()
    cfg.insert_json5("listen/endpoints", json.dumps([router_ep]))  # loopback for the test
    router = zenoh.open(cfg)
    try:
        # the sidecar joins the router as a peer; the client reaches the sidecar only via the router
        sc, sidecar_ep = inproc_sidecar(connect=[router_ep])
        with ProbeClient(router_ep) as client:
            assert client.wait_for_sidecar(10)
            ep = client.episode("robot-r", "e1", task=TASKS["task_0"], stride=8)
            scores = [ep.score(c, timeout=10) for c in random_walk_episode(np.random.default_rng(0), 5)]
            ep.end("success")
            assert [s.step for s in scores] == list(range(5))
            assert client.status()[0]["id"] == sc.id
    finally:
        router.close()


def test_sidecar_router_mode_with_deploy_config(start_sidecar_process):
    endpoint = free_endpoint()
    proc, _ = start_sidecar_process(endpoint, "--router", "--zenoh-config", str(DEPLOY / "zenoh-router.json5"))
    # two clients on different sessions see each other through the sidecar's router
    with ProbeClient(endpoint) as a, ProbeClient(endpoint) as b:
        assert a.wait_for_sidecar(10) and b.wait_for_sidecar(10)
        ep = a.episode("robot-x", "e1", task=TASKS["task_1"], stride=8)
        assert ep.score(random_walk_episode(np.random.default_rng(1), 1)[0], timeout=10).step == 0
        assert b.status()[0]["open_episodes"] == 1


def test_example_toml_is_a_valid_config():
    cfg = ServeConfig.from_toml(DEPLOY / "actprobe.toml")
    assert cfg.alpha == 0.15 and cfg.listen is None and cfg.shards == []


def test_the_example_toml_serves_a_model_that_exists_wherever_pip_installed_the_package():
    # the systemd recipe only pip-installs: a model path under /opt/actprobe would not exist there
    from actprobe.models.default_model import default_model_dir

    cfg = ServeConfig.from_toml(DEPLOY / "actprobe.toml")
    assert Path(cfg.model).resolve() == default_model_dir().resolve()
    assert (Path(cfg.model) / "model.json").is_file()


def test_every_serve_setting_has_a_flag():
    import argparse

    from actprobe.sidecar.config import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert set(ServeConfig.field_names()) <= {a.dest for a in parser._actions}


def test_every_default_a_serve_flag_states_is_its_settings_default():
    import argparse
    import dataclasses
    import re

    from actprobe.sidecar.config import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    defaults = {f.name: f.default for f in dataclasses.fields(ServeConfig) if f.default is not dataclasses.MISSING}
    stated = {}
    for action in parser._actions:
        m = re.search(r"\(default ([-+0-9.e]+)", action.help or "")
        if m is not None and action.dest in defaults:
            stated[action.dest] = float(m.group(1))
    assert len(stated) >= 20  # the check found the flags' figures
    wrong = {name: (said, defaults[name]) for name, said in stated.items() if said != float(defaults[name])}
    assert not wrong, f"help text against ServeConfig: {wrong}"


def test_a_boolean_flag_overrides_a_config_files_true(tmp_path):
    import argparse

    from actprobe.sidecar.config import add_arguments, from_args

    path = tmp_path / "serve.toml"
    path.write_text("router = true\nmulticast_scouting = true\n")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert from_args(parser.parse_args(["--config", str(path)])).router is True
    cfg = from_args(parser.parse_args(["--config", str(path), "--no-router", "--no-multicast-scouting"]))
    assert cfg.router is False and cfg.multicast_scouting is False


def test_a_toml_setting_of_the_wrong_type_is_a_clear_error(tmp_path):
    import pytest

    from actprobe.sidecar.config import ConfigError

    for line, what in [('router = "false"', "router"), ("max_episodes = 1e5", "max_episodes"),
                       ("idle_timeout = nan", "idle_timeout"), ('alpha = "0.15"', "alpha"),
                       ('listen = "tcp/127.0.0.1:7447"', "listen"), ("shards = [10]", "shards"),
                       ("prefix = 5", "prefix"), ("log_max_bytes = -5", "log_max_bytes")]:
        path = tmp_path / "bad.toml"
        path.write_text(f"[serve]\n{line}\n")
        with pytest.raises(ConfigError, match=what):
            ServeConfig.from_toml(path)


def test_a_sidecar_id_or_prefix_that_is_no_key_expression_is_a_one_line_error_before_anything_starts():
    import subprocess
    import sys

    for flags in (["--id", "a/b"], ["--id", "*"], ["--prefix", "a//b"], ["--prefix", "a b"], ["--prefix", "fleet/$*"]):
        run = subprocess.run([sys.executable, "-m", "actprobe.cli", "serve", *flags, "--listen", "tcp/127.0.0.1:0"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 2, (flags, run.stderr[-400:])
        assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1, (flags, run.stderr[-400:])
        assert ("sidecar_id" if flags[0] == "--id" else "prefix") in run.stderr, run.stderr


def test_a_client_refuses_a_prefix_that_is_no_key_expression():
    import pytest

    from actprobe.clients import ProtocolError

    for prefix in ("a//b", "a b", "/a", "a/", "fleet/**", ""):
        with pytest.raises(ProtocolError, match="prefix"):
            ProbeClient("tcp/127.0.0.1:1", prefix=prefix)


def test_an_endpoint_without_its_protocol_is_a_one_line_error_naming_the_fix():
    import subprocess
    import sys

    from conftest import ROOT

    for argv, what in ((["status", "--connect", "127.0.0.1:7447"], "actprobe status"),
                       (["serve", "--listen", "127.0.0.1:7447"], "actprobe serve: listen")):
        run = subprocess.run([sys.executable, "-m", "actprobe.cli", *argv], capture_output=True, text=True, timeout=60,
                             cwd=ROOT)
        assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr
        (line,) = run.stderr.strip().splitlines()
        assert line.startswith(what) and "e.g. tcp/127.0.0.1:7447" in line, line


def test_a_client_given_an_endpoint_without_its_protocol_says_so():
    import pytest

    from actprobe.clients import ProbeClient
    from actprobe.clients.session import EndpointError

    with pytest.raises(EndpointError, match="e.g. tcp/127.0.0.1:7447"):
        ProbeClient(connect="127.0.0.1:7447")


def test_every_zenoh_endpoint_form_is_taken():
    from actprobe.clients.session import check_endpoint

    for endpoint in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/router.fleet:7447", "unixsock-stream//tmp/z.sock",
                     "quic/10.0.0.2:7447#iface=eth0"):
        assert check_endpoint(endpoint) == endpoint
