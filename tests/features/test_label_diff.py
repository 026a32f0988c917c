"""A detection-noise setting's changed label blocks: any noisy block list comes back exactly from the static one
and the stored rows of its difference (uint8 and uint16 slots, blocks that empty, blocks only the noisy stack
has, no change at all, zero-padded as the shard stores them), and only blocks whose content differs are stored."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyftprep.features.label_bits import encode_block_list
from lyftprep.features.label_blocks import BLOCK_PX
from lyftprep.features.label_diff import (
    apply_block_difference,
    block_difference,
    decode_changed,
    encode_changed,
    merge_changed,
)
from tests.features.test_label_bits import _padded, _random_list


def _dense(numbers: np.ndarray, blocks: np.ndarray, dtype) -> np.ndarray:
    out = np.zeros((11 * 32 * 32, BLOCK_PX, BLOCK_PX), dtype=dtype)
    out[numbers] = blocks
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 60),
    n_slots=st.sampled_from([3, 255, 256, 4000]),
    keep=st.sampled_from([0.0, 0.5, 1.0]),
    extra=st.integers(0, 4),
    step_dtype=st.sampled_from([np.uint16, np.int32]),
)
def test_the_noisy_blocks_come_back_from_the_static_ones_and_the_stored_difference(
    seed, n, n_slots, keep, extra, step_dtype
):
    rng = np.random.default_rng(seed)
    base_numbers, base_blocks = _random_list(rng, n, n_slots, 0.0)
    base_numbers = base_numbers.astype(np.int32)  # as decode_block_list gives the static ones
    # the noisy list: some static blocks kept as they are, the others redrawn, plus blocks of its own
    new_numbers, new_blocks = _random_list(rng, n, n_slots, 0.1)
    kept = rng.random(base_numbers.size) < keep
    numbers, idx = np.unique(np.concatenate([base_numbers[kept], new_numbers]), return_index=True)
    blocks = np.concatenate([base_blocks[kept], new_blocks])[idx]
    nonempty = blocks.reshape(blocks.shape[0], BLOCK_PX * BLOCK_PX).any(axis=1)
    numbers, blocks = numbers[nonempty].astype(np.int32), blocks[nonempty]
    changed_numbers, changed = block_difference(base_numbers, base_blocks, numbers, blocks)
    dtype = base_blocks.dtype
    # only what differs is stored: every changed block differs from the static one, every other is equal
    before, after = _dense(base_numbers, base_blocks, dtype), _dense(numbers, blocks, dtype)
    differs = np.flatnonzero((before != after).any(axis=(1, 2)))
    assert np.array_equal(changed_numbers, differs)
    stored = _padded(encode_changed(changed_numbers, changed.astype(dtype)), extra, step_dtype)
    got_numbers, got_blocks = apply_block_difference(base_numbers, base_blocks, *decode_changed(*stored))
    assert np.array_equal(got_numbers, numbers) and got_numbers.dtype == np.int32
    assert got_blocks.dtype == dtype and np.array_equal(got_blocks, blocks)
    # the reader's merge from both lists' stored rows gives the same
    static = _padded(encode_block_list(base_numbers, base_blocks), extra, step_dtype)
    merged_numbers, merged_blocks = merge_changed(static, stored)
    assert np.array_equal(merged_numbers, numbers) and merged_numbers.dtype == np.int32
    assert merged_blocks.dtype == dtype and np.array_equal(merged_blocks, blocks)


def test_a_block_that_empties_is_one_row_without_bits():
    base = np.zeros((2, BLOCK_PX, BLOCK_PX), dtype=np.uint8)
    base[0, 2:5, 3:9], base[1, :, :4] = 7, 3
    noisy = base[1:].copy()  # block 10 empties, block 12 stays
    changed_numbers, changed = block_difference(np.array([10, 12]), base, np.array([12]), noisy)
    assert changed_numbers.tolist() == [10] and not changed.any()
    steps, slots, bits = encode_changed(changed_numbers, changed)
    assert steps.tolist() == [11] and slots.tolist() == [1] and not bits.any()
    numbers, blocks = apply_block_difference(np.array([10, 12], np.int32), base, *decode_changed(steps, slots, bits))
    assert numbers.tolist() == [12] and np.array_equal(blocks, noisy)
