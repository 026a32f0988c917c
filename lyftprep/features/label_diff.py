"""A label stack stored as the blocks where it differs from another: what a detection-noise setting keeps.

A setting that changes the detections changes the occupancy, but only where a box was missed, added or moved:
a missed box touches the 1-4 blocks it covered at each step it appears in, so storing the changed 16 × 16
blocks (:mod:`lyftprep.features.label_blocks`) of the noisy stack against the static group's costs a few blocks
a sample, not a copy. A block that empties under the setting is stored as a block of zeros.

``encode_changed`` / ``decode_changed`` are the boundary where the changed blocks' bytes are encoded: as the
static group's label-bit rows (:mod:`lyftprep.features.label_bits`; three arrays, zstd'd per sample by the shard
writer). Measured on the real scene (246 samples, zstd level 1, bytes a sample of the changed blocks): jitter-0.3m
raw slots 5,911 → bits 3,143; yawjitter-5deg 5,269 → 2,849; drop-p0.1 111 → 106. Rejected, same data: the XOR of
each slot's pixels against the static block, as bits (3,837; 2,368; 410: a moved box flips its edge pixels,
~1 px wide at 0.25 m a pixel, which is no sparser than the mask) and the XOR of the raw slots (6,766; 3,426; 629).
The block numbers are the rows' first column (``steps``), so they are not stored again.
"""

from __future__ import annotations

import numpy as np

from lyftprep.features.label_bits import decode_block_list, encode_block_list


def block_difference(
    base_numbers: np.ndarray, base_blocks: np.ndarray, numbers: np.ndarray, blocks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(numbers (n,) int32 ascending, blocks (n, 16, 16)) of every block whose content under (``numbers``,
    ``blocks``) differs from (``base_numbers``, ``base_blocks``); a block present only in the base comes back
    as zeros. Blocks come in the wider of the two dtypes."""
    dtype = np.promote_types(base_blocks.dtype, blocks.dtype)
    union = np.union1d(base_numbers, numbers).astype(np.int64)
    a = np.zeros((union.size, *base_blocks.shape[1:]), dtype=dtype)
    b = np.zeros_like(a)
    a[np.searchsorted(union, base_numbers)] = base_blocks
    b[np.searchsorted(union, numbers)] = blocks
    changed = (a != b).any(axis=(1, 2))  # (no reshape: the empty stack has no -1 to infer)
    return union[changed].astype(np.int32), np.ascontiguousarray(b[changed])


def apply_block_difference(
    base_numbers: np.ndarray, base_blocks: np.ndarray, numbers: np.ndarray, blocks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The stack's non-empty blocks after the changes (``numbers``, ``blocks``) replace the base's: the inverse
    of :func:`block_difference` (the base returned as it is when nothing changed)."""
    if numbers.size == 0:
        return base_numbers, base_blocks
    dtype = np.promote_types(base_blocks.dtype, blocks.dtype)
    at = np.minimum(np.searchsorted(numbers, base_numbers), numbers.size - 1)  # both ascending: no hashing
    keep = numbers[at] != base_numbers
    nonempty = blocks.reshape(blocks.shape[0], -1).any(axis=1)
    all_numbers = np.concatenate([base_numbers[keep], numbers[nonempty]]).astype(np.int32)
    all_blocks = np.concatenate([base_blocks[keep].astype(dtype, copy=False), blocks[nonempty].astype(dtype)])
    order = np.argsort(all_numbers, kind="stable")
    return all_numbers[order], np.ascontiguousarray(all_blocks[order])


def encode_changed(numbers: np.ndarray, blocks: np.ndarray, step_dtype: np.dtype | type = np.int64):
    """(steps, slots, bits): the stored form of a sample's changed blocks (``numbers`` ascending, ``blocks``
    (n, 16, 16); an emptied block as zeros) — :func:`lyftprep.features.label_bits.encode_block_list`'s rows."""
    return encode_block_list(numbers, blocks, step_dtype)


def decode_changed(steps: np.ndarray, slots: np.ndarray, bits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(numbers, blocks) of the changed blocks from their stored rows (the inverse of :func:`encode_changed`;
    zero-padded rows ignored)."""
    return decode_block_list(steps, slots, bits)


# The stored arrays of the changed blocks, in :func:`decode_changed`'s argument order (the detections group's)
CHANGED_ARRAYS = ("changed_steps", "changed_slots", "changed_bits")


def merge_changed(
    static: tuple[np.ndarray, np.ndarray, np.ndarray], changed: tuple[np.ndarray, np.ndarray, np.ndarray]
):
    """(numbers, blocks) of the stack after the changed blocks replace the static ones, from both lists' stored
    rows ((steps, slots, bits) each, as stored: zero-padded): what :func:`apply_block_difference` gives for the
    two lists decoded, but the static rows of replaced blocks are dropped before they are expanded (a setting that
    moves every box replaces ~95 % of them: expanding them was half the merge) and the result is written in
    place rather than concatenated and sorted. Measured on the real scene (246 samples, ms a sample): jitter-0.3m
    0.57 → 0.36, yawjitter-5deg 0.28 → 0.24; drop-p0.1 (few changes: the plain merge) 0.18."""
    numbers, blocks = decode_block_list(*changed)
    if numbers.size == 0:
        return decode_block_list(*static)
    steps, slots, bits = static
    m = int(np.count_nonzero(slots))
    if 4 * numbers.size < m:  # few changes (missed boxes): filtering the rows costs more than it saves
        return apply_block_difference(*decode_block_list(*static), numbers, blocks)
    row_number = np.cumsum(steps[:m], dtype=steps.dtype).astype(np.int64) - 1  # each static row's block
    at = np.minimum(np.searchsorted(numbers, row_number), numbers.size - 1)
    keep = numbers[at] != row_number  # rows of blocks the changes leave as they are (a further row: its block's)
    kept = row_number[keep]
    base_numbers, base_blocks = decode_block_list(
        np.diff(kept + 1, prepend=0).astype(steps.dtype), slots[:m][keep], bits[:m][keep]
    )
    nonempty = blocks.any(axis=(1, 2))
    new_numbers = numbers[nonempty]
    dtype = np.promote_types(base_blocks.dtype, blocks.dtype)
    total = base_numbers.size + new_numbers.size
    out_numbers = np.empty(total, dtype=np.int32)
    out = np.empty((total, *blocks.shape[1:]), dtype=dtype)
    # both ascending and disjoint: a block's place is its rank in the other list plus its own index
    at_base = np.arange(base_numbers.size) + np.searchsorted(new_numbers, base_numbers)
    at_new = np.arange(new_numbers.size) + np.searchsorted(base_numbers, new_numbers)
    out_numbers[at_base], out_numbers[at_new] = base_numbers, new_numbers
    out[at_base], out[at_new] = base_blocks, blocks[nonempty]
    return out_numbers, out
