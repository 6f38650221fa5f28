"""Which replica serves which shard (DESIGN §10): rendezvous hashing over the live replica ids.

Every replica sees the same set of ``{prefix}/@sidecar/{id}`` liveliness tokens, so every replica
computes the same owner for each of the 256 shards with no coordinator and no static config.
The unit that moves is a shard *group*: the 16 shards that share their first hex digit (``a0`` to
``af`` are group ``a``). Group ``g`` goes to the id with the highest ``weight(g, id)``. When a
replica leaves, only its groups move (each to the replica with the next-highest weight); when one
joins, it takes about 1/N of the groups, each from a single previous owner.

Why groups: a group is one key expression (``{prefix}/a$*/...``), so a replica subscribes with
at most 16 subscriptions instead of up to 256. Zenoh's cost per message grows with the number of
subscriptions, on the replica and on every router between it and the robots: with per-shard
subscriptions, two replicas behind a router served 2,800 chunks/s where one served 13,000
(docs/replicas.md). The price is coarser balance (16 units: two replicas get 8 +- 2 groups each)
and at most 16 replicas sharing a prefix. ``subscription_units`` turns any set of shards (pinned
ones included) into the fewest key-expression chunks that cover it.

The weight is the first 8 bytes of ``blake2b("{group}/{id}")``: stable across processes,
machines and Python versions (``hash()`` is salted per process), and independent per group.
"""

from __future__ import annotations

import hashlib
from typing import Iterable

from ..clients.protocol import SHARDS, is_key_chunk

ALL_SHARDS: tuple[str, ...] = tuple(f"{i:02x}" for i in range(SHARDS))
GROUPS: tuple[str, ...] = tuple(f"{i:x}" for i in range(16))  # a shard's group: its first hex digit


def weight(unit: str, replica_id: str) -> int:
    """The rendezvous weight of ``replica_id`` for a shard group (a 64-bit integer)."""
    digest = hashlib.blake2b(f"{unit}/{replica_id}".encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(shard: str, replica_ids: Iterable[str]) -> str | None:
    """The replica that owns ``shard`` (that is, its group) among ``replica_ids`` (None when there
    is none). Ties, which a 64-bit hash makes vanishingly rare, go to the larger id so the choice
    stays total."""
    group = shard[0]
    best: tuple[int, str] | None = None
    for rid in replica_ids:
        key = (weight(group, rid), rid)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def owned_shards(replica_id: str, replica_ids: Iterable[str]) -> list[str]:
    """The sorted shards ``replica_id`` owns when ``replica_ids`` are live (it counts itself in
    even when its own token has not been seen yet: a replica always serves while it runs)."""
    ids = set(replica_ids) | {replica_id}
    groups = {g for g in GROUPS if owner(g + "0", ids) == replica_id}
    return [s for s in ALL_SHARDS if s[0] in groups]


def subscription_units(shards: Iterable[str]) -> list[str]:
    """The fewest key-expression chunks covering ``shards``: ``"a$*"`` for a whole group, the
    shard itself otherwise (``"*"`` for all 256)."""
    owned = set(shards)
    if len(owned) == len(ALL_SHARDS):
        return ["*"]
    units = []
    for g in GROUPS:
        members = [f"{g}{d}" for d in GROUPS]
        if all(m in owned for m in members):
            units.append(f"{g}$*")
        else:
            units.extend(m for m in members if m in owned)
    return units


def pinned_token_key(prefix: str, replica_id: str) -> str:
    """A liveliness token a ``--shard``-pinned replica declares before its sidecar token: the
    automatic replicas leave it out of the rendezvous (it serves its pins, not a share)."""
    return f"{prefix}/@sidecar/{replica_id}/pinned"


def parse_replica_token(key: str, prefix: str) -> tuple[str, bool] | None:
    """(replica id, pinned) of a ``{prefix}/@sidecar/{id}`` or ``.../{id}/pinned`` token key;
    None for any other key, and for an id no sidecar can have (every sidecar's id, ``--id`` or
    random, is a key chunk ``[A-Za-z0-9_.-]{1,64}``): a token such as ``@sidecar/@x`` must not
    take shards from the replicas."""
    head = f"{prefix}/@sidecar/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if is_key_chunk(parts[0]) and (len(parts) == 1 or (len(parts) == 2 and parts[1] == "pinned")):
        return parts[0], len(parts) == 2
    return None
