"""Traffic lights painted onto a crop's source window: lit lane lines recoloured in place, without re-rendering.

Light recolouring reproduces l5kit's draw order: l5kit draws lane lines one colour at a time, in the order each
colour first appears among the lanes it selects (map order); at a pixel where the lines of several groups
meet, the colour drawn last shows. The raster keeps up to two groups per pixel (``label``) and the frame's
colour order is computed from the same lane selection l5kit makes (bounds grown by half the raster diagonal).
Lit pixels are recoloured in the window's source pixels and put back when the colours or the window change.

Per light tile, the sparse list of its controlled-line pixels is made once, when its ``coverage`` and ``label``
chunks are decoded (kept in the tile store's LRU); a window's lit pixels are gathered from those lists, never
scanned for.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from lyftprep.maps.draw import CODE_RGB, LANE_NOTL_RGB, indices_in_bounds
from lyftprep.maps.geo import inv_affine
from lyftprep.maps.lights import group_codes
from lyftprep.maps.tiles import PIXEL, TileKey, TileStore
from lyftprep.maps.windows import Window

# a lit pixel's colour change, row coverage × 4 + colour code: round(coverage/255 · (C − LANE_NOTL)), int16
_DELTA_RGB = CODE_RGB.astype(np.int32) - np.array(LANE_NOTL_RGB, dtype=np.int32)
_DELTA_LUT = ((np.arange(256, dtype=np.int32)[:, None, None] * _DELTA_RGB + 127) // 255).reshape(-1, 3).astype(np.int16)
_NEVER = np.iinfo(np.int64).max
RANK_REUSE_M = 2.0


class TileLights(NamedTuple):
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


def tile_lights(
    coverage: np.ndarray, label: np.ndarray, rgb: np.ndarray | None, row0: int, col0: int, stride: int
) -> TileLights:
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
    return TileLights(
        rows * stride + cols,
        rows,
        cols,
        top,
        low,
        colors.reshape(-1, 3).view(PIXEL).reshape(-1),
        np.ascontiguousarray(colors[:, 0]).view(PIXEL).reshape(-1),
        groups,
    )


class WindowLights(NamedTuple):
    """A window's controlled-line pixels: where they are in the window's pixel array, and what is drawn there."""

    idx: np.ndarray  # (n,) index into the window's ``px`` array
    top: np.ndarray  # (n,) intp: the last drawn group
    colors: np.ndarray  # (4 n,) "V3": pixel i's colour for code c at 4 i + c
    base: np.ndarray  # (n,) "V3": the pixels' unlit colours (what the window holds before recolouring)
    first4: np.ndarray  # (n,) intp: 4 i, pixel i's first entry in ``colors``
    groups: np.ndarray  # the groups present (> 0), ascending
    two: np.ndarray  # positions (into idx) of the pixels where two groups meet
    low: np.ndarray  # (len(two),) intp: the displaced group there


class LightPainter:
    """The recolouring state of one raster: which window's lit pixels are gathered, which are recoloured (and
    their base colours, to put back), and the cached colour order.

    ``tiles_light``: bool per tile (it has controlled lines); ``lane_bounds`` / ``lane_group``: each lane's
    bounds (m) and light group, for l5kit's lane selection; ``stride``: the mosaic's (tile pixel lists are
    addressed in it).
    """

    def __init__(
        self,
        tiles: TileStore,
        tiles_light: np.ndarray,
        n_groups: int,
        lane_bounds: np.ndarray,
        lane_group: np.ndarray,
        stride: int,
    ) -> None:
        self.tiles = tiles
        self.tiles_light = tiles_light
        self.n_groups = n_groups
        self.lane_bounds = lane_bounds
        self.lane_group = lane_group
        self.stride = stride
        self._lights_of: Window | None = None  # the window whose lit-line pixels are in _lights
        self._lights: WindowLights | None = None
        self._applied: tuple | None = None  # (pixel array, flat indices, original rgb) of the recoloured pixels
        self._applied_key: tuple | None = None
        self._rank_cache: tuple | None = None

    @property
    def painted(self) -> bool:
        """Whether some pixels are recoloured now (they must be put back when the colours go)."""
        return self._applied is not None

    def light_tiles(self, keys: list[TileKey]) -> dict[TileKey, TileLights]:
        """The sparse controlled-line pixels of light tiles (decoded from ``coverage`` and ``label`` once)."""
        store = self.tiles

        def load(want):
            cov, lab = store.decode("coverage", want), store.decode("label", want)
            rgb = store.rgb_tiles([key for key in want if store.tiles_rgb[key]])
            t, stride = store.tile_px, self.stride
            return {
                (ty, tx): tile_lights(cov[ty, tx], lab[ty, tx], rgb.get((ty, tx)), ty * t, tx * t, stride)
                for ty, tx in want
            }

        return store.cached("lights", keys, load)

    def _window_lights(self, win: Window) -> WindowLights | None:
        """The controlled-line pixels of ``win`` (gathered once per window; None: there are none)."""
        if self._lights_of is not win:
            self._lights_of, self._lights = win, self._gather(win)
        return self._lights

    def _gather(self, win: Window) -> WindowLights | None:
        """A window's controlled-line pixels, from its light tiles' lists.

        A mosaic window holds its tiles whole (their slots are placed), so their lists are taken whole: pixels
        outside the window's bounds but in its tiles' slots are recoloured and restored with the rest, and the
        warp never reads them. An assembled window holds only its bounds: the lists are cut to them.
        """
        t = self.tiles.tile_px
        ty0, ty1, tx0, tx1 = win.r0 // t, -(-win.r1 // t), win.c0 // t, -(-win.c1 // t)
        mask = self.tiles_light
        keys = [(ty, tx) for ty in range(ty0, ty1) for tx in range(tx0, tx1) if mask[ty, tx]]
        if not keys:
            return None
        tiles = list(self.light_tiles(keys).values())
        idx = np.concatenate([tl.idx for tl in tiles])
        top = np.concatenate([tl.top for tl in tiles])
        low = np.concatenate([tl.low for tl in tiles])
        colors = np.concatenate([tl.colors for tl in tiles])
        base = np.concatenate([tl.base for tl in tiles])
        seen = np.zeros(self.n_groups + 1, dtype=bool)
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
        return WindowLights(idx, top, colors, base, first4, np.flatnonzero(seen), two, low.take(two))

    def _restore(self, write: bool = True) -> None:
        """Forget the recoloured pixels, putting their base colours back first when ``write``."""
        if write and self._applied is not None:
            px, idx, orig = self._applied
            px.put(idx, orig)
        self._applied = self._applied_key = None

    def leave(self, win: Window) -> None:
        """``win`` is being replaced: a mosaic window's pixels get their base colours back (its slots may be
        handed to other tiles); an assembled window's buffer is simply reused."""
        self._restore(write=win.in_mosaic)

    def apply(self, win: Window, light_state, raster_from_world: np.ndarray, w: int, h: int) -> None:
        """Recolour the window's lit lines: ``rgb += coverage/255 · (C − LANE_NOTL)``; undo the previous frame's.

        Done on the source pixels (exact labels, no resampling), so one warp then gives the frame's image.
        Consecutive frames mostly share window and light colours: then nothing is redone.
        """
        new_key = codes = rank = None
        lights = self._window_lights(win) if light_state is not None else None
        if lights is not None:
            codes = group_codes(light_state, self.n_groups)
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
        win.px.put(lights.idx, lights.colors.take(lights.first4 + code))
        self._applied, self._applied_key = (win.px, lights.idx, lights.base), new_key

    def _color_rank(self, raster_from_world: np.ndarray, codes: np.ndarray, w: int, h: int) -> np.ndarray:
        """(4,) per colour code: l5kit's draw position (first selected lane of that colour), ``_NEVER`` if absent.

        l5kit selects the lanes whose bounds grown by half the raster diagonal contain the raster centre. The
        result is cached while the centre stays within ``RANK_REUSE_M`` and the colours do not change (the
        order changes only when the first lane of a colour enters or leaves the selection).
        """
        world_from_raster = inv_affine(raster_from_world)
        center = world_from_raster[:2, :2] @ np.array([w * 0.5, h * 0.5]) + world_from_raster[:2, 2]
        cached = self._rank_cache
        if cached is not None and cached[1] == codes.tobytes() and np.hypot(*(center - cached[0])) < RANK_REUSE_M:
            return cached[2]
        a, b = world_from_raster[0, :2]
        c, d = world_from_raster[1, :2]
        pixel_size_m = math.sqrt(abs(a * d - b * c))
        half_extent = math.hypot(w * pixel_size_m, h * pixel_size_m) / 2
        sel = indices_in_bounds(center, self.lane_bounds, half_extent)
        lane_codes = codes[self.lane_group[sel]]
        hits = lane_codes[:, None] == np.arange(len(CODE_RGB), dtype=lane_codes.dtype)  # (lanes, codes)
        rank = np.where(hits.any(axis=0), hits.argmax(axis=0), _NEVER)  # (np.unique costs ~5× more here)
        self._rank_cache = (center, codes.tobytes(), rank)
        return rank
