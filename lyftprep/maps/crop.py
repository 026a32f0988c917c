"""Per-frame crops of a built global map raster: one affine warp, traffic lights applied without re-rendering.

:class:`MapRaster` opens a raster built by :mod:`lyftprep.maps.raster` lazily and keeps an LRU of decoded tiles:
rgb tiles and, per light tile, the sparse list of its controlled-line pixels (made once, when its ``coverage``
and ``label`` chunks are decoded; a window's lit pixels are gathered from those lists, never scanned for). It
pickles as its path and settings only: a Dask or DataLoader worker reopens it on first use, with no state
shared between processes.

The warp reads one *window* of rgb source pixels around the request, kept while the next requests fall inside
it. When windows serve several crops each (frames in order), a new one is assembled into a contiguous buffer,
which the warp then reads from cache crop after crop. When nearly every crop needs a new window (random access),
the window is a strided view of the *mosaic*, an array of tile slots where tiles stay placed between crops, so
nothing is copied: one warp reading colder memory costs less than a copy and a warp. Both hold the same pixels,
so the image does not depend on which was used.

Light recolouring reproduces l5kit's draw order: l5kit draws lane lines one colour at a time, in the order each
colour first appears among the lanes it selects (map order); at a pixel where the lines of several groups
meet, the colour drawn last shows. The raster keeps up to two groups per pixel (``label``) and the frame's
colour order is computed from the same lane selection l5kit makes (bounds grown by half the raster diagonal).
Lit pixels are recoloured in the window's source pixels and put back when the colours or the window change.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from lyftprep.errors import CacheError
from lyftprep.maps.draw import CODE_RGB, LANE_NOTL_RGB, indices_in_bounds
from lyftprep.maps.lights import LightGroups, LightStateEncoder, group_codes, light_state_for_frame
from lyftprep.maps.raster import SCHEMA, SCHEMA_VERSION, RasterParams, build_or_reuse

# layer -> (fill value, channels, dtype)
_LAYERS = {"rgb": (255, 3, np.uint8), "coverage": (0, 1, np.uint8), "label": (0, 2, np.uint16)}
# a lit pixel's colour change, row coverage × 4 + colour code: round(coverage/255 · (C − LANE_NOTL)), int16
_DELTA_RGB = CODE_RGB.astype(np.int32) - np.array(LANE_NOTL_RGB, dtype=np.int32)
_DELTA_LUT = ((np.arange(256, dtype=np.int32)[:, None, None] * _DELTA_RGB + 127) // 255).reshape(-1, 3).astype(np.int16)
_PIXEL = np.dtype("V3")  # one rgb pixel as an opaque 3-byte item
_NEVER = np.iinfo(np.int64).max
RANK_REUSE_M = 2.0
# "linear" (bilinear: l5kit's anti-aliased lines at their exact sub-pixel place, slightly softened) or "nearest"
# (~2.5× cheaper warp; lines keep their AA profile but snap by up to half a pixel)
_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}
# The mosaic: a torus of tile slots _MOSAIC_PX a side (the area whose tiles stay placed) plus an apron of
# _APRON_PX, so that any window up to _APRON_PX + 1 px a side is contiguous in it (a 512² crop's source region
# at any angle is ≤ 730 px). 3072² rgb pixels: 28 MB, allocated on the first random-access crop.
_MOSAIC_PX = 2048
_APRON_PX = 1024
_WHITE = "white"  # the owner of a mosaic slot filled with the rgb fill value (an empty tile)


class _TileLights(NamedTuple):
    """One light tile's controlled-line pixels (coverage > 0), in global coordinates: what windows gather from.

    ``idx`` is each pixel's row × the mosaic's stride + col: a window of the mosaic holds its tiles whole and
    contiguous, so it addresses all their pixels as that plus one constant, and its gather is a concatenation.
    """

    idx: np.ndarray  # (n,) intp: global row × the mosaic's stride + global col
    rows: np.ndarray  # (n,) intp: global row (for assembled windows, which are cut to their bounds)
    cols: np.ndarray  # (n,) intp: global col
    top: np.ndarray  # (n,) intp: the group of the last controlled lane drawn there (``label`` channel 0)
    low: np.ndarray  # (n,) intp: the group it displaced, 0 if none (channel 1)
    colors: np.ndarray  # (4 n,) "V3": pixel i's rgb recoloured for colour code c at 4 i + c
    base: np.ndarray  # (n,) "V3": its unlit rgb (code 0)
    groups: np.ndarray  # the groups drawn in the tile (> 0)


def _tile_lights(
    coverage: np.ndarray, label: np.ndarray, rgb: np.ndarray | None, row0: int, col0: int, stride: int
) -> _TileLights:
    """The sparse form of a light tile's ``coverage`` (h, w) and ``label`` (h, w, 2) chunks and its ``rgb``
    (h, w, 3) base pixels (None: an all-fill rgb tile); (row0, col0): its first pixel's global position;
    ``stride``: the mosaic's.

    A lit pixel's new colour, ``clip(base + round(coverage/255 · (C − LANE_NOTL)))``, depends only on the pixel
    and its colour code, so the four candidates are computed here, once per tile, and a crop picks one by code.
    """
    flat = np.flatnonzero(coverage)
    rows, cols = np.divmod(flat, coverage.shape[1])
    labels = label.reshape(-1, 2).take(flat, axis=0).astype(np.intp)
    if rgb is None:
        base = np.full((flat.size, 3), 255, dtype=np.int16)
    else:
        base = rgb[rows, cols].astype(np.int16)
    alpha4 = coverage.reshape(-1).take(flat).astype(np.intp) * 4
    delta = _DELTA_LUT.take(alpha4[:, None] + np.arange(len(CODE_RGB)), axis=0)  # (n, 4, 3)
    colors = np.ascontiguousarray(np.clip(base[:, None, :] + delta, 0, 255).astype(np.uint8))
    top, low = labels[:, 0].copy(), labels[:, 1].copy()
    groups = np.setdiff1d(np.union1d(top, low), [0])
    rows += row0
    cols += col0
    return _TileLights(
        rows * stride + cols,
        rows,
        cols,
        top,
        low,
        colors.reshape(-1, 3).view(_PIXEL).reshape(-1),
        np.ascontiguousarray(colors[:, 0]).view(_PIXEL).reshape(-1),
        groups,
    )


class _Lights(NamedTuple):
    """A window's controlled-line pixels: where they are in the window's pixel array, and what is drawn there."""

    idx: np.ndarray  # (n,) index into the window's ``px`` array
    top: np.ndarray  # (n,) intp: the last drawn group
    colors: np.ndarray  # (4 n,) "V3": pixel i's colour for code c at 4 i + c
    base: np.ndarray  # (n,) "V3": the pixels' unlit colours (what the window holds before recolouring)
    first4: np.ndarray  # (n,) intp: 4 i, pixel i's first entry in ``colors``
    groups: np.ndarray  # the groups present (> 0), ascending
    two: np.ndarray  # positions (into idx) of the pixels where two groups meet
    low: np.ndarray  # (len(two),) intp: the displaced group there


class _Window(NamedTuple):
    """The rgb source pixels of global rows [r0, r1) × cols [c0, c1), as a view, and how to address them one by one.

    Global pixel (row, col) of the window is ``px[offset + row * stride + col]``; ``px`` is a 1-D array of 3-byte
    pixels (numpy's ``take``/``put`` on it are ~4× faster than fancy indexing an (n, 3) array).
    """

    r0: int
    r1: int
    c0: int
    c1: int
    rgb: np.ndarray  # (r1 − r0, c1 − c0, 3) uint8 view into ``px``'s memory
    px: np.ndarray  # (n,) "V3": the pixel array ``rgb`` views (recolouring writes there)
    offset: int
    stride: int
    in_mosaic: bool  # shared with later windows: recoloured pixels are put back before the window changes


class _TileCache:
    """An LRU of decoded tiles (rgb arrays, light tiles' pixel lists), keyed by (kind, tile row, tile col)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._d: OrderedDict[tuple[str, int, int], object] = OrderedDict()
        self.misses = 0

    def get(self, key):
        item = self._d.get(key)
        if item is not None:
            self._d.move_to_end(key)
        return item

    def put(self, key, item) -> None:
        self._d[key] = item
        self._d.move_to_end(key)
        while len(self._d) > self.capacity:
            self._d.popitem(last=False)


class _Mosaic:
    """rgb tiles placed side by side in one array, so that a window is a strided view of it instead of a copy.

    Slots form a torus of ``period`` × ``period`` tiles plus ``apron`` more slot rows and columns: a window whose
    tiles start at (ty0, tx0) gets tile (ty0 + i, tx0 + j) in slot (ty0 mod period + i, tx0 mod period + j),
    so a window of up to ``apron + 1`` tiles a side is contiguous wherever it starts. A slot keeps its tile (and
    records which) until a window needs that slot for another tile; placing one copies it (~20 µs for 256²).
    Invariant, kept by :class:`MapRaster`: every slot holds its tile's pristine pixels whenever :meth:`place` runs.
    """

    def __init__(self, tile_px: int) -> None:
        self.tile_px = tile_px
        self.period = -(-_MOSAIC_PX // tile_px)
        self.apron = -(-_APRON_PX // tile_px)
        self.stride = _mosaic_stride(tile_px)
        self.pixels = np.empty((self.stride, self.stride, 3), dtype=np.uint8)
        self.px = self.pixels.reshape(-1).view(_PIXEL)
        n = self.period + self.apron
        self._owner: list[list[object]] = [[None] * n for _ in range(n)]

    def fits(self, n_rows: int, n_cols: int) -> bool:
        """Whether a window spanning that many tiles a side can be placed."""
        return max(n_rows, n_cols) <= self.apron + 1

    def place(self, ty0: int, ty1: int, tx0: int, tx1: int, nonempty: np.ndarray, load) -> tuple[int, int]:
        """Put tiles [ty0, ty1) × [tx0, tx1) in their slots; returns the mosaic pixel (row, col) of (ty0, tx0).

        ``nonempty`` (ty1 − ty0, tx1 − tx0) bool: False for a tile that is all fill (white, nothing to load);
        ``load(keys)`` gives the decoded tiles of a list of (ty, tx), asked only for those not in place.
        """
        t, by, bx = self.tile_px, ty0 % self.period, tx0 % self.period
        stale = []
        for i in range(ty1 - ty0):
            owners = self._owner[by + i]
            for j in range(tx1 - tx0):
                key = (ty0 + i, tx0 + j) if nonempty[i, j] else _WHITE
                if owners[bx + j] != key:
                    stale.append((by + i, bx + j, key))
        if stale:
            tiles = load([key for _, _, key in stale if key is not _WHITE])
            for sy, sx, key in stale:
                dst = self.pixels[sy * t : (sy + 1) * t, sx * t : (sx + 1) * t]
                if key is _WHITE:
                    dst[...] = 255
                else:
                    tile = tiles[key]  # smaller than a slot at the raster's far edges (zarr path): the rest is unread
                    dst[: tile.shape[0], : tile.shape[1]] = tile
                self._owner[sy][sx] = key
        return by * t, bx * t


def _mosaic_stride(tile_px: int) -> int:
    """The mosaic's width in pixels (its row stride in pixels) for a tile size."""
    return (-(-_MOSAIC_PX // tile_px) + -(-_APRON_PX // tile_px)) * tile_px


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
        self._mosaic: _Mosaic | None = None  # allocated on the first random-access crop
        self._buf: np.ndarray | None = None  # the pixels of an assembled window
        self._win: _Window | None = None
        self._win_uses = 0  # crops served by the current window
        self._window_gen = 0  # counts window rebuilds: recolouring state belongs to one window
        self._lights_key: int | None = None  # the window whose lit-line pixels are in _lights
        self._lights: _Lights | None = None
        self._applied: tuple | None = None  # (flat indices, original rgb) of the recoloured window pixels
        self._applied_key: tuple | None = None
        self._rank_cache: tuple | None = None
        self._mosaic_stride = _mosaic_stride(self.params.tile_px)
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

    # -- tiles
    def _decode(self, layer: str, want: list[tuple[int, int]]) -> dict[tuple[int, int], np.ndarray]:
        """Decode tiles (ty, tx) of a layer: their chunk files directly, else one zarr read of their rectangle."""
        self._cache.misses += len(want)
        if not want:
            return {}
        t = self.params.tile_px
        direct = self._direct.get(layer)
        if direct is not None:
            fill, channels, dtype = _LAYERS[layer]
            shape = (t, t, channels) if channels > 1 else (t, t)
            suffix = "/0" if channels > 1 else ""
            got = {}
            for ty, tx in want:
                try:
                    data = (self.path / layer / "c" / f"{ty}/{tx}{suffix}").read_bytes()
                    tile = np.frombuffer(direct.decode(data), dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)
                except FileNotFoundError:  # an all-fill chunk of a tile whose other layer is not empty
                    tile = np.full(shape, fill, dtype=dtype)
                got[ty, tx] = tile
            return got
        a0, a1 = min(w[0] for w in want), max(w[0] for w in want) + 1
        b0, b1 = min(w[1] for w in want), max(w[1] for w in want) + 1
        region = np.asarray(self._arrays[layer][a0 * t : a1 * t, b0 * t : b1 * t])
        return {
            (ty, tx): np.ascontiguousarray(region[(ty - a0) * t : (ty - a0 + 1) * t, (tx - b0) * t : (tx - b0 + 1) * t])
            for ty, tx in want
        }

    def _cached(self, kind: str, keys: list[tuple[int, int]], load) -> dict[tuple[int, int], object]:
        """Tiles (ty, tx) of one kind from the LRU; ``load(missing keys)`` makes the others, which are cached."""
        got, want = {}, []
        for key in keys:
            item = self._cache.get((kind, *key))
            if item is None:
                want.append(key)
            else:
                got[key] = item
        if want:
            for key, item in load(want).items():
                self._cache.put((kind, *key), item)
                got[key] = item
        return got

    def _rgb_tiles(self, keys: list[tuple[int, int]]) -> dict[tuple[int, int], np.ndarray]:
        return self._cached("rgb", keys, lambda want: self._decode("rgb", want))

    def _light_tiles(self, keys: list[tuple[int, int]]) -> dict[tuple[int, int], _TileLights]:
        """The sparse controlled-line pixels of light tiles (decoded from ``coverage`` and ``label`` once)."""

        def load(want):
            cov, lab = self._decode("coverage", want), self._decode("label", want)
            rgb = self._rgb_tiles([key for key in want if self._tiles_rgb[key]])
            t, stride = self.params.tile_px, self._mosaic_stride
            return {
                (ty, tx): _tile_lights(cov[ty, tx], lab[ty, tx], rgb.get((ty, tx)), ty * t, tx * t, stride)
                for ty, tx in want
            }

        return self._cached("lights", keys, load)

    # -- windows
    def _span(self, r0: int, r1: int, c0: int, c1: int) -> tuple[int, int, int, int]:
        """Tile rows [ty0, ty1) × cols [tx0, tx1) that global pixels [r0, r1) × [c0, c1) lie on."""
        t = self.params.tile_px
        return r0 // t, -(-r1 // t), c0 // t, -(-c1 // t)

    def _window_for(self, r0: int, r1: int, c0: int, c1: int) -> _Window:
        """The window holding global pixels [r0, r1) × [c0, c1): the current one, or a new one around them.

        Its bounds: a margin pays off when the next crop falls inside it, so a request near the previous window
        (frames in order) gets one, a request that jumps elsewhere gets 2 px (the recolouring state, and so the
        images, follow these bounds exactly as before). Its storage: an assembled copy when the previous window
        served several crops (frames in order: this one will too, and the warp then reads it from cache), else
        a view of the mosaic (random access: read by one warp, for which copying it first costs more).
        """
        win = self._win
        if win is not None and win.r0 <= r0 and r1 <= win.r1 and win.c0 <= c0 and c1 <= win.c1:
            self._win_uses += 1
            return win
        height, width = self.shape_hw
        mg = self.window_margin_px
        if win is not None and max(win.r0 - r0, r1 - win.r1, win.c0 - c0, c1 - win.c1) > mg:
            mg = 2
        wr0, wr1, wc0, wc1 = max(r0 - mg, 0), min(r1 + mg, height), max(c0 - mg, 0), min(c1 + mg, width)
        self._restore(write=win is not None and win.in_mosaic)  # its slots may be handed to other tiles now
        sequential = win is None or self._win_uses > 1
        self._win = (not sequential and self._placed(wr0, wr1, wc0, wc1)) or self._assembled(wr0, wr1, wc0, wc1)
        self._win_uses = 1
        self._window_gen += 1
        return self._win

    def _placed(self, r0: int, r1: int, c0: int, c1: int) -> _Window | None:
        """The window as a view of the mosaic (its tiles placed there first), or None when it does not fit."""
        ty0, ty1, tx0, tx1 = self._span(r0, r1, c0, c1)
        if self.params.tile_px > _APRON_PX:  # a mosaic of such tiles would be hundreds of MB
            return None
        if self._mosaic is None:
            self._mosaic = _Mosaic(self.params.tile_px)
        mosaic = self._mosaic
        if not mosaic.fits(ty1 - ty0, tx1 - tx0):
            return None
        y, x = mosaic.place(ty0, ty1, tx0, tx1, self._tiles_rgb[ty0:ty1, tx0:tx1], self._rgb_tiles)
        t = self.params.tile_px
        y, x = y + r0 - ty0 * t, x + c0 - tx0 * t  # the window's first pixel in the mosaic
        view = mosaic.pixels[y : y + r1 - r0, x : x + c1 - c0]
        offset = (y - r0) * mosaic.stride + x - c0
        return _Window(r0, r1, c0, c1, view, mosaic.px, offset, mosaic.stride, True)

    def _assembled(self, r0: int, r1: int, c0: int, c1: int) -> _Window:
        """The window copied from its tiles into a reused buffer."""
        t = self.params.tile_px
        ty0, ty1, tx0, tx1 = self._span(r0, r1, c0, c1)
        mask = self._tiles_rgb
        tiles = self._rgb_tiles([(ty, tx) for ty in range(ty0, ty1) for tx in range(tx0, tx1) if mask[ty, tx]])
        n = (r1 - r0) * (c1 - c0) * 3
        if self._buf is None or self._buf.nbytes < n:
            self._buf = np.empty(max(n, 1 << 20), dtype=np.uint8)
        out = self._buf[:n].reshape(r1 - r0, c1 - c0, 3)
        for ty in range(ty0, ty1):
            gr0, gr1 = max(ty * t, r0), min((ty + 1) * t, r1)
            for tx in range(tx0, tx1):
                gc0, gc1 = max(tx * t, c0), min((tx + 1) * t, c1)
                dst = out[gr0 - r0 : gr1 - r0, gc0 - c0 : gc1 - c0]
                src = tiles.get((ty, tx))
                if src is None:
                    dst[...] = 255
                else:
                    dst[...] = src[gr0 - ty * t : gr1 - ty * t, gc0 - tx * t : gc1 - tx * t]
        return _Window(r0, r1, c0, c1, out, self._buf[:n].view(_PIXEL), -r0 * (c1 - c0) - c0, c1 - c0, False)

    def _source_region(self, m: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        """Global rows/cols [r0, r1) × [c0, c1) that destination pixels [x0, x1) × [y0, y1) sample (bilinear)."""
        (a, b, c), (d, e, f) = _inv_affine(m)[:2].tolist()  # Python floats: numpy scalars cost ~10× more here
        xs = (x0 - 0.5, x1 - 0.5, x0 - 0.5, x1 - 0.5)
        ys = (y0 - 0.5, y0 - 0.5, y1 - 0.5, y1 - 0.5)
        gc = [a * x + b * y + c for x, y in zip(xs, ys)]
        gr = [d * x + e * y + f for x, y in zip(xs, ys)]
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
        win = self._window_for(r0, r1, c0, c1)
        lit = light_state is not None and len(light_state) > 0
        if lit or self._applied is not None:
            self._apply_lights(light_state if lit else None, raster_from_world, w, h)
        rgb = win.rgb[r0 - win.r0 : r1 - win.r0, c0 - win.c0 : c1 - win.c0]
        m_src = (m @ _translation(c0, r0))[:2]
        flags = _INTERPOLATION[self.interpolation]
        cv2.warpAffine(rgb, m_src, (w, h), dst=out, flags=flags, borderValue=(255, 255, 255))
        return out

    # -- traffic lights, applied to the window's source pixels before the warp
    def _window_lights(self) -> _Lights | None:
        """The controlled-line pixels of the current window (gathered once per window; None: there are none)."""
        if self._lights_key != self._window_gen:
            self._lights_key, self._lights = self._window_gen, self._gather_lights(self._win)
        return self._lights

    def _gather_lights(self, win: _Window) -> _Lights | None:
        """A window's controlled-line pixels, from its light tiles' lists.

        A mosaic window holds its tiles whole (their slots are placed), so their lists are taken whole: pixels
        outside the window's bounds but in its tiles' slots are recoloured and restored with the rest, and the
        warp never reads them. An assembled window holds only its bounds: the lists are cut to them.
        """
        ty0, ty1, tx0, tx1 = self._span(win.r0, win.r1, win.c0, win.c1)
        mask = self._tiles_light
        keys = [(ty, tx) for ty in range(ty0, ty1) for tx in range(tx0, tx1) if mask[ty, tx]]
        if not keys:
            return None
        tiles = list(self._light_tiles(keys).values())
        idx = np.concatenate([tl.idx for tl in tiles])
        top = np.concatenate([tl.top for tl in tiles])
        low = np.concatenate([tl.low for tl in tiles])
        colors = np.concatenate([tl.colors for tl in tiles])
        base = np.concatenate([tl.base for tl in tiles])
        seen = np.zeros(self.groups.n_groups + 1, dtype=bool)
        seen[np.concatenate([tl.groups for tl in tiles])] = True
        if win.in_mosaic:
            idx += win.offset
        else:
            rows = np.concatenate([tl.rows for tl in tiles])
            cols = np.concatenate([tl.cols for tl in tiles])
            # r0 <= row < r1 as one unsigned compare of row − r0 (and the same for columns)
            inside = (rows - win.r0).view(np.uintp) < win.r1 - win.r0
            inside &= (cols - win.c0).view(np.uintp) < win.c1 - win.c0
            if not inside.any():
                return None
            idx = rows.compress(inside) * win.stride + cols.compress(inside) + win.offset
            top, low, base = top.compress(inside), low.compress(inside), base.compress(inside)
            colors = colors.reshape(-1, 4).compress(inside, axis=0).reshape(-1)
            seen[:] = False
            seen[top] = True
            seen[low] = True
            seen[0] = False
        n = idx.shape[0]
        if not n:
            return None
        two = np.flatnonzero(low)
        first4 = np.arange(0, 4 * n, 4, dtype=np.intp)
        return _Lights(idx, top, colors, base, first4, np.flatnonzero(seen), two, low.take(two))

    def _restore(self, write: bool = True) -> None:
        """Forget the recoloured pixels, putting their base colours back first when ``write``."""
        if write and self._applied is not None:
            idx, orig = self._applied
            self._win.px.put(idx, orig)
        self._applied = self._applied_key = None

    def _apply_lights(self, light_state, raster_from_world: np.ndarray, w: int, h: int) -> None:
        """Recolour the window's lit lines: ``rgb += coverage/255 · (C − LANE_NOTL)``; undo the previous frame's.

        Done on the source pixels (exact labels, no resampling), so one warp then gives the frame's image.
        Consecutive frames mostly share window and light colours: then nothing is redone.
        """
        new_key = codes = rank = None
        lights = self._window_lights() if light_state is not None else None
        if lights is not None:
            codes = group_codes(light_state, self.groups.n_groups)
            present = codes.take(lights.groups)
            if present.any():
                rank = self._color_rank(raster_from_world, codes, w, h) if len(lights.two) else None
                new_key = (present.tobytes(), None if rank is None else np.argsort(rank, kind="stable").tobytes())
        if new_key is not None and new_key == self._applied_key:
            return  # same window, same colours: already applied
        self._restore()
        if new_key is None:
            return
        code = codes.take(lights.top)  # the last drawn group's colour code (0: unlit)
        two = lights.two
        if len(two):  # where two groups' lines meet, the colour l5kit draws last wins (unlit: LANE_NOTL, code 0)
            c_top, c_low = code[two], codes.take(lights.low)
            code[two] = np.where(rank.take(c_low) > rank.take(c_top), c_low, c_top)
        # every lit-line pixel is rewritten (code 0, unlit, gives its base colour), so no selection is needed
        self._win.px.put(lights.idx, lights.colors.take(lights.first4 + code))
        self._applied, self._applied_key = (lights.idx, lights.base), new_key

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
        hits = lane_codes[:, None] == np.arange(len(CODE_RGB), dtype=lane_codes.dtype)  # (lanes, codes)
        rank = np.where(hits.any(axis=0), hits.argmax(axis=0), _NEVER)  # (np.unique costs ~5× more here)
        self._rank_cache = (center, codes.tobytes(), rank)
        return rank
