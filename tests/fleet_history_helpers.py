"""Scoring a ``FleetHistory`` directly in tests: the engine's round objects reduced to what the
history reads of them."""

from __future__ import annotations

import numpy as np

from actprobe.sidecar.fleet import FleetHistory


class Info:
    def __init__(self, robot: str, episode: str) -> None:
        self.robot, self.episode, self.task = robot, episode, "t"


class _Msg:
    def __init__(self, step: int) -> None:
        self.step = step


def score(h: FleetHistory, robot: str, episode: str, step: int, p: float, alert: bool = False) -> None:
    """One scored chunk of ``robot``/``episode``, as a round of one."""
    h.scored([Info(robot, episode)], [_Msg(step)], np.array([p]), np.array([p]), np.array([alert]))


def score_round(h: FleetHistory, infos: list[Info], step: int, p: float) -> None:
    """Step ``step`` of every episode of ``infos`` scored ``p`` (no alert), as one round."""
    n = len(infos)
    h.scored(infos, [_Msg(step)] * n, [p] * n, [p] * n, [False] * n)
