"""The global raster and its crops against l5kit's semantic rasters (map A and a map the code was not tuned on)."""

from __future__ import annotations

import multiprocessing as mp
import pickle
from pathlib import Path

import numpy as np
import pytest

from lyftprep.errors import CacheError
from lyftprep.maps.crop import MapRaster
from lyftprep.maps.dense import generate_dense_map, light_cycle_faces
from lyftprep.maps.draw import MapGeometry, render_direct
from lyftprep.maps.lights import LightStateEncoder, group_codes
from lyftprep.maps.raster import RasterParams, cached_raster_path
from lyftprep.maps.reader import read_meta, read_semantic_map
from lyftprep.maps.writer import write_semantic_map

DATA = Path(__file__).parent / "data"
WITHIN = 40  # per channel
MIN_WITHIN_FRAC = 0.95
MIN_IOU = 0.9


def agreement(got: np.ndarray, want: np.ndarray) -> tuple[float, float]:
    """(fraction of pixels within 40 on every channel, IoU of the non-white pixels)."""
    within = (np.abs(got.astype(np.int16) - want.astype(np.int16)).max(axis=-1) <= WITHIN).mean()
    a, b = (got != 255).any(axis=-1), (want != 255).any(axis=-1)
    return float(within), float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def raster_a(map_a_dir, world_to_ecef, tmp_path_factory):
    return MapRaster.build_or_open(map_a_dir / "map_a.pb", world_to_ecef, tmp_path_factory.mktemp("cache"))


def _states(encoder, active_face_ids):
    return [encoder.encode(a, a != "") for a in active_face_ids]


def test_direct_render_is_l5kit_bit_for_bit(map_a, map_a_ref):
    geom = MapGeometry.from_vector_map(map_a)
    np.testing.assert_allclose(geom.left_xy, map_a_ref["lane_left_interp"][:, :, :2], atol=1e-6)
    np.testing.assert_allclose(geom.right_xy, map_a_ref["lane_right_interp"][:, :, :2], atol=1e-6)
    enc = LightStateEncoder(geom.groups)
    ref = map_a_ref["semantic_image_u8"].transpose(0, 2, 3, 1)
    for i, state in enumerate(_states(enc, map_a_ref["active_face_ids"])):
        img = render_direct(geom, map_a_ref["raster_from_world"][i], group_codes(state, geom.groups.n_groups))
        np.testing.assert_array_equal(img, ref[i], err_msg=f"reference frame {i}")


def test_light_state_matches_lane_colours(map_a, map_a_ref):
    geom = MapGeometry.from_vector_map(map_a)
    enc = LightStateEncoder(geom.groups)
    names = np.array(["LANE_NOTL", "RED", "GREEN", "YELLOW"])
    for i, state in enumerate(_states(enc, map_a_ref["active_face_ids"])):
        codes = group_codes(state, geom.groups.n_groups)
        assert names[codes[geom.lane_group]].tolist() == map_a_ref["lane_color"][i].tolist()


def test_scene_frames_give_the_reference_light_state(real_scene, raster_a, map_a_ref):
    for i, frame in enumerate(map_a_ref["frame_index"]):
        a = map_a_ref["active_face_ids"][i]
        np.testing.assert_array_equal(raster_a.light_state(real_scene, int(frame)), raster_a.encode_faces(a, a != ""))


def test_crops_agree_with_l5kit_on_map_a(raster_a, map_a_ref):
    ref = map_a_ref["semantic_image_u8"].transpose(0, 2, 3, 1)
    states = [raster_a.encode_faces(a, a != "") for a in map_a_ref["active_face_ids"]]
    results = []
    for i, state in enumerate(states):
        crop = raster_a.crop(map_a_ref["raster_from_world"][i], state)
        assert crop.shape == (512, 512, 3) and crop.dtype == np.uint8
        results.append(agreement(crop, ref[i]))
    within, iou = np.array(results).T
    assert within.min() >= MIN_WITHIN_FRAC, within
    assert iou.min() >= MIN_IOU, iou
    # measured (l5kit 1.5.0 map A, 20 frames): within-40 0.984-0.992, IoU 0.986-0.992


def test_light_state_reaches_the_image(raster_a, map_a, map_a_ref):
    """On the pixels l5kit's lights recolour, the crop with the frame's state is much closer than without."""
    geom = MapGeometry.from_vector_map(map_a)
    no_light = np.zeros(geom.groups.n_groups + 1, dtype=np.uint8)
    ref = map_a_ref["semantic_image_u8"].transpose(0, 2, 3, 1)
    for i in (0, 2, 5, 17):
        rfw = map_a_ref["raster_from_world"][i]
        lit_px = (render_direct(geom, rfw, no_light) != ref[i]).any(axis=-1)
        assert lit_px.sum() > 100
        a = map_a_ref["active_face_ids"][i]
        with_state = raster_a.crop(rfw, raster_a.encode_faces(a, a != ""))
        without = raster_a.crop(rfw, None)
        err_with = np.abs(with_state.astype(int) - ref[i])[lit_px].mean()
        err_without = np.abs(without.astype(int) - ref[i])[lit_px].mean()
        assert err_with < 0.45 * err_without, (i, err_with, err_without)


def test_crops_agree_with_l5kit_on_an_unseen_map(tmp_path):
    """A map generated with other parameters; l5kit 1.5.0 images made once (tests/maps/make_unseen_reference.py)."""
    w2e = read_meta(DATA / "unseen_meta.json")
    ref = np.load(DATA / "unseen_l5kit.npz")
    geom = MapGeometry.from_vector_map(read_semantic_map(DATA / "unseen_map.pb", w2e))
    raster = MapRaster.build_or_open(DATA / "unseen_map.pb", w2e, tmp_path)
    enc = LightStateEncoder(geom.groups)
    for i, a in enumerate(ref["active_face_ids"]):
        state = enc.encode(a, a != "")
        assert len(state) > 0
        want = ref["semantic_image_u8"][i]
        rfw = ref["raster_from_world"][i]
        np.testing.assert_array_equal(render_direct(geom, rfw, group_codes(state, geom.groups.n_groups)), want)
        within, iou = agreement(raster.crop(rfw, state), want)
        assert within >= MIN_WITHIN_FRAC and iou >= MIN_IOU, (i, within, iou)


def test_crops_agree_with_direct_rendering_on_a_generated_map(tmp_path):
    """Another generated city (curved junction lanes, two lights per approach), consecutive frames."""
    w2e = np.array(
        [
            [0.846617444, 0.323463078, -0.422623402, -2698767.44],
            [-0.532201938, 0.514559352, -0.672301845, -4293151.58],
            [-3.05311332e-16, 0.794103464, 0.6077826, 3855164.76],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    dense = generate_dense_map(w2e, n_elements=700, seed=11, block_m=110.0, rotation_rad=-0.6)
    pb = write_semantic_map(tmp_path / "m.pb", dense.vmap)
    geom = MapGeometry.from_vector_map(read_semantic_map(pb, w2e))
    raster = MapRaster.build_or_open(pb, w2e, tmp_path / "cache")
    idx = np.arange(20, len(dense.route_xy_m) - 20, 37)[:12]
    faces = light_cycle_faces(dense, dense.route_xy_m[idx], period_frames=5)
    for k, i in enumerate(idx):
        c, s = np.cos(dense.route_yaw_rad[i]), np.sin(dense.route_yaw_rad[i])
        x, y = dense.route_xy_m[i]
        rfw = np.array([[4.0, 0, 256], [0, -4.0, 256], [0, 0, 1]]) @ np.linalg.inv(
            np.array([[c, -s, x], [s, c, y], [0, 0, 1]])
        )
        state = raster.encode_faces(faces[k], np.ones(len(faces[k]), dtype=bool))
        want = render_direct(geom, rfw, group_codes(state, geom.groups.n_groups))
        within, iou = agreement(raster.crop(rfw, state), want)
        assert within >= MIN_WITHIN_FRAC and iou >= MIN_IOU, (int(i), within, iou)


def test_cache_is_keyed_by_map_bytes_and_params(map_a_dir, world_to_ecef, tmp_path):
    pb = map_a_dir / "map_a.pb"
    p1 = cached_raster_path(pb, world_to_ecef, tmp_path, RasterParams())
    assert p1 == cached_raster_path(pb, world_to_ecef, tmp_path, RasterParams())
    assert p1 != cached_raster_path(pb, world_to_ecef, tmp_path, RasterParams(pixel_size_m=0.5))
    assert p1 != cached_raster_path(pb, world_to_ecef + 1e-3, tmp_path, RasterParams())
    other = tmp_path / "other.pb"
    other.write_bytes(pb.read_bytes() + b"\x12\x00")  # one more (empty) element: other bytes
    assert p1 != cached_raster_path(other, world_to_ecef, tmp_path, RasterParams())
    r1 = MapRaster.build_or_open(pb, world_to_ecef, tmp_path)
    mtime = (r1.path / "zarr.json").stat().st_mtime_ns
    r2 = MapRaster.build_or_open(pb, world_to_ecef, tmp_path)
    assert r2.path == r1.path and (r2.path / "zarr.json").stat().st_mtime_ns == mtime  # reused, not rebuilt


def test_only_non_empty_tiles_are_stored(raster_a):
    raster_a.crop(np.eye(3))
    n_rgb_chunks = sum(1 for p in (raster_a.path / "rgb" / "c").rglob("*") if p.is_file())
    assert n_rgb_chunks == int(raster_a._tiles_rgb.sum()) < raster_a._tiles_rgb.size
    assert raster_a.attrs["build"]["tiles_rgb"] == n_rgb_chunks


def _crop_in_child(raster_bytes: bytes, rfw: np.ndarray, state: np.ndarray) -> np.ndarray:
    return pickle.loads(raster_bytes).crop(rfw, state)


def test_picklable_and_reopens_in_another_process(raster_a, map_a_ref):
    rfw = map_a_ref["raster_from_world"][3]
    a = map_a_ref["active_face_ids"][3]
    state = raster_a.encode_faces(a, a != "")
    blob = pickle.dumps(raster_a)
    assert len(blob) < 1000  # path and settings only, no tiles
    with mp.get_context("spawn").Pool(1) as pool:
        child = pool.apply(_crop_in_child, (blob, rfw, state))
    np.testing.assert_array_equal(child, raster_a.crop(rfw, state))


def test_crop_far_from_the_map_is_white_and_sizes_are_configurable(raster_a, map_a_ref):
    far = np.array([[4.0, 0, 256 - 4e6], [0, -4.0, 256], [0, 0, 1]])
    assert (raster_a.crop(far) == 255).all()
    rfw = map_a_ref["raster_from_world"][4]
    small = raster_a.crop(np.diag([0.5, 0.5, 1.0]) @ rfw, size_px=(256, 128))
    assert small.shape == (128, 256, 3)
    assert (small != 255).any()


def test_repeated_and_interleaved_crops_are_consistent(raster_a, map_a_ref):
    """The window and recolouring caches never leak one frame's lights into another."""
    rfws, actives = map_a_ref["raster_from_world"], map_a_ref["active_face_ids"]
    states = [raster_a.encode_faces(a, a != "") for a in actives]
    first = [raster_a.crop(rfws[i], states[i]).copy() for i in range(len(rfws))]
    fresh = MapRaster(raster_a.path)
    for i in [5, 5, 12, 0, 0, 3, 19, 2, 2, 8]:
        np.testing.assert_array_equal(fresh.crop(rfws[i], states[i]), first[i], err_msg=f"frame {i}")
    np.testing.assert_array_equal(fresh.crop(rfws[2], None), MapRaster(raster_a.path).crop(rfws[2], None))


def test_bad_cache_folder_is_a_cache_error(tmp_path):
    (tmp_path / "x.zarr").mkdir()
    with pytest.raises(CacheError, match=r"x\.zarr"):
        MapRaster(tmp_path / "x.zarr").crop(np.eye(3))
