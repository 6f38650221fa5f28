"""The simulated fleet: N robots, each in its own process with its own robosuite environment and
the shipped flow policy, streaming every action chunk through the thin client to a sidecar.

``actprobe sim run --robots N --episodes M``:

- without ``--connect`` it starts its own sidecar (``actprobe serve`` in a subprocess, on a free
  loopback port, MCAP logs under ``runs/demo-<timestamp>/logs``, the default model or ``--model``);
- every robot process (multiprocessing ``spawn``: no process is forked while it holds a Zenoh
  session) opens one ``ProbeClient``, runs its episodes one after the other, scores each chunk
  before executing it, and ends the episode with the outcome from ``env._check_success()``;
- with ``--stop-on-alert`` an episode stops at its first alert; its true outcome is then unknown,
  so it ends as ``unknown`` with meta ``{"stopped_on_alert": true}`` and is reported as stopped;
- the terminal shows a line per alert and per finished episode, and (on a terminal) a live table
  of every robot: task, episode, step, p, p_max, alert; at the end a summary per task, how the
  alerts matched the failures, and the MCAP log path.

Task and seed of robot r's e-th episode: ``tasks[(e * N + r) % len(tasks)]`` and ``seed + e * N + r``,
so the robots work on different tasks at the same time and a run is reproducible.
"""

from __future__ import annotations

import json
import os
import queue as queue_mod
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from ..protocol import DEFAULT_PREFIX

ROBOT_PREFIX = "robot"


def default_model_path() -> Path:
    """The pretrained default artifact shipped under models/pretrained/default."""
    import importlib.util

    spec = importlib.util.find_spec("actprobe.models")  # without importing it (torch)
    base = Path(next(iter(spec.submodule_search_locations))) if spec and spec.submodule_search_locations else Path("models")
    return base.resolve() / "pretrained" / "default"


def free_endpoint() -> str:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# ---- the sidecar subprocess ---------------------------------------------------------------------
class SidecarProcess:
    """``actprobe serve`` in a subprocess on a loopback endpoint; ``stop()`` sends SIGTERM so the
    MCAP log is finalised."""

    def __init__(self, model: str | os.PathLike, log_dir: str | os.PathLike | None, alpha: float | None = None,
                 endpoint: str | None = None, extra: list[str] | None = None, stderr_path: str | os.PathLike | None = None):
        self.model, self.log_dir, self.alpha = str(model), log_dir, alpha
        self.endpoint = endpoint or free_endpoint()
        self.extra = list(extra or [])
        self.stderr_path = stderr_path
        self.proc: subprocess.Popen | None = None
        self._err = None
        self.banner = ""

    def start(self, timeout: float = 120.0) -> "SidecarProcess":
        cmd = [sys.executable, "-m", "actprobe.cli", "serve", "--model", self.model, "--listen", self.endpoint]
        if self.log_dir is not None:
            cmd += ["--log-dir", str(self.log_dir)]
        if self.alpha is not None:
            cmd += ["--alpha", str(self.alpha)]
        cmd += self.extra
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._err = open(self.stderr_path, "w") if self.stderr_path else None
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._err or subprocess.PIPE, text=True, env=env)
        lines: queue_mod.SimpleQueue = queue_mod.SimpleQueue()

        def read() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = lines.get(timeout=max(0.05, deadline - time.monotonic()))
            except queue_mod.Empty:
                self.stop()
                raise RuntimeError(f"the sidecar did not start within {timeout:.0f} s") from None
            if line is None:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                if self._err is not None:
                    self._err.flush()
                    err = Path(self.stderr_path).read_text()
                self.proc.wait(5)
                raise RuntimeError(f"the sidecar exited (code {self.proc.returncode}): {err.strip()[-2000:]}")
            if "actprobe sidecar" in line:
                self.banner = line.strip()
                return self

    def stop(self, timeout: float = 15.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self._err is not None and not self._err.closed:
            self._err.close()
        return self.proc.returncode

    def __enter__(self) -> "SidecarProcess":
        return self.start()

    def __exit__(self, *_: object) -> None:
        self.stop()


# ---- configuration and plan ---------------------------------------------------------------------
@dataclass
class FleetConfig:
    robots: int = 2
    episodes: int = 3  # per robot
    tasks: list[str] = field(default_factory=list)  # [] = all sim tasks
    seed: int = 0
    connect: str = ""  # sidecar endpoint ("" = set by run_fleet after starting one)
    stop_on_alert: bool = False
    max_steps: int | None = None  # cap each episode's env-step budget (smoke tests)
    policy: str | None = None  # policy folder (None = the shipped one)
    stride: int | None = None  # s (None = the policy's)
    perturbations: dict = field(default_factory=dict)
    prefix: str = DEFAULT_PREFIX
    reply_timeout: float = 10.0
    run_id: str = ""
    # explicit [task, seed] pairs, dealt to the robots round-robin (sim collect --connect); when
    # set it replaces the episodes x tasks rotation below
    schedule: list = field(default_factory=list)

    def task_list(self) -> list[str]:
        from .tasks import TASK_NAMES

        return list(self.tasks) or list(TASK_NAMES)

    def plan(self, robot: int) -> list[tuple[int, str, int]]:
        """(episode index, task, seed) of one robot's episodes."""
        if self.schedule:
            return [(e, str(t), int(sd)) for e, (t, sd) in enumerate(self.schedule[robot::self.robots])]
        tasks = self.task_list()
        n = self.robots
        return [(e, tasks[(e * n + robot) % len(tasks)], self.seed + e * n + robot) for e in range(self.episodes)]


def robot_name(r: int) -> str:
    return f"{ROBOT_PREFIX}-{r}"


def episode_name(cfg: FleetConfig, e: int) -> str:
    return f"{cfg.run_id}-ep{e:03d}" if cfg.run_id else f"ep{e:03d}"


def capped_runner(policy, stride: int | None, max_steps: int | None):
    """An EpisodeRunner whose budget is capped at ``max_steps`` env steps (None = the task's)."""
    from .rollout import EpisodeRunner

    class _Runner(EpisodeRunner):
        def budget(self, spec):
            b = super().budget(spec)
            return min(b, int(max_steps)) if max_steps else b

        def capped(self, spec) -> bool:
            """The cap is below the task's own budget (an unfinished episode is then no failure)."""
            return self.budget(spec) < super().budget(spec)

    return _Runner(policy, stride=stride)


# ---- one robot (its own process) ----------------------------------------------------------------
def _robot_main(r: int, cfg_dict: dict, events) -> None:
    """Entry point of a robot process: run its episodes, post events to the parent."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import logging

    logging.getLogger("actprobe.client").setLevel(logging.ERROR)
    cfg = FleetConfig(**cfg_dict)
    robot = robot_name(r)
    client = None
    runner = None
    try:
        import torch

        torch.set_num_threads(1)
        from .tasks import quiet_import_robosuite

        quiet_import_robosuite()
        from ..client import ProbeClient, ProbeError, ProbeTimeout
        from .flow_policy import FlowChunkPolicy
        from .rollout import Perturbations
        from .tasks import get_task

        policy = FlowChunkPolicy.load(cfg.policy) if cfg.policy else FlowChunkPolicy.load()
        runner = capped_runner(policy, cfg.stride, cfg.max_steps)
        stride = runner.stride
        client = ProbeClient(cfg.connect, prefix=cfg.prefix, reply_timeout=cfg.reply_timeout)
        if not client.wait_for_sidecar(30):
            raise RuntimeError(f"no sidecar seen at {cfg.connect} within 30 s")
        events.put(("ready", r, {}))
        for e, task, seed in cfg.plan(r):
            spec = get_task(task)
            name = episode_name(cfg, e)
            meta = {"sim_task": task, "seed": seed, "stride": stride, "fleet_run": cfg.run_id,
                    "budget_steps": runner.budget(spec), "perturbations": dict(cfg.perturbations)}
            ep = client.episode(robot, name, task=spec.instruction, stride=stride,
                                timeout=runner.timeout_chunks(spec), meta=meta)
            events.put(("start", r, {"episode": e, "name": name, "task": task, "seed": seed}))
            state = {"first_alert": None, "p_max": 0.0, "errors": 0, "lost": False}

            def on_chunk(k, chunk, _stride, ep=ep, e=e, state=state):
                # The sidecar gets s at every step, step 0 included (the policy's execution stride).
                if state["lost"]:  # no sidecar answered: run the rest of this episode unscored
                    state["errors"] += 1
                    return False
                try:
                    sc = ep.score(chunk, stride=stride)
                except ProbeError as exc:
                    if k == 0:  # the sidecar refuses the episode itself (e.g. a task its model cannot embed)
                        raise RuntimeError(f"the sidecar refused {robot}/{ep.episode}: {exc}") from None
                    state["errors"] += 1
                    if state["errors"] == 1:
                        events.put(("error", r, {"episode": e, "step": k, "error": str(exc)}))
                    return False
                except ProbeTimeout as exc:
                    state["errors"] += 1
                    state["lost"] = True
                    if state["errors"] == 1:
                        events.put(("error", r, {"episode": e, "step": k, "error": str(exc)}))
                    return False
                state["p_max"] = max(state["p_max"], sc.p_max)
                first = sc.alert and state["first_alert"] is None
                if first:
                    state["first_alert"] = k
                events.put(("score", r, {"episode": e, "step": k, "env_step": k * stride, "p": sc.p,
                                         "p_max": sc.p_max, "alert": sc.alert, "tau": sc.tau, "first_alert": first}))
                return bool(cfg.stop_on_alert and sc.alert)

            res = runner.run(task, seed, Perturbations(**cfg.perturbations), on_chunk=on_chunk)
            stopped = res.stopped_early
            if stopped:
                outcome = "unknown"
                ep.end("unknown", {"stopped_on_alert": True, "env_steps": res.steps, "stop_step": len(res.chunks) - 1})
            elif res.outcome == "failure" and runner.capped(spec):
                # cut by --max-steps before the task's own budget: not a known failure, and a
                # training set built from these logs must not learn it as one
                outcome = "unknown"
                ep.end("unknown", {"env_steps": res.steps, "capped_at_env_steps": runner.budget(spec)})
            else:
                outcome = res.outcome
                ep.end(outcome, {"env_steps": res.steps})
            events.put(("done", r, {
                "robot": robot, "episode": name, "task": task, "seed": seed, "outcome": outcome,
                "steps": res.steps, "chunks": len(res.chunks), "first_alert_step": state["first_alert"],
                "first_alert_env_step": None if state["first_alert"] is None else state["first_alert"] * stride,
                "stride": stride,
                "stopped_on_alert": stopped, "p_max": round(state["p_max"], 5), "errors": state["errors"],
                "seconds": round(res.seconds, 2), "index": e}))
    except KeyboardInterrupt:  # Ctrl-C reaches the whole process group: the parent reports it
        pass
    except BaseException as exc:  # noqa: BLE001 - report anything to the parent, then exit
        import traceback

        events.put(("fatal", r, {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}))
    finally:
        if client is not None:
            client.close()  # flushes the last end first
        if runner is not None:
            runner.close()
        events.put(("exit", r, {}))


# ---- the terminal view --------------------------------------------------------------------------
class LiveView:
    """A line per alert and finished episode; on a terminal also a live table redrawn in place."""

    COLS = f"{'robot':<9} {'task':<7} {'episode':>7} {'step':>5} {'p':>6} {'p_max':>6}  alert"

    def __init__(self, robots: int, episodes: int, stream=None, live: bool | None = None, min_interval: float = 0.2):
        self.stream = stream or sys.stdout
        self.live = self.stream.isatty() if live is None else live
        self.rows = {r: {"task": "-", "episode": "-", "step": "-", "p": None, "p_max": None, "alert": False,
                         "state": "starting"} for r in range(robots)}
        self.episodes = episodes
        self._drawn = 0
        self._last = 0.0
        self.min_interval = min_interval

    def _table(self) -> list[str]:
        lines = [self.COLS]
        for r, row in self.rows.items():
            p = "-" if row["p"] is None else f"{row['p']:.3f}"
            pm = "-" if row["p_max"] is None else f"{row['p_max']:.3f}"
            alert = "ALERT" if row["alert"] else ("" if row["state"] == "running" else row["state"])
            ep = row["episode"] if row["episode"] == "-" else f"{row['episode'] + 1}/{self.episodes}"
            lines.append(f"{robot_name(r):<9} {row['task']:<7} {ep:>7} {row['step']:>5} {p:>6} {pm:>6}  {alert}")
        return lines

    def _erase(self) -> None:
        if self.live and self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0

    def line(self, text: str) -> None:
        self._erase()
        self.stream.write(text + "\n")
        self.draw(force=True)

    def draw(self, force: bool = False) -> None:
        if not self.live:
            self.stream.flush()
            return
        now = time.monotonic()
        if not force and now - self._last < self.min_interval:
            return
        self._erase()
        lines = self._table()
        self.stream.write("\n".join(lines) + "\n")
        self.stream.flush()
        self._drawn = len(lines)
        self._last = now

    def close(self) -> None:
        if self.live:
            self._erase()
            self.stream.write("\n".join(self._table()) + "\n")
            self.stream.flush()
            self._drawn = 0


# ---- the run ------------------------------------------------------------------------------------
def _frac(a: int, b: int) -> str:
    return f"{a}/{b}" + (f" ({100 * a / b:.0f} %)" if b else "")


def summarize(rows: list[dict], tasks: list[str]) -> dict:
    """Outcomes per task and how the alerts matched the failures."""
    per_task = {}
    for t in tasks:
        rs = [r for r in rows if r["task"] == t]
        if not rs:
            continue
        per_task[t] = {"episodes": len(rs), "success": sum(r["outcome"] == "success" for r in rs),
                       "failure": sum(r["outcome"] == "failure" for r in rs),
                       "stopped": sum(bool(r["stopped_on_alert"]) for r in rs),
                       "alerted": sum(r["first_alert_step"] is not None for r in rs)}
    fails = [r for r in rows if r["outcome"] == "failure"]
    succ = [r for r in rows if r["outcome"] == "success"]
    alerted_fails = [r for r in fails if r["first_alert_step"] is not None]
    fracs = [r["first_alert_step"] / max(r["chunks"], 1) for r in alerted_fails]
    return {
        "episodes": len(rows),
        "outcomes": {o: sum(r["outcome"] == o for r in rows) for o in ("success", "failure", "unknown")},
        "per_task": per_task,
        "alerted": sum(r["first_alert_step"] is not None for r in rows),
        "stopped_on_alert": sum(bool(r["stopped_on_alert"]) for r in rows),
        "failures": len(fails),
        "alerted_failures": len(alerted_fails),
        "successes": len(succ),
        "false_alerts": sum(r["first_alert_step"] is not None for r in succ),
        "mean_first_alert_fraction": (sum(fracs) / len(fracs)) if fracs else None,
        "mean_first_alert_step": (sum(r["first_alert_step"] for r in alerted_fails) / len(alerted_fails)) if alerted_fails else None,
        "env_steps": sum(r["steps"] for r in rows),
        "errors": sum(r.get("errors", 0) for r in rows),
    }


def format_summary(s: dict, log_files: list[str], log_dir: str | None, wall: float, robots: int,
                   connect: str | None = None) -> str:
    out = [f"\n{s['episodes']} episodes on {robots} robots in {wall:.0f} s "
           f"({s['env_steps']} env steps; {s['outcomes']['success']} success, {s['outcomes']['failure']} failure, "
           f"{s['stopped_on_alert']} stopped on alert)"]
    out.append(f"{'task':>8} {'episodes':>8} {'success':>8} {'failure':>8} {'stopped':>8} {'alerted':>8}")
    for t, d in s["per_task"].items():
        out.append(f"{t:>8} {d['episodes']:>8} {d['success']:>8} {d['failure']:>8} {d['stopped']:>8} {d['alerted']:>8}")
    mf = s["mean_first_alert_fraction"]
    out.append(f"alerts: {s['alerted']} episodes alerted; failures alerted {_frac(s['alerted_failures'], s['failures'])}, "
               f"false alerts on successes {_frac(s['false_alerts'], s['successes'])}")
    if mf is not None:
        out.append(f"first alert on failures: chunk {s['mean_first_alert_step']:.1f} on average, "
                   f"{100 * mf:.0f} % of the way through the episode")
    if s["stopped_on_alert"]:
        out.append(f"stopped on alert: {s['stopped_on_alert']} episodes (ended as 'unknown': their true outcome is not known)")
    if s["errors"]:
        out.append(f"scoring errors: {s['errors']} chunks were not scored")
    if log_files:
        out.append("MCAP log: " + ", ".join(log_files))
    elif log_dir:
        out.append(f"MCAP log folder: {log_dir}")
    elif connect:
        out.append(f"MCAP log: written by the sidecar at {connect} (in its --log-dir, if it has one)")
    return "\n".join(out)


class FleetInterrupted(KeyboardInterrupt):
    """Ctrl-C during a fleet run; ``rows`` holds the episodes that had finished."""

    def __init__(self, rows: list[dict]) -> None:
        super().__init__("interrupted")
        self.rows = rows


def run_fleet(cfg: FleetConfig, view: LiveView | None = None, stream=None) -> list[dict]:
    """Start the robot processes, follow their events, return the finished episodes' rows."""
    import multiprocessing as mp

    stream = stream or sys.stdout
    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    view = view or LiveView(cfg.robots, cfg.episodes, stream=stream)
    procs = [ctx.Process(target=_robot_main, args=(r, asdict(cfg), events), name=robot_name(r), daemon=True)
             for r in range(cfg.robots)]
    for p in procs:
        p.start()
    rows: list[dict] = []
    fatal: list[str] = []
    alive = set(range(cfg.robots))
    def reap() -> None:  # a robot that died without its "exit" event (killed, crashed hard)
        for i in list(alive):
            if not procs[i].is_alive() and procs[i].exitcode not in (None, 0):
                fatal.append(f"{robot_name(i)} died (exit code {procs[i].exitcode})")
                view.rows[i]["state"] = "died"
                alive.discard(i)

    last_reap = time.monotonic()
    try:
        while alive:
            if time.monotonic() - last_reap > 1.0:  # also while the others keep the queue busy
                reap()
                last_reap = time.monotonic()
            try:
                kind, r, d = events.get(timeout=0.25)
            except queue_mod.Empty:
                reap()
                view.draw()
                continue
            row = view.rows[r]
            if kind == "ready":
                row["state"] = "ready"
            elif kind == "start":
                row.update(task=d["task"], episode=d["episode"], step=0, p=None, p_max=None, alert=False, state="running")
            elif kind == "score":
                row.update(step=d["step"], p=d["p"], p_max=d["p_max"], alert=d["alert"])
                if d["first_alert"]:
                    view.line(f"! {robot_name(r)} {row['task']:<7} episode {d['episode'] + 1}: ALERT at step {d['step']} "
                              f"(env step {d['env_step']}), p_max {d['p_max']:.3f} >= tau {d['tau']:.3f}")
            elif kind == "error":
                view.line(f"? {robot_name(r)} episode {d['episode'] + 1} step {d['step']}: {d['error']}")
            elif kind == "done":
                rows.append(d)
                row["state"] = "done" if d["index"] + 1 >= len(cfg.plan(r)) else "next"
                fa = "-" if d["first_alert_step"] is None else str(d["first_alert_step"])
                out = "STOPPED" if d["stopped_on_alert"] else d["outcome"]
                view.line(f"= {d['robot']} {d['task']:<7} {d['episode']}: {out:<8} {d['steps']:>4} steps "
                          f"{d['chunks']:>3} chunks  p_max {d['p_max']:.3f}  first alert {fa:>3}  ({d['seconds']:.1f} s)")
            elif kind == "fatal":
                fatal.append(f"{robot_name(r)}: {d['error']}")
                view.line(f"x {robot_name(r)} failed: {d['error']}")
                if os.environ.get("ACTPROBE_DEBUG"):
                    view.line(d["traceback"])
            elif kind == "exit":
                row["state"] = "done"
                alive.discard(r)
            view.draw()
    except KeyboardInterrupt:
        view.line("interrupted: stopping the robots")
        for p in procs:
            if p.is_alive():
                p.terminate()
        rows.sort(key=lambda d: (d["index"], d["robot"]))
        raise FleetInterrupted(rows) from None
    finally:
        view.close()
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.terminate()
                p.join(5)
        events.close()
    if fatal and not rows:
        raise RuntimeError("; ".join(fatal))
    for f in fatal:
        print(f"warning: {f}", file=sys.stderr)
    rows.sort(key=lambda d: (d["index"], d["robot"]))
    return rows


def public_row(d: dict) -> dict:
    # steps: env steps executed; first_alert_step: the chunk (decision step k) whose score first
    # reached tau, and first_alert_env_step = k * stride, the env step at which it was produced
    keys = ("robot", "episode", "task", "outcome", "steps", "first_alert_step", "first_alert_env_step",
            "stopped_on_alert", "p_max", "chunks", "stride", "seed", "seconds")
    return {k: d[k] for k in keys if k in d}


def mcap_files(log_dir: str | os.PathLike | None) -> list[str]:
    if not log_dir or not Path(log_dir).exists():
        return []
    return [str(p) for p in sorted(Path(log_dir).rglob("*.mcap"))]


def resolve_model(model: str | None) -> str:
    path = Path(model) if model else default_model_path()
    if not (path / "model.json").exists():
        hint = "" if model else " (the pretrained default is not installed; pass --model FOLDER)"
        raise FileNotFoundError(f"no model artifact at {path}{hint}")
    return str(path)


def start_local_sidecar(model: str | None, log_dir: str | os.PathLike, alpha: float | None,
                        say: str | None = None) -> SidecarProcess:
    """Start ``actprobe serve`` with ``model`` (None = the shipped default) logging to ``log_dir``,
    its stderr beside the log folder. Raises FileNotFoundError if there is no such model."""
    resolved = resolve_model(model)
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    if say:
        print(f"{say} (model {resolved}) ...", flush=True)
    return SidecarProcess(resolved, log_dir, alpha=alpha,
                          stderr_path=Path(log_dir).parent / "sidecar.stderr.log").start()


def cmd_run(args) -> int:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    cfg = FleetConfig(robots=args.robots, episodes=args.episodes, tasks=list(args.tasks or []), seed=args.seed,
                      stop_on_alert=args.stop_on_alert, max_steps=args.max_steps, policy=args.policy, stride=args.stride,
                      perturbations={"obs_noise": args.obs_noise, "action_noise": args.action_noise, "push": args.push,
                                     "obj_shift": args.obj_shift},
                      prefix=args.prefix, reply_timeout=args.reply_timeout, run_id=stamp.replace("-", "")[4:])
    if cfg.robots < 1 or cfg.episodes < 1:
        print("actprobe sim run: --robots and --episodes must be >= 1", file=sys.stderr)
        return 2
    sidecar = None
    log_dir = None
    t0 = time.time()
    try:
        if args.connect:
            cfg.connect = args.connect
            log_dir = args.log_dir  # only meaningful if it is the remote sidecar's folder
            print(f"fleet of {cfg.robots} robots -> sidecar at {cfg.connect}", flush=True)
        else:
            log_dir = args.log_dir or os.path.join("runs", f"demo-{stamp}", "logs")
            try:
                sidecar = start_local_sidecar(args.model, log_dir, args.alpha, say="starting the sidecar")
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
    except RuntimeError as exc:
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
    print(format_summary(summary, files, log_dir, wall, cfg.robots, args.connect), flush=True)
    if args.json:
        doc = {"episodes": [public_row(d) for d in rows], "summary": {**summary, "wall_seconds": round(wall, 1)},
               "interrupted": interrupted,
               "log_dir": str(log_dir) if log_dir else None, "log_files": files,
               "sidecar": cfg.connect, "config": asdict(cfg)}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
    return 130 if interrupted else 0


def add_common_arguments(p, tasks_arg, tasks_help: str) -> None:
    """Flags shared by ``sim run`` and ``sim early-stop-eval``."""
    p.add_argument("--tasks", type=tasks_arg, default=None, help=tasks_help + " (default all)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="use the sidecar at this endpoint (default: start one on a free loopback port)")
    p.add_argument("--model", default=None, help="model artifact for the sidecar started here (default models/pretrained/default)")
    p.add_argument("--alpha", type=float, default=None, help="false-alert level for the sidecar started here (default 0.15)")
    p.add_argument("--log-dir", default=None, help="MCAP log folder of the sidecar started here (default runs/demo-<timestamp>/logs)")
    p.add_argument("--max-steps", type=int, default=None, help="cap every episode at this many env steps (smoke tests)")
    p.add_argument("--policy", default=None, help="sim policy folder (default: the shipped one)")
    p.add_argument("--stride", type=int, default=None, help="s, actions executed per chunk (default: the policy's)")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help="key-expression prefix")
    p.add_argument("--reply-timeout", type=float, default=10.0, help="seconds to wait for a score")
    p.add_argument("--obs-noise", type=float, default=0.0)
    p.add_argument("--action-noise", type=float, default=0.0)
    p.add_argument("--push", type=float, default=0.0, help="push force on the hand in N (0 = off)")
    p.add_argument("--obj-shift", type=float, default=0.0, help="extra object x/y shift half-range in m")
    p.add_argument("--json", default=None, metavar="OUT", help="write the episodes and the summary here")


def register(sub, tasks_arg, tasks_help: str) -> None:
    run = sub.add_parser("run", help="simulated fleet: N robots streaming chunks to a sidecar, live scores and alerts",
                         description="N robots, each in its own process with its own robosuite env and the shipped "
                                     "flow policy, stream every chunk to the sidecar (one is started here unless "
                                     "--connect) and report their outcomes; live table and a summary at the end.")
    run.add_argument("--robots", type=int, default=2, help="robot processes (default 2)")
    run.add_argument("--episodes", type=int, default=3, help="episodes per robot (default 3)")
    run.add_argument("--stop-on-alert", action="store_true",
                     help="stop an episode at its first alert (ends as 'unknown' with meta stopped_on_alert)")
    add_common_arguments(run, tasks_arg, tasks_help)
    run.set_defaults(func=cmd_run)
