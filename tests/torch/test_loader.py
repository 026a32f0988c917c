"""ShardLoader: the same batches as in-process collation, in order, across passes, early exits and errors."""

from __future__ import annotations

import os

import pytest
import torch

from lyftprep.torch import EpochSampler, ShardDataset, collate
from lyftprep.torch.loader import ShardLoader
from tests.torch.conftest import NOISY


def _same(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    return all(a[k].dtype == b[k].dtype and bool(((a[k] == b[k]) | (a[k] != a[k]) & (b[k] != b[k])).all()) for k in a)


@pytest.mark.parametrize(("inputs", "compact"), [("trackfree", False), ("trackbased", True), ("hybrid", False)])
def test_batches_equal_in_process_collation(small_catalog, inputs, compact):
    ds = ShardDataset(small_catalog, "syn", NOISY, inputs=inputs, compact=compact, subsets={"fast": "speed_mps > 3"})
    sampler = EpochSampler(len(ds), batch_size=1, seed=5)
    sampler.set_epoch(2)
    order = sampler.rank_indices().tolist()
    ref = [collate([ds[i] for i in order[k : k + 7]]) for k in range(0, len(order), 7)]
    with ShardLoader(ds, 7, sampler, workers=2, copy=True) as loader:
        assert len(loader) == len(ref)
        got = list(loader)
        assert len(got) == len(ref)  # the last batch is partial (76 = 10 × 7 + 6)
        assert all(_same(a, b) for a, b in zip(ref, got))
        # a second pass after set_epoch gives that epoch's order
        sampler.set_epoch(3)
        order3 = sampler.rank_indices().tolist()
        first = next(iter(loader))
        assert _same(first, collate([ds[i] for i in order3[:7]]))


def test_early_exit_then_a_clean_pass(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree")
    with ShardLoader(ds, 4, None, workers=2, slots=2) as loader:
        for i, _ in enumerate(loader):
            if i == 3:
                break
        ids = torch.cat([b["sample_id"] for b in loader]).tolist()
        assert ids == list(range(len(ds)))


def test_views_are_valid_until_the_next_batch(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree")
    with ShardLoader(ds, 4, None, workers=1, slots=2) as loader:
        it = iter(loader)
        b0 = next(it)
        keep = b0["image"].clone()
        assert torch.equal(keep, collate([ds[i] for i in range(4)])["image"])
        for _ in range(3):
            next(it)
        # the slot of batch 0 has been reused by now: that is the documented contract (copy=True avoids it)
        assert not torch.equal(b0["image"], keep)
        it.close()


class _Broken:
    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        if i == 9:
            raise ValueError("sample 9 is broken")
        return self.ds[i]


def test_worker_errors_reach_the_caller(small_catalog):
    ds = _Broken(ShardDataset(small_catalog, "syn", "none", inputs="trackfree"))
    with ShardLoader(ds, 4, None, workers=2) as loader, pytest.raises(RuntimeError, match="sample 9 is broken"):
        list(loader)


def test_close_frees_the_shared_memory(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree")
    loader = ShardLoader(ds, 4, None, workers=2)
    next(iter(loader))
    names = [b.name for b in loader._blocks]
    procs = list(loader._procs)
    assert all(os.path.exists(f"/dev/shm/{n}") for n in names)
    loader.close()
    assert not any(os.path.exists(f"/dev/shm/{n}") for n in names)
    assert not any(p.is_alive() for p in procs)
