"""``EpochSampler``: seeded shuffling, equal per-rank splits and exact mid-epoch resume.

An epoch's order is a pure function of ``(seed, epoch)`` (``numpy.random.default_rng([seed, epoch])``), the
same in every process, so ranks agree on it without communicating. Two orders (``order=``):

- ``"uniform"`` (default): a permutation of all samples; rank ``r`` takes positions ``r, r + W, r + 2W, …``.
  Every sample's neighbours are drawn from the whole dataset, so every batch touches ~``batch_size`` shards and
  the next shards are all different: right when every shard is on local disk.
- ``"shard_blocks"`` (a bucket bigger than the local disk): the shards are dealt to the ranks once per run (a
  permutation of ``seed`` alone, cut into ``W`` contiguous spans of equal sample counts, so a rank reads the
  same shards every epoch and a node-local cache keeps serving them); each epoch a rank visits its shards in a
  new shuffled order, in blocks of at most ``window`` shards, and yields each block's samples in a random order
  before the next block starts. At most ``window`` shards are being read at any moment (plus what a prefetcher
  fetches ahead), and each is read once per epoch. What it trades: two samples of one shard land at most
  ``window × samples_per_shard − 1`` positions apart in a rank's epoch (uniform: anywhere); a batch of ``B``
  draws from ``min(B, window)`` shards at most; blocks, not samples, change places between epochs; with
  ``window ≥`` the rank's shards it is one uniform shuffle of the rank's span. It is MosaicML Streaming's
  ``py1b`` with blocks cut at shard boundaries (their block is a sample count: a block edge inside a shard
  adds a shard to two blocks) and with canonical nodes fixed to the ranks.

Uneven sizes (PEERS.md, pain point 9):

- ``uneven="pad"`` (default): the epoch is extended, by repeating its own first indices, to a multiple of
  ``world_size × batch_size``; every sample is seen, a few twice, and the ranks are disjoint except for those
  repeats.
- ``uneven="drop"``: the epoch is cut to that multiple; the ranks are disjoint, a few samples are skipped this
  epoch (a different few next epoch, as the order changes).

Either way every rank gets the same number of full batches, so no rank waits at a collective for one that has
run out. (``shard_blocks`` pads a rank with its own last samples, whose shards are still local, and drops a
rank's last ones: the spans differ by at most one sample before that.)

Resume: ``state_dict(consumed)`` records the epoch and how many of this rank's indices the training loop has
consumed; ``load_state_dict`` makes the next ``__iter__`` yield exactly the rest. A ``DataLoader`` prefetches
ahead of the loop, so pass ``consumed`` (batches done × batch size) rather than relying on the internal count,
which is only exact when the sampler is iterated directly.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler

UNEVEN = ("pad", "drop")
ORDERS = ("uniform", "shard_blocks")
STATE_VERSION = 1
_DEAL = 0x5348  # a third seed word: the once-per-run dealing of shards to ranks never equals an epoch's stream


class EpochSampler(Sampler[int]):
    """Indices ``0 … n − 1`` of a dataset for one rank (see the module doc). ``order="shard_blocks"`` needs
    ``shards``, the shard of each position (any integer labels), and takes ``window``, the most shards a block
    holds (None: all of a rank's shards, i.e. one shuffle of its span)."""

    def __init__(
        self,
        n: int,
        batch_size: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        uneven: str = "pad",
        order: str = "uniform",
        shards: np.ndarray | None = None,
        window: int | None = None,
    ) -> None:
        if n < 1:
            raise ValueError("EpochSampler: the dataset is empty")
        if batch_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"EpochSampler: bad batch_size={batch_size}, rank={rank}, world_size={world_size}")
        if uneven not in UNEVEN:
            raise ValueError(f"EpochSampler: uneven={uneven!r}, expected one of {UNEVEN}")
        if order not in ORDERS:
            raise ValueError(f"EpochSampler: order={order!r}, expected one of {ORDERS}")
        unit = world_size * batch_size
        if uneven == "drop" and n < unit:
            raise ValueError(f"EpochSampler: {n} samples cannot fill one batch of {batch_size} on {world_size} ranks")
        self.n, self.batch_size, self.shuffle, self.seed = n, batch_size, shuffle, seed
        self.rank, self.world_size, self.uneven = rank, world_size, uneven
        self.order, self.window = order, None if window is None else int(window)
        if order == "shard_blocks":
            if shards is None or np.shape(shards) != (n,):
                raise ValueError(f"EpochSampler: order='shard_blocks' needs shards, one label per position ({n})")
            if self.window is not None and self.window < 1:
                raise ValueError(f"EpochSampler: window={window}, expected at least 1 shard")
            self._groups = _ShardGroups(np.asarray(shards))
            count = self._groups.count
            self._deal = np.random.default_rng([seed, 0, _DEAL]).permutation(count) if shuffle else np.arange(count)
        self.epoch = 0
        self._start = 0  # position in this rank's epoch list where the next __iter__ begins
        self._consumed = 0  # indices yielded so far in the current epoch (exact only without prefetching)

    @property
    def n_shards(self) -> int | None:
        return self._groups.count if self.order == "shard_blocks" else None

    @property
    def per_rank(self) -> int:
        """Indices per rank per epoch (a multiple of ``batch_size``)."""
        unit = self.world_size * self.batch_size
        total = -(-self.n // unit) * unit if self.uneven == "pad" else (self.n // unit) * unit
        return total // self.world_size

    @property
    def batches_per_epoch(self) -> int:
        return self.per_rank // self.batch_size

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The whole epoch's order (all ranks), before splitting: a pure function of (seed, epoch). Uniform: rank
        ``r`` takes every ``W``-th position from ``r``; ``shard_blocks``: rank ``r``'s list is the ``r``-th of
        ``W`` equal slices."""
        if self.order == "shard_blocks":
            return np.concatenate([self._block_indices(epoch, r) for r in range(self.world_size)])
        order = np.random.default_rng([self.seed, epoch]).permutation(self.n) if self.shuffle else np.arange(self.n)
        total = self.per_rank * self.world_size
        if total > self.n:
            order = np.resize(order, total)  # repeats the order's own beginning
        return order[:total]

    def rank_indices(self, epoch: int | None = None) -> np.ndarray:
        """This rank's indices for ``epoch`` (default: the current one), from the start of the epoch."""
        epoch = self.epoch if epoch is None else epoch
        if self.order == "shard_blocks":
            return self._block_indices(epoch, self.rank)
        return self.epoch_order(epoch)[self.rank :: self.world_size]

    def rank_span(self, rank: int | None = None) -> list[np.ndarray]:
        """The positions dealt to ``rank`` (default: this one) for the whole run (``shard_blocks``), shard by
        shard: the same every epoch, so a rank's node-local cache keeps serving them."""
        r = self.rank if rank is None else rank
        g = self._groups
        sizes = g.sizes[self._deal]
        ends = np.cumsum(sizes)
        lo, hi = (r * self.n) // self.world_size, ((r + 1) * self.n) // self.world_size
        pieces = []
        for j in range(int(np.searchsorted(ends, lo, side="right")), int(np.searchsorted(ends, hi, side="left")) + 1):
            if j >= sizes.size:
                break
            begin = int(ends[j] - sizes[j])
            a, b = max(lo, begin) - begin, min(hi, int(ends[j])) - begin
            if b > a:
                pieces.append(g.positions(int(self._deal[j]))[a:b])
        return pieces

    def _block_indices(self, epoch: int, rank: int) -> np.ndarray:
        """``shard_blocks``: rank ``rank``'s pieces of shards in a shuffled order, ``window`` at a time, each
        block's samples shuffled; then padded with the rank's own last samples or cut to :attr:`per_rank`."""
        pieces = self.rank_span(rank)
        if self.shuffle:
            rng = np.random.default_rng([self.seed, epoch, rank])
            pieces = [pieces[k] for k in rng.permutation(len(pieces))]
            k = self.window or max(1, len(pieces))
            blocks = [np.concatenate(pieces[i : i + k]) for i in range(0, len(pieces), k)]
            out = np.concatenate([rng.permutation(b) for b in blocks]) if blocks else np.zeros(0, dtype=np.int64)
        else:
            out = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int64)
        out = out.astype(np.int64, copy=False)
        want = self.per_rank
        if out.size >= want:
            return out[:want]
        tail = out[::-1] if out.size else np.concatenate(self.rank_span(self.world_size - 1))  # n < W: borrow
        return np.concatenate([out, np.resize(tail, want - out.size)])

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (call before each epoch, as with DistributedSampler)."""
        self.epoch, self._start, self._consumed = int(epoch), 0, 0

    def __len__(self) -> int:
        return self.per_rank - self._start

    def __iter__(self) -> Iterator[int]:
        indices = self.rank_indices()
        start = self._start
        self._consumed = start
        for i in indices[start:]:
            self._consumed += 1
            yield int(i)

    def state_dict(self, consumed: int | None = None) -> dict:
        """Where this rank is: ``consumed`` = indices of the current epoch the loop has used (default: yielded)."""
        done = self._consumed if consumed is None else int(consumed)
        if not 0 <= done <= self.per_rank:
            raise ValueError(f"EpochSampler.state_dict: consumed={done} outside 0..{self.per_rank}")
        return {
            "version": STATE_VERSION,
            "n": self.n,
            "batch_size": self.batch_size,
            "shuffle": self.shuffle,
            "seed": self.seed,
            "rank": self.rank,
            "world_size": self.world_size,
            "uneven": self.uneven,
            "order": self.order,
            "window": self.window,
            "n_shards": self.n_shards,
            "epoch": self.epoch,
            "consumed": done,
        }

    def load_state_dict(self, state: dict) -> None:
        """Resume: the next ``__iter__`` yields exactly the indices not yet consumed in ``state['epoch']``. A state
        saved before orders existed (no ``order`` key) was a uniform one."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"EpochSampler: state version {state.get('version')!r}, expected {STATE_VERSION}")
        defaults = {"order": "uniform", "window": None, "n_shards": None}
        for key in ("n", "batch_size", "shuffle", "seed", "rank", "world_size", "uneven", *defaults):
            saved = state[key] if key not in defaults else state.get(key, defaults[key])
            if saved != getattr(self, key):
                raise ValueError(
                    f"EpochSampler: state was saved with {key}={saved!r}, this sampler has {getattr(self, key)!r}"
                )
        self.epoch = int(state["epoch"])
        self._start = self._consumed = int(state["consumed"])


class _ShardGroups:
    """The positions of each shard label, without a per-position copy when positions come shard by shard (a
    dataset's do: sample ids are sorted and a shard is a range of them)."""

    def __init__(self, shards: np.ndarray) -> None:
        shards = shards.astype(np.int64, copy=False)
        ordered = shards.size < 2 or bool(np.all(shards[1:] >= shards[:-1]))
        self._order = None if ordered else np.argsort(shards, kind="stable")
        labels = shards if ordered else shards[self._order]
        first = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]]) if labels.size else np.zeros(0, np.int64)
        self.starts = np.append(first, labels.size).astype(np.int64)
        self.sizes = np.diff(self.starts)
        self.count = int(self.sizes.size)

    def positions(self, g: int) -> np.ndarray:
        a, b = int(self.starts[g]), int(self.starts[g + 1])
        return np.arange(a, b, dtype=np.int64) if self._order is None else self._order[a:b]
