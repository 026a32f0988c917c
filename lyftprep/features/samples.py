"""Assemble every tensor of a scene's samples: identity-free parts once, identity-dependent parts per setting.

Pure functions over a :class:`~lyftprep.scene.Scene`; no I/O. The identity-free :class:`StaticSample` holds the
per-step label rasters, the agents at t with their targets, and a *pool* of every agent row of the history
window (frames t … t − P + 1, all labels) in BEV. A noise setting then only adds an :class:`IdentitySample`:
for each agent and step an index into that pool (its history under the setting's identities), and for each
drawn box a link to the present row that carries the same identity. Dense displacement fields, history and
LSTM states are composed from the two at load time (:mod:`lyftprep.features.compose`), so a further setting
costs a few hundred bytes per sample instead of dense rasters.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lyftprep.features.config import FeatureParams
from lyftprep.features.geometry import angular_distance, invert_rigid, pose_matrices, transform_points
from lyftprep.features.label_blocks import candidate_blocks, clear_blocks, to_blocks
from lyftprep.features.rasters import (
    SUBPIXEL_SHIFT,
    SampleBoxes,
    box_areas,
    box_corners_for,
    box_fixed_corners,
    draw_label_rasters,
    label_dtype,
    sample_boxes,
)
from lyftprep.features.selection import l5kit_agents_mask, sample_frames
from lyftprep.features.trajectories import TrackLookup, gather_headings, gather_relative
from lyftprep.scene import Scene

AV_LINK = -2  # box_link value of the AV's own boxes (its identity is always known)
NO_LINK = -1  # box_link / history_index value where the identity is absent


@dataclass
class SceneGeometry:
    """Per-frame transforms of a scene (all frames, so any frame can be a sample's present)."""

    world_from_bev: np.ndarray  # (F, 3, 3)
    bev_from_world: np.ndarray  # (F, 3, 3)
    raster_from_world: np.ndarray  # (F, 3, 3)

    @classmethod
    def of(cls, scene: Scene, params: FeatureParams) -> SceneGeometry:
        wfb = pose_matrices(scene.ego_translation_m[:, :2], scene.ego_yaw_rad)
        bfw = invert_rigid(wfb)
        return cls(wfb, bfw, params.raster_from_bev() @ bfw)


@dataclass
class StaticSample:
    """One sample's identity-free tensors (BEV frame, metres; see schemas/ for the on-disk layout)."""

    frame_index: int
    timestamp_ns: int
    world_from_bev: np.ndarray  # (3, 3) float64
    # agents at t (A)
    agent_row: np.ndarray  # (A,) int64, scene-relative
    track_id: np.ndarray  # (A,) int64, dataset ids
    xy: np.ndarray  # (A, 2) float32
    yaw: np.ndarray  # (A,) float32
    extent: np.ndarray  # (A, 2) float32, (length, width)
    label: np.ndarray  # (A,) int8, arg-max perception label
    cell: np.ndarray  # (A, 2) int16, (row, col) in the output grid
    cell_rank: np.ndarray  # (A,) int16, 0 for the agent nearest its cell's centre
    speed_mps: np.ndarray  # (A,) float32, NaN where the track has no past
    nn_dist_m: np.ndarray  # (A,) float32, NaN where nothing else is in the frame
    l5kit_mask: np.ndarray  # (A, 2) uint32
    targets: np.ndarray  # (A, H, 2) float32, future minus present position
    targets_avail: np.ndarray  # (A, H) bool
    targets_yaw: np.ndarray  # (A, H) float32, BEV heading
    # rasters
    labels: np.ndarray  # (P, H, W) uint8 | uint16 slot numbers
    label_block_numbers: np.ndarray  # (n,) int32: the stack's non-empty 16 × 16 blocks (features.label_blocks)
    label_blocks: np.ndarray  # (n, 16, 16), the labels' dtype
    n_slots: int
    # history pool: every agent row of frames t-k, k = 0..P-1 (step-major)
    pool_offsets: np.ndarray  # (P + 1,) int64
    pool_row: np.ndarray  # (R,) int64, scene-relative
    pool_xy: np.ndarray  # (R, 2) float32, BEV positions
    ego_xy: np.ndarray  # (P, 2) float32, the AV's BEV position at t-k (0 where the frame is missing)
    ego_avail: np.ndarray  # (P,) bool
    # drawn boxes
    box_step: np.ndarray  # (B,) int16
    box_slot: np.ndarray  # (B,) int32
    box_pool: np.ndarray  # (B,) int32, pool index of the box's row, AV_LINK for the AV


@dataclass
class IdentitySample:
    """One sample's identity-dependent part under one noise setting (indices into the sample's pool)."""

    history_index: np.ndarray  # (A, P) int32, pool index of each agent's row at t-k, NO_LINK if absent
    box_link: np.ndarray  # (B,) int32, pool index (step 0) of the present row with the box's identity


def _pool(scene: Scene, t: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = [0]
    rows = []
    for k in range(p):
        f = t - k
        if f >= 0:
            r = np.arange(int(scene.agent_offsets[f]), int(scene.agent_offsets[f + 1]))
        else:
            r = np.zeros(0, dtype=np.int64)
        rows.append(r)
        offsets.append(offsets[-1] + r.size)
    return np.asarray(offsets, dtype=np.int64), np.concatenate(rows).astype(np.int64)


def _pool_index(scene: Scene, base: np.ndarray | int, frame: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Pool index of scene ``row`` (a row of ``frame``): ``base`` (where its step's rows start in the pool) + its
    place in the frame; −1 (``NO_LINK``) where row < 0. Broadcasts over any shape."""
    local = row - scene.agent_offsets[np.clip(frame, 0, scene.n_frames - 1)]
    return np.where(row >= 0, base + local, NO_LINK).astype(np.int64)


def select_sample_agents(scene: Scene, t: int, params: FeatureParams, raster_from_world: np.ndarray) -> np.ndarray:
    """Scene rows of sample ``t``'s agents: in frame t, label filter passed, centre inside the raster."""
    rows = np.arange(int(scene.agent_offsets[t]), int(scene.agent_offsets[t + 1]))
    rows = rows[scene.label_pass(params.filter_threshold)[rows]]
    px = transform_points(scene.centroid_m[rows], raster_from_world)
    w, h = params.raster_size_px
    inside = (px[:, 0] >= -0.5) & (px[:, 0] < w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] < h - 0.5)
    return rows[inside]


def _cells(px: np.ndarray, params: FeatureParams) -> tuple[np.ndarray, np.ndarray]:
    """Output-grid (row, col) of raster points, and each point's rank in its cell by distance to its centre."""
    c = params.cell_px
    col = np.floor((px[:, 0] + 0.5) / c).astype(np.int64)
    row = np.floor((px[:, 1] + 0.5) / c).astype(np.int64)
    centre = (np.stack([col, row], axis=1) + 0.5) * c - 0.5
    d = np.linalg.norm(px - centre, axis=1)
    key = row * params.output_grid + col
    order = np.lexsort((np.arange(len(key)), d, key))
    rank = np.zeros(len(key), dtype=np.int64)
    sk = key[order]
    first = np.ones(len(key), dtype=bool)
    first[1:] = sk[1:] != sk[:-1]
    group_start = np.maximum.accumulate(np.where(first, np.arange(len(key)), 0))
    rank[order] = np.arange(len(key)) - group_start
    return np.stack([row, col], axis=1), rank


def _speeds(scene: Scene, lookup: TrackLookup, rows: np.ndarray, t: int, params: FeatureParams) -> np.ndarray:
    """Present speed from dataset identities: centre displacement over the longest available window ≤ w steps."""
    w = params.speed_window_steps
    ks = np.arange(1, w + 1)
    past = lookup.rows(scene.track_id[rows][:, None], t - ks[None, :])
    avail = past >= 0
    speed = np.full(rows.size, np.nan, dtype=np.float64)
    if rows.size == 0:
        return speed.astype(np.float32)
    kmax = np.where(avail, ks[None, :], 0).max(axis=1)
    has = kmax > 0
    sel = past[np.arange(rows.size), np.maximum(kmax - 1, 0)]
    disp = np.linalg.norm(scene.centroid_m[rows] - scene.centroid_m[np.maximum(sel, 0)], axis=1)
    speed[has] = disp[has] / (kmax[has] * params.step_time_s)
    return speed.astype(np.float32)


def _nearest_neighbour(scene: Scene, rows: np.ndarray, t: int, params: FeatureParams) -> np.ndarray:
    """Centre distance from each agent to the nearest other filter-passing agent at t or the AV."""
    others = np.arange(int(scene.agent_offsets[t]), int(scene.agent_offsets[t + 1]))
    others = others[scene.label_pass(params.filter_threshold)[others]]
    pts = np.concatenate([scene.centroid_m[others], scene.ego_translation_m[t : t + 1, :2]])
    ids = np.concatenate([others, [-1]])
    if rows.size == 0:
        return np.zeros(0, dtype=np.float32)
    d = np.linalg.norm(scene.centroid_m[rows][:, None, :] - pts[None, :, :], axis=-1)
    d[rows[:, None] == ids[None, :]] = np.inf
    nn = d.min(axis=1)
    return np.where(np.isfinite(nn), nn, np.nan).astype(np.float32)


def static_samples(
    scene: Scene, params: FeatureParams, frames: np.ndarray | None = None, reuse_labels: bool = False
) -> Iterator[StaticSample]:
    """Yield the identity-free sample of every sample frame (memory stays at one sample's rasters).

    ``reuse_labels``: every sample's dense ``labels`` is drawn on one canvas (per label dtype), valid only until
    the next sample is asked for; the canvas is cleared block by block (:func:`clear_blocks`) instead of a fresh
    zeroed 2.9 MB stack a sample. For consumers that keep only the blocks (the shard writer)."""
    canvases: dict[np.dtype, tuple[np.ndarray, np.ndarray]] = {}  # dtype -> (canvas, its drawn blocks)
    geo = SceneGeometry.of(scene, params)
    frames = sample_frames(scene.n_frames, params) if frames is None else np.asarray(frames, dtype=np.int64)
    true_lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    mask = l5kit_agents_mask(scene, params.filter_threshold)
    labels_arg = np.argmax(scene.label_probabilities, axis=1).astype(np.int8)
    p, h = params.history_steps, params.future_steps
    for t in frames:
        t = int(t)
        bfw = geo.bev_from_world[t]
        rot = bfw[:2, :2]
        rows = select_sample_agents(scene, t, params, geo.raster_from_world[t])
        xy_bev = transform_points(scene.centroid_m[rows], bfw)
        px = transform_points(scene.centroid_m[rows], geo.raster_from_world[t])
        cell, rank = _cells(px, params)
        future = true_lookup.rows(scene.track_id[rows][:, None], t + 1 + np.arange(h)[None, :])
        targets, targets_avail = gather_relative(future, scene.centroid_m, scene.centroid_m[rows], rot)
        ego_yaw = float(scene.ego_yaw_rad[t])
        boxes = sample_boxes(scene, t, params)
        fixed = box_fixed_corners(box_corners_for(scene, boxes, t), geo.raster_from_world[t])
        canvas = None
        if reuse_labels:
            dtype = label_dtype(boxes.n_slots)
            if dtype in canvases:
                canvas = clear_blocks(*canvases[dtype])
            else:
                canvas = np.zeros((p, params.raster_size_px[1], params.raster_size_px[0]), dtype=dtype)
        labels = draw_label_rasters(fixed, boxes, params, box_areas(scene, boxes), out=canvas, out_is_zero=True)
        block_numbers, blocks = to_blocks(labels, candidate_blocks(fixed, boxes.step, SUBPIXEL_SHIFT, labels.shape))
        if reuse_labels:
            canvases[labels.dtype] = (labels, block_numbers)
        pool_offsets, pool_row = _pool(scene, t, p)
        ego_frames = t - np.arange(p)
        ego_avail = ego_frames >= 0
        ego_xy = np.zeros((p, 2))
        ego_xy[ego_avail] = transform_points(scene.ego_translation_m[ego_frames[ego_avail], :2], bfw)
        box_pool = _pool_index(scene, pool_offsets[boxes.step], t - boxes.step, boxes.row)
        box_pool = np.where(boxes.row < 0, AV_LINK, box_pool)
        yield StaticSample(
            frame_index=t,
            timestamp_ns=int(scene.timestamp_ns[t]),
            world_from_bev=geo.world_from_bev[t].copy(),
            agent_row=rows,
            track_id=scene.track_id[rows].copy(),
            xy=xy_bev.astype(np.float32),
            yaw=angular_distance(scene.yaw_rad[rows].astype(np.float64), ego_yaw).astype(np.float32),
            extent=scene.extent_m[rows, :2].copy(),
            label=labels_arg[rows],
            cell=cell.astype(np.int16),
            cell_rank=rank.astype(np.int16),
            speed_mps=_speeds(scene, true_lookup, rows, t, params),
            nn_dist_m=_nearest_neighbour(scene, rows, t, params),
            l5kit_mask=mask[rows],
            targets=targets,
            targets_avail=targets_avail,
            targets_yaw=gather_headings(future, scene.yaw_rad, ego_yaw),
            labels=labels,
            label_block_numbers=block_numbers,
            label_blocks=blocks,
            n_slots=boxes.n_slots,
            pool_offsets=pool_offsets,
            pool_row=pool_row,
            pool_xy=transform_points(scene.centroid_m[pool_row], bfw).astype(np.float32),
            ego_xy=ego_xy.astype(np.float32),
            ego_avail=ego_avail,
            box_step=boxes.step.astype(np.int16),
            box_slot=boxes.slot.astype(np.int32),
            box_pool=box_pool.astype(np.int32),
        )


@dataclass(frozen=True)
class SampleStructure:
    """The identity-free skeleton of a sample that every noise setting's pass reuses: agents, pool, boxes."""

    frame: int
    rows: np.ndarray  # scene rows of the agents at t
    pool_offsets: np.ndarray
    boxes: SampleBoxes


def sample_structures(scene: Scene, params: FeatureParams, frames: np.ndarray | None = None) -> list[SampleStructure]:
    """Agents, pool offsets and boxes of every sample frame (cheap: selection only, no drawing)."""
    geo = SceneGeometry.of(scene, params)
    frames = sample_frames(scene.n_frames, params) if frames is None else np.asarray(frames, dtype=np.int64)
    out = []
    for t in frames.tolist():
        rows = select_sample_agents(scene, t, params, geo.raster_from_world[t])
        pool_offsets, _ = _pool(scene, t, params.history_steps)
        out.append(SampleStructure(t, rows, pool_offsets, sample_boxes(scene, t, params)))
    return out


@dataclass
class IdentityBlock:
    """The identity parts of a list of samples, concatenated: sample ``i`` owns agent rows
    ``agent_offsets[i]:agent_offsets[i+1]`` of ``history_index`` and boxes ``box_offsets[i]:box_offsets[i+1]``."""

    history_index: np.ndarray  # (ΣA, P) int32
    box_link: np.ndarray  # (ΣB,) int32
    agent_offsets: np.ndarray  # (S + 1,) int64
    box_offsets: np.ndarray  # (S + 1,) int64

    def sample(self, i: int) -> IdentitySample:
        a0, a1 = self.agent_offsets[i], self.agent_offsets[i + 1]
        b0, b1 = self.box_offsets[i], self.box_offsets[i + 1]
        return IdentitySample(history_index=self.history_index[a0:a1], box_link=self.box_link[b0:b1])


def identity_block(scene: Scene, track_id: np.ndarray, params: FeatureParams,
                   structures: list[SampleStructure]) -> IdentityBlock:  # fmt: skip
    """Every sample's identity part under one set of identities, in a handful of vectorised passes over the
    concatenated agents and boxes of all samples (a noise setting costs this per shard, so it must be cheap)."""
    track_id = np.asarray(track_id, dtype=np.int64)
    lookup = TrackLookup(track_id, scene.agent_frame, scene.n_frames)
    p = params.history_steps
    ks = np.arange(p)
    n_agents = np.array([st.rows.size for st in structures], dtype=np.int64)
    n_boxes = np.array([st.boxes.row.size for st in structures], dtype=np.int64)
    t = np.array([st.frame for st in structures], dtype=np.int64)
    pool_offsets = np.array([st.pool_offsets for st in structures], dtype=np.int64).reshape(len(structures), p + 1)
    empty = np.zeros(0, dtype=np.int64)
    rows = np.concatenate([st.rows for st in structures] or [empty]).astype(np.int64)
    agent_t = np.repeat(t, n_agents)
    frames = agent_t[:, None] - ks[None, :]
    hist_rows = lookup.rows(track_id[rows][:, None], frames)
    history_index = _pool_index(scene, np.repeat(pool_offsets[:, :p], n_agents, axis=0), frames, hist_rows)
    box_row = np.concatenate([st.boxes.row for st in structures] or [empty]).astype(np.int64)
    box_t = np.repeat(t, n_boxes)
    is_av = box_row < 0
    present = lookup.rows(np.where(is_av, -1, track_id[np.maximum(box_row, 0)]), box_t)
    present = np.where(is_av, -1, present)
    link = _pool_index(scene, 0, box_t, present)  # pool_offsets[0] == 0: step 0's rows come first in the pool
    link = np.where(is_av, AV_LINK, link)
    return IdentityBlock(
        history_index=history_index.astype(np.int32),
        box_link=link.astype(np.int32),
        agent_offsets=np.concatenate([[0], np.cumsum(n_agents)]).astype(np.int64),
        box_offsets=np.concatenate([[0], np.cumsum(n_boxes)]).astype(np.int64),
    )


def identity_samples(
    scene: Scene,
    track_id: np.ndarray,
    params: FeatureParams,
    frames: np.ndarray | None = None,
    structures: list[SampleStructure] | None = None,
) -> Iterator[tuple[int, IdentitySample]]:
    """Yield (frame, identity part) of every sample frame for one set of identities (a noise setting's).

    Works from the samples' structure (recomputed from the scene unless given), never from the identity-free
    shards, so a setting can be rebuilt alone.
    """
    structures = structures if structures is not None else sample_structures(scene, params, frames)
    block = identity_block(scene, track_id, params, structures)
    for i, st in enumerate(structures):
        yield st.frame, block.sample(i)
