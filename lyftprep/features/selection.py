"""Which frames become samples, which agents a sample holds, and l5kit's AgentDataset population.

CONTRACT.md "Which agents a sample holds"; L5KIT-CONVENTIONS.md §4 (the agents mask).
"""

from __future__ import annotations

import numpy as np

from lyftprep.features.config import FeatureParams
from lyftprep.features.geometry import angular_distance
from lyftprep.scene import Scene

# l5kit's select_agents thresholds and AgentDataset run-length requirements (dataset/select_agents.py, utils.py)
TH_YAW_DEGREE = 30.0
TH_EXTENT_RATIO = 1.1
TH_DISTANCE_AV_M = 50.0
TH_MIN_AREA_M2 = 0.01
AGENT_MIN_FRAME_HISTORY = 10
AGENT_MIN_FRAME_FUTURE = 1


def sample_frames(n_frames: int, params: FeatureParams) -> np.ndarray:
    """Scene-relative frames t with ``min_history_frames`` past and ``min_future_frames`` future frames,
    every ``frame_stride``-th one starting at the first such frame."""
    first = params.min_history_frames
    last = n_frames - 1 - params.min_future_frames
    if last < first:
        return np.zeros(0, dtype=np.int64)
    return np.arange(first, last + 1, params.frame_stride, dtype=np.int64)


def l5kit_agents_mask(scene: Scene, threshold: float = 0.5) -> np.ndarray:
    """(N, 2) uint32: l5kit's ``agents_mask`` — per row, consecutive valid frames before and after it.

    A vectorised equivalent of l5kit's per-track walk: a row outside the label filter or ≥ 50 m from the AV
    gets (0, 0) and breaks its track's run; a row whose previous row of the same track is not consecutive,
    turns ≥ 30°, or changes its l·w area by a ratio ≥ 1.1 (or either area < 0.01 m²) starts a new run. A run of
    length L gives its k-th row (k, L − 1 − k). Arithmetic follows l5kit's dtypes (float32 extents and areas).
    """
    n = scene.n_agents
    mask = np.zeros((n, 2), dtype=np.uint32)
    if n == 0:
        return mask
    frame = scene.agent_frame
    ego_xy = scene.ego_translation_m[frame, :2]
    dist = np.linalg.norm(ego_xy - scene.centroid_m, axis=1)
    point_ok = scene.label_pass(threshold) & (dist < TH_DISTANCE_AV_M)

    order = np.lexsort((frame, scene.track_id))  # by track, then frame (storage order within a frame is moot)
    tid, fr = scene.track_id[order], frame[order]
    ok = point_ok[order]
    same_track = np.zeros(n, dtype=bool)
    same_track[1:] = tid[1:] == tid[:-1]
    prev_ok = np.zeros(n, dtype=bool)
    prev_ok[1:] = ok[:-1]

    yaw = scene.yaw_rad[order].astype(np.float64)
    dyaw_deg = np.zeros(n)
    dyaw_deg[1:] = np.abs(angular_distance(yaw[1:], yaw[:-1])) * 180.0 / np.pi
    ext = scene.extent_m[order]
    area = (ext[:, 0] * ext[:, 1]).astype(np.float32)
    a_prev = np.empty_like(area)
    a_prev[0] = area[0]
    a_prev[1:] = area[:-1]
    big, small = np.maximum(area, a_prev), np.minimum(area, a_prev)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = (big / small).astype(np.float32)
    extent_ok = (area >= TH_MIN_AREA_M2) & (a_prev >= TH_MIN_AREA_M2) & (ratio.astype(np.float64) < TH_EXTENT_RATIO)
    consecutive = np.zeros(n, dtype=bool)
    consecutive[1:] = fr[1:] == fr[:-1] + 1
    couple_ok = consecutive & (dyaw_deg < TH_YAW_DEGREE) & extent_ok

    continues = same_track & prev_ok & ok & couple_ok
    run_start = ok & ~continues
    run_id = np.cumsum(run_start) - 1
    in_run = ok
    ids = run_id[in_run]
    idx_in_sorted = np.flatnonzero(in_run)
    starts = np.flatnonzero(run_start)
    lengths = np.bincount(ids, minlength=starts.size)
    pos = idx_in_sorted - starts[ids]
    rows = order[idx_in_sorted]
    mask[rows, 0] = pos
    mask[rows, 1] = lengths[ids] - 1 - pos
    return mask


def in_l5kit_population(mask: np.ndarray) -> np.ndarray:
    """(N,) bool: rows l5kit's AgentDataset yields (``mask[:, 0] >= 10 and mask[:, 1] >= 1``)."""
    return (mask[:, 0] >= AGENT_MIN_FRAME_HISTORY) & (mask[:, 1] >= AGENT_MIN_FRAME_FUTURE)
