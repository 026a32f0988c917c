"""Write l5kit-format zarr v2 stores (same dtypes, chunks and Blosc lz4 as l5kit) with zarr 3.

zarr 3 cannot create sub-array structured dtypes, so each array is written as ``|V<itemsize>`` and its
``.zarray`` is patched afterwards to the real structured descr and l5kit's base64 zero fill value; l5kit,
zarr 2 and :mod:`lyftprep.io.reader` all read the result. Stores are written to a temporary sibling folder and
renamed into place, so a crash never leaves a half-written store under the final name.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field

import numcodecs
import numpy as np
import zarr
from zarr.storage import LocalStore

from lyftprep.io.format import (
    AGENT_DTYPE,
    ARRAY_CHUNKS,
    ARRAY_DTYPES,
    COMPRESSOR_CONFIG,
    FRAME_DTYPE,
    ROOT_ATTRS,
    SCENE_DTYPE,
    TL_FACE_DTYPE,
    zarr_descr,
)
from lyftprep.scene import Scene


@dataclass
class StoreArrays:
    """The four structured arrays of a store (absolute intervals) and its root attrs."""

    scenes: np.ndarray
    frames: np.ndarray
    agents: np.ndarray
    traffic_light_faces: np.ndarray
    attrs: dict = field(default_factory=lambda: dict(ROOT_ATTRS))

    def as_dict(self) -> dict[str, np.ndarray]:
        return {
            "scenes": self.scenes,
            "frames": self.frames,
            "agents": self.agents,
            "traffic_light_faces": self.traffic_light_faces,
        }


def scenes_to_arrays(scenes: Sequence[Scene]) -> StoreArrays:
    """Concatenate scenes into store arrays, rebasing every interval to absolute rows."""
    n_frames = sum(s.n_frames for s in scenes)
    n_agents = sum(s.n_agents for s in scenes)
    n_faces = sum(int(s.tl_offsets[-1]) for s in scenes)
    sc = np.zeros(len(scenes), dtype=SCENE_DTYPE)
    fr = np.zeros(n_frames, dtype=FRAME_DTYPE)
    ag = np.zeros(n_agents, dtype=AGENT_DTYPE)
    tl = np.zeros(n_faces, dtype=TL_FACE_DTYPE)
    f0 = a0 = t0 = 0
    for i, s in enumerate(scenes):
        nf, na, nt = s.n_frames, s.n_agents, int(s.tl_offsets[-1])
        sc[i]["frame_index_interval"] = (f0, f0 + nf)
        sc[i]["host"] = s.host
        sc[i]["start_time"] = int(s.timestamp_ns[0]) if s.start_time_ns is None else s.start_time_ns
        sc[i]["end_time"] = int(s.timestamp_ns[-1]) if s.end_time_ns is None else s.end_time_ns
        f = fr[f0 : f0 + nf]
        f["timestamp"] = s.timestamp_ns
        f["agent_index_interval"] = np.stack([s.agent_offsets[:-1], s.agent_offsets[1:]], axis=1) + a0
        f["traffic_light_faces_index_interval"] = np.stack([s.tl_offsets[:-1], s.tl_offsets[1:]], axis=1) + t0
        f["ego_translation"] = s.ego_translation_m
        f["ego_rotation"] = s.ego_rotation
        a = ag[a0 : a0 + na]
        a["centroid"] = s.centroid_m
        a["extent"] = s.extent_m
        a["yaw"] = s.yaw_rad
        a["velocity"] = s.velocity_mps
        a["track_id"] = s.track_id.astype(np.uint64)
        a["label_probabilities"] = s.label_probabilities
        t = tl[t0 : t0 + nt]
        t["face_id"] = s.tl_face_id
        t["traffic_light_id"] = s.tl_light_id
        t["traffic_light_face_status"] = s.tl_face_status
        f0, a0, t0 = f0 + nf, a0 + na, t0 + nt
    return StoreArrays(sc, fr, ag, tl)


def write_store(path: str | os.PathLike[str], arrays: StoreArrays, overwrite: bool = False) -> str:
    """Write ``arrays`` as an l5kit-format zarr v2 store at ``path`` (atomically); returns the path."""
    path = os.fspath(path)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (pass overwrite=True to replace it)")
    parent = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".{os.path.basename(path)}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        root = zarr.open_group(LocalStore(tmp), mode="w", zarr_format=2)
        root.attrs.update(arrays.attrs)
        compressor = numcodecs.get_codec(dict(COMPRESSOR_CONFIG))
        for name, data in arrays.as_dict().items():
            dtype = ARRAY_DTYPES[name]
            data = np.ascontiguousarray(data, dtype=dtype)
            void = f"|V{dtype.itemsize}"
            arr = root.create_array(
                name,
                shape=data.shape,
                chunks=(ARRAY_CHUNKS[name],),
                dtype=void,
                compressors=compressor,
                fill_value=None,
                order="C",
            )
            if data.shape[0]:
                arr[:] = data.view(void)
            _patch_zarray(os.path.join(tmp, name, ".zarray"), dtype)
        if os.path.exists(path):
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def _patch_zarray(zarray_path: str, dtype: np.dtype) -> None:
    """Give the ``.zarray`` the structured descr and zero fill value l5kit's zarr 2 writes."""
    with open(zarray_path) as fh:
        meta = json.load(fh)
    meta["dtype"] = zarr_descr(dtype)
    meta["fill_value"] = base64.standard_b64encode(bytes(dtype.itemsize)).decode()
    meta.pop("dimension_separator", None)
    with open(zarray_path, "w") as fh:
        json.dump(meta, fh, indent=4, sort_keys=True)
