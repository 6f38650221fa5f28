"""``summarize``: a log file's episodes, outcomes, alerts and robots, for ``actprobe logs ls``.
Only the episode records are decoded; every other record is just counted, and an episode record
with missing or mistyped fields (``schema.episode_record_problem``) is only counted as a message."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .reader import LogStream, decode_message
from .salvage import stopped_at_damage
from .schema import TOPIC_ALERT, TOPIC_EPISODE, episode_record_problem


@dataclass
class FileSummary:
    path: Path
    bytes: int
    finished: bool
    messages: dict[str, int]  # per topic
    episodes: int  # started in this file, or ended in it having started in an earlier one
    outcomes: dict[str, int] = field(default_factory=dict)  # of the episodes that ended here
    open: int = 0  # started here and not ended (still running, or the log was cut)
    alerts: int = 0
    robots: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    # reading stopped midway where a cut tail cannot explain it (``salvage.stopped_at_damage``):
    # what stopped it, at which byte; the records after it are not counted (``logs recover`` salvages them)
    damaged: str | None = None

    @property
    def state(self) -> str:
        return "finished" if self.finished and self.damaged is None else "damaged" if self.damaged else "truncated"

    def to_json(self) -> dict:
        return {**self.__dict__, "path": str(self.path), "state": self.state}


def summarize(path: str | Path) -> FileSummary:
    """Counts for ``actprobe logs ls``; decodes only the episode and alert records."""
    path = Path(path)
    stream = LogStream(path)
    messages: Counter[str] = Counter()
    outcomes: Counter[str] = Counter()
    open_eps: set[tuple[str, str]] = set()
    robots: set[str] = set()
    episodes = alerts = 0
    start_ns = end_ns = None
    for _, channel, message in stream.raw():
        messages[channel.topic] += 1
        start_ns = message.log_time if start_ns is None else min(start_ns, message.log_time)
        end_ns = message.log_time if end_ns is None else max(end_ns, message.log_time)
        if channel.topic == TOPIC_ALERT:
            alerts += 1
        elif channel.topic == TOPIC_EPISODE:
            record = decode_message(channel, message.data)
            if episode_record_problem(record) is not None:
                continue  # counted in messages like every record, but not as an episode
            key = (record["robot"], record["episode"])
            robots.add(key[0])
            if record["event"] == "start":
                episodes += 1
                open_eps.add(key)
            elif key in open_eps:
                open_eps.discard(key)
                outcomes[record["outcome"]] += 1
            else:
                episodes += 1
                outcomes[record["outcome"]] += 1
    return FileSummary(
        path=path,
        bytes=path.stat().st_size,
        finished=not stream.truncated,
        messages=dict(messages),
        episodes=episodes,
        outcomes=dict(outcomes),
        open=len(open_eps),
        alerts=alerts,
        robots=len(robots),
        start_ns=start_ns,
        end_ns=end_ns,
        damaged=stream.where_it_stopped() if stopped_at_damage(stream) else None,
    )
