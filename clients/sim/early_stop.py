"""Early termination for RL-style rollouts of a chunk policy.

``EarlyStop(env, client, robot=..., task=...)`` wraps a *chunk-policy environment* (an env whose
action is a whole chunk, H x D, of which it executes the first s actions) in the gymnasium API,
without depending on gymnasium:

- ``reset(seed=None, options=None) -> (obs, info)``;
- ``step(chunk) -> (obs, reward, terminated, truncated, info)``.

Every chunk goes to the sidecar before it is executed. When the sidecar alerts (p_max >= tau),
the chunk is *not* executed and the step returns ``truncated=True`` (a time-limit-style cut: the
episode did not reach a terminal state, so value bootstrapping stays valid), with
``info["actprobe"]`` = ``{"step", "p", "p_max", "tau", "alert", "stopped": True}``. The sidecar
episode then ends as ``unknown`` with meta ``{"stopped_on_alert": true}``: the true outcome of a
cut episode is not known. An episode that runs to its end is closed with ``success`` or
``failure`` (from ``info["is_success"]`` / ``info["success"]``).

With ``autoreset=True`` (default) a finished episode (terminated or truncated, by the env or by
an alert) is reset inside the same ``step`` call, like gymnasium's ``AutoResetWrapper``: the
returned ``obs`` is the new episode's first observation, the last observation is in
``info["final_observation"]`` and the last step's info in ``info["final_info"]``.
``stop=False`` streams and reports the scores but never cuts (the baseline of an evaluation).
If no score comes (the sidecar is gone or refused the chunk), the chunk is executed anyway and
``info["actprobe"]["error"]`` says why, unless ``strict=True`` (then the ProbeError/ProbeTimeout
is raised, as ``sim early-stop-eval`` wants).

``ChunkEnv(task)`` is the robosuite task of the simulated deployment as such an environment
(obs = the policy's observation vector; reward 1 on success; terminated on success; truncated at
the task's budget). ``actprobe sim early-stop-eval`` runs the same seeds with and without
stopping and reports env steps saved per failed episode, the fraction of successful episodes
wrongly cut, and env steps per success.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..client import ProbeError, ProbeTimeout
from .tasks import quiet_import_robosuite


# ---- a robosuite task as a chunk-level environment ----------------------------------------------
class ChunkEnv:
    """A sim task whose action is a chunk (H x 7); ``step`` executes its first ``stride`` actions.

    ``reset(seed)`` seeds the initial state; ``reset()`` without a seed takes the next seed of the
    sequence started at ``seed`` (so auto-reset rollouts are reproducible)."""

    def __init__(self, task: str, stride: int = 8, seed: int = 0, max_steps: int | None = None):
        from .tasks import get_task, make_env

        self.spec = get_task(task)
        self.task = self.spec.name
        self.instruction = self.spec.instruction
        self.stride = int(stride)
        self.budget = min(self.spec.horizon, int(max_steps)) if max_steps else self.spec.horizon
        self.env = make_env(self.spec)
        self._next_seed = int(seed)
        self.seed: int | None = None
        self.t = 0
        self._obs = None

    @property
    def timeout_chunks(self) -> int:
        return -(-self.budget // self.stride)

    def reset(self, seed: int | None = None, options: dict | None = None):
        from .tasks import seed_env

        self.seed = self._next_seed if seed is None else int(seed)
        self._next_seed = self.seed + 1
        seed_env(self.env, self.seed)
        self._obs = self.env.reset()
        self.t = 0
        return self.spec.obs_vector(self._obs), {"seed": self.seed, "task": self.task}

    def step(self, chunk):
        chunk = np.asarray(chunk, dtype=np.float64)
        success = False
        n = 0
        for a in chunk[: self.stride]:
            self._obs, _, _, _ = self.env.step(np.clip(a, -1.0, 1.0))
            self.t += 1
            n += 1
            if self.env._check_success():
                success = True
                break
            if self.t >= self.budget:
                break
        truncated = not success and self.t >= self.budget
        info = {"is_success": success, "env_steps": n, "t": self.t, "seed": self.seed,
                # cut by max_steps before the task's own budget: the outcome is not known
                "capped": truncated and self.budget < self.spec.horizon}
        return self.spec.obs_vector(self._obs), float(success), success, truncated, info

    def close(self) -> None:
        self.env.close()


# ---- the wrapper --------------------------------------------------------------------------------
def _default_outcome(terminated: bool, truncated: bool, info: dict) -> str:
    if info.get("capped"):
        return "unknown"
    ok = info.get("is_success", info.get("success"))
    if ok is None:
        return "unknown"
    return "success" if ok else "failure"


class EarlyStop:
    """Stream each chunk to the sidecar; cut the episode (``truncated=True``) when it alerts."""

    def __init__(self, env, client, robot: str, task: str | None = None, *, task_embedding=None,
                 stride: int | None = None, timeout: int | None = None, stop: bool = True, autoreset: bool = True,
                 episode_prefix: str = "ep", meta: dict | None = None, reply_timeout: float | None = None,
                 outcome: Callable[[bool, bool, dict], str] = _default_outcome, strict: bool = False):
        self.env, self.client, self.robot = env, client, robot
        # strict=False: when no score comes (sidecar gone, chunk refused) the rollout goes on
        # unmonitored and info["actprobe"]["error"] says why; a monitor must not crash training.
        # After a timeout the rest of that episode is not sent (each send would wait again).
        self.strict = bool(strict)
        self._unscored = False
        self.task = task if task is not None else getattr(env, "instruction", None)
        self.task_embedding = task_embedding
        self.stride = int(stride if stride is not None else getattr(env, "stride", 1))
        self.timeout = timeout if timeout is not None else getattr(env, "timeout_chunks", None)
        self.stop, self.autoreset = bool(stop), bool(autoreset)
        self.episode_prefix, self.meta, self.reply_timeout = episode_prefix, dict(meta or {}), reply_timeout
        self.outcome = outcome
        self.episodes = 0  # episodes started
        self.ep = None  # the open sidecar episode
        self._obs = None
        self._reset_info: dict = {}
        self.k = 0  # chunks sent in this episode
        self.first_alert: int | None = None
        self.env_steps = 0  # env steps of this episode

    def __getattr__(self, name: str) -> Any:  # everything else comes from the wrapped env
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)

    # -- episodes ------------------------------------------------------------------------------
    def _open(self, info: dict) -> None:
        name = f"{self.episode_prefix}{self.episodes:05d}"
        self.episodes += 1
        meta = {**self.meta, **{k: v for k, v in info.items() if isinstance(v, (str, int, float, bool))}}
        self.ep = self.client.episode(self.robot, name, task=self.task, task_embedding=self.task_embedding,
                                      stride=self.stride, timeout=self.timeout, meta=meta,
                                      reply_timeout=self.reply_timeout)
        self.k, self.first_alert, self.env_steps = 0, None, 0
        self._unscored = False

    def _close(self, outcome: str, meta: dict | None = None) -> None:
        if self.ep is not None:
            self.ep.end(outcome, {**(meta or {}), "env_steps": self.env_steps})
            self.ep = None

    def reset(self, seed: int | None = None, options: dict | None = None):
        if self.ep is not None:  # reset in the middle of an episode: its outcome is not known
            self._close("unknown", {"reset": True})
        obs, info = self.env.reset(seed=seed, options=options)
        self._open(info)
        self._obs, self._reset_info = obs, info
        return obs, info

    def step(self, chunk):
        if self.ep is None:
            raise RuntimeError("call reset() before step()")
        k = self.k
        self.k += 1
        sc, error = None, "not scored: no sidecar answered earlier in this episode" if self._unscored else None
        if not self._unscored:
            try:
                sc = self.ep.score(chunk, stride=self.stride)
            except (ProbeTimeout, ProbeError) as exc:
                if self.strict:
                    raise
                error = f"{type(exc).__name__}: {exc}"
                self._unscored = isinstance(exc, ProbeTimeout)
        if sc is None:
            probe = {"step": k, "error": error, "alert": False, "first_alert": self.first_alert, "stopped": False}
        else:
            if sc.alert and self.first_alert is None:
                self.first_alert = k
            probe = {"step": k, "p": sc.p, "p_max": sc.p_max, "tau": sc.tau, "alert": sc.alert,
                     "first_alert": self.first_alert, "stopped": False}
        if self.stop and sc is not None and sc.alert:
            probe["stopped"] = True
            obs, reward, terminated, truncated = self._obs, 0.0, False, True
            info = {"actprobe": probe, "env_steps": 0, "stopped_on_alert": True}
            self._close("unknown", {"stopped_on_alert": True, "stop_step": k})
        else:
            obs, reward, terminated, truncated, info = self.env.step(chunk)
            info = {**info, "actprobe": probe}
            self.env_steps += int(info.get("env_steps", self.stride))
            self._obs = obs
            if terminated or truncated:
                self._close(self.outcome(terminated, truncated, info))
        if self.autoreset and (terminated or truncated):
            final_obs, final_info = obs, info
            obs, reset_info = self.reset()
            info = {**reset_info, "final_observation": final_obs, "final_info": final_info,
                    "actprobe": probe, "episode_done": True}
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        self._close("aborted", {"closed": True})
        if hasattr(self.env, "close"):
            self.env.close()


# ---- evaluation: the same seeds with and without stopping ---------------------------------------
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
    prefix: str = "actprobe"
    reply_timeout: float = 10.0


def _eval_worker(job: EvalJob) -> list[dict]:
    """Runs in a spawned process: one client, one env, the job's seeds in one auto-reset loop."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    quiet_import_robosuite()
    from ..client import ProbeClient
    from .flow_policy import FlowChunkPolicy

    policy = FlowChunkPolicy.load(job.policy) if job.policy else FlowChunkPolicy.load()
    stride = int(job.stride or policy.cfg.stride)
    env = ChunkEnv(job.task, stride=stride, seed=job.seeds[0], max_steps=job.max_steps)
    rows: list[dict] = []
    with ProbeClient(job.connect, prefix=job.prefix, reply_timeout=job.reply_timeout) as client:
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
    """Pair the two passes by (task, seed) and compute the three numbers."""
    by = {(r["task"], r["seed"]): r for r in stopped}
    pairs = [(a, by[(a["task"], a["seed"])]) for a in full if (a["task"], a["seed"]) in by]
    fails = [(a, b) for a, b in pairs if not a["success"]]
    succ = [(a, b) for a, b in pairs if a["success"]]
    saved = [a["steps"] - b["steps"] for a, b in fails]
    n_succ_full = len(succ)
    n_succ_stop = sum(b["success"] and not b["cut"] for _, b in pairs)
    steps_full = sum(a["steps"] for a, _ in pairs)
    steps_stop = sum(b["steps"] for _, b in pairs)
    mismatched = [(a["task"], a["seed"]) for a, b in pairs if not b["cut"] and b["success"] != a["success"]]
    per_task = {}
    for t in sorted({a["task"] for a, _ in pairs}):
        tp = [(a, b) for a, b in pairs if a["task"] == t]
        tf = [a["steps"] - b["steps"] for a, b in tp if not a["success"]]
        ts = [(a, b) for a, b in tp if a["success"]]
        per_task[t] = {"episodes": len(tp), "failures": len(tf), "successes": len(ts),
                       "steps_saved_per_failure": (sum(tf) / len(tf)) if tf else None,
                       "successes_cut": sum(b["cut"] for _, b in ts),
                       "failures_cut": sum(b["cut"] for a, b in tp if not a["success"])}
    return {
        "episodes": len(pairs),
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


def counterfactual(full: list[dict], tau: float) -> list[dict]:
    """What stopping at threshold ``tau`` would have done to the full pass's episodes: an episode
    is cut before the first chunk whose p_max reaches tau (the policy and the env are seeded, so
    the steps before it are the same). At the served tau this equals the real stopped pass."""
    out = []
    for r in full:
        cut_at = next((i for i, (_, pm) in enumerate(r["trace"]) if pm >= tau), None)
        if cut_at is None:
            out.append({**r, "stop": True, "cut": False})
        else:
            out.append({**r, "stop": True, "cut": True, "success": False, "steps": r["trace"][cut_at][0]})
    return out


def sweep(full: list[dict], taus: dict[str, float]) -> list[dict]:
    """The three numbers at every calibrated alpha of the model (from the full pass alone)."""
    rows = []
    for alpha, tau in sorted(taus.items(), key=lambda kv: float(kv[0])):
        m = early_stop_metrics(full, counterfactual(full, tau))
        rows.append({"alpha": float(alpha), "tau": tau, **{k: m[k] for k in (
            "steps_saved_per_failed_episode", "failures_cut", "failures", "successes_wrongly_cut", "successes",
            "fraction_successes_wrongly_cut", "steps_per_success_full", "steps_per_success_with_stop")}})
    return rows


def format_sweep(rows: list[dict]) -> str:
    out = [f"{'alpha':>6} {'tau':>7} {'saved/fail':>10} {'fails cut':>9} {'succ cut':>8} {'steps/succ':>10}"]
    for r in rows:
        out.append(f"{r['alpha']:>6.3f} {r['tau']:>7.4f} {_fmt(r['steps_saved_per_failed_episode']):>10} "
                   f"{r['failures_cut']:>4}/{r['failures']:<4} {r['successes_wrongly_cut']:>3}/{r['successes']:<4} "
                   f"{_fmt(r['steps_per_success_with_stop']):>10}")
    out.append(f"(without early stop: {_fmt(rows[0]['steps_per_success_full']) if rows else 'n/a'} env steps per success)")
    return "\n".join(out)


def _fmt(x, spec: str = ".1f", none: str = "n/a") -> str:
    return none if x is None else format(x, spec)


def format_metrics(m: dict) -> str:
    out = [f"{m['episodes']} episode pairs (same seeds with and without early stop): "
           f"{m['failures']} failures, {m['successes']} successes"]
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
             stride: int | None = None, max_steps: int | None = None, prefix: str = "actprobe",
             reply_timeout: float = 10.0, batch: int = 5, progress=None) -> tuple[list[dict], list[dict]]:
    """Both passes over ``episodes`` seeds per task; returns (full rows, stopped rows)."""
    import multiprocessing as mp

    jobs: list[EvalJob] = []
    n = 0
    for task in tasks:
        seeds = list(range(seed, seed + episodes))
        for i in range(0, len(seeds), batch):
            for stop in (False, True):
                jobs.append(EvalJob(task, seeds[i:i + batch], stop, connect, f"eval-{n}", policy, stride, max_steps,
                                    prefix, reply_timeout))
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
    from .fleet import start_local_sidecar
    from .tasks import TASK_NAMES

    tasks = list(args.tasks or TASK_NAMES)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    sidecar = None
    log_dir = None
    t0 = time.time()
    try:
        if args.connect:
            connect = args.connect
        else:
            log_dir = args.log_dir or os.path.join("runs", f"early-stop-{stamp}", "logs")
            try:
                sidecar = start_local_sidecar(args.model, log_dir, args.alpha)
            except FileNotFoundError as exc:
                print(f"actprobe sim early-stop-eval: {exc}", file=sys.stderr)
                return 2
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

        full, cut = run_eval(tasks, args.episodes, args.seed, connect, workers=args.workers, policy=args.policy,
                             stride=args.stride, max_steps=args.max_steps, prefix=args.prefix,
                             reply_timeout=args.reply_timeout, progress=progress)
    finally:
        if sidecar is not None:
            sidecar.stop()
    m = early_stop_metrics(full, cut)
    m["wall_seconds"] = round(time.time() - t0, 1)
    print(format_metrics(m), flush=True)
    if full:  # the real stopped pass against its replay from the full pass (they must agree)
        tau = full[0]["tau"]
        if tau is not None:
            cf = early_stop_metrics(full, counterfactual(full, tau))
            m["counterfactual_at_served_tau"] = {k: cf[k] for k in ("steps_saved_per_failed_episode",
                                                                     "successes_wrongly_cut", "failures_cut")}
    sweep_rows = None
    if args.sweep and not args.connect:
        taus = json.loads((Path(sidecar.model) / "model.json").read_text()).get("tau", {})
        sweep_rows = sweep(full, {k: float(v) for k, v in taus.items()})
        print("\nthe same numbers at every calibrated alpha (replayed from the full pass):")
        print(format_sweep(sweep_rows), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"metrics": m, "full": full, "with_stop": cut, "tasks": tasks, "seed": args.seed,
                       "episodes": args.episodes, "model": sidecar.model if sidecar else None,
                       "alpha": args.alpha, "banner": sidecar.banner if sidecar else None, "log_dir": log_dir,
                       "sweep": sweep_rows}, f, indent=1)
    return 0


def register(sub, tasks_arg, tasks_help: str) -> None:
    from .fleet import add_common_arguments

    p = sub.add_parser("early-stop-eval", help="the same seeds with and without stopping on alert: steps saved, "
                                               "successes wrongly cut, steps per success")
    p.add_argument("--episodes", type=int, default=10, help="seeds per task (default 10)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--sweep", action="store_true",
                   help="also print the numbers at every calibrated alpha, replayed from the full pass")
    add_common_arguments(p, tasks_arg, tasks_help)
    p.set_defaults(func=cmd_early_stop_eval)
