"""Small hand-made scenes for unit tests (the full generator lives in ``lyftprep.synth``)."""

from __future__ import annotations

import numpy as np

from lyftprep.labels import LABEL_INDEX
from lyftprep.scene import Scene


def yaw_rotation(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros((len(yaw), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


def make_scene(
    n_frames: int = 40,
    n_tracks: int = 6,
    seed: int = 0,
    scene_index: int = 0,
    drop_prob: float = 0.0,
    label: str = "CAR",
    spread_m: float = 30.0,
) -> Scene:
    """Agents moving on straight lines around an AV driving along +x at 5 m/s.

    Track ``k`` has id ``k + 1``; with ``drop_prob`` rows are dropped at random (agents disappearing).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) * 0.1
    ego_yaw = np.full(n_frames, 0.1)
    ego_xy = np.stack([5.0 * t * np.cos(0.1), 5.0 * t * np.sin(0.1)], axis=1) + np.array([100.0, -50.0])
    start = rng.uniform(-spread_m, spread_m, size=(n_tracks, 2)) + ego_xy[0]
    vel = rng.uniform(-8, 8, size=(n_tracks, 2))
    rows = []
    for f in range(n_frames):
        for k in range(n_tracks):
            if drop_prob and rng.random() < drop_prob:
                continue
            rows.append((f, k))
    rows_a = np.array(rows, dtype=np.int64).reshape(-1, 2)
    frame, track = rows_a[:, 0], rows_a[:, 1]
    centroid = start[track] + vel[track] * t[frame, None]
    yaw = np.arctan2(vel[track, 1], vel[track, 0]).astype(np.float32)
    extent = np.tile(np.array([4.5, 1.9, 1.6], dtype=np.float32), (len(rows_a), 1))
    probs = np.zeros((len(rows_a), 17), dtype=np.float32)
    probs[:, LABEL_INDEX[label]] = 1.0
    offsets = np.searchsorted(frame, np.arange(n_frames + 1)).astype(np.int64)
    ts = (1_600_000_000_000_000_000 + np.arange(n_frames) * 100_000_000).astype(np.int64)
    trans = np.concatenate([ego_xy, np.zeros((n_frames, 1))], axis=1)
    return Scene(
        scene_index=scene_index,
        host="host-test",
        timestamp_ns=ts,
        ego_translation_m=trans,
        ego_rotation=yaw_rotation(ego_yaw),
        agent_offsets=offsets,
        centroid_m=centroid,
        extent_m=extent,
        yaw_rad=yaw,
        velocity_mps=vel[track].astype(np.float32),
        track_id=(track + 1).astype(np.int64),
        label_probabilities=probs,
        tl_offsets=np.zeros(n_frames + 1, dtype=np.int64),
        tl_face_id=np.zeros(0, dtype="<U16"),
        tl_light_id=np.zeros(0, dtype="<U16"),
        tl_face_status=np.zeros((0, 3), dtype=np.float32),
    )
