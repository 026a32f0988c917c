"""The source pixels a crop's warp reads: one *window* of rgb pixels around the request, assembled or placed.

A window is kept while the next requests fall inside it. When windows serve several crops each (frames in
order), a new one is assembled into a contiguous buffer, which the warp then reads from cache crop after crop.
When nearly every crop needs a new window (random access), the window is a strided view of the *mosaic*, an
array of tile slots where tiles stay placed between crops, so nothing is copied: one warp reading colder memory
costs less than a copy and a warp. Both hold the same pixels, so the image does not depend on which was used.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from lyftprep.maps.tiles import PIXEL, TileStore

# The mosaic: a torus of tile slots MOSAIC_PX a side (the area whose tiles stay placed) plus an apron of
# APRON_PX, so that any window up to APRON_PX + 1 px a side is contiguous in it (a 512² crop's source region
# at any angle is ≤ 730 px). 3072² rgb pixels: 28 MB, allocated on the first random-access crop.
MOSAIC_PX = 2048
APRON_PX = 1024
_WHITE = "white"  # the owner of a mosaic slot filled with the rgb fill value (an empty tile)


class Window(NamedTuple):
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


def mosaic_stride(tile_px: int) -> int:
    """The mosaic's width in pixels (its row stride in pixels) for a tile size."""
    return (-(-MOSAIC_PX // tile_px) + -(-APRON_PX // tile_px)) * tile_px


class Mosaic:
    """rgb tiles placed side by side in one array, so that a window is a strided view of it instead of a copy.

    Slots form a torus of ``period`` × ``period`` tiles plus ``apron`` more slot rows and columns: a window whose
    tiles start at (ty0, tx0) gets tile (ty0 + i, tx0 + j) in slot (ty0 mod period + i, tx0 mod period + j),
    so a window of up to ``apron + 1`` tiles a side is contiguous wherever it starts. A slot keeps its tile (and
    records which) until a window needs that slot for another tile; placing one copies it (~20 µs for 256²).
    Invariant, kept by :class:`Windows` (its ``on_leave``): every slot holds its tile's pristine pixels whenever
    :meth:`place` runs.
    """

    def __init__(self, tile_px: int) -> None:
        self.tile_px = tile_px
        self.period = -(-MOSAIC_PX // tile_px)
        self.apron = -(-APRON_PX // tile_px)
        self.stride = mosaic_stride(tile_px)
        self.pixels = np.empty((self.stride, self.stride, 3), dtype=np.uint8)
        self.px = self.pixels.reshape(-1).view(PIXEL)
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


class Windows:
    """The current window of a raster of ``shape_hw`` pixels, and how the next one is made.

    ``on_leave(window)`` runs before a window is replaced (the light painter puts recoloured mosaic pixels back
    there, since the new window may hand their slots to other tiles).
    """

    def __init__(
        self, tiles: TileStore, shape_hw: tuple[int, int], margin_px: int, on_leave: Callable[[Window], None]
    ) -> None:
        self.tiles = tiles
        self.shape_hw = shape_hw
        self.margin_px = margin_px
        self.on_leave = on_leave
        self.mosaic: Mosaic | None = None  # allocated on the first random-access crop
        self._buf: np.ndarray | None = None  # the pixels of an assembled window
        self.current: Window | None = None
        self._uses = 0  # crops served by the current window

    def span(self, r0: int, r1: int, c0: int, c1: int) -> tuple[int, int, int, int]:
        """Tile rows [ty0, ty1) × cols [tx0, tx1) that global pixels [r0, r1) × [c0, c1) lie on."""
        t = self.tiles.tile_px
        return r0 // t, -(-r1 // t), c0 // t, -(-c1 // t)

    def window_for(self, r0: int, r1: int, c0: int, c1: int) -> Window:
        """The window holding global pixels [r0, r1) × [c0, c1): the current one, or a new one around them.

        Its bounds: a margin pays off when the next crop falls inside it, so a request near the previous window
        (frames in order) gets one, a request that jumps elsewhere gets 2 px (the recolouring state, and so the
        images, follow these bounds exactly as before). Its storage: an assembled copy when the previous window
        served several crops (frames in order: this one will too, and the warp then reads it from cache), else
        a view of the mosaic (random access: read by one warp, for which copying it first costs more).
        """
        win = self.current
        if win is not None and win.r0 <= r0 and r1 <= win.r1 and win.c0 <= c0 and c1 <= win.c1:
            self._uses += 1
            return win
        height, width = self.shape_hw
        mg = self.margin_px
        if win is not None and max(win.r0 - r0, r1 - win.r1, win.c0 - c0, c1 - win.c1) > mg:
            mg = 2
        wr0, wr1, wc0, wc1 = max(r0 - mg, 0), min(r1 + mg, height), max(c0 - mg, 0), min(c1 + mg, width)
        if win is not None:
            self.on_leave(win)  # its slots may be handed to other tiles now
        sequential = win is None or self._uses > 1
        self.current = (not sequential and self._placed(wr0, wr1, wc0, wc1)) or self._assembled(wr0, wr1, wc0, wc1)
        self._uses = 1
        return self.current

    def _placed(self, r0: int, r1: int, c0: int, c1: int) -> Window | None:
        """The window as a view of the mosaic (its tiles placed there first), or None when it does not fit."""
        ty0, ty1, tx0, tx1 = self.span(r0, r1, c0, c1)
        t = self.tiles.tile_px
        if t > APRON_PX:  # a mosaic of such tiles would be hundreds of MB
            return None
        if self.mosaic is None:
            self.mosaic = Mosaic(t)
        mosaic = self.mosaic
        if not mosaic.fits(ty1 - ty0, tx1 - tx0):
            return None
        y, x = mosaic.place(ty0, ty1, tx0, tx1, self.tiles.tiles_rgb[ty0:ty1, tx0:tx1], self.tiles.rgb_tiles)
        y, x = y + r0 - ty0 * t, x + c0 - tx0 * t  # the window's first pixel in the mosaic
        view = mosaic.pixels[y : y + r1 - r0, x : x + c1 - c0]
        offset = (y - r0) * mosaic.stride + x - c0
        return Window(r0, r1, c0, c1, view, mosaic.px, offset, mosaic.stride, True)

    def _assembled(self, r0: int, r1: int, c0: int, c1: int) -> Window:
        """The window copied from its tiles into a reused buffer."""
        t = self.tiles.tile_px
        ty0, ty1, tx0, tx1 = self.span(r0, r1, c0, c1)
        mask = self.tiles.tiles_rgb
        tiles = self.tiles.rgb_tiles([(ty, tx) for ty in range(ty0, ty1) for tx in range(tx0, tx1) if mask[ty, tx]])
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
        return Window(r0, r1, c0, c1, out, self._buf[:n].view(PIXEL), -r0 * (c1 - c0) - c0, c1 - c0, False)
