"""Every open episode's previous chunk (what the next step's TCE compares with), one block per
chunk shape.

A fleet mixes policies: ACT emits 100 x 14 chunks, π0 50 x 7, GR00T 16 x D. One block sized to
the largest chunk seen would make every episode pay for the largest policy (100,000 episodes in
a 100 x 32 block are 1.3 GB); so each shape (H, D) has its own block of rows, and an episode
holds one row in the block of its last chunk's shape. The usual round -- chunks of one shape,
whose episodes' previous chunks share it -- is one gather and one scatter; anything else is
assembled chunk by chunk.

Rows are taken in ``reserve`` (when a chunk is accepted, so that running out of memory refuses
that chunk, before any state changes) and released when an episode closes or changes shape; a
block no episode uses any more gives its memory back (``drop_empty_blocks``, on the idle sweep).
A block grows by doubling, so an episode costs at most twice its own chunk.
"""

from __future__ import annotations

import numpy as np

# float32 holds what policies emit (π0, diffusion policies and our clients send float32) exactly
# and halves the memory; a float64 chunk is kept to float32 precision (TCE then differs from
# offline by ~1e-7 relative).
PREV_DTYPE = np.float32


class PrevChunks:
    def __init__(self, slots: int = 0) -> None:
        self.blocks: list[np.ndarray] = []  # block id -> (rows, H, D)
        self.shapes: list[tuple[int, int]] = []  # block id -> (H, D)
        self._ids: dict[tuple[int, int], int] = {}
        self._free: list[list[int]] = []  # block id -> free rows
        self._reserved: list[int] = []  # block id -> rows promised to chunks not stored yet
        self.block = np.full(slots, -1, np.int32)  # slot -> block id of its previous chunk (-1: none)
        self.row = np.zeros(slots, np.int32)  # slot -> row in that block

    def grow_slots(self, slots: int) -> None:
        old = len(self.block)
        if slots > old:
            self.block = np.concatenate([self.block, np.full(slots - old, -1, np.int32)])
            self.row = np.concatenate([self.row, np.zeros(slots - old, np.int32)])

    # ---- before a chunk is accepted -------------------------------------------------------------
    def reserve(self, h: int, d: int, slot: int | None) -> None:
        """Make room to store a (h, d) chunk of ``slot`` (None: an episode not open yet) in this
        batch. MemoryError here, never while storing."""
        b = self._id(h, d)
        # .item(): a numpy scalar compared with an int costs ~3 us here (this is per chunk)
        if slot is not None and self.block.item(slot) == b:
            return  # it keeps its row
        self._reserved[b] += 1
        free = self._free[b]
        if len(free) < self._reserved[b]:
            rows = len(self.blocks[b])
            new_rows = max(2 * rows, rows + self._reserved[b] - len(free), 16)
            grown = np.zeros((new_rows, h, d), PREV_DTYPE)  # pages are mapped when first written
            grown[:rows] = self.blocks[b]
            self.blocks[b] = grown
            free.extend(range(new_rows - 1, rows - 1, -1))

    def batch_done(self) -> None:
        """The batch's chunks are stored (or were refused): no promise is outstanding."""
        self._reserved = [0] * len(self._reserved)

    # ---- the scoring path -----------------------------------------------------------------------
    def gather(self, slots: np.ndarray | slice, d: int) -> tuple[np.ndarray, np.ndarray]:
        """(prev (n, L, d), prev_len (n,)) of these episodes, for ``tce_batch``. An episode with
        no previous chunk (step 0) gets length 0 and whatever values: its TCE is not used."""
        bids = self.block[slots]
        n = len(bids)
        b = int(bids.max())
        if b < 0:
            return np.zeros((n, 1, d), PREV_DTYPE), np.zeros(n, np.int64)
        if self.shapes[b][1] == d and bool(((bids == b) | (bids < 0)).all()):  # the usual round
            lens = np.where(bids < 0, 0, self.shapes[b][0]).astype(np.int64)
            return self.blocks[b][self.row[slots]], lens  # a step-0 slot's row is 0 (release)
        lens = np.array([self.shapes[i][0] if i >= 0 else 0 for i in bids.tolist()], np.int64)
        prev = np.zeros((n, max(int(lens.max()), 1), d), PREV_DTYPE)
        for j, (i, r) in enumerate(zip(bids.tolist(), self.row[slots].tolist())):
            if i >= 0:
                h, dim = self.shapes[i]
                prev[j, :h, : min(dim, d)] = self.blocks[i][r, :, :d]
        return prev, lens

    def store(self, slots: np.ndarray | slice, cur: np.ndarray, lens: np.ndarray) -> None:
        """Keep each chunk (``cur[j, :lens[j]]``, zero-padded rows beyond) as its episode's
        previous chunk."""
        d = cur.shape[2]
        if int(lens.min()) == cur.shape[1]:  # one shape
            b = self._ids[(cur.shape[1], d)]
            bids = self.block[slots]
            if not bool((bids == b).all()):
                for slot in _slot_list(slots, bids != b):
                    self._move(slot, b)
            self.blocks[b][self.row[slots]] = cur
            return
        for j, slot in enumerate(_slot_list(slots)):
            h = int(lens[j])
            b = self._ids[(h, d)]
            if self.block.item(slot) != b:
                self._move(slot, b)
            self.blocks[b][self.row[slot]] = cur[j, :h]

    def block_id(self, h: int, d: int) -> int | None:
        """The block of (h, d) chunks, if one was made (``reserve`` makes it)."""
        return self._ids.get((h, d))

    def move(self, slot: int, b: int) -> None:
        """Give ``slot`` its reserved row in block ``b`` (the compiled round then stores there)."""
        if self.block.item(slot) != b:
            self._move(slot, b)

    def drop_empty_blocks(self) -> None:
        """Give back the memory of shapes no open episode uses any more (between batches)."""
        for b, block in enumerate(self.blocks):
            if len(block) and len(self._free[b]) == len(block) and not self._reserved[b]:
                self.blocks[b] = block[:0].copy()
                self._free[b] = []

    def chunk(self, slot: int) -> np.ndarray | None:
        """The previous chunk kept for ``slot`` (a copy), or None."""
        b = int(self.block[slot])
        return None if b < 0 else self.blocks[b][self.row[slot]].copy()

    def release(self, slot: int) -> None:
        b = int(self.block[slot])
        if b >= 0:
            self._free[b].append(int(self.row[slot]))
            self.block[slot] = -1
            self.row[slot] = 0  # no row: a stale index into one block must not be read in another

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.blocks) + self.block.nbytes + self.row.nbytes

    # ---- internals ------------------------------------------------------------------------------
    def _id(self, h: int, d: int) -> int:
        b = self._ids.get((h, d))
        if b is None:
            b = self._ids[(h, d)] = len(self.blocks)
            self.blocks.append(np.zeros((0, h, d), PREV_DTYPE))
            self.shapes.append((h, d))
            self._free.append([])
            self._reserved.append(0)
        return b

    def _move(self, slot: int, b: int) -> None:
        self.release(slot)
        self.block[slot] = b
        self.row[slot] = self._free[b].pop()  # reserved when the chunk was accepted


def _slot_list(slots: np.ndarray | slice, mask: np.ndarray | None = None) -> list[int]:
    ids = np.arange(slots.start, slots.stop) if isinstance(slots, slice) else np.asarray(slots)
    return (ids if mask is None else ids[mask]).tolist()
