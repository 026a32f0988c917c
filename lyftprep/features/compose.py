"""Compose a setting's identity-dependent tensors from the identity-free sample and the setting's indices.

Used at load time (the shards store only indices per setting) and by tests. Pure numpy; the dense
displacement channels are one gather per step, ``vectors[k][labels[k]]``.
"""

from __future__ import annotations

import numpy as np

from lyftprep.features.samples import AV_LINK

DISPLACEMENT_DTYPE = np.float32


def compose_history(xy: np.ndarray, pool_xy: np.ndarray, history_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, P, 2) past positions minus the present position (BEV), and (A, P) availability."""
    avail = history_index >= 0
    hist = pool_xy[np.maximum(history_index, 0)] - xy[:, None, :]
    hist[~avail] = 0.0
    return hist.astype(np.float32), avail


def compose_box_vectors(
    n_steps: int,
    n_slots: int,
    pool_xy: np.ndarray,
    ego_xy: np.ndarray,
    box_step: np.ndarray,
    box_slot: np.ndarray,
    box_pool: np.ndarray,
    box_link: np.ndarray,
) -> np.ndarray:
    """(P, n_slots + 1, 2) float32: per step and slot, the vector from the box's centre at t − k to the centre
    of the same identity at t (BEV metres). Slot 0 (no box), absent identities and step 0 are zero."""
    vectors = np.zeros((n_steps, n_slots + 1, 2), dtype=np.float32)
    if box_step.size == 0:
        return vectors
    step = box_step.astype(np.int64)
    is_av = box_pool == AV_LINK
    past = np.where(is_av[:, None], ego_xy[step], pool_xy[np.maximum(box_pool, 0)])
    linked = is_av | (box_link >= 0)
    present = np.where(is_av[:, None], ego_xy[0], pool_xy[np.maximum(box_link, 0)])
    vec = np.where(linked[:, None], present - past, 0.0)
    vec[step == 0] = 0.0
    vectors[step, box_slot] = vec
    return vectors


def compose_displacement(labels: np.ndarray, vectors: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Dense (2 (P − 1), H, W) displacement channels for steps 1 … P − 1: (dx, dy) of step k at 2(k − 1).

    uint8 labels go through ``cv2.LUT`` with a 256-entry float32 table (~5× faster than ``np.take`` here, the
    difference between memory-bound and not); uint16 labels (shards with > 255 slots) through ``np.take``.
    """
    p, h, w = labels.shape
    if out is None:
        out = np.empty((2 * (p - 1), h, w), dtype=DISPLACEMENT_DTYPE)
    if labels.dtype == np.uint8:
        import cv2

        lut = np.zeros((p, 256, 2), dtype=np.float32)
        n = min(vectors.shape[1], 256)
        lut[:, :n] = vectors[:, :n]
        for k in range(1, p):
            cv2.LUT(labels[k], np.ascontiguousarray(lut[k, :, 0]), dst=out[2 * (k - 1)])
            cv2.LUT(labels[k], np.ascontiguousarray(lut[k, :, 1]), dst=out[2 * (k - 1) + 1])
        return out
    for k in range(1, p):
        np.take(vectors[k, :, 0], labels[k], out=out[2 * (k - 1)])
        np.take(vectors[k, :, 1], labels[k], out=out[2 * (k - 1) + 1])
    return out


def identity_diff(setting: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(D, 2) int32 ``(1 + flat position, setting's value)`` where ``setting`` differs from ``truth`` (same
    shape), ascending: what a reader applies to the dataset identities' indices to get the setting's."""
    at = np.flatnonzero(setting.reshape(-1) != truth.reshape(-1))
    return np.column_stack([at + 1, setting.reshape(-1)[at]]).astype(np.int32).reshape(-1, 2)


def apply_identity_diff(truth: np.ndarray, diff: np.ndarray, boxes: bool = False) -> np.ndarray:
    """``truth`` (a writable C-contiguous array, edited in place and returned) with a stored diff applied: its
    entries of positive position (history indices, ``boxes=False``) or of negative position (box links,
    ``boxes=True``, position ``-(1 + box)``); the (0, 0) padding rows are skipped."""
    pos = diff[:, 0]
    keep = pos < 0 if boxes else pos > 0
    if keep.any():
        at = -pos[keep] - 1 if boxes else pos[keep] - 1
        truth.reshape(-1)[at] = diff[keep, 1]
    return truth
