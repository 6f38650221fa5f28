"""``actprobe plot LOG --episode E --out FILE.png``: an episode's p over steps as the sidecar
scored it, from its MCAP log, for reports and issues: p and the running max against tau, the
first alert, the outcome (or a grid of the latest N episodes with ``--latest N``).

It reads what the sidecar logged (``/actprobe/score``, ``/actprobe/alert``,
``/actprobe/episode``), not a re-scoring: the figure is what the robot was told. An episode is
named ``robot/episode`` (``#2``, ``#3`` for restarts under one name, as ``logs/episodes.py``
counts them), or by its episode name alone when only one episode has it. A start record carrying the
t_ns of the open episode's start is that episode rebuilt by a restarted sidecar (the client
replays step 0 with its original t_ns), and continues it; a score for a step already held (a
replay) is kept once. Logs of either layout version read the same (``.get`` on every optional
field); a record with mistyped fields (``schema.episode_record_problem``,
``score_record_problem``: a hand-made or damaged log's) is not drawn. matplotlib is imported
only when a figure is drawn.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Iterable

from ..clients.protocol import alerts
from .schema import (PROVISIONAL_END_REASONS, TOPIC_ALERT, TOPIC_EPISODE, TOPIC_SCORE, episode_record_problem,
                     score_record_problem)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

OUTCOME_COLORS = {"success": "tab:green", "failure": "tab:red", "unknown": "tab:purple", "aborted": "tab:gray"}


@dataclass
class ScoredEpisode:
    """One episode's logged scores."""

    episode_id: str  # "robot/episode", "#2", "#3", ... for restarts
    robot: str
    episode: str
    task: str | None = None
    steps: list[int] = field(default_factory=list)
    p: list[float] = field(default_factory=list)
    p_max: list[float] = field(default_factory=list)
    tau: float | None = None
    alert_step: int | None = None
    outcome: str | None = None  # None: no end record in the files read
    reason: str | None = None
    errors: int = 0  # error replies logged for it
    start_t_ns: int | None = None
    first_log_time: int = 0

    def first_alert(self) -> int | None:
        """The first alert step: the alert record's, else the first logged p_max >= tau."""
        if self.alert_step is not None or self.tau is None:
            return self.alert_step
        return next((s for s, m in zip(self.steps, self.p_max) if alerts(m, self.tau)), None)


def scored_episodes(paths: Iterable[str | Path]) -> list[ScoredEpisode]:
    """Every episode of the logs at ``paths`` (files or folders), in order of first record. The
    files are merged by log time and a provisional end (``moved``, ``log_ended``, a lost robot,
    idle) leaves the episode open, as ``episodes.read_episodes`` reads them: several replicas'
    logs, or a recovered one, draw an episode that moved as one, with its final outcome. Read
    file after file and ended by any end record, a moved episode had been drawn cut at the move
    and titled "unknown (moved)", or split into two."""
    from .episodes import merged_records
    from .files import log_files
    from .reader import LogStream

    done: list[ScoredEpisode] = []
    open_: dict[tuple[str, str], ScoredEpisode] = {}
    seen_steps: dict[int, set[int]] = {}
    names: dict[tuple[str, str], int] = {}

    def new(key: tuple[str, str], log_time: int) -> ScoredEpisode:
        names[key] = names.get(key, 0) + 1
        n = names[key]
        ep = ScoredEpisode(f"{key[0]}/{key[1]}" + (f"#{n}" if n > 1 else ""), key[0], key[1], first_log_time=log_time)
        open_[key] = ep
        done.append(ep)
        seen_steps[id(ep)] = set()
        return ep

    streams = [LogStream(path, topics=(TOPIC_SCORE, TOPIC_ALERT, TOPIC_EPISODE))
               for path in log_files(paths, prefer_recovered=True)]
    for _source, rec in merged_records(streams):
        d = rec.data
        if (episode_record_problem if rec.topic == TOPIC_EPISODE else score_record_problem)(d) is not None:
            continue  # a record the sidecar cannot have written (mistyped fields): not drawn
        key = (d["robot"], d["episode"])
        ep = open_.get(key)
        if rec.topic == TOPIC_EPISODE:
            if d.get("event") == "start":
                t_ns = d.get("t_ns")
                if ep is None or t_ns is None or t_ns != ep.start_t_ns:
                    if ep is not None:
                        del open_[key]  # left open: its sidecar stopped without an end record
                    ep = new(key, rec.log_time)
                ep.start_t_ns, ep.task = t_ns, d.get("task")
            elif ep is not None:  # end: a provisional one is the outcome until a final one comes
                ep.outcome, ep.reason = d.get("outcome"), d.get("reason")
                if ep.alert_step is None and d.get("first_alert_step") is not None:
                    ep.alert_step = d["first_alert_step"]
                if d.get("reason") not in PROVISIONAL_END_REASONS:
                    del open_[key]
            continue
        if ep is None:  # its start is not in the files read
            ep = new(key, rec.log_time)
        if rec.topic == TOPIC_ALERT:
            if ep.alert_step is None:
                ep.alert_step = d.get("step")
            continue
        status = d.get("status")
        if status == "error":
            ep.errors += 1
        if status != "ok" or d.get("p") is None:
            continue
        step = d.get("step")
        if step in seen_steps[id(ep)]:
            continue
        seen_steps[id(ep)].add(step)
        ep.steps.append(step)
        ep.p.append(float(d["p"]))
        ep.p_max.append(float(d["p_max"]) if d.get("p_max") is not None else float("nan"))
        if d.get("tau") is not None:
            ep.tau = float(d["tau"])
    for ep in done:  # steps in order (a replay can log a late step before an early one)
        order = sorted(range(len(ep.steps)), key=ep.steps.__getitem__)
        ep.steps, ep.p, ep.p_max = ([xs[i] for i in order] for xs in (ep.steps, ep.p, ep.p_max))
    return [ep for ep in done if ep.steps]


def select(episodes: list[ScoredEpisode], names: list[str] | None, latest: int) -> list[ScoredEpisode]:
    """The episodes named (``robot/episode``, ``robot/episode#n``, or an episode name that only one
    episode has), else the latest N."""
    if not names:
        return sorted(episodes, key=lambda e: e.first_log_time)[-latest:]
    out = []
    for name in names:
        hits = [e for e in episodes if e.episode_id == name] or [e for e in episodes if e.episode == name]
        if not hits:
            raise LookupError(f"no episode {name!r} in the log (episodes look like robot/episode; "
                              f"`actprobe logs ls` lists them per file)")
        if len(hits) > 1:
            raise LookupError(f"{name!r} names several episodes: {', '.join(sorted(e.episode_id for e in hits)[:8])}")
        out.extend(hits)
    return out


def plot_episode(ax: Axes, ep: ScoredEpisode) -> None:
    """Draw one episode on a matplotlib axis."""
    ax.plot(ep.steps, ep.p, color="tab:blue", lw=1.6, label="p")
    if any(not math.isnan(v) for v in ep.p_max):
        ax.plot(ep.steps, ep.p_max, color="tab:blue", lw=0.8, ls=":", alpha=0.7, label="running max")
    if ep.tau is not None:
        ax.axhline(ep.tau, color="tab:orange", ls="--", lw=1.2, label=f"tau {ep.tau:.3f}")
    alert = ep.first_alert()
    if alert is not None:
        ax.axvline(alert, color="tab:red", lw=1, ls="-.")
        if alert in ep.steps:
            ax.plot([alert], [ep.p[ep.steps.index(alert)]], "o", color="tab:red", ms=6, label=f"alert @ step {alert}")
    outcome = ep.outcome or "open"
    reason = f" ({ep.reason})" if ep.reason and ep.reason != "end" else ""
    verdict = f"alert at step {alert}" if alert is not None else "no alert"
    # parse_math=False: names and task texts are the clients' free text, and matplotlib reads a
    # "$" pair as math ("worth $3 and $4" had been a ParseFatalException, no PNG)
    ax.set_title(f"{ep.episode_id}: {outcome}{reason}, {verdict}", fontsize=10,
                 color=OUTCOME_COLORS.get(outcome, "black"), parse_math=False)
    if ep.task:
        ax.text(0.01, 0.98, ep.task[:80], transform=ax.transAxes, fontsize=8, va="top", color="0.35",
                parse_math=False)
    ax.set_ylim(0, 1)
    ax.set_xlim(0, max(ep.steps[-1], 1))
    ax.set_xlabel("step (chunk)")
    ax.set_ylabel("p (failure)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)


def plot_episodes(episodes: list[ScoredEpisode], out: str | Path, columns: int = 3) -> Path:
    """One panel per episode (a grid when there are several) written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(episodes)
    cols = min(columns, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), squeeze=False)
    for ax, ep in zip(axes.flat, episodes):
        plot_episode(ax, ep)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    return save_figure(plt, fig, out)


def save_figure(plt: ModuleType, fig: Figure, path: str | Path) -> Path:
    """``fig`` laid out and written as a PNG at ``path`` (its folders made), then closed: every
    PNG the project writes (``plot``, ``bench``'s curves)."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plot", help="PNG of episodes' p over steps, tau, alert and outcome from MCAP logs",
                              description="An episode's p over steps as the sidecar scored it, from its MCAP log: p and "
                                          "the running max against tau, the first alert, the outcome (or a grid of "
                                          "the latest N episodes with --latest N).")
    p.add_argument("paths", nargs="+", metavar="LOG", help=".mcap files or folders (searched recursively)")
    p.add_argument("--episode", action="append", metavar="E", help="robot/episode (repeatable); default: the latest")
    p.add_argument("--latest", type=int, default=1, metavar="N", help="without --episode: a grid of the latest N episodes")
    p.add_argument("--columns", type=int, default=3, help="grid columns (default 3)")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    from .errors import LogError

    if args.latest < 1 or args.columns < 1:
        print("actprobe plot: --latest and --columns must be >= 1", file=sys.stderr)
        return 2
    try:
        episodes = select(scored_episodes(args.paths), args.episode, args.latest)
    except (FileNotFoundError, LookupError, LogError) as exc:
        print(f"actprobe plot: {exc}", file=sys.stderr)
        return 1
    if not episodes:
        print("actprobe plot: no scored episode in the log", file=sys.stderr)
        return 1
    out = plot_episodes(episodes, args.out, args.columns)
    print(f"{out}: {', '.join(e.episode_id for e in episodes)}")
    return 0
