"""EpochSampler's ``shard_blocks`` order: each shard read in one block per epoch, at most ``window`` shards at a
time, ranks on their own shards, equal batches, exact resume; uniform order unchanged."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lyftprep.torch import EpochSampler


def shard_labels(sizes: list[int]) -> np.ndarray:
    return np.repeat(np.arange(len(sizes)), sizes)


def active_shards(order: np.ndarray, shards: np.ndarray) -> int:
    """The most shards whose first and last read bracket one position (read "at once")."""
    labels = shards[order]
    first = {int(s): i for i, s in reversed(list(enumerate(labels)))}
    last = {int(s): i for i, s in enumerate(labels)}
    events = np.zeros(labels.size + 1, dtype=np.int64)
    for s in first:
        events[first[s]] += 1
        events[last[s] + 1] -= 1
    return int(np.cumsum(events).max())


@settings(max_examples=60, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 12), min_size=1, max_size=40),
    window=st.integers(1, 8),
    seed=st.integers(0, 5),
    epoch=st.integers(0, 3),
)
def test_one_rank_reads_each_shard_once_and_at_most_window_at_a_time(sizes, window, seed, epoch):
    shards = shard_labels(sizes)
    s = EpochSampler(shards.size, 1, seed=seed, order="shard_blocks", shards=shards, window=window)
    order = s.rank_indices(epoch)
    assert sorted(order.tolist()) == list(range(shards.size))  # a permutation: batch size 1 pads nothing
    assert active_shards(order, shards) <= window
    # blocks: consecutive runs of at most `window` shards, all samples of a block before the next block
    k, labels = 0, shards[order]
    while k < labels.size:
        block = set()
        j = k
        while j < labels.size and (labels[j] in block or len(block) < window):
            block.add(int(labels[j]))
            j += 1
        count = sum(sizes[b] for b in block)
        assert set(labels[k : k + count].tolist()) == block
        k += count


def test_order_is_a_function_of_seed_and_epoch_and_differs_between_epochs():
    shards = shard_labels([5] * 30)
    mk = lambda seed: EpochSampler(150, 4, seed=seed, order="shard_blocks", shards=shards, window=3)  # noqa: E731
    a, b = mk(7), mk(7)
    assert np.array_equal(a.rank_indices(2), b.rank_indices(2))
    assert not np.array_equal(a.rank_indices(2), a.rank_indices(3))
    assert not np.array_equal(a.rank_indices(2), mk(8).rank_indices(2))
    # the shard order changes between epochs, not only the order inside blocks
    first = lambda o: list(dict.fromkeys(shards[o].tolist()))  # noqa: E731
    assert first(a.rank_indices(0)) != first(a.rank_indices(1))


@settings(max_examples=60, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 10), min_size=1, max_size=30),
    world=st.integers(1, 4),
    bs=st.integers(1, 5),
    uneven=st.sampled_from(["pad", "drop"]),
    epoch=st.integers(0, 2),
)
def test_ranks_get_equal_batches_of_their_own_shards(sizes, world, bs, uneven, epoch):
    shards = shard_labels(sizes)
    n = shards.size
    if uneven == "drop" and n < world * bs:
        return
    kw = dict(seed=2, world_size=world, uneven=uneven, order="shard_blocks", shards=shards, window=2)
    samplers = [EpochSampler(n, bs, rank=r, **kw) for r in range(world)]
    parts = [s.rank_indices(epoch) for s in samplers]
    assert {p.size for p in parts} == {samplers[0].per_rank} and parts[0].size % bs == 0
    flat = np.concatenate(parts)
    if uneven == "pad":
        assert set(flat.tolist()) == set(range(n))
        assert flat.size - len(set(flat.tolist())) == flat.size - n  # repeats only as many as the padding
    else:
        assert len(set(flat.tolist())) == flat.size  # disjoint
    # a rank's samples come from its own span (padding repeats its own samples), the same every epoch
    for r, s in enumerate(samplers):
        span = set(np.concatenate(s.rank_span()).tolist()) if s.rank_span() else set()
        if span:
            assert set(parts[r].tolist()) <= span
            assert set(s.rank_indices(epoch + 1).tolist()) <= span
    # shards shared between ranks: at most the W - 1 cut at span edges
    owners: dict[int, set[int]] = {}
    for r, s in enumerate(samplers):
        for piece in s.rank_span():
            owners.setdefault(int(shards[piece[0]]), set()).add(r)
    assert sum(len(v) > 1 for v in owners.values()) <= world - 1
    assert np.array_equal(samplers[0].epoch_order(epoch), flat)


@pytest.mark.parametrize("k", [0, 1, 13, 59])
def test_resume_yields_exactly_the_rest(k):
    shards = shard_labels([6] * 10)
    kw = dict(batch_size=1, seed=9, order="shard_blocks", shards=shards, window=3)
    s = EpochSampler(60, **kw)
    s.set_epoch(4)
    full = s.rank_indices().tolist()
    it = iter(s)
    head = [next(it) for _ in range(k)]
    t = EpochSampler(60, **kw)
    t.load_state_dict(s.state_dict())
    assert head + list(t) == full
    with pytest.raises(ValueError, match="window"):
        EpochSampler(60, **{**kw, "window": 4}).load_state_dict(s.state_dict())
    with pytest.raises(ValueError, match="order"):
        EpochSampler(60, batch_size=1, seed=9).load_state_dict(s.state_dict())


def test_a_state_from_before_orders_resumes_a_uniform_sampler():
    s = EpochSampler(20, 2, seed=1)
    state = s.state_dict()
    for key in ("order", "window", "n_shards"):
        state.pop(key)
    t = EpochSampler(20, 2, seed=1)
    t.load_state_dict(state)
    assert list(t) == list(s)


def test_a_window_as_large_as_the_shards_is_one_shuffle_and_no_shuffle_keeps_shards_in_order():
    shards = shard_labels([4] * 8)
    whole = EpochSampler(32, 1, seed=3, order="shard_blocks", shards=shards).rank_indices(0)
    assert sorted(whole.tolist()) == list(range(32)) and active_shards(whole, shards) > 4
    plain = EpochSampler(32, 1, shuffle=False, order="shard_blocks", shards=shards, window=2).rank_indices(0)
    assert sorted(plain.tolist()) == list(range(32)) and active_shards(plain, shards) == 1


def test_bad_arguments_say_what_is_wrong():
    with pytest.raises(ValueError, match="order"):
        EpochSampler(10, order="random")
    with pytest.raises(ValueError, match="needs shards"):
        EpochSampler(10, order="shard_blocks")
    with pytest.raises(ValueError, match="window"):
        EpochSampler(10, order="shard_blocks", shards=np.zeros(10, dtype=int), window=0)
