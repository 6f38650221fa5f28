"""The simulated fleet (``actprobe sim run``: clients/sim/fleet.py, fleet_view.py, fleet_report.py).

CI smoke test: real robosuite, one robot, one short episode (``--max-steps``), through a real
sidecar subprocess started by the command itself; checks the JSON output and that the MCAP log
holds the episode (start, every chunk with stride s at step 0 too, its scores, the end with the
reported outcome). It serves the pretrained default model (MiniLM), what ``make demo`` serves,
when that is installed; the other tests serve the tests' tiny synthetic model with its embedding
table keyed by the sim instructions.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

STRIDE = 8


def sim_model(tiny_model: Path, dst: Path, tau: float | None = None) -> Path:
    """The tiny synthetic model with every sim instruction in its table (and optionally tau)."""
    from actprobe.clients.sim.tasks import TASKS as SIM_TASKS
    from actprobe.models.embedders import TableEmbedder
    from actprobe.bench.synthetic import TASKS

    shutil.copytree(tiny_model, dst)
    table = dst / "embeddings.npz"
    emb = TableEmbedder.load(table)
    vecs = [emb.embed(t) for t in TASKS.values()]
    TableEmbedder({spec.instruction: vecs[i % len(vecs)] for i, spec in enumerate(SIM_TASKS.values())}).save(table)
    if tau is not None:
        meta = json.loads((dst / "model.json").read_text())
        meta["tau"] = {k: float(tau) for k in meta["tau"]}
        (dst / "model.json").write_text(json.dumps(meta))
    return dst


def run_fleet_cli(tmp_path: Path, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "actprobe.cli", "sim", "run", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=timeout)


def read_log(log_dir: Path) -> list:
    from actprobe.logs.files import log_files
    from actprobe.logs.reader import iter_records

    return [r for f in log_files([log_dir]) for r in iter_records(f)]


@pytest.mark.timeout(90)
def test_fleet_smoke_one_robot_one_episode(tiny_model, tmp_path):
    pytest.importorskip("robosuite")
    from actprobe.sidecar.config import DEFAULT_MODEL

    # the shipped default model (what `make demo` serves) when it is there, else the tiny one
    model_args = [] if (Path(DEFAULT_MODEL) / "model.json").exists() else [
        "--model", str(sim_model(tiny_model, tmp_path / "model"))]
    out, logs = tmp_path / "run.json", tmp_path / "logs"
    res = run_fleet_cli(tmp_path, "--robots", "1", "--episodes", "1", "--tasks", "lift", "--max-steps", "24",
                        *model_args, "--log-dir", str(logs), "--json", str(out), "--seed", "3")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    doc = json.loads(out.read_text())
    (row,) = doc["episodes"]
    assert row["robot"] == "robot-0" and row["task"] == "lift" and row["outcome"] in ("success", "unknown")  # capped at 24 steps: no failure is known
    assert 0 < row["steps"] <= 24 and row["stopped_on_alert"] is False
    assert set(row) >= {"robot", "episode", "task", "outcome", "steps", "first_alert_step", "stopped_on_alert", "p_max"}
    assert 0.0 <= row["p_max"] <= 1.0
    s = doc["summary"]
    assert s["episodes"] == 1 and s["outcomes"][row["outcome"]] == 1 and s["per_task"]["lift"]["episodes"] == 1
    assert s["errors"] == 0
    assert Path(doc["log_dir"]) == logs and doc["log_files"] and all(Path(f).exists() for f in doc["log_files"])
    assert "MCAP log: " + doc["log_files"][0] in res.stdout
    assert "= robot-0 lift" in res.stdout

    recs = read_log(logs)
    mine = [r for r in recs if r.data.get("episode") == row["episode"] and r.data.get("robot") == "robot-0"]
    starts = [r.data for r in mine if r.topic == "/actprobe/episode" and r.data["event"] == "start"]
    ends = [r.data for r in mine if r.topic == "/actprobe/episode" and r.data["event"] == "end"]
    chunk_recs = [r.data for r in mine if r.topic == "/actprobe/chunk"]
    scores = [r.data for r in mine if r.topic == "/actprobe/score"]
    assert len(starts) == 1 and starts[0]["task"] == "lift the red cube off the table"
    assert starts[0]["stride"] == STRIDE and starts[0]["meta"]["seed"] == 3 and starts[0]["timeout"] == 3
    n = row["chunks"]
    assert [c["step"] for c in chunk_recs] == list(range(n)) and all(c["stride"] == STRIDE for c in chunk_recs)
    assert all(c["actions"].shape == (16, 7) for c in chunk_recs)
    assert len(scores) == n and abs(max(sc["p_max"] for sc in scores) - row["p_max"]) < 1e-4
    assert len(ends) == 1 and ends[0]["outcome"] == row["outcome"] and ends[0]["steps"] == n
    assert ends[0]["meta"]["env_steps"] == row["steps"]


@pytest.mark.timeout(120)
def test_fleet_stop_on_alert_two_robots(tiny_model, tmp_path):
    pytest.importorskip("robosuite")
    model = sim_model(tiny_model, tmp_path / "model", tau=0.0)  # every chunk alerts
    out, logs = tmp_path / "run.json", tmp_path / "logs"
    res = run_fleet_cli(tmp_path, "--robots", "2", "--episodes", "1", "--tasks", "lift,stack", "--max-steps", "16",
                        "--stop-on-alert", "--model", str(model), "--log-dir", str(logs), "--json", str(out))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    doc = json.loads(out.read_text())
    rows = doc["episodes"]
    assert sorted((r["robot"], r["task"]) for r in rows) == [("robot-0", "lift"), ("robot-1", "stack")]
    for r in rows:
        assert r["outcome"] == "unknown" and r["stopped_on_alert"] is True
        assert r["first_alert_step"] == 0 and r["first_alert_env_step"] == 0 and r["steps"] == 0
        assert r["stride"] == STRIDE
    assert doc["summary"]["stopped_on_alert"] == 2 and doc["summary"]["alerted"] == 2
    assert "ALERT at step 0" in res.stdout and "STOPPED" in res.stdout
    ends = [r.data for r in read_log(logs) if r.topic == "/actprobe/episode" and r.data["event"] == "end"]
    assert len(ends) == 2, ends
    assert all(e["outcome"] == "unknown" and e["meta"]["stopped_on_alert"] is True and e["alerted"] for e in ends), json.dumps(ends)


def test_missing_model_is_a_clear_error(tmp_path):
    res = run_fleet_cli(tmp_path, "--model", str(tmp_path / "nope"), timeout=60)
    assert res.returncode == 2 and "no model artifact" in res.stderr


def test_plan_spreads_tasks_and_seeds():
    from actprobe.clients.sim.fleet import FleetConfig

    cfg = FleetConfig(robots=2, episodes=3, tasks=["lift", "stack", "can", "bread", "square", "round"], seed=10)
    p0, p1 = cfg.plan(0), cfg.plan(1)
    assert [t for _, t, _ in p0] == ["lift", "can", "square"] and [t for _, t, _ in p1] == ["stack", "bread", "round"]
    seeds = [s for _, _, s in p0 + p1]
    assert sorted(seeds) == list(range(10, 16))


def test_summary_counts_alerts_against_outcomes():
    from actprobe.clients.sim.fleet_report import format_summary, summarize

    def row(task, outcome, first, chunks=10, stopped=False):
        return {"robot": "robot-0", "episode": "e", "task": task, "outcome": outcome, "steps": chunks * 8,
                "chunks": chunks, "first_alert_step": first, "stopped_on_alert": stopped, "p_max": 0.5}

    rows = [row("lift", "failure", 4), row("lift", "failure", None), row("lift", "success", None),
            row("stack", "success", 2), row("stack", "unknown", 3, chunks=4, stopped=True)]
    s = summarize(rows, ["lift", "stack"])
    assert s["failures"] == 2 and s["alerted_failures"] == 1 and s["successes"] == 2 and s["false_alerts"] == 1
    assert s["stopped_on_alert"] == 1 and s["alerted"] == 3 and s["mean_first_alert_fraction"] == pytest.approx(0.4)
    assert s["per_task"]["stack"] == {"episodes": 2, "success": 1, "failure": 0, "stopped": 1, "alerted": 2}
    text = format_summary(s, ["runs/x/logs/a.mcap"], "runs/x/logs", 12.0, 2)
    assert "failures alerted 1/2" in text and "false alerts on successes 1/2" in text
    assert "MCAP log: runs/x/logs/a.mcap" in text and "40 %" in text


def test_live_view_redraws_in_place():
    from actprobe.clients.sim.fleet_view import LiveView

    buf = io.StringIO()
    v = LiveView(["robot-0", "robot-1"], 3, stream=buf, live=True, min_interval=0.0)
    v.rows[0].update(task="lift", episode=0, step=4, p=0.25, p_max=0.5, alert=True, state="running")
    v.draw(force=True)
    v.line("= robot-0 lift done")
    text = buf.getvalue()
    assert "\x1b[3F\x1b[J" in text  # header + 2 robot rows erased before the line
    assert "robot-0   lift        1/3     4  0.250  0.500  ALERT" in text
    plain = io.StringIO()
    LiveView(["robot-0"], 1, stream=plain, live=False).line("just a line")
    assert plain.getvalue() == "just a line\n"


@pytest.mark.timeout(120)
def test_ctrl_c_still_prints_the_summary_and_writes_the_json(tiny_model, tmp_path):
    pytest.importorskip("robosuite")
    import os
    import signal
    import threading
    import time

    model = sim_model(tiny_model, tmp_path / "model")
    out = tmp_path / "run.json"
    cmd = [sys.executable, "-m", "actprobe.cli", "sim", "run", "--robots", "1", "--episodes", "40", "--tasks", "lift",
           "--max-steps", "16", "--model", str(model), "--log-dir", str(tmp_path / "logs"), "--json", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)  # its own process group, like a terminal's
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()
    deadline = time.monotonic() + 90
    while not any(line.startswith("= robot-0") for line in lines) and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the whole group gets it
    proc.wait(60)
    reader.join(10)
    text = "".join(lines)
    assert proc.returncode == 130, text[-2000:] + proc.stderr.read()[-2000:]
    assert "interrupted" in text and "episodes on 1 robots" in text
    doc = json.loads(out.read_text())
    assert doc["interrupted"] is True and 1 <= len(doc["episodes"]) < 40
    assert " failed:" not in text  # the robot's own KeyboardInterrupt is not reported as a failure


@pytest.mark.timeout(90)
def test_the_robots_use_a_zenoh_config_file_as_written(tiny_model, tmp_path):
    """``sim run --zenoh-config FILE``: the robots' sessions come from the file (here: client mode,
    connecting to a sidecar started apart), and no sidecar is started by the command."""
    pytest.importorskip("robosuite")
    from actprobe.bench.common import sidecar_status
    from actprobe.sidecar.launcher import SidecarProcess

    model = sim_model(tiny_model, tmp_path / "model")
    with SidecarProcess(model=str(model)) as sidecar:
        config = tmp_path / "robot.json5"
        config.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [sidecar.endpoint]},
                                      "scouting": {"multicast": {"enabled": False}}}))
        out = tmp_path / "run.json"
        res = run_fleet_cli(tmp_path, "--robots", "1", "--episodes", "1", "--tasks", "lift", "--max-steps", "16",
                            "--zenoh-config", str(config), "--json", str(out))
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
        assert "starting the sidecar" not in res.stdout
        (row,) = json.loads(out.read_text())["episodes"]
        assert row["chunks"] >= 1
        status = sidecar_status(sidecar.endpoint)
    assert status["episodes_opened"] == 1
