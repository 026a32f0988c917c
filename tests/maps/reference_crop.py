"""A frozen copy of ``lyftprep/maps/crop.py`` as of main a7a11ed (before the crop-speed work): the reference
that ``test_crop_equality.py`` compares :class:`lyftprep.maps.crop.MapRaster` with, bit for bit, and that
``benchmarks/bench_crop.py`` times as "before". Do not edit it to follow the package; it is the old behaviour.

The original module docstring follows.

Per-frame crops of a built global map raster: one affine warp, traffic lights applied without re-rendering.

:class:`MapRaster` opens a raster built by :mod:`lyftprep.maps.raster` lazily, keeps an LRU of decoded tiles
and, per layer, one assembled window around the last request (consecutive frames of a scene sample nearly the
same pixels, so most crops copy nothing). It pickles as its path and settings only: a Dask or DataLoader worker
reopens it on first use, with no state shared between processes.

Light recolouring reproduces l5kit's draw order: l5kit draws lane lines one colour at a time, in the order each
colour first appears among the lanes it selects (map order); at a pixel where the lines of several groups
meet, the colour drawn last shows. The raster keeps up to two groups per pixel (``label``) and the frame's
colour order is computed from the same lane selection l5kit makes (bounds grown by half the raster diagonal).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from lyftprep.errors import CacheError
from lyftprep.maps.draw import CODE_RGB, LANE_NOTL_RGB, indices_in_bounds
from lyftprep.maps.lights import LightGroups, LightStateEncoder, group_codes, light_state_for_frame
from lyftprep.maps.raster import SCHEMA, SCHEMA_VERSION, RasterParams, build_or_reuse

# layer -> (fill value, channels, dtype)
_LAYERS = {"rgb": (255, 3, np.uint8), "coverage": (0, 1, np.uint8), "label": (0, 2, np.uint16)}
_DELTA_RGB = CODE_RGB.astype(np.int32) - np.array(LANE_NOTL_RGB, dtype=np.int32)
_NEVER = np.iinfo(np.int64).max
RANK_REUSE_M = 2.0
# "linear" (bilinear: l5kit's anti-aliased lines at their exact sub-pixel place, slightly softened) or "nearest"
# (~2.5× cheaper warp; lines keep their AA profile but snap by up to half a pixel)
_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


class _TileCache:
    """An LRU of decoded tiles, keyed by (layer, tile row, tile col)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._d: OrderedDict[tuple[str, int, int], np.ndarray] = OrderedDict()
        self.misses = 0

    def __contains__(self, key) -> bool:
        return key in self._d

    def get(self, key) -> np.ndarray | None:
        arr = self._d.get(key)
        if arr is not None:
            self._d.move_to_end(key)
        return arr

    def put(self, key, arr: np.ndarray) -> None:
        self._d[key] = arr
        self._d.move_to_end(key)
        while len(self._d) > self.capacity:
            self._d.popitem(last=False)


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _inv_affine(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3×3 affine (closed form: ~20× cheaper than ``np.linalg.inv`` for one small matrix)."""
    a, b, c = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    d, e, f = float(m[1, 0]), float(m[1, 1]), float(m[1, 2])
    det = a * e - b * d
    return np.array(
        [[e / det, -b / det, (b * f - c * e) / det], [-d / det, a / det, (c * d - a * f) / det], [0, 0, 1.0]]
    )


def _direct_codec(array_dir: Path, tile_px: int):
    """A zstd decoder when the array's chunks can be read as plain files, else None (then zarr reads them).

    zarr's own read path costs ~1 ms per call (its async machinery); a tile file read and decoded here costs
    ~0.1 ms. Only the exact layout the builder writes qualifies (zarr v3 spec: default chunk keys with '/',
    codecs ``bytes`` (little endian) then ``zstd``, chunks of tile × tile on a local folder).
    """
    import json

    import numcodecs

    try:
        meta = json.loads((array_dir / "zarr.json").read_text())
    except (OSError, ValueError):
        return None
    codecs = meta.get("codecs", [])
    ok = (
        meta.get("chunk_key_encoding") == {"name": "default", "configuration": {"separator": "/"}}
        and meta.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape", [None])[:2] == [tile_px, tile_px]
        and len(codecs) == 2
        and codecs[0].get("name") == "bytes"
        and codecs[0].get("configuration", {}).get("endian", "little") == "little"
        and codecs[1].get("name") == "zstd"
        and not meta.get("storage_transformers")
    )
    return numcodecs.Zstd() if ok else None


class MapRaster:
    """A built global raster, opened lazily; :meth:`crop` gives a frame's (H, W, 3) uint8 RGB map image.

    Not thread-safe (it reuses buffers): give each thread or worker process its own object (unpickling one
    gives a fresh object).
    """

    def __init__(
        self, path: str | Path, cache_tiles: int = 256, window_margin_px: int = 96, interpolation: str = "linear"
    ) -> None:
        if interpolation not in _INTERPOLATION:
            raise ValueError(f"interpolation must be one of {sorted(_INTERPOLATION)}, not {interpolation!r}")
        self.path = Path(path)
        self.cache_tiles = cache_tiles
        self.window_margin_px = window_margin_px
        self.interpolation = interpolation
        self._opened = False

    def __getstate__(self) -> dict:
        return {
            "path": str(self.path),
            "cache_tiles": self.cache_tiles,
            "window_margin_px": self.window_margin_px,
            "interpolation": self.interpolation,
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    @classmethod
    def build_or_open(
        cls,
        pb_path: str | Path,
        world_to_ecef: np.ndarray,
        cache_dir: str | Path,
        params: RasterParams | None = None,
        **kwargs,
    ) -> MapRaster:
        """The cached raster of ``pb_path`` under ``cache_dir``, built first when absent."""
        return cls(build_or_reuse(pb_path, world_to_ecef, cache_dir, params), **kwargs)

    # -- opening
    def _open(self) -> None:
        import zarr

        where = f"map raster '{self.path}'"
        try:
            root = zarr.open_group(self.path, mode="r")
            attrs = dict(root.attrs)
            if attrs.get("schema") != SCHEMA or attrs.get("version") != SCHEMA_VERSION:
                raise CacheError(
                    where,
                    f"schema {attrs.get('schema')!r} v{attrs.get('version')}, expected {SCHEMA} v{SCHEMA_VERSION}",
                )
            self._arrays = {name: root[name] for name in _LAYERS}
            self._tiles_rgb = np.asarray(root["tiles_rgb"][...])
            self._tiles_light = np.asarray(root["tiles_light"][...])
            self._group_bounds = np.asarray(root["group_bounds_m"][...])
            self._lane_bounds = np.asarray(root["lane_bounds_m"][...])
            self._lane_group = np.asarray(root["lane_group"][...])
            self.params = RasterParams(**attrs["params"])
            self.groups = LightGroups.from_json(attrs["light_groups"])
        except CacheError:
            raise
        except Exception as exc:  # a missing or damaged cache folder
            raise CacheError(where, f"cannot open ({type(exc).__name__}: {exc})") from None
        self.attrs = attrs
        self._direct = {name: _direct_codec(self.path / name, self.params.tile_px) for name in _LAYERS}
        self.global_from_world = np.array(attrs["global_from_world"], dtype=np.float64)
        self.world_from_global = _inv_affine(self.global_from_world)
        self.shape_hw = tuple(self._arrays["rgb"].shape[:2])
        self._encoder = LightStateEncoder(self.groups)
        self._cache = _TileCache(self.cache_tiles)
        self._buf: dict[str, np.ndarray] = {}
        self._windows: dict[str, tuple] = {}
        self._window_gen = 0  # counts window rebuilds: recolouring state belongs to one window
        self._lights_key: int | None = None  # the window whose lit-line pixels are in _lights
        self._lights: dict | None = None
        self._applied: tuple | None = None  # (flat indices, original rgb) of the recoloured window pixels
        self._applied_key: tuple | None = None
        self._applied_window: int | None = None
        self._rank_cache: tuple | None = None
        self._opened = True

    def _ensure(self) -> None:
        if not self._opened:
            self._open()

    @property
    def n_groups(self) -> int:
        self._ensure()
        return self.groups.n_groups

    def light_state(self, scene, frame: int) -> np.ndarray:
        """The packed light state of a scene frame for this map (see :mod:`lyftprep.maps.lights`)."""
        self._ensure()
        return light_state_for_frame(self._encoder, scene, frame)

    def encode_faces(self, face_ids: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The packed light state of face ids and their ACTIVE mask."""
        self._ensure()
        return self._encoder.encode(face_ids, active)

    @property
    def tile_misses(self) -> int:
        """How many tiles were decoded so far (for benchmarks)."""
        return self._cache.misses if self._opened else 0

    # -- tiles and windows
    def _fetch(self, layer: str, mask: np.ndarray, ty0: int, ty1: int, tx0: int, tx1: int) -> None:
        """Decode the missing non-empty tiles of a tile rectangle (chunk files directly, else one zarr read)."""
        want = [
            (ty, tx)
            for ty in range(ty0, ty1)
            for tx in range(tx0, tx1)
            if mask[ty, tx] and (layer, ty, tx) not in self._cache
        ]
        if not want:
            return
        self._cache.misses += len(want)
        t = self.params.tile_px
        direct = self._direct.get(layer)
        if direct is not None:
            fill, channels, dtype = _LAYERS[layer]
            shape = (t, t, channels) if channels > 1 else (t, t)
            suffix = "/0" if channels > 1 else ""
            for ty, tx in want:
                try:
                    data = (self.path / layer / "c" / f"{ty}/{tx}{suffix}").read_bytes()
                    tile = np.frombuffer(direct.decode(data), dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)
                except FileNotFoundError:  # an all-fill chunk of a tile whose other layer is not empty
                    tile = np.full(shape, fill, dtype=dtype)
                self._cache.put((layer, ty, tx), tile)
            return
        a0, a1 = min(w[0] for w in want), max(w[0] for w in want) + 1
        b0, b1 = min(w[1] for w in want), max(w[1] for w in want) + 1
        region = np.asarray(self._arrays[layer][a0 * t : a1 * t, b0 * t : b1 * t])
        for ty, tx in want:
            piece = region[(ty - a0) * t : (ty - a0 + 1) * t, (tx - b0) * t : (tx - b0 + 1) * t]
            self._cache.put((layer, ty, tx), np.ascontiguousarray(piece))

    def _assemble(self, layer: str, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """Global pixels [r0, r1) × [c0, c1) of a layer, copied from cached tiles into the layer's buffer."""
        fill, channels, dtype = _LAYERS[layer]
        mask = self._tiles_rgb if layer == "rgb" else self._tiles_light
        t = self.params.tile_px
        ty0, ty1, tx0, tx1 = r0 // t, -(-r1 // t), c0 // t, -(-c1 // t)
        self._fetch(layer, mask, ty0, ty1, tx0, tx1)
        shape = (r1 - r0, c1 - c0, channels) if channels > 1 else (r1 - r0, c1 - c0)
        n = math.prod(shape) * np.dtype(dtype).itemsize
        buf = self._buf.get(layer)
        if buf is None or buf.nbytes < n:  # reused: a layer's new window replaces its previous one
            buf = self._buf[layer] = np.empty(max(n, 1 << 20), dtype=np.uint8)
        out = buf[:n].view(dtype).reshape(shape)
        for ty in range(ty0, ty1):
            gr0, gr1 = max(ty * t, r0), min((ty + 1) * t, r1)
            for tx in range(tx0, tx1):
                gc0, gc1 = max(tx * t, c0), min((tx + 1) * t, c1)
                dst = out[gr0 - r0 : gr1 - r0, gc0 - c0 : gc1 - c0]
                src = self._cache.get((layer, ty, tx)) if mask[ty, tx] else None
                if src is None:
                    dst[...] = fill
                else:
                    dst[...] = src[gr0 - ty * t : gr1 - ty * t, gc0 - tx * t : gc1 - tx * t]
        return out

    def _region(self, layer: str, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """Global pixels [r0, r1) × [c0, c1) of a layer: a view into its window (rebuilt, grown, on a miss)."""
        win = self._windows.get(layer)
        if win is None or not (win[0] <= r0 and r1 <= win[1] and win[2] <= c0 and c1 <= win[3]):
            height, width = self.shape_hw
            # a margin pays off when the next crop falls inside it: keep one when this request is near the
            # previous window (frames in order), not when it jumps elsewhere (random access)
            mg = self.window_margin_px
            if win is not None:
                gap = max(win[0] - r0, r1 - win[1], win[2] - c0, c1 - win[3])
                if gap > mg:
                    mg = 2
            wr0, wr1, wc0, wc1 = max(r0 - mg, 0), min(r1 + mg, height), max(c0 - mg, 0), min(c1 + mg, width)
            win = (wr0, wr1, wc0, wc1, self._assemble(layer, wr0, wr1, wc0, wc1))
            self._windows[layer] = win
            self._window_gen += 1
        wr0, _, wc0, _, arr = win
        return arr[r0 - wr0 : r1 - wr0, c0 - wc0 : c1 - wc0]

    def _source_region(self, m: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        """Global rows/cols [r0, r1) × [c0, c1) that destination pixels [x0, x1) × [y0, y1) sample (bilinear)."""
        inv = _inv_affine(m)
        xs = (x0 - 0.5, x1 - 0.5, x0 - 0.5, x1 - 0.5)
        ys = (y0 - 0.5, y0 - 0.5, y1 - 0.5, y1 - 0.5)
        gc = [inv[0, 0] * x + inv[0, 1] * y + inv[0, 2] for x, y in zip(xs, ys)]
        gr = [inv[1, 0] * x + inv[1, 1] * y + inv[1, 2] for x, y in zip(xs, ys)]
        height, width = self.shape_hw
        c0, c1 = max(math.floor(min(gc)) - 2, 0), min(math.ceil(max(gc)) + 3, width)
        r0, r1 = max(math.floor(min(gr)) - 2, 0), min(math.ceil(max(gr)) + 3, height)
        return r0, r1, c0, c1

    # -- the crop
    def crop(
        self,
        raster_from_world: np.ndarray,
        light_state: np.ndarray | None = None,
        size_px: tuple[int, int] = (512, 512),
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """The frame's semantic image (H, W, 3) uint8 RGB, l5kit's ``semantic_debug`` look.

        ``raster_from_world``: the sample's 3×3 (column, row) transform; ``light_state``: the packed state
        (``None`` or empty: no light lit); ``size_px``: (W, H); ``out``: an (H, W, 3) uint8 array to reuse.
        The raster's pixel size should equal the crop's (l5kit's lines are 1 px wide at any scale).
        """
        self._ensure()
        w, h = size_px
        raster_from_world = np.asarray(raster_from_world, dtype=np.float64)
        m = raster_from_world @ self.world_from_global  # global px -> crop px
        if out is None:
            out = np.empty((h, w, 3), dtype=np.uint8)
        r0, r1, c0, c1 = self._source_region(m, 0, 0, w, h)
        if r1 <= r0 or c1 <= c0:
            out[...] = 255
            return out
        rgb = self._region("rgb", r0, r1, c0, c1)
        lit = light_state is not None and len(light_state) > 0
        if lit or self._applied is not None:
            self._apply_lights(light_state if lit else None, raster_from_world, w, h)
        m_src = (m @ _translation(c0, r0))[:2]
        flags = _INTERPOLATION[self.interpolation]
        cv2.warpAffine(rgb, m_src, (w, h), dst=out, flags=flags, borderValue=(255, 255, 255))
        return out

    # -- traffic lights, applied to the rgb window before the warp
    def _window_lights(self) -> dict | None:
        """The controlled-line pixels of the current rgb window: flat index, both labels, coverage (once per window)."""
        wr0, wr1, wc0, wc1, _ = self._windows["rgb"]
        key = self._window_gen
        if self._lights_key == key:
            return self._lights
        self._lights_key, self._lights = key, None
        t = self.params.tile_px
        if self._tiles_light[wr0 // t : -(-wr1 // t), wc0 // t : -(-wc1 // t)].any():
            cov = self._assemble("coverage", wr0, wr1, wc0, wc1)
            pts = cv2.findNonZero(cov)
            if pts is not None:
                pts = pts.reshape(-1, 2)
                idx = pts[:, 1].astype(np.int64) * (wc1 - wc0) + pts[:, 0]
                labels = self._assemble("label", wr0, wr1, wc0, wc1).reshape(-1, 2).take(idx, axis=0)
                self._lights = {
                    "idx": idx,
                    "labels": labels,
                    "alpha": cov.reshape(-1).take(idx).astype(np.int32)[:, None],
                    "groups": np.unique(labels[labels > 0]),
                    "two": np.flatnonzero(labels[:, 1]),
                }
        return self._lights

    def _apply_lights(self, light_state, raster_from_world: np.ndarray, w: int, h: int) -> None:
        """Recolour the window's lit lines: ``rgb += coverage/255 · (C − LANE_NOTL)``; undo the previous frame's.

        Done on the source pixels (exact labels, no resampling), so one warp then gives the frame's image.
        Consecutive frames mostly share window and light colours: then nothing is redone.
        """
        rgb_flat = self._windows["rgb"][4].reshape(-1, 3)
        gen = self._window_gen
        new_key = codes = rank = None
        lights = self._window_lights() if light_state is not None else None
        if lights is not None:
            codes = group_codes(light_state, self.groups.n_groups)
            present = codes.take(lights["groups"])
            if present.any():
                rank = self._color_rank(raster_from_world, codes, w, h) if len(lights["two"]) else None
                new_key = (present.tobytes(), None if rank is None else np.argsort(rank, kind="stable").tobytes())
        if self._applied_window == gen:
            if new_key is not None and new_key == self._applied_key:
                return  # same window, same colours: already applied
            if self._applied is not None:
                idx, orig = self._applied
                rgb_flat[idx] = orig  # restore the base colours
        self._applied, self._applied_key, self._applied_window = None, None, gen
        if new_key is None:
            return
        labels = lights["labels"]
        gc = codes.take(labels)  # (n, 2) colour codes of the last drawn / displaced group (0: unlit, none)
        code = gc[:, 0]
        two = lights["two"]
        if len(two):  # where two groups' lines meet, the colour l5kit draws last wins (unlit: LANE_NOTL, code 0)
            c_top, c_low = code[two], gc[two, 1]
            code = code.copy()
            code[two] = np.where(rank.take(c_low) > rank.take(c_top), c_low, c_top)
        keep = np.flatnonzero(code)
        if not len(keep):
            return
        idx = lights["idx"].take(keep)
        orig = rgb_flat.take(idx, axis=0)
        delta = (lights["alpha"].take(keep, axis=0) * _DELTA_RGB.take(code.take(keep), axis=0) + 127) // 255
        rgb_flat[idx] = np.clip(orig.astype(np.int32) + delta, 0, 255).astype(np.uint8)
        self._applied, self._applied_key = (idx, orig), new_key

    def _color_rank(self, raster_from_world: np.ndarray, codes: np.ndarray, w: int, h: int) -> np.ndarray:
        """(4,) per colour code: l5kit's draw position (first selected lane of that colour), ``_NEVER`` if absent.

        l5kit selects the lanes whose bounds grown by half the raster diagonal contain the raster centre. The
        result is cached while the centre stays within ``RANK_REUSE_M`` and the colours do not change (the
        order changes only when the first lane of a colour enters or leaves the selection).
        """
        world_from_raster = _inv_affine(raster_from_world)
        center = world_from_raster[:2, :2] @ np.array([w * 0.5, h * 0.5]) + world_from_raster[:2, 2]
        cached = self._rank_cache
        if cached is not None and cached[1] == codes.tobytes() and np.hypot(*(center - cached[0])) < RANK_REUSE_M:
            return cached[2]
        a, b = world_from_raster[0, :2]
        c, d = world_from_raster[1, :2]
        pixel_size_m = math.sqrt(abs(a * d - b * c))
        half_extent = math.hypot(w * pixel_size_m, h * pixel_size_m) / 2
        sel = indices_in_bounds(center, self._lane_bounds, half_extent)
        lane_codes = codes[self._lane_group[sel]]
        rank = np.full(len(CODE_RGB), _NEVER, dtype=np.int64)
        uniq, first = np.unique(lane_codes, return_index=True)
        rank[uniq] = first
        self._rank_cache = (center, codes.tobytes(), rank)
        return rank
