"""The simulator's policy weights are a distribution of their own (sim-policy/, actprobe-sim-policy):
the actprobe wheel (the thin client) does not carry them, the `sim` extra requires them, and the
sim finds them through that package, with an error naming the extra when it is not installed.

The wheels are built for real (setuptools, no build isolation: nothing is downloaded) from a copy
of the source tree, so the build leaves nothing in the checkout.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT

IGNORED = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "runs", "out",
                                 ".pytest_cache")


def build_wheels(tmp_path: Path) -> dict[str, zipfile.ZipFile]:
    pytest.importorskip("setuptools")
    pytest.importorskip("wheel")
    src, out = tmp_path / "src", tmp_path / "wheels"
    shutil.copytree(ROOT, src, ignore=IGNORED)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                          str(out), str(src), str(src / "sim-policy")], capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    wheels = {w.name.split("-")[0]: zipfile.ZipFile(w) for w in out.glob("*.whl")}
    assert set(wheels) == {"actprobe", "actprobe_sim_policy"}, sorted(wheels)
    return wheels


@pytest.mark.timeout(300)
def test_the_actprobe_wheel_carries_no_sim_weights_and_the_sim_extra_requires_them(tmp_path):
    wheels = build_wheels(tmp_path)
    main = wheels["actprobe"].namelist()
    # the thin client's files are code: Python, and its optional compiled codec (the extension
    # module, its C source and header); no data, no weights
    codec = re.compile(r"actprobe/clients/(_wire\.c|_msgpack_write\.h|_wire\..+\.(so|pyd))")
    assert [n for n in main if n.startswith("actprobe/clients/") and not n.endswith(".py")
            and not codec.fullmatch(n)] == []
    assert any(codec.fullmatch(n) and n.endswith((".so", ".pyd")) for n in main), "the codec was not built"
    assert [n for n in main if n.endswith(".safetensors")] == ["actprobe/models/pretrained/default/weights.safetensors"]
    meta = wheels["actprobe"].read(next(n for n in main if n.endswith(".dist-info/METADATA"))).decode()
    assert "Requires-Dist: actprobe-sim-policy==0.1.0; extra == \"sim\"" in meta

    policy = wheels["actprobe_sim_policy"].namelist()
    assert {"actprobe_sim_policy/policy.json", "actprobe_sim_policy/policy.safetensors"} <= set(policy)
    info = wheels["actprobe_sim_policy"].getinfo("actprobe_sim_policy/policy.safetensors")
    assert info.file_size == (ROOT / "sim-policy" / "actprobe_sim_policy" / "policy.safetensors").stat().st_size


def test_the_default_policy_is_found_through_the_sim_policy_package():
    pytest.importorskip("torch")
    import actprobe_sim_policy

    from actprobe.clients.sim.flow_policy import DEFAULT_DIR, default_policy_dir

    assert default_policy_dir() == DEFAULT_DIR == Path(actprobe_sim_policy.__file__).resolve().parent
    assert (DEFAULT_DIR / "policy.json").is_file() and (DEFAULT_DIR / "policy.safetensors").is_file()


def test_without_the_sim_policy_package_loading_the_default_policy_names_the_extra():
    pytest.importorskip("torch")
    code = ("import sys; sys.modules['actprobe_sim_policy'] = None  # as if it were not installed\n"
            "from actprobe.clients.sim.flow_policy import FlowChunkPolicy\n"
            "try:\n"
            "    FlowChunkPolicy.load()\n"
            "except FileNotFoundError as exc:\n"
            "    print(exc)\n"
            "else:\n"
            "    print('loaded')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "actprobe-sim-policy" in res.stdout and "pip install 'actprobe[sim]'" in res.stdout, res.stdout
