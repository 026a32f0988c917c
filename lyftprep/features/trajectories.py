"""History, targets, per-agent attributes and LSTM states, gathered by identity (vectorised over a scene).

History uses a noise setting's identities; targets always use the dataset's (CONTRACT.md). Gathering follows
l5kit's ``get_relative_poses``: a step is available iff its frame exists in the scene and the identity is in it;
unavailable steps are exactly 0; positions are computed in float64 and stored as float32.
"""

from __future__ import annotations

import numpy as np

from lyftprep.features.geometry import angular_distance


class TrackLookup:
    """(identity, frame) → scene-relative agent row, for one scene and one set of identities.

    Identities are ranked densely first so any int64 id (a tracker's fresh ids included) fits the key.
    """

    def __init__(self, track_id: np.ndarray, agent_frame: np.ndarray, n_frames: int) -> None:
        self.n_frames = int(n_frames)
        self.ids, rank = np.unique(np.asarray(track_id, dtype=np.int64), return_inverse=True)
        key = rank.astype(np.int64) * (self.n_frames + 1) + np.asarray(agent_frame, dtype=np.int64)
        self.order = np.argsort(key, kind="stable")
        self.keys = key[self.order]

    def rows(self, track_id: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Rows for broadcastable (ids, frames); −1 where the frame is outside the scene or the id is absent."""
        tid, fr = np.broadcast_arrays(np.asarray(track_id, dtype=np.int64), np.asarray(frame, dtype=np.int64))
        pos = np.searchsorted(self.ids, tid)
        pos_c = np.minimum(pos, self.ids.size - 1)
        known = (self.ids.size > 0) & (self.ids[pos_c] == tid) & (fr >= 0) & (fr < self.n_frames)
        key = pos_c.astype(np.int64) * (self.n_frames + 1) + fr
        at = np.searchsorted(self.keys, key)
        at_c = np.minimum(at, max(self.keys.size - 1, 0))
        found = known & (self.keys.size > 0) & (self.keys[at_c] == key)
        out = np.where(found, self.order[at_c] if self.keys.size else 0, -1)
        return out.astype(np.int64)


def gather_relative(
    rows: np.ndarray,
    centroid_m: np.ndarray,
    present_xy_world: np.ndarray,
    bev_rotation: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions of ``rows`` (A, K) relative to each agent's present position, rotated into the BEV frame.

    ``present_xy_world`` (A, 2); ``bev_rotation`` (2, 2) = the sample's ``bev_from_world[:2, :2]``.
    Returns float32 (A, K, 2) (zero where unavailable) and bool (A, K) availability.
    """
    avail = rows >= 0
    xy = centroid_m[np.where(avail, rows, 0)] - present_xy_world[:, None, :]
    rel = xy @ bev_rotation.T
    rel[~avail] = 0.0
    return rel.astype(np.float32), avail


def gather_headings(rows: np.ndarray, yaw_rad: np.ndarray, ego_yaw_rad: float) -> np.ndarray:
    """BEV headings (A, K) of ``rows`` (float32, 0 where unavailable): world yaw minus the AV's present yaw."""
    avail = rows >= 0
    yaw = angular_distance(yaw_rad[np.where(avail, rows, 0)].astype(np.float64), ego_yaw_rad)
    return np.where(avail, yaw, 0.0).astype(np.float32)


def agent_states(history: np.ndarray, history_avail: np.ndarray, step_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The hybrid model's LSTM input per agent and history step (the study's s_1..s_P, s_1 = present).

    Features (F = 5): displacement to the present (dx, dy) = ``history[k]``; step-to-step change
    (ddx, ddy) = ``history[k] − history[k + 1]`` (from t−k−1 to t−k, l5kit's history-velocity convention);
    speed = ‖change‖ / step_time. A step is available iff steps k and k + 1 both are, so the oldest step
    (k = P − 1) never is. Unavailable steps are all-zero.
    """
    a, p, _ = history.shape
    change = np.zeros_like(history)
    change[:, :-1] = history[:, :-1] - history[:, 1:]
    avail = np.zeros((a, p), dtype=bool)
    avail[:, :-1] = history_avail[:, :-1] & history_avail[:, 1:]
    speed = np.linalg.norm(change, axis=-1) / step_time_s
    states = np.concatenate([history, change, speed[..., None]], axis=-1).astype(np.float32)
    states[~avail] = 0.0
    return states, avail
