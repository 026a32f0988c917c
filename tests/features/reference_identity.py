"""The per-sample identity pass as first written (one sample at a time): the reference the vectorised
``lyftprep.features.samples.identity_block`` must equal exactly."""

from __future__ import annotations

import numpy as np

from lyftprep.features.samples import AV_LINK, NO_LINK, IdentitySample, SampleStructure
from lyftprep.features.trajectories import TrackLookup


def _pool_index(scene, pool_offsets: np.ndarray, t: int, k: np.ndarray, row: np.ndarray) -> np.ndarray:
    f = t - k
    local = row - scene.agent_offsets[np.clip(f, 0, scene.n_frames - 1)]
    return np.where(row >= 0, pool_offsets[k] + local, NO_LINK).astype(np.int64)


def reference_identity(scene, track_id: np.ndarray, p: int, structures: list[SampleStructure]) -> list[IdentitySample]:
    track_id = np.asarray(track_id, dtype=np.int64)
    lookup = TrackLookup(track_id, scene.agent_frame, scene.n_frames)
    ks = np.arange(p)
    out = []
    for st in structures:
        t, rows, pool_offsets, boxes = st.frame, st.rows, st.pool_offsets, st.boxes
        hist_rows = lookup.rows(track_id[rows][:, None], t - ks[None, :])
        history_index = _pool_index(scene, pool_offsets, t, np.broadcast_to(ks, hist_rows.shape), hist_rows)
        is_av = boxes.row < 0
        present = lookup.rows(np.where(is_av, -1, track_id[np.maximum(boxes.row, 0)]), np.full(boxes.row.shape, t))
        present = np.where(is_av, -1, present)
        link = _pool_index(scene, pool_offsets, t, np.zeros_like(boxes.step), present)
        link = np.where(is_av, AV_LINK, link)
        out.append(IdentitySample(history_index=history_index.astype(np.int32), box_link=link.astype(np.int32)))
    return out
