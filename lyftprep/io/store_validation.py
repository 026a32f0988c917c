"""Whole-store validation (``lyftprep inspect``): the per-array and per-scene checks of
:mod:`lyftprep.io.validate` run over every scene of an opened store, reading ``frames`` one chunk at a time and
one scene at a time, so memory stays bounded whatever the store's length.

Apart from :mod:`lyftprep.io.validate` so that the checks know nothing of the reader (the reader uses them).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from lyftprep.errors import SceneError, StoreError, location
from lyftprep.io.validate import check_intervals

if TYPE_CHECKING:
    from lyftprep.io.reader import L5KitStore
    from lyftprep.scene import Scene


def check_structure(store: L5KitStore, n_scenes: int | None = None) -> None:
    """The intervals that tie the arrays together, for the first ``n_scenes`` scenes (all by default): scene
    intervals against ``frames``, then every frame's intervals, ``frames`` read one chunk at a time. A failure
    is a :class:`StoreError` (the store's structure: no scene of it can be trusted)."""
    n = store.n_scenes if n_scenes is None else min(n_scenes, store.n_scenes)
    scenes_iv = np.asarray(store.scenes["frame_index_interval"][:n], dtype=np.int64).reshape(-1, 2)
    whole = n == store.n_scenes
    check_intervals(scenes_iv, store.n_frames, store.path, "scenes", "frame_index_interval", expect_start=0)
    if whole and n and scenes_iv[-1, 1] != store.n_frames:
        raise StoreError(
            location(store=store.path, array="scenes", scene=n - 1),
            f"frame_index_interval ends at {scenes_iv[-1, 1]}, but 'frames' has {store.n_frames} rows",
        )
    n_frames = int(scenes_iv[-1, 1]) if n else 0
    prev_a, prev_t = 0, 0
    last = None
    block = store.chunk_rows("frames")
    for start in range(0, n_frames, block):
        frames = store.read_frames(start, min(start + block, n_frames))
        ai = frames["agent_index_interval"]
        check_intervals(ai, store.n_agents, store.path, "frames", "agent_index_interval", None, start, prev_a)
        prev_a = int(ai[-1, 1])
        if store.has_tl_faces:
            ti = frames["traffic_light_faces_index_interval"]
            field = "traffic_light_faces_index_interval"
            check_intervals(ti, store.n_tl_faces, store.path, "frames", field, None, start, prev_t)
            prev_t = int(ti[-1, 1])
        last = frames[-1]
    if last is None or not whole:
        return
    if int(last["agent_index_interval"][1]) != store.n_agents:
        raise StoreError(
            location(store=store.path, array="frames", frame=store.n_frames - 1),
            f"agent_index_interval ends at {int(last['agent_index_interval'][1])}, "
            f"but 'agents' has {store.n_agents} rows",
        )
    if store.has_tl_faces and int(last["traffic_light_faces_index_interval"][1]) != store.n_tl_faces:
        raise StoreError(
            location(store=store.path, array="frames", frame=store.n_frames - 1),
            "traffic_light_faces_index_interval ends at "
            f"{int(last['traffic_light_faces_index_interval'][1])}, but 'traffic_light_faces' has "
            f"{store.n_tl_faces} rows",
        )


def iter_scenes(
    store: L5KitStore, n_scenes: int | None = None
) -> Iterator[tuple[int, Scene | None, SceneError | None]]:
    """``(index, scene, None)`` for each valid scene of the first ``n_scenes``, ``(index, None, error)`` for each
    bad one, one scene in memory at a time (a caller that keeps none stays at one scene's memory)."""
    n = store.n_scenes if n_scenes is None else min(n_scenes, store.n_scenes)
    for s in range(n):
        try:
            yield s, store.read_scene(s, validate=True), None
        except SceneError as exc:
            yield s, None, exc


def validate_store(store: L5KitStore, deep: bool = True, n_scenes: int | None = None) -> None:
    """Whole-store checks: :func:`check_structure` (raises), then (``deep``) every scene's values. Raises the
    first bad scene's :class:`SceneError`; :func:`iter_scenes` lists them all."""
    check_structure(store, n_scenes)
    if deep:
        for _, _, error in iter_scenes(store, n_scenes):
            if error is not None:
                raise error
