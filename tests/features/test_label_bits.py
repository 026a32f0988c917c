"""Label blocks as bit rows: any list of blocks comes back exactly (uint8 and uint16 slots, blocks of one, several
and no slots, the empty list, zero-padded as the shard stores it), drawn label stacks included, and the rows are
the compact form (one a block, one more per further slot)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyftprep.features.config import FeatureParams
from lyftprep.features.label_bits import ROW_BYTES, decode_block_list, encode_block_list
from lyftprep.features.label_blocks import BLOCK_PX
from lyftprep.features.samples import static_samples
from tests.factories import make_scene


def _random_list(rng: np.random.Generator, n: int, n_slots: int, empty_frac: float) -> tuple[np.ndarray, np.ndarray]:
    """n blocks at random ascending numbers: each empty, or 1-4 slots in random rectangles (later ones over
    earlier: overlaps give blocks of several slots, rectangles cut by others, a slot in disjoint pieces)."""
    dtype = np.uint8 if n_slots <= 255 else np.uint16
    numbers = np.sort(rng.choice(11 * 32 * 32, size=n, replace=False))
    blocks = np.zeros((n, BLOCK_PX, BLOCK_PX), dtype=dtype)
    for b in range(n):
        if rng.random() < empty_frac:
            continue
        for _ in range(rng.integers(1, 5)):
            r0, c0 = rng.integers(0, BLOCK_PX, 2)
            r1, c1 = r0 + rng.integers(1, BLOCK_PX + 1), c0 + rng.integers(1, BLOCK_PX + 1)
            blocks[b, r0:r1, c0:c1] = rng.integers(1, n_slots + 1)
    return numbers, blocks


def _padded(arrays: tuple[np.ndarray, ...], extra: int, step_dtype) -> tuple[np.ndarray, ...]:
    """The arrays as a shard stores them: steps cast to the stored dtype (modular), all zero-padded."""
    steps, slots, bits = arrays
    out = []
    for a, dtype in ((steps, step_dtype), (slots, slots.dtype), (bits, np.uint8)):
        p = np.zeros((a.shape[0] + extra, *a.shape[1:]), dtype=dtype)
        p[: a.shape[0]] = a.astype(dtype)
        out.append(p)
    return tuple(out)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 80),
    n_slots=st.sampled_from([1, 3, 255, 256, 4000, 65535]),
    empty_frac=st.sampled_from([0.0, 0.2, 1.0]),
    extra=st.integers(0, 5),
    step_dtype=st.sampled_from([np.uint16, np.int32, np.int64]),
)
def test_any_block_list_round_trips_exactly(seed, n, n_slots, empty_frac, extra, step_dtype):
    rng = np.random.default_rng(seed)
    numbers, blocks = _random_list(rng, n, n_slots, empty_frac)
    steps, slots, bits = encode_block_list(numbers, blocks)
    assert slots.dtype == blocks.dtype and bits.dtype == np.uint8 and bits.shape == (len(slots), ROW_BYTES)
    assert (slots >= 1).all()
    got_numbers, got_blocks = decode_block_list(*_padded((steps, slots, bits), extra, step_dtype))
    assert got_numbers.dtype == np.int32 and np.array_equal(got_numbers, numbers)
    assert got_blocks.dtype == blocks.dtype and np.array_equal(got_blocks, blocks)
    # one row a block, one more per further distinct slot of a block
    distinct = sum(max(len(np.unique(b[b != 0])), 1) for b in blocks)
    assert len(slots) == distinct


def test_rows_hold_the_occupancy_bits_and_the_slots():
    """A single-slot block is one row: its occupancy as np.packbits and its slot; a two-slot block two rows
    (greatest slot first, the other at the end), each with its own pixels."""
    a = np.zeros((BLOCK_PX, BLOCK_PX), np.uint8)
    a[2:5, 3:9] = 7
    b = np.zeros_like(a)
    b[:, :8] = 3
    b[:, 8:] = 9
    steps, slots, bits = encode_block_list(np.array([5, 1030]), np.stack([a, b]))
    assert slots.tolist() == [7, 9, 3]
    assert np.array_equal(bits[0], np.packbits(a.reshape(-1) != 0))
    assert np.array_equal(bits[1], np.packbits(b.reshape(-1) == 9)) and np.array_equal(bits[2], np.packbits(b == 3))
    assert np.cumsum(steps).tolist() == [6, 1031, 1031]  # 1 + each row's block number


def test_empty_list_and_empty_blocks():
    steps, slots, bits = encode_block_list(np.zeros(0, np.int32), np.zeros((0, 16, 16), np.uint8))
    assert steps.size == slots.size == bits.shape[0] == 0
    numbers, blocks = decode_block_list(np.zeros(7, np.uint16), np.zeros(7, np.uint8), np.zeros((7, 32), np.uint8))
    assert numbers.shape == (0,) and blocks.shape == (0, 16, 16) and blocks.dtype == np.uint8
    # an all-zero block (a setting's block that a missed detection empties) is kept: a row of slot 1, no bits
    numbers, blocks = decode_block_list(*encode_block_list(np.array([0, 3]), np.zeros((2, 16, 16), np.uint16)))
    assert numbers.tolist() == [0, 3] and blocks.dtype == np.uint16 and not blocks.any()


@pytest.mark.parametrize(
    ("numbers", "blocks", "message"),
    [
        (np.array([3, 3]), np.ones((2, 16, 16), np.uint8), "ascending"),
        (np.array([-1]), np.ones((1, 16, 16), np.uint8), "ascending"),
        (np.array([1]), np.ones((1, 16, 16), np.int16), "uint8 or uint16"),
        (np.array([1, 2]), np.ones((1, 16, 16), np.uint8), "expected"),
    ],
)
def test_bad_lists_are_refused(numbers, blocks, message):
    with pytest.raises(ValueError, match=message):
        encode_block_list(numbers, blocks)


def test_a_number_past_the_step_dtype_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        encode_block_list(np.array([70_000]), np.ones((1, 16, 16), np.uint8), step_dtype=np.uint16)


@pytest.mark.parametrize("n_tracks", [25, 270])  # 270: a stack of more than 255 slots (uint16)
def test_drawn_label_stacks_round_trip(n_tracks):
    params = FeatureParams(raster_size_px=(128, 128), output_grid=4, future_steps=10, history_steps=5)
    scene = make_scene(n_frames=14, n_tracks=n_tracks, seed=5, spread_m=12.0)
    multi = 0
    for s in static_samples(scene, params):
        steps, slots, bits = encode_block_list(s.label_block_numbers, s.label_blocks)
        multi += len(slots) - len(s.label_block_numbers)
        numbers, blocks = decode_block_list(steps, slots, bits)
        assert np.array_equal(numbers, s.label_block_numbers) and np.array_equal(blocks, s.label_blocks)
        assert blocks.dtype == s.labels.dtype
    assert multi > 0  # overlapping boxes: some blocks hold several slots
