"""``EpochSampler``: seeded shuffling, equal per-rank splits and exact mid-epoch resume.

An epoch's order is a pure function of ``(seed, epoch)`` (``numpy.random.default_rng([seed, epoch])``), the
same in every process, so ranks agree on it without communicating. Uneven sizes (PEERS.md, pain point 9):

- ``uneven="pad"`` (default): the epoch is extended, by repeating its own first indices, to a multiple of
  ``world_size × batch_size``; every sample is seen, a few twice, and the ranks are disjoint except for those
  repeats.
- ``uneven="drop"``: the epoch is cut to that multiple; the ranks are disjoint, a few samples are skipped this
  epoch (a different few next epoch, as the order changes).

Either way every rank gets the same number of full batches, so no rank waits at a collective for one that has
run out. Rank ``r`` takes positions ``r, r + W, r + 2W, …`` of the epoch.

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
STATE_VERSION = 1


class EpochSampler(Sampler[int]):
    def __init__(
        self,
        n: int,
        batch_size: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        uneven: str = "pad",
    ) -> None:
        if n < 1:
            raise ValueError("EpochSampler: the dataset is empty")
        if batch_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"EpochSampler: bad batch_size={batch_size}, rank={rank}, world_size={world_size}")
        if uneven not in UNEVEN:
            raise ValueError(f"EpochSampler: uneven={uneven!r}, expected one of {UNEVEN}")
        unit = world_size * batch_size
        if uneven == "drop" and n < unit:
            raise ValueError(f"EpochSampler: {n} samples cannot fill one batch of {batch_size} on {world_size} ranks")
        self.n, self.batch_size, self.shuffle, self.seed = n, batch_size, shuffle, seed
        self.rank, self.world_size, self.uneven = rank, world_size, uneven
        self.epoch = 0
        self._start = 0  # position in this rank's epoch list where the next __iter__ begins
        self._consumed = 0  # indices yielded so far in the current epoch (exact only without prefetching)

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
        """The whole epoch's order (all ranks), before splitting: a pure function of (seed, epoch)."""
        order = np.random.default_rng([self.seed, epoch]).permutation(self.n) if self.shuffle else np.arange(self.n)
        total = self.per_rank * self.world_size
        if total > self.n:
            order = np.resize(order, total)  # repeats the order's own beginning
        return order[:total]

    def rank_indices(self, epoch: int | None = None) -> np.ndarray:
        """This rank's indices for ``epoch`` (default: the current one), from the start of the epoch."""
        return self.epoch_order(self.epoch if epoch is None else epoch)[self.rank :: self.world_size]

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
            "epoch": self.epoch,
            "consumed": done,
        }

    def load_state_dict(self, state: dict) -> None:
        """Resume: the next ``__iter__`` yields exactly the indices not yet consumed in ``state['epoch']``."""
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"EpochSampler: state version {state.get('version')!r}, expected {STATE_VERSION}")
        for key in ("n", "batch_size", "shuffle", "seed", "rank", "world_size", "uneven"):
            if state[key] != getattr(self, key):
                raise ValueError(
                    f"EpochSampler: state was saved with {key}={state[key]!r}, this sampler has {getattr(self, key)!r}"
                )
        self.epoch = int(state["epoch"])
        self._start = self._consumed = int(state["consumed"])
