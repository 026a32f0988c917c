"""A detection-noise setting's shard outputs: its noisy rows once per shard, and per sample what they change.

The noisy detections of a shard's scenes (``perception``, then the identity source run on them) are one table
per shard (``DETECTIONS``, the setting's tracks stage). Per sample, the setting's ``detections`` group then
holds what the sample's inputs need beyond the static group (schemas/README.md, "Detection-noise settings"):

* the noisy label stack as the blocks where it differs from the static one (``label_diff``);
* the noisy boxes (step, slot, noisy-pool index) and their links to the present row of their identity;
* each static agent's history as indices into the noisy pool, followed from its own present detection (the
  noisy row of frame t made from its row that passes the label filter) by the setting's identities;
* how many such detections it has at t (0: missing, 2+: duplicated; pipelines/PROTOCOL.md) and the present
  speed / nearest-neighbour distance its detection shows.

The sample's agents (who is scored, at which cell) and their targets stay the static group's: the dataset's
boxes and identities. The noisy pool (frames t … t − P + 1 of the noisy rows, BEV) is gathered at load from the
table with the build's own functions, so ``drop-p0`` and ``jitter-0m`` load the same bits as ``none``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import polars as pl

from lyftprep.features import rasters
from lyftprep.features.config import FeatureParams
from lyftprep.features.geometry import transform_points
from lyftprep.features.label_blocks import candidate_blocks, to_blocks
from lyftprep.features.label_diff import block_difference, encode_changed
from lyftprep.features.rasters import AV_SLOT, SampleBoxes, sample_boxes
from lyftprep.features.samples import (
    AV_LINK,
    NO_LINK,
    IdentityBlock,
    SampleStructure,
    SceneGeometry,
    _nearest_neighbour,
    _pool,
    _pool_index,
    _speeds,
)
from lyftprep.features.trajectories import TrackLookup
from lyftprep.scene import Scene
from lyftprep.schemas.shards import AGENT_DETECTION_INDEX, DETECTION, DETECTIONS
from lyftprep.shards.arrays import ArrayGroupWriter
from lyftprep.tracking.perception import Detections

_I16 = np.iinfo(np.int16).max


def detections_frame(scene: Scene, det: Detections, track_id: np.ndarray, confirmed: np.ndarray,
                     store_index: int, label_threshold: float) -> pl.DataFrame:  # fmt: skip
    """The DETECTIONS rows of one scene: every noisy row in storage order (frame, then row)."""
    d = det.scene
    src = det.source_row
    real = src >= 0
    slot_id = np.where(real, scene.track_id[np.maximum(src, 0)], d.track_id)  # a false positive's fresh id
    n = d.n_agents
    return pl.DataFrame(
        {
            "store_index": np.full(n, store_index, dtype=np.int16),
            "scene_index": np.full(n, scene.scene_index, dtype=np.int32),
            "frame_index": d.agent_frame.astype(np.int32),
            "agent_row": np.where(real, src + scene.agent_row0, -1).astype(np.int64),
            "track_id_true": slot_id.astype(np.int64),
            "track_id": np.asarray(track_id, dtype=np.int64),
            "confirmed": np.asarray(confirmed, dtype=bool),
            "x_m": d.centroid_m[:, 0].astype(np.float64),
            "y_m": d.centroid_m[:, 1].astype(np.float64),
            "yaw_rad": d.yaw_rad.astype(np.float32),
            "length_m": d.extent_m[:, 0].astype(np.float32),
            "width_m": d.extent_m[:, 1].astype(np.float32),
            "label_pass": d.label_pass(label_threshold),
        },
        schema=DETECTIONS.polars_schema(),
    )


def _slotted_boxes(noisy: Scene, t: int, params: FeatureParams, static_boxes: SampleBoxes) -> SampleBoxes:
    """The noisy rows' boxes of sample ``t`` with slots over the union of the static window's ids and the noisy
    rows' (``noisy.track_id``: the source rows' dataset ids, a false positive's fresh one), so a box keeps its
    static slot and the label stack changes only where the boxes do."""
    nb = sample_boxes(noisy, t, params)
    agent = nb.row >= 0
    tid = np.where(agent, noisy.track_id[np.maximum(nb.row, 0)], -1)
    union = np.union1d(static_boxes.slot_track_id[2:], tid[agent]).astype(np.int64)
    slot = np.where(agent, np.searchsorted(union, tid) + 2, AV_SLOT).astype(np.int64)
    return SampleBoxes(nb.step, nb.row, slot, int(union.size + 1), np.concatenate([[0, -1], union]).astype(np.int64))


def _label_blocks(scene: Scene, boxes: SampleBoxes, t: int, params: FeatureParams, rfw: np.ndarray):
    fixed = rasters.box_fixed_corners(rasters.box_corners_for(scene, boxes, t), rfw)
    labels = rasters.draw_label_rasters(fixed, boxes, params, rasters.box_areas(scene, boxes))
    return to_blocks(labels, candidate_blocks(fixed, boxes.step, rasters.SUBPIXEL_SHIFT, labels.shape))


def _present_detections(noisy: Scene, source_row: np.ndarray, t: int, rows: np.ndarray, threshold: float):
    """(count (A,), first (A,) noisy row or -1) of each static agent row's own detections in frame t."""
    r0, r1 = int(noisy.agent_offsets[t]), int(noisy.agent_offsets[t + 1])
    own = (source_row[r0:r1][None, :] == rows[:, None]) & noisy.label_pass(threshold)[r0:r1][None, :]
    count = own.sum(axis=1)
    first = np.where(count > 0, r0 + np.argmax(own, axis=1), -1) if own.shape[1] else np.full(rows.size, -1)
    return count.astype(np.int64), first.astype(np.int64)


def detection_samples(scene: Scene, noisy: Scene, source_row: np.ndarray, track_id: np.ndarray,
                      params: FeatureParams, structures: list[SampleStructure]):  # fmt: skip
    """Per sample of the scene: its ``detections`` group arrays (before padding) and its history index.

    ``noisy``: the noisy rows, ``track_id`` = their slot ids (:func:`detections_frame`'s ``track_id_true``);
    ``track_id`` (the argument): the setting's identities of those rows."""
    geo = SceneGeometry.of(scene, params)
    p = params.history_steps
    ks = np.arange(p)
    track_id = np.asarray(track_id, dtype=np.int64)
    lookup = TrackLookup(track_id, noisy.agent_frame, noisy.n_frames)
    identified = dataclasses.replace(noisy, track_id=track_id, _cache={})
    for st in structures:
        t = st.frame
        rfw = geo.raster_from_world[t]
        base_numbers, base_blocks = _label_blocks(scene, st.boxes, t, params, rfw)
        boxes = _slotted_boxes(noisy, t, params, st.boxes)
        numbers, blocks = _label_blocks(noisy, boxes, t, params, rfw)
        changed_numbers, changed = block_difference(base_numbers, base_blocks, numbers, blocks)
        pool_offsets, pool_row = _pool(noisy, t, p)
        if pool_row.size > _I16:
            raise ValueError(f"scene {scene.scene_index}, frame {t}: {pool_row.size} noisy pool rows exceed int16")
        box_pool = _pool_index(noisy, pool_offsets[boxes.step], t - boxes.step, boxes.row)
        is_av = boxes.row < 0
        box_pool = np.where(is_av, AV_LINK, box_pool)
        present = lookup.rows(np.where(is_av, -1, track_id[np.maximum(boxes.row, 0)]), t)
        link = _pool_index(noisy, 0, t, np.where(is_av, -1, present))
        link = np.where(is_av, AV_LINK, link)
        count, first = _present_detections(noisy, source_row, t, st.rows, params.filter_threshold)
        seen = first >= 0
        hist_rows = lookup.rows(track_id[np.maximum(first, 0)][:, None], t - ks[None, :])
        hist_rows[~seen] = NO_LINK
        history = _pool_index(noisy, pool_offsets[None, :p], t - ks[None, :], hist_rows)
        speed = np.full(st.rows.size, np.nan, dtype=np.float32)
        nn = np.full(st.rows.size, np.nan, dtype=np.float32)
        if seen.any():
            speed[seen] = _speeds(identified, lookup, first[seen], t, params)
            nn[seen] = _nearest_neighbour(noisy, first[seen], t, params)
        yield (
            {
                "counts": np.array([boxes.step.size, boxes.n_slots, changed_numbers.size], dtype=np.int32),
                "boxes": np.column_stack([boxes.step, boxes.slot, box_pool]).astype(np.int16).reshape(-1, 3),
                "box_link": link.astype(np.int16),
                "history_index": history.astype(np.int16).reshape(-1, p),
                "present": np.minimum(count, 127).astype(np.int8),
                "seen": np.column_stack([speed, nn]).astype(np.float32).reshape(-1, 2),
                "block_changes": np.diff(changed_numbers.astype(np.int64) + 1, prepend=0),
                "changed_blocks": encode_changed(changed),
            },
            pool_row,
        )


def write_detection_shard(
    path: str,
    scenes: Sequence[Scene],
    noisy: Sequence[tuple[Scene, np.ndarray, np.ndarray]],
    params: FeatureParams,
    structures: Sequence[list[SampleStructure]],
    dims: dict[str, int],
    truth: IdentityBlock,
) -> pl.DataFrame:
    """Write one detection-noise setting's group to the zip ``path``; return its per-agent index rows.

    ``noisy``: per scene (noisy rows with their slot ids, their source rows, the setting's identities);
    ``truth``: the dataset identities' indices (for ``history_switched``)."""
    n_samples = sum(len(s) for s in structures)
    slots = max([dims.get("S", 1), *(int(sl) for sl in _max_slots(scenes, noisy, params, structures))])
    writer = ArrayGroupWriter(DETECTION, n_samples, {"A": dims["A"], "P": dims["P"], "S": slots, "H": dims["H"],
                                                     "W": dims["W"]})  # fmt: skip
    cols: dict[str, list] = {c: [] for c in ("offset", "agent_index", "history_steps", "history_switched",
                                             "present_detections", "seen_speed_mps", "seen_nn_dist_m")}  # fmt: skip
    offset = 0
    for scene, (rows, source_row, track_id), sts in zip(scenes, noisy, structures):
        slot_ids = rows.track_id
        for st, (arrays, pool_row) in zip(sts, detection_samples(scene, rows, source_row, track_id, params, sts)):
            writer.add(arrays)
            hi = arrays["history_index"].astype(np.int64)
            a = hi.shape[0]
            true_hi = truth.sample(offset).history_index
            row_track = slot_ids[pool_row[np.maximum(hi, 0)]]
            other = (hi >= 0) & (row_track != scene.track_id[st.rows][:, None])
            lost = (hi < 0) & (true_hi >= 0)
            cols["offset"].extend([offset] * a)
            cols["agent_index"].extend(range(a))
            cols["history_steps"].extend((hi >= 0).sum(axis=1).tolist())
            cols["history_switched"].extend((other | lost).any(axis=1).tolist())
            cols["present_detections"].extend(arrays["present"].astype(int).tolist())
            for key, k in (("seen_speed_mps", 0), ("seen_nn_dist_m", 1)):
                cols[key].extend(None if np.isnan(v) else float(v) for v in arrays["seen"][:, k])
            offset += 1
    writer.finish(path)
    schema = {k: v for k, v in AGENT_DETECTION_INDEX.polars_schema().items() if k != "sample_id"}
    schema["offset"] = pl.Int32
    return pl.DataFrame(cols, schema=schema)


def _max_slots(scenes, noisy, params, structures):
    """Each sample's noisy slot count (the label dtype must hold the noisy stack's slots too)."""
    for _scene, (rows, _, _), sts in zip(scenes, noisy, structures):
        for st in sts:
            yield _slotted_boxes(rows, st.frame, params, st.boxes).n_slots


def noisy_rows(scene: Scene, det: Detections) -> Scene:
    """The noisy rows as a scene whose ``track_id`` is their slot id (the source row's dataset id, a false
    positive's fresh one): what the label stack is drawn from."""
    real = det.source_row >= 0
    slot_id = np.where(real, scene.track_id[np.maximum(det.source_row, 0)], det.scene.track_id)
    return dataclasses.replace(det.scene, track_id=slot_id.astype(np.int64), _cache={})


class DetectionTable:
    """A shard's noisy rows for the reader: per scene, its rows' world centroids and frame offsets."""

    def __init__(self, df: pl.DataFrame, n_frames: dict[int, int] | None = None) -> None:
        self._scenes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for (scene_index,), sub in df.partition_by("scene_index", as_dict=True, maintain_order=True).items():
            frame = sub["frame_index"].to_numpy()
            xy = np.column_stack([sub["x_m"].to_numpy(), sub["y_m"].to_numpy()])
            last = int(frame.max(initial=-1)) + 1
            offsets = np.searchsorted(frame, np.arange(last + 1)).astype(np.int64)
            self._scenes[int(scene_index)] = (xy, offsets)

    def pool_xy(self, scene_index: int, t: int, p: int, bev_from_world: np.ndarray) -> np.ndarray:
        """(R', 2) float32 BEV positions of the noisy rows of frames t … t − P + 1 (step-major, storage order):
        the build's pool, computed the build's way."""
        xy, offsets = self._scenes.get(int(scene_index), (np.zeros((0, 2)), np.zeros(1, dtype=np.int64)))
        n = offsets.size - 1
        parts = [np.arange(offsets[f], offsets[f + 1]) for f in range(t, t - p, -1) if 0 <= f < n]
        rows = np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, dtype=np.int64)
        return transform_points(xy[rows], bev_from_world).astype(np.float32)
