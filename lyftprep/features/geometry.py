"""Frames and transforms, batched (CONTRACT.md "Frames and units"; L5KIT-CONVENTIONS.md §7).

Points are row vectors: ``transform_points(p, M) = p @ M[:2, :2].T + M[:2, 2]``. All in float64.
"""

from __future__ import annotations

import numpy as np


def pose_matrices(xy_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(..., 3, 3) ``world_from_local`` for poses (..., 2) and yaws (...): [[c, -s, x], [s, c, y], [0, 0, 1]]."""
    xy = np.asarray(xy_m, dtype=np.float64)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros((*yaw.shape, 3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, xy[..., 0]
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, xy[..., 1]
    m[..., 2, 2] = 1.0
    return m


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid 2-D transforms (..., 3, 3), exact: [[R^T, -R^T t], [0, 1]]."""
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :2, :2], -1, -2)
    out[..., :2, :2] = rt
    out[..., :2, 2] = -np.einsum("...ij,...j->...i", rt, m[..., :2, 2])
    out[..., 2, 2] = 1.0
    return out


def transform_points(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Apply a (3, 3) transform to (..., 2) points."""
    return points @ m[:2, :2].T + m[:2, 2]


def angular_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """l5kit's ``angular_distance``: ``((a - b + π) mod 2π) − π``, in [−π, π)."""
    return np.mod(a - b + np.pi, 2 * np.pi) - np.pi


def box_corners_local(extent_lw_m: np.ndarray) -> np.ndarray:
    """(N, 4, 2) local box corners in l5kit's order (−l/2,−w/2), (−l/2,+w/2), (+l/2,+w/2), (+l/2,−w/2)."""
    half = np.asarray(extent_lw_m, dtype=np.float64)[:, :2] / 2.0
    signs = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    return half[:, None, :] * signs[None, :, :]


def box_corners_world(centroid_m: np.ndarray, yaw_rad: np.ndarray, extent_lw_m: np.ndarray) -> np.ndarray:
    """(N, 4, 2) world corners of boxes: rotate the local corners by the yaw (CCW), shift by the centroid."""
    local = box_corners_local(extent_lw_m)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y], axis=-1) + np.asarray(centroid_m, dtype=np.float64)[:, None, :]
