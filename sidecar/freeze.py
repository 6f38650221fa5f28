"""Whether this process was stopped long enough for the other replicas to take it for gone.

A replica that is frozen (SIGSTOP, a paused container or VM, a host that stops scheduling it)
says nothing while it is stopped, so after its Zenoh lease the others take its shards and the
clients resend what it had not answered to them. When it runs again, its sockets still hold
what clients sent it just before its lease ran out: scored there, those chunks were scored
twice, and the logs held a second alert record of the same episode (a fault test, 8 of 8
episodes). ``Sidecar`` asks this watch on every turn of its serving loop and, after a freeze
longer than its lease, leaves and joins again instead of serving those chunks
(``Sidecar._after_freeze``).

A freeze is a gap between two beats of the tick thread longer than ``threshold`` in which the
process used little CPU time. The CPU test tells a stopped process from a busy one: a serving
thread that holds the GIL for a long batch also keeps the tick thread from beating, but its
process's CPU time grows with the wall time, and its Zenoh threads went on sending keep-alives.
"""

from __future__ import annotations

import time

# A gap counts as a freeze when the process's CPU time grew by less than this share of it.
CPU_SHARE = 0.5


class FreezeWatch:
    def __init__(self, threshold: float) -> None:
        self.threshold = threshold
        self._beat = time.monotonic()
        self._cpu = time.process_time()
        self._seen = 0.0  # the length of a freeze the tick thread saw, not taken yet

    def _freeze(self, now: float, cpu: float) -> float:
        gap = now - self._beat
        return gap if gap > self.threshold and cpu - self._cpu < CPU_SHARE * gap else 0.0

    def beat(self) -> None:
        """The tick thread, every TICK_SECONDS."""
        now, cpu = time.monotonic(), time.process_time()
        gap = self._freeze(now, cpu)
        if gap:
            self._seen = gap
        self._beat, self._cpu = now, cpu

    def take(self, now: float) -> float:
        """The serving thread, each turn: the length of a freeze not taken yet, else 0.0. It looks
        at the gap itself too: after a freeze either thread may run first."""
        if self._seen:
            gap, self._seen = self._seen, 0.0
            return gap
        if now - self._beat <= self.threshold:
            return 0.0
        cpu = time.process_time()
        gap = self._freeze(now, cpu)
        if gap:  # taken here: the tick thread's next beat does not see it again
            self._beat, self._cpu = now, cpu
        return gap
