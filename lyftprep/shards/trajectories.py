"""A reader's trajectory blocks (the static group's ``traj_*`` arrays), decoded once per process.

Consecutive samples of a scene read the same 4-5 blocks (:mod:`lyftprep.features.trajectory_table`), so a
loader that stays within a few scenes for a while decodes each block once instead of once per sample. A
shuffle over more scenes than the cache holds decodes each sample's blocks; so a sample decodes only the parts
it reads (every row's centroids for its pool frames, the agent tracks' rows from its present frame on), each
array's consecutive blocks in one read of their bytes (:meth:`ArrayGroupReader.read_chunks`). The cache is
per process (a DataLoader worker builds its own) and bounded.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from lyftprep.errors import CacheError
from lyftprep.features.trajectory_table import (
    BLOCK_FRAMES,
    BlockHeader,
    TrajectoryWindow,
    decode_agents,
    decode_pool,
)
from lyftprep.shards.arrays import ArrayGroupReader

MAX_BLOCKS = 64  # per part: ~64 × 15 kB (pool) + 64 × 8 kB (agent rows) decoded on the real scene
# consecutive samples share one window (the same blocks and present block) for 16 frames: a 250-frame scene has
# ~16 windows, so a worker shuffling within a shard's blocks of samples keeps a scene's windows
MAX_WINDOWS = 32


class TrajectoryBlocks:
    """Decoded block headers and parts and joined windows, least recently used first out."""

    def __init__(self, max_blocks: int = MAX_BLOCKS, max_windows: int = MAX_WINDOWS) -> None:
        self._heads: OrderedDict[tuple[str, int], BlockHeader] = OrderedDict()
        self._pools: OrderedDict[tuple[str, int], Any] = OrderedDict()
        self._agents: OrderedDict[tuple[str, int], Any] = OrderedDict()
        self._windows: OrderedDict[tuple[str, int, int, int], TrajectoryWindow] = OrderedDict()
        self.max_blocks, self.max_windows = max_blocks, max_windows

    def window(self, reader: ArrayGroupReader, first: int, n: int, t: int) -> TrajectoryWindow:
        """The window of blocks ``first … first + n − 1`` of ``reader``'s file for a sample at frame ``t``: its
        pool part up to the block holding ``t``, its agent part from that block on."""
        first, n, t = int(first), int(n), int(t)
        where = f"shard file '{reader.path}', trajectory blocks {first}-{first + n - 1}"
        key = (reader.path, first, n, t // BLOCK_FRAMES)
        w = self._windows.get(key)
        if w is not None:
            self._windows.move_to_end(key)
            return w
        try:
            heads = self._parts(self._heads, reader, ("traj_frames",), first, n, lambda b, a: BlockHeader.of(a))
            present = (t - heads[0].first_frame) // BLOCK_FRAMES  # the window's block holding frame t
            if not 0 <= present < n:
                raise ValueError(f"frame {t} is not in them (rerun `lyftprep build`)")
            pools = self._parts(self._pools, reader, ("traj_xy",), first, present + 1,
                                lambda b, a: decode_pool(heads[b - first], a))  # fmt: skip
            agents = self._parts(self._agents, reader, ("traj_agent_xy", "traj_agents"), first + present,
                                 n - present, lambda b, xy, a: decode_agents(heads[b - first], xy, a))  # fmt: skip
            w = TrajectoryWindow(heads, pools, agents)
        except (ValueError, IndexError) as exc:
            raise CacheError(where, str(exc)) from None
        self._windows[key] = w
        if len(self._windows) > self.max_windows:
            self._windows.popitem(last=False)
        return w

    def _parts(self, cache: OrderedDict, reader: ArrayGroupReader, names: tuple[str, ...], first: int, n: int,
               decode: Callable[..., Any]) -> list:  # fmt: skip
        """Blocks ``first … first + n − 1`` of one part (``decode(block, *arrays)`` of its arrays ``names``): the
        cached ones as they are, each run of missing ones in one :meth:`~ArrayGroupReader.read_chunks`."""
        got = [cache.get((reader.path, b)) for b in range(first, first + n)]
        k = 0
        while k < n:
            if got[k] is not None:
                cache.move_to_end((reader.path, first + k))
                k += 1
                continue
            stop = k
            while stop < n and got[stop] is None:
                stop += 1
            raw = reader.read_chunks(names, first + k, stop - k)
            for i in range(stop - k):
                b = first + k + i
                got[k + i] = cache[(reader.path, b)] = decode(b, *(raw[name][i] for name in names))
            k = stop
        while len(cache) > self.max_blocks:
            cache.popitem(last=False)
        return got

    def clear(self) -> None:
        self._heads.clear()
        self._pools.clear()
        self._agents.clear()
        self._windows.clear()
