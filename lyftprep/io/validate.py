"""Checks of an l5kit-format store: intervals, identities and values, each failure naming where it is.

Pure functions over numpy arrays; :mod:`lyftprep.io.reader` calls them on every scene it reads, and
:func:`lyftprep.io.store_validation.validate_store` runs them over a whole store (``lyftprep inspect``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lyftprep.errors import SceneError, StoreError, location

if TYPE_CHECKING:
    from lyftprep.scene import Scene


def check_intervals(
    intervals: np.ndarray,
    n_target: int,
    store: str,
    array: str,
    field: str,
    scene: int | None = None,
    first_row: int = 0,
    expect_start: int | None = None,
) -> None:
    """Half-open ``[start, end)`` intervals must be ordered, contiguous and inside ``[0, n_target]``.

    ``first_row`` is the global index of ``intervals[0]`` (a frame or scene number), used in messages.
    """
    iv = np.asarray(intervals, dtype=np.int64).reshape(-1, 2)
    if iv.shape[0] == 0:
        return
    label = "frame" if array == "frames" else "scene"

    def fail(i: int, problem: str) -> None:
        kw = {"frame": first_row + i} if label == "frame" else {"scene": first_row + i}
        if label == "frame" and scene is not None:
            kw["scene"] = scene
        raise StoreError(location(store=store, array=array, **kw), f"{field} {problem}")

    bad = np.flatnonzero(iv[:, 1] < iv[:, 0])
    if bad.size:
        i = int(bad[0])
        fail(i, f"[{iv[i, 0]}, {iv[i, 1]}) ends before it starts")
    bad = np.flatnonzero((iv[:, 0] < 0) | (iv[:, 1] > n_target))
    if bad.size:
        i = int(bad[0])
        fail(i, f"[{iv[i, 0]}, {iv[i, 1]}) is outside the target array (length {n_target})")
    gaps = np.flatnonzero(iv[1:, 0] != iv[:-1, 1])
    if gaps.size:
        i = int(gaps[0]) + 1
        fail(
            i,
            f"[{iv[i, 0]}, {iv[i, 1]}) does not start where the previous one ends ({iv[i - 1, 1]}): not contiguous",
        )
    if expect_start is not None and iv[0, 0] != expect_start:
        fail(0, f"starts at {iv[0, 0]}, expected {expect_start} (not contiguous with the previous one)")


def check_scene(scene: Scene, store: str) -> None:
    """Values of one scene: time moving forward; finite poses, centroids and yaws; positive extents; at most one
    row per track id per frame. A failure is a :class:`SceneError` (the scene alone is at fault: a build can
    leave it out)."""
    s = scene.scene_index
    if scene.n_frames == 0:
        raise SceneError(store, s, "empty scene (no frames)")
    global_frame = scene.frame0 + np.arange(scene.n_frames)

    def frame_of_row(row: int) -> int:
        return int(global_frame[scene.agent_frame[row]])

    def agent_error(row: int, problem: str) -> SceneError:
        return SceneError(store, s, problem, "agents", frame_of_row(row), scene.agent_row0 + row)

    pose_ok = np.isfinite(scene.ego_translation_m).all(axis=1) & np.isfinite(scene.ego_rotation).all(axis=(1, 2))
    if not pose_ok.all():
        f = int(np.flatnonzero(~pose_ok)[0])
        raise SceneError(store, s, "non-finite ego pose", "frames", int(global_frame[f]))
    _check_time_moves_forward(scene, store, global_frame)
    for name, values in (("centroid", scene.centroid_m), ("yaw", scene.yaw_rad), ("extent", scene.extent_m)):
        v = values.reshape(values.shape[0], -1)
        ok = np.isfinite(v).all(axis=1)
        if not ok.all():
            row = int(np.flatnonzero(~ok)[0])
            raise agent_error(row, f"non-finite {name} {values[row].tolist()}")
    ok = (scene.extent_m > 0).all(axis=1)
    if not ok.all():  # all three dimensions: every row of the real Lyft sample has them > 0 (smallest height 4.7 mm)
        row = int(np.flatnonzero(~ok)[0])
        raise agent_error(
            row, f"extent {scene.extent_m[row].tolist()} is not positive (length, width and height must be > 0 m)"
        )
    probs_ok = np.isfinite(scene.label_probabilities).all(axis=1)
    if not probs_ok.all():
        raise agent_error(int(np.flatnonzero(~probs_ok)[0]), "non-finite label_probabilities")
    if scene.n_agents:
        key = scene.agent_frame * (int(scene.track_id.max()) + 1) + scene.track_id
        order = np.argsort(key, kind="stable")
        dup = np.flatnonzero(key[order][1:] == key[order][:-1])
        if dup.size:
            row = int(order[dup[0] + 1])
            raise agent_error(row, f"track_id {int(scene.track_id[row])} appears more than once in the frame")


def _check_time_moves_forward(scene: Scene, store: str, global_frame: np.ndarray) -> None:
    """Each frame's timestamp is greater than the previous frame's (histories and speeds divide by it)."""
    ts = np.asarray(scene.timestamp_ns, dtype=np.int64)
    bad = np.flatnonzero(np.diff(ts) <= 0)
    if bad.size:
        f = int(bad[0]) + 1
        raise SceneError(
            store,
            scene.scene_index,
            f"timestamp {ts[f]} ns is not after the previous frame's ({ts[f - 1]} ns): time must move forward",
            "frames",
            int(global_frame[f]),
        )
