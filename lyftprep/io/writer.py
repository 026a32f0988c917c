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


class StoreWriter:
    """Write a new l5kit-format store array by array, in appended row blocks (memory: one block per array).

    The total row count of every array is given up front; rows are buffered until a whole zarr chunk is ready,
    so every chunk is written once (no read-modify-write). :meth:`close` patches the ``.zarray`` documents and
    renames the folder into place, so a crash never leaves a half-written store under the final name.
    """

    def __init__(
        self, path: str | os.PathLike[str], rows: dict[str, int], attrs: dict | None = None, overwrite: bool = False
    ) -> None:
        self.path = os.fspath(path)
        if os.path.exists(self.path) and not overwrite:
            raise FileExistsError(f"{self.path} exists (pass overwrite=True to replace it)")
        parent = os.path.dirname(os.path.abspath(self.path)) or "."
        os.makedirs(parent, exist_ok=True)
        self._tmp = os.path.join(parent, f".{os.path.basename(self.path)}.tmp-{uuid.uuid4().hex[:8]}")
        root = zarr.open_group(LocalStore(self._tmp), mode="w", zarr_format=2)
        root.attrs.update(dict(ROOT_ATTRS) if attrs is None else attrs)
        compressor = numcodecs.get_codec(dict(COMPRESSOR_CONFIG))
        self._arrays: dict = {}
        self._written = dict.fromkeys(ARRAY_DTYPES, 0)
        self._pending: dict[str, list[np.ndarray]] = {name: [] for name in ARRAY_DTYPES}
        self._rows = {name: int(rows[name]) for name in ARRAY_DTYPES}
        for name, dtype in ARRAY_DTYPES.items():
            self._arrays[name] = root.create_array(
                name,
                shape=(self._rows[name],),
                chunks=(ARRAY_CHUNKS[name],),
                dtype=f"|V{dtype.itemsize}",
                compressors=compressor,
                fill_value=None,
                order="C",
            )

    def append(self, name: str, rows: np.ndarray) -> None:
        """Append ``rows`` (the array's structured dtype) after what was appended before."""
        self._pending[name].append(np.ascontiguousarray(rows, dtype=ARRAY_DTYPES[name]))
        self._flush(name, final=False)

    def _flush(self, name: str, final: bool) -> None:
        pending = self._pending[name]
        n = sum(p.shape[0] for p in pending)
        chunk = ARRAY_CHUNKS[name]
        take = n if final else (n // chunk) * chunk
        if take == 0:
            return
        data = np.concatenate(pending) if len(pending) > 1 else pending[0]
        start = self._written[name]
        if start + take > self._rows[name]:
            raise ValueError(f"array '{name}': more than the declared {self._rows[name]} rows")
        void = f"|V{ARRAY_DTYPES[name].itemsize}"
        self._arrays[name][start : start + take] = data[:take].view(void)
        self._written[name] = start + take
        self._pending[name] = [data[take:]] if take < n else []

    def close(self) -> str:
        """Flush, check every array got its declared rows, patch metadata, move into place; returns the path."""
        try:
            for name in ARRAY_DTYPES:
                self._flush(name, final=True)
                if self._written[name] != self._rows[name]:
                    raise ValueError(f"array '{name}': {self._written[name]} rows written, {self._rows[name]} declared")
                _patch_zarray(os.path.join(self._tmp, name, ".zarray"), ARRAY_DTYPES[name])
            if os.path.exists(self.path):
                shutil.rmtree(self.path)
            os.replace(self._tmp, self.path)
        finally:
            if os.path.exists(self._tmp):
                shutil.rmtree(self._tmp, ignore_errors=True)
        return self.path


def write_store(path: str | os.PathLike[str], arrays: StoreArrays, overwrite: bool = False) -> str:
    """Write ``arrays`` as an l5kit-format zarr v2 store at ``path`` (atomically); returns the path."""
    data = arrays.as_dict()
    writer = StoreWriter(path, {name: v.shape[0] for name, v in data.items()}, arrays.attrs, overwrite=overwrite)
    for name, values in data.items():
        writer.append(name, values)
    return writer.close()


def _patch_zarray(zarray_path: str, dtype: np.dtype) -> None:
    """Give the ``.zarray`` the structured descr and zero fill value l5kit's zarr 2 writes."""
    with open(zarray_path) as fh:
        meta = json.load(fh)
    meta["dtype"] = zarr_descr(dtype)
    meta["fill_value"] = base64.standard_b64encode(bytes(dtype.itemsize)).decode()
    meta.pop("dimension_separator", None)
    with open(zarray_path, "w") as fh:
        json.dump(meta, fh, indent=4, sort_keys=True)
