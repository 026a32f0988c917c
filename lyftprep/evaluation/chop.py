"""Chop a store at N frames per scene, as l5kit's ``create_chopped_dataset`` does, without l5kit.

Writes ``<out>/<store name>`` (every scene cut to its first N frames, raw rows copied), ``<out>/mask.npz`` (one bool
per agent row of the chopped store: l5kit's agents mask of the *unchopped* store at frame N − 1 of each scene,
then "at least ``min_future`` valid future frames"; ``np.savez`` so ``np.load(...)["arr_0"]`` reads it as l5kit's
notebooks do) and ``<out>/gt.csv`` (the 50-step world-frame future of each masked agent). The mask cannot be
rebuilt from the chopped store alone, hence one tool writing all three. L5KIT-CONVENTIONS.md §10.

Everything is written into a temporary sibling folder and renamed into place, so a crash never leaves a folder
that looks like a complete chopped set.
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lyftprep.errors import StoreError, location
from lyftprep.evaluation import FRAMES_TO_COPY, GT_FRAMES, MIN_FUTURE_FRAMES, THRESHOLD
from lyftprep.evaluation.csv import GroundTruth, write_gt_csv
from lyftprep.features.selection import l5kit_agents_mask
from lyftprep.features.trajectories import TrackLookup
from lyftprep.io import open_store
from lyftprep.io.format import SCENE_DTYPE
from lyftprep.io.writer import StoreWriter
from lyftprep.scene import Scene
from lyftprep.synth.repeat import _scene_rows


@dataclass(frozen=True)
class ChopResult:
    """Where a chopped set was written and what it holds."""

    folder: Path
    store: Path
    mask: Path
    gt: Path
    n_scenes: int
    n_agents: int  # agent rows of the chopped store
    n_masked: int  # agents to predict (rows of gt.csv)


def default_out(store: str | os.PathLike[str], frames: int) -> Path:
    """l5kit's destination: ``<parent>/<stem>_chopped_<N>``."""
    p = Path(os.fspath(store).rstrip("/"))
    return p.parent / f"{p.stem}_chopped_{frames}"


def future_ground_truth(scene: Scene, rows: np.ndarray, t: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """World-frame offsets (A, steps, 2) float64 from each row's centroid at frame ``t`` to the same track's
    centroid at frames t+1 … t+steps, and their availability (A, steps) bool (the frame is in the scene and holds
    the track; unavailable offsets are 0) — what l5kit's ``export_zarr_to_csv`` writes, without its float32
    round trip through the agent frame."""
    lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    frames = t + 1 + np.arange(steps)
    fut = lookup.rows(scene.track_id[rows][:, None], frames[None, :])
    avail = fut >= 0
    xy = scene.centroid_m[np.where(avail, fut, 0)] - scene.centroid_m[rows][:, None, :]
    xy[~avail] = 0.0
    return xy, avail


def chop_store(
    store_path: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    frames: int = FRAMES_TO_COPY,
    gt_frames: int = GT_FRAMES,
    min_future: int = MIN_FUTURE_FRAMES,
    threshold: float = THRESHOLD,
    overwrite: bool = False,
) -> ChopResult:
    """Write the chopped set of ``store_path`` into ``out`` (default: l5kit's ``<stem>_chopped_<N>`` beside it)."""
    if frames < 1 or gt_frames < 1 or min_future < 0:
        raise ValueError(f"chop: frames ({frames}) and gt_frames ({gt_frames}) must be ≥ 1, min_future ≥ 0")
    src = os.fspath(store_path).rstrip("/")
    store = open_store(src)
    spans = np.diff(store.scenes["frame_index_interval"], axis=1)[:, 0]
    short = np.flatnonzero(spans <= frames)
    if short.size:
        s = int(short[0])
        raise StoreError(
            location(store=src, array="scenes", scene=s),
            f"has {int(spans[s])} frames; chopping at {frames} needs more than {frames} in every scene "
            f"({short.size} of {store.n_scenes} scenes are too short)",
        )
    folder = Path(out) if out is not None else default_out(src, frames)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder} exists (pass overwrite to replace it)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.parent / f".{folder.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        result = _write(store, src, tmp, frames, gt_frames, min_future, threshold)
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    name = Path(src).name
    return ChopResult(
        folder, folder / name, folder / "mask.npz", folder / "gt.csv", store.n_scenes, result[0], result[1]
    )


def _write(store, src: str, tmp: Path, frames: int, gt_frames: int, min_future: int, threshold: float):
    """Stream the chopped scenes into ``tmp`` (one scene's rows in memory), then the mask and gt.csv."""
    totals = {"frames": store.n_scenes * frames, "agents": 0, "traffic_light_faces": 0}
    for s in range(store.n_scenes):  # first pass over the frames only: the row counts StoreWriter declares
        f0 = store.scene_frame_range(s)[0]
        fr = store.read_frames(f0, f0 + frames)
        totals["agents"] += int(fr["agent_index_interval"][-1, 1] - fr["agent_index_interval"][0, 0])
        totals["traffic_light_faces"] += int(
            fr["traffic_light_faces_index_interval"][-1, 1] - fr["traffic_light_faces_index_interval"][0, 0]
        )
    writer = StoreWriter(tmp / Path(src).name, {"scenes": store.n_scenes, **totals}, dict(store.attrs))
    scenes = np.zeros(store.n_scenes, dtype=SCENE_DTYPE)
    chop_mask = np.zeros(totals["agents"], dtype=bool)
    gt_parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    f_off = a_off = t_off = 0
    for s in range(store.n_scenes):
        rows = _scene_rows(store, s, frames)  # raw rows, intervals relative to the scene
        fr = rows["frames"]
        fr["agent_index_interval"] += a_off
        fr["traffic_light_faces_index_interval"] += t_off
        scenes[s] = store.scenes[s]  # host and times as they were (l5kit keeps the original end_time)
        scenes[s]["frame_index_interval"] = (f_off, f_off + frames)
        writer.append("frames", fr)
        writer.append("agents", rows["agents"])
        writer.append("traffic_light_faces", rows["traffic_light_faces"])

        scene = store.read_scene(s)
        t = frames - 1
        present = np.arange(scene.agent_offsets[t], scene.agent_offsets[t + 1])
        keep = l5kit_agents_mask(scene, threshold)[present, 1] >= min_future
        chop_mask[a_off + present[keep]] = True
        offsets, avail = future_ground_truth(scene, present[keep], t, gt_frames)
        stamp = np.full(int(keep.sum()), scene.timestamp_ns[t], dtype=np.int64)
        gt_parts.append((stamp, scene.track_id[present[keep]], offsets, avail))
        f_off, a_off, t_off = (
            f_off + frames,
            a_off + rows["agents"].shape[0],
            t_off + rows["traffic_light_faces"].shape[0],
        )
    writer.append("scenes", scenes)
    writer.close()
    np.savez(tmp / "mask.npz", chop_mask)
    gt = GroundTruth(
        timestamp=np.concatenate([p[0] for p in gt_parts]),
        track_id=np.concatenate([p[1] for p in gt_parts]),
        coords=np.concatenate([p[2] for p in gt_parts]),
        avails=np.concatenate([p[3] for p in gt_parts]),
    )
    write_gt_csv(tmp / "gt.csv", gt)
    return int(totals["agents"]), int(chop_mask.sum())
