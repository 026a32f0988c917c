"""Trajectory tables: a scene's agent rows stored once, from which every sample's pool and targets are rebuilt.

A sample's pool (BEV positions of every agent row of frames t … t − P + 1) and its targets (the dataset track's
rows at t + 1 … t + F) are gathers of the scene's rows, and consecutive samples gather nearly the same rows; so
the build stores the rows themselves — world centroid (float64), world yaw, the dataset track's dense rank —
in *blocks* of ``BLOCK_FRAMES`` consecutive frames (the blocks some sample's window touches), and a sample
stores only which blocks hold its window. The reader joins those blocks into a :class:`TrajectoryWindow` and
recomputes the float32 values with the build's own functions (:func:`transform_points`,
:func:`gather_relative`, :func:`gather_headings`) on the same float64 inputs, in the same shapes, so they are
equal bit for bit.

The query API is general: :meth:`TrajectoryWindow.future_rows` answers any list of (row, present frame)
queries inside the window — the rows of the same dataset track at the F frames after each query's present,
exactly as :class:`~lyftprep.features.trajectories.TrackLookup` would over the whole scene (the first row in
storage order where a track appears twice in a frame) — and :meth:`TrajectoryWindow.targets` turns any such
query list into targets in one sample's BEV frame. A setting whose targets come from ground truth for other
agents than the sample's (detection noise) asks with its own rows and present frames.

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
from lyftprep.schemas.shards import TRAJECTORY_HEADER_COLUMNS

BLOCK_FRAMES = 16  # frames per block: a study sample (P = 11, F = 50) reads 4-5 of them
HEADER = len(TRAJECTORY_HEADER_COLUMNS)  # traj_frames: the header, then each frame's row count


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


def encode_block(scene: Scene, j: int, ranks: np.ndarray, n_tracks: int) -> dict[str, np.ndarray]:
    """The arrays of block ``j`` (schemas/shards.py: the static group's ``traj_*``)."""
    lo = j * BLOCK_FRAMES
    hi = min(lo + BLOCK_FRAMES, scene.n_frames)
    r0, r1 = block_rows(scene, j)
    frames = np.zeros(HEADER + BLOCK_FRAMES, dtype=np.int64)
    frames[:HEADER] = (scene.scene_index, lo, r0, n_tracks)
    frames[HEADER : HEADER + hi - lo] = np.diff(scene.agent_offsets[lo : hi + 1])
    yaw_bits = np.ascontiguousarray(scene.yaw_rad[r0:r1], dtype=np.float32).view(np.int32)
    return {
        "traj_frames": frames,
        "traj_xy": scene.centroid_m[r0:r1].T,
        "traj_yaw_track": np.stack([yaw_bits, ranks[r0:r1].astype(np.int32)]),
    }


@dataclass(frozen=True)
class DecodedBlock:
    """One block as the reader keeps it (per worker, :mod:`lyftprep.shards.trajectories`): its rows, and their
    (frame, track) keys sorted once, so a window's keys are a concatenation (frames ascend block to block)."""

    scene_index: int
    first_frame: int
    first_row: int  # scene-relative agent row of its first row
    n_tracks: int
    frame_rows: np.ndarray  # (BLOCK_FRAMES,) int64
    xy: np.ndarray  # (n, 2) float64
    yaw: np.ndarray  # (n,) float32
    track: np.ndarray  # (n,) int64, dense rank of the dataset track id in the scene
    keys: np.ndarray  # (n,) int64 sorted: frame * n_tracks + track
    order: np.ndarray  # (n,) int64: the block row of each sorted key (stable: storage order among equals)

    @classmethod
    def of(cls, frames: np.ndarray, xy: np.ndarray, yaw_track: np.ndarray) -> DecodedBlock:
        """From the block's ``traj_frames``, ``traj_xy``, ``traj_yaw_track`` as stored (padded)."""
        scene_index, first_frame, first_row, n_tracks = (int(v) for v in frames[:HEADER])
        counts = frames[HEADER:].astype(np.int64)
        n = int(counts.sum())
        track = yaw_track[1, :n].astype(np.int64)
        key = np.repeat(first_frame + np.arange(counts.size, dtype=np.int64), counts) * n_tracks + track
        order = np.argsort(key, kind="stable")
        yaw = yaw_track[0, :n].view(np.float32)
        return cls(scene_index, first_frame, first_row, n_tracks, counts, np.ascontiguousarray(xy[:, :n].T), yaw,
                   track, key[order], order)  # fmt: skip


class TrajectoryWindow:
    """Consecutive blocks of one scene joined: the rows of frames ``first_frame …`` in storage order."""

    def __init__(self, blocks: Sequence[DecodedBlock]) -> None:
        if not blocks:
            raise ValueError("a trajectory window needs at least one block")
        b0 = blocks[0]
        for prev, b in itertools.pairwise(blocks):
            if b.scene_index != b0.scene_index or b.first_frame != prev.first_frame + BLOCK_FRAMES:
                raise ValueError(
                    f"trajectory blocks not consecutive: scene {prev.scene_index} frame {prev.first_frame}, "
                    f"then scene {b.scene_index} frame {b.first_frame}"
                )
        self.scene_index, self.first_frame, self.first_row = b0.scene_index, b0.first_frame, b0.first_row
        self.n_tracks = b0.n_tracks
        counts = np.concatenate([b.frame_rows for b in blocks])
        self.frame_offsets = np.concatenate([[0], np.cumsum(counts)])  # window row of each frame's first row
        self.n_frames = counts.size
        if len(blocks) == 1:
            self.xy, self.yaw, self.track, self.keys, self.order = b0.xy, b0.yaw, b0.track, b0.keys, b0.order
        else:
            base = np.cumsum([0] + [b.xy.shape[0] for b in blocks[:-1]])
            self.xy = np.concatenate([b.xy for b in blocks])
            self.yaw = np.concatenate([b.yaw for b in blocks])
            self.track = np.concatenate([b.track for b in blocks])
            self.keys = np.concatenate([b.keys for b in blocks])
            self.order = np.concatenate([b.order + o for b, o in zip(blocks, base)])

    def _local(self, frame: int) -> int:
        f = frame - self.first_frame
        if not 0 <= f < self.n_frames:
            raise ValueError(f"frame {frame} outside the trajectory window {self.first_frame} … "
                             f"{self.first_frame + self.n_frames - 1} of scene {self.scene_index}")  # fmt: skip
        return f

    def frame_rows(self, frame: int) -> np.ndarray:
        """Window rows of ``frame`` (storage order)."""
        f = self._local(frame)
        return np.arange(self.frame_offsets[f], self.frame_offsets[f + 1])

    def window_row(self, scene_row: np.ndarray) -> np.ndarray:
        """Window rows of scene-relative agent rows (the static group's ``agent_ids`` ``agent_row``)."""
        return np.asarray(scene_row, dtype=np.int64) - self.first_row

    def pool_rows(self, t: int, history: int) -> tuple[np.ndarray, np.ndarray]:
        """(window rows, offsets) of the pool of sample ``t``: every row of frames t, t − 1, … t − P + 1 (those
        in the scene), step-major, storage order within a frame — the build's pool order."""
        self._local(t), self._local(max(0, t - history + 1))  # raise where the window misses a pool frame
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
        self._local(t), self._local(max(0, t - history + 1))  # raise where the window misses a pool frame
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
        """(Q, steps) window rows of the dataset track of each query row at frames t + 1 … t + steps (−1 where
        absent or outside the window: no key there); ``t`` per query or one present frame for all."""
        rows = np.asarray(rows, dtype=np.int64)
        base = (np.asarray(t, dtype=np.int64) + 1) * self.n_tracks + self.track[rows]
        query = base[:, None] + np.arange(0, steps * self.n_tracks, self.n_tracks, dtype=np.int64)[None, :]
        if self.keys.size == 0:
            return np.full(query.shape, -1, dtype=np.int64)
        at = np.searchsorted(self.keys, query)
        np.minimum(at, self.keys.size - 1, out=at)
        return np.where(self.keys[at] == query, self.order[at], -1)

    def targets(
        self, rows: np.ndarray, t: np.ndarray | int, steps: int, bev_from_world: np.ndarray, ego_yaw_rad: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Targets of query rows in one sample's BEV frame, as the build computes them: float32 (Q, steps, 2)
        future minus present position, bool (Q, steps) availability, float32 (Q, steps) BEV headings."""
        future = self.future_rows(rows, t, steps)
        rows = np.asarray(rows, dtype=np.int64)
        rel, avail = gather_relative(future, self.xy, self.xy[rows], bev_from_world[:2, :2])
        return rel, avail, gather_headings(future, self.yaw, ego_yaw_rad)
