"""l5kit's agents-to-predict mask (``mask.npz``: one bool per agent row of a store, under ``arr_0``) and the sample
frames it selects.

The Lyft test set ships ``scenes/mask.npz`` beside ``scenes/test.zarr``; a chopped set (:mod:`.chop`) has its own.
A source with ``mask:`` (pipeline/config.py) has, per scene, the frames holding masked agents as its samples
(frame N − 1 of a chopped scene), whether or not they have a future — which the default rule
(:func:`lyftprep.features.selection.sample_frames`) never makes samples.
"""

from __future__ import annotations

import os

import numpy as np

from lyftprep.errors import BadInputError


def read_mask(path: str | os.PathLike[str], n_agents: int | None = None, store: str | None = None) -> np.ndarray:
    """The (N,) bool mask in ``path``; with ``n_agents``, it must have one value per agent row of ``store``."""
    where = f"mask file '{os.fspath(path)}'"
    try:
        with np.load(path, allow_pickle=False) as z:
            if "arr_0" not in z.files:
                raise BadInputError(where, f"has no 'arr_0' (l5kit's np.savez layout); arrays: {z.files}")
            mask = z["arr_0"]
    except (OSError, ValueError) as exc:
        raise BadInputError(where, f"cannot be read as an .npz ({exc})") from None
    if mask.ndim != 1 or mask.dtype != np.bool_:
        raise BadInputError(where, f"'arr_0' must be a 1-d bool array, is {mask.dtype} {mask.shape}")
    if n_agents is not None and mask.shape[0] != n_agents:
        raise BadInputError(
            where, f"has {mask.shape[0]} values, store '{store}' has {n_agents} agent rows (one per row expected)"
        )
    return mask


def masked_frames(mask: np.ndarray, agent_interval: np.ndarray, scene_frames: np.ndarray) -> list[np.ndarray]:
    """Per scene, the scene-relative frames that hold masked agents (sorted, unique; empty where none do).

    ``agent_interval`` (F, 2): the store's whole ``frames.agent_index_interval``; ``scene_frames`` (n, 2): each
    scene's ``frame_index_interval``. Vectorised over the store: a row's frame is where it falls in the intervals.
    """
    rows = np.flatnonzero(mask)
    if rows.size == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(len(scene_frames))]
    frame = np.searchsorted(agent_interval[:, 1], rows, side="right")  # absolute frame of each masked row
    scene = np.searchsorted(scene_frames[:, 1], frame, side="right")
    pairs = np.unique(np.stack([scene, frame - scene_frames[np.minimum(scene, len(scene_frames) - 1), 0]]), axis=1)
    cuts = np.searchsorted(pairs[0], np.arange(len(scene_frames) + 1))
    return [pairs[1, cuts[k] : cuts[k + 1]].astype(np.int64) for k in range(len(scene_frames))]


def masked_agents(store, mask: np.ndarray) -> dict[str, np.ndarray]:
    """Per masked agent row of ``store`` (in row order, as gt.csv lists them): ``row``, ``scene``, ``frame``
    (scene-relative), ``timestamp`` and ``track_id``. Reads ``frames`` once and ``agents`` chunk by chunk."""
    rows = np.flatnonzero(mask)
    frames = np.concatenate([b for _, b in store.iter_frames()]) if store.n_frames else None
    if frames is None or rows.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return {"row": empty, "scene": empty, "frame": empty, "timestamp": empty, "track_id": empty}
    frame = np.searchsorted(frames["agent_index_interval"][:, 1], rows, side="right")
    scene_frames = np.asarray(store.scenes["frame_index_interval"], dtype=np.int64).reshape(-1, 2)
    scene = np.searchsorted(scene_frames[:, 1], frame, side="right")
    track = np.zeros(rows.size, dtype=np.int64)
    chunk = store.chunk_rows("agents")
    for c in np.unique(rows // chunk):
        sel = (rows // chunk) == c
        block = store.read_agents(int(c) * chunk, min((int(c) + 1) * chunk, store.n_agents))
        track[sel] = block["track_id"][rows[sel] - int(c) * chunk].astype(np.int64)
    return {
        "row": rows.astype(np.int64),
        "scene": scene.astype(np.int64),
        "frame": (frame - scene_frames[scene, 0]).astype(np.int64),
        "timestamp": frames["timestamp"][frame].astype(np.int64),
        "track_id": track,
    }
