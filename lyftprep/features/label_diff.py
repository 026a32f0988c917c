"""A label stack stored as the blocks where it differs from another: what a detection-noise setting keeps.

A setting that changes the detections changes the occupancy, but only where a box was missed, added or moved:
a missed box touches the 1-4 blocks it covered at each step it appears in, so storing the changed 16 × 16
blocks (:mod:`lyftprep.features.label_blocks`) of the noisy stack against the static group's costs a few blocks
a sample, not a copy. A block that empties under the setting is stored as a block of zeros.

``encode_changed`` / ``decode_changed`` are the boundary where the changed blocks' bytes are encoded, given the
base stack (so an encoding may refer to it): today the raw slot values, zstd'd per sample (level 1) by the shard
writer. Measured on the real scene (frame 100): XOR with the base block stored fewer non-zero pixels but
compressed worse (jitter-0.3m's 549 changed blocks 5,859 → 6,712 B; drop-p0.1's 46 blocks 199 → 611 B: scattered
edge pixels and whole dropped boxes), so it is not used; occupancy bits (``np.packbits``, 90 % of the changed
blocks hold one slot) took 2,735 B and zstd level 9 on the raw slots 3,710 B. The static group's label-block
encoding (bits) is meant to replace these two functions without touching the difference itself.
"""

from __future__ import annotations

import numpy as np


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
    changed = (a != b).reshape(union.size, -1).any(axis=1)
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


def encode_changed(base_numbers: np.ndarray, base_blocks: np.ndarray, numbers: np.ndarray,
                   blocks: np.ndarray) -> np.ndarray:  # fmt: skip
    """The stored form of a sample's changed blocks (``numbers``, ``blocks``) against the base stack (raw slots
    today; see the module docstring)."""
    return blocks


def decode_changed(base_numbers: np.ndarray, base_blocks: np.ndarray, numbers: np.ndarray,
                   stored: np.ndarray) -> np.ndarray:  # fmt: skip
    """The changed blocks from their stored form (the inverse of :func:`encode_changed`)."""
    return stored
