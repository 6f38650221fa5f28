"""Smoke tests of the speed benchmarks (``actprobe bench latency|throughput|memory|offline|isolation``) with
tiny parameters: they run end to end and write well-formed JSON, every reference is a same-run
measurement (a target is labelled as a target), and their checks hold under ``python -O``. No
timed assertions: the figures themselves are benchmarks, not tests."""

from __future__ import annotations

import argparse
import ast
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

import actprobe.bench
from actprobe.bench import cli as bench
from actprobe.bench.common import BenchmarkError, add_common_args, model_label, model_to_serve
from actprobe.bench.offline import check_every_chunk_counted, default_protocol_data
from actprobe.bench.throughput import check_echo_answered_every_chunk
from actprobe.models.default_model import default_model_dir

KEYS = {"name", "value", "unit", "reference", "ratio", "params"}


def _figures(path) -> list[dict]:
    figs = json.loads(path.read_text())
    assert isinstance(figs, list) and figs
    for f in figs:
        assert set(f) == KEYS
        assert isinstance(f["name"], str) and isinstance(f["unit"], str) and isinstance(f["params"], dict)
        assert all(isinstance(f[k], float) for k in ("value", "reference", "ratio"))
    return figs


@pytest.mark.timeout(120)
def test_bench_latency_reports_p50_p99_and_max_beside_the_echo(tiny_model, tmp_path):
    out = tmp_path / "lat.json"
    assert bench.main(["latency", "--model", str(tiny_model), "--chunks", "200", "--warmup", "20", "--block", "50",
                       "--json", str(out)]) == 0
    figs = {f["name"]: f for f in _figures(out)}
    assert set(figs) == {"latency_p50", "latency_p99", "latency_max"}
    assert figs["latency_p50"]["value"] > 0 and figs["latency_p50"]["reference"] > 0
    assert figs["latency_p50"]["params"]["chunks"] == 200


@pytest.mark.timeout(180)
def test_isolation_reports_the_calm_robot_and_the_bare_echo_alone_and_during_each_flood(tiny_model, tmp_path):
    out = tmp_path / "iso.json"
    assert bench.main(["isolation", "--model", str(tiny_model), "--chunks", "100", "--flood-count", "3000",
                       "--tasks", "5", "--task-rate", "20", "--horizons", "600", "--json", str(out)]) == 0
    figs = {f["name"]: f for f in _figures(out)}
    alone, echo_alone = figs["isolation alone p99"]["value"], figs["isolation alone echo p99"]["value"]
    assert alone > 0 and echo_alone > 0
    for flood in ("step0", "tasks", "horizons"):
        calm, echo = figs[f"isolation {flood} flood p99"], figs[f"isolation {flood} flood echo p99"]
        assert calm["reference"] == alone and echo["reference"] == echo_alone  # each against its own, same run
        assert calm["value"] > 0 and echo["value"] > 0 and calm["params"]["calm_chunks"] > 0
    assert figs["isolation step0 flood p99"]["params"]["flood"]["sent"] == 3000
    assert figs["isolation horizons flood p99"]["params"]["flood"]["sent"] == 600


@pytest.fixture(scope="module")
def throughput_figures(tiny_model, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("thr") / "thr.json"
    assert bench.main(["throughput", "--model", str(tiny_model), "--episodes", "20", "--robots", "5", "--seconds", "2",
                       "--ref-seconds", "1", "--rate", "300", "--steps", "30", "--json", str(out)]) == 0
    return {f["name"]: f for f in _figures(out)}


@pytest.mark.timeout(180)
def test_bench_throughput_answers_every_chunk_it_sends_at_saturation_and_open_loop(throughput_figures):
    figs = throughput_figures
    assert {"throughput_saturation", "throughput_cpu_us_per_chunk", "throughput_open_300",
            "throughput_open_300_latency_p99"} <= set(figs)
    for name in ("throughput_saturation", "throughput_open_300"):
        p = figs[name]["params"]
        assert p["unanswered"] == 0 and p["errors"] == 0 and p["answered"] > 0
        assert figs[name]["reference"] > 0


def test_throughput_saturation_and_cpu_per_chunk_are_measured_against_the_echo_server(throughput_figures, tiny_model):
    for name in ("throughput_saturation", "throughput_cpu_us_per_chunk"):
        fig = throughput_figures[name]
        assert all(math.isfinite(fig[k]) and fig[k] > 0 for k in ("value", "reference", "ratio")), fig
        assert "echo server" in fig["params"]["reference"]
    sat = throughput_figures["throughput_saturation"]
    assert sat["reference"] == pytest.approx(sat["params"]["echo_chunks_per_s_runs"][0], abs=1)  # one pair
    assert sat["params"]["target_ratio"] == 0.5 and sat["params"]["target_met"] == (sat["ratio"] >= 0.5)
    assert sat["params"]["model"] == str(tiny_model)
    assert math.isfinite(sat["params"]["one_way_sink_msgs_per_s"])  # the former reference, kept as a param


def test_the_echo_server_answered_every_chunk_the_load_sent_it(throughput_figures):
    p = throughput_figures["throughput_saturation"]["params"]
    (sent,), (answered,), (st,) = p["echo_sent"], p["echo_answered"], p["echo_status"]
    assert sent > 0 and answered == sent
    assert st["chunks"] == st["replies"] == sent and st["errors_total"] == 0 and st["ends"] > 0


def test_throughput_refuses_an_echo_run_that_missed_a_chunk():
    good = {"sent": 10, "answered": 10, "errors": 0, "echo_chunks_during_sidecar_run": 0,
            "echo_status": {"chunks": 10, "replies": 10, "ends": 1, "errors_total": 0}}
    check_echo_answered_every_chunk([good])
    with pytest.raises(BenchmarkError, match="got 9 answers"):
        check_echo_answered_every_chunk([{**good, "answered": 9}])
    with pytest.raises(BenchmarkError, match="saw 3 chunks of the sidecar"):
        check_echo_answered_every_chunk([{**good, "echo_chunks_during_sidecar_run": 3}])


def test_benchmarks_serve_the_shipped_default_model_unless_told_otherwise(tmp_path):
    ap = argparse.ArgumentParser()
    add_common_args(ap)
    tmp: list = []
    default = ap.parse_args([])
    assert model_to_serve(default, tmp) == str(default_model_dir()) and tmp == []
    assert model_label(default).startswith("default")
    assert model_to_serve(ap.parse_args(["--model", str(tmp_path)]), tmp) == str(tmp_path)
    assert model_label(ap.parse_args(["--model", "synthetic"])) == "tiny synthetic"
    assert "synthetic" in ap.format_help()


def test_throughput_open_loop_latency_is_measured_against_the_echo_server_at_the_same_rate(throughput_figures):
    for q in ("p50", "p99"):
        fig = throughput_figures[f"throughput_open_300_latency_{q}"]
        assert math.isfinite(fig["reference"]) and fig["reference"] > 0 and fig["ratio"] == fig["value"] / fig["reference"]
        assert "echo server" in fig["params"]["reference"] and "target" not in fig["params"]["reference"]
        assert fig["params"]["echo_rate_offered"] == fig["params"]["rate_offered"] == 300
        assert fig["params"]["echo_answered"] > 0
    echo = throughput_figures["throughput_open_300"]["params"]["echo_open_loop"]
    assert echo["answered"] == echo["sent"] > 0 and echo["errors"] == 0


def test_throughput_latency_has_a_target(throughput_figures):
    p99 = throughput_figures["throughput_open_300_latency_p99"]
    assert p99["params"]["target_value"] == 10.0 and "10 ms" in p99["params"]["target"]
    assert p99["params"]["target_met"] == (p99["value"] <= 10.0)


@pytest.mark.timeout(120)
def test_bench_memory_reports_the_resident_size_of_its_open_episodes_beside_an_empty_sidecar(tiny_model, tmp_path):
    out = tmp_path / "mem.json"
    assert bench.main(["memory", "--model", str(tiny_model), "--episodes", "1000", "--robots", "10", "--json", str(out)]) == 0
    (fig,) = _figures(out)
    assert fig["name"] == "memory_rss" and fig["unit"] == "MB"
    assert fig["params"]["open_episodes"] == 1000 and fig["params"]["errors"] == 0
    assert fig["value"] > 0 and fig["reference"] > 0


@pytest.mark.timeout(120)
def test_bench_offline_scores_every_chunk_of_its_logs_beside_the_reader_alone(tiny_model, tmp_path):
    out = tmp_path / "off.json"
    assert bench.main(["offline", "--model", str(tiny_model), "--episodes", "20", "--steps", "15", "--repeat", "1",
                       "--no-protocol", "--json", str(out)]) == 0
    (fig,) = _figures(out)
    assert fig["name"] == "offline_scoring" and fig["params"]["chunks"] == 300
    assert math.isfinite(fig["ratio"])


def test_offline_refuses_a_run_that_lost_chunks():
    check_every_chunk_counted(300, 300, 300)
    with pytest.raises(BenchmarkError, match="299 read back"):
        check_every_chunk_counted(300, 299, 300)
    with pytest.raises(BenchmarkError, match="298 scored"):
        check_every_chunk_counted(300, 300, 298)


def test_no_benchmark_check_is_an_assert_that_python_O_strips():
    folder = Path(actprobe.bench.__file__).parent
    asserts = [f"{f.name}:{node.lineno}" for f in sorted(folder.glob("*.py"))
               for node in ast.walk(ast.parse(f.read_text())) if isinstance(node, ast.Assert)]
    assert asserts == []


def test_default_protocol_data_is_found_from_the_working_directory_not_the_package(tmp_path, monkeypatch):
    checkout = tmp_path / "main"
    checkout.mkdir()
    monkeypatch.chdir(checkout)
    assert default_protocol_data() == tmp_path / "shared" / "data" / "actprobe-ref" / "pi0_libero"


def test_offline_with_a_protocol_folder_that_does_not_exist_is_an_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(["offline", "--protocol", str(tmp_path / "nowhere"), "--episodes", "2", "--steps", "3"])
    assert exc.value.code == 2
    assert "no such data folder" in capsys.readouterr().err


def test_a_session_given_no_file_starts_from_the_file_in_actprobe_zenoh_config(tmp_path, monkeypatch):
    from actprobe.clients.session import CONFIG_ENV, endpoints, zenoh_config

    path = tmp_path / "z.json5"
    path.write_text('{"listen": {"endpoints": ["tcp/127.0.0.1:17999"]}, "scouting": {"multicast": {"enabled": false}}}')
    assert endpoints(zenoh_config("peer"), "listen") == []
    monkeypatch.setenv(CONFIG_ENV, str(path))
    assert endpoints(zenoh_config("peer"), "listen") == ["tcp/127.0.0.1:17999"]
    assert endpoints(zenoh_config("peer", listen=["tcp/127.0.0.1:1"]), "listen") == ["tcp/127.0.0.1:1"]  # a flag wins


@pytest.mark.slow
def test_bench_latency_runs_every_session_from_its_zenoh_config_file(tmp_path):
    """``--zenoh-config``: user/password authentication for every session (sidecar, client, the
    launcher's probe): the run works because every side presents the file's credentials (the
    synthetic probe: trained in seconds, where the default model's sentence embedder loads slower)."""
    dictionary = tmp_path / "users.txt"
    dictionary.write_text("bench:secret\n")
    config = tmp_path / "auth.json5"
    config.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "bench", "password": "secret", "dictionary_file": str(dictionary)}}}}))
    out = tmp_path / "lat.json"
    res = subprocess.run([sys.executable, "-m", "actprobe.cli", "bench", "latency", "--model", "synthetic", "--chunks", "100",
                          "--warmup", "10", "--block", "50", "--zenoh-config", str(config), "--json", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    assert {f["name"] for f in json.loads(out.read_text())} >= {"latency_p50", "latency_p99"}


def test_failover_counts_an_alert_message_put_twice_though_on_alert_ran_once():
    """The client calls on_alert once per episode whatever comes: a sidecar that puts an episode's
    alert twice shows only in the client's dropped["second_alert"], which the figure now counts."""
    from actprobe.bench.failover import analyse

    rows = [[0, 0.9, 0.9, True, "a", 0.0, 0.001, 0.001]]
    result = {"sent": 1, "answered": 1, "errors": [], "scores": {"r0": rows}, "alerts": {"r0": 1},
              "dropped": {"second_alert": 1}, "resends": 0, "resyncs": 0}
    res = analyse([result], {"r0": [(0.9, 0.9)]}, 0.5, None, None)
    assert res["duplicate_alerts"] == 1 and res["second_alert_messages"] == 1
    assert analyse([{**result, "dropped": {}}], {"r0": [(0.9, 0.9)]}, 0.5, None, None)["duplicate_alerts"] == 0
