"""A reader's trajectory blocks (the static group's ``traj_*`` arrays), decoded once per process.

Consecutive samples of a scene read the same 4-5 blocks (:mod:`lyftprep.features.trajectory_table`), so a
loader that stays within a few scenes for a while decodes each block once instead of once per sample; a
shuffle over more scenes than the cache holds decodes each sample's blocks (~14 kB of zstd, ~45 kB decoded
each on the real scene: ~0.6-0.9 ms a sample more on this project's shared machine, schemas/README.md). The
cache is per process (a DataLoader worker builds its own) and bounded.
"""

from __future__ import annotations

from collections import OrderedDict

from lyftprep.errors import CacheError
from lyftprep.features.trajectory_table import DecodedBlock, TrajectoryWindow
from lyftprep.shards.arrays import ArrayGroupReader

_BLOCK_ARRAYS = ("traj_frames", "traj_xy", "traj_yaw_track")
MAX_BLOCKS = 64  # ~64 × 40 kB decoded on the real scene: a few scenes' worth per worker
# consecutive samples share one window (the same blocks) for 16 frames: a 250-frame scene has ~16 windows of
# ~0.3 MB joined, so a worker shuffling within a shard's blocks of samples keeps a scene's windows (~10 MB)
MAX_WINDOWS = 32


class TrajectoryBlocks:
    """Decoded blocks and joined windows, least recently used first out."""

    def __init__(self, max_blocks: int = MAX_BLOCKS, max_windows: int = MAX_WINDOWS) -> None:
        self._blocks: OrderedDict[tuple[str, int], DecodedBlock] = OrderedDict()
        self._windows: OrderedDict[tuple[str, int, int], TrajectoryWindow] = OrderedDict()
        self.max_blocks, self.max_windows = max_blocks, max_windows

    def window(self, reader: ArrayGroupReader, first: int, n: int) -> TrajectoryWindow:
        """The window of blocks ``first … first + n − 1`` of ``reader``'s file."""
        key = (reader.path, int(first), int(n))
        w = self._windows.get(key)
        if w is not None:
            self._windows.move_to_end(key)
            return w
        try:
            w = TrajectoryWindow([self._block(reader, b) for b in range(first, first + n)])
        except ValueError as exc:
            raise CacheError(
                f"shard file '{reader.path}', trajectory blocks {first}-{first + n - 1}", str(exc)
            ) from None
        self._windows[key] = w
        if len(self._windows) > self.max_windows:
            self._windows.popitem(last=False)
        return w

    def _block(self, reader: ArrayGroupReader, b: int) -> DecodedBlock:
        key = (reader.path, b)
        block = self._blocks.get(key)
        if block is not None:
            self._blocks.move_to_end(key)
            return block
        a = reader.read_many(_BLOCK_ARRAYS, b)
        block = DecodedBlock.of(a["traj_frames"], a["traj_xy"], a["traj_yaw_track"])
        self._blocks[key] = block
        if len(self._blocks) > self.max_blocks:
            self._blocks.popitem(last=False)
        return block

    def clear(self) -> None:
        self._blocks.clear()
        self._windows.clear()
