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
from typing import TYPE_CHECKING, Any, Callable

from ..clients import protocol as proto

if TYPE_CHECKING:
    from ..models.serving_probe import ServingProbe
    from .config import ServeConfig

log = logging.getLogger("actprobe.sidecar")

STATUS_QUERY_SECONDS = 5.0  # how long the other replica's status may take to answer
ASKS = 3  # times a replica is asked (again after RETRY_SECONDS) while it answers busy, or nothing
RETRY_SECONDS = 2.0
# A real status document is a few kB (its episode list is not asked for). A bigger answer, or a
# value that is not a plain scalar, comes from no sidecar: it is not parsed, or not kept. A fake
# replica's 500 MB answer had been kept and written into every status answer of this replica,
# 2.3 s of its serving thread each.
MAX_STATUS_BYTES = 64 << 10
NOT_REPORTED = "not reported (a sidecar before this check)"
NOT_A_SETTING = "(not a setting any sidecar sends)"
MAX_LISTED = 64  # replicas listed as differing, at most (tokens are cheap to declare)


def serving_settings(config: ServeConfig, probe: ServingProbe, tau: float) -> dict[str, Any]:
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
    difference (``settings``). Only plain scalars of theirs are kept (``_plain``)."""
    if not isinstance(theirs, dict):
        return {"settings": {"here": "reported", "there": NOT_REPORTED}}
    return {name: {"here": value, "there": _plain(theirs.get(name))} for name, value in mine.items()
            if theirs.get(name) != value}


def _plain(value: Any) -> Any:
    """``value`` if it is what a sidecar's setting can be (a short string, a number, a bool or
    null), else a marker: what is kept of a peer's answer is small and flat."""
    if value is None or isinstance(value, (bool, int, float)) or (isinstance(value, str) and len(value) <= 128):
        return value
    return NOT_A_SETTING


class PeerSettings:
    """The other live replicas' settings as far as they differ from this one's. ``joined`` and
    ``left`` are called on the serving thread; the replies come on Zenoh threads (under a lock)."""

    def __init__(self, own_id: str, prefix: str, settings: dict[str, Any],
                 get: Callable[..., Any]) -> None:
        self.own_id, self.prefix, self.settings = own_id, prefix, settings
        self._get = get  # session.get
        self._lock = threading.Lock()
        # live replicas -> the generation of their token (a replica that leaves and comes back
        # is asked anew, and a late answer to the old question is not taken for the new one)
        self._asked: dict[str, int] = {}
        self._generation = 0
        self._answered: set[tuple[str, int]] = set()  # (replica, generation) whose answer came
        self._differ: dict[str, dict[str, dict[str, Any]]] = {}

    def joined(self, replica: str) -> None:
        """A replica's token appeared: ask its status (again after it has gone and come back)."""
        with self._lock:
            if replica == self.own_id or replica in self._asked:
                return
            self._generation += 1
            self._asked[replica] = gen = self._generation
        self._ask(replica, gen, ASKS)

    def left(self, replica: str) -> None:
        with self._lock:
            gen = self._asked.pop(replica, None)
            self._answered.discard((replica, gen))
            self._differ.pop(replica, None)

    def _ask(self, replica: str, gen: int, asks_left: int) -> None:
        """One status query (a Zenoh callback takes the answer); when it ends unanswered (busy,
        or no reply), asked again after RETRY_SECONDS, ``asks_left`` times in all."""
        import zenoh

        def done() -> None:  # the query is over (a Zenoh thread): never block here
            with self._lock:
                again = self._asked.get(replica) == gen and (replica, gen) not in self._answered
            if again and asks_left > 1:
                timer = threading.Timer(RETRY_SECONDS, self._ask, (replica, gen, asks_left - 1))
                timer.daemon = True
                timer.start()

        try:
            self._get(proto.status_key(self.prefix, replica),
                      handler=zenoh.handlers.Callback(lambda reply: self._answer(replica, gen, reply), done),
                      timeout=STATUS_QUERY_SECONDS)
        except Exception as exc:  # noqa: BLE001 - the session is closing: nothing to compare then
            log.debug("cannot ask replica %s for its settings: %s", replica, exc)

    def differing(self) -> dict[str, dict[str, dict[str, Any]]]:
        """{replica id: its differences} for the live replicas that differ (the status document's
        ``replica_settings_differ``)."""
        with self._lock:
            return {rid: dict(d) for rid, d in sorted(self._differ.items())}

    def _answer(self, replica: str, gen: int, reply) -> None:  # a Zenoh thread: parse, compare, note
        if reply.ok is None:
            return
        try:
            payload = reply.ok.payload.to_bytes()
            if len(payload) > MAX_STATUS_BYTES:
                return
            doc = json.loads(payload)
            if not isinstance(doc, dict) or doc.get("id") != replica:
                return
            found = differences(self.settings, doc.get("settings"))
        except Exception:  # noqa: BLE001 - what no sidecar sends (RecursionError on deep nesting too)
            return
        with self._lock:
            if self._asked.get(replica) != gen:  # gone meanwhile, or a later token's
                return
            self._answered.add((replica, gen))
            if found and (replica in self._differ or len(self._differ) < MAX_LISTED):
                self._differ[replica] = found
            else:
                self._differ.pop(replica, None)
        if found:
            shown = ", ".join(f"{name} {proto.short(d['here'])} here, {proto.short(d['there'])} there"
                              for name, d in list(found.items())[:4])
            log.warning("replica %s on prefix %s serves other settings than this one (%s): episodes that move "
                        "between them will not be scored the same; start every replica with the same model and "
                        "settings", proto.short(replica), proto.short(self.prefix), shown)

    def compared(self) -> set[str]:
        """The live replicas whose settings were compared (answered)."""
        with self._lock:
            return {rid for rid, gen in self._asked.items() if (rid, gen) in self._answered}
