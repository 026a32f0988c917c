"""Whole-store validation (``lyftprep inspect``): the per-array and per-scene checks of
:mod:`lyftprep.io.validate` run over every scene of an opened store, reading ``frames`` one chunk at a time.

Apart from :mod:`lyftprep.io.validate` so that the checks know nothing of the reader (the reader uses them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lyftprep.errors import StoreError, location
from lyftprep.io.validate import check_intervals

if TYPE_CHECKING:
    from lyftprep.io.reader import L5KitStore


def validate_store(store: L5KitStore, deep: bool = True) -> None:
    """Whole-store checks: scene intervals against ``frames``, every frame's intervals, then (``deep``)
    every scene's values. Reads ``frames`` one chunk at a time so memory stays bounded."""
    scenes_iv = store.scenes["frame_index_interval"]
    check_intervals(scenes_iv, store.n_frames, store.path, "scenes", "frame_index_interval", expect_start=0)
    empty = np.flatnonzero(scenes_iv[:, 1] == scenes_iv[:, 0])
    if empty.size:
        raise StoreError(location(store=store.path, array="scenes", scene=int(empty[0])), "empty scene (no frames)")
    if store.n_scenes and scenes_iv[-1, 1] != store.n_frames:
        raise StoreError(
            location(store=store.path, array="scenes", scene=store.n_scenes - 1),
            f"frame_index_interval ends at {scenes_iv[-1, 1]}, but 'frames' has {store.n_frames} rows",
        )
    prev_a, prev_t = 0, 0
    last = None
    for start, frames in store.iter_frames():
        ai = frames["agent_index_interval"]
        ti = frames["traffic_light_faces_index_interval"]
        check_intervals(ai, store.n_agents, store.path, "frames", "agent_index_interval", None, start, prev_a)
        check_intervals(
            ti,
            store.n_tl_faces,
            store.path,
            "frames",
            "traffic_light_faces_index_interval",
            None,
            start,
            prev_t,
        )
        prev_a, prev_t = int(ai[-1, 1]), int(ti[-1, 1])
        last = frames[-1]
    if last is not None:
        if int(last["agent_index_interval"][1]) != store.n_agents:
            raise StoreError(
                location(store=store.path, array="frames", frame=store.n_frames - 1),
                f"agent_index_interval ends at {int(last['agent_index_interval'][1])}, "
                f"but 'agents' has {store.n_agents} rows",
            )
        if int(last["traffic_light_faces_index_interval"][1]) != store.n_tl_faces:
            raise StoreError(
                location(store=store.path, array="frames", frame=store.n_frames - 1),
                "traffic_light_faces_index_interval ends at "
                f"{int(last['traffic_light_faces_index_interval'][1])}, but 'traffic_light_faces' has "
                f"{store.n_tl_faces} rows",
            )
    if deep:
        for s in range(store.n_scenes):
            store.read_scene(s, validate=True)
