"""Which replica serves which shard (DESIGN §10): rendezvous hashing over the live replica ids.

Every replica sees the same set of ``{prefix}/@sidecar/{id}`` liveliness tokens, so every replica
computes the same owner for each of the 256 shards with no coordinator and no static config:
shard ``s`` goes to the id with the highest ``weight(s, id)``. When a replica leaves, only its
shards move (each to the replica with the next-highest weight); when one joins, it takes about
1/N of the shards, each from a single previous owner.

The weight is the first 8 bytes of ``blake2b("{shard}/{id}")``: stable across processes,
machines and Python versions (``hash()`` is salted per process), and independent per shard.
"""

from __future__ import annotations

import hashlib
from typing import Iterable

ALL_SHARDS: tuple[str, ...] = tuple(f"{i:02x}" for i in range(256))


def weight(shard: str, replica_id: str) -> int:
    """The rendezvous weight of ``replica_id`` for ``shard`` (a 64-bit integer)."""
    digest = hashlib.blake2b(f"{shard}/{replica_id}".encode("utf-8"), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(shard: str, replica_ids: Iterable[str]) -> str | None:
    """The replica that owns ``shard`` among ``replica_ids`` (None when there is none). Ties,
    which a 64-bit hash makes vanishingly rare, go to the larger id so the choice stays total."""
    best: tuple[int, str] | None = None
    for rid in replica_ids:
        key = (weight(shard, rid), rid)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def owned_shards(replica_id: str, replica_ids: Iterable[str]) -> list[str]:
    """The sorted shards ``replica_id`` owns when ``replica_ids`` are live (it counts itself in
    even when its own token has not been seen yet: a replica always serves while it runs)."""
    ids = set(replica_ids) | {replica_id}
    return [s for s in ALL_SHARDS if owner(s, ids) == replica_id]


def pinned_token_key(prefix: str, replica_id: str) -> str:
    """A liveliness token a ``--shard``-pinned replica declares before its sidecar token: the
    automatic replicas leave it out of the rendezvous (it serves its pins, not a share)."""
    return f"{prefix}/@sidecar/{replica_id}/pinned"


def parse_replica_token(key: str, prefix: str) -> tuple[str, bool] | None:
    """(replica id, pinned) of a ``{prefix}/@sidecar/{id}`` or ``.../{id}/pinned`` token key;
    None for any other key."""
    head = f"{prefix}/@sidecar/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) == 1 and parts[0]:
        return parts[0], False
    if len(parts) == 2 and parts[0] and parts[1] == "pinned":
        return parts[0], True
    return None
