"""``actprobe sim``: the simulated robosuite deployment.

- ``sim train-policy``: collect scripted-expert demos and train the flow-matching chunk policy;
  writes safetensors + JSON (default: the shipped policy's folder, in the actprobe-sim-policy
  distribution).
- ``sim rollout``: run episodes of the policy locally (no sidecar) and print success per task.
- ``sim collect``: run episodes into MCAP logs in the sidecar's format (a dataset; see collect.py).
- ``sim run``: the simulated fleet streaming to a sidecar (see fleet.py).
- ``sim early-stop-eval``: the same seeds with and without stopping on alert (see early_stop.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def _threads_one() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def _tasks_arg(value: str) -> list[str]:
    from .tasks import TASK_NAMES, get_task

    if value in ("all", ""):
        return list(TASK_NAMES)
    names = [v.strip() for v in value.split(",") if v.strip()]
    for n in names:
        try:
            get_task(n)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return names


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


def cmd_train_policy(args) -> int:
    _threads_one()
    from .demos import DemoSet, collect
    from .flow_policy import default_policy_dir
    from .train_policy import train

    t0 = time.time()
    if args.demos and os.path.exists(args.demos) and not args.recollect:
        print(f"loading demos from {args.demos}")
        ds, stats = DemoSet.load(args.demos), {}
    else:
        print(f"collecting expert demos ({args.demos_per_task or 'default counts'}) for {', '.join(args.tasks)} "
              f"({args.workers} processes)")
        ds, stats = collect(args.tasks, per_task=args.demos_per_task, seed=args.seed * 1000 + 1000,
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
    _threads_one()
    from .flow_policy import FlowChunkPolicy
    from .rollout import EpisodeRunner, Perturbations

    policy_dir, stride, pert, episodes = job
    policy = FlowChunkPolicy.load(policy_dir) if policy_dir else FlowChunkPolicy.load()
    runner = EpisodeRunner(policy, stride=stride)
    out = []
    for task, seed in episodes:
        r = runner.run(task, seed, Perturbations(**pert))
        out.append({"task": task, "seed": seed, "success": r.success, "steps": r.steps, "chunks": len(r.chunks),
                    "seconds": round(r.seconds, 2), "perturbations": r.perturbations})
    runner.close()
    return out


def cmd_rollout(args) -> int:
    from .workers import map_in_processes

    pert = {"obs_noise": args.obs_noise, "action_noise": args.action_noise, "push": args.push,
            "obj_shift": args.obj_shift}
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
    print(f"{'all':>8} {n:>8} {ok:>8} {100 * (1 - ok / n):>6.0f}%   ({wall:.0f} s wall, {workers} processes)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "episodes": rows, "perturbations": pert, "wall_seconds": wall}, f, indent=1)
    return 0


def register(subparsers) -> None:
    from .tasks import TASK_NAMES

    sim = subparsers.add_parser("sim", help="simulated robosuite deployment (policy, experts, fleet)")
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.set_defaults(func=lambda a: (sim.print_help(), 2)[1])

    tasks_help = f"comma-separated tasks or 'all' ({', '.join(TASK_NAMES)})"

    tp = sub.add_parser("train-policy", help="collect expert demos and train the flow-matching chunk policy")
    tp.add_argument("--tasks", type=_tasks_arg, default=list(TASK_NAMES), help=tasks_help)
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
    ro.add_argument("--tasks", type=_tasks_arg, default=list(TASK_NAMES), help=tasks_help)
    ro.add_argument("--episodes", type=int, default=5, help="episodes per task")
    ro.add_argument("--seed", type=int, default=0, help="first episode seed (episode i uses seed + i)")
    ro.add_argument("--policy", default=None, help="policy folder (default: the shipped one)")
    ro.add_argument("--stride", type=int, default=None, help="s (default: the policy's)")
    ro.add_argument("--workers", type=int, default=2)
    ro.add_argument("--obs-noise", type=float, default=0.0)
    ro.add_argument("--action-noise", type=float, default=0.0)
    ro.add_argument("--push", type=float, default=0.0, help="push force on the hand in N (0 = off)")
    ro.add_argument("--obj-shift", type=float, default=0.0, help="extra object x/y shift half-range in m")
    ro.add_argument("--json", default=None, help="write per-episode results here")
    ro.set_defaults(func=cmd_rollout)

    from .collect import register as register_collect

    register_collect(sub, _tasks_arg, tasks_help)

    from .fleet import register as register_fleet

    register_fleet(sub, _tasks_arg, tasks_help)

    from .early_stop import register as register_early_stop

    register_early_stop(sub, _tasks_arg, tasks_help)
