"""What an install gives: Python 3.10's TOML path (tomllib absent, tomli instead), a thin
(client-only) install whose server commands name the extra to install in one line, numpy < 2
pinned only where a dependency needs it, and a Docker image that serves the default model.

"Absent" is real absence for the import system: a ``sitecustomize`` on PYTHONPATH makes every
finder blind to the named modules, exactly as if they were not installed, in a subprocess."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, hiding_env

try:
    import tomllib
except ModuleNotFoundError:
    import tomli as tomllib

ACTPROBE = [sys.executable, "-m", "actprobe.cli"]
# what the server extra brings: a thin install has none of it
SERVER_MODULES = "torch,mcap,lz4,zstandard,matplotlib,tqdm,safetensors,prometheus_client,sentence_transformers,threadpoolctl"



@pytest.fixture
def run_without(tmp_path):
    """Run a Python command line with some modules absent; returns the CompletedProcess."""
    def run(hidden: str, args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
        env = hiding_env(tmp_path / "hider", hidden)
        return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, cwd=tmp_path)

    return run


def test_the_hider_really_hides_a_module(run_without):
    res = run_without("tomllib", [sys.executable, "-c", "import tomllib"])
    assert res.returncode != 0 and "No module named 'tomllib'" in res.stderr


LOAD_CONFIG = """
import sys
from actprobe.sidecar.config import ConfigError, ServeConfig
try:
    cfg = ServeConfig.from_toml(sys.argv[1])
except ConfigError as exc:
    print("ConfigError", exc)
else:
    import actprobe.sidecar.config as config
    print(cfg.alpha, cfg.prefix, config.tomllib.__name__)
"""


def load_config_without_tomllib(run_without, path: Path, text: str) -> str:
    """``ServeConfig.from_toml`` of a file holding ``text`` in a process without tomllib: its stdout."""
    pytest.importorskip("tomli")
    path.write_text(text)
    res = run_without("tomllib", [sys.executable, "-c", LOAD_CONFIG, str(path)])
    assert res.returncode == 0, res.stderr
    return res.stdout


def test_the_serve_config_loads_without_tomllib(run_without, tmp_path):
    out = load_config_without_tomllib(run_without, tmp_path / "serve.toml", 'alpha = 0.2\nprefix = "fleet"\n')
    assert out.split() == ["0.2", "fleet", "tomli"]


def test_a_bad_toml_file_is_still_a_clear_config_error_without_tomllib(run_without, tmp_path):
    out = load_config_without_tomllib(run_without, tmp_path / "bad.toml", "alpha = = 1\n")
    assert out.startswith("ConfigError") and "not valid TOML" in out


def test_every_command_registers_without_tomllib(run_without):
    pytest.importorskip("tomli")
    res = run_without("tomllib", ACTPROBE + ["--help"])
    assert res.returncode == 0, res.stderr
    assert "serve" in res.stdout and "train" in res.stdout


def test_a_thin_install_still_lists_the_commands(run_without):
    res = run_without(SERVER_MODULES, ACTPROBE + ["--help"])
    assert res.returncode == 0, res.stderr
    assert "serve" in res.stdout and "tap" in res.stdout


@pytest.mark.parametrize("command", [["serve"], ["calibrate", "--model", "m", "--data", "d"], ["bench", "latency"],
                                     ["logs", "ls", "."], ["score", "d", "--model", "m"]],
                         ids=lambda c: c[0])
def test_a_thin_install_names_the_extra_a_server_command_needs_in_one_line(run_without, command):
    res = run_without(SERVER_MODULES, ACTPROBE + command)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"actprobe {command[0]} needs the server extra")
    assert "pip install 'actprobe[server,embed]'" in lines[0]


def _requirements(pyproject: dict, name: str) -> list[str]:
    return [r for r in pyproject if re.match(rf"{name}\b", r)]


def test_numpy_below_2_is_required_only_by_the_sim_extra():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = _requirements(project["dependencies"], "numpy")
    assert base and not any("<2" in r for r in base)
    pinned = {extra for extra, reqs in project["optional-dependencies"].items()
              if any("<2" in r for r in _requirements(reqs, "numpy"))}
    assert pinned == {"sim"}


def test_python_3_10_gets_tomli_from_the_base_install():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["requires-python"] == ">=3.10"
    assert any(re.match(r'tomli\b.*;\s*python_version\s*<\s*"3.11"', r) for r in project["dependencies"])


def test_the_docker_image_installs_what_serving_the_default_model_needs():
    dockerfile = (ROOT / "deploy" / "Dockerfile").read_text()
    installs = re.findall(r'pip install "\.\[([\w,]+)\]"', dockerfile)
    assert installs and {"server", "embed"} <= set(installs[0].split(","))
    spec = (ROOT / "models" / "pretrained" / "default").glob("*.json")
    assert any("minilm" in Path(p).read_text().lower() for p in spec)  # the default model embeds with MiniLM


def test_a_thin_install_status_without_a_reachable_sidecar_is_one_line(run_without):
    from actprobe.sidecar.launcher import free_endpoint

    res = run_without(SERVER_MODULES, ACTPROBE + ["status", "--connect", free_endpoint()])
    assert res.returncode == 1 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("actprobe status: cannot reach a sidecar or router")


@pytest.mark.parametrize("command", [["sim", "run", "--robots", "1", "--episodes", "1"], ["sim", "rollout"]],
                         ids=lambda c: c[1])
def test_a_sim_command_without_robosuite_names_the_sim_extra_in_one_line_before_it_starts_anything(run_without, command):
    res = run_without("robosuite", ACTPROBE + command)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs the sim extra" in lines[0] and "pip install 'actprobe[sim]'" in lines[0], res.stderr
    assert "starting the sidecar" not in res.stdout
