"""Whether the other replicas on this prefix serve what this one serves.

Replicas share the shards of one prefix, and an episode moves between them when one dies or
joins (DESIGN §10). Its scores go on identical to an undisturbed run only if both replicas
serve the same model files at the same alpha and accept the same chunks. Nothing in the shard
protocol checks that, so a replica started with another ``--alpha`` or an older model would
silently change the scores (and the alerts) of every episode that moves to it.

So each replica publishes its ``settings`` in its status document (``serving_settings``), and
when another replica's token appears it asks that replica's status once and compares. A
difference is logged as a warning (once per replica start) and listed in this replica's status
document (``replica_settings_differ``) and /metrics, until that replica goes. Serving goes on:
refusing to serve would take a robot's monitor away over a setting the operator may be
changing on purpose (a rolling upgrade). The status query is asynchronous (a Zenoh callback):
the serving thread never waits for another replica.
"""

from __future__ import annotations

import json
import logging
import threading
from typing import Any, Callable

from ..clients import protocol as proto

log = logging.getLogger("actprobe.sidecar")

STATUS_QUERY_SECONDS = 5.0  # how long the other replica's status may take to answer
NOT_REPORTED = "not reported (a sidecar before this check)"


def serving_settings(config, probe, tau: float) -> dict[str, Any]:
    """What must agree between replicas for a moved episode to be scored and refused the same:
    the model files, the operating point and the limits that decide which chunks are taken."""
    return {
        "model_digest": getattr(probe, "digest", "") or "",
        "alpha": float(config.alpha),
        "tau": float(tau),
        "protocol": proto.VERSION,
        "max_payload": int(config.max_payload),
        "max_horizon": int(config.max_horizon),
        "max_dim": int(config.max_dim),
        "max_task_chars": int(config.max_task_chars),
        "max_meta_bytes": int(config.max_meta_bytes),
        "idle_timeout": float(config.idle_timeout),
    }


def differences(mine: dict[str, Any], theirs: Any) -> dict[str, dict[str, Any]]:
    """The settings in which ``theirs`` (another replica's status ``settings``) differs from
    ``mine``: {name: {"here": mine, "there": theirs}}; a document without settings is one
    difference (``settings``)."""
    if not isinstance(theirs, dict):
        return {"settings": {"here": "reported", "there": NOT_REPORTED}}
    return {name: {"here": value, "there": theirs.get(name)} for name, value in mine.items()
            if theirs.get(name) != value}


class PeerSettings:
    """The other live replicas' settings as far as they differ from this one's. ``joined`` and
    ``left`` are called on the serving thread; the replies come on Zenoh threads (under a lock)."""

    def __init__(self, own_id: str, prefix: str, settings: dict[str, Any],
                 get: Callable[..., Any]) -> None:
        self.own_id, self.prefix, self.settings = own_id, prefix, settings
        self._get = get  # session.get
        self._lock = threading.Lock()
        self._asked: set[str] = set()  # live replicas asked since their token appeared
        self._differ: dict[str, dict[str, dict[str, Any]]] = {}

    def joined(self, replica: str) -> None:
        """A replica's token appeared: ask its status once (again after it has gone and come back)."""
        with self._lock:
            if replica == self.own_id or replica in self._asked:
                return
            self._asked.add(replica)
        try:
            self._get(proto.status_key(self.prefix, replica), handler=lambda reply: self._answer(replica, reply),
                      timeout=STATUS_QUERY_SECONDS)
        except Exception as exc:  # noqa: BLE001 - the session is closing: nothing to compare then
            log.debug("cannot ask replica %s for its settings: %s", replica, exc)

    def left(self, replica: str) -> None:
        with self._lock:
            self._asked.discard(replica)
            self._differ.pop(replica, None)

    def differing(self) -> dict[str, dict[str, dict[str, Any]]]:
        """{replica id: its differences} for the live replicas that differ (the status document's
        ``replica_settings_differ``)."""
        with self._lock:
            return {rid: dict(d) for rid, d in sorted(self._differ.items())}

    def _answer(self, replica: str, reply) -> None:  # a Zenoh thread: parse, compare, note
        if reply.ok is None:
            return
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            return
        if not isinstance(doc, dict) or doc.get("id") != replica:
            return
        found = differences(self.settings, doc.get("settings"))
        with self._lock:
            if replica not in self._asked:  # gone meanwhile
                return
            if found:
                self._differ[replica] = found
            else:
                self._differ.pop(replica, None)
        if found:
            shown = ", ".join(f"{name} {d['here']!r} here, {d['there']!r} there" for name, d in list(found.items())[:4])
            log.warning("replica %s on prefix %r serves other settings than this one (%s): episodes that move "
                        "between them will not be scored the same; start every replica with the same model and "
                        "settings", proto.short(replica), self.prefix, shown)
