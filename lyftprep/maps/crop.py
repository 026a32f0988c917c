"""Per-frame crops of a built global map raster: one affine warp, traffic lights applied without re-rendering.

:class:`MapRaster` opens a raster built by :mod:`lyftprep.maps.raster` lazily and puts together the three parts
a crop needs, each owning its own state: the tiles (:mod:`lyftprep.maps.tiles`: decoding and the LRU of decoded
tiles), the window of source pixels the warp reads (:mod:`lyftprep.maps.windows`: assembled, or a view of the
mosaic) and the traffic-light painting on that window (:mod:`lyftprep.maps.paint`: l5kit's colours and draw
order). It pickles as its path and settings only: a Dask or DataLoader worker reopens it on first use, with no
state shared between processes.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from lyftprep.errors import CacheError
from lyftprep.maps.geo import inv_affine
from lyftprep.maps.lights import LightGroups, LightStateEncoder, light_state_for_frame
from lyftprep.maps.paint import LightPainter
from lyftprep.maps.raster import SCHEMA, SCHEMA_VERSION, RasterParams, build_or_reuse
from lyftprep.maps.tiles import LAYERS, TileStore
from lyftprep.maps.tiles import direct_codec as _direct_codec  # looked up here at open (tests replace it)
from lyftprep.maps.windows import Mosaic, Windows, mosaic_stride

# "linear" (bilinear: l5kit's anti-aliased lines at their exact sub-pixel place, slightly softened) or "nearest"
# (~2.5× cheaper warp; lines keep their AA profile but snap by up to half a pixel)
_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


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
            arrays = {name: root[name] for name in LAYERS}
            tiles_rgb = np.asarray(root["tiles_rgb"][...])
            tiles_light = np.asarray(root["tiles_light"][...])
            lane_bounds = np.asarray(root["lane_bounds_m"][...])
            lane_group = np.asarray(root["lane_group"][...])
            self.params = RasterParams(**attrs["params"])
            self.groups = LightGroups.from_json(attrs["light_groups"])
        except CacheError:
            raise
        except Exception as exc:  # a missing or damaged cache folder
            raise CacheError(where, f"cannot open ({type(exc).__name__}: {exc})") from None
        self.attrs = attrs
        t = self.params.tile_px
        direct = {name: _direct_codec(self.path / name, t) for name in LAYERS}
        self.global_from_world = np.array(attrs["global_from_world"], dtype=np.float64)
        self.world_from_global = inv_affine(self.global_from_world)
        self.shape_hw = tuple(arrays["rgb"].shape[:2])
        self._encoder = LightStateEncoder(self.groups)
        self._tiles_rgb, self._tiles_light = tiles_rgb, tiles_light  # bool per tile: not all fill / has lit lines
        self._tiles = TileStore(self.path, t, arrays, direct, tiles_rgb, self.cache_tiles)
        self._painter = LightPainter(
            self._tiles, tiles_light, self.groups.n_groups, lane_bounds, lane_group, mosaic_stride(t)
        )
        self._windows = Windows(self._tiles, self.shape_hw, self.window_margin_px, on_leave=self._painter.leave)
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
        return self._tiles.misses if self._opened else 0

    @property
    def _mosaic(self) -> Mosaic | None:
        """The mosaic, once a random-access crop has allocated it."""
        return self._windows.mosaic if self._opened else None

    def _source_region(self, m: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> tuple[int, int, int, int]:
        """Global rows/cols [r0, r1) × [c0, c1) that destination pixels [x0, x1) × [y0, y1) sample (bilinear)."""
        (a, b, c), (d, e, f) = inv_affine(m)[:2].tolist()  # Python floats: numpy scalars cost ~10× more here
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
        win = self._windows.window_for(r0, r1, c0, c1)
        lit = light_state is not None and len(light_state) > 0
        if lit or self._painter.painted:
            self._painter.apply(win, light_state if lit else None, raster_from_world, w, h)
        rgb = win.rgb[r0 - win.r0 : r1 - win.r0, c0 - win.c0 : c1 - win.c0]
        m_src = (m @ _translation(c0, r0))[:2]
        flags = _INTERPOLATION[self.interpolation]
        cv2.warpAffine(rgb, m_src, (w, h), dst=out, flags=flags, borderValue=(255, 255, 255))
        return out
