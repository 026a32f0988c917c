"""Trajectory tables: a scene's agent rows stored once, from which every sample's pool and targets are rebuilt.

A sample's pool (BEV positions of every agent row of frames t … t − P + 1) and its targets (the dataset track's
rows at t + 1 … t + F) are gathers of the scene's rows, and consecutive samples gather nearly the same rows; so
the build stores the rows themselves in *blocks* of ``BLOCK_FRAMES`` consecutive frames (the blocks some sample's
window touches), and a sample stores only which blocks hold its window. A block has two parts, read apart: every
row's world centroid (the pool), and the rows of the *agent tracks* — the dataset tracks that are an agent of
some sample of the scene, ~26 % of the real scene's rows — with centroid, world yaw, the track's dense rank and
the row's place (the targets: only an agent's track has targets). Centroids are stored as float32 where every one
of the shard is exactly a float32 (Lyft's are), else float64; read back as float64 either way. A sample reads
the first part of the blocks of its pool frames only and the second part of the blocks from frame t on, so a
sample whose blocks are not cached decodes ~65 kB on the real scene, not the ~200 kB of every part of every
block at float64 (schemas/README.md, "The compact cache", item 9). The reader joins the blocks into a
:class:`TrajectoryWindow` and recomputes the float32 values with the build's own functions
(:func:`transform_points`, :func:`gather_relative`, :func:`gather_headings`) on the same float64 inputs, in the
same shapes, so they are equal bit for bit.

The query API is general: :meth:`TrajectoryWindow.future_rows` answers any list of (agent-track row, present
frame) queries inside the window's agent part — the rows of the same dataset track at the F frames after each
query's present, exactly as :class:`~lyftprep.features.trajectories.TrackLookup` would over the whole scene (the
first row in storage order where a track appears twice in a frame) — and :meth:`TrajectoryWindow.targets` turns
any such query list into targets in one sample's BEV frame.

Pure numerics; the block files are read by :mod:`lyftprep.shards.trajectories`.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lyftprep.features.geometry import transform_points
from lyftprep.features.trajectories import gather_headings, gather_relative
from lyftprep.scene import Scene
from lyftprep.schemas.shards import TRAJECTORY_AGENT_COLUMNS, TRAJECTORY_HEADER_COLUMNS

BLOCK_FRAMES = 16  # frames per block: a study sample (P = 11, F = 50) reads 4-5 of them
HEADER = len(TRAJECTORY_HEADER_COLUMNS)  # traj_frames: the header, each frame's rows, each frame's agent-track rows
FRAMES_LEN = HEADER + 2 * BLOCK_FRAMES
_AGENT = {name: k for k, name in enumerate(TRAJECTORY_AGENT_COLUMNS)}


def window_frames(t: int, n_frames: int, history: int, future: int) -> tuple[int, int]:
    """First and last frame (inclusive) that sample ``t``'s pool and targets read."""
    return max(0, t - history + 1), min(n_frames - 1, t + future)


def scene_blocks(n_frames: int, frames: np.ndarray, history: int, future: int) -> list[int]:
    """The blocks (``j``: frames ``j * BLOCK_FRAMES …``) of a scene that some sample frame's window touches."""
    used: set[int] = set()
    for t in np.asarray(frames, dtype=np.int64).tolist():
        lo, hi = window_frames(t, n_frames, history, future)
        used.update(range(lo // BLOCK_FRAMES, hi // BLOCK_FRAMES + 1))
    return sorted(used)


def sample_blocks(t: int, n_frames: int, history: int, future: int, block_ids: Sequence[int]) -> tuple[int, int]:
    """(position in ``block_ids`` of the block holding sample ``t``'s first window frame, number of blocks)."""
    lo, hi = window_frames(t, n_frames, history, future)
    first = list(block_ids).index(lo // BLOCK_FRAMES)
    return first, hi // BLOCK_FRAMES - lo // BLOCK_FRAMES + 1


def block_rows(scene: Scene, j: int) -> tuple[int, int]:
    """Scene-relative agent rows [start, stop) of block ``j``."""
    lo = j * BLOCK_FRAMES
    hi = min(lo + BLOCK_FRAMES, scene.n_frames)
    return int(scene.agent_offsets[lo]), int(scene.agent_offsets[hi])


def max_block_rows(scene: Scene, block_ids: Sequence[int]) -> int:
    """The most rows any of the scene's blocks ``block_ids`` holds (the shard's padded ``N``)."""
    return max((stop - start for start, stop in (block_rows(scene, j) for j in block_ids)), default=0)


def track_ranks(scene: Scene) -> tuple[np.ndarray, int]:
    """Dense rank of each row's dataset track id in the scene, and the number of tracks."""
    ids, rank = np.unique(np.asarray(scene.track_id, dtype=np.int64), return_inverse=True)
    return rank.astype(np.int32), int(ids.size)


def agent_tracks(ranks: np.ndarray, n_tracks: int, agent_rows: Sequence[np.ndarray]) -> np.ndarray:
    """(n_tracks,) bool: the tracks (dense ranks) that are an agent of some sample (``agent_rows``: each sample's
    scene-relative agent rows) — the only tracks whose future rows a sample's targets read."""
    out = np.zeros(n_tracks, dtype=bool)
    for rows in agent_rows:
        out[ranks[np.asarray(rows, dtype=np.int64)]] = True
    return out


def max_block_agent_rows(scene: Scene, block_ids: Sequence[int], ranks: np.ndarray, agent: np.ndarray) -> int:
    """The most agent-track rows any of the scene's blocks ``block_ids`` holds (the shard's padded ``NA``)."""
    counts = [int(agent[ranks[slice(*block_rows(scene, j))]].sum()) for j in block_ids]
    return max(counts, default=0)


def centroid_bytes(scenes: Sequence[Scene]) -> int:
    """Bytes a stored world coordinate needs (the static group's ``XYB``): 4 where every centroid of ``scenes`` is
    exactly a float32 (Lyft's are: its zarr holds float32 values as float64), else 8. Half the bytes to decode
    where a sample's blocks are not cached, and the reader's float64 are the same values."""
    for scene in scenes:
        c = np.asarray(scene.centroid_m, dtype=np.float64)
        if not np.array_equal(c.astype(np.float32).astype(np.float64), c):
            return 8
    return 4


def encode_block(scene: Scene, j: int, ranks: np.ndarray, n_tracks: int, agent: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of block ``j`` (schemas/shards.py: the static group's ``traj_*``); ``agent``: the scene's agent
    tracks (:func:`agent_tracks`). Centroids stay float64 here; the writer casts them to the shard's ``XYB``."""
    lo = j * BLOCK_FRAMES
    hi = min(lo + BLOCK_FRAMES, scene.n_frames)
    r0, r1 = block_rows(scene, j)
    is_agent = agent[ranks[r0:r1]]
    frame = np.repeat(np.arange(hi - lo), np.diff(scene.agent_offsets[lo : hi + 1]))
    frames = np.zeros(FRAMES_LEN, dtype=np.int64)
    frames[:HEADER] = (scene.scene_index, lo, r0, n_tracks)
    frames[HEADER : HEADER + hi - lo] = np.diff(scene.agent_offsets[lo : hi + 1])
    frames[HEADER + BLOCK_FRAMES : HEADER + BLOCK_FRAMES + hi - lo] = np.bincount(frame[is_agent], minlength=hi - lo)
    rows = np.flatnonzero(is_agent)
    # in (frame, track) order (storage order among equals): the reader's lookup keys come sorted, no sort per read
    rows = rows[np.argsort(frame[rows] * n_tracks + ranks[r0:r1][rows], kind="stable")]
    agents = np.zeros((len(TRAJECTORY_AGENT_COLUMNS), rows.size), dtype=np.int32)
    agents[_AGENT["yaw_bits"]] = np.ascontiguousarray(scene.yaw_rad[r0:r1][rows], dtype=np.float32).view(np.int32)
    agents[_AGENT["track"]] = ranks[r0:r1][rows]
    agents[_AGENT["row"]] = rows
    return {
        "traj_frames": frames,
        "traj_xy": scene.centroid_m[r0:r1].T,
        "traj_agent_xy": scene.centroid_m[r0:r1][rows].T,
        "traj_agents": agents,
    }


@dataclass(frozen=True)
class BlockHeader:
    """A block's ``traj_frames``: where it lies and how many rows (and agent-track rows) each frame has."""

    scene_index: int
    first_frame: int
    first_row: int  # scene-relative agent row of its first row
    n_tracks: int
    frame_rows: np.ndarray  # (BLOCK_FRAMES,) int64
    agent_rows: np.ndarray  # (BLOCK_FRAMES,) int64

    @classmethod
    def of(cls, frames: np.ndarray) -> BlockHeader:
        scene_index, first_frame, first_row, n_tracks = (int(v) for v in frames[:HEADER])
        counts = frames[HEADER:FRAMES_LEN].astype(np.int64)
        return cls(scene_index, first_frame, first_row, n_tracks, counts[:BLOCK_FRAMES], counts[BLOCK_FRAMES:])


def decode_pool(head: BlockHeader, xy: np.ndarray) -> np.ndarray:
    """(n, 2) float64 world centroids of every row of the block, from its ``traj_xy`` as stored (padded; float32
    or float64: the same values)."""
    return np.ascontiguousarray(xy[:, : int(head.frame_rows.sum())].T, dtype=np.float64)


def decode_agents(head: BlockHeader, xy: np.ndarray, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The block's agent-track rows from its ``traj_agent_xy`` and ``traj_agents`` as stored (padded): (2, n)
    centroids and (len(TRAJECTORY_AGENT_COLUMNS), n) int32, kept as they are (views) and converted once per
    window (:class:`TrajectoryWindow`): ~10 numpy calls a window instead of a block."""
    n = int(head.agent_rows.sum())
    return xy[:, :n], agents[:, :n]


class TrajectoryWindow:
    """Consecutive blocks of one scene joined: every row of the first ``len(pools)`` blocks (the pool frames) and
    the agent-track rows of the last ``len(agents)`` blocks (the target frames), each in storage order."""

    def __init__(
        self, heads: Sequence[BlockHeader], pools: Sequence[np.ndarray], agents: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> None:
        """``pools[i]``: block ``i``'s :func:`decode_pool`; ``agents[k]``: block ``len(heads) − len(agents) + k``'s
        :func:`decode_agents`."""
        if not heads:
            raise ValueError("a trajectory window needs at least one block")
        if len(pools) > len(heads) or len(agents) > len(heads):
            raise ValueError(f"{len(pools)} pool parts and {len(agents)} agent parts for {len(heads)} blocks")
        h0 = heads[0]
        for prev, h in itertools.pairwise(heads):
            if h.scene_index != h0.scene_index or h.first_frame != prev.first_frame + BLOCK_FRAMES:
                raise ValueError(
                    f"trajectory blocks not consecutive: scene {prev.scene_index} frame {prev.first_frame}, "
                    f"then scene {h.scene_index} frame {h.first_frame}"
                )
        self.scene_index, self.first_frame, self.first_row = h0.scene_index, h0.first_frame, h0.first_row
        self.n_tracks = h0.n_tracks
        counts = np.concatenate([h.frame_rows for h in heads])
        self.frame_offsets = np.concatenate([[0], np.cumsum(counts)])  # window row of each frame's first row
        self.n_frames = counts.size
        self.pool_frames = len(pools) * BLOCK_FRAMES  # frames first_frame … first_frame + pool_frames − 1
        self.xy = pools[0] if len(pools) == 1 else np.concatenate(pools) if pools else np.zeros((0, 2))
        k0 = len(heads) - len(agents)
        self.agent_first_frame = self.first_frame + k0 * BLOCK_FRAMES
        self._agent_row0 = heads[k0].first_row if agents else self.first_row
        if agents:
            xy = np.concatenate([x for x, _ in agents], axis=1)
            a = np.ascontiguousarray(np.concatenate([v for _, v in agents], axis=1))
        else:
            xy, a = np.zeros((2, 0)), np.zeros((len(TRAJECTORY_AGENT_COLUMNS), 0), np.int32)
        # agent-part rows, in (frame, track) order (the build's): world centroid, yaw, track rank, scene row
        self.agent_xy = np.ascontiguousarray(xy.T, dtype=np.float64)
        self.agent_yaw = a[_AGENT["yaw_bits"]].view(np.float32)
        self.track = a[_AGENT["track"]].astype(np.int64)
        counts = np.concatenate([h.agent_rows for h in heads[k0:]]) if agents else np.zeros(0, np.int64)
        frame = np.repeat(self.agent_first_frame + np.arange(counts.size, dtype=np.int64), counts)
        if frame.size != self.track.size:
            raise ValueError(f"{self.track.size} agent-track rows where the block headers count {frame.size}")
        self.keys = frame * self.n_tracks + self.track  # ascending: the lookup's sorted keys
        if self.keys.size > 1 and bool((self.keys[1:] < self.keys[:-1]).any()):
            raise ValueError(f"agent-track rows from frame {self.agent_first_frame} not in (frame, track) order")
        first_rows = [h.first_row - self._agent_row0 for h in heads[k0:]]
        self.agent_row = (  # scene-relative
            self._agent_row0 + np.repeat(first_rows, [h.agent_rows.sum() for h in heads[k0:]]) + a[_AGENT["row"]]
        ).astype(np.int64)
        # scene row → agent-part row over the agent blocks' rows (-1: not an agent track's row)
        self._agent_of = np.full(int(sum(h.frame_rows.sum() for h in heads[k0:])) if agents else 0, -1, np.int64)
        self._agent_of[self.agent_row - self._agent_row0] = np.arange(self.agent_row.size)

    def _local(self, frame: int, part: int | None = None) -> int:
        f = frame - self.first_frame
        if not 0 <= f < (self.n_frames if part is None else part):
            end = self.first_frame + (self.n_frames if part is None else part) - 1
            raise ValueError(f"frame {frame} outside the trajectory window {self.first_frame} … {end}"
                             f"{'' if part is None else ' (its pool blocks)'} of scene {self.scene_index}")  # fmt: skip
        return f

    def frame_rows(self, frame: int) -> np.ndarray:
        """Window rows of ``frame`` (storage order; rows of the pool part, :attr:`xy`)."""
        f = self._local(frame)
        return np.arange(self.frame_offsets[f], self.frame_offsets[f + 1])

    def window_row(self, scene_row: np.ndarray) -> np.ndarray:
        """Agent-part rows (of :attr:`agent_xy`) of scene-relative agent rows (the static group's ``agent_ids``
        ``agent_row``); a row that is not an agent track's row of the agent blocks raises."""
        local = np.asarray(scene_row, dtype=np.int64) - self._agent_row0
        inside = (local >= 0) & (local < self._agent_of.size)
        at = np.where(inside, self._agent_of[np.where(inside, local, 0)] if self._agent_of.size else -1, -1)
        found = at >= 0
        if not found.all():
            scene_row = local + self._agent_row0
            bad = int(scene_row[~found].flat[0])
            raise ValueError(f"agent row {bad} of scene {self.scene_index} is not an agent track's row of the "
                             f"trajectory window's agent blocks (frames {self.agent_first_frame} …)")  # fmt: skip
        return at

    def pool_rows(self, t: int, history: int) -> tuple[np.ndarray, np.ndarray]:
        """(window rows, offsets) of the pool of sample ``t``: every row of frames t, t − 1, … t − P + 1 (those
        in the scene), step-major, storage order within a frame — the build's pool order."""
        self._local(t, self.pool_frames), self._local(max(0, t - history + 1), self.pool_frames)
        local = t - self.first_frame - np.arange(history)
        present = local >= 0  # frames before the scene's first are not in the window (nor in the pool)
        lo = np.where(present, self.frame_offsets[np.maximum(local, 0)], 0)
        counts = np.where(present, self.frame_offsets[np.maximum(local, 0) + 1], 0) - lo
        offsets = np.zeros(history + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        rows = np.repeat(lo - offsets[:-1], counts) + np.arange(offsets[-1])
        return rows, offsets

    def pool_xy(self, t: int, history: int, bev_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """float32 BEV positions of sample ``t``'s pool (as the build computes them) and the pool offsets."""
        # raise where the window's pool blocks miss a pool frame
        self._local(t, self.pool_frames), self._local(max(0, t - history + 1), self.pool_frames)
        fo = self.frame_offsets
        # the frames' row ranges joined newest first: the same (R, 2) float64 values as ``xy[pool_rows]``, ~3x
        # cheaper than the fancy-index gather
        local = [f - self.first_frame for f in range(t, max(-1, t - history), -1)]
        parts = [self.xy[fo[f] : fo[f + 1]] for f in local]
        offsets = np.zeros(history + 1, dtype=np.int64)
        offsets[1 : len(parts) + 1] = np.cumsum([p.shape[0] for p in parts])
        offsets[len(parts) + 1 :] = offsets[len(parts)]
        return transform_points(np.concatenate(parts), bev_from_world).astype(np.float32), offsets

    def future_rows(self, rows: np.ndarray, t: np.ndarray | int, steps: int) -> np.ndarray:
        """(Q, steps) agent-part rows of the dataset track of each query (agent-part) row at frames t + 1 …
        t + steps (−1 where absent or outside the window: no key there); ``t`` per query or one for all."""
        rows = np.asarray(rows, dtype=np.int64)
        base = (np.asarray(t, dtype=np.int64) + 1) * self.n_tracks + self.track[rows]
        query = base[:, None] + np.arange(0, steps * self.n_tracks, self.n_tracks, dtype=np.int64)[None, :]
        if self.keys.size == 0:
            return np.full(query.shape, -1, dtype=np.int64)
        at = np.searchsorted(self.keys, query)
        np.minimum(at, self.keys.size - 1, out=at)
        return np.where(self.keys[at] == query, at, -1)

    def targets(
        self, rows: np.ndarray, t: np.ndarray | int, steps: int, bev_from_world: np.ndarray, ego_yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets of query (agent-part) rows in one sample's BEV frame, as the build computes them: float32
        (Q, steps, 2) future minus present position, bool (Q, steps) availability, float32 (Q, steps) headings."""
        future = self.future_rows(rows, t, steps)
        rows = np.asarray(rows, dtype=np.int64)
        rel, avail = gather_relative(future, self.agent_xy, self.agent_xy[rows], bev_from_world[:2, :2])
        return rel, avail, gather_headings(future, self.agent_yaw, ego_yaw_rad)
