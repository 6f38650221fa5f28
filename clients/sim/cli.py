"""``actprobe sim``: the simulated robosuite deployment.

- ``sim train-policy``: collect scripted-expert demos and train the flow-matching chunk policy;
  writes safetensors + JSON (default: the shipped policy's folder, in the actprobe-sim-policy
  distribution).
- ``sim rollout``: run episodes of the policy locally (no sidecar) and print success per task.
- ``sim run``: the simulated fleet streaming to a sidecar, started here unless ``--connect``
  (``fleet`` runs the robots, ``fleet_view`` shows them, ``fleet_report`` sums them up).
- ``sim collect``: run episodes into MCAP logs in the sidecar's format (a dataset; see collect.py).
- ``sim early-stop-eval``: the same seeds with and without stopping on alert (see early_stop_eval.py).

The flags they share are in ``args``; this module registers every sim command and defines the
first three. Nothing here imports torch or robosuite until a command runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from . import collect, early_stop_eval
from .args import (add_fleet_arguments, add_perturbation_arguments, add_policy_arguments, add_tasks_argument,
                   fleet_argument_error, perturbation_settings)
from .fleet import FleetConfig, FleetInterrupted, RobotsFailed, run_fleet
from .fleet_report import fleet_document, format_summary, mcap_files, summarize
from .local_sidecar import start_local_sidecar
from .policy_files import policy_task_error
from .workers import map_in_processes, single_threaded


def _demo_counts(value: str):
    """'30' (every task) or 'lift=3,stack=25' (others keep their defaults)."""
    if value in (None, "", "default"):
        return None
    if "=" not in value:
        return int(value)
    out = {}
    for kv in value.split(","):
        k, v = kv.split("=")
        out[k.strip()] = int(v)
    return out


def cmd_train_policy(args: argparse.Namespace) -> int:
    single_threaded()
    from .demos import DemoSet
    from .demos import collect as collect_demos
    from .flow_policy import default_policy_dir
    from .train_policy import train

    t0 = time.time()
    if args.demos and os.path.exists(args.demos) and not args.recollect:
        print(f"loading demos from {args.demos}")
        ds, stats = DemoSet.load(args.demos), {}
    else:
        print(f"collecting expert demos ({args.demos_per_task or 'default counts'}) for {', '.join(args.tasks)} "
              f"({args.workers} process{'es' if args.workers != 1 else ''})")
        ds, stats = collect_demos(args.tasks, per_task=args.demos_per_task, seed=args.seed * 1000 + 1000,
                            exec_noise=args.exec_noise, workers=args.workers)
        if args.demos:
            ds.save(args.demos)
            print(f"saved demos to {args.demos}")
    t_demos = time.time() - t0
    print(f"{len(ds.obs)} samples from {len(set(ds.episode.tolist()))} demos in {t_demos:.0f} s; training")
    policy = train(ds, horizon=args.horizon, stride=args.stride, hidden=args.hidden, depth=args.depth,
                   steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed)
    policy.cfg.train.update({"demo_stats": stats, "demo_seconds": round(t_demos, 1), "exec_noise": args.exec_noise,
                             "demos_per_task": args.demos_per_task,
                             "command": "actprobe sim " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else ""})
    out = args.out or str(default_policy_dir())
    policy.save(out)
    size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out))
    print(f"policy: {policy.n_params():,} parameters, {size / 1e6:.2f} MB in {out} "
          f"(total {time.time() - t0:.0f} s)")
    return 0


def _rollout_worker(job) -> list[dict]:
    single_threaded()
    from .flow_policy import FlowChunkPolicy
    from .rollout import EpisodeRunner, Perturbations

    policy_dir, stride, pert, episodes = job
    policy = FlowChunkPolicy.load(policy_dir or None)
    runner = EpisodeRunner(policy, stride=stride)
    out = []
    for task, seed in episodes:
        r = runner.run(task, seed, Perturbations(**pert))
        out.append({"task": task, "seed": seed, "success": r.success, "steps": r.steps, "chunks": len(r.chunks),
                    "seconds": round(r.seconds, 2), "perturbations": r.perturbations})
    runner.close()
    return out


def require_robosuite() -> None:
    """Fail in one line before anything starts when the sim extra is missing (``actprobe.cli``
    names the extra): otherwise ``sim run`` started a sidecar, and each robot process failed."""
    if importlib.util.find_spec("robosuite") is None:
        raise ModuleNotFoundError("No module named 'robosuite'", name="robosuite")


def cmd_rollout(args: argparse.Namespace) -> int:
    require_robosuite()
    error = policy_task_error(args.policy, args.tasks)
    if error is not None:
        print(f"actprobe sim rollout: {error}", file=sys.stderr)
        return 2
    pert = perturbation_settings(args)
    episodes = [(t, args.seed + i) for t in args.tasks for i in range(args.episodes)]
    workers = max(1, min(args.workers, len(episodes)))
    jobs = [(args.policy, args.stride, pert, episodes[w::workers]) for w in range(workers)]
    t0 = time.time()
    parts = map_in_processes(_rollout_worker, jobs)
    rows = [r for p in parts for r in p]
    wall = time.time() - t0
    print(f"{'task':>8} {'episodes':>8} {'success':>8} {'fail %':>7} {'steps':>6} {'s/ep':>5}")
    summary = {}
    for t in args.tasks:
        rs = [r for r in rows if r["task"] == t]
        ok = sum(r["success"] for r in rs)
        summary[t] = {"episodes": len(rs), "success": ok, "success_rate": ok / len(rs),
                      "mean_steps": sum(r["steps"] for r in rs) / len(rs),
                      "mean_seconds": sum(r["seconds"] for r in rs) / len(rs)}
        s = summary[t]
        print(f"{t:>8} {len(rs):>8} {ok:>8} {100 * (1 - s['success_rate']):>6.0f}% {s['mean_steps']:>6.0f} "
              f"{s['mean_seconds']:>5.1f}")
    n = len(rows)
    ok = sum(r["success"] for r in rows)
    print(f"{'all':>8} {n:>8} {ok:>8} {100 * (1 - ok / n):>6.0f}%   ({wall:.0f} s wall, {workers} process{'es' if workers != 1 else ''})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "episodes": rows, "perturbations": pert, "wall_seconds": wall}, f, indent=1)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """``sim run``: start a sidecar unless ``--connect``, run the fleet, print and write the report."""
    require_robosuite()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cfg = FleetConfig(robots=args.robots, episodes=args.episodes, tasks=list(args.tasks or []), seed=args.seed,
                      stop_on_alert=args.stop_on_alert, max_steps=args.max_steps, policy=args.policy, stride=args.stride,
                      perturbations=perturbation_settings(args),
                      prefix=args.prefix, reply_timeout=args.reply_timeout, run_id=stamp.replace("-", "")[4:])
    error = ("--robots and --episodes must be >= 1" if cfg.robots < 1 or cfg.episodes < 1 else
             fleet_argument_error(args) or policy_task_error(args.policy, cfg.task_list()))
    if error is not None:
        print(f"actprobe sim run: {error}", file=sys.stderr)
        return 2
    sidecar = None
    log_dir = None
    failed: list[str] = []
    t0 = time.time()
    try:
        if args.connect or args.zenoh_config:
            cfg.connect, cfg.zenoh_config = args.connect or "", args.zenoh_config
            log_dir = args.log_dir  # where that sidecar logs, if the user says so: its files are listed
            print(f"fleet of {cfg.robots} robots -> sidecar at {cfg.connect or 'the endpoints of ' + cfg.zenoh_config}",
                  flush=True)
        else:
            log_dir = args.log_dir or os.path.join("runs", f"demo-{stamp}", "logs")
            try:
                sidecar = start_local_sidecar(args.model, log_dir, args.alpha, say="starting the sidecar",
                                              prefix=args.prefix)
            except FileNotFoundError as exc:
                print(f"actprobe sim run: {exc}", file=sys.stderr)
                return 2
            cfg.connect = sidecar.endpoint
            print(sidecar.banner, flush=True)
            print(f"fleet of {cfg.robots} robots x {cfg.episodes} episodes "
                  f"({', '.join(cfg.task_list())}){', stopping on alert' if cfg.stop_on_alert else ''}", flush=True)
        rows, interrupted = run_fleet(cfg), False
    except FleetInterrupted as exc:  # the summary and --json still cover the finished episodes
        rows, interrupted = exc.rows, True
    except RobotsFailed as exc:  # so do they when a robot failed; the exit code says so
        rows, interrupted, failed = exc.rows, False, exc.errors
    except RuntimeError as exc:  # the sidecar did not start (SidecarStartError), or no robot ran
        print(f"actprobe sim run: {exc}", file=sys.stderr)
        return 1
    finally:
        if sidecar is not None:
            sidecar.stop()
    wall = time.time() - t0
    summary = summarize(rows, cfg.task_list())
    files = mcap_files(log_dir) if sidecar is not None or args.log_dir else []
    if interrupted:
        print(f"\ninterrupted: the summary covers the {len(rows)} episodes that had finished", flush=True)
    for error in failed:
        print(f"actprobe sim run: {error}", file=sys.stderr)
    if failed:
        print(f"\n{len(failed)} robot(s) failed: the summary covers the {len(rows)} episodes that had finished",
              flush=True)
    print(format_summary(summary, files, log_dir, wall, cfg.robots, args.connect), flush=True)
    if args.json:
        doc = fleet_document(rows, summary, wall=wall, interrupted=interrupted, log_dir=log_dir, log_files=files,
                             sidecar=cfg.connect, config=asdict(cfg))
        doc["robot_errors"] = failed
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
    return 130 if interrupted else 1 if failed else 0


def register(subparsers) -> None:
    """Add ``actprobe sim`` and its subcommands."""
    sim = subparsers.add_parser("sim", help="simulated robosuite deployment (policy, experts, fleet)")
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.set_defaults(func=lambda a: (sim.print_help(), 2)[1])

    tp = sub.add_parser("train-policy", help="collect expert demos and train the flow-matching chunk policy")
    add_tasks_argument(tp)
    tp.add_argument("--demos-per-task", type=_demo_counts, default=None,
                    help="N for every task, or task=N,... (default: each task's tuned count)")
    tp.add_argument("--exec-noise", type=float, default=0.1, help="std of noise executed (not recorded) in demos")
    tp.add_argument("--demos", default=None, help="npz to cache demos in (reused if it exists)")
    tp.add_argument("--recollect", action="store_true", help="collect even if --demos exists")
    tp.add_argument("--horizon", type=int, default=16, help="H, actions per chunk")
    tp.add_argument("--stride", type=int, default=8, help="s, actions executed per chunk (default for rollouts)")
    tp.add_argument("--hidden", type=int, default=256)
    tp.add_argument("--depth", type=int, default=3)
    tp.add_argument("--steps", type=int, default=4000, help="optimiser steps")
    tp.add_argument("--batch", type=int, default=256)
    tp.add_argument("--lr", type=float, default=1e-3)
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--workers", type=int, default=2, help="processes for demo collection")
    tp.add_argument("--out", default=None, help="output folder (default: the shipped policy folder)")
    tp.set_defaults(func=cmd_train_policy)

    ro = sub.add_parser("rollout", help="run policy episodes locally and print success per task")
    add_tasks_argument(ro)
    ro.add_argument("--episodes", type=int, default=5, help="episodes per task")
    ro.add_argument("--seed", type=int, default=0, help="first episode seed (episode i uses seed + i)")
    add_policy_arguments(ro)
    ro.add_argument("--workers", type=int, default=2)
    add_perturbation_arguments(ro)
    ro.add_argument("--json", default=None, help="write per-episode results here")
    ro.set_defaults(func=cmd_rollout)

    collect.register(sub)

    run = sub.add_parser("run", help="simulated fleet: N robots streaming chunks to a sidecar, live scores and alerts",
                         description="N robots, each in its own process with its own robosuite env and the shipped "
                                     "flow policy, stream every chunk to the sidecar (one is started here unless "
                                     "--connect) and report their outcomes; live table and a summary at the end.")
    run.add_argument("--robots", type=int, default=2, help="robot processes (default 2)")
    run.add_argument("--episodes", type=int, default=3, help="episodes per robot (default 3)")
    run.add_argument("--stop-on-alert", action="store_true",
                     help="stop an episode at its first alert (ends as 'unknown' with meta stopped_on_alert)")
    add_fleet_arguments(run)
    run.set_defaults(func=cmd_run)

    early_stop_eval.register(sub)
