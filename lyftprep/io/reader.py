"""Read l5kit-format zarr v2 stores with zarr 3.

zarr 3 cannot open arrays whose structured dtype has sub-array fields (``('centroid', '<f8', (2,))``; zarr-python
issues #3582/#3583). :class:`_VoidDtypeStore` presents each ``.zarray``'s dtype as ``|V<itemsize>`` so zarr 3
decodes the chunks itself (Blosc through numcodecs), and the bytes are viewed back as the real dtype. This keeps
zarr in charge of chunking, codecs and remote stores instead of a hand-written chunk decoder.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any

import numpy as np
import zarr
from zarr.storage import FsspecStore, LocalStore, WrapperStore

from lyftprep.cache.paths import is_url
from lyftprep.errors import SceneError, StoreError, location
from lyftprep.io.format import ARRAY_CHUNKS, ARRAY_DTYPES, dtype_from_zarr_descr
from lyftprep.io.validate import check_intervals, check_scene
from lyftprep.scene import Scene

# Arrays a store may lack, and what that means: l5kit 1.5.0's ChunkedDataset opens a store without
# ``traffic_light_faces`` (the first dataset release had none) with a warning and no faces, so do we.
OPTIONAL_ARRAYS = {
    "traffic_light_faces": "array 'traffic_light_faces' is missing: built with no traffic lights (every frame's "
    "traffic_light_faces_index_interval is ignored), as l5kit reads it",
}


class _VoidDtypeStore(WrapperStore):
    """Presents structured dtypes as opaque ``|V<n>`` and records the real dtype of every array it saw."""

    def __init__(self, store: Any) -> None:
        super().__init__(store)
        self.real_dtypes: dict[str, np.dtype] = {}
        self.raw_meta: dict[str, bytes] = {}

    def _with_store(self, store: Any) -> _VoidDtypeStore:
        clone = type(self)(store)
        clone.real_dtypes = self.real_dtypes
        clone.raw_meta = self.raw_meta
        return clone

    async def get(self, key: str, prototype: Any, byte_range: Any = None) -> Any:
        buf = await self._store.get(key, prototype, byte_range)
        if buf is None or not key.endswith(".zarray") or byte_range is not None:
            return buf
        raw = buf.to_bytes()
        self.raw_meta[key] = raw
        meta = json.loads(raw)
        if isinstance(meta.get("dtype"), list):
            real = dtype_from_zarr_descr(meta["dtype"])
            self.real_dtypes[key.rsplit("/", 1)[0] if "/" in key else ""] = real
            meta["dtype"] = f"|V{real.itemsize}"
            meta["fill_value"] = None  # a base64 fill of the structured dtype means nothing to a void dtype
            buf = prototype.buffer.from_bytes(json.dumps(meta).encode())
        return buf


def _base_store(path: str) -> Any:
    if is_url(path):
        # A filesystem of its own: fsspec's instance cache keys on the arguments only, so a cached one would keep
        # the endpoint and credentials of the environment it was first made in (a stale endpoint after a change)
        return FsspecStore.from_url(path, read_only=True, storage_options={"skip_instance_cache": True})
    local = path.removeprefix("file://")
    if not os.path.isdir(local):
        raise StoreError(location(store=path), "no such zarr store (not a directory)")
    return LocalStore(local, read_only=True)


class L5KitStore:
    """An opened l5kit-format store: metadata checked, ``scenes`` loaded, everything else read on demand."""

    def __init__(self, path: str) -> None:
        self.path = str(path)
        self._store = _VoidDtypeStore(_base_store(self.path))
        try:
            self._group = zarr.open_group(self._store, mode="r", zarr_format=2)
        except Exception as exc:  # zarr raises several types for a folder that is not a group
            raise StoreError(location(store=self.path), f"not a zarr v2 group ({type(exc).__name__}: {exc})") from exc
        self.attrs: dict[str, Any] = dict(self._group.attrs)
        self._arrays: dict[str, Any] = {}
        self.dtypes: dict[str, np.dtype] = {}
        self.warnings: list[str] = []  # what was tolerated (as l5kit tolerates it), for the build's report
        for name, expected in ARRAY_DTYPES.items():
            try:
                arr = self._group[name]
            except KeyError:
                if name in OPTIONAL_ARRAYS:
                    self.warnings.append(f"store '{self.path}': {OPTIONAL_ARRAYS[name]}")
                    continue
                raise StoreError(location(store=self.path, array=name), "array is missing") from None
            except Exception as exc:
                raise StoreError(
                    location(store=self.path, array=name),
                    f"unreadable metadata ({type(exc).__name__}: {exc})",
                ) from exc
            real = self._store.real_dtypes.get(name)
            if real is None:
                raise StoreError(location(store=self.path, array=name), f"dtype {arr.dtype} is not a structured dtype")
            if real != expected:
                raise StoreError(
                    location(store=self.path, array=name),
                    f"wrong dtype: expected fields {_describe(expected)}, found {_describe(real)}",
                )
            if arr.ndim != 1:
                raise StoreError(location(store=self.path, array=name), f"expected a 1-d array, shape is {arr.shape}")
            self._arrays[name] = arr
            self.dtypes[name] = real
        self.scenes = self._read("scenes", 0, self._arrays["scenes"].shape[0])

    # ---- sizes -------------------------------------------------------------------------------------------
    @property
    def n_scenes(self) -> int:
        return int(self._arrays["scenes"].shape[0])

    @property
    def n_frames(self) -> int:
        return int(self._arrays["frames"].shape[0])

    @property
    def n_agents(self) -> int:
        return int(self._arrays["agents"].shape[0])

    @property
    def n_tl_faces(self) -> int:
        return int(self._arrays["traffic_light_faces"].shape[0]) if self.has_tl_faces else 0

    @property
    def has_tl_faces(self) -> bool:
        """False for a store without a ``traffic_light_faces`` array (see :data:`OPTIONAL_ARRAYS`)."""
        return "traffic_light_faces" in self._arrays

    def chunk_rows(self, name: str) -> int:
        return int(self._arrays[name].chunks[0])

    # ---- raw reads ---------------------------------------------------------------------------------------
    def _read(self, name: str, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` of array ``name`` as the real structured dtype, errors naming array and chunk."""
        arr = self._arrays[name]
        start, stop = int(start), int(stop)
        if not 0 <= start <= stop <= arr.shape[0]:
            raise StoreError(
                location(store=self.path, array=name),
                f"rows {start}:{stop} are outside the array (length {arr.shape[0]})",
            )
        if start == stop:
            return np.zeros(0, dtype=self.dtypes[name])
        chunk = arr.chunks[0]
        first, last = start // chunk, (stop - 1) // chunk
        for c in range(first, last + 1):
            if not self._chunk_exists(name, c):
                raise StoreError(
                    location(store=self.path, array=name),
                    f"chunk file '{name}/{c}' (rows {c * chunk}:{min((c + 1) * chunk, arr.shape[0])}) is missing",
                )
        try:
            raw = arr[start:stop]
        except Exception as exc:
            raise StoreError(
                location(store=self.path, array=name),
                f"rows {start}:{stop} (chunks {first}..{last}) could not be decoded: "
                f"{type(exc).__name__}: {exc} (truncated or corrupt chunk file?)",
            ) from exc
        return raw.view(self.dtypes[name])

    def _chunk_exists(self, name: str, chunk: int) -> bool:
        return chunk in self.chunk_sizes(name)

    def read_frames(self, start: int, stop: int) -> np.ndarray:
        return self._read("frames", start, stop)

    def read_agents(self, start: int, stop: int) -> np.ndarray:
        return self._read("agents", start, stop)

    def read_tl_faces(self, start: int, stop: int) -> np.ndarray:
        if not self.has_tl_faces:
            return np.zeros(0, dtype=ARRAY_DTYPES["traffic_light_faces"])
        return self._read("traffic_light_faces", start, stop)

    # ---- scenes ------------------------------------------------------------------------------------------
    def scene_frame_range(self, scene_index: int) -> tuple[int, int]:
        if not 0 <= scene_index < self.n_scenes:
            raise StoreError(
                location(store=self.path, scene=scene_index), f"no such scene (the store has {self.n_scenes})"
            )
        f0, f1 = (int(v) for v in self.scenes["frame_index_interval"][scene_index])
        return f0, f1

    def read_scene(self, scene_index: int, validate: bool = True) -> Scene:
        """One scene as a :class:`Scene`; its agents (and faces) are read as one contiguous range.

        With ``validate`` the scene's intervals and values are checked (see ``lyftprep.io.validate``).
        """
        f0, f1 = self.scene_frame_range(scene_index)
        where = location(store=self.path, array="scenes", scene=scene_index)
        if f1 <= f0:
            raise SceneError(self.path, scene_index, f"empty scene (frame_index_interval [{f0}, {f1}))")
        if f0 < 0 or f1 > self.n_frames:
            raise StoreError(where, f"frame_index_interval [{f0}, {f1}) is outside 'frames' (length {self.n_frames})")
        frames = self.read_frames(f0, f1)
        ai = frames["agent_index_interval"]
        ti = frames["traffic_light_faces_index_interval"]
        if not self.has_tl_faces:
            ti = np.zeros_like(ti)
        a0, a1 = int(ai[0, 0]), int(ai[-1, 1])
        t0, t1 = int(ti[0, 0]), int(ti[-1, 1])
        if validate:
            check_intervals(ai, self.n_agents, self.path, "frames", "agent_index_interval", scene_index, f0)
        if validate and self.has_tl_faces:
            check_intervals(
                ti,
                self.n_tl_faces,
                self.path,
                "frames",
                "traffic_light_faces_index_interval",
                scene_index,
                f0,
            )
        agents = self.read_agents(a0, a1)
        faces = self.read_tl_faces(t0, t1)
        scene = Scene(
            scene_index=int(scene_index),
            host=str(self.scenes["host"][scene_index]),
            timestamp_ns=frames["timestamp"].astype(np.int64),
            ego_translation_m=np.ascontiguousarray(frames["ego_translation"], dtype=np.float64),
            ego_rotation=np.ascontiguousarray(frames["ego_rotation"], dtype=np.float64),
            agent_offsets=np.concatenate([ai[:, 0], ai[-1:, 1]]).astype(np.int64) - a0,
            centroid_m=np.ascontiguousarray(agents["centroid"], dtype=np.float64),
            extent_m=np.ascontiguousarray(agents["extent"], dtype=np.float32),
            yaw_rad=np.ascontiguousarray(agents["yaw"], dtype=np.float32),
            velocity_mps=np.ascontiguousarray(agents["velocity"], dtype=np.float32),
            track_id=agents["track_id"].astype(np.int64),
            label_probabilities=np.ascontiguousarray(agents["label_probabilities"], dtype=np.float32),
            tl_offsets=np.concatenate([ti[:, 0], ti[-1:, 1]]).astype(np.int64) - t0,
            tl_face_id=faces["face_id"].copy(),
            tl_light_id=faces["traffic_light_id"].copy(),
            tl_face_status=np.ascontiguousarray(faces["traffic_light_face_status"], dtype=np.float32),
            agent_row0=a0,
            frame0=f0,
            start_time_ns=int(self.scenes["start_time"][scene_index]),
            end_time_ns=int(self.scenes["end_time"][scene_index]),
        )
        if validate:
            check_scene(scene, self.path)
        return scene

    def iter_frames(self, block: int | None = None):
        """Yield ``(start, frames)`` blocks of the whole ``frames`` array, one zarr chunk at a time."""
        block = block or self.chunk_rows("frames")
        for start in range(0, self.n_frames, block):
            yield start, self.read_frames(start, min(start + block, self.n_frames))

    # ---- fingerprints ------------------------------------------------------------------------------------
    def metadata_digest(self) -> str:
        """sha256 of the arrays' ``.zarray`` documents and the root attrs (not the path: moving a store keeps it)."""
        if "_metadata_digest" in self.__dict__:
            return self.__dict__["_metadata_digest"]
        h = hashlib.sha256()
        for name in sorted(ARRAY_DTYPES):
            h.update(name.encode())
            h.update(self._store.raw_meta.get(f"{name}/.zarray", b""))
        h.update(json.dumps(self.attrs, sort_keys=True, default=str).encode())
        self.__dict__["_metadata_digest"] = h.hexdigest()
        return self.__dict__["_metadata_digest"]

    def chunk_sizes(self, name: str) -> dict[int, int]:
        """{chunk index: byte size} of array ``name``'s chunk files: one listing of the array's folder (of its
        prefix on an object store: the sizes come with the listing, never one request per chunk)."""
        cache = self.__dict__.setdefault("_chunk_sizes", {})
        if name not in cache:
            local = None if is_url(self.path) else os.path.join(self.path.removeprefix("file://"), name)
            sizes = {}
            if local is not None:
                with os.scandir(local) as it:
                    for entry in it:
                        if entry.name.isdigit() and entry.is_file():
                            sizes[int(entry.name)] = entry.stat().st_size
            else:
                base = self._store._store
                found = _sync(base.fs._find(f"{base.path}/{name}/", detail=True, maxdepth=None, withdirs=False))
                for key, info in found.items():
                    leaf = key.rstrip("/").rsplit("/", 1)[-1]
                    if leaf.isdigit() and info.get("type", "file") == "file":
                        sizes[int(leaf)] = int(info["size"])
            cache[name] = sizes
        return cache[name]

    def scene_row_ranges(self) -> dict[str, np.ndarray]:
        """Per scene, its ``[start, stop)`` rows of ``frames``, ``agents`` and ``traffic_light_faces``, (n, 2) int64.

        One pass over ``frames`` chunk by chunk (memory: one chunk), reading only each scene's first and last
        frame: what planning a build of 134,622 scenes needs, without reading any scene.
        """
        frames = np.asarray(self.scenes["frame_index_interval"], dtype=np.int64).reshape(-1, 2)
        n = frames.shape[0]
        agents = np.zeros((n, 2), dtype=np.int64)
        faces = np.zeros((n, 2), dtype=np.int64)
        valid = (frames[:, 1] > frames[:, 0]) & (frames[:, 0] >= 0) & (frames[:, 1] <= self.n_frames)
        first, last = frames[:, 0], frames[:, 1] - 1
        for start, block in self.iter_frames():
            stop = start + block.shape[0]
            for rows, col in ((first, 0), (last, 1)):
                hit = valid & (rows >= start) & (rows < stop)
                if hit.any():
                    at = rows[hit] - start
                    agents[hit, col] = block["agent_index_interval"][at, col]
                    if self.has_tl_faces:
                        faces[hit, col] = block["traffic_light_faces_index_interval"][at, col]
        return {"frames": frames, "agents": agents, "traffic_light_faces": faces}

    def rows_digest(self, ranges: dict[str, tuple[int, int]], scenes: range | list[int]) -> str:
        """Fingerprint of a block of scenes' input: store metadata, their ``scenes`` rows, the row ranges they
        use and the byte sizes of the chunks holding those rows (a re-export or repaired chunk changes it;
        other scenes' chunks, or moving the store, do not)."""
        h = hashlib.sha256(self.metadata_digest().encode())
        h.update(self.scenes[list(scenes)].tobytes())
        for name, (r0, r1) in sorted(ranges.items()):
            if name not in self._arrays:  # an optional array the store lacks
                continue
            chunk = self.chunk_rows(name)
            sizes = self.chunk_sizes(name)
            chunks = range(r0 // chunk, (max(r1, r0 + 1) - 1) // chunk + 1)
            h.update(f"{name}:{r0}:{r1}:".encode())
            h.update(",".join(f"{c}={sizes.get(c, -1)}" for c in chunks).encode())
        return h.hexdigest()[:32]

    def scene_digest(self, scene_index: int) -> str:
        """:meth:`rows_digest` of one scene (planning digests whole blocks of scenes at once)."""
        f0, f1 = self.scene_frame_range(scene_index)
        ranges = {"frames": (f0, f1)}
        if f1 > f0:
            frames = self.read_frames(f0, f1)
            for name, field in (
                ("agents", "agent_index_interval"),
                ("traffic_light_faces", "traffic_light_faces_index_interval"),
            ):
                ranges[name] = (int(frames[field][0, 0]), int(frames[field][-1, 1]))
        return self.rows_digest(ranges, [scene_index])


def _describe(dtype: np.dtype) -> str:
    """``centroid <f8(2,), yaw <f4`` for error messages."""
    parts = []
    for name in dtype.names or ():
        sub = dtype.fields[name][0]
        parts.append(f"{name} {sub.str}" if sub.subdtype is None else f"{name} {sub.subdtype[0].str}{sub.subdtype[1]}")
    return ", ".join(parts)


def _sync(coro_or_iter: Any) -> Any:
    """Run a zarr store coroutine (or drain an async iterator) on zarr's own event loop."""
    from zarr.core.sync import sync

    if hasattr(coro_or_iter, "__aiter__"):

        async def drain() -> list:
            return [item async for item in coro_or_iter]

        return set(sync(drain()))
    return sync(coro_or_iter)


def open_store(path: str | os.PathLike[str]) -> L5KitStore:
    """Open an l5kit-format zarr store (local path or fsspec URL) and check its arrays and dtypes."""
    return L5KitStore(os.fspath(path))


__all__ = ["ARRAY_CHUNKS", "L5KitStore", "open_store"]
