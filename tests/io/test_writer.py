"""Writer round trips: lossless for every field, and the real scene rewritten reads back identical."""

from __future__ import annotations

import json

import numpy as np

from lyftprep.io import open_store, write_store
from lyftprep.io.writer import scenes_to_arrays
from tests.factories import make_scene


def _scene_fields_equal(a, b):
    for name in a.__dataclass_fields__:
        if name == "_cache":
            continue
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype, name
            np.testing.assert_array_equal(va, vb, err_msg=name)
        else:
            assert va == vb, name


def test_round_trip_synthetic_scenes(tmp_path):
    scenes = [make_scene(seed=i, scene_index=i, drop_prob=0.2) for i in range(3)]
    path = write_store(tmp_path / "s.zarr", scenes_to_arrays(scenes))
    store = open_store(path)
    assert store.n_scenes == 3
    for s in scenes:
        back = store.read_scene(s.scene_index)
        for name in (
            "timestamp_ns",
            "centroid_m",
            "yaw_rad",
            "extent_m",
            "track_id",
            "label_probabilities",
            "ego_rotation",
            "ego_translation_m",
            "agent_offsets",
            "velocity_mps",
        ):
            np.testing.assert_array_equal(getattr(back, name), getattr(s, name), err_msg=name)


def test_real_scene_rewritten_reads_back_identical(real_store, real_scene, real_zarr, tmp_path):
    path = write_store(tmp_path / "copy.zarr", scenes_to_arrays([real_scene]))
    copy = open_store(path)
    for name in ("scenes", "frames", "agents", "traffic_light_faces"):
        n = {"scenes": 1, "frames": 248, "agents": 20802, "traffic_light_faces": 3216}[name]
        assert copy._read(name, 0, n).tobytes() == real_store._read(name, 0, n).tobytes(), name
    _scene_fields_equal(copy.read_scene(0), real_scene)
    # same metadata documents as l5kit's own store (dtype descr, chunks, compressor, fill value)
    for name in ("scenes", "frames", "agents", "traffic_light_faces"):
        ours = json.loads((tmp_path / "copy.zarr" / name / ".zarray").read_text())
        theirs = json.loads((real_zarr / name / ".zarray").read_text())
        for key in (
            "dtype",
            "chunks",
            "compressor",
            "fill_value",
            "shape",
            "order",
            "zarr_format",
            "filters",
        ):
            assert ours[key] == theirs[key], (name, key)
    assert json.loads((tmp_path / "copy.zarr" / ".zattrs").read_text()) == json.loads(
        (real_zarr / ".zattrs").read_text()
    )


def test_chunks_decode_identical_to_l5kits(real_scene, real_zarr, tmp_path):
    """Every chunk (padding included) decodes to the same bytes, with the same compressed size.

    The compressed bytes themselves differ in a few header bytes (Blosc's block layout), not in content.
    """
    import numcodecs

    write_store(tmp_path / "copy.zarr", scenes_to_arrays([real_scene]))
    blosc = numcodecs.Blosc()
    for name, n_chunks in (("agents", 2), ("frames", 1), ("scenes", 1), ("traffic_light_faces", 1)):
        for c in range(n_chunks):
            ours = (tmp_path / "copy.zarr" / name / str(c)).read_bytes()
            theirs = (real_zarr / name / str(c)).read_bytes()
            assert len(ours) == len(theirs), (name, c)
            assert blosc.decode(ours) == blosc.decode(theirs), (name, c)


def test_write_is_atomic_and_refuses_overwrite(tmp_path):
    import pytest

    arrays = scenes_to_arrays([make_scene()])
    write_store(tmp_path / "a.zarr", arrays)
    with pytest.raises(FileExistsError):
        write_store(tmp_path / "a.zarr", arrays)
    write_store(tmp_path / "a.zarr", arrays, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr"]  # no temporary folder left behind
