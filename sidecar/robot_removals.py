"""Robots' liveliness-token removals, merged: at most one of a robot's waits for the serving loop.

A robot may declare and undeclare its own token (a secure fleet's ACL allows it) tens of
thousands of times a second. Each removal had been queued and handled on its own, with a nudge
and a FIFO marker each (``server._behind_the_fifo``), and the other robots' p99 rose 8-35x in
attack runs. A removal that comes while one of the same robot's is waiting adds nothing to it
(handling closes every episode the robot has open), except when it came after the waiting one
was taken: episodes opened in between would then stay open. So such a removal is remembered,
and the robot is queued again once the waiting one has been handled.
"""

from __future__ import annotations

import threading


class RobotRemovals:
    """Which robots have a removal waiting, and whether another came since. Called from Zenoh
    callback threads (``came``) and the serving thread (``handled``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiting: dict[str, bool] = {}  # robot -> another removal came since it was queued

    def came(self, robot: str) -> bool:
        """A removal of ``robot``'s token: True when it is to be queued (none of its waits)."""
        with self._lock:
            if robot in self._waiting:
                self._waiting[robot] = True
                return False
            self._waiting[robot] = False
            return True

    def handled(self, robot: str) -> bool:
        """The serving loop has handled ``robot``'s queued removal: True when another came
        since it was queued (queue the robot again)."""
        with self._lock:
            again = self._waiting.pop(robot, False)
            if again:
                self._waiting[robot] = False
            return again

    def __bool__(self) -> bool:
        return bool(self._waiting)
