"""``actprobe bench failover``: a fleet load across 2 replicas, one SIGKILLed mid-run (DESIGN §9).

Two ``actprobe serve`` replicas on one prefix (the second connected to the first; the shards
split by rendezvous hashing), ``--loads`` load processes (``bench/fleet_load.py``: the real
``ProbeClient``, one episode per robot, one chunk in flight per episode, a chunk every
``--period`` s) connected to both. At ``--kill-at`` seconds into the run the replica that is not
the first one's peer entry point is SIGKILLed. Figures:

- chunks sent / answered (target: every chunk answered, no error);
- failover: seconds from the SIGKILL until every episode of the killed replica's shards got a
  score from a survivor (target <= 2 s);
- latency p99 / max of the chunks sent in the failover window (the kill .. kill + ``--window``
  s), against the same percentiles before the kill (the same-run reference);
- max |p - undisturbed| over every score (target 0, i.e. <= 1e-6): the undisturbed run is the
  same episodes through a transport-free ``Engine`` in this process (``undisturbed_scores``);
- duplicate alerts (target 0): alert messages beyond the first per episode, which the clients
  count as ``dropped["second_alert"]`` (``on_alert`` itself is called once per episode whatever
  comes), plus any ``on_alert`` call beyond the first; and episodes whose alert differs from the
  undisturbed run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from ..clients import protocol as proto
from ..clients.msgpack_numpy import encode_array, packb
from ..sidecar.launcher import SidecarProcess
from .common import (add_common_args, figure, model_label, model_to_serve, non_negative_float, percentiles,
                     positive_float, positive_int)
from .fleet_load import STRIDE, fleet_episodes
from .fleet_load import start as start_load

FAILOVER_TARGET_S = 2.0  # DESIGN §9: its shards are served again within 2 s
SCORE_TOLERANCE = 1e-6


def undisturbed_scores(model: str, episodes: list[tuple[str, str, str, list[np.ndarray]]], prefix: str = proto.DEFAULT_PREFIX) -> tuple[dict[str, list], float]:
    """({robot: [(p, p_max), ...]}, tau): the episodes scored by one transport-free Engine, one
    batch per step (what one undisturbed sidecar computes)."""
    from ..sidecar.config import ServeConfig
    from ..sidecar.engine import CHUNK, Engine, load_model

    probe, embedder = load_model(model)
    engine = Engine(ServeConfig(model=model, prefix=prefix), probe, embedder, "undisturbed")
    out: dict[str, list] = {r: [] for r, *_ in episodes}
    steps = len(episodes[0][3])
    for k in range(steps):
        events = []
        for robot, episode, task, chunks in episodes:
            msg = proto.chunk_message(k, encode_array(chunks[k]), STRIDE, k + 1, task=task)
            events.append((CHUNK, proto.episode_key(prefix, robot, episode, "chunk"), packb(msg), 0))
        for key, payload, _t in engine.process(events):
            if str(key).endswith("/score"):
                m = proto.decode_map(payload, None)
                if m.get("status") != "ok":
                    raise RuntimeError(f"the undisturbed run refused a chunk: {m}")
                out[m["robot"]].append((m["p"], m["p_max"]))
    engine.close()
    return out, engine.tau


def analyse(results: list[dict], reference: dict[str, list], tau: float, kill_time: float | None,
            killed: str | None, window: float = 3.0) -> dict:
    """The failover figures of load results (``fleet_load.run`` records) against the reference."""
    sent = sum(r["sent"] for r in results)
    answered = sum(r["answered"] for r in results)
    errors = [e for r in results for e in r["errors"]]
    scores = {robot: rows for r in results for robot, rows in r["scores"].items()}
    alerts = {robot: n for r in results for robot, n in r["alerts"].items()}
    max_dp = 0.0
    for robot, rows in scores.items():
        ref = reference[robot]
        for k, p, p_max, *_ in rows:
            max_dp = max(max_dp, abs(p - ref[k][0]), abs(p_max - ref[k][1]))
    # an alert put twice for one episode: the client calls on_alert once whatever comes, and drops a
    # second alert message as "second_alert"; counting on_alert calls alone could never see one
    second_alert_messages = sum(r["dropped"].get("second_alert", 0) for r in results)
    duplicate_alerts = sum(max(0, n - 1) for n in alerts.values()) + second_alert_messages
    alert_mismatch = sum(1 for robot in scores
                         if (alerts.get(robot, 0) > 0) != bool(proto.alerts(max(pm for _, pm in reference[robot]), tau)))
    out = {"sent": sent, "answered": answered, "errors": len(errors), "first_errors": errors[:5],
           "max_abs_dp": max_dp, "duplicate_alerts": duplicate_alerts, "second_alert_messages": second_alert_messages,
           "alert_mismatch": alert_mismatch,
           "resends": sum(r["resends"] for r in results), "resyncs": sum(r["resyncs"] for r in results),
           "dropped": {k: sum(r["dropped"].get(k, 0) for r in results) for k in {k for r in results for k in r["dropped"]}}}
    if kill_time is None:
        return out
    moved = [robot for robot, rows in scores.items() if any(row[4] == killed and row[6] < kill_time for row in rows)]
    recovery = []
    for robot in moved:
        after = [row[6] for row in scores[robot] if row[4] != killed and row[6] >= kill_time]
        recovery.append(min(after) - kill_time if after else float("inf"))
    in_window = [row[7] * 1e3 for rows in scores.values() for row in rows if kill_time <= row[5] < kill_time + window]
    before = [row[7] * 1e3 for rows in scores.values() for row in rows if row[5] < kill_time]
    out.update(moved_episodes=len(moved), failover_s=max(recovery) if recovery else float("nan"),
               window_latency_ms=percentiles(in_window), before_latency_ms=percentiles(before), window_s=window)
    return out


def run(argv: list[str]) -> list[dict]:
    ap = argparse.ArgumentParser(prog="actprobe bench failover")
    ap.add_argument("--robots", type=positive_int, default=100, help="robots (one episode each) across the load processes")
    ap.add_argument("--loads", type=positive_int, default=2, help="load processes")
    ap.add_argument("--steps", type=positive_int, default=150)
    ap.add_argument("--period", type=positive_float, default=0.05, help="seconds between an episode's chunks")
    ap.add_argument("--kill-at", type=non_negative_float, default=3.0, help="seconds after the load starts")
    ap.add_argument("--window", type=positive_float, default=3.0, help="failover window after the kill, seconds")
    ap.add_argument("--retry-interval", type=positive_float, default=0.2)
    add_common_args(ap)
    a = ap.parse_args(argv)
    tmp: list = []
    model = model_to_serve(a, tmp)
    first = SidecarProcess(model, sidecar_id="replica-a").start()
    second = SidecarProcess(model, sidecar_id="replica-b", extra=["--connect", first.endpoint]).start()
    try:
        wait_split(first.endpoint, ["replica-a", "replica-b"])
        episodes = fleet_episodes(range(a.robots), a.steps)
        reference, tau = undisturbed_scores(model, episodes)
        with tempfile.TemporaryDirectory() as d:
            bounds = np.linspace(0, a.robots, a.loads + 1).astype(int)
            loads = [start_load([first.endpoint, second.endpoint], range(lo, hi), a.steps, a.period, f"{d}/load{j}.json",
                                "--retry-interval", str(a.retry_interval))
                     for j, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))]
            time.sleep(a.kill_at)
            kill_time = time.time()
            os.kill(second.pid, signal.SIGKILL)
            for p in loads:
                p.wait()
            results = [json.loads(Path(f"{d}/load{j}.json").read_text()) for j in range(len(loads))]
    finally:
        second.kill()
        first.stop()
        for t in tmp:
            t.cleanup()
    res = analyse(results, reference, tau, kill_time, "replica-b", a.window)
    params = {"robots": a.robots, "model": model_label(a), "load_processes": a.loads, "steps": a.steps,
              "period_s": a.period,
              "kill_at_s": a.kill_at, "replicas": 2, "killed": "replica-b", **res}
    wl, bl = res["window_latency_ms"], res["before_latency_ms"]
    return [
        figure("failover_answered", res["answered"], "chunks", res["sent"],
               {**params, "target": "every chunk answered (ratio 1), no error"}),
        figure("failover_shards_served_again", res["failover_s"], "s", float("nan"),
               {**params, "target": "<= 2 s (DESIGN §9)", "target_value": FAILOVER_TARGET_S}),
        figure("failover_window_latency_p99", wl["p99"], "ms", bl["p99"],
               {**params, "reference": "p99 of the chunks sent before the kill, same run"}),
        figure("failover_window_latency_max", wl["max"], "ms", bl["max"],
               {**params, "reference": "max of the chunks sent before the kill, same run"}),
        figure("failover_max_abs_dp", res["max_abs_dp"], "probability", float("nan"),
               {**params, "target": "scores identical to an undisturbed run (<= 1e-6)", "target_value": SCORE_TOLERANCE}),
        figure("failover_duplicate_alerts", res["duplicate_alerts"], "alerts", float("nan"),
               {**params, "target": "no alert raised twice", "target_value": 0}),
    ]


def replica_shards(endpoint: str, ids: list[str], prefix: str = proto.DEFAULT_PREFIX) -> dict[str, list[str]]:
    """{replica id: its status document's ``shards``} of the replicas that answered. A fresh
    peer session asked at once behind a router often missed replicas (a review: 2, 0, 0 and 1 of
    3 answered in four calls) before its routes were in, so it first waits up to 2 s for their
    liveliness tokens."""
    from .common import peer_session

    session = peer_session(endpoint)
    out = {}
    try:
        tokens = {proto.sidecar_token_key(prefix, rid) for rid in ids}
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            seen = {str(r.ok.key_expr) for r in session.liveliness().get(f"{prefix}/@sidecar/*", timeout=0.5)
                    if r.ok is not None}
            if tokens <= seen:
                break
            time.sleep(0.05)
        for rid in ids:
            for reply in session.get(proto.status_key(prefix, rid), timeout=2.0):
                if reply.ok is not None:
                    out[rid] = json.loads(reply.ok.payload.to_bytes())["shards"]
    finally:
        session.close()
    return out


def wait_split(endpoint: str, ids: list[str], timeout: float = 15.0, prefix: str = proto.DEFAULT_PREFIX) -> dict[str, list[str]]:
    """Wait until the replicas ``ids`` own disjoint shard sets covering all 256; returns them."""
    end = time.monotonic() + timeout
    while True:
        shards = replica_shards(endpoint, ids, prefix)
        sets = [set(v) for v in shards.values()]
        if len(shards) == len(ids) and sum(map(len, sets)) == 256 and len(set().union(*sets)) == 256:
            return shards
        if time.monotonic() > end:
            raise RuntimeError(f"the replicas did not split the shards in time: {({k: len(v) for k, v in shards.items()})}")
        time.sleep(0.1)
