"""A list of label blocks stored as bits: one row per (block, slot present in it), each row that slot and the
block's pixels holding it as 256 bits (``np.packbits``, 32 bytes).

Why: a 16 × 16 block of the label stack is ~80 % zeros and, in ~94 % of blocks, a single slot repeated, so its
256 bytes carry about one bit a pixel. On the real scene a sample's ~610 blocks were 5.9 kB as zstd'd bytes and
are ~3.3 kB as these rows (schemas/README.md, "The compact cache"); decoding is one ``np.unpackbits`` and one
multiply by the rows' slots, and one scattered add for the few blocks holding several slots: with the three
small zstd frames, about what decompressing the 256 bytes a block cost.

Stored form (:func:`encode_block_list` / :func:`decode_block_list`): three arrays of M rows. Rows 0 … n − 1 are
the n blocks in ascending block number, each with its greatest slot; rows n … M − 1 each further (block, slot)
pair, in ascending (block number, slot):

- ``steps`` (M,): first differences of 1 + each row's block number, in the array's integer dtype (modular: the
  first further row's difference is ≤ 0, and wraps in an unsigned dtype; a running sum in that dtype gives the
  numbers back exactly while they fit it). The block rows are where the running sum still ascends strictly;
- ``slots`` (M,), the blocks' dtype: each row's slot, ≥ 1 (a block with no non-zero pixel is one row of slot 1
  and no bits), so a list zero-padded to a longer length has ``count_nonzero(slots)`` rows;
- ``bits`` (M, 32) uint8: which of the block's pixels (row-major) hold the row's slot; the rows of one block
  are disjoint, so the block is the sum of its rows' bits times their slots.

Any list of blocks round-trips exactly: uint8 or uint16 slots, empty blocks, the empty list
(tests/features/test_label_bits.py). Another writer of blocks (a detection-noise setting's changed blocks) uses
the same pair.
"""

from __future__ import annotations

import numpy as np

from lyftprep.features.label_blocks import BLOCK_PX

ROW_BYTES = BLOCK_PX * BLOCK_PX // 8  # one block's pixels as bits
_PIXELS = BLOCK_PX * BLOCK_PX
_MAX_COUNTS = 1 << 20  # per-(block, slot value) counters for the multi-slot blocks, at most


def encode_block_list(
    numbers: np.ndarray, blocks: np.ndarray, step_dtype: np.dtype | type = np.int64
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps (M,) ``step_dtype``, slots (M,) the blocks' dtype, bits (M, 32) uint8) of ``blocks`` (n, 16, 16)
    of uint8 / uint16 slots at strictly ascending block ``numbers`` (n,) ≥ 0 (see the module docstring);
    ``step_dtype`` must hold 1 + the largest number."""
    numbers = np.asarray(numbers, dtype=np.int64)
    blocks = np.asarray(blocks)
    n = numbers.size
    if blocks.shape != (n, BLOCK_PX, BLOCK_PX):
        raise ValueError(f"blocks of shape {blocks.shape} for {n} block numbers: expected ({n}, 16, 16)")
    if blocks.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"label blocks must be uint8 or uint16, not {blocks.dtype}")
    step_dtype = np.dtype(step_dtype)
    if n and (numbers[0] < 0 or (np.diff(numbers) <= 0).any()):
        raise ValueError("block numbers must be >= 0 and strictly ascending")
    if n and numbers[-1] + 1 > np.iinfo(step_dtype).max:
        raise ValueError(f"block number {numbers[-1]} does not fit {step_dtype}")
    flat = blocks.reshape(n, _PIXELS)
    slots = flat.max(axis=1)  # the one per-block reduction; the rest is elementwise or on few blocks
    top = flat == slots[:, None]
    bits = np.packbits(top.reshape(-1)).reshape(n, ROW_BYTES)  # each block's greatest slot's pixels
    occupied = np.packbits((flat != 0).reshape(-1)).reshape(n, ROW_BYTES)
    # the blocks holding another slot too: their occupancy differs from their greatest slot's pixels
    multi = np.flatnonzero((occupied != bits).view(np.uint64).any(axis=1))
    empty = slots == 0
    if empty.any():  # an empty block: one row of slot 1 and no bits
        bits[empty] = 0
        slots[empty] = 1
    rows = np.arange(n)
    if multi.size:
        sub = flat[multi]
        width = int(slots[multi].max()) + 1
        if multi.size * width <= _MAX_COUNTS:  # each multi-slot block's pixel count per slot value
            keys = (np.arange(multi.size)[:, None] * width + sub).reshape(-1)
            owner, values = np.divmod(np.flatnonzero(np.bincount(keys, minlength=multi.size * width)), width)
        else:  # wide uint16 slots: the distinct (block, slot) pairs by sorting
            owner, values = np.divmod(np.unique(np.arange(multi.size)[:, None] * width + sub), width)
        more = (values != 0) & (values != slots[multi][owner])  # the further slots, ascending within a block
        owner, values = owner[more], values[more].astype(flat.dtype)
        rows = np.concatenate([rows, multi[owner]])
        slots = np.concatenate([slots, values])
        bits = np.concatenate([bits, np.packbits(sub[owner] == values[:, None], axis=1)])
    steps = np.diff(numbers[rows] + 1, prepend=0).astype(step_dtype)  # modular where a further row starts
    return steps, slots, bits


# The stored arrays of a block list, in :func:`decode_block_list`'s argument order (the static group's names)
LABEL_ARRAYS = ("label_steps", "label_slots", "label_bits")


def decode_block_list(steps: np.ndarray, slots: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(numbers (n,) int32 ascending, blocks (n, 16, 16) of ``slots``' dtype): the list
    :func:`encode_block_list` stored, from its arrays as stored (zero-padded rows past the last are ignored)."""
    m = int(np.count_nonzero(slots))
    if m == 0:
        return np.zeros(0, dtype=np.int32), np.zeros((0, BLOCK_PX, BLOCK_PX), dtype=slots.dtype)
    rows = np.cumsum(steps[:m], dtype=steps.dtype)  # 1 + each row's block number (modular, as stored)
    drop = np.flatnonzero(rows[1:] <= rows[:-1])
    n = int(drop[0]) + 1 if drop.size else m
    numbers = rows[:n].astype(np.int32)
    numbers -= 1
    out = _expand(bits[:n], slots[:n])
    if n < m:  # the further slots of multi-slot blocks: disjoint from the block's other rows, so added
        owner = np.searchsorted(numbers, rows[n:].astype(np.int32) - 1)
        more = _expand(bits[n:m], slots[n:m])
        again = np.flatnonzero(owner[1:] == owner[:-1]) + 1  # a block's third or later slot (rare)
        if not again.size:
            out[owner] += more
        else:  # in rounds, each adding at most one row to a block (a fancy += keeps one of repeated indices)
            first = np.ones(owner.size, dtype=bool)
            first[again] = False
            at = np.arange(owner.size)
            rank = at - np.maximum.accumulate(np.where(first, at, 0))
            for r in range(int(rank.max()) + 1):
                sel = rank == r
                out[owner[sel]] += more[sel]
    return numbers, out.reshape(n, BLOCK_PX, BLOCK_PX)


def _expand(bits: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """(M, 256) pixels: each row's bits times its slot."""
    out = np.unpackbits(bits.reshape(-1)).reshape(-1, _PIXELS)
    if slots.dtype != np.uint8:
        out = out.astype(slots.dtype)
    out *= slots[:, None]
    return out
