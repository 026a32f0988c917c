"""ShardDataset: keys and tensors, query semantics, subset masks, collate, DataLoader workers, pickling."""

from __future__ import annotations

import pickle

import numpy as np
import polars as pl
import pytest
import torch
from torch.utils.data import DataLoader

from lyftprep.errors import CatalogError
from lyftprep.features.label_blocks import BLOCK_PX, from_blocks
from lyftprep.shards.samples import SampleReader
from lyftprep.torch import ShardDataset, collate
from tests.torch.conftest import NOISY


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bit-equal tensors, NaN equal to NaN (agents without a past have speed NaN)."""
    return a.dtype == b.dtype and a.shape == b.shape and bool(((a == b) | (a != a) & (b != b)).all())


CONTRACT_KEYS = {
    "scene_index",
    "frame_index",
    "timestamp",
    "world_from_bev",
    "raster_from_bev",
    "image",
    "agents_xy",
    "agents_yaw",
    "agents_extent",
    "agents_track_id",
    "agents_cell",
    "history",
    "history_avail",
    "targets",
    "targets_avail",
}


@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
def test_items_are_the_readers_arrays_as_tensors(small_catalog, inputs):
    ds = ShardDataset(small_catalog, "syn", NOISY, inputs=inputs)
    reader = SampleReader(small_catalog, "syn", NOISY, inputs=inputs)
    assert len(ds) == len(reader) == small_catalog.samples("syn").height
    p = small_catalog.config.features.history_steps
    for i in (0, len(ds) // 2, len(ds) - 1):
        item, ref = ds[i], reader[i]
        assert CONTRACT_KEYS <= set(item)
        assert ("states" in item) == (inputs == "hybrid")
        for k, v in ref.items():
            t = item[k]
            assert isinstance(t, torch.Tensor)
            np.testing.assert_array_equal(t.numpy(), np.asarray(v), err_msg=k)
        channels = 3 + p if inputs != "trackbased" else 4 + 2 * (p - 1)
        assert item["image"].shape == (channels, 128, 128)
        assert item["image"].dtype == (torch.float32 if inputs == "trackbased" else torch.uint8)


@pytest.mark.parametrize("inputs", ["trackfree", "trackbased", "hybrid"])
def test_compact_items_and_caller_buffers(small_catalog, inputs):
    """The compact form of every input: ``map`` and the label stack's blocks instead of ``image`` (plus
    ``box_vectors`` track-based), the same map as the dense image's and blocks that give the dense image's label
    stack back; the map written into a caller buffer when given."""
    reader = SampleReader(small_catalog, "syn", NOISY, inputs=inputs, compact=True)
    s = reader[7]
    assert (
        "image" not in s
        and ("box_vectors" in s) == (inputs == "trackbased")
        and ("states" in s) == (inputs == "hybrid")
    )
    layout = reader.buffer_layout()
    assert set(layout) == {"map"}
    assert {k: (v.shape, v.dtype) for k, v in s.items() if k in layout} == layout
    chw = np.empty(layout["map"][0], dtype=np.uint8)
    np.testing.assert_array_equal(s["map"], SampleReader(small_catalog, "syn", NOISY, inputs=inputs).map_chw(7, chw))
    numbers, blocks = s["label_block_numbers"], s["label_blocks"]
    assert numbers.dtype == np.int32 and len(numbers) > 0 and np.all(np.diff(numbers) > 0)
    assert blocks.shape == (len(numbers), BLOCK_PX, BLOCK_PX) and all(b.any() for b in blocks)
    p, (w, h) = small_catalog.config.features.history_steps, small_catalog.config.features.raster_size_px
    dense = SampleReader(small_catalog, "syn", NOISY, inputs="trackfree")[7]["image"]
    np.testing.assert_array_equal(from_blocks(numbers, blocks, (p, h, w)) > 0, dense[3:] > 0)
    hwc = np.full((*layout["map"][0][1:], 3), 7, dtype=np.uint8)
    got = reader.read(7, buffers={"map": hwc.transpose(2, 0, 1)})
    assert np.shares_memory(got["map"], hwc)  # warped straight into the buffer
    planar = np.zeros(layout["map"][0], dtype=np.uint8)  # a channel-first buffer works too (one more copy)
    assert reader.read(7, buffers={"map": planar})["map"] is planar
    for key in ("map", "label_blocks", "label_block_numbers"):
        np.testing.assert_array_equal(got[key], s[key])
    np.testing.assert_array_equal(planar, s["map"])
    item = ShardDataset(small_catalog, "syn", NOISY, inputs=inputs, compact=True)[7]
    assert item["label_blocks"].dtype == torch.uint8 and item["map"].shape == layout["map"][0]
    for bad in ({"img": chw}, {"labels": np.zeros((p, h, w), np.uint8)}):
        with pytest.raises(ValueError, match="unknown"):
            reader.read(7, buffers=bad)


def test_query_keeps_samples_with_a_matching_agent_and_marks_them(small_catalog):
    expr = "speed_mps > 3 and nn_dist_m < 6"
    ds = ShardDataset(small_catalog, "syn", "none", query=expr)
    rows = small_catalog.query(expr, "syn", "none")
    expect = sorted(set(rows["sample_id"].to_list()))
    assert 0 < len(ds) < small_catalog.samples("syn").height
    assert ds.sample_ids.tolist() == expect
    for i in range(len(ds)):
        item = ds[i]
        sid = int(item["sample_id"])
        marked = set(torch.nonzero(item["agents_selected"]).flatten().tolist())
        want = set(rows.filter(pl.col("sample_id") == sid)["agent_index"].to_list())
        assert marked == want


def test_subset_masks_do_not_drop_samples(small_catalog):
    subsets = {"fast": "speed_mps > 3", "dense": "speed_mps > 3 and nn_dist_m < 4"}
    ds = ShardDataset(small_catalog, "syn", "none", subsets=subsets)
    assert len(ds) == small_catalog.samples("syn").height
    agents = small_catalog.agents("syn", "none")
    n_fast = sum(int(ds[i]["subset_fast"].sum()) for i in range(len(ds)))
    n_dense = sum(int(ds[i]["subset_dense"].sum()) for i in range(len(ds)))
    assert n_fast == agents.filter(pl.col("speed_mps") > 3).height
    assert n_dense == agents.filter((pl.col("speed_mps") > 3) & (pl.col("nn_dist_m") < 4)).height
    assert n_dense < n_fast


def test_bad_query_names_the_column(small_catalog):
    with pytest.raises(CatalogError, match="speed_kmh"):
        ShardDataset(small_catalog, "syn", "none", query="speed_kmh > 3")


def test_collate_pads_agents_and_masks(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="hybrid", subsets={"fast": "speed_mps > 3"})
    items = [ds[i] for i in range(8)]
    counts = [int(x["agents_xy"].shape[0]) for x in items]
    assert len(set(counts)) > 1, "want samples with different agent counts"
    b = collate(items)
    assert b["agents_mask"].shape == (8, max(counts))
    assert b["agents_mask"].sum(1).tolist() == counts
    assert b["image"].shape[0] == 8 and b["history"].shape[:2] == (8, max(counts))
    for j, x in enumerate(items):
        n = counts[j]
        assert torch.equal(b["targets"][j, :n], x["targets"])
        assert torch.equal(b["states"][j, :n], x["states"])
        assert torch.equal(b["subset_fast"][j, :n], x["subset_fast"])
        assert not b["targets_avail"][j, n:].any() and not b["subset_fast"][j, n:].any()


def test_collate_pads_compact_slots(small_catalog):
    ds = ShardDataset(small_catalog, "syn", NOISY, inputs="trackbased", compact=True)
    items = [ds[i] for i in range(0, 40, 5)]
    slots = [x["box_vectors"].shape[1] for x in items]
    b = collate(items)
    assert b["box_vectors"].shape[2] == max(slots)
    for j, x in enumerate(items):
        assert torch.equal(b["box_vectors"][j, :, : slots[j]], x["box_vectors"])
        assert not b["box_vectors"][j, :, slots[j] :].any()
        assert int(x["label_blocks"].max()) < slots[j]
    n = [int(x["label_block_numbers"].shape[0]) for x in items]
    assert len(set(n)) > 1 and b["label_blocks"].shape[1] == b["label_block_numbers"].shape[1] == max(n)
    for j, x in enumerate(items):  # blocks padded with zeros, their numbers with -1
        assert torch.equal(b["label_blocks"][j, : n[j]], x["label_blocks"])
        assert torch.equal(b["label_block_numbers"][j, : n[j]], x["label_block_numbers"])
        assert not b["label_blocks"][j, n[j] :].any() and bool((b["label_block_numbers"][j, n[j] :] == -1).all())


def test_pickles_without_handles(small_catalog):
    ds = ShardDataset(small_catalog, "syn", NOISY, inputs="hybrid", query="speed_mps > 3")
    first = ds[3]
    clone = pickle.loads(pickle.dumps(ds))
    again = clone[3]
    assert set(again) == set(first)
    for k in first:
        assert same(again[k], first[k]), k


@pytest.mark.parametrize("kind", ["torch", "shard"])
def test_loader_workers_match_in_process(small_catalog, kind):
    """Workers as the training loop starts them (a DataLoader from a forkserver, or a ShardLoader) give the
    in-process batches. (Plain fork is not offered: forking this multi-threaded process can deadlock or crash.)"""
    from lyftprep.torch.train import make_loader

    ds = ShardDataset(small_catalog, "syn", NOISY, inputs="trackbased", compact=True)
    ref = list(DataLoader(ds, batch_size=6, collate_fn=collate, num_workers=0))
    loader = make_loader(ds, 6, None, workers=2, kind=kind)
    got = [{k: v.clone() for k, v in b.items()} for b in loader]
    if hasattr(loader, "close"):
        loader.close()
    assert len(ref) == len(got)
    for a, b in zip(ref, got):
        assert set(a) == set(b)
        for k in a:
            assert same(a[k], b[k]), k
