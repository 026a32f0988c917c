"""``MapRaster.crop`` is bit for bit the crop it replaced (``reference_crop.py``, a frozen copy of the old path).

Both objects are fed the same sequence of requests (the crop keeps state between calls: its window, the
applied light colours, the colour-order cache), so every sequence compares whole histories: the real scene on
map A in frame order, shuffled and in order again; a synthetic map (``lyftprep.synth``) in random order with
random poses (near and past the raster's borders), random light states and other crop sizes and scales; a
dense map with more than 255 light groups (labels that need the uint16 layer); the zarr read path; and an LRU
smaller than a window.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lyftprep.io import open_store
from lyftprep.maps import crop as crop_module
from lyftprep.maps.crop import MapRaster
from lyftprep.maps.dense import generate_dense_map, light_cycle_faces
from lyftprep.maps.raster import RasterParams, build_or_reuse
from lyftprep.maps.writer import write_semantic_map
from lyftprep.synth import generate_dataset
from tests.maps import reference_crop

INTERPOLATIONS = ("nearest", "linear")


def raster_from_world(xy, yaw: float, px_per_m: float = 4.0, size_px=(512, 512)) -> np.ndarray:
    """l5kit's raster_from_world for an ego at ``xy`` heading ``yaw`` (centred, y up)."""
    w, h = size_px
    c, s = np.cos(yaw), np.sin(yaw)
    world_from_ego = np.array([[c, -s, xy[0]], [s, c, xy[1]], [0.0, 0.0, 1.0]])
    raster_from_ego = np.array([[px_per_m, 0.0, w / 2], [0.0, -px_per_m, h / 2], [0.0, 0.0, 1.0]])
    return raster_from_ego @ np.linalg.inv(world_from_ego)


def assert_same_crops(path: Path, requests: list[tuple], interpolation: str, **kwargs) -> bool:
    """Crop every request ``(raster_from_world, light_state, size_px)`` with both implementations, in order;
    returns whether the new one used its mosaic (the random-access path)."""
    ref = reference_crop.MapRaster(path, interpolation=interpolation, **kwargs)
    new = MapRaster(path, interpolation=interpolation, **kwargs)
    buffers: dict[tuple, np.ndarray] = {}
    for i, (rfw, state, size) in enumerate(requests):
        want = ref.crop(rfw, state, size_px=size)
        out = buffers.setdefault(size, np.empty((size[1], size[0], 3), dtype=np.uint8)) if i % 2 else None
        got = new.crop(rfw, state, size_px=size, out=out)
        if not np.array_equal(got, want):
            bad = np.argwhere((got != want).any(axis=-1))
            pytest.fail(f"request {i} (size {size}): {len(bad)} pixels differ, first at (row, col) {bad[0].tolist()}")
    return new._mosaic is not None


def random_state(rng: np.random.Generator, n_groups: int) -> np.ndarray | None:
    """No light (None or empty) or a random set of lit groups, each RED, GREEN or YELLOW."""
    kind = rng.integers(4)
    if kind == 0:
        return None
    if kind == 1:
        return np.zeros(0, dtype=np.int32)
    groups = rng.choice(np.arange(1, n_groups + 1), size=min(n_groups, int(rng.integers(1, 40))), replace=False)
    return np.sort(groups * 4 + rng.integers(1, 4, size=len(groups))).astype(np.int32)


# -- map A and the real scene
@pytest.fixture(scope="module")
def map_a_raster(map_a_dir, world_to_ecef, tmp_path_factory) -> MapRaster:
    return MapRaster.build_or_open(map_a_dir / "map_a.pb", world_to_ecef, tmp_path_factory.mktemp("cache"))


@pytest.mark.realdata
@pytest.mark.parametrize("interpolation", INTERPOLATIONS)
def test_real_scene_on_map_a_in_order_and_shuffled(map_a_raster, real_scene, interpolation):
    n = len(real_scene.timestamp_ns)
    frames = np.arange(n)
    shuffled = np.random.default_rng(7).permutation(n)
    order = np.concatenate([frames, shuffled, frames[::-1][:60]])
    requests = [
        (
            raster_from_world(real_scene.ego_translation_m[f, :2], float(real_scene.ego_yaw_rad[f])),
            map_a_raster.light_state(real_scene, int(f)),
            (512, 512),
        )
        for f in order
    ]
    assert sum(len(s) > 0 for _, s, _ in requests) > len(requests) // 4  # real lights are lit in many frames
    assert assert_same_crops(map_a_raster.path, requests, interpolation)  # shuffled: the random-access path


# -- a synthetic map with traffic lights
@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("synth")
    paths = generate_dataset(out, n_scenes=1, seed=3, n_frames=60)
    w2e = np.array(json.loads(paths["meta"].read_text())["world_to_ecef"])
    raster = MapRaster.build_or_open(paths["map"], w2e, out / "cache")
    return {"raster": raster, "scene": open_store(paths["scenes"]).read_scene(0), "map": paths["map"], "w2e": w2e}


def synth_requests(raster: MapRaster, scene, seed: int) -> list[tuple]:
    """Scene frames (in order, then shuffled) and random poses all over the raster and past its borders."""
    rng = np.random.default_rng(seed)
    raster._ensure()
    n = len(scene.timestamp_ns)
    frames = np.concatenate([np.arange(n), rng.permutation(n)])
    requests = [
        (
            raster_from_world(scene.ego_translation_m[f, :2], float(scene.ego_yaw_rad[f])),
            raster.light_state(scene, int(f)),
            (512, 512),
        )
        for f in frames
    ]
    height, width = raster.shape_hw
    light_rows, light_cols = np.nonzero(raster._tiles_light)
    t = raster.params.tile_px
    for k in range(240):
        if k % 3 == 0:  # on a light tile, so that random light states recolour something
            j = rng.integers(len(light_rows))
            col, row = (light_cols[j] + rng.random()) * t, (light_rows[j] + rng.random()) * t
        else:  # anywhere, up to a crop's width past the borders
            col, row = rng.uniform(-400, width + 400), rng.uniform(-400, height + 400)
        xy = (raster.world_from_global @ np.array([col, row, 1.0]))[:2]
        px_per_m, size = (4.0, (512, 512)) if k % 8 else ((1.0, (640, 384)) if k % 16 else (8.0, (200, 300)))
        rfw = raster_from_world(xy, float(rng.uniform(-np.pi, np.pi)), px_per_m, size)
        requests.append((rfw, random_state(rng, raster.n_groups), size))
        if k % 10 == 0:  # a few consecutive frames from there (windows reused, colours kept or changed)
            for step in range(1, 4):
                rfw = raster_from_world(xy + 0.7 * step, float(step * 0.05), px_per_m, size)
                requests.append((rfw, requests[-1][1] if step % 2 else random_state(rng, raster.n_groups), size))
    return requests


@pytest.mark.parametrize("interpolation", INTERPOLATIONS)
def test_synthetic_map_random_poses_and_lights(synth, interpolation):
    requests = synth_requests(synth["raster"], synth["scene"], seed=11)
    assert assert_same_crops(synth["raster"].path, requests, interpolation)


@pytest.mark.parametrize("tile_px", [128, 2048])
def test_synthetic_map_other_tile_sizes(synth, tile_px, tmp_path):
    """Smaller tiles (more of them per window and in the mosaic) and tiles too large for a mosaic. The LRU holds
    every tile: a zoomed-out window of 128² tiles needs more than the default, which the reference mishandles."""
    path = build_or_reuse(synth["map"], synth["w2e"], tmp_path, RasterParams(tile_px=tile_px))
    requests = synth_requests(MapRaster(path), synth["scene"], seed=14)[::2]
    assert assert_same_crops(path, requests, "nearest", cache_tiles=4096) == (tile_px <= 1024)


def test_synthetic_map_through_zarr_reads(synth, monkeypatch):
    """The zarr read path (chunks not read as files, edge tiles clipped to the raster)."""
    monkeypatch.setattr(crop_module, "_direct_codec", lambda *a: None)
    assert_same_crops(synth["raster"].path, synth_requests(synth["raster"], synth["scene"], seed=12)[::2], "nearest")


def test_a_cache_smaller_than_a_window_changes_nothing(synth):
    """Tiles evicted from the LRU (even within one window) are decoded again, never lost. (The reference is not
    compared here: with an LRU smaller than its three layers' windows it loses tiles it has just decoded.)"""
    requests = synth_requests(synth["raster"], synth["scene"], seed=13)[::3]
    big, small = MapRaster(synth["raster"].path), MapRaster(synth["raster"].path, cache_tiles=3)
    for i, (rfw, state, size) in enumerate(requests):
        assert np.array_equal(small.crop(rfw, state, size), big.crop(rfw, state, size)), i


# -- a dense map with more than 255 light groups
def labels_under(raster: MapRaster, rfw: np.ndarray, size=(512, 512)) -> np.ndarray:
    """The ``label`` layer under a crop's source region."""
    import zarr

    r0, r1, c0, c1 = raster._source_region(rfw @ raster.world_from_global, 0, 0, *size)
    return np.asarray(zarr.open_array(raster.path / "label", mode="r")[r0:r1, c0:c1])


def test_dense_map_labels_past_255(tmp_path):
    w2e = np.eye(4)
    dense = generate_dense_map(w2e, n_elements=6600, seed=5)
    raster = MapRaster.build_or_open(write_semantic_map(tmp_path / "dense.pb", dense.vmap), w2e, tmp_path / "c")
    assert raster.n_groups > 255
    route = np.arange(len(dense.route_xy_m) - 700, len(dense.route_xy_m) - 20, 7)  # the route's end: groups > 255
    xy, yaw = dense.route_xy_m[route], dense.route_yaw_rad[route]
    faces = light_cycle_faces(dense, xy, period_frames=20, seen_radius_m=None)
    states = [raster.encode_faces(f, np.ones(len(f), dtype=bool)) for f in faces]
    order = np.concatenate([np.arange(len(route)), np.random.default_rng(3).permutation(len(route))])
    requests = [(raster_from_world(xy[k], float(yaw[k])), states[k], (512, 512)) for k in order]
    assert max(labels_under(raster, rfw).max() for rfw, _, _ in requests) > 255  # only the uint16 layer holds them
    for interpolation in INTERPOLATIONS:
        assert_same_crops(raster.path, requests, interpolation)
