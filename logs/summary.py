"""``summarize``: a log file's episodes, outcomes, alerts and robots, for ``actprobe logs ls``.
Only the episode records are decoded; every other record is just counted, and an episode record
with missing or mistyped fields (``schema.episode_record_problem``) is only counted as a message.

``across_files``: the files listed together, as one log. An episode that a rotated file left
open and a later file ended (or a replica gave away and another went on with) is one episode
there, not one open and one more: per file it is counted as ``continued``, not ``open``."""

from __future__ import annotations

import heapq
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .files import being_written
from .reader import LogStream, decode_message
from .salvage import stopped_at_damage
from .schema import PROVISIONAL_END_REASONS, TOPIC_ALERT, TOPIC_EPISODE, episode_record_problem


@dataclass
class FileSummary:
    path: Path
    bytes: int
    finished: bool
    messages: dict[str, int]  # per topic
    episodes: int  # started in this file, or ended in it having started in an earlier one
    outcomes: dict[str, int] = field(default_factory=dict)  # of the episodes that ended here
    open: int = 0  # started here and not ended (still running, or the log was cut)
    # of those, the ones a later file listed with it goes on with (``across_files``): not open
    continued: int = 0
    alerts: int = 0
    robots: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    # reading stopped midway where a cut tail cannot explain it (``salvage.stopped_at_damage``):
    # what stopped it, at which byte; the records after it are not counted (``logs recover`` salvages them)
    damaged: str | None = None
    # the file's episode records, (log time, robot, episode, event, outcome, reason, a start's
    # step-0 t_ns): what ``across_files`` merges (not in the JSON)
    records: list[tuple] = field(default_factory=list, repr=False)
    open_keys: dict[tuple[str, str], int] = field(default_factory=dict, repr=False)  # open at the end -> last log time
    # each alert record by what it says, which ``across_files`` counts once: the same bytes are the
    # same alert of the same chunk (its t_ns is in them), whether a copy of the file (a backup, a
    # recovered copy) or the other replica during a shard move logged it (both score a step 0
    # that comes in the overlap); one without t_ns also by its log time
    alert_keys: set[tuple[int, int]] = field(default_factory=set, repr=False)

    writing: bool = False  # a running sidecar holds it open (its unfinished end is not a cut)

    @property
    def state(self) -> str:
        if self.damaged:
            return "damaged"
        return "finished" if self.finished else "writing" if self.writing else "truncated"

    def to_json(self) -> dict:
        doc = {k: v for k, v in self.__dict__.items() if k not in ("records", "open_keys", "alert_keys")}
        return {**doc, "path": str(self.path), "state": self.state}


def summarize(path: str | Path) -> FileSummary:
    """Counts for ``actprobe logs ls``; decodes only the episode and alert records."""
    path = Path(path)
    stream = LogStream(path)
    messages: Counter[str] = Counter()
    outcomes: Counter[str] = Counter()
    open_eps: dict[tuple[str, str], int] = {}  # -> the log time of its last record here
    records: list[tuple] = []
    alert_keys: set[tuple[int, int]] = set()
    robots: set[str] = set()
    episodes = alerts = 0
    start_ns = end_ns = None
    for _, channel, message in stream.raw():
        messages[channel.topic] += 1
        start_ns = message.log_time if start_ns is None else min(start_ns, message.log_time)
        end_ns = message.log_time if end_ns is None else max(end_ns, message.log_time)
        if channel.topic == TOPIC_ALERT:
            alerts += 1
            data = bytes(message.data)
            record = decode_message(channel, data)
            chunk_sent = isinstance(record, dict) and record.get("t_ns") is not None
            alert_keys.add((0 if chunk_sent else message.log_time, hash(data)))
        elif channel.topic == TOPIC_EPISODE:
            record = decode_message(channel, message.data)
            if episode_record_problem(record) is not None:
                continue  # counted in messages like every record, but not as an episode
            key = (record["robot"], record["episode"])
            robots.add(key[0])
            records.append((message.log_time, key[0], key[1], record["event"], record.get("outcome"), record.get("reason"),
                            record.get("t_ns") if record["event"] == "start" else None))
            if record["event"] == "start":
                episodes += 1
                open_eps[key] = message.log_time
            elif key in open_eps:
                del open_eps[key]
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
        writing=stream.truncated and being_written(path),
        records=records,
        open_keys=open_eps,
        alert_keys=alert_keys,
    )


@dataclass
class Totals:
    """The files listed together, read as one log (``across_files``)."""

    files: int
    bytes: int
    episodes: int
    outcomes: dict[str, int]
    open: int
    alerts: int
    robots: int


def across_files(summaries: list[FileSummary]) -> Totals:
    """The summaries' files as one log: their episode records merged by log time, with the
    dataset loader's rules (``logs/episodes.py``) as far as episode records tell them. A start
    whose step 0 is the open (or provisionally ended: ``moved``, ``log_ended``, ...) episode's
    own (the same ``t_ns``: a rebuild elsewhere, a resend) goes on with it, and another is a new
    episode; an end closes it, a later final end winning over a provisional one; a start with the
    step 0 of an episode already ended for good is its old owner's part read late (a replica's
    clock behind), not another episode. Sets each summary's ``continued`` (and takes those from
    its ``open``). What the loader needs the chunks for (a start without ``t_ns``, an episode
    without chunks) is counted as the records say."""
    # (robot, episode) -> [open, outcome, provisional, step-0 t_ns, late part of an ended one]
    state: dict[tuple[str, str], list] = {}
    last_seen: dict[tuple[str, str], int] = {}
    episodes = 0
    done: Counter[str] = Counter()  # outcomes of episodes whose name a later one took
    merged = heapq.merge(*(s.records for s in summaries), key=lambda r: r[0])
    for t, robot, episode, event, outcome, reason, t0 in merged:
        key = (robot, episode)
        last_seen[key] = t
        st = state.get(key)
        same_step0 = st is not None and (t0 is None or st[3] is None or t0 == st[3])
        if event == "start":
            if st is not None and (st[0] or st[2]) and same_step0:
                st[0] = True  # the same episode goes on
            elif st is not None and not st[0] and not st[2] and t0 is not None and t0 == st[3]:
                st[4] = True  # an old owner's part of an episode ended for good: nothing new
            else:
                if st is not None:  # the name used again: that episode is done
                    done[st[1] or "unknown"] += 1
                episodes += 1
                state[key] = [True, None, False, t0, False]
        else:
            provisional = reason in PROVISIONAL_END_REASONS
            if st is None:
                episodes += 1  # its start is in no file listed
                state[key] = [False, outcome, provisional, None, False]
            elif st[4] and not provisional:  # not a late part after all: an episode of its own (as the loader has it)
                done[st[1] or "unknown"] += 1
                episodes += 1
                state[key] = [False, outcome, False, st[3], False]
            elif st[4] or (not st[0] and not st[2] and provisional):
                continue  # an old owner's late records say nothing new
            else:
                st[0], st[1], st[2] = False, outcome, provisional
    for s in summaries:
        s.continued = sum(1 for key, t in s.open_keys.items() if last_seen.get(key, t) > t)
        s.open = len(s.open_keys) - s.continued
    outcomes = done + Counter(st[1] for st in state.values() if not st[0])
    return Totals(files=len(summaries), bytes=sum(s.bytes for s in summaries), episodes=episodes,
                  outcomes=dict(outcomes), open=sum(1 for st in state.values() if st[0]),
                  alerts=len(set().union(*(s.alert_keys for s in summaries))), robots=len({key[0] for key in state}))
