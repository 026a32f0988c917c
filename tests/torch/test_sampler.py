"""EpochSampler: seeded order, equal per-rank lengths, disjointness, exact mid-epoch resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from lyftprep.torch import EpochSampler


def test_order_is_a_function_of_seed_and_epoch():
    a, b = EpochSampler(50, seed=3), EpochSampler(50, seed=3)
    a.set_epoch(2)
    b.set_epoch(2)
    assert list(a) == list(b)
    assert sorted(a) == list(range(50))
    c = EpochSampler(50, seed=3)
    c.set_epoch(3)
    assert list(c) != list(a)
    d = EpochSampler(50, seed=4)
    d.set_epoch(2)
    assert list(d) != list(a)
    assert list(EpochSampler(7, shuffle=False)) == list(range(7))


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 200),
    world=st.integers(1, 5),
    bs=st.integers(1, 7),
    epoch=st.integers(0, 3),
    uneven=st.sampled_from(["pad", "drop"]),
)
def test_ranks_get_equal_batches_disjoint_where_possible(n, world, bs, epoch, uneven):
    if uneven == "drop" and n < world * bs:
        with pytest.raises(ValueError):
            EpochSampler(n, bs, world_size=world, uneven=uneven)
        return
    samplers = [EpochSampler(n, bs, seed=1, rank=r, world_size=world, uneven=uneven) for r in range(world)]
    parts = []
    for s in samplers:
        s.set_epoch(epoch)
        parts.append(list(s))
    lengths = {len(p) for p in parts}
    assert len(lengths) == 1 and lengths.pop() % bs == 0
    assert {s.batches_per_epoch for s in samplers} == {len(parts[0]) // bs}
    flat = np.concatenate([np.asarray(p, dtype=np.int64) for p in parts])
    unit = world * bs
    if uneven == "pad":
        assert set(flat.tolist()) == set(range(n))  # every sample seen
        assert len(flat) == -(-n // unit) * unit
        # repeats only as many as the padding (and none when n fills whole batches on every rank)
        assert len(flat) - len(set(flat.tolist())) == len(flat) - n
    else:
        assert len(set(flat.tolist())) == len(flat) == (n // unit) * unit  # disjoint
    # the ranks' positions interleave one epoch order
    order = samplers[0].epoch_order(epoch)
    for r, p in enumerate(parts):
        assert p == order[r::world].tolist()


@pytest.mark.parametrize("k", [0, 1, 7, 24])
def test_resume_yields_exactly_the_remaining_indices(k):
    s = EpochSampler(25, batch_size=1, seed=9)
    s.set_epoch(4)
    full = s.rank_indices().tolist()
    it = iter(s)
    head = [next(it) for _ in range(k)]
    state = s.state_dict()
    assert state["consumed"] == k and state["epoch"] == 4
    t = EpochSampler(25, batch_size=1, seed=9)
    t.load_state_dict(state)
    rest = list(t)
    assert head + rest == full
    assert len(t) == 25 - k or k == 0


def test_resume_through_a_prefetching_dataloader():
    data = torch.arange(40)
    s = EpochSampler(40, batch_size=4, seed=0)
    s.set_epoch(1)
    from lyftprep.torch.workers import worker_context

    loader = DataLoader(
        data, batch_size=4, sampler=s, num_workers=2, prefetch_factor=2, multiprocessing_context=worker_context()
    )
    seen = []
    for i, batch in enumerate(loader):
        seen.append(batch)
        if i == 2:
            break
    state = s.state_dict(consumed=3 * 4)  # the loop consumed 3 batches; the loader fetched more
    t = EpochSampler(40, batch_size=4, seed=0)
    t.load_state_dict(state)
    rest = list(DataLoader(data, batch_size=4, sampler=t))
    got = torch.cat(seen + rest).tolist()
    assert got == s.rank_indices(1).tolist()


def test_state_of_another_configuration_is_refused():
    s = EpochSampler(30, batch_size=2, seed=0)
    state = s.state_dict(consumed=4)
    with pytest.raises(ValueError, match="seed"):
        EpochSampler(30, batch_size=2, seed=1).load_state_dict(state)
    with pytest.raises(ValueError, match="world_size"):
        EpochSampler(30, batch_size=2, seed=0, world_size=2).load_state_dict(state)
    with pytest.raises(ValueError, match="consumed"):
        s.state_dict(consumed=31)
