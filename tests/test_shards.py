"""Rendezvous ownership of the 256 shards, by groups of 16 (sidecar/shards.py)."""

from __future__ import annotations

import subprocess
import sys

from actprobe.sidecar.shards import ALL_SHARDS, GROUPS, owned_shards, owner, subscription_units, weight


def test_one_replica_owns_every_shard():
    assert owned_shards("a", ["a"]) == list(ALL_SHARDS)
    assert owned_shards("a", []) == list(ALL_SHARDS)


def test_replicas_own_disjoint_sets_covering_all_shards():
    ids = ["w0", "w1", "w2"]
    sets = [set(owned_shards(i, ids)) for i in ids]
    assert set().union(*sets) == set(ALL_SHARDS)
    assert sum(len(s) for s in sets) == 256
    assert all(len(s) >= 16 for s in sets)  # every replica gets a share (16 groups: coarse balance)


def test_owned_shards_are_sorted_two_hex_digit_ids():
    shards = owned_shards("w1", ["w0", "w1"])
    assert shards == sorted(shards)
    assert all(len(s) == 2 and int(s, 16) < 256 and s == s.lower() for s in shards)


def test_a_leaving_replica_moves_only_its_own_shards():
    before = {s: owner(s, ["a", "b", "c"]) for s in ALL_SHARDS}
    after = {s: owner(s, ["a", "b"]) for s in ALL_SHARDS}
    moved = {s for s in ALL_SHARDS if before[s] != after[s]}
    assert moved == {s for s in ALL_SHARDS if before[s] == "c"}


def test_a_joining_replica_takes_shards_only_from_others_not_shuffles_them():
    before = {s: owner(s, ["a", "b"]) for s in ALL_SHARDS}
    after = {s: owner(s, ["a", "b", "c"]) for s in ALL_SHARDS}
    assert all(after[s] in (before[s], "c") for s in ALL_SHARDS)


def test_ownership_does_not_depend_on_the_order_the_ids_were_seen():
    assert owned_shards("b", ["a", "b", "c"]) == owned_shards("b", ["c", "b", "a"])


def test_weight_is_stable_across_processes():
    code = "from actprobe.sidecar.shards import weight; print(weight('7f', 'replica-1'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert int(out) == weight("7f", "replica-1")


def test_a_replica_owns_whole_groups_of_sixteen_shards():
    for ids in (["a", "b"], ["w0", "w1", "w2"], [f"r{i}" for i in range(5)]):
        for rid in ids:
            owned = set(owned_shards(rid, ids))
            assert owned == {s for s in ALL_SHARDS if s[0] in {x[0] for x in owned}}


def test_subscription_units_cover_exactly_the_shards_with_group_wildcards():
    owned = [f"3{d}" for d in GROUPS] + ["a1", "ff"]
    assert subscription_units(owned) == ["3$*", "a1", "ff"]
    assert subscription_units(ALL_SHARDS) == ["*"]
    assert subscription_units([]) == []
    ids = ["w0", "w1", "w2"]
    for rid in ids:
        units = subscription_units(owned_shards(rid, ids))
        assert units and all(u.endswith("$*") for u in units)  # rendezvous owners: one key per group
