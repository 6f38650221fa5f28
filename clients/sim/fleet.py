"""The simulated fleet, orchestration: N robots, each in its own process with its own robosuite
environment and the shipped flow policy, streaming every action chunk through the thin client to
a sidecar that is already running (``FleetConfig.connect``).

- every robot process (multiprocessing ``spawn``: no process is forked while it holds a Zenoh
  session) opens one ``ProbeClient``, runs its episodes one after the other, scores each chunk
  before executing it, and ends the episode with the outcome from ``env._check_success()``;
- with ``stop_on_alert`` an episode stops at its first alert; its true outcome is then unknown,
  so it ends as ``unknown`` with meta ``{"stopped_on_alert": true}`` and is reported as stopped;
- the robots post events (ready, start, score, error, done, fatal, exit) to the parent, which
  ``run_fleet`` follows: it shows them on a ``fleet_view.LiveView`` and returns the finished
  episodes' rows (``fleet_report`` turns them into the summary and the JSON).

Task and seed of robot r's e-th episode: ``tasks[(e * N + r) % len(tasks)]`` and ``seed + e * N + r``,
so the robots work on different tasks at the same time and a run is reproducible.

``actprobe sim run`` (``cli.py``) starts the sidecar when it is not given one, runs the fleet and
prints the report; ``sim collect --connect`` runs its episodes through ``run_fleet`` too.
"""

from __future__ import annotations

import queue as queue_mod
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, TextIO

from ..protocol import DEFAULT_PREFIX
from .fleet_view import LiveView
from .tasks import TASK_NAMES
from .workers import single_threaded

if TYPE_CHECKING:
    from .flow_policy import FlowChunkPolicy
    from .rollout import EpisodeRunner

ROBOT_PREFIX = "robot"


# ---- configuration and plan ---------------------------------------------------------------------
@dataclass
class FleetConfig:
    """One fleet run; the ``sim run`` flags mirror it (crosses to the robot processes as a dict)."""

    robots: int = 2
    episodes: int = 3  # per robot
    tasks: list[str] = field(default_factory=list)  # [] = all sim tasks
    seed: int = 0
    connect: str = ""  # the sidecar's endpoint (sim run fills in the one it started)
    zenoh_config: str | None = None  # the robots' Zenoh config file (TLS, credentials), used as written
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


def capped_runner(policy: FlowChunkPolicy, stride: int | None, max_steps: int | None) -> EpisodeRunner:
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
    import logging

    logging.getLogger("actprobe.client").setLevel(logging.ERROR)
    cfg = FleetConfig(**cfg_dict)
    robot = robot_name(r)
    client = None
    runner = None
    try:
        single_threaded()
        from .tasks import quiet_import_robosuite

        quiet_import_robosuite()
        from ..client import ProbeClient, ProbeError, ProbeTimeout
        from ..early_stop import partial_episode_end
        from .flow_policy import FlowChunkPolicy
        from .rollout import Perturbations
        from .tasks import get_task

        policy = FlowChunkPolicy.load(cfg.policy or None)
        runner = capped_runner(policy, cfg.stride, cfg.max_steps)
        stride = runner.stride
        client = ProbeClient(cfg.connect or None, prefix=cfg.prefix, reply_timeout=cfg.reply_timeout,
                             zenoh_config_file=cfg.zenoh_config)
        if not client.wait_for_sidecar(30):
            raise RuntimeError(f"no sidecar seen at {cfg.connect or cfg.zenoh_config} within 30 s")
        events.put(("ready", r, {}))
        for e, task, seed in cfg.plan(r):
            spec = get_task(task)
            name = episode_name(cfg, e)
            meta = {"sim_task": task, "seed": seed, "stride": stride, "fleet_run": cfg.run_id,
                    "budget_steps": runner.budget(spec), "perturbations": dict(cfg.perturbations)}
            ep = client.episode(robot, name, task=spec.instruction, stride=stride,
                                timeout=runner.timeout_chunks(spec), meta=meta)
            events.put(("start", r, {"episode": e, "name": name, "task": task, "seed": seed}))
            # p_max None: nothing scored; unscored_from: the first chunk that got no score
            state = {"first_alert": None, "p_max": None, "errors": 0, "lost": False, "unscored_from": None}

            def unscored(k, exc, e=e, state=state):
                """Chunk ``k`` got no score: counted, and the episode's first such one reported."""
                if state["unscored_from"] is None:
                    state["unscored_from"] = k
                state["errors"] += 1
                if state["errors"] == 1:
                    events.put(("error", r, {"episode": e, "step": k, "error": str(exc)}))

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
                    unscored(k, exc)
                    return False
                except ProbeTimeout as exc:
                    unscored(k, exc)
                    state["lost"] = True
                    return False
                state["p_max"] = sc.p_max if state["p_max"] is None else max(state["p_max"], sc.p_max)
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
            else:  # the report keeps the env's outcome; the log's is unknown if chunks went unscored
                outcome = res.outcome
                ep.end(*partial_episode_end(outcome, {"env_steps": res.steps}, state["unscored_from"]))
            events.put(("done", r, {
                "robot": robot, "episode": name, "task": task, "seed": seed, "outcome": outcome,
                "steps": res.steps, "chunks": len(res.chunks), "first_alert_step": state["first_alert"],
                "first_alert_env_step": None if state["first_alert"] is None else state["first_alert"] * stride,
                "stride": stride,
                "stopped_on_alert": stopped, "p_max": None if state["p_max"] is None else round(state["p_max"], 5), "errors": state["errors"],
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


class FleetInterrupted(KeyboardInterrupt):
    """Ctrl-C during a fleet run; ``rows`` holds the episodes that had finished."""

    def __init__(self, rows: list[dict]) -> None:
        super().__init__("interrupted")
        self.rows = rows


class RobotsFailed(RuntimeError):
    """Robots died or failed during a fleet run; ``rows`` holds the episodes that had finished,
    ``errors`` what went wrong with each robot (a run with one failed robot had exited 0)."""

    def __init__(self, rows: list[dict], errors: list[str]) -> None:
        super().__init__("; ".join(errors))
        self.rows, self.errors = rows, errors


def run_fleet(cfg: FleetConfig, view: LiveView | None = None, stream: TextIO | None = None) -> list[dict]:
    """Start the robot processes, follow their events, return the finished episodes' rows;
    RobotsFailed (with those rows) if any robot failed."""
    import multiprocessing as mp

    stream = stream or sys.stdout
    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    view = view or LiveView([robot_name(r) for r in range(cfg.robots)], cfg.episodes, stream=stream)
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
                view.show("died", i, {})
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
            if kind == "done":
                rows.append(d)
            elif kind == "fatal":
                fatal.append(f"{robot_name(r)}: {d['error']}")
            elif kind == "exit":
                alive.discard(r)
            view.show(kind, r, d, last=kind == "done" and d["index"] + 1 >= len(cfg.plan(r)))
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
    rows.sort(key=lambda d: (d["index"], d["robot"]))
    if fatal:
        raise RobotsFailed(rows, fatal)
    return rows
