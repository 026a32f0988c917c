"""A detection-noise setting's shard outputs: its noisy rows once per shard, and per sample what they change.

The noisy detections of a shard's scenes (``perception``, then the identity source run on them) are one table
per shard (``DETECTIONS``, the setting's tracks stage). Per sample, the setting's ``detections`` group then
holds what the sample's inputs need beyond the static group (schemas/README.md, "Detection-noise settings"):

* the noisy label stack as the blocks where it differs from the static one (``label_diff``), as label-bit rows;
* the noisy boxes' slots (their step, noisy-pool index and link to the present row of their identity: computed);
* each static agent's history as indices into the noisy pool, followed from its own present detection (the
  noisy row of frame t made from its row that passes the label filter) by the setting's identities (stored;
  the boxes' pool indices and links are computed from the table at load, by :func:`window_index`);
* how many such detections it has at t (0: missing, 2+: duplicated; pipelines/PROTOCOL.md) and the present
  speed / nearest-neighbour distance its detection shows.

The sample's agents (who is scored, at which cell) and their targets stay the static group's: the dataset's
boxes and identities. The noisy pool (frames t … t − P + 1 of the noisy rows, BEV) is gathered at load from the
table with the build's own functions, so ``drop-p0`` and ``jitter-0m`` load the same bits as ``none``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import polars as pl

from lyftprep.features import rasters
from lyftprep.features.config import FeatureParams
from lyftprep.features.geometry import transform_points
from lyftprep.features.index_deltas import to_deltas
from lyftprep.features.label_blocks import candidate_blocks, clear_blocks, to_blocks
from lyftprep.features.label_diff import block_difference, encode_changed
from lyftprep.features.rasters import AV_SLOT, SampleBoxes
from lyftprep.features.samples import (
    AV_LINK,
    NO_LINK,
    IdentityBlock,
    SampleStructure,
    SceneGeometry,
    _nearest_neighbour,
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
            "label_pass": d.label_pass(label_threshold),
        },
        schema=DETECTIONS.polars_schema(),
    )


@dataclass(frozen=True)
class SceneRows:
    """One scene's noisy rows as the table stores them (storage order: frame, then row)."""

    offsets: np.ndarray  # (n_frames + 1,) int64: frame f's rows are offsets[f]:offsets[f + 1]
    source_row: np.ndarray  # (N,) int64: global agents row it was made from (-1: a false positive)
    track_id: np.ndarray  # (N,) int64: the setting's identity
    slot_id: np.ndarray  # (N,) int64: the dataset id of its source row (a false positive: a fresh id above them)
    label_pass: np.ndarray  # (N,) bool
    xy: np.ndarray  # (N, 2) float64 world centroids

    @functools.cached_property
    def lookup(self) -> TrackLookup:
        """(setting's id, frame) → row, built once per scene (a sample then costs two binary searches)."""
        frame = np.repeat(np.arange(self.offsets.size - 1, dtype=np.int64), np.diff(self.offsets))
        return TrackLookup(self.track_id, frame, self.offsets.size - 1)

    @classmethod
    def of_table(cls, df: pl.DataFrame, n_frames: int | None = None) -> SceneRows:
        frame = df["frame_index"].to_numpy()
        n = int(frame.max(initial=-1)) + 1 if n_frames is None else int(n_frames)
        return cls(
            offsets=np.searchsorted(frame, np.arange(n + 1)).astype(np.int64),
            source_row=df["agent_row"].to_numpy().astype(np.int64),
            track_id=df["track_id"].to_numpy().astype(np.int64),
            slot_id=df["track_id_true"].to_numpy().astype(np.int64),
            label_pass=df["label_pass"].to_numpy().astype(bool),
            xy=np.column_stack([df["x_m"].to_numpy(), df["y_m"].to_numpy()]).astype(np.float64).reshape(-1, 2),
        )


@dataclass(frozen=True)
class WindowIndex:
    """A sample's indices into its noisy pool (frames t … t − P + 1 of the noisy rows, step-major), computed
    from the table's columns alone, by the build and by the reader alike (so nothing of it is stored)."""

    pool_rows: np.ndarray  # (R',) rows of the scene's table
    box_step: np.ndarray  # (B',) the boxes drawn: per step the AV's, then the rows passing the filter
    box_pool: np.ndarray  # (B',) pool index (AV_LINK: the AV)
    box_link: np.ndarray  # (B',) pool index (step 0) of the row at t with the box's identity (-1; AV_LINK)
    history_index: np.ndarray  # (A, P) from each agent's detection shown at t (-1: absent / none shown)
    present: np.ndarray  # (A,) the agent's own present detections (passing the filter; PROTOCOL.md)
    present_row: np.ndarray  # (A,) its detection shown at t (a table row; -1: none)


def window_index(rows: SceneRows, t: int, p: int, ego_history: bool, agent_rows: np.ndarray,
                 agent_tracks: np.ndarray, boxes: bool = True, agents: bool = True) -> WindowIndex:  # fmt: skip
    """Boxes, box links and the agents' history of sample ``t`` (``agent_rows``, ``agent_tracks``: the static
    agents' global rows and dataset ids). An agent's *own present detection* is a row of frame t made from its row
    and passing the filter (counted: ``present``); the detection *shown* for it is the first row of frame t made
    from its dataset track and passing the filter (its own present detection, or a stale one under latency), and
    its history follows that row's identity. Identities are looked up as the build's ``TrackLookup`` does: the
    lowest row of a frame with the id. ``boxes=False`` / ``agents=False``: the box arrays / the agents' arrays
    come back empty (the reader stores the history, and needs the boxes for the track-based form only)."""
    n = rows.offsets.size - 1
    ks = np.arange(p)
    f = t - ks
    valid = (f >= 0) & (f < n)
    fc = np.clip(f, 0, max(n - 1, 0))
    starts = np.where(valid, rows.offsets[fc], 0)
    counts = np.where(valid, rows.offsets[fc + 1] - rows.offsets[fc], 0)
    pool_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n_pool = int(pool_offsets[-1])
    pool_rows = np.repeat(starts - pool_offsets[:-1], counts) + np.arange(n_pool, dtype=np.int64)
    lookup = rows.lookup
    n0 = int(counts[0])
    present_rows = pool_rows[:n0]  # frame t's rows: the pool's first
    passing0 = rows.label_pass[present_rows]
    if boxes:
        box_step, box_pool, box_link = _window_boxes(rows, t, p, ego_history, pool_rows, counts, starts[0])
    else:
        box_step = box_pool = box_link = np.zeros(0, dtype=np.int64)
    agent_rows, agent_tracks = np.asarray(agent_rows), np.asarray(agent_tracks)
    if not agents:
        agent_rows, agent_tracks = agent_rows[:0], agent_tracks[:0]
    own = (rows.source_row[present_rows][None, :] == agent_rows[:, None]) & passing0[None, :]
    present = own.sum(axis=1)
    shown = (rows.slot_id[present_rows][None, :] == agent_tracks[:, None]) & passing0[None, :]
    first = np.where(shown.any(axis=1), np.argmax(shown, axis=1), -1) if n0 else np.full(len(agent_rows), -1)
    first_id = np.where(first >= 0, rows.track_id[present_rows[np.maximum(first, 0)]] if n0 else _NO_ID, _NO_ID)
    hist_rows = lookup.rows(first_id[:, None], f[None, :])  # -1 outside the scene or where the id is absent
    history = np.where(hist_rows >= 0, pool_offsets[None, :p] + hist_rows - starts[None, :], NO_LINK)
    return WindowIndex(
        pool_rows=pool_rows,
        box_step=box_step,
        box_pool=box_pool,
        box_link=box_link,
        history_index=history.astype(np.int64).reshape(-1, p),
        present=present.astype(np.int64),
        present_row=np.where(first >= 0, present_rows[np.maximum(first, 0)] if n0 else -1, -1).astype(np.int64),
    )


def _window_boxes(rows: SceneRows, t: int, p: int, ego_history: bool, pool_rows: np.ndarray, counts: np.ndarray,
                  start0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(box_step, box_pool, box_link) of :func:`window_index`: per step (frames t … max(t - P + 1, 0)) the AV's
    (every step with ego history, else step 0), then the step's rows that pass the filter, in row order
    (features.rasters.sample_boxes); each box's link to the row of frame t with its identity."""
    ks = np.arange(p)
    n_pool = pool_rows.size
    pos = np.arange(n_pool, dtype=np.int64)
    step_of = np.repeat(ks, counts)
    steps = int(min(p, t + 1))
    av_step = ks[:steps] if ego_history else ks[:1]
    passing = rows.label_pass[pool_rows]
    key = np.concatenate([av_step * (n_pool + 1), step_of[passing] * (n_pool + 1) + 1 + pos[passing]])
    order = np.argsort(key, kind="stable")
    box_step = np.concatenate([av_step, step_of[passing]])[order]
    box_pool = np.concatenate([np.full(av_step.size, AV_LINK), pos[passing]])[order]
    ids = rows.track_id[pool_rows]
    is_av = box_pool == AV_LINK
    box_id = np.where(is_av, _NO_ID, ids[np.maximum(box_pool, 0)] if n_pool else _NO_ID)
    present_rows = rows.lookup.rows(box_id, t)
    box_link = np.where(present_rows >= 0, present_rows - start0, NO_LINK)
    box_link = np.where(is_av, AV_LINK, box_link)
    return box_step.astype(np.int64), box_pool.astype(np.int64), box_link.astype(np.int64)


_NO_ID = np.iinfo(np.int64).min  # no identity to look up (the AV; an agent without a present detection)


def _slots(noisy: Scene, w: WindowIndex, static_boxes: SampleBoxes) -> SampleBoxes:
    """The window's boxes with slots over the union of the static window's ids and the noisy rows' slot ids
    (``noisy.track_id``: the source rows' dataset ids, a false positive's fresh one), so a box keeps its static
    slot and the label stack changes only where the boxes do."""
    agent = w.box_pool >= 0
    row = np.where(agent, w.pool_rows[np.maximum(w.box_pool, 0)] if w.pool_rows.size else -1, -1)
    tid = np.where(agent, noisy.track_id[np.maximum(row, 0)] if noisy.n_agents else -1, -1)
    union = np.union1d(static_boxes.slot_track_id[2:], tid[agent]).astype(np.int64)
    slot = np.where(agent, np.searchsorted(union, tid) + 2, AV_SLOT).astype(np.int64)
    return SampleBoxes(w.box_step, row, slot, int(union.size + 1), np.concatenate([[0, -1], union]).astype(np.int64))


def _label_blocks(scene: Scene, boxes: SampleBoxes, t: int, params: FeatureParams, rfw: np.ndarray,
                  canvases: dict | None = None):  # fmt: skip
    """(numbers, blocks) of the boxes' label stack. ``canvases`` (dtype → (canvas, its drawn blocks)): one
    canvas per label dtype, cleared block by block for the next stack (as the static stage does: zeroing a fresh
    11 × 512² stack a draw cost ~a fifth of this stage). The blocks returned are copies."""
    fixed = rasters.box_fixed_corners(rasters.box_corners_for(scene, boxes, t), rfw)
    dtype = rasters.label_dtype(boxes.n_slots)
    canvas = None
    if canvases is not None and dtype in canvases:
        canvas = clear_blocks(*canvases[dtype])
    labels = rasters.draw_label_rasters(fixed, boxes, params, rasters.box_areas(scene, boxes), out=canvas,
                                        out_is_zero=canvas is not None)  # fmt: skip
    numbers, blocks = to_blocks(labels, candidate_blocks(fixed, boxes.step, rasters.SUBPIXEL_SHIFT, labels.shape))
    if canvases is not None:
        canvases[dtype] = (labels, numbers)
    return numbers, blocks


def scene_rows(scene: Scene, det: Detections, track_id: np.ndarray, label_threshold: float) -> SceneRows:
    """What the table holds of one scene's noisy rows (without writing it)."""
    src = det.source_row
    return SceneRows(
        offsets=np.asarray(det.scene.agent_offsets, dtype=np.int64),
        source_row=np.where(src >= 0, src + scene.agent_row0, -1).astype(np.int64),
        track_id=np.asarray(track_id, dtype=np.int64),
        slot_id=np.where(src >= 0, scene.track_id[np.maximum(src, 0)], det.scene.track_id).astype(np.int64),
        label_pass=det.scene.label_pass(label_threshold),
        xy=np.asarray(det.scene.centroid_m, dtype=np.float64),
    )


def detection_samples(scene: Scene, noisy: Scene, rows: SceneRows, params: FeatureParams,
                      structures: list[SampleStructure], static_blocks=None, windows=None):  # fmt: skip
    """Per sample of the scene: its ``detections`` group arrays (before padding) and its window index.

    ``noisy``: the noisy rows, ``track_id`` = their slot ids (:func:`noisy_rows`); ``rows``: the table's view
    of them (the setting's identities). ``static_blocks``: per sample, the static group's (numbers, blocks)
    when already stored (read back: a label stack drawn again costs ~a third of the stage), else drawn here.
    ``windows``: per sample, its (window index, slotted boxes) when already computed (:func:`_windows`)."""
    geo = SceneGeometry.of(scene, params)
    windows = windows if windows is not None else _windows(scene, noisy, rows, params, structures)
    canvases: dict = {}
    identified = dataclasses.replace(noisy, track_id=rows.track_id, _cache={})
    lookup = TrackLookup(rows.track_id, noisy.agent_frame, noisy.n_frames)
    for i, st in enumerate(structures):
        t = st.frame
        rfw = geo.raster_from_world[t]
        w, boxes = windows[i]
        if w.pool_rows.size > _I16:
            raise ValueError(f"scene {scene.scene_index}, frame {t}: {w.pool_rows.size} noisy pool rows exceed int16")
        base = static_blocks(i) if static_blocks is not None else None
        if base is None:
            base = _label_blocks(scene, st.boxes, t, params, rfw, canvases)
        base_numbers, base_blocks = base
        numbers, blocks = _label_blocks(noisy, boxes, t, params, rfw, canvases)
        changed_numbers, changed = block_difference(base_numbers, base_blocks, numbers, blocks)
        seen = w.present_row >= 0
        speed = np.full(st.rows.size, np.nan, dtype=np.float32)
        nn = np.full(st.rows.size, np.nan, dtype=np.float32)
        if seen.any():
            speed[seen] = _speeds(identified, lookup, w.present_row[seen], t, params)
            nn[seen] = _nearest_neighbour(noisy, w.present_row[seen], t, params)
        steps, slots, bits = encode_changed(changed_numbers, changed)
        yield (
            {
                "counts": np.array([boxes.step.size, boxes.n_slots, changed_numbers.size], dtype=np.int32),
                "box_slot": boxes.slot.astype(np.int16),
                "history_index": to_deltas(w.history_index, 1, np.int16),  # pool rows fit int16 (checked above)
                "present": np.minimum(w.present, 127).astype(np.int8),
                "seen": np.column_stack([speed, nn]).astype(np.float32).reshape(-1, 2),
                "changed_steps": steps,
                "changed_slots": slots,
                "changed_bits": bits,
            },
            w,
        )


def write_detection_shard(
    path: str,
    scenes: Sequence[Scene],
    noisy: Sequence[tuple[Scene, SceneRows]],
    params: FeatureParams,
    structures: Sequence[list[SampleStructure]],
    dims: dict[str, int],
    truth: IdentityBlock,
    static_blocks=None,
) -> pl.DataFrame:
    """Write one detection-noise setting's group to the zip ``path``; return its per-agent index rows.

    ``noisy``: per scene (noisy rows with their slot ids, the table's view of them);
    ``truth``: the dataset identities' indices (for ``history_switched``); ``static_blocks``: sample offset in
    the shard → the static group's (numbers, blocks), or None to draw them."""
    n_samples = sum(len(s) for s in structures)
    windows = [_windows(sc, rows, table, params, sts) for sc, (rows, table), sts in zip(scenes, noisy, structures)]
    slots = max([dims.get("S", 1), *(boxes.n_slots for ws in windows for _, boxes in ws)])
    writer = ArrayGroupWriter(DETECTION, n_samples, {"A": dims["A"], "P": dims["P"], "S": slots, "H": dims["H"],
                                                     "W": dims["W"]})  # fmt: skip
    cols: dict[str, list] = {c: [] for c in ("offset", "agent_index", "history_steps", "history_switched",
                                             "present_detections", "seen_speed_mps", "seen_nn_dist_m")}  # fmt: skip
    offset = 0
    for scene, (rows, table), sts, ws in zip(scenes, noisy, structures, windows):
        slot_ids = rows.track_id
        first = offset
        blocks = None if static_blocks is None else (lambda i, first=first: static_blocks(first + i))
        for st, (arrays, w) in zip(sts, detection_samples(scene, rows, table, params, sts, blocks, ws)):
            writer.add(arrays)
            hi = w.history_index
            a = hi.shape[0]
            true_hi = truth.sample(offset).history_index
            row_track = slot_ids[w.pool_rows[np.maximum(hi, 0)]] if w.pool_rows.size else hi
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


def _windows(scene: Scene, noisy: Scene, rows: SceneRows, params: FeatureParams,
             structures: list[SampleStructure]) -> list[tuple[WindowIndex, SampleBoxes]]:  # fmt: skip
    """Each sample's window index and slotted boxes (computed once: the shard's slot count, the label dtype,
    must be known before the first sample is written)."""
    out = []
    for st in structures:
        agents = st.rows + scene.agent_row0, scene.track_id[st.rows]
        w = window_index(rows, st.frame, params.history_steps, params.render_ego_history, *agents)
        out.append((w, _slots(noisy, w, st.boxes)))
    return out


def noisy_rows(scene: Scene, det: Detections) -> Scene:
    """The noisy rows as a scene whose ``track_id`` is their slot id (the source row's dataset id, a false
    positive's fresh one): what the label stack is drawn from."""
    real = det.source_row >= 0
    slot_id = np.where(real, scene.track_id[np.maximum(det.source_row, 0)], det.scene.track_id)
    return dataclasses.replace(det.scene, track_id=slot_id.astype(np.int64), _cache={})


class DetectionTable:
    """A shard's noisy rows for the reader: per scene, its :class:`SceneRows` (the shard's table read once)."""

    def __init__(self, df: pl.DataFrame) -> None:
        parts = df.partition_by("scene_index", as_dict=True, maintain_order=True)
        self._scenes = {int(k[0]): SceneRows.of_table(sub) for k, sub in parts.items()}
        self._empty = SceneRows.of_table(df.clear())

    def sample(self, scene_index: int, t: int, params: FeatureParams, agent_rows: np.ndarray,
               agent_tracks: np.ndarray, bev_from_world: np.ndarray, boxes: bool = True,
               agents: bool = True):  # fmt: skip
        """(window index, (R', 2) float32 BEV pool) of sample ``t``: the build's, computed the build's way
        (``boxes`` / ``agents``: see :func:`window_index`)."""
        rows = self._scenes.get(int(scene_index), self._empty)
        w = window_index(rows, t, params.history_steps, params.render_ego_history, agent_rows, agent_tracks, boxes,
                         agents)  # fmt: skip
        return w, transform_points(rows.xy[w.pool_rows], bev_from_world).astype(np.float32)

    def pool(self, scene_index: int, t: int, p: int, bev_from_world: np.ndarray) -> np.ndarray:
        """(R', 2) float32 BEV pool of sample ``t`` alone (frames t … t − P + 1 of the noisy rows, step-major, as
        :func:`window_index` orders it): what a reader with the stored history needs of the window."""
        rows = self._scenes.get(int(scene_index), self._empty)
        n = rows.offsets.size - 1
        frames = [f for f in range(t, t - p, -1) if 0 <= f < n]
        parts = [rows.xy[rows.offsets[f] : rows.offsets[f + 1]] for f in frames]  # slices: no gather
        xy = np.concatenate(parts) if parts else np.zeros((0, 2), dtype=np.float64)
        return transform_points(xy, bev_from_world).astype(np.float32)
