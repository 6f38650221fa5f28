"""``actprobe sim collect``: a dataset of policy rollouts in the sidecar's MCAP log format.

Each worker process runs its share of (task, seed) episodes with the chunk policy and writes
them through the sidecar's own writer (``actprobe.logs.writer.McapLog``), so the files are
exactly what a sidecar serving these episodes would have logged, and ``load_dataset(folder)``
(``actprobe train`` / ``actprobe bench``) reads them like any deployment log:

- ``/actprobe/episode`` start: task text, ``timeout`` (the budget in chunks), the stride, and
  ``meta`` = {sim task id, seed, policy, perturbation settings and what was applied (push step
  and force, object shift)};
- ``/actprobe/chunk``: every chunk with its stride ``s_k``. At step 0 the stride is the policy's
  s (what a thin client sends, and what the sidecar logs and computes ACM with), not the 0 that
  ``EpisodeResult.strides[0]`` holds;
- ``/actprobe/features`` (with ``--features``): the un-normalised [TCE, ACM, time] under the
  default feature variants, as a sidecar would log them;
- ``/actprobe/episode`` end: outcome ``success`` / ``failure`` from ``env._check_success()``,
  steps (chunks), reason ``end``, meta with env steps and wall time.

With ``--connect ENDPOINT`` the same episodes go through a running sidecar instead, as a
simulated fleet of ``--workers`` robots (``fleet.run_fleet``): the dataset is then the sidecar's
own log, scores and alerts included, wherever its ``--log-dir`` is.

An episode's records are written when it is over (the applied perturbations are only known
then), so a collection that is interrupted leaves complete episodes only. There is no sidecar in
the loop, hence no score or alert records. Workers write separate files
(``sim-w{N}-{UTC stamp}-{seq}.mcap``) into the output folder, plus ``collect.json`` (a summary).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .args import add_perturbation_arguments, add_policy_arguments, add_tasks_argument, perturbation_settings
from .fleet import FleetConfig, RobotsFailed, run_fleet
from .policy_files import policy_task_error
from ...models.progress import progress_bar
from .workers import map_in_processes, report_progress, single_threaded


def _worker(job: dict) -> list[dict]:
    single_threaded()
    from ...models.features import FeatureConfig, StreamingFeatures
    from ...logs.writer import McapLog
    from .flow_policy import FlowChunkPolicy
    from .rollout import EpisodeRunner, Perturbations
    from .tasks import get_task

    policy = FlowChunkPolicy.load(job["policy"] or None)
    runner = EpisodeRunner(policy, stride=job["stride"], horizon_scale=job.get("horizon_scale", 1.0))
    s = runner.stride
    robot = f"sim{job['worker']}"
    policy_name = str(job["policy"] or "default")
    rows = []
    with McapLog(job["out"], prefix=f"sim-w{job['worker']}") as log:
        for n, (task, seed) in enumerate(job["episodes"], 1):
            spec = get_task(task)
            stamps: list[int] = []

            def on_chunk(k, chunk, stride, stamps=stamps):
                stamps.append(time.time_ns())
                return False

            r = runner.run(task, seed, Perturbations(**job["perturbations"]), on_chunk=on_chunk)
            episode = f"{task}-{seed:06d}"
            timeout = runner.timeout_chunks(spec)
            meta = {"source": "actprobe sim collect", "sim_task": task, "seed": int(seed), "policy": policy_name,
                    "env": spec.env_name, "budget_steps": runner.budget(spec), "perturbations": r.perturbations}
            log.episode_start(robot, episode, spec.instruction, False, timeout, s, meta, stamps[0])
            feats = StreamingFeatures(FeatureConfig(), timeout) if job["features"] else None
            for k, (chunk, t_ns) in enumerate(zip(r.chunks, stamps)):
                stride = s if k == 0 else int(r.strides[k])
                log.chunk(robot, episode, k, chunk, stride, t_ns, False)
                if feats is not None:
                    f = feats.push(chunk, stride)
                    log.features(robot, episode, k, f[0], f[1], f[2])
            log.episode_end(robot, episode, r.outcome, len(r.chunks), None, False, None, "end",
                            {"env_steps": r.steps, "seconds": round(r.seconds, 3)}, spec.instruction)
            rows.append({"task": task, "seed": int(seed), "success": bool(r.success), "chunks": len(r.chunks),
                         "env_steps": r.steps, "seconds": round(r.seconds, 3)})
            report_progress(1)
    runner.close()
    return rows


def collect(tasks: list[str], episodes: int, out: str | Path, seed: int = 0, perturbations: dict | None = None,
            workers: int = 2, policy: str | None = None, stride: int | None = None, features: bool = False,
            horizon_scale: float = 1.0, progress: bool = True) -> dict:
    """Run ``episodes`` episodes per task (episode i of a task uses seed + i) into MCAP logs in
    ``out``; returns the summary also written to ``out/collect.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pert = perturbation_settings(**(perturbations or {}))
    eps = [(t, seed + i) for t in tasks for i in range(episodes)]
    workers = max(1, min(int(workers), len(eps)))
    jobs = [{"worker": w, "episodes": eps[w::workers], "out": str(out), "policy": policy, "stride": stride,
             "perturbations": pert, "features": features, "horizon_scale": horizon_scale}
            for w in range(workers)]
    t0 = time.time()
    with progress_bar(total=len(eps), desc="sim collect", unit="episode", quiet=not progress) as bar:
        parts = map_in_processes(_worker, jobs, on_progress=bar.update)
    rows = [r for p in parts for r in p]
    wall = time.time() - t0
    size = sum(f.stat().st_size for f in out.glob("*.mcap"))
    summary = _summary(tasks, rows, episodes=episodes, seed=seed, perturbations=pert, workers=workers,
                       policy=policy, stride=stride, features=features, wall=wall, mcap_bytes=size)
    (out / "collect.json").write_text(json.dumps({**summary, "episodes_run": rows}, indent=1) + "\n")
    return summary


def collect_through_sidecar(tasks: list[str], episodes: int, connect: str, out: str | Path, seed: int = 0,
                            perturbations: dict | None = None, workers: int = 2, policy: str | None = None,
                            stride: int | None = None, max_steps: int | None = None) -> dict:
    """The same (task, seed) episodes, streamed through the running sidecar at ``connect`` by a
    simulated fleet of ``workers`` robots: the dataset is that sidecar's own MCAP log (in its
    ``--log-dir``, with its scores and alerts too). Writes the summary to ``out/collect.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pert = perturbation_settings(**(perturbations or {}))
    eps = [[t, seed + i] for t in tasks for i in range(episodes)]
    workers = max(1, min(int(workers), len(eps)))
    cfg = FleetConfig(robots=workers, episodes=-(-len(eps) // workers), tasks=list(tasks), connect=connect,
                      policy=policy, stride=stride, perturbations=pert, max_steps=max_steps,
                      run_id="collect" + time.strftime("%m%d%H%M%S"), schedule=eps)
    t0 = time.time()
    errors: list[str] = []
    try:
        fleet_rows = run_fleet(cfg)
    except RobotsFailed as exc:  # the others' episodes are in the log: summed up, and the errors said
        fleet_rows, errors = exc.rows, exc.errors
    wall = time.time() - t0
    rows = [{**r, "success": r["outcome"] == "success"} for r in fleet_rows]
    summary = _summary(tasks, rows, episodes=episodes, seed=seed, perturbations=pert, workers=workers,
                       policy=policy, stride=stride, features=True, wall=wall, mcap_bytes=None)
    summary["sidecar"] = connect
    summary["robot_errors"] = errors
    (out / "collect.json").write_text(json.dumps({**summary, "episodes_run": rows}, indent=1) + "\n")
    return summary


def _summary(tasks, rows: list[dict], *, episodes: int, seed: int, perturbations: dict, workers: int,
             policy: str | None, stride: int | None, features: bool, wall: float, mcap_bytes: int | None) -> dict:
    def failed(r: dict) -> bool:  # through a sidecar an episode can also end "unknown" (capped)
        return not r["success"] and r.get("outcome", "failure") == "failure"

    per_task = {}
    for t in tasks:
        rs = [r for r in rows if r["task"] == t]
        ok = sum(r["success"] for r in rs)
        bad = sum(failed(r) for r in rs)
        per_task[t] = {"episodes": len(rs), "success": ok, "failure": bad, "unknown": len(rs) - ok - bad,
                       "failure_rate": round(bad / max(len(rs), 1), 4),
                       "mean_chunks": round(sum(r["chunks"] for r in rs) / max(len(rs), 1), 2)}
    return {"tasks": list(tasks), "episodes_per_task": episodes, "seed": seed, "perturbations": perturbations,
            "workers": workers, "policy": policy or "default", "stride": stride, "features": features,
            "episodes": len(rows), "failures": sum(failed(r) for r in rows),
            "chunks": sum(r["chunks"] for r in rows), "per_task": per_task, "wall_seconds": round(wall, 1),
            "mcap_bytes": mcap_bytes, "command": "actprobe " + " ".join(sys.argv[1:]) if len(sys.argv) > 1 else ""}


def cmd_collect(args) -> int:
    out = Path(args.out)
    pert = perturbation_settings(args)
    error = policy_task_error(args.policy, args.tasks)
    if error is not None:
        print(f"actprobe sim collect: {error}", file=sys.stderr)
        return 2
    if args.connect:
        print(f"collecting {args.episodes} episodes x {len(args.tasks)} tasks ({', '.join(args.tasks)}) through the "
              f"sidecar at {args.connect} ({args.workers} robots)", flush=True)
        try:
            s = collect_through_sidecar(args.tasks, args.episodes, args.connect, out, seed=args.seed, perturbations=pert,
                                        workers=args.workers, policy=args.policy, stride=args.stride,
                                        max_steps=args.max_steps)
        except RuntimeError as exc:
            print(f"actprobe sim collect: {exc}", file=sys.stderr)
            return 1
        _print_summary(s)
        print(f"the episodes are in the MCAP log of the sidecar at {args.connect} (its --log-dir); "
              f"summary in {out / 'collect.json'}")
        for error in s["robot_errors"]:
            print(f"actprobe sim collect: {error}", file=sys.stderr)
        return 1 if s["robot_errors"] else 0
    if args.max_steps:
        print("actprobe sim collect: --max-steps goes with --connect", file=sys.stderr)
        return 2
    if out.is_dir() and any(out.glob("*.mcap")) and not args.append:
        print(f"actprobe sim collect: {out} already holds .mcap logs; pass --append to add to them "
              f"(or choose another --out)", file=sys.stderr)
        return 2
    print(f"collecting {args.episodes} episodes x {len(args.tasks)} tasks ({', '.join(args.tasks)}) into {out} "
          f"({args.workers} process{'es' if args.workers != 1 else ''})", flush=True)
    s = collect(args.tasks, args.episodes, out, seed=args.seed, perturbations=pert, workers=args.workers,
                policy=args.policy, stride=args.stride, features=args.features, progress=not args.quiet)
    _print_summary(s)
    print(f"wrote {out} (load with actprobe.models.loaders.load_dataset; summary in {out / 'collect.json'})")
    return 0


def _print_summary(s: dict) -> None:
    print(f"{'task':>8} {'episodes':>8} {'failures':>8} {'fail %':>7} {'chunks':>7}")
    for t, r in s["per_task"].items():
        print(f"{t:>8} {r['episodes']:>8} {r['failure']:>8} {100 * r['failure_rate']:>6.0f}% {r['mean_chunks']:>7.1f}")
    print(f"{'all':>8} {s['episodes']:>8} {s['failures']:>8} {100 * s['failures'] / max(s['episodes'], 1):>6.0f}%   "
          f"{s['chunks']} chunks" + (f", {s['mcap_bytes'] / 1e6:.1f} MB" if s["mcap_bytes"] else "")
          + f", {s['wall_seconds']:.0f} s wall")


def register(sub) -> None:
    """Add ``sim collect`` to the ``actprobe sim`` subcommands."""
    p = sub.add_parser("collect", help="run policy episodes into MCAP logs (a dataset for actprobe train / bench)")
    add_tasks_argument(p)
    p.add_argument("--episodes", type=int, default=50, help="episodes per task")
    p.add_argument("--out", required=True, help="output folder for the .mcap files")
    p.add_argument("--seed", type=int, default=0, help="first episode seed (episode i of a task uses seed + i)")
    add_policy_arguments(p)
    p.add_argument("--workers", type=int, default=2, help="processes")
    add_perturbation_arguments(p)
    p.add_argument("--features", action="store_true", help="also log /actprobe/features (default variants)")
    p.add_argument("--append", action="store_true", help="add to a folder that already holds logs")
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="stream the episodes through the running sidecar at ENDPOINT instead (a fleet of --workers "
                        "robots): the dataset is that sidecar's own log; --out then receives collect.json only")
    p.add_argument("--max-steps", type=int, default=None, help="with --connect: cap every episode at this many env steps")
    p.set_defaults(func=cmd_collect)


def main(argv: list[str] | None = None) -> int:  # python -m actprobe.clients.sim.collect ...
    parser = argparse.ArgumentParser(prog="actprobe sim")
    register(parser.add_subparsers(dest="cmd", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
