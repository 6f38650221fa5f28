"""``actprobe sim early-stop-eval``: what stopping on alert saves, on the simulated deployment.

The same (task, seed) episodes run twice through a sidecar, each in a ``ChunkEnv`` wrapped in the
client's ``EarlyStop``: once streamed but never cut (``stop=False``), once cut at the first alert.
The policy and the env are seeded, so an episode is the same in both passes until it is cut.
``early_stop_metrics`` pairs the passes: env steps saved per failed episode, the fraction of
successful episodes wrongly cut, env steps per success with and without stopping.
``counterfactual`` / ``sweep`` replay other thresholds on the full pass (``--sweep``: every
calibrated alpha of the model). Without ``--connect`` the command starts its own sidecar
(``local_sidecar``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ..early_stop import EarlyStop
from ..protocol import DEFAULT_PREFIX, ProtocolError, alerts
from .args import add_fleet_arguments, fleet_argument_error
from .chunk_env import ChunkEnv
from .local_sidecar import SidecarStartError, start_local_sidecar
from .policy_files import policy_task_error
from .tasks import TASK_NAMES, get_task, quiet_import_robosuite
from .workers import single_threaded


@dataclass
class EvalJob:
    task: str
    seeds: list[int]
    stop: bool
    connect: str
    robot: str
    policy: str | None = None
    stride: int | None = None
    max_steps: int | None = None
    prefix: str = DEFAULT_PREFIX
    reply_timeout: float = 10.0
    zenoh_config: str | None = None  # the robots' Zenoh config file, used as written


def _eval_worker(job: EvalJob) -> list[dict]:
    """Runs in a spawned process: one client, one env, the job's seeds in one auto-reset loop."""
    single_threaded()
    quiet_import_robosuite()
    import torch

    from ..client import ProbeClient
    from .flow_policy import FlowChunkPolicy

    policy = FlowChunkPolicy.load(job.policy or None)
    stride = int(job.stride or policy.cfg.stride)
    env = ChunkEnv(job.task, stride=stride, seed=job.seeds[0], max_steps=job.max_steps)
    rows: list[dict] = []
    with ProbeClient(job.connect or None, prefix=job.prefix, reply_timeout=job.reply_timeout,
                     zenoh_config_file=job.zenoh_config) as client:
        if not client.wait_for_sidecar(30):
            raise RuntimeError(f"no sidecar at {job.connect}")
        wrapped = EarlyStop(env, client, job.robot, stride=stride, stop=job.stop, autoreset=True, strict=True,
                            episode_prefix=f"{job.task}-s{job.seeds[0]}-{'stop' if job.stop else 'full'}-",
                            meta={"sim_task": job.task, "early_stop": job.stop})
        obs, info = wrapped.reset(seed=job.seeds[0])
        while True:
            seed = info["seed"]
            wrapped.autoreset = len(rows) + 1 < len(job.seeds)  # no extra episode after the last seed
            gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)  # as EpisodeRunner seeds its episodes
            steps, t0 = 0, time.time()
            trace: list[tuple[int, float]] = []  # (env steps before the chunk, p_max after it)
            while True:
                chunk = policy.sample(obs, job.task, gen).astype(np.float32)
                obs, reward, terminated, truncated, info = wrapped.step(chunk)
                last = info.get("final_info", info)
                trace.append((steps, float(last["actprobe"]["p_max"])))
                steps += int(last.get("env_steps", 0))
                if terminated or truncated:
                    break
            probe = last["actprobe"]
            rows.append({"task": job.task, "seed": seed, "stop": job.stop, "steps": steps,
                         "success": bool(last.get("is_success", False)), "cut": bool(probe["stopped"]),
                         # --max-steps ended it before the task's own budget: its outcome is not known
                         "capped": bool(last.get("capped", False)),
                         "chunks": probe["step"] + 1, "first_alert_step": probe["first_alert"],
                         "p_max": round(probe["p_max"], 5), "seconds": round(time.time() - t0, 2),
                         "tau": probe["tau"], "trace": trace})
            if len(rows) == len(job.seeds):
                break
            # auto-reset has started the next seed of the sequence (the job's seeds are consecutive)
        wrapped.close()
        client.flush()
    return rows


def early_stop_metrics(full: list[dict], stopped: list[dict]) -> dict:
    """Pair the two passes by (task, seed) and compute the three numbers. An episode that
    ``--max-steps`` ended before its task's budget (``capped``) is neither a failure nor a
    success: its outcome is unknown, as the sidecar's log has it (``unknown``)."""
    by = {(r["task"], r["seed"]): r for r in stopped}
    pairs = [(a, by[(a["task"], a["seed"])]) for a in full if (a["task"], a["seed"]) in by]
    known = [(a, b) for a, b in pairs if not a.get("capped")]
    fails = [(a, b) for a, b in known if not a["success"]]
    succ = [(a, b) for a, b in known if a["success"]]
    saved = [a["steps"] - b["steps"] for a, b in fails]
    n_succ_full = len(succ)
    n_succ_stop = sum(b["success"] and not b["cut"] for _, b in pairs)
    steps_full = sum(a["steps"] for a, _ in pairs)
    steps_stop = sum(b["steps"] for _, b in pairs)
    mismatched = [(a["task"], a["seed"]) for a, b in pairs if not b["cut"] and b["success"] != a["success"]]
    per_task = {}
    for t in sorted({a["task"] for a, _ in pairs}):
        tp = [(a, b) for a, b in known if a["task"] == t]
        tf = [a["steps"] - b["steps"] for a, b in tp if not a["success"]]
        ts = [(a, b) for a, b in tp if a["success"]]
        per_task[t] = {"episodes": sum(a["task"] == t for a, _ in pairs), "failures": len(tf), "successes": len(ts),
                       "steps_saved_per_failure": (sum(tf) / len(tf)) if tf else None,
                       "successes_cut": sum(b["cut"] for _, b in ts),
                       "failures_cut": sum(b["cut"] for a, b in tp if not a["success"])}
    return {
        "episodes": len(pairs),
        "unknown": len(pairs) - len(known),
        "failures": len(fails),
        "successes": n_succ_full,
        "failures_cut": sum(b["cut"] for _, b in fails),
        "steps_saved_per_failed_episode": (sum(saved) / len(saved)) if saved else None,
        "steps_per_failed_episode_full": (sum(a["steps"] for a, _ in fails) / len(fails)) if fails else None,
        "successes_wrongly_cut": sum(b["cut"] for _, b in succ),
        "fraction_successes_wrongly_cut": (sum(b["cut"] for _, b in succ) / n_succ_full) if n_succ_full else None,
        "env_steps_full": steps_full,
        "env_steps_with_stop": steps_stop,
        "successes_with_stop": n_succ_stop,
        "steps_per_success_full": (steps_full / n_succ_full) if n_succ_full else None,
        "steps_per_success_with_stop": (steps_stop / n_succ_stop) if n_succ_stop else None,
        "outcome_mismatches": mismatched,
        "per_task": per_task,
    }


def counterfactual(full: list[dict], tau: float | Mapping[str, float]) -> list[dict]:
    """What stopping at threshold ``tau`` (one for every task, or sim task -> its tau: a model
    calibrated per task) would have done to the full pass's episodes: an episode is cut before the
    first chunk whose p_max reaches its tau (the policy and the env are seeded, so the steps before
    it are the same). At the served taus (``served_taus``) this equals the real stopped pass."""
    out = []
    for r in full:
        t = tau[r["task"]] if isinstance(tau, Mapping) else tau
        cut_at = next((i for i, (_, pm) in enumerate(r["trace"]) if alerts(pm, t)), None)
        if cut_at is None:
            out.append({**r, "stop": True, "cut": False})
        else:
            out.append({**r, "stop": True, "cut": True, "success": False, "steps": r["trace"][cut_at][0]})
    return out


def served_taus(full: list[dict]) -> dict[str, float] | None:
    """Each sim task's tau as the sidecar served it (a score carries it); None if none was served."""
    taus = {r["task"]: r["tau"] for r in full if r.get("tau") is not None}
    return taus or None


def model_taus(model_dir: str | os.PathLike, tasks: list[str]) -> dict[str, dict[str, float]]:
    """alpha key -> {sim task: its tau} for every alpha the model was calibrated at, by the
    sidecar's own threshold rule (a task calibrated on its own successes has its own tau). An
    alpha that a task's own table lacks is left out: the sidecar refuses to serve it."""
    from ...models.calibrate import threshold

    meta = json.loads((Path(model_dir) / "model.json").read_text())
    tau, per_task = meta.get("tau", {}), meta.get("tau_per_task", {})
    out = {}
    for alpha in tau:
        try:
            out[alpha] = {t: threshold(tau, per_task, float(alpha), get_task(t).instruction) for t in tasks}
        except ValueError:  # not calibrated for one of the tasks at this alpha
            continue
    return out


def sweep(full: list[dict], taus: Mapping[str, float | Mapping[str, float]]) -> list[dict]:
    """The three numbers at every calibrated alpha of the model (from the full pass alone);
    ``taus``: alpha key -> a tau, or sim task -> tau (``model_taus``)."""
    rows = []
    for alpha, tau in sorted(taus.items(), key=lambda kv: float(kv[0])):
        m = early_stop_metrics(full, counterfactual(full, tau))
        rows.append({"alpha": float(alpha), "tau": dict(tau) if isinstance(tau, Mapping) else tau, **{k: m[k] for k in (
            "steps_saved_per_failed_episode", "failures_cut", "failures", "successes_wrongly_cut", "successes",
            "fraction_successes_wrongly_cut", "steps_per_success_full", "steps_per_success_with_stop")}})
    return rows


def _tau_text(tau: float | Mapping[str, float]) -> str:
    """One tau, or the range of the tasks' own."""
    if not isinstance(tau, Mapping):
        return f"{tau:.4f}"
    lo, hi = min(tau.values()), max(tau.values())
    return f"{lo:.4f}" if lo == hi else f"{lo:.3f}-{hi:.3f}"


def format_sweep(rows: list[dict]) -> str:
    out = [f"{'alpha':>6} {'tau':>11} {'saved/fail':>10} {'fails cut':>9} {'succ cut':>8} {'steps/succ':>10}"]
    for r in rows:
        out.append(f"{r['alpha']:>6.3f} {_tau_text(r['tau']):>11} {_fmt(r['steps_saved_per_failed_episode']):>10} "
                   f"{r['failures_cut']:>4}/{r['failures']:<4} {r['successes_wrongly_cut']:>3}/{r['successes']:<4} "
                   f"{_fmt(r['steps_per_success_with_stop']):>10}")
    out.append(f"(without early stop: {_fmt(rows[0]['steps_per_success_full']) if rows else 'n/a'} env steps per success)")
    return "\n".join(out)


def _fmt(x, spec: str = ".1f", none: str = "n/a") -> str:
    return none if x is None else format(x, spec)


def format_metrics(m: dict) -> str:
    out = [f"{m['episodes']} episode pairs (same seeds with and without early stop): "
           f"{m['failures']} failures, {m['successes']} successes"
           + (f", {m['unknown']} cut by --max-steps (outcome unknown)" if m.get("unknown") else "")]
    out.append(f"{'task':>8} {'eps':>4} {'fail':>5} {'succ':>5} {'saved/fail':>10} {'fails cut':>9} {'succ cut':>8}")
    for t, d in m["per_task"].items():
        out.append(f"{t:>8} {d['episodes']:>4} {d['failures']:>5} {d['successes']:>5} "
                   f"{_fmt(d['steps_saved_per_failure']):>10} {d['failures_cut']:>9} {d['successes_cut']:>8}")
    full = m["steps_per_failed_episode_full"]
    out.append(f"env steps saved per failed episode: {_fmt(m['steps_saved_per_failed_episode'])}"
               + (f" of {full:.1f} ({100 * m['steps_saved_per_failed_episode'] / full:.0f} %)" if full else "")
               + f"; failures cut {m['failures_cut']}/{m['failures']}")
    frac = m["fraction_successes_wrongly_cut"]
    out.append(f"successful episodes wrongly cut: {m['successes_wrongly_cut']}/{m['successes']}"
               + (f" ({100 * frac:.1f} %)" if frac is not None else ""))
    out.append(f"env steps per success: {_fmt(m['steps_per_success_full'])} without, "
               f"{_fmt(m['steps_per_success_with_stop'])} with early stop "
               f"({m['env_steps_full']} -> {m['env_steps_with_stop']} env steps, "
               f"{m['successes']} -> {m['successes_with_stop']} successes)")
    if m["outcome_mismatches"]:
        out.append(f"warning: {len(m['outcome_mismatches'])} uncut episodes ended differently in the two passes "
                   f"(not reproducible): {m['outcome_mismatches'][:5]}")
    return "\n".join(out)


def run_eval(tasks: list[str], episodes: int, seed: int, connect: str, workers: int = 2, policy: str | None = None,
             stride: int | None = None, max_steps: int | None = None, prefix: str = DEFAULT_PREFIX,
             reply_timeout: float = 10.0, batch: int = 5, progress: Callable[[str], None] | None = None,
             zenoh_config: str | None = None) -> tuple[list[dict], list[dict]]:
    """Both passes over ``episodes`` seeds per task; returns (full rows, stopped rows)."""
    import multiprocessing as mp

    jobs: list[EvalJob] = []
    n = 0
    for task in tasks:
        seeds = list(range(seed, seed + episodes))
        for i in range(0, len(seeds), batch):
            for stop in (False, True):
                jobs.append(EvalJob(task, seeds[i:i + batch], stop, connect, f"eval-{n}", policy, stride, max_steps,
                                    prefix, reply_timeout, zenoh_config))
                n += 1
    rows: list[dict] = []
    workers = max(1, min(workers, len(jobs)))
    with mp.get_context("spawn").Pool(workers, maxtasksperchild=4) as pool:
        for part in pool.imap_unordered(_eval_worker, jobs):
            rows.extend(part)
            if progress:
                progress(part)
    full = sorted((r for r in rows if not r["stop"]), key=lambda r: (r["task"], r["seed"]))
    cut = sorted((r for r in rows if r["stop"]), key=lambda r: (r["task"], r["seed"]))
    return full, cut


def cmd_early_stop_eval(args) -> int:
    tasks = list(args.tasks or TASK_NAMES)
    error = fleet_argument_error(args)
    if error is None and args.sweep and (args.connect or args.zenoh_config):
        error = "--sweep replays the calibrated taus of the model it serves itself: not with --connect/--zenoh-config"
    if error is None:
        error = policy_task_error(args.policy, tasks)
    if error is not None:
        print(f"actprobe sim early-stop-eval: {error}", file=sys.stderr)
        return 2
    stamp = time.strftime("%Y%m%d-%H%M%S")
    sidecar = None
    log_dir = None
    t0 = time.time()
    try:
        if args.connect or args.zenoh_config:
            connect = args.connect or ""
        else:
            log_dir = args.log_dir or os.path.join("runs", f"early-stop-{stamp}", "logs")
            try:
                sidecar = start_local_sidecar(args.model, log_dir, args.alpha, prefix=args.prefix)
            except FileNotFoundError as exc:
                print(f"actprobe sim early-stop-eval: {exc}", file=sys.stderr)
                return 2
            except SidecarStartError as exc:
                print(f"actprobe sim early-stop-eval: {exc}", file=sys.stderr)
                return 1
            connect = sidecar.endpoint
            print(sidecar.banner, flush=True)
        print(f"early-stop eval: {len(tasks)} tasks x {args.episodes} seeds from {args.seed}, twice "
              f"(without / with stopping on alert), {args.workers} processes", flush=True)

        def progress(part):
            r0 = part[0]
            ok = sum(r["success"] for r in part)
            cut = sum(r["cut"] for r in part)
            print(f"  {r0['task']:<7} seeds {r0['seed']}-{part[-1]['seed']} {'stop' if r0['stop'] else 'full'}: "
                  f"{ok} success, {cut} cut, {sum(r['steps'] for r in part)} env steps", flush=True)

        try:
            full, cut = run_eval(tasks, args.episodes, args.seed, connect, workers=args.workers, policy=args.policy,
                                 stride=args.stride, max_steps=args.max_steps, prefix=args.prefix,
                                 reply_timeout=args.reply_timeout, progress=progress, zenoh_config=args.zenoh_config)
        except (RuntimeError, TimeoutError, ConnectionError, ProtocolError) as exc:  # no sidecar, a refused chunk
            print(f"actprobe sim early-stop-eval: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
    finally:
        if sidecar is not None:
            sidecar.stop()
    m = early_stop_metrics(full, cut)
    m["wall_seconds"] = round(time.time() - t0, 1)
    print(format_metrics(m), flush=True)
    served = served_taus(full)
    if served is not None:  # the real stopped pass against its replay from the full pass (they must agree)
        cf = early_stop_metrics(full, counterfactual(full, served))
        m["counterfactual_at_served_tau"] = {k: cf[k] for k in ("steps_saved_per_failed_episode",
                                                                 "successes_wrongly_cut", "failures_cut")}
    sweep_rows = None
    if args.sweep:
        taus = model_taus(sidecar.model, tasks)
        sweep_rows = sweep(full, taus)
        print("\nthe same numbers at every calibrated alpha (replayed from the full pass):")
        print(format_sweep(sweep_rows), flush=True)
        left_out = sorted(set(json.loads((Path(sidecar.model) / "model.json").read_text()).get("tau", {})) - set(taus))
        if left_out:
            print(f"(left out: alpha {', '.join(left_out)}, at which a task's own taus were not calibrated)", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"metrics": m, "full": full, "with_stop": cut, "tasks": tasks, "seed": args.seed,
                       "episodes": args.episodes, "model": sidecar.model if sidecar else None,
                       "alpha": args.alpha, "banner": sidecar.banner if sidecar else None, "log_dir": log_dir,
                       "sweep": sweep_rows}, f, indent=1)
    return 0


def register(sub) -> None:
    """Add ``sim early-stop-eval`` to the ``actprobe sim`` subcommands."""
    p = sub.add_parser("early-stop-eval", help="the same seeds with and without stopping on alert: steps saved, "
                                               "successes wrongly cut, steps per success")
    p.add_argument("--episodes", type=int, default=10, help="seeds per task (default 10)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--sweep", action="store_true",
                   help="also print the numbers at every calibrated alpha, replayed from the full pass")
    add_fleet_arguments(p, perturbations=False, log_dir_default="early-stop")
    p.set_defaults(func=cmd_early_stop_eval)
