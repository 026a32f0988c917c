"""A built raster's tiles, decoded on demand and kept in an LRU: what the crop's windows and light painting read.

:class:`TileStore` owns how a tile comes off disk (its chunk file read and zstd-decoded directly when the array
has the exact layout the builder writes, else one zarr read) and the LRU of decoded items, keyed by
(kind, tile row, tile col): rgb tiles, and whatever else a caller derives from a tile once (the light painter's
per-tile pixel lists). An item evicted is decoded again when asked for, never lost.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np

# layer -> (fill value, channels, dtype)
LAYERS = {"rgb": (255, 3, np.uint8), "coverage": (0, 1, np.uint8), "label": (0, 2, np.uint16)}
PIXEL = np.dtype("V3")  # one rgb pixel as an opaque 3-byte item

TileKey = tuple[int, int]


def direct_codec(array_dir: Path, tile_px: int):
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


class TileCache:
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


class TileStore:
    """The tiles of one opened raster: ``arrays`` (layer -> zarr array), ``direct`` (layer -> codec or None, see
    :func:`direct_codec`), ``tiles_rgb`` (bool per tile: its rgb is not all fill), an LRU of ``cache_tiles``."""

    def __init__(self, path: Path, tile_px: int, arrays: dict, direct: dict, tiles_rgb: np.ndarray, cache_tiles: int):
        self.path = path
        self.tile_px = tile_px
        self.arrays = arrays
        self.direct = direct
        self.tiles_rgb = tiles_rgb
        self.cache = TileCache(cache_tiles)

    @property
    def misses(self) -> int:
        return self.cache.misses

    def decode(self, layer: str, want: list[TileKey]) -> dict[TileKey, np.ndarray]:
        """Decode tiles (ty, tx) of a layer: their chunk files directly, else one zarr read of their rectangle."""
        self.cache.misses += len(want)
        if not want:
            return {}
        t = self.tile_px
        direct = self.direct.get(layer)
        if direct is not None:
            fill, channels, dtype = LAYERS[layer]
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
        region = np.asarray(self.arrays[layer][a0 * t : a1 * t, b0 * t : b1 * t])
        return {
            (ty, tx): np.ascontiguousarray(region[(ty - a0) * t : (ty - a0 + 1) * t, (tx - b0) * t : (tx - b0 + 1) * t])
            for ty, tx in want
        }

    def cached(self, kind: str, keys: list[TileKey], load: Callable[[list[TileKey]], dict]) -> dict[TileKey, object]:
        """Tiles (ty, tx) of one kind from the LRU; ``load(missing keys)`` makes the others, which are cached."""
        got, want = {}, []
        for key in keys:
            item = self.cache.get((kind, *key))
            if item is None:
                want.append(key)
            else:
                got[key] = item
        if want:
            for key, item in load(want).items():
                self.cache.put((kind, *key), item)
                got[key] = item
        return got

    def rgb_tiles(self, keys: list[TileKey]) -> dict[TileKey, np.ndarray]:
        return self.cached("rgb", keys, lambda want: self.decode("rgb", want))
