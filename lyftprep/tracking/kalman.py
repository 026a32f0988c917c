"""The real tracker: a bird's-eye-view StanfordIPRL-TRI tracker (Chiu et al. 2020), vectorised over tracks.

Per tracker class, a constant-velocity Kalman filter per track with state ``[x, y, yaw, l, w, h, vx, vy, yaw_rate]``
(velocities per frame) and measurement ``[x, y, yaw, l, w, h]``; Mahalanobis distance with a heading-flip-tolerant yaw
difference (over all six measured values, as the published 7-D distance with z = 0, or without h where a preset says
so), gate 11, greedy matching; births from unmatched detections; deletion after ``max_age`` frames without a match; a
track is confirmed (the published "reported" rule) when ``hits >= min_hits`` or in its class's first ``min_hits``
frames. See TRACKING.md §1-§2 and ``presets.py``.

The tracker reads only a row's centroid, extent (length, width, height), yaw and label probabilities — never
``track_id`` — and not the stored velocity (the published tracker starts every track at zero velocity and learns
it from positions). Within a class the tracks live as arrays ``X (T, 9)`` and ``P (T, 9, 9)``: predict, the
innovation covariances and their inverses, the detection × track distances (for the pairs an exact, cheap
position bound lets through the gate) and the update are each one batched numpy call; only the greedy acceptance
over the gated, sorted pairs is a short Python loop.

Output per agent row: the ID of the track the row was matched to (or started), and whether that track was
confirmed in that frame. Rows that are not tracked detections (label filter fails, or a not-tracked class) get a
fresh ID each, after all tracker IDs, and are never confirmed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyftprep.scene import Scene
from lyftprep.tracking.classes import TRACKER_CLASSES, tracker_class
from lyftprep.tracking.presets import DEFAULT_PRESET, MEAS_DIM, PRESETS, STATE_DIM, TrackerPreset

PI = np.pi
TWO_PI = 2.0 * np.pi

# Constant velocity, dt = 1 frame: x += vx, y += vy, yaw += yaw_rate.
F = np.eye(STATE_DIM)
F[0, 6] = F[1, 7] = F[2, 8] = 1.0
H = np.eye(MEAS_DIM, STATE_DIM)
I_STATE = np.eye(STATE_DIM)


def wrap_pi(angle: np.ndarray) -> np.ndarray:
    """The published one-step wrap into [-π, π) (correct for inputs within (-3π, 3π))."""
    angle = np.where(angle >= PI, angle - TWO_PI, angle)
    return np.where(angle < -PI, angle + TWO_PI, angle)


def _angle_in_range(angle: np.ndarray) -> np.ndarray:
    angle = np.where(angle > PI, angle - TWO_PI, angle)
    return np.where(angle < -PI, angle + TWO_PI, angle)


def yaw_difference(det_yaw: np.ndarray, trk_yaw: np.ndarray) -> np.ndarray:
    """det - trk brought into [-π/2, π/2]: a heading flipped by π counts as no difference (association only)."""
    d = _angle_in_range(det_yaw - trk_yaw)
    d = np.where(d > PI / 2, d - PI, d)
    d = np.where(d < -PI / 2, d + PI, d)
    return _angle_in_range(d)


def align_yaw(trk_yaw: np.ndarray, det_yaw: np.ndarray) -> np.ndarray:
    """The track's yaw before an update: flipped by π when 90°-270° off the detection, then within π of it."""
    trk_yaw = wrap_pi(trk_yaw)
    diff = np.abs(det_yaw - trk_yaw)
    flip = (diff > PI / 2) & (diff < 1.5 * PI)
    trk_yaw = np.where(flip, trk_yaw + PI, trk_yaw)
    trk_yaw = np.where(flip & (trk_yaw > PI), trk_yaw - TWO_PI, trk_yaw)
    trk_yaw = np.where(flip & (trk_yaw < -PI), trk_yaw + TWO_PI, trk_yaw)
    far = np.abs(det_yaw - trk_yaw) >= 1.5 * PI
    return np.where(far, np.where(det_yaw > 0, trk_yaw + TWO_PI, trk_yaw - TWO_PI), trk_yaw)


def measurements(scene: Scene) -> np.ndarray:
    """(N, 6) float64 ``[x_m, y_m, yaw_rad, length_m, width_m, height_m]`` per agent row (world frame, yaw in
    [-π, π))."""
    z = np.empty((scene.n_agents, MEAS_DIM), dtype=np.float64)
    z[:, 0:2] = scene.centroid_m
    z[:, 2] = wrap_pi(np.asarray(scene.yaw_rad, dtype=np.float64))
    z[:, 3:6] = scene.extent_m[:, 0:3]
    return z


def gated_distances(z: np.ndarray, x: np.ndarray, s: np.ndarray, s_inv: np.ndarray, gate: float):
    """Mahalanobis distances of the (detection, track) pairs that can pass the gate, in row-major pair order.

    ``z`` (D, M) detections, ``x`` (T, 9) predicted states, ``s``/``s_inv`` (T, M, M) innovation covariances and
    their inverses, over the first M measurement components (M = 6, or 5 for a distance without h).
    A pair is skipped only when its position-only distance already exceeds the gate: for a positive-definite S the full
    distance is at least ``dxy^T (S_xy)^-1 dxy`` (minimising the quadratic form over the other components leaves the xy
    block's own inverse), so skipped pairs would be rejected anyway; a 1e-9 relative margin keeps rounding from skipping
    a pair the full distance would accept. Exact, and it keeps the cost near O(D·T) cheap operations instead of an M×M
    quadratic form per pair.
    """
    a, b, c = s[:, 0, 0], s[:, 0, 1], s[:, 1, 1]
    det = a * c - b * b
    dx = z[:, None, 0] - x[None, :, 0]
    dy = z[:, None, 1] - x[None, :, 1]
    dxy2 = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
    di, ti = np.nonzero(dxy2 <= gate * gate * (1.0 + 1e-9))  # NaN never passes
    diff = z[di] - x[ti, : z.shape[1]]
    diff[:, 2] = yaw_difference(z[di, 2], x[ti, 2])
    dist = np.sqrt(np.einsum("ki,kij,kj->k", diff, s_inv[ti], diff))
    return di, ti, dist


def greedy_match(
    di: np.ndarray, ti: np.ndarray, dist: np.ndarray, gate: float, n_det: int, n_trk: int
) -> tuple[np.ndarray, np.ndarray]:
    """(detection, track) index pairs: pairs sorted by distance (stable over row-major pair order), each accepted
    when both sides are still free.

    Pairs over the gate are dropped first: a pair the published code accepts and then rejects for the gate would
    only have blocked pairs at least as far, which the gate rejects too, so the result is the same.
    """
    keep = np.flatnonzero(dist <= gate)  # NaN never passes
    if keep.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    keep = keep[np.argsort(dist[keep], kind="stable")]
    det_free = [True] * n_det
    trk_free = [True] * n_trk
    md, mt = [], []
    left = min(n_det, n_trk)
    for d, t in zip(di[keep].tolist(), ti[keep].tolist()):
        if det_free[d] and trk_free[t]:
            det_free[d] = trk_free[t] = False
            md.append(d)
            mt.append(t)
            left -= 1
            if left == 0:
                break
    return np.asarray(md, dtype=np.int64), np.asarray(mt, dtype=np.int64)


@dataclass
class _ClassState:
    """The live tracks of one class, in creation order (the order the published tracker keeps its list in)."""

    p0: np.ndarray
    q: np.ndarray
    r: np.ndarray
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM, STATE_DIM)))
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    since_update: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    frame_count: int = 0

    def keep(self, mask: np.ndarray) -> None:
        self.x, self.p, self.ids = self.x[mask], self.p[mask], self.ids[mask]
        self.hits, self.since_update = self.hits[mask], self.since_update[mask]

    def predict(self) -> int:
        """Advance every track one frame; drop tracks whose prediction is NaN. Returns how many were dropped."""
        if self.x.shape[0] == 0:
            return 0
        self.x = self.x @ F.T
        self.x[:, 2] = wrap_pi(self.x[:, 2])
        self.p = F @ self.p @ F.T + self.q
        self.since_update += 1
        bad = np.isnan(self.x).any(axis=1)
        if bad.any():
            self.keep(~bad)
        return int(bad.sum())


@dataclass(frozen=True)
class TrackerResult:
    track_id: np.ndarray  # (N,) int64 per agent row
    confirmed: np.ndarray  # (N,) bool
    stats: dict
    state: np.ndarray | None = None  # (N, 9) the row's track state after its frame's update (NaN: untracked)


def track_scene(
    scene: Scene,
    preset: TrackerPreset | str = DEFAULT_PRESET,
    label_threshold: float = 0.5,
    with_state: bool = False,
) -> TrackerResult:
    """Run the tracker over one scene's frames; IDs start at 1 in every scene.

    ``with_state`` also returns each row's filtered track state (for tests and diagnostics).
    """
    if isinstance(preset, str):
        preset = PRESETS[preset]
    n_rows = scene.n_agents
    cls = tracker_class(scene.label_probabilities, label_threshold)
    z_all = measurements(scene)
    out_id = np.zeros(n_rows, dtype=np.int64)
    confirmed = np.zeros(n_rows, dtype=bool)
    row_state = np.full((n_rows, STATE_DIM), np.nan) if with_state else None
    states = [
        _ClassState(p0=np.diag(m.p0), q=np.diag(m.q), r=np.diag(m.r))
        for m in (preset.classes[name] for name in TRACKER_CLASSES)
    ]
    next_id = 1
    dropped_nan = 0
    offsets = scene.agent_offsets
    min_hits, max_age, gate = preset.min_hits_frames, preset.max_age_frames, preset.gate
    n_dist = preset.distance_dim

    for f in range(scene.n_frames):
        lo, hi = int(offsets[f]), int(offsets[f + 1])
        frame_cls = cls[lo:hi]
        for c, st in enumerate(states):
            rows = np.flatnonzero(frame_cls == c) + lo
            n_det = rows.shape[0]
            if n_det == 0 and not preset.advance_all_classes:
                continue  # the published quirk: this class's tracker does not run in this frame
            st.frame_count += 1
            dropped_nan += st.predict()
            n_trk = st.x.shape[0]
            if n_det == 0:
                if n_trk:
                    st.keep(st.since_update < max_age)
                continue
            z = z_all[rows]
            det_track = np.empty(n_det, dtype=np.int64)  # index into the (post-birth) track arrays
            if n_trk:
                s = st.p[:, :MEAS_DIM, :MEAS_DIM] + st.r
                s_inv = np.linalg.inv(s)
                if n_dist == MEAS_DIM:
                    di, ti, dist = gated_distances(z, st.x, s, s_inv, gate)
                else:  # h is uncoupled from the other components, so its own block is S without h
                    s_d = s[:, :n_dist, :n_dist]
                    di, ti, dist = gated_distances(z[:, :n_dist], st.x, s_d, np.linalg.inv(s_d), gate)
                md, mt = greedy_match(di, ti, dist, gate, n_det, n_trk)
            else:
                md = mt = np.zeros(0, dtype=np.int64)
            if md.shape[0]:
                x, p, zm = st.x[mt], st.p[mt], z[md]
                x[:, 2] = align_yaw(x[:, 2], zm[:, 2])
                pht = p[:, :, :MEAS_DIM]
                k_gain = pht @ s_inv[mt]
                x = x + np.einsum("tij,tj->ti", k_gain, zm - x[:, :MEAS_DIM])
                i_kh = I_STATE - k_gain @ H
                p = i_kh @ p @ np.swapaxes(i_kh, 1, 2) + k_gain @ st.r @ np.swapaxes(k_gain, 1, 2)
                x[:, 2] = wrap_pi(x[:, 2])
                st.x[mt], st.p[mt] = x, p
                st.hits[mt] += 1
                st.since_update[mt] = 0
                det_track[md] = mt
            unmatched = np.ones(n_det, dtype=bool)
            unmatched[md] = False
            births = np.flatnonzero(unmatched)
            n_new = births.shape[0]
            if n_new:
                x_new = np.zeros((n_new, STATE_DIM))
                x_new[:, :MEAS_DIM] = z[births]
                st.x = np.concatenate([st.x, x_new])
                st.p = np.concatenate([st.p, np.broadcast_to(st.p0, (n_new, STATE_DIM, STATE_DIM))])
                st.ids = np.concatenate([st.ids, np.arange(next_id, next_id + n_new, dtype=np.int64)])
                st.hits = np.concatenate([st.hits, np.ones(n_new, dtype=np.int64)])
                st.since_update = np.concatenate([st.since_update, np.zeros(n_new, dtype=np.int64)])
                det_track[births] = np.arange(n_trk, n_trk + n_new)
                next_id += n_new
            out_id[rows] = st.ids[det_track]
            if row_state is not None:
                row_state[rows] = st.x[det_track]
            # Every track holding a detection now has since_update == 0 < max_age: the reported rule reduces to
            # the hits test (or the class's first min_hits frames).
            confirmed[rows] = (st.hits[det_track] >= min_hits) | (st.frame_count <= min_hits)
            st.keep(st.since_update < max_age)

    n_tracker_ids = next_id - 1
    untracked = np.flatnonzero(cls < 0)
    out_id[untracked] = np.arange(next_id, next_id + untracked.shape[0], dtype=np.int64)
    stats = {
        "detections": int(n_rows - untracked.shape[0]),
        "untracked_rows": int(untracked.shape[0]),
        "tracker_ids": int(n_tracker_ids),
        "confirmed_rows": int(confirmed.sum()),
        "dropped_nan": dropped_nan,
    }
    return TrackerResult(track_id=out_id, confirmed=confirmed, stats=stats, state=row_state)
