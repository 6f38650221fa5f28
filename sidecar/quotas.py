"""What one robot may take of a shared sidecar (issue: isolation). (The warnings a flood must not
turn into a flood of log lines: ``clients/rate_limited_log.py``.)

A robot is a name in a key expression; without authentication (docs/security.md) a peer can
send under many names, so these quotas bound what one *name* does -- open episodes, message
rate, new task texts -- and the global bounds (``max_episodes``, the task cache) bound the rest.
"""

from __future__ import annotations

import time
from typing import Callable

from ..clients.protocol import ProtocolError


class TokenBucket:
    """``rate`` tokens per second, at most ``burst`` saved up."""

    __slots__ = ("rate", "burst", "tokens", "last")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst, self.tokens, self.last = rate, burst, burst, now

    def take(self, now: float, n: float = 1.0) -> bool:
        """Take ``n`` tokens if the bucket holds them."""
        tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
        self.last = now
        if tokens < n:
            self.tokens = tokens
            return False
        self.tokens = tokens - n
        return True

    def reserve(self, now: float) -> float:
        """Take a token, owed if there is none yet: the seconds until it is there (0: now).
        For a caller that waits its turn instead of being refused (the HTTP server's pacing)."""
        tokens = min(self.burst, self.tokens + (now - self.last) * self.rate) - 1.0
        self.tokens, self.last = tokens, now
        return 0.0 if tokens >= 0.0 else -tokens / self.rate

    def full(self, now: float) -> bool:
        return self.tokens + (now - self.last) * self.rate >= self.burst


# A muted robot (over its rate, told so) stays muted until its bucket holds this many seconds of
# its rate again (at least one token), not just the next token. Without it the mute lifted at
# every token (every 0.2 ms at 5,000/s), so under a flood most messages took the long path:
# read, queued and refused in the batch (1,682 of 98,973 dropped unread in a 100,000-chunk
# step-0 flood). The robot's admitted rate is the same (tokens still accrue while muted); they
# are let in 20 ms at a time.
MUTE_REFILL_SECONDS = 0.02
# A task text (or vector) a robot brought and was charged for is not charged again within the
# minute of the new-task rate, even if other robots' texts have evicted it from the cache since:
# a flood of new vectors under other names evicted a robot's three texts again and again, and it
# was refused rate_limited for bringing back its own (47 of its new episodes, 33 s into the flood).
# At most this many (robot, text) charges are remembered; past it, texts are charged as before.
RECENT_TASKS_KEPT = 65_536
TASK_WINDOW_SECONDS = 60.0
# Ends of episodes a replica does not hold are logged (an episode that moved here after its last
# chunk), with their meta: at most this many a second per robot, after a burst of as many as the
# robot may have open (``max_episodes_per_robot``: all of them may move at once; a v1 end is sent
# once, and one past the rate is not acknowledged, so an acknowledged end's resend can be logged
# later). A robot's 4,500 such ends a second, within its message rate, had written 18 MB of
# log a second; a burst of 20 had lost the outcomes of 20 of 40 episodes ended after a rebalance.
UNHELD_ENDS_PER_SECOND = 10.0


class RobotQuotas:
    """Per-robot message rate and new-task rate. Buckets of robots that have been quiet long
    enough to be full again are dropped by ``sweep``, so names that come and go cost nothing."""

    def __init__(self, message_rate: float, new_tasks_per_minute: int, unheld_end_burst: int) -> None:
        self.message_rate = float(message_rate)
        self.unheld_end_burst = float(max(1, unheld_end_burst))
        # tokens a muted robot's bucket must hold again before it is let in (MUTE_REFILL_SECONDS)
        self.resume_tokens = min(2.0 * self.message_rate, max(1.0, self.message_rate * MUTE_REFILL_SECONDS))
        self.task_rate = new_tasks_per_minute / 60.0
        self.task_burst = float(new_tasks_per_minute)
        self._messages: dict[str, TokenBucket] = {}
        self._tasks: dict[str, TokenBucket] = {}
        self._told: dict[str, float] = {}  # robot -> when it was last answered rate_limited
        # robots over their message rate that were told so less than a second ago (-> when): what
        # they send is dropped unanswered until their bucket refills, so the transport adapter
        # may drop it before reading it (``is_muted``)
        self.muted: dict[str, float] = {}
        self._charged: dict[tuple[str, int], float] = {}  # (robot, hash of the text) -> when charged
        self._unheld_ends: dict[str, TokenBucket] = {}

    def message(self, robot: str, now: float, cost: float = 1.0) -> bool:
        """Count one chunk/end of ``robot`` as ``cost`` messages: True when within its rate. Over
        it, the first message in a second raises ``rate_limited`` (it is answered, so the robot
        learns why); the rest of that second return False and are dropped unanswered, so a flood
        costs the serving thread a dictionary look-up per message, not a reply."""
        if robot in self.muted and self.is_muted(robot, now):
            return False  # told this second, and its bucket has not refilled enough
        bucket = self._messages.get(robot)
        if bucket is None:
            bucket = self._messages[robot] = TokenBucket(self.message_rate, 2.0 * self.message_rate, now)
        if bucket.take(now, cost):
            return True
        try:
            return self.refuse(robot, now, lambda: ProtocolError(
                "rate_limited", f"robot {robot!r} is over {self.message_rate:g} messages/s (robot_rate); "
                                f"more messages in the next second are dropped unanswered"))
        finally:  # told now (raised) or earlier this second (False): muted either way
            self.muted[robot] = self._told[robot]

    def charge(self, robot: str, messages: float) -> None:
        """Count ``messages`` more against ``robot``'s rate (its bucket may go below zero: the
        robot is then refused, and muted, until it has refilled): what its chunk cost over an
        ordinary one (``engine.PYTHON_PATH_COST``)."""
        bucket = self._messages.get(robot)
        if bucket is not None:
            bucket.tokens = max(bucket.tokens - messages, -bucket.burst)

    def is_muted(self, robot: str, now: float) -> bool:
        """Whether ``message(robot, now)`` would drop a message unanswered: over its rate, told
        less than a second ago, and its bucket not yet back to ``resume_tokens``. A robot that
        is not muted any more is forgotten here."""
        told = self.muted.get(robot)
        if told is None:
            return False
        bucket = self._messages.get(robot)
        if (now - told < 1.0 and bucket is not None
                and bucket.tokens + (now - bucket.last) * bucket.rate < self.resume_tokens):
            return True
        del self.muted[robot]
        return False

    def refuse(self, robot: str, now: float, error: Callable[[], ProtocolError]) -> bool:
        """A refusal of ``robot`` over a quota: ``error()`` raised (to be answered) the first time
        in a second, else False (drop it unanswered). The error is made only when raised: a flood
        is dropped at the cost of a look-up, not of formatting a message per drop."""
        if now - self._told.get(robot, -1.0) < 1.0:
            return False
        self._told[robot] = now
        raise error()

    def new_task(self, robot: str, now: float, task_key: object = None) -> None:
        """Count one task text (or vector) of ``robot`` that is not cached, or raise ``rate_limited``.
        ``task_key`` (the cache's key of it): one this robot was charged for in the last minute
        is not charged again (``RECENT_TASKS_KEPT``)."""
        charge = None if task_key is None else (robot, hash(task_key))
        if charge is not None and now - self._charged.get(charge, -TASK_WINDOW_SECONDS) < TASK_WINDOW_SECONDS:
            return
        bucket = self._tasks.get(robot)
        if bucket is None:
            bucket = self._tasks[robot] = TokenBucket(self.task_rate, self.task_burst, now)
        if not bucket.take(now):
            raise ProtocolError("rate_limited", f"robot {robot!r} brought more than {self.task_burst:g} new task texts "
                                                f"in a minute (max_new_tasks_per_minute)")
        if charge is not None and len(self._charged) < RECENT_TASKS_KEPT:
            self._charged.pop(charge, None)  # kept in time order (sweep takes the expired from the front)
            self._charged[charge] = now

    def unheld_end(self, robot: str, now: float) -> bool:
        """Whether an end of an episode not held here may be logged (``UNHELD_ENDS_PER_SECOND``
        after a burst of ``unheld_end_burst``)."""
        bucket = self._unheld_ends.get(robot)
        if bucket is None:
            bucket = self._unheld_ends[robot] = TokenBucket(UNHELD_ENDS_PER_SECOND, self.unheld_end_burst, now)
        return bucket.take(now)

    def sweep(self, now: float) -> None:
        for buckets in (self._messages, self._tasks, self._unheld_ends):
            for robot in [r for r, b in buckets.items() if b.full(now)]:
                del buckets[robot]
        for robot in [r for r, t in self._told.items() if now - t >= 1.0]:
            del self._told[robot]
        # a mute lasts a second at most (is_muted forgets it on the robot's next message; a name
        # that sends nothing more was kept for good: 100,000 over-rate names, 100,000 entries)
        for robot in [r for r, t in self.muted.items() if now - t >= 1.0]:
            del self.muted[robot]
        expired = []
        for charge, t in self._charged.items():  # oldest first
            if now - t < TASK_WINDOW_SECONDS:
                break
            expired.append(charge)
        for charge in expired:
            del self._charged[charge]
