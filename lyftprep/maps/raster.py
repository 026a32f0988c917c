"""The global map raster: the whole semantic map drawn once, world-aligned, cached as tiled zarr; crops per frame.

Why: l5kit redraws every lane and crosswalk in view for every sample (cost grows with map density). Here the
map is drawn once per (map file, world_to_ecef, raster parameters) at the crop's pixel size, north up, in l5kit's
style (:mod:`lyftprep.maps.draw`), and a frame's image is **one affine warp** (bilinear) of the tiles under it.

Traffic lights change per frame, so the base raster draws every lane line as ``LANE_NOTL`` and keeps two more
layers: ``label`` (the light groups of the controlled lane lines drawn at a pixel, 0 = none) and ``coverage``
(those lines' anti-aliased alpha ×255, after crosswalks drawn on top). A frame's packed light state
(:mod:`lyftprep.maps.lights`) gives each lit group a colour C, and :class:`lyftprep.maps.crop.MapRaster`
recolours ``base + coverage/255 · (C − LANE_NOTL)`` on the lit groups' pixels before the warp. The on-disk
layout is in ``schemas/MAP.md``.

Lanes drawn: all of them. l5kit draws the lanes whose bounds grown by half the raster diagonal (90.51 m)
contain the raster centre; every lane that reaches into the crop passes that test (a point of the lane lies in
its bounds and within half the diagonal of the centre), so the selection removes nothing the crop can show.
Measured: drawing all lanes instead of l5kit's selection changes 0 pixels on map A's 20 reference frames and on
208 frames along the dense map's route, once the colours are drawn in the order l5kit's selection gives (the
crop reproduces that order per frame; it is the only thing the selection changes).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from lyftprep.codestamp import code_stamp
from lyftprep.maps.draw import (
    CROSSWALK_RGB,
    LANE_NOTL_RGB,
    SHIFT_BITS,
    SHIFT_SCALE,
    MapGeometry,
    boundary_lines,
    crosswalk_lines_px,
    fill_lanes,
    lane_polygons_px,
)

SCHEMA = "lyftprep.map_raster"
SCHEMA_VERSION = 1
LABEL_THICKNESS_PX = 3  # the label is drawn wider than the AA line so it covers the line's whole footprint


@dataclass(frozen=True)
class RasterParams:
    """Parameters of the global raster (all of them are part of the cache key)."""

    pixel_size_m: float = 0.25  # draw at the crop's pixel size: l5kit's lines are 1 px wide at any scale
    tile_px: int = 256
    interpolation_points: int = 20
    margin_m: float = 4.0
    block_tiles: int = 8  # the builder draws blocks of block_tiles × block_tiles tiles at a time

    def to_json(self) -> dict:
        return asdict(self)


def raster_frame(bounds_m: np.ndarray, params: RasterParams) -> tuple[np.ndarray, tuple[int, int]]:
    """``global_from_world`` (3×3; column = east, row = south, pixel centres at integers) and (H, W)."""
    ps = params.pixel_size_m
    x0 = math.floor((bounds_m[0, 0] - params.margin_m) / ps) * ps
    y1 = math.ceil((bounds_m[1, 1] + params.margin_m) / ps) * ps
    width = math.ceil((bounds_m[1, 0] + params.margin_m - x0) / ps) + 1
    height = math.ceil((y1 - (bounds_m[0, 1] - params.margin_m)) / ps) + 1
    m = np.array([[1.0 / ps, 0.0, -x0 / ps], [0.0, -1.0 / ps, y1 / ps], [0.0, 0.0, 1.0]])
    return m, (height, width)


def _px_bounds(bounds_m: np.ndarray, global_from_world: np.ndarray) -> np.ndarray:
    """(n, 4) [col_min, row_min, col_max, row_max] of world bounds (the frame is axis-aligned)."""
    a = bounds_m.reshape(-1, 2, 2) @ global_from_world[:2, :2].T + global_from_world[:2, 2]
    return np.concatenate([a.min(axis=1), a.max(axis=1)], axis=1)


def _stamp_labels(label: np.ndarray, pair: list[np.ndarray], group: int) -> None:
    """Write ``group`` under a lane's two boundary lines into ``label`` (h, w, 2), keeping a displaced group.

    Channel 0 is the last controlled group drawn at a pixel (map order), channel 1 the different group it
    displaced there, if any: a boundary shared by two controlled lanes (lanes of two lights side by side) must
    take the colour of whichever of the two is lit in the frame.
    """
    h, w = label.shape[:2]
    pts = np.concatenate(pair)
    x0 = max(int(pts[:, 0].min()) // SHIFT_SCALE - LABEL_THICKNESS_PX, 0)
    y0 = max(int(pts[:, 1].min()) // SHIFT_SCALE - LABEL_THICKNESS_PX, 0)
    x1 = min(int(pts[:, 0].max()) // SHIFT_SCALE + LABEL_THICKNESS_PX + 2, w)
    y1 = min(int(pts[:, 1].max()) // SHIFT_SCALE + LABEL_THICKNESS_PX + 2, h)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    offset = np.array([x0 * SHIFT_SCALE, y0 * SHIFT_SCALE], dtype=np.int32)
    cv2.polylines(
        mask, [p - offset for p in pair], False, 1, thickness=LABEL_THICKNESS_PX, lineType=cv2.LINE_8, shift=SHIFT_BITS
    )
    sel = mask.view(bool)
    top, second = label[y0:y1, x0:x1, 0], label[y0:y1, x0:x1, 1]
    moved = sel & (top != 0) & (top != group)
    second[moved] = top[moved]
    top[sel] = group


def render_block(
    geom: MapGeometry,
    block_from_world: np.ndarray,
    shape_hw: tuple[int, int],
    lanes: np.ndarray,
    crosswalks: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw one block of the global raster: rgb (h, w, 3) uint8, coverage (h, w) uint8, label (h, w, 2) uint16."""
    h, w = shape_hw
    rgb = np.full((h, w, 3), 255, dtype=np.uint8)
    coverage = np.zeros((h, w), dtype=np.uint8)
    label = np.zeros((h, w, 2), dtype=np.uint16)
    if len(lanes):
        polys = lane_polygons_px(geom, lanes, block_from_world)
        fill_lanes(rgb, polys)
        lines = boundary_lines(polys)
        cv2.polylines(rgb, lines, False, LANE_NOTL_RGB, lineType=cv2.LINE_AA, shift=SHIFT_BITS)
        for k in np.flatnonzero(geom.lane_group[lanes]):  # map order
            pair = lines[2 * k : 2 * k + 2]
            cv2.polylines(coverage, pair, False, 255, lineType=cv2.LINE_AA, shift=SHIFT_BITS)
            _stamp_labels(label, pair, int(geom.lane_group[lanes[k]]))
    if len(crosswalks):
        cw_lines = crosswalk_lines_px(geom, crosswalks, block_from_world)
        cv2.polylines(rgb, cw_lines, True, CROSSWALK_RGB, lineType=cv2.LINE_AA, shift=SHIFT_BITS)
        if coverage.any():  # crosswalks are drawn over lane lines: what shows of a line is its alpha × (1 − theirs)
            cw_alpha = np.zeros((h, w), dtype=np.uint8)
            cv2.polylines(cw_alpha, cw_lines, True, 255, lineType=cv2.LINE_AA, shift=SHIFT_BITS)
            coverage = ((coverage.astype(np.uint16) * (255 - cw_alpha) + 127) // 255).astype(np.uint8)
    return rgb, coverage, label


def map_fingerprint(map_bytes: bytes, world_to_ecef: np.ndarray, params: RasterParams) -> str:
    """sha256 over the schema version, the map file's bytes, ``world_to_ecef``, the raster parameters and the
    rasteriser's code and libraries (:func:`~lyftprep.codestamp.code_stamp`: a new OpenCV redraws the raster)."""
    key = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "code": code_stamp("map_raster"),
        "map_sha256": hashlib.sha256(map_bytes).hexdigest(),
        "world_to_ecef": np.asarray(world_to_ecef, dtype=np.float64).tolist(),
        "params": params.to_json(),
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def build_map_raster(
    geom: MapGeometry, params: RasterParams, out_path: str | Path, extra_attrs: dict | None = None
) -> dict:
    """Draw ``geom`` block by block into a new zarr 3 group at ``out_path`` (must not exist); return build stats."""
    import zarr
    from zarr.codecs import ZstdCodec

    t0 = time.perf_counter()
    out_path = Path(out_path)
    all_bounds = np.concatenate([geom.lane_bounds, geom.crosswalk_bounds]).reshape(-1, 2, 2)
    if len(all_bounds) == 0:
        all_bounds = np.zeros((1, 2, 2))
    bounds = np.stack([all_bounds[:, 0].min(axis=0), all_bounds[:, 1].max(axis=0)])
    global_from_world, (height, width) = raster_frame(bounds, params)
    tile = params.tile_px
    nty, ntx = -(-height // tile), -(-width // tile)
    root = zarr.open_group(out_path, mode="w-", zarr_format=3)
    cfg = {"write_empty_chunks": False}
    zstd = ZstdCodec(level=3)
    z_rgb = root.create_array(
        "rgb",
        shape=(height, width, 3),
        chunks=(tile, tile, 3),
        dtype="uint8",
        fill_value=255,
        compressors=zstd,
        config=cfg,
    )
    z_cov = root.create_array(
        "coverage",
        shape=(height, width),
        chunks=(tile, tile),
        dtype="uint8",
        fill_value=0,
        compressors=zstd,
        config=cfg,
    )
    z_lab = root.create_array(
        "label",
        shape=(height, width, 2),
        chunks=(tile, tile, 2),
        dtype="uint16",
        fill_value=0,
        compressors=zstd,
        config=cfg,
    )
    tiles_rgb = np.zeros((nty, ntx), dtype=bool)
    tiles_light = np.zeros((nty, ntx), dtype=bool)
    pad_px = 3.0
    lane_px = _px_bounds(geom.lane_bounds, global_from_world) + np.array([-pad_px, -pad_px, pad_px, pad_px])
    cw_px = _px_bounds(geom.crosswalk_bounds, global_from_world) + np.array([-pad_px, -pad_px, pad_px, pad_px])
    block = tile * params.block_tiles
    n_blocks = 0
    for r0 in range(0, height, block):
        for c0 in range(0, width, block):
            r1, c1 = min(r0 + block, height), min(c0 + block, width)

            def hits(px: np.ndarray, r0=r0, c0=c0, r1=r1, c1=c1) -> np.ndarray:
                return np.flatnonzero((px[:, 2] >= c0) & (px[:, 0] < c1) & (px[:, 3] >= r0) & (px[:, 1] < r1))

            lanes, cws = hits(lane_px), hits(cw_px)
            if len(lanes) == 0 and len(cws) == 0:
                continue
            n_blocks += 1
            block_from_world = np.array([[1.0, 0.0, -c0], [0.0, 1.0, -r0], [0.0, 0.0, 1.0]]) @ global_from_world
            rgb, cov, lab = render_block(geom, block_from_world, (r1 - r0, c1 - c0), lanes, cws)
            for ty in range(r0 // tile, -(-r1 // tile)):
                for tx in range(c0 // tile, -(-c1 // tile)):
                    sl = np.s_[ty * tile - r0 : (ty + 1) * tile - r0, tx * tile - c0 : (tx + 1) * tile - c0]
                    tiles_rgb[ty, tx] = bool((rgb[sl] != 255).any())
                    tiles_light[ty, tx] = bool(cov[sl].any() or lab[sl].any())
            z_rgb[r0:r1, c0:c1] = rgb
            if cov.any() or lab.any():
                z_cov[r0:r1, c0:c1] = cov
                z_lab[r0:r1, c0:c1] = lab
    root.create_array("tiles_rgb", data=tiles_rgb)
    root.create_array("tiles_light", data=tiles_light)
    root.create_array("group_bounds_m", data=geom.group_bounds().reshape(-1, 2, 2))
    root.create_array("lane_bounds_m", data=geom.lane_bounds.reshape(-1, 2, 2))
    root.create_array("lane_group", data=geom.lane_group.astype(np.int32))
    build_s = time.perf_counter() - t0
    stats = {
        "height_px": height,
        "width_px": width,
        "tiles_total": int(nty * ntx),
        "tiles_rgb": int(tiles_rgb.sum()),
        "tiles_light": int(tiles_light.sum()),
        "blocks_drawn": n_blocks,
        "build_s": build_s,
    }
    root.attrs.update(
        {
            "schema": SCHEMA,
            "version": SCHEMA_VERSION,
            "params": params.to_json(),
            "global_from_world": global_from_world.tolist(),
            "light_groups": geom.groups.to_json(),
            "n_lanes": len(geom.lane_ids),
            "n_crosswalks": len(geom.crosswalk_xy),
            "build": stats,
            **(extra_attrs or {}),
        }
    )
    stats["bytes"] = _dir_bytes(out_path)
    return stats


def raster_name(pb_path: str | Path, world_to_ecef: np.ndarray, params: RasterParams) -> str:
    """The cache folder name of the raster of this map file (a local path or a URL), ``world_to_ecef`` and
    parameters: ``map_raster_<fingerprint>.zarr``."""
    from lyftprep.cache.paths import read_path_bytes
    from lyftprep.errors import MapError

    try:
        data = read_path_bytes(pb_path)
    except OSError as exc:
        raise MapError(f"map file '{pb_path}'", f"cannot read: {exc}") from None
    return f"map_raster_{map_fingerprint(data, world_to_ecef, params)[:24]}.zarr"


def cached_raster_path(
    pb_path: str | Path, world_to_ecef: np.ndarray, cache_dir: str | Path, params: RasterParams
) -> Path:
    """Where the raster of this map file, ``world_to_ecef`` and parameters lives under a local folder."""
    return Path(cache_dir) / raster_name(pb_path, world_to_ecef, params)


def build_raster_in(fs, prefix: str, pb_path: str | Path, world_to_ecef: np.ndarray,
                    params: RasterParams | None = None, name: str | None = None) -> str:  # fmt: skip
    """The key of the raster under ``prefix`` of a cache's storage (``fs``: a
    :class:`~lyftprep.cache.fs.CacheFS`), built first when absent or incomplete. ``name``: its
    :func:`raster_name` when the caller has it already (it reads and hashes the whole map file).

    Built like every stage output: drawn into a local staging folder, ``MANIFEST.json`` (every file's size and
    sha256) written last, then published through the storage (renamed into place on a filesystem, uploaded
    with the manifest last to an object store), so ``lyftprep verify`` can check every tile. A raster without
    a current manifest (a killed build's, or one written before rasters had manifests) is rebuilt.
    """
    from lyftprep.cache.manifest import has_fingerprint, write_folder_manifest
    from lyftprep.maps.reader import read_semantic_map

    params = params or RasterParams()
    name = name or raster_name(pb_path, world_to_ecef, params)
    key = f"{prefix}/{name}" if prefix else name
    fingerprint = name.removeprefix("map_raster_").removesuffix(".zarr")
    if has_fingerprint(fs, f"{key}/MANIFEST.json", fingerprint):
        return key
    vmap = read_semantic_map(pb_path, world_to_ecef)
    geom = MapGeometry.from_vector_map(vmap, params.interpolation_points)
    tmp = fs.staging_folder(key)
    map_file = str(pb_path).rstrip("/").rsplit("/", 1)[-1]
    stats = build_map_raster(geom, params, tmp, {"fingerprint": fingerprint, "map_file": map_file})
    write_folder_manifest(
        tmp, "map_raster", fingerprint, {"tiles_rgb": stats["tiles_rgb"], "tiles_light": stats["tiles_light"]}
    )
    fs.publish_folder(tmp, key)
    return key


def build_or_reuse(
    pb_path: str | Path, world_to_ecef: np.ndarray, cache_dir: str | Path, params: RasterParams | None = None
) -> Path:
    """The raster's path under a local folder, built first when absent or incomplete (:func:`build_raster_in`)."""
    from lyftprep.cache.fs import LocalCacheFS

    fs = LocalCacheFS(str(cache_dir), fsync=False)
    return Path(fs.path(build_raster_in(fs, "", pb_path, world_to_ecef, params)))
