"""A big store from a small one: the scenes of a real store repeated N times, for measurements at dataset size.

Copy ``k`` of scene ``s`` keeps every value of the original rows except the intervals (rebased to the copy's
rows) and the times (shifted by ``k`` scene durations plus one frame), so each copy is a valid, distinct scene
of an l5kit-format store. Written block by block through :class:`lyftprep.io.writer.StoreWriter`, so a store of
16,265 copies costs one block of rows in memory, not the whole store.
"""

from __future__ import annotations

import os

import numpy as np

from lyftprep.io import open_store
from lyftprep.io.format import SCENE_DTYPE
from lyftprep.io.writer import StoreWriter

BLOCK_SCENES = 256


def _scene_rows(store, scene: int, frames: int | None) -> dict[str, np.ndarray]:
    """The raw rows of one scene (truncated to its first ``frames`` frames), intervals relative to the scene."""
    f0, f1 = store.scene_frame_range(scene)
    if frames is not None:
        f1 = min(f1, f0 + frames)
    fr = store.read_frames(f0, f1).copy()
    a0, a1 = int(fr["agent_index_interval"][0, 0]), int(fr["agent_index_interval"][-1, 1])
    t0, t1 = int(fr["traffic_light_faces_index_interval"][0, 0]), int(fr["traffic_light_faces_index_interval"][-1, 1])
    fr["agent_index_interval"] -= a0
    fr["traffic_light_faces_index_interval"] -= t0
    return {"frames": fr, "agents": store.read_agents(a0, a1), "traffic_light_faces": store.read_tl_faces(t0, t1)}


def repeat_store(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    n_scenes: int,
    frames: int | None = None,
    overwrite: bool = False,
) -> str:
    """Write ``dst``: ``n_scenes`` scenes cycling through ``src``'s scenes (each cut to ``frames`` frames)."""
    if n_scenes < 1:
        raise ValueError("repeat_store: n_scenes must be at least 1")
    store = open_store(src)
    originals = [_scene_rows(store, s, frames) for s in range(store.n_scenes)]
    hosts = store.scenes["host"]
    picks = [k % len(originals) for k in range(n_scenes)]
    totals = {
        name: sum(originals[p][name].shape[0] for p in picks) for name in ("frames", "agents", "traffic_light_faces")
    }
    writer = StoreWriter(dst, {"scenes": n_scenes, **totals}, dict(store.attrs), overwrite=overwrite)
    step = {}
    for i, rows in enumerate(originals):
        ts = rows["frames"]["timestamp"]
        step[i] = int(ts[-1] - ts[0]) + int(np.median(np.diff(ts))) if ts.size > 1 else 100_000_000
    offsets = dict.fromkeys(("frames", "agents", "traffic_light_faces"), 0)
    time_shift = 0
    scenes = np.zeros(n_scenes, dtype=SCENE_DTYPE)
    for start in range(0, n_scenes, BLOCK_SCENES):
        blocks: dict[str, list[np.ndarray]] = {"frames": [], "agents": [], "traffic_light_faces": []}
        for k in range(start, min(start + BLOCK_SCENES, n_scenes)):
            rows = originals[picks[k]]
            fr = rows["frames"].copy()
            fr["agent_index_interval"] += offsets["agents"]
            fr["traffic_light_faces_index_interval"] += offsets["traffic_light_faces"]
            fr["timestamp"] += time_shift
            scenes[k]["frame_index_interval"] = (offsets["frames"], offsets["frames"] + fr.shape[0])
            scenes[k]["host"] = hosts[picks[k]]
            scenes[k]["start_time"] = int(fr["timestamp"][0])
            scenes[k]["end_time"] = int(fr["timestamp"][-1])
            blocks["frames"].append(fr)
            blocks["agents"].append(rows["agents"])
            blocks["traffic_light_faces"].append(rows["traffic_light_faces"])
            for name in offsets:
                offsets[name] += rows[name].shape[0]
            time_shift += step[picks[k]]
        for name, parts in blocks.items():
            writer.append(name, np.concatenate(parts))
    writer.append("scenes", scenes)
    return writer.close()
