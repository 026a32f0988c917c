"""Scene builders for the tracking tests: hand-placed agents, several classes, crossings, flips, gaps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.labels import LABEL_INDEX
from lyftprep.scene import Scene
from tests.factories import make_scene


def scene_from_rows(
    frame: np.ndarray,
    track_id: np.ndarray,
    xy_m: np.ndarray,
    labels: list[str] | np.ndarray | str = "CAR",
    yaw_rad: np.ndarray | None = None,
    n_frames: int | None = None,
    scene_index: int = 0,
) -> Scene:
    """A scene from per-row arrays (any order; rows are sorted by frame, stably)."""
    frame = np.asarray(frame, dtype=np.int64)
    order = np.argsort(frame, kind="stable")
    frame = frame[order]
    n = frame.shape[0]
    n_frames = int(frame.max()) + 1 if n_frames is None else n_frames
    base = make_scene(n_frames=n_frames, n_tracks=1, seed=0, scene_index=scene_index)
    if isinstance(labels, str):
        labels = [labels] * n
    probs = np.zeros((n, 17), dtype=np.float32)
    probs[np.arange(n), [LABEL_INDEX[lab] for lab in np.asarray(labels)[order]]] = 1.0
    yaw = np.zeros(n, dtype=np.float32) if yaw_rad is None else np.asarray(yaw_rad, dtype=np.float32)[order]
    return dataclasses.replace(
        base,
        agent_offsets=np.searchsorted(frame, np.arange(n_frames + 1)).astype(np.int64),
        centroid_m=np.asarray(xy_m, dtype=np.float64)[order],
        extent_m=np.tile(np.array([4.5, 1.9, 1.6], dtype=np.float32), (n, 1)),
        yaw_rad=yaw,
        velocity_mps=np.zeros((n, 2), dtype=np.float32),
        track_id=np.asarray(track_id, dtype=np.int64)[order],
        label_probabilities=probs,
        _cache={},
    )


def mixed_scene(seed: int = 0, n_frames: int = 60, n_tracks: int = 30, drop_prob: float = 0.1) -> Scene:
    """``make_scene`` with several classes per scene (by track), some rows failing the label filter, position and
    yaw jitter, random heading flips by π, and rows dropped at random (gaps and re-appearances)."""
    s = make_scene(n_frames=n_frames, n_tracks=n_tracks, seed=seed, drop_prob=drop_prob, spread_m=25.0)
    rng = np.random.default_rng(1000 + seed)
    names = ["CAR", "CAR", "PEDESTRIAN", "CYCLIST", "BUS", "TRUCK", "MOTORCYCLIST", "VAN", "UNKNOWN"]
    track_label = rng.choice(len(names), size=n_tracks + 1)
    n = s.n_agents
    probs = np.zeros((n, 17), dtype=np.float32)
    probs[np.arange(n), [LABEL_INDEX[names[k]] for k in track_label[s.track_id]]] = 1.0
    weak = rng.random(n) < 0.05  # a few rows fail the filter (UNKNOWN-heavy)
    probs[weak] = 0.0
    probs[weak, LABEL_INDEX["UNKNOWN"]] = 0.6
    probs[weak, LABEL_INDEX["CAR"]] = 0.4
    xy = s.centroid_m + rng.normal(0.0, 0.15, size=(n, 2))
    yaw = s.yaw_rad + rng.normal(0.0, 0.05, size=n) + np.where(rng.random(n) < 0.05, np.pi, 0.0)
    yaw = ((yaw + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)
    return dataclasses.replace(s, label_probabilities=probs, centroid_m=xy, yaw_rad=yaw, _cache={})


def crossing_scene(n_frames: int = 40) -> Scene:
    """Two cars crossing in an X at the same time, two cars driving side by side 2.5 m apart, a pedestrian that
    passes right next to a car, and a car with a 5-frame gap."""
    rows = []
    for f in range(n_frames):
        t = f * 0.1
        rows.append((f, 1, -20 + 10 * t, -20 + 10 * t, "CAR", np.pi / 4))
        rows.append((f, 2, -20 + 10 * t, 20 - 10 * t, "CAR", -np.pi / 4))
        rows.append((f, 3, 30 + 8 * t, 0.0, "CAR", 0.0))
        rows.append((f, 4, 30 + 8 * t, 2.5, "CAR", 0.0))
        rows.append((f, 5, 5.0, -10 + 5 * t, "PEDESTRIAN", np.pi / 2))
        if not 15 <= f < 20:
            rows.append((f, 6, -40 + 6 * t, 30.0, "CAR", 0.0))
    frame, tid, x, y, lab, yaw = zip(*rows)
    return scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], axis=1), list(lab), np.array(yaw))


@pytest.fixture(scope="session")
def mixed_scenes() -> list[Scene]:
    return [mixed_scene(seed) for seed in range(3)]


@pytest.fixture(scope="session")
def real_scene_or_none():
    """The real sample's scene where ../shared has it, else None (tests then run on synthetic scenes only)."""
    from tests.conftest import REAL_ZARR

    if not REAL_ZARR.is_dir():
        return None
    from lyftprep.io import open_store

    return open_store(REAL_ZARR).read_scene(0)
