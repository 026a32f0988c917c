"""A slow, per-track reference of the tracker (filterpy ``KalmanFilter`` per track, plain Python loops).

Written from TRACKING.md §1-§2 independently of ``lyftprep.tracking.kalman`` (scalar angle rules, one filter
object per track, a full pairwise distance loop, the published "sort all pairs, accept, then reject over the
gate" matching), so that equal outputs mean the vectorised tracker implements the same algorithm.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from lyftprep.scene import Scene
from lyftprep.tracking.classes import TRACKER_CLASSES, tracker_class
from lyftprep.tracking.presets import TrackerPreset


def _wrap(a: float) -> float:
    if a >= math.pi:
        a -= 2 * math.pi
    if a < -math.pi:
        a += 2 * math.pi
    return a


def _in_range(a: float) -> float:
    if a > math.pi:
        a -= 2 * math.pi
    if a < -math.pi:
        a += 2 * math.pi
    return a


def _yaw_diff(det: float, trk: float) -> float:
    d = _in_range(det - trk)
    if d > math.pi / 2:
        d -= math.pi
    if d < -math.pi / 2:
        d += math.pi
    return _in_range(d)


class RefTrack:
    def __init__(self, z: np.ndarray, model, track_id: int, distance_dim: int) -> None:
        kf = KalmanFilter(dim_x=9, dim_z=6)
        kf.F = np.eye(9)
        kf.F[0, 6] = kf.F[1, 7] = kf.F[2, 8] = 1.0
        kf.H = np.eye(6, 9)
        kf.P = np.diag(model.p0).astype(float)
        kf.Q = np.diag(model.q).astype(float)
        kf.R = np.diag(model.r).astype(float)
        kf.x[:6, 0] = z
        self.kf = kf
        self.distance_dim = distance_dim  # 6: [x y yaw l w h] as published; 5: without h
        self.id = track_id
        self.hits = 1
        self.since_update = 0

    def predict(self) -> None:
        self.kf.predict()
        self.kf.x[2, 0] = _wrap(float(self.kf.x[2, 0]))
        self.since_update += 1

    def update(self, z: np.ndarray) -> None:
        self.since_update = 0
        self.hits += 1
        x = self.kf.x
        x[2, 0] = _wrap(float(x[2, 0]))
        theta = float(z[2])
        if math.pi / 2 < abs(theta - x[2, 0]) < 1.5 * math.pi:
            x[2, 0] += math.pi
            if x[2, 0] > math.pi:
                x[2, 0] -= 2 * math.pi
            if x[2, 0] < -math.pi:
                x[2, 0] += 2 * math.pi
        if abs(theta - x[2, 0]) >= 1.5 * math.pi:
            x[2, 0] += 2 * math.pi if theta > 0 else -2 * math.pi
        self.kf.update(np.asarray(z, dtype=float).reshape(6, 1))
        self.kf.x[2, 0] = _wrap(float(self.kf.x[2, 0]))

    def distance(self, z: np.ndarray) -> float:
        kf = self.kf
        s = kf.H @ kf.P @ kf.H.T + kf.R
        diff = (np.asarray(z, dtype=float) - (kf.H @ kf.x)[:, 0]).copy()
        diff[2] = _yaw_diff(float(z[2]), float(kf.x[2, 0]))
        m = self.distance_dim
        return math.sqrt(float(diff[:m] @ np.linalg.inv(s[:m, :m]) @ diff[:m]))


def reference_track(scene: Scene, preset: TrackerPreset, label_threshold: float = 0.5):
    """(track_id (N,), confirmed (N,), state (N, 9)) per agent row, like ``track_scene(..., with_state=True)``."""
    cls = tracker_class(scene.label_probabilities, label_threshold)
    n = scene.n_agents
    out = np.zeros(n, dtype=np.int64)
    conf = np.zeros(n, dtype=bool)
    state = np.full((n, 9), np.nan)
    tracks: dict[str, list[RefTrack]] = {c: [] for c in TRACKER_CLASSES}
    frame_count = dict.fromkeys(TRACKER_CLASSES, 0)
    next_id = 1
    for f in range(scene.n_frames):
        rows_f = range(int(scene.agent_offsets[f]), int(scene.agent_offsets[f + 1]))
        for ci, c in enumerate(TRACKER_CLASSES):
            rows = [r for r in rows_f if cls[r] == ci]
            if not rows and not preset.advance_all_classes:
                continue
            frame_count[c] += 1
            trks = tracks[c]
            for t in trks:
                t.predict()
            trks = [t for t in trks if not np.isnan(t.kf.x).any()]
            zs = []
            for r in rows:
                yaw = float(scene.yaw_rad[r])
                zs.append(
                    np.array(
                        [
                            scene.centroid_m[r, 0],
                            scene.centroid_m[r, 1],
                            _wrap(yaw),
                            float(scene.extent_m[r, 0]),
                            float(scene.extent_m[r, 1]),
                            float(scene.extent_m[r, 2]),
                        ]
                    )
                )
            pairs = []
            for d, z in enumerate(zs):
                for t, trk in enumerate(trks):
                    pairs.append((trk.distance(z), d, t))
            pairs.sort(key=lambda p: (math.isnan(p[0]), p[0]))  # stable: ties keep (detection, track) order; NaN last
            det_of_trk: dict[int, int] = {}
            accepted: dict[int, tuple[int, float]] = {}
            for dist, d, t in pairs:
                if d not in accepted and t not in det_of_trk:
                    accepted[d] = (t, dist)
                    det_of_trk[t] = d
            matched = {d: t for d, (t, dist) in accepted.items() if dist <= preset.gate}  # then reject over the gate
            for d, t in matched.items():
                trks[t].update(zs[d])
            for d, r in enumerate(rows):
                if d in matched:
                    trk = trks[matched[d]]
                else:
                    trk = RefTrack(zs[d], preset.classes[c], next_id, 6 if preset.height_in_distance else 5)
                    next_id += 1
                    trks.append(trk)
                out[r] = trk.id
                state[r] = trk.kf.x[:, 0]
                conf[r] = trk.since_update < preset.max_age_frames and (
                    trk.hits >= preset.min_hits_frames or frame_count[c] <= preset.min_hits_frames
                )
            tracks[c] = [t for t in trks if t.since_update < preset.max_age_frames]
    for r in range(n):
        if cls[r] < 0:
            out[r] = next_id
            next_id += 1
    return out, conf, state
