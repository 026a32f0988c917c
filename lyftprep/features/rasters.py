"""Per-step agent label rasters: the identity-free source of both occupancy and displacement channels.

For history step k (frame t − k) every drawn box — the AV (with l5kit's ego extent) and every agent passing the
label filter in that frame — is filled with its *slot* number, using the present frame's ``raster_from_world``
(l5kit draws every step with the present transform). Occupancy is ``label > 0``: a true union of the boxes,
unlike l5kit's single even-odd ``fillPoly`` call where overlapping boxes cancel. Displacement channels are
``vectors[k][label]`` (see :mod:`lyftprep.features.displacement`).

Slots: 1 is the AV; agents get 2, 3, … in order of their dataset track id over the sample's whole history
window, so a parked car keeps its slot (and its pixels) from step to step, which is what makes the stack
compress well. Where boxes overlap, the smaller box is drawn last and wins (a pedestrian beside a bus stays
visible); equal areas fall back to slot order.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lyftprep.features.config import EGO_EXTENT_M, FeatureParams
from lyftprep.features.geometry import box_corners_world, transform_points
from lyftprep.scene import Scene

SUBPIXEL_SHIFT = 9  # l5kit's CV2_SHIFT: corners × 2^9, truncated
AV_SLOT = 1


@dataclass(frozen=True)
class SampleBoxes:
    """The boxes drawn in one sample's label rasters (identity-free).

    ``step[b]`` history step, ``row[b]`` scene-relative agent row (−1 for the AV), ``slot[b]`` label value.
    ``n_slots`` = max slot; ``slot_track_id[s]`` the dataset id behind slot s (−1 for the AV, 0 for slot 0).
    """

    step: np.ndarray
    row: np.ndarray
    slot: np.ndarray
    n_slots: int
    slot_track_id: np.ndarray


def sample_boxes(scene: Scene, t: int, params: FeatureParams) -> SampleBoxes:
    """Which boxes sample ``t``'s label rasters hold, and their slots (no drawing).

    Per history step k (frames t, t − 1, … ≥ 0): the AV's box (every step with ``render_ego_history``, else at
    k = 0 only), then the rows of frame t − k that pass the label filter, in row order. Built for all steps at
    once (it runs twice a sample: a per-step loop cost ~0.1 ms)."""
    ks = np.arange(min(params.history_steps, t + 1), dtype=np.int64)
    offsets = scene.agent_offsets
    starts, counts = offsets[t - ks], offsets[t - ks + 1] - offsets[t - ks]
    av = np.ones(ks.size, dtype=np.int64) if params.render_ego_history else (ks == 0).astype(np.int64)
    per_step = av + counts  # boxes of each step before filtering: the AV's (if drawn), then the frame's rows
    first = np.cumsum(per_step) - per_step
    pos = np.arange(int(per_step.sum()), dtype=np.int64) - np.repeat(first, per_step)  # position within its step
    step = np.repeat(ks, per_step)
    row = np.repeat(starts - av, per_step) + pos  # row − 1 at position 0 where the AV comes first
    is_av = pos < np.repeat(av, per_step)
    row[is_av] = -1
    keep = is_av.copy()
    keep[~is_av] = scene.label_pass(params.filter_threshold)[row[~is_av]]
    step, row = step[keep], row[keep]
    tid = np.where(row >= 0, scene.track_id[np.maximum(row, 0)], -1)
    agent_ids = np.unique(tid[row >= 0])
    slot = np.where(row >= 0, np.searchsorted(agent_ids, tid) + 2, AV_SLOT).astype(np.int64)
    slot_track_id = np.concatenate([[0, -1], agent_ids]).astype(np.int64)
    return SampleBoxes(step=step, row=row, slot=slot, n_slots=int(agent_ids.size + 1), slot_track_id=slot_track_id)


def box_areas(scene: Scene, boxes: SampleBoxes) -> np.ndarray:
    """(B,) box areas l·w in m² (from the extents, so the draw order never depends on the frame)."""
    r = np.maximum(boxes.row, 0)
    ext = np.where((boxes.row < 0)[:, None], np.array(EGO_EXTENT_M), scene.extent_m[r, :2].astype(np.float64))
    return ext[:, 0] * ext[:, 1]


def box_corners_for(scene: Scene, boxes: SampleBoxes, t: int) -> np.ndarray:
    """(B, 4, 2) world corners of the boxes (the AV's from its pose at that step's frame)."""
    frame = t - boxes.step
    is_av = boxes.row < 0
    r = np.maximum(boxes.row, 0)
    centroid = np.where(is_av[:, None], scene.ego_translation_m[frame, :2], scene.centroid_m[r])
    yaw = np.where(is_av, scene.ego_yaw_rad[frame], scene.yaw_rad[r].astype(np.float64))
    extent = np.where(is_av[:, None], np.array(EGO_EXTENT_M), scene.extent_m[r, :2].astype(np.float64))
    return box_corners_world(centroid, yaw, extent)


def label_dtype(n_slots: int) -> np.dtype:
    """uint8 while every slot fits (≤ 255), else uint16."""
    return np.dtype(np.uint8) if n_slots <= 255 else np.dtype(np.uint16)


def box_fixed_corners(corners_world: np.ndarray, raster_from_world: np.ndarray) -> np.ndarray:
    """(B, 4, 2) int32 raster corners in 1/2^SUBPIXEL_SHIFT pixels, truncated toward zero as l5kit does: what
    ``fillConvexPoly`` draws, and what :func:`lyftprep.features.label_blocks.candidate_blocks` bounds."""
    px = transform_points(np.asarray(corners_world).reshape(-1, 2), raster_from_world).reshape(-1, 4, 2)
    fixed = (px * (1 << SUBPIXEL_SHIFT)).astype(np.int64)
    return np.clip(fixed, -(1 << 30), (1 << 30)).astype(np.int32)


def draw_label_rasters(
    fixed: np.ndarray,
    boxes: SampleBoxes,
    params: FeatureParams,
    area_m2: np.ndarray,
    out: np.ndarray | None = None,
    out_is_zero: bool = False,
) -> np.ndarray:
    """(P, H, W) label rasters: slot numbers of the boxes (``fixed``: :func:`box_fixed_corners`), 0 where no box
    is. One ``fillConvexPoly`` per box; larger boxes first (``area_m2``), so a smaller box drawn over a larger
    one keeps its pixels. ``out`` (of :func:`label_dtype`) is zeroed first unless ``out_is_zero``."""
    w, h = params.raster_size_px
    dtype = label_dtype(boxes.n_slots)
    if out is None:
        out = np.zeros((params.history_steps, h, w), dtype=dtype)
    elif not out_is_zero:
        out[...] = 0
    if boxes.step.size == 0:
        return out
    order = np.lexsort((boxes.slot, -np.asarray(area_m2)))
    # the loop runs ~300 times a sample: planes, polygons and slots prepared as Python objects first (numpy
    # indexing per box cost ~0.15 ms a sample here)
    planes = list(out)
    for step, poly, slot in zip(boxes.step[order].tolist(), list(fixed[order]), boxes.slot[order].tolist()):
        cv2.fillConvexPoly(planes[step], poly, slot, cv2.LINE_8, SUBPIXEL_SHIFT)
    return out
