"""Random access to built samples as numpy dicts with CONTRACT.md's keys (torch-free; the Dataset wraps it).

Per sample: one ranged read + zstd decode per array of the identity-free group and of the noise setting's
group, the map crop from the global raster (one warp), then composition: occupancy = labels > 0; history,
LSTM states and displacement vectors from the setting's pool indices. Readers open lazily and per process,
so an instance can be pickled into DataLoader workers.
"""

from __future__ import annotations

import cv2
import numpy as np

from lyftprep.errors import CacheError, CatalogError
from lyftprep.features.compose import compose_box_vectors, compose_displacement, compose_history
from lyftprep.features.geometry import invert_rigid, pose_matrices
from lyftprep.features.trajectories import agent_states
from lyftprep.schemas.shards import AGENT_FLOAT_COLUMNS, AGENT_INT_COLUMNS
from lyftprep.shards.arrays import ArrayGroupReader

INPUTS = ("trackfree", "trackbased", "hybrid")
_F = {name: i for i, name in enumerate(AGENT_FLOAT_COLUMNS)}
_I = {name: i for i, name in enumerate(AGENT_INT_COLUMNS)}


class SampleReader:
    """Samples of one source under one noise setting.

    ``inputs``: ``trackfree`` | ``hybrid`` give a uint8 image (map RGB, then occupancy at t, t−1, … as 0/255);
    ``trackbased`` a float32 image (map RGB / 255, occupancy at t as 0/1, then (dx, dy) metres for t−1 … t−(P−1)).
    ``compact=True`` (track-based only) returns the identity-free ``labels`` and per-slot ``box_vectors``
    instead of the dense displacement channels, for the model to compose on its device.
    ``with_map=False`` leaves the map channels white (255) — for sources without a map.
    ``map_interpolation``: the crop's warp, ``"nearest"`` (default: ≥ 5× faster than l5kit's rasteriser on a
    map of the real one's density, ≥ 96 % of pixels within 40 of l5kit's) or ``"linear"`` (closer to l5kit's
    sub-pixel lines, ≥ 98 %, ~2× slower); see benchmarks/ and schemas/MAP.md.

    Memory: the per-sample records are a memory-mapped file of the index (``readers.npy``, 72 B a sample,
    shared by every process that reads it), the selected sample ids one int64 each, the shard table one path
    per shard; no Python object per sample, so DataLoader workers never copy them page by page.
    """

    def __init__(
        self,
        catalog,
        source: str | None = None,
        noise: str = "none",
        inputs: str = "trackfree",
        compact: bool = False,
        with_map: bool = True,
        sample_ids: np.ndarray | None = None,
        map_interpolation: str = "nearest",
    ) -> None:
        if inputs not in INPUTS:
            raise CatalogError(f"inputs={inputs!r}", f"expected one of {', '.join(INPUTS)}")
        if compact and inputs != "trackbased":
            raise CatalogError("compact=True", "the compact form exists for inputs='trackbased' only")
        idx = catalog.source_index(source)
        self.source, self.noise, self.inputs, self.compact = idx.name, noise, inputs, compact
        self.params = catalog.config.features
        self._static_paths, self._identity_paths = catalog.shard_paths(idx.name, noise)
        self._fetch = catalog.shard_fetch  # None on a local cache; else brings a shard into the local cache
        self._records_path = catalog.reader_records_path(idx.name)
        self._records = _load_records(self._records_path)
        n = self._records.shape[0]
        if sample_ids is None:
            self._select: np.ndarray | None = None
        else:
            ids = np.unique(np.asarray(sample_ids, dtype=np.int64))
            self._select = ids[(ids >= 0) & (ids < n)]
        info = idx.info
        if with_map and info.get("map") and info.get("meta"):
            self._map_args = (catalog.map_raster_dir(idx.name),)  # a local folder (fetched from an object store)
        else:
            self._map_args = None
        self._readers: dict[str, ArrayGroupReader] = {}
        self._map = None
        self._map_interpolation = map_interpolation
        self._raster_from_bev = self.params.raster_from_bev()

    def __len__(self) -> int:
        return int(self._records.shape[0] if self._select is None else self._select.shape[0])

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_readers"] = {}
        state["_map"] = None
        state["_records"] = None  # re-mapped from its file in the other process, never pickled
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._records = _load_records(self._records_path)

    @property
    def sample_ids(self) -> np.ndarray:
        """The source's sample id of each position (``sample_id`` of the index)."""
        if self._select is None:
            return np.arange(self._records.shape[0], dtype=np.int64)
        return self._select

    def sample_id(self, i: int) -> int:
        return i if self._select is None else int(self._select[i])

    def world_from_bev(self, sid: int) -> np.ndarray:
        """(3, 3) of a sample, rebuilt from its AV pose exactly as the build computed it."""
        r = self._records[sid]
        return pose_matrices(np.array([[r["ego_x_m"], r["ego_y_m"]]]), np.array([r["ego_yaw_rad"]]))[0]

    def _light_state(self, sid: int, reader: ArrayGroupReader, n_lights: int) -> np.ndarray:
        if n_lights == 0:
            return np.zeros(0, dtype=np.int32)
        return reader.read("tl_state", int(self._records[sid]["offset"]))[:n_lights]

    def _reader(self, folder: str) -> ArrayGroupReader:
        r = self._readers.get(folder)
        if r is None:
            r = self._readers[folder] = ArrayGroupReader(folder, self._fetch)
        return r

    def map_raster(self):
        if self._map is None and self._map_args is not None:
            from lyftprep.maps.crop import MapRaster

            self._map = MapRaster(self._map_args[0], interpolation=self._map_interpolation)
        return self._map

    def raster_from_world(self, i: int) -> np.ndarray:
        return self._raster_from_bev @ invert_rigid(self.world_from_bev(self.sample_id(i)))

    def map_image(self, i: int, out: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB map crop of sample ``i`` (white where the source has no map)."""
        return self._map_image(self.sample_id(int(i)), out)

    def _map_image(self, sid: int, out: np.ndarray | None = None, wfb: np.ndarray | None = None) -> np.ndarray:
        w, h = self.params.raster_size_px
        m = self.map_raster()
        if m is None:
            img = np.full((h, w, 3), 255, dtype=np.uint8)
        else:
            r = self._records[sid]
            tl = self._light_state(sid, self._reader(self._static_paths[int(r["shard_index"])]), int(r["n_lights"]))
            wfb = self.world_from_bev(sid) if wfb is None else wfb
            img = m.crop(self._raster_from_bev @ invert_rigid(wfb), tl, size_px=(w, h))
        if out is not None:
            out[...] = img
            return out
        return img

    def _labels_u8(self, reader: ArrayGroupReader) -> bool:
        """Whether a shard stores uint8 labels (only shards with > 255 slots in a sample use uint16)."""
        return reader.dtype("labels") == np.uint8

    def map_chw(self, i: int, out: np.ndarray) -> np.ndarray:
        """The map crop of sample ``i`` written channel-first into ``out`` (3, H, W) uint8."""
        return self._map_chw(self.sample_id(int(i)), out)

    def _map_chw(self, sid: int, out: np.ndarray, wfb: np.ndarray | None = None) -> np.ndarray:
        if self._map_args is None:
            out.fill(255)
            return out
        hwc = self._map_image(sid, wfb=wfb)
        for c in range(3):
            cv2.extractChannel(hwc, c, dst=out[c])
        return out

    def image_shape(self) -> tuple[tuple[int, int, int], np.dtype]:
        """Shape and dtype of ``sample["image"]`` for this reader's inputs (for preallocated buffers)."""
        w, h = self.params.raster_size_px
        p = self.params.history_steps
        if self.inputs == "trackbased":
            return (3 + 1 + 2 * (p - 1), h, w), np.dtype(np.float32)
        return (3 + p, h, w), np.dtype(np.uint8)

    def __getitem__(self, i: int) -> dict:
        return self.read(i)

    def read(self, i: int, image_out: np.ndarray | None = None) -> dict:
        """Sample ``i``; with ``image_out`` (see :meth:`image_shape`) the image is written there, not allocated
        (a loader's shared-memory slot, say). Every array returned is writable and owned by the caller."""
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(i)
        if self.compact:
            image_out = None
        elif image_out is not None:
            shape, dtype = self.image_shape()
            if image_out.shape != shape or image_out.dtype != dtype or not image_out.flags.c_contiguous:
                raise ValueError(f"image_out must be a C-contiguous {dtype} array of shape {shape}")
        sid = self.sample_id(i)
        rec = self._records[sid]
        shard = int(rec["shard_index"])
        st = self._reader(self._static_paths[shard])
        ident = self._reader(self._identity_paths[shard])
        off = int(rec["offset"])
        a, r, b, n_slots = int(rec["n_agents"]), int(rec["n_pool"]), int(rec["n_boxes"]), int(rec["n_slots"])
        wfb = self.world_from_bev(sid)
        p = self.params.history_steps
        w, h = self.params.raster_size_px
        fast_occupancy = self.inputs != "trackbased" and self._labels_u8(st)
        if fast_occupancy:  # decode the labels straight into the image and threshold them in place
            image = image_out if image_out is not None else np.empty((3 + p, h, w), dtype=np.uint8)
            labels = st.read("labels", off, out=image[3:])
        else:
            labels = st.read("labels", off)
        agents = st.read("agents", off)[:a]
        ids = st.read("agent_ids", off)[:a]
        targets = st.read("targets", off)[:a]
        pool_xy = st.read("pool_xy", off)[:r]
        boxes = st.read("boxes", off)[:b]
        ego = st.read("ego", off)
        history_index = ident.read("history_index", off)[:a]
        box_link = ident.read("box_link", off)[:b]
        xy = agents[:, [_F["x_m"], _F["y_m"]]]
        history, history_avail = compose_history(xy, pool_xy, history_index)
        sample = {
            "sample_id": sid,
            "scene_index": int(rec["scene_index"]),
            "frame_index": int(rec["frame_index"]),
            "timestamp": int(rec["timestamp"]),
            "world_from_bev": wfb,
            "raster_from_bev": self._raster_from_bev.copy(),
            "agents_xy": np.ascontiguousarray(xy),
            "agents_yaw": agents[:, _F["yaw_rad"]].copy(),
            "agents_extent": agents[:, [_F["length_m"], _F["width_m"]]].copy(),
            "agents_speed": agents[:, _F["speed_mps"]].copy(),
            "agents_track_id": ids[:, _I["track_id"]].copy(),
            "agents_label": ids[:, _I["label"]].copy(),
            "agents_cell": ids[:, [_I["cell_row"], _I["cell_col"]]].copy(),
            "agents_cell_rank": ids[:, _I["cell_rank"]].copy(),
            "history": history,
            "history_avail": history_avail,
            "targets": np.ascontiguousarray(targets[..., :2]),
            "targets_yaw": np.ascontiguousarray(targets[..., 2]),
            "targets_avail": st.read("targets_avail", off)[:a].copy(),
        }
        if self.inputs in ("trackfree", "hybrid"):
            if not fast_occupancy:
                image = image_out if image_out is not None else np.empty((3 + p, h, w), dtype=np.uint8)
            self._map_chw(sid, image[:3], wfb)
            occupancy_u8(labels, image[3:])  # in place when the labels were decoded into the image
            sample["image"] = image
            if self.inputs == "hybrid":
                states, states_avail = agent_states(history, history_avail, self.params.step_time_s)
                sample["states"], sample["states_avail"] = states, states_avail
            return sample
        vectors = compose_box_vectors(p, n_slots, pool_xy, ego[:, :2], boxes[:, 0], boxes[:, 1], boxes[:, 2], box_link)
        if self.compact:
            rgb = np.empty((3, h, w), dtype=np.uint8)
            sample["map"] = self._map_chw(sid, rgb, wfb)
            sample["labels"] = labels
            sample["box_vectors"] = vectors
            return sample
        image = image_out if image_out is not None else np.empty((3 + 1 + 2 * (p - 1), h, w), dtype=np.float32)
        rgb = np.empty((3, h, w), dtype=np.uint8)
        self._map_chw(sid, rgb, wfb)
        np.multiply(rgb, np.float32(1 / 255), out=image[:3])
        np.not_equal(labels[0], 0, out=image[3], casting="unsafe")
        compose_displacement(labels, vectors, out=image[4:])
        sample["image"] = image
        return sample


def _load_records(path: str) -> np.ndarray:
    """The index's per-sample reader records, memory-mapped read-only."""
    try:
        return np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise CacheError(f"cache file '{path}'", f"unreadable reader records ({exc}); rerun `lyftprep build`") from None


def occupancy_u8(labels: np.ndarray, out: np.ndarray) -> np.ndarray:
    """0/255 occupancy from label rasters into ``out`` (cv2.threshold: ~10× faster than numpy here)."""
    if labels.dtype == np.uint8:
        p, h, w = labels.shape
        cv2.threshold(labels.reshape(p * h, w), 0, 255, cv2.THRESH_BINARY, dst=out.reshape(p * h, w))
    else:
        np.not_equal(labels, 0, out=out.view(bool))
        out *= 255
    return out
