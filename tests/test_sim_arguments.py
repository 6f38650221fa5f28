"""What the sim commands refuse before anything starts, in one line (a researcher's review had
each of these silently ignored or fail deep inside a robot process), and the fleet's exit code
when a robot fails. The refusals start no sidecar and no robosuite env."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import free_endpoint


def sim(tmp_path: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "actprobe.cli", "sim", *args], capture_output=True, text=True,
                          cwd=tmp_path, timeout=timeout)


def policy_for(tmp_path: Path, tasks: list[str]) -> Path:
    """A copy of the shipped sim policy whose policy.json names ``tasks`` (as many as it has, so
    its weights still load)."""
    from actprobe.clients.sim.policy_files import default_policy_dir

    dst = tmp_path / "policy"
    shutil.copytree(default_policy_dir(), dst)
    cfg = json.loads((dst / "policy.json").read_text())
    assert len(tasks) == len(cfg["tasks"])
    cfg["tasks"] = tasks
    (dst / "policy.json").write_text(json.dumps(cfg))
    return dst


@pytest.mark.parametrize("command", ["run", "early-stop-eval"])
@pytest.mark.parametrize("flag", [["--model", "m"], ["--alpha", "0.05"]])
def test_a_sidecar_setting_with_connect_is_refused(tmp_path, command, flag):
    pytest.importorskip("robosuite")
    res = sim(tmp_path, command, "--connect", free_endpoint(), *flag)
    assert res.returncode == 2 and flag[0] in res.stderr and "serves its own" in res.stderr, res.stderr[-2000:]
    assert "Traceback" not in res.stderr


def test_early_stop_eval_refuses_a_sweep_of_a_sidecar_it_did_not_start(tmp_path):
    res = sim(tmp_path, "early-stop-eval", "--connect", free_endpoint(), "--sweep")
    assert res.returncode == 2 and "--sweep" in res.stderr and "Traceback" not in res.stderr, res.stderr[-2000:]


def test_early_stop_eval_takes_no_perturbation_it_would_not_apply(tmp_path):
    res = sim(tmp_path, "early-stop-eval", "--push", "300")
    assert res.returncode == 2 and "unrecognized arguments: --push 300" in res.stderr, res.stderr[-2000:]


@pytest.mark.parametrize("command", ["run", "early-stop-eval", "rollout", "collect"])
def test_a_task_the_policy_was_not_trained_on_is_refused(tmp_path, command):
    pytest.importorskip("robosuite")
    from actprobe.clients.sim.tasks import TASK_NAMES

    policy = policy_for(tmp_path, [t if t != "stack" else "stack-renamed" for t in TASK_NAMES])
    extra = ["--out", str(tmp_path / "out")] if command == "collect" else []
    res = sim(tmp_path, command, "--tasks", "lift,stack", "--policy", str(policy), *extra)
    assert res.returncode == 2 and "not on stack" in res.stderr and "Traceback" not in res.stderr, res.stderr[-2000:]


@pytest.mark.timeout(120)
def test_a_fleet_with_a_failed_robot_reports_the_others_and_says_so(tmp_path, tiny_model, start_sidecar_process):
    """robot-1's task is not in the policy it loads (the command's check bypassed): it dies of a
    KeyError. The run had exited 0 with a warning; now RobotsFailed carries robot-0's episode."""
    pytest.importorskip("robosuite")
    from actprobe.clients.sim.fleet import FleetConfig, RobotsFailed, run_fleet
    from actprobe.clients.sim.tasks import TASK_NAMES

    from test_sim_fleet import sim_model

    policy = policy_for(tmp_path, [t if t != "stack" else "stack-renamed" for t in TASK_NAMES])
    _, endpoint = start_sidecar_process(None, model=sim_model(tiny_model, tmp_path / "model"))
    cfg = FleetConfig(robots=2, episodes=1, tasks=["lift", "stack"], max_steps=8, policy=str(policy), connect=endpoint)
    with pytest.raises(RobotsFailed) as failed:
        run_fleet(cfg, stream=open(tmp_path / "view.txt", "w"))
    assert [(r["robot"], r["task"]) for r in failed.value.rows] == [("robot-0", "lift")]
    assert len(failed.value.errors) == 1 and "robot-1" in failed.value.errors[0] and "KeyError" in failed.value.errors[0]


@pytest.mark.timeout(120)
def test_a_collection_through_a_sidecar_with_a_failed_robot_still_writes_its_summary(tmp_path, tiny_model,
                                                                                     start_sidecar_process):
    pytest.importorskip("robosuite")
    from actprobe.clients.sim.collect import collect_through_sidecar
    from actprobe.clients.sim.tasks import TASK_NAMES

    from test_sim_fleet import sim_model

    policy = policy_for(tmp_path, [t if t != "stack" else "stack-renamed" for t in TASK_NAMES])
    _, endpoint = start_sidecar_process(None, model=sim_model(tiny_model, tmp_path / "model"))
    summary = collect_through_sidecar(["lift", "stack"], 1, endpoint, tmp_path / "out", workers=2, policy=str(policy),
                                      max_steps=8)
    written = json.loads((tmp_path / "out" / "collect.json").read_text())
    assert written["episodes"] == summary["episodes"] == 1 and [r["task"] for r in written["episodes_run"]] == ["lift"]
    assert len(written["robot_errors"]) == 1 and "KeyError" in written["robot_errors"][0]


@pytest.mark.timeout(120)
def test_sim_run_serves_its_own_sidecar_on_the_robots_prefix(tmp_path, tiny_model):
    """``--prefix`` went to the robots only: they waited 30 s for a sidecar on it, then failed."""
    pytest.importorskip("robosuite")
    from test_sim_fleet import sim_model

    out = tmp_path / "run.json"
    res = sim(tmp_path, "run", "--robots", "1", "--episodes", "1", "--tasks", "lift", "--max-steps", "8",
              "--prefix", "lab-a", "--model", str(sim_model(tiny_model, tmp_path / "model")),
              "--log-dir", str(tmp_path / "logs"), "--json", str(out), timeout=110)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    (row,) = json.loads(out.read_text())["episodes"]
    assert row["chunks"] == 1 and 0.0 <= row["p_max"] <= 1.0


def test_an_episode_capped_at_one_chunk_still_sends_a_budget_the_protocol_takes():
    """``--max-steps 8`` at s = 8 made T = 1 chunk, and every episode was refused bad_field."""
    pytest.importorskip("robosuite")
    from actprobe.clients.protocol import MIN_TIMEOUT
    from actprobe.clients.sim.fleet import capped_runner
    from actprobe.clients.sim.flow_policy import FlowChunkPolicy
    from actprobe.clients.sim.tasks import get_task

    runner = capped_runner(FlowChunkPolicy.load(), 8, 8)
    assert runner.budget(get_task("lift")) == 8 and runner.timeout_chunks(get_task("lift")) == MIN_TIMEOUT
