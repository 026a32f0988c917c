"""The label stack as 16 × 16 blocks: the build's candidate blocks find every non-empty block, the blocks give
the dense stack back exactly (numpy and torch), on raster sides that are and are not multiples of 16."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyftprep.features.config import FeatureParams
from lyftprep.features.label_blocks import (
    BLOCK_PX,
    block_grid,
    candidate_blocks,
    from_blocks,
    nonempty_blocks,
    to_blocks,
)
from lyftprep.features.rasters import SUBPIXEL_SHIFT, SampleBoxes, box_fixed_corners, draw_label_rasters
from lyftprep.features.samples import static_samples
from lyftprep.torch.models import compose_labels
from tests.factories import make_scene


def _random_boxes(rng: np.random.Generator, n: int, p: int, size: tuple[int, int], n_slots: int):
    """Boxes of every size and angle, some partly or wholly outside the raster, as the rasteriser takes them."""
    w, h = size
    centre = rng.uniform([-40, -40], [w + 40, h + 40], size=(n, 2))
    half = rng.uniform(0.2, 30, size=(n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    corners = np.empty((n, 4, 2))
    for b in range(n):
        pts = local * half[b]
        corners[b] = pts @ np.array([[c[b], s[b]], [-s[b], c[b]]]) + centre[b]
    step = rng.integers(0, p, n)
    slot = rng.integers(1, n_slots + 1, n)
    boxes = SampleBoxes(step=step, row=np.zeros(n, np.int64), slot=slot, n_slots=n_slots, slot_track_id=np.zeros(1))
    return box_fixed_corners(corners, np.eye(3)), boxes


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(0, 60),
    p=st.integers(1, 4),
    size=st.sampled_from([(64, 64), (96, 48), (50, 37), (17, 80), (16, 16)]),
    n_slots=st.sampled_from([3, 40, 300]),
)
def test_candidate_blocks_hold_every_drawn_pixel_and_the_blocks_give_the_stack_back(seed, n, p, size, n_slots):
    rng = np.random.default_rng(seed)
    fixed, boxes = _random_boxes(rng, n, p, size, n_slots)
    params = FeatureParams(raster_size_px=size, history_steps=p, output_grid=1, future_steps=2)
    labels = draw_label_rasters(fixed, boxes, params, rng.uniform(1, 10, n))
    exact = nonempty_blocks(labels)
    candidates = candidate_blocks(fixed, boxes.step, SUBPIXEL_SHIFT, labels.shape)
    assert np.isin(exact, candidates).all()  # a superset: no drawn pixel is outside a candidate
    numbers, blocks = to_blocks(labels, candidates)
    assert np.array_equal(numbers, exact) and numbers.dtype == np.int32
    assert blocks.shape == (len(exact), BLOCK_PX, BLOCK_PX) and blocks.dtype == labels.dtype
    assert all(b.any() for b in blocks)
    assert np.array_equal(to_blocks(labels)[0], exact)  # every block scanned: the same ones
    assert np.array_equal(from_blocks(numbers, blocks, labels.shape), labels)
    out = np.full(labels.shape, 7, dtype=labels.dtype)  # a dirty buffer is overwritten everywhere
    assert from_blocks(numbers, blocks, labels.shape, out=out) is out and np.array_equal(out, labels)
    torch_labels = compose_labels(
        torch.from_numpy(blocks.astype(np.int32 if labels.dtype == np.uint16 else np.uint8))[None],
        torch.from_numpy(numbers.astype(np.int64))[None],
        labels.shape,
    )
    assert np.array_equal(torch_labels[0].numpy(), labels)


def test_block_grid_rounds_up():
    assert block_grid(512, 512) == (32, 32) and block_grid(50, 17) == (4, 2)


def test_compose_labels_batches_padded_samples():
    """A batch of samples with different block counts, padded with -1 numbers (and junk blocks there)."""
    rng = np.random.default_rng(3)
    shape = (3, 48, 64)
    stacks, parts = [], []
    for n in (0, 5, 12):
        labels = np.zeros(shape, np.uint8)
        for _ in range(n):
            k, r, c = rng.integers(0, 3), rng.integers(0, 40), rng.integers(0, 56)
            labels[k, r : r + 8, c : c + 8] = rng.integers(1, 255)
        stacks.append(labels)
        parts.append(to_blocks(labels))
    m = max(len(num) for num, _ in parts)
    blocks = torch.full((3, m, BLOCK_PX, BLOCK_PX), 99, dtype=torch.uint8)
    numbers = torch.full((3, m), -1, dtype=torch.int64)
    for b, (num, blk) in enumerate(parts):
        blocks[b, : len(num)] = torch.from_numpy(blk)
        numbers[b, : len(num)] = torch.from_numpy(num.astype(np.int64))
    got = compose_labels(blocks, numbers, shape)
    assert got.shape == (3, *shape)
    for b in range(3):
        assert np.array_equal(got[b].numpy(), stacks[b])


@pytest.mark.parametrize("size", [(128, 128), (100, 72)])
def test_built_samples_carry_the_blocks_of_their_label_stack(size):
    params = FeatureParams(raster_size_px=size, output_grid=4, future_steps=10, history_steps=5)
    scene = make_scene(n_frames=30, n_tracks=25, seed=5)
    for s in static_samples(scene, params):
        assert np.array_equal(s.label_block_numbers, nonempty_blocks(s.labels))
        assert np.array_equal(from_blocks(s.label_block_numbers, s.label_blocks, s.labels.shape), s.labels)


def test_a_reused_canvas_gives_the_blocks_of_fresh_ones(real_scene):
    """The shard writer's path (one canvas, cleared block by block between samples) yields exactly the blocks of
    a fresh zeroed stack a sample, for every frame of the real scene and a synthetic scene whose slot count
    crosses 255 (uint8 and uint16 canvases in turn)."""
    import dataclasses

    from lyftprep.features.config import FeatureParams
    from lyftprep.features.samples import static_samples
    from tests.factories import make_scene

    crowd = make_scene(n_frames=14, n_tracks=270, drop_prob=0.1, seed=3)  # early frames ≤ 255 slots, later more
    dtypes = set()
    for scene, stride in ((real_scene, 3), (crowd, 1)):
        params = dataclasses.replace(FeatureParams(), frame_stride=stride)
        fresh = static_samples(scene, params)
        for reused in static_samples(scene, params, reuse_labels=True):
            want = next(fresh)
            dtypes.add(want.labels.dtype)
            for field in dataclasses.fields(want):  # every field, the blocks and the dense stack included
                a, b = getattr(reused, field.name), getattr(want, field.name)
                assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f") if isinstance(b, np.ndarray) else a == b
    assert dtypes == {np.dtype(np.uint8), np.dtype(np.uint16)}
