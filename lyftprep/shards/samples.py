"""Random access to built samples as numpy dicts with CONTRACT.md's keys (torch-free; the Dataset wraps it).

Per sample: one ranged read + zstd decode per array of the identity-free group and of the noise setting's
group that the inputs need (each group file looked up once for all of its arrays), the map crop from the global
raster (one warp), then composition: the label
stack from its stored 16 × 16 blocks and occupancy = labels > 0 (dense forms; the compact forms ship the blocks
and leave both to the model's device); the pool and the targets from the shard's trajectory blocks (decoded once
per process, :mod:`lyftprep.shards.trajectories`); history, LSTM states and
displacement vectors from the setting's pool indices. Readers open lazily and per process,
so an instance can be pickled into DataLoader workers.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from lyftprep.errors import CacheError, CatalogError
from lyftprep.features.compose import (
    apply_identity_diff,
    compose_box_vectors,
    compose_displacement,
    compose_history,
)
from lyftprep.features.geometry import invert_rigid, pose_matrices
from lyftprep.features.index_deltas import from_deltas
from lyftprep.features.label_bits import LABEL_ARRAYS, decode_block_list
from lyftprep.features.label_blocks import from_blocks
from lyftprep.features.label_diff import CHANGED_ARRAYS, merge_changed
from lyftprep.features.trajectories import agent_states
from lyftprep.schemas.shards import AGENT_FLOAT_COLUMNS, AGENT_INT_COLUMNS
from lyftprep.shards.arrays import ArrayGroupReader
from lyftprep.shards.trajectories import TrajectoryBlocks

INPUTS = ("trackfree", "trackbased", "hybrid")
READS = ("whole", "ranged")
# what a sample reads from each group (one read_many per group file: one open-file lookup for all of them)
_AGENT_ARRAYS = ("agents", "agent_ids", "history_index", "trajectory")
_BOX_ARRAYS = ("boxes", "ego", "box_link")  # track-based inputs only
_F = {name: i for i, name in enumerate(AGENT_FLOAT_COLUMNS)}
_I = {name: i for i, name in enumerate(AGENT_INT_COLUMNS)}
_NO_LIGHTS = np.zeros(0, dtype=np.int32)
# a detection-noise setting's group (schemas DETECTION): read whole for every input kind
_DETECTION_ARRAYS = ("seen", "history_index", *CHANGED_ARRAYS)  # + counts, box_slot: track-based only


class SampleReader:
    """Samples of one source under one noise setting.

    ``inputs``: ``trackfree`` | ``hybrid`` give a uint8 image (map RGB, then occupancy at t, t−1, … as 0/255);
    ``trackbased`` a float32 image (map RGB / 255, occupancy at t as 0/1, then (dx, dy) metres for t−1 … t−(P−1)).
    ``compact=True`` (every input kind) returns, instead of the dense ``image``, what it is composed from: the
    uint8 ``map`` crop (3, H, W; a channel-first view of channels-last memory), the identity-free label stack
    as its non-empty 16 × 16 blocks (``label_blocks`` (n, 16, 16) and their ``label_block_numbers`` (n,),
    :mod:`lyftprep.features.label_blocks`) and, track-based, the per-slot ``box_vectors``; the model composes
    the image on its device (:class:`lyftprep.torch.models.InputComposer`), equal to the dense one bit for bit.
    It ships ~0.95 MB a sample at 512² (P = 11; the map 0.79, the blocks ~0.15 on the real scene) against
    3.7 MB (track-free) or 25 MB (track-based), and never writes the 2.9 MB label stack on the loader's core.
    ``with_map=False`` leaves the map channels white (255) — for sources without a map.
    ``reads`` (an object-store cache; a local one reads its files): ``"whole"`` (default) fetches each shard file
    whole into the local cache first and checks it against its manifest's sha256 (passes over whole shards:
    training and evaluation epochs, with a prefetcher ahead); ``"ranged"`` reads a sample whose shard has no
    local copy as byte ranges of the remote object, one per array it reads (random access to a few samples: a
    few kB each, no whole shard), checked by the zip tail's consistency, each shard index's crc32c and each
    chunk's decoded size (not the file's sha256, which needs all of it). A shard already local is read locally
    either way.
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
        reads: str = "whole",
    ) -> None:
        if inputs not in INPUTS:
            raise CatalogError(f"inputs={inputs!r}", f"expected one of {', '.join(INPUTS)}")
        if reads not in READS:
            raise CatalogError(f"reads={reads!r}", f"expected one of {', '.join(READS)}")
        idx = catalog.source_index(source)
        self.source, self.noise, self.inputs, self.compact = idx.name, noise, inputs, compact
        self.params = catalog.config.features
        self._static_paths, self._identity_paths = catalog.shard_paths(idx.name, noise)
        # a detection-noise setting: its per-shard noisy rows give the sample's pool (lyftprep.shards.detections)
        self._detection = catalog.config.setting(noise).kind == "detection"
        self._detection_paths = catalog.detection_paths(idx.name, noise) if self._detection else ()
        self._tables: dict[int, object] = {}
        self._fetch = catalog.shard_fetch  # None on a local cache; else brings a shard into the local cache
        self._ranges = catalog.shard_ranges  # None on a local cache; else reads a remote shard's byte ranges
        self.reads = reads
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
        self._trajectories = TrajectoryBlocks()
        self._pose: tuple[np.ndarray | None, np.ndarray | None] = (None, None)  # the last (world_from_bev, inverse)
        self._map = None
        self._map_interpolation = map_interpolation
        self._raster_from_bev = self.params.raster_from_bev()

    def __len__(self) -> int:
        return int(self._records.shape[0] if self._select is None else self._select.shape[0])

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_readers"] = {}
        state["_tables"] = {}
        state["_trajectories"] = TrajectoryBlocks()  # decoded blocks stay in their process
        state["_pose"] = (None, None)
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
            ranges = self._ranges if self.reads == "ranged" else None
            r = self._readers[folder] = ArrayGroupReader(folder, self._fetch, ranges)
        return r

    def use_whole_shards(self) -> None:
        """Fetch shard files whole from now on (``reads="whole"``): what a pass over whole shards wants."""
        self.reads = "whole"
        self._readers = {}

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

    def _map_image(
        self, sid: int, out: np.ndarray | None = None, wfb: np.ndarray | None = None, tl: np.ndarray | None = None
    ) -> np.ndarray:
        """The crop warped straight into ``out`` (H, W, 3) uint8, C-contiguous (white where there is no map);
        ``tl``: the sample's light state when already read."""
        w, h = self.params.raster_size_px
        if out is None:
            out = np.empty((h, w, 3), dtype=np.uint8)
        elif out.shape != (h, w, 3) or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {(h, w, 3)}")
        m = self.map_raster()
        if m is None:
            out.fill(255)
            return out
        if tl is None:
            r = self._records[sid]
            tl = self._light_state(sid, self._reader(self._static_paths[int(r["shard_index"])]), int(r["n_lights"]))
        wfb = self.world_from_bev(sid) if wfb is None else wfb
        bfw = self._pose[1] if wfb is self._pose[0] else invert_rigid(wfb)
        return m.crop(self._raster_from_bev @ bfw, tl, size_px=(w, h), out=out)

    def map_chw(self, i: int, out: np.ndarray) -> np.ndarray:
        """The map crop of sample ``i`` written channel-first into ``out`` (3, H, W) uint8."""
        return self._map_chw(self.sample_id(int(i)), out)

    def _map_chw(self, sid: int, out: np.ndarray, wfb: np.ndarray | None = None, tl: np.ndarray | None = None):
        if self._map_args is None:
            out.fill(255)
            return out
        hwc = self._map_image(sid, wfb=wfb, tl=tl)
        for c in range(3):
            cv2.extractChannel(hwc, c, dst=out[c])
        return out

    def _map_into(self, sid: int, wfb: np.ndarray, out: np.ndarray | None, tl: np.ndarray | None = None) -> np.ndarray:
        """The (3, H, W) map of the compact form: a channel-first view of the (H, W, 3) crop (no transposing
        copy: ~0.2 ms a sample), warped into ``out`` when that views channels-last memory, else copied there."""
        if out is None:
            return self._map_image(sid, wfb=wfb, tl=tl).transpose(2, 0, 1)
        w, h = self.params.raster_size_px
        if out.shape != (3, h, w) or out.dtype != np.uint8:
            raise ValueError(f"buffers['map'] must be a uint8 array of shape {(3, h, w)}")
        hwc = out.transpose(1, 2, 0)
        if hwc.flags.c_contiguous:
            self._map_image(sid, hwc, wfb, tl)
        else:
            self._map_chw(sid, out, wfb, tl)
        return out

    def image_shape(self) -> tuple[tuple[int, int, int], np.dtype]:
        """Shape and dtype of the dense ``sample["image"]`` for this reader's inputs (for preallocated buffers)."""
        w, h = self.params.raster_size_px
        p = self.params.history_steps
        if self.inputs == "trackbased":
            return (3 + 1 + 2 * (p - 1), h, w), np.dtype(np.float32)
        return (3 + p, h, w), np.dtype(np.uint8)

    def buffer_layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """The big fixed-shape arrays :meth:`read` writes into caller buffers (``buffers=``), with shapes and
        dtypes: ``image`` (dense) or ``map`` (compact; the label blocks vary in number and come by value). A
        ``map`` buffer is fastest as the channel-first view of an (H, W, 3) array (``hwc.transpose(2, 0, 1)``):
        the crop is then warped straight into it."""
        if not self.compact:
            return {"image": self.image_shape()}
        w, h = self.params.raster_size_px
        return {"map": ((3, h, w), np.dtype(np.uint8))}

    def __getitem__(self, i: int) -> dict:
        return self.read(i)

    def read(
        self, i: int, image_out: np.ndarray | None = None, buffers: Mapping[str, np.ndarray] | None = None
    ) -> dict:
        """Sample ``i``. Big arrays go into caller buffers where given (a loader's shared-memory slot: no fresh
        allocation to fault in, no copy): ``image_out`` (= ``buffers["image"]``, dense; see :meth:`image_shape`)
        or ``buffers["map"]`` (compact; see :meth:`buffer_layout`). Every array returned is writable and the
        caller's."""
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(i)
        bufs = self._buffers(image_out, buffers)
        sid = self.sample_id(i)
        rec = self._records[sid]
        arrays, ident = self._read_arrays(rec)
        if self._detection:
            arrays.update({k: ident[k] for k in CHANGED_ARRAYS})
        wfb = self.world_from_bev(sid)
        sample, pool_xy = self._agents_part(sid, rec, arrays, ident, wfb)
        if self.inputs == "hybrid":
            sample["states"], sample["states_avail"] = agent_states(
                sample["history"], sample["history_avail"], self.params.step_time_s
            )
        vectors = self._box_vectors(rec, arrays, ident, pool_xy) if self.inputs == "trackbased" else None
        tl = arrays.get("tl_state", _NO_LIGHTS)[: int(rec["n_lights"])]
        if self.compact:
            sample["map"] = self._map_into(sid, wfb, bufs.get("map"), tl)
            sample["label_block_numbers"], sample["label_blocks"] = self._label_blocks(arrays)
            if vectors is not None:
                sample["box_vectors"] = vectors
        elif vectors is None:
            sample["image"] = self._occupancy_image(sid, arrays, wfb, tl, bufs.get("image"))
        else:
            sample["image"] = self._displacement_image(sid, arrays, wfb, tl, vectors, bufs.get("image"))
        return sample

    def _read_arrays(self, rec) -> tuple[dict, dict]:
        """Every array the sample needs from its static group file and its setting's, one ``read_many`` each."""
        shard = int(rec["shard_index"])
        st, ident = self._reader(self._static_paths[shard]), self._reader(self._identity_paths[shard])
        names = _AGENT_ARRAYS + LABEL_ARRAYS
        ident_names: tuple[str, ...] = _DETECTION_ARRAYS if self._detection else ("diff",)
        if self._detection and self.inputs == "trackbased":
            ident_names += ("counts", "box_slot")
        if self._detection:
            names = tuple(n for n in names if n not in ("pool_xy", "history_index", "boxes", "box_link"))
            names += ("ego",) if "ego" not in names else ()
        if self.inputs == "trackbased":
            names += _BOX_ARRAYS
        if self._map_args is not None and int(rec["n_lights"]):
            names += ("tl_state",)
        off = int(rec["offset"])
        return st.read_many(names, off), ident.read_many(ident_names, off)

    def _buffers(self, image_out: np.ndarray | None, buffers: Mapping[str, np.ndarray] | None) -> dict:
        """The caller's buffers by key (``image`` checked here; the compact ones where they are used)."""
        bufs = dict(buffers or {})
        unknown = set(bufs) - {"image", "map"}
        if unknown:
            raise ValueError(f"buffers: unknown key(s) {sorted(unknown)}; expected image or map")
        if image_out is not None:
            bufs["image"] = image_out
        image = bufs.get("image")
        if self.compact:
            bufs.pop("image", None)  # the compact form has no image
        elif image is not None:
            shape, dtype = self.image_shape()
            if image.shape != shape or image.dtype != dtype or not image.flags.c_contiguous:
                raise ValueError(f"image_out must be a C-contiguous {dtype} array of shape {shape}")
        return bufs

    def _new_image(self, out: np.ndarray | None) -> np.ndarray:
        if out is not None:
            return out
        shape, dtype = self.image_shape()
        return np.empty(shape, dtype=dtype)

    def _agents_part(self, sid: int, rec, arrays: dict, ident: dict, wfb: np.ndarray):
        """Keys, transforms and the per-agent arrays (history composed from the setting's pool indices; pool and
        targets rebuilt from the shard's trajectory blocks); and the pool, which the displacement vectors also
        need."""
        a, r = int(rec["n_agents"]), int(rec["n_pool"])
        agents = arrays["agents"][:a]
        ids = arrays["agent_ids"][:a]
        shard = int(rec["shard_index"])
        first, n_blocks = (int(v) for v in arrays["trajectory"])
        t, bfw = int(rec["frame_index"]), invert_rigid(wfb)
        traj = self._trajectories.window(self._reader(self._static_paths[shard]), first, n_blocks, t)
        self._pose = (wfb, bfw)  # the map crop of this sample reuses the inverse
        if self._detection:  # the pool is the setting's noisy rows': the static one is only counted, not made
            static_pool, n_static = None, int(traj.pool_rows(t, self.params.history_steps)[1][-1])
        else:
            static_pool, _ = traj.pool_xy(t, self.params.history_steps, bfw)
            n_static = static_pool.shape[0]
        if n_static != r:
            raise CacheError(
                f"shard file '{self._static_paths[shard]}', sample {int(rec['offset'])}",
                f"its trajectory blocks give {n_static} pool rows, the index {r} (rerun `lyftprep build`)",
            )
        # targets are the dataset's under every setting (a detection-noise setting included: PROTOCOL.md)
        targets, targets_avail, targets_yaw = traj.targets(
            traj.window_row(ids[:, _I["agent_row"]]), t, self.params.future_steps, bfw, float(rec["ego_yaw_rad"])
        )
        xy = agents[:, [_F["x_m"], _F["y_m"]]]
        speed = agents[:, _F["speed_mps"]].copy()
        if self._detection:
            window, pool_xy = self._noisy_window(rec, wfb, ids[:, _I["agent_row"]], ids[:, _I["track_id"]])
            if pool_xy.shape[0] == 0:  # a frame with no detections (latency's first frames): nothing points in
                pool_xy = np.zeros((1, 2), dtype=np.float32)
            ident["window"] = window  # None but for the track-based form's box vectors
            history_index = from_deltas(ident["history_index"], 1)[:a]  # stored: the window index's
            # relative to the agent's own present detection (the model never sees the true present position)
            present = history_index[:, 0] if history_index.shape[1] else np.full(a, -1, dtype=np.int32)
            ref = np.where((present >= 0)[:, None], pool_xy[np.maximum(present, 0)], xy)
            history, history_avail = compose_history(ref.astype(np.float32), pool_xy, history_index)
            speed = ident["seen"][:a, 0].copy()
        else:
            pool_xy = static_pool
            history_index = apply_identity_diff(from_deltas(arrays["history_index"], 1), ident["diff"])[:a]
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
            "agents_speed": speed,
            "agents_track_id": ids[:, _I["track_id"]].copy(),
            "agents_label": ids[:, _I["label"]].copy(),
            "agents_cell": ids[:, [_I["cell_row"], _I["cell_col"]]].copy(),
            "agents_cell_rank": ids[:, _I["cell_rank"]].copy(),
            "history": history,
            "history_avail": history_avail,
            "targets": targets,
            "targets_yaw": targets_yaw,
            "targets_avail": targets_avail,
        }
        return sample, pool_xy

    def _noisy_window(self, rec, wfb: np.ndarray, agent_rows: np.ndarray, agent_tracks: np.ndarray):
        """A detection-noise sample's window index (track-based inputs only: their box vectors; else None) and
        pool from its shard's noisy rows (lyftprep.shards.detections)."""
        table = self._detection_table(rec)
        t, scene = int(rec["frame_index"]), int(rec["scene_index"])
        bfw = self._pose[1] if wfb is self._pose[0] else invert_rigid(wfb)  # _agents_part's inverse
        if self.inputs != "trackbased":  # the history is stored: only the pool is gathered (no window index)
            return None, table.pool(scene, t, self.params.history_steps, bfw)
        return table.sample(scene, t, self.params, agent_rows, agent_tracks, bfw, boxes=True, agents=False)

    def _detection_table(self, rec):
        """The sample's shard's noisy rows (each shard's table read once)."""
        from lyftprep.shards.detections import DetectionTable

        shard = int(rec["shard_index"])
        table = self._tables.get(shard)
        if table is None:
            import polars as pl

            path = self._detection_paths[shard]
            if self._fetch is not None:
                self._fetch(path)
            try:
                columns = ["scene_index", "frame_index", "agent_row", "track_id", "track_id_true", "label_pass"]
                columns += ["x_m", "y_m"]
                df = pl.read_parquet(path, columns=columns)
            except (OSError, pl.exceptions.ComputeError) as exc:
                raise CacheError(f"cache file '{path}'", f"unreadable ({exc}); rerun `lyftprep build`") from None
            self._tables.clear()  # one shard's table at a time: shard-aware epochs read a shard's samples together
            table = self._tables[shard] = DetectionTable(df)
        return table

    def _box_vectors(self, rec, arrays: dict, ident: dict, pool_xy: np.ndarray):
        """(P, slots + 1, 2) displacement vectors per step and slot (track-based inputs only)."""
        if self._detection:
            n_boxes, n_slots, _ = (int(v) for v in ident["counts"])
            w, slot = ident["window"], ident["box_slot"][:n_boxes].astype(np.int64)
            p, ego = self.params.history_steps, arrays["ego"]
            return compose_box_vectors(p, n_slots, pool_xy, ego[:, :2], w.box_step, slot, w.box_pool, w.box_link)
        b = int(rec["n_boxes"])
        box_link = apply_identity_diff(arrays["box_link"].astype(np.int32), ident["diff"], boxes=True)[:b]
        boxes, ego = from_deltas(arrays["boxes"][:b], 0), arrays["ego"]
        p, n_slots = self.params.history_steps, int(rec["n_slots"])
        return compose_box_vectors(p, n_slots, pool_xy, ego[:, :2], boxes[:, 0], boxes[:, 1], boxes[:, 2], box_link)

    def _label_blocks(self, arrays: dict) -> tuple[np.ndarray, np.ndarray]:
        """(block numbers (n,) int32, blocks (n, 16, 16)) of a sample's label stack, from its stored bit rows
        (:mod:`lyftprep.features.label_bits`; the shard's padding cut); under a detection-noise setting its
        changed blocks put over the static ones."""
        static = tuple(arrays[k] for k in LABEL_ARRAYS)
        if CHANGED_ARRAYS[0] in arrays:  # a detection-noise setting's changed blocks, put over the static ones
            return merge_changed(static, tuple(arrays[k] for k in CHANGED_ARRAYS))
        return decode_block_list(*static)

    def _labels(self, arrays: dict, out: np.ndarray | None = None) -> np.ndarray:
        """The dense (P, H, W) label stack, composed from its blocks (into ``out`` when given)."""
        numbers, blocks = self._label_blocks(arrays)
        w, h = self.params.raster_size_px
        return from_blocks(numbers, blocks, (self.params.history_steps, h, w), out=out)

    def _occupancy_image(self, sid: int, arrays: dict, wfb: np.ndarray, tl: np.ndarray, out) -> np.ndarray:
        """Dense track-free/hybrid image: map RGB, then occupancy 0/255 (uint8 labels are composed straight into
        the image and thresholded in place)."""
        image = self._new_image(out)
        u8 = (
            arrays["label_slots"].dtype == np.uint8
            and arrays.get("changed_slots", _NO_LIGHTS[:0].view(np.uint8)).dtype == np.uint8
        )
        labels = self._labels(arrays, out=image[3:] if u8 else None)
        self._map_chw(sid, image[:3], wfb, tl)
        occupancy_u8(labels, image[3:])
        return image

    def _displacement_image(self, sid: int, arrays: dict, wfb: np.ndarray, tl: np.ndarray, vectors: np.ndarray,
                            out) -> np.ndarray:  # fmt: skip
        """Dense track-based image: map / 255, occupancy at t as 0/1, then the (dx, dy) channels."""
        image = self._new_image(out)
        labels = self._labels(arrays)
        np.multiply(self._map_into(sid, wfb, None, tl), np.float32(1 / 255), out=image[:3])
        np.not_equal(labels[0], 0, out=image[3], casting="unsafe")
        compose_displacement(labels, vectors, out=image[4:])
        return image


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
