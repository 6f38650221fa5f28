"""The simulated fleet's terminal view: a line per alert, scoring error, finished episode and
failed robot; on a terminal also a live table of every robot (task, episode, step, p, p_max,
alert or state), redrawn in place at most every ``min_interval`` seconds. Not a terminal (a pipe,
a log file, a test): the lines only.

``fleet.run_fleet`` passes every robot event to ``LiveView.show``; the view knows the robots by
their names only, nothing of the processes.
"""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO


class LiveView:
    """A line per alert and finished episode; on a terminal also a live table redrawn in place."""

    COLS = f"{'robot':<9} {'task':<7} {'episode':>7} {'step':>5} {'p':>6} {'p_max':>6}  alert"

    def __init__(self, names: list[str], episodes: int, stream: TextIO | None = None, live: bool | None = None,
                 min_interval: float = 0.2):
        self.stream = stream or sys.stdout
        self.live = self.stream.isatty() if live is None else live
        self.names = list(names)  # robot r's name, in the table and the lines
        self.rows = {r: {"task": "-", "episode": "-", "step": "-", "p": None, "p_max": None, "alert": False,
                         "state": "starting"} for r in range(len(self.names))}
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
            lines.append(f"{self.names[r]:<9} {row['task']:<7} {ep:>7} {row['step']:>5} {p:>6} {pm:>6}  {alert}")
        return lines

    def show(self, kind: str, r: int, d: dict, last: bool = False) -> None:
        """Show an event of robot ``r`` (what the robot processes post, see ``fleet._robot_main``, and
        ``died`` when one exits without saying so); ``last``: a ``done`` was its last episode."""
        row, name = self.rows[r], self.names[r]
        if kind == "ready":
            row["state"] = "ready"
        elif kind == "start":
            row.update(task=d["task"], episode=d["episode"], step=0, p=None, p_max=None, alert=False, state="running")
        elif kind == "score":
            row.update(step=d["step"], p=d["p"], p_max=d["p_max"], alert=d["alert"])
            if d["first_alert"]:
                self.line(f"! {name} {row['task']:<7} episode {d['episode']}: ALERT at step {d['step']} "
                          f"(env step {d['env_step']}), p_max {d['p_max']:.3f} >= tau {d['tau']:.3f}")
        elif kind == "error":
            self.line(f"? {name} episode {d['episode']} step {d['step']}: {d['error']}")
        elif kind == "done":
            row["state"] = "done" if last else "next"
            fa = "-" if d["first_alert_step"] is None else str(d["first_alert_step"])
            out = "STOPPED" if d["stopped_on_alert"] else d["outcome"]
            self.line(f"= {d['robot']} {d['task']:<7} {d['episode']}: {out:<8} {d['steps']:>4} steps "
                      f"{d['chunks']:>3} chunks  p_max {'-' if d['p_max'] is None else format(d['p_max'], '.3f')}  "
                      f"first alert {fa:>3}  ({d['seconds']:.1f} s)")
        elif kind == "fatal":
            self.line(f"x {name} failed: {d['error']}")
            if os.environ.get("ACTPROBE_DEBUG"):
                self.line(d["traceback"])
        elif kind == "exit":
            row["state"] = "done"
        elif kind == "died":
            row["state"] = "died"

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
