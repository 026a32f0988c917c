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


CASES = [("trackfree", False), ("trackfree", True), ("hybrid", True), ("trackbased", True), ("hybrid", False)]


@pytest.mark.parametrize(("inputs", "compact"), CASES)
def test_batches_equal_in_process_collation(small_catalog, inputs, compact):
    """Every batch of a pass kept alive at once (``list``): the first ones in their slots, the rest in fresh
    memory once the caller holds every slot; all equal in-process collation, in order."""
    ds = ShardDataset(small_catalog, "syn", NOISY, inputs=inputs, compact=compact, subsets={"fast": "speed_mps > 3"})
    sampler = EpochSampler(len(ds), batch_size=1, seed=5)
    sampler.set_epoch(2)
    order = sampler.rank_indices().tolist()
    ref = [collate([ds[i] for i in order[k : k + 7]]) for k in range(0, len(order), 7)]
    with ShardLoader(ds, 7, sampler, workers=2) as loader:
        assert len(loader) == len(ref)
        got = list(loader)
        assert len(got) == len(ref)  # the last batch is partial (76 = 10 × 7 + 6)
        assert all(_same(a, b) for a, b in zip(ref, got))
        # a second pass after set_epoch gives that epoch's order
        sampler.set_epoch(3)
        order3 = sampler.rank_indices().tolist()
        first = next(iter(loader))
        assert _same(first, collate([ds[i] for i in order3[:7]]))


def _slot_memory(loader: ShardLoader, key: str) -> list[int]:
    """Addresses of worker 0's slots for ``key``."""
    storage = loader._views[0][key]
    return [storage[s].__array_interface__["data"][0] for s in range(storage.shape[0])]


def test_held_batches_stay_valid_and_their_slots_come_back_when_dropped(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree", compact=True)
    ref = [collate([ds[i] for i in range(k, min(k + 4, len(ds)))]) for k in range(0, len(ds), 4)]
    with ShardLoader(ds, 4, None, workers=1, slots=2) as loader:
        it = iter(loader)
        b0, b1 = next(it), next(it)  # two consecutive batches kept: both slots held
        slots = _slot_memory(loader, "map")
        assert sorted([b0["map"].data_ptr(), b1["map"].data_ptr()]) == sorted(slots)
        assert loader.free_slots() == [0]
        b2 = next(it)  # every slot held: fresh memory, no waiting
        assert b2["map"].data_ptr() not in slots
        for b, r in zip((b0, b1, b2), ref):
            assert _same(b, r)  # nothing overwritten while held
        keep = {k: v.clone() for k, v in b0.items()}
        del b0, b1
        assert loader.free_slots() == [2]  # both slots back as soon as the batches are dropped
        b3, b4 = next(it), next(it)
        assert {b3["map"].data_ptr(), b4["map"].data_ptr()} == set(slots)  # the same slots, reused
        assert _same(b3, ref[3]) and _same(b4, ref[4]) and _same(keep, ref[0])
        view = b4["map"][1]  # a view of a batch tensor holds the slot too
        del b3, b4
        assert loader.free_slots() == [1]
        del view
        assert loader.free_slots() == [2]
        it.close()


def test_map_is_a_channels_last_view_of_the_slot(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="hybrid", compact=True)
    with ShardLoader(ds, 4, None, workers=1) as loader:
        b = next(iter(loader))
        h, w = ds.params.raster_size_px[::-1]
        assert b["map"].shape == (4, 3, h, w) and b["map"].stride()[1] == 1  # (B, 3, H, W) over (B, H, W, 3)
        assert torch.equal(b["map"], collate([ds[i] for i in range(4)])["map"])


def test_copy_and_pin_memory_return_the_slot_at_once(small_catalog):
    """``copy=True`` clones; ``pin_memory=True`` copies into pinned memory where CUDA exists, and is a no-op on a
    CPU-only build (then batches view their slots as without it)."""
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree", compact=True)
    with ShardLoader(ds, 4, None, workers=1, slots=2, copy=True) as loader:
        held = list(loader)
        assert loader.free_slots() == [2]
        assert all(b["map"].data_ptr() not in _slot_memory(loader, "map") for b in held)
    with ShardLoader(ds, 4, None, workers=1, pin_memory=True) as loader:
        assert loader.pin_memory == torch.cuda.is_available()
        b = next(iter(loader))
        assert b["map"].is_pinned() == torch.cuda.is_available()
        assert _same(b, collate([ds[i] for i in range(4)]))


def test_early_exit_then_a_clean_pass(small_catalog):
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree")
    with ShardLoader(ds, 4, None, workers=2, slots=2) as loader:
        it = iter(loader)
        batch = [next(it) for _ in range(4)][-1]
        it.close()  # a pass left early, its last batch still held
        ids = torch.cat([b["sample_id"] for b in loader]).tolist()
        assert ids == list(range(len(ds)))
        assert loader.free_slots() == [2, 1]  # `batch` still holds one
        del batch
        assert loader.free_slots() == [2, 2]


class _Wrapped:
    """A plain map-style dataset over a ShardDataset (no ``get``/``buffer_layout``: the loader's generic path)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self):
        return len(self.ds)


class _ThreadProbe(_Wrapped):
    """Samples that report the worker's thread pools (OpenCV, torch, BLAS/OpenMP)."""

    def __getitem__(self, i):
        import cv2
        from threadpoolctl import threadpool_info

        pools = [cv2.getNumThreads(), torch.get_num_threads(), *(p["num_threads"] for p in threadpool_info())]
        return {**self.ds[i], "pools": torch.tensor(max(pools))}


def test_workers_run_every_thread_pool_at_one_thread(small_catalog):
    from torch.utils.data import DataLoader

    from lyftprep.torch.workers import set_threads, worker_context, worker_init

    probe = _ThreadProbe(ShardDataset(small_catalog, "syn", "none", inputs="trackfree", compact=True))
    set_threads(2)  # the training process's own pools stay the caller's choice...
    try:
        with ShardLoader(probe, 4, None, workers=1) as loader:
            assert next(iter(loader))["pools"].max() == 1  # ...its workers' are one thread each
        dl = DataLoader(
            probe, batch_size=4, collate_fn=collate, num_workers=1, worker_init_fn=worker_init,
            multiprocessing_context=worker_context(),
        )  # fmt: skip
        assert next(iter(dl))["pools"].max() == 1
        import cv2

        assert cv2.getNumThreads() == 2 and torch.get_num_threads() == 2
    finally:
        set_threads(1)


class _Broken(_Wrapped):
    def __getitem__(self, i):
        if i == 9:
            raise ValueError("sample 9 is broken")
        return self.ds[i]


def test_worker_errors_reach_the_caller(small_catalog):
    ds = _Broken(ShardDataset(small_catalog, "syn", "none", inputs="trackfree"))
    with ShardLoader(ds, 4, None, workers=2) as loader, pytest.raises(RuntimeError, match="sample 9 is broken"):
        list(loader)


class _Dies(_Wrapped):
    def __getitem__(self, i):
        if i == 5:
            os._exit(7)  # a worker killed mid-pass (out of memory, a segfault in a library): no traceback comes back
        return self.ds[i]


def test_a_dead_worker_fails_the_pass_and_names_itself(small_catalog):
    """Before its first batch or later: the caller gets an error naming the worker and its exit code, not a
    wait for the whole timeout (set far beyond the test's run here, so only the liveness check can end it)."""
    ds = _Dies(ShardDataset(small_catalog, "syn", "none", inputs="trackfree"))
    with ShardLoader(ds, 4, None, workers=2, timeout_s=3600) as loader:
        with pytest.raises(RuntimeError, match=r"worker \d exit code 7"):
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


class _Counting:
    """A sampler that counts the indices drawn from it so far."""

    def __init__(self, n: int) -> None:
        self.n, self.drawn = n, 0

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        for i in range(self.n):
            self.drawn += 1
            yield i


def test_the_sampler_is_drawn_as_batches_are_dispatched_not_all_at_once(small_catalog):
    """What a prefetching sampler relies on to know where the readers are (PrefetchSampler): at the first batch,
    only the batches the workers' slots hold have been drawn; a drop_last pass ends at its last full batch."""
    ds = ShardDataset(small_catalog, "syn", "none", inputs="trackfree")
    assert len(ds) > 2 * 2 * 2 + 2  # more batches than the slots hold
    sampler = _Counting(len(ds))
    with ShardLoader(ds, 2, sampler, workers=2, slots=2, drop_last=True) as loader:
        it = iter(loader)
        next(it)
        assert sampler.drawn <= (2 * 2 + 1) * 2 < len(ds)  # the slots' batches (and the one being drawn)
        ids = [int(i) for b in it for i in b["sample_id"]]
        assert sampler.drawn == len(ds) and len(ids) == len(ds) // 2 * 2 - 2  # full batches after the first
