"""Every malformed-input case gets a StoreError whose message names the store, array, scene or frame."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lyftprep.errors import BadInputError, StoreError
from lyftprep.io import open_store, write_store
from lyftprep.io.store_validation import validate_store
from lyftprep.io.writer import scenes_to_arrays
from tests.factories import make_scene


@pytest.fixture
def arrays():
    return scenes_to_arrays([make_scene(seed=1, scene_index=0), make_scene(seed=2, scene_index=1)])


def _open_and_validate(path):
    store = open_store(path)
    validate_store(store, deep=True)
    return store


def _expect(path, *fragments):
    with pytest.raises(StoreError) as info:
        _open_and_validate(path)
    msg = str(info.value)
    assert isinstance(info.value, BadInputError)
    for fragment in (f"store '{path}'", *fragments):
        assert fragment in msg, msg
    return msg


def test_valid_store_passes(tmp_path, arrays):
    path = write_store(tmp_path / "ok.zarr", arrays)
    store = _open_and_validate(path)
    assert store.n_scenes == 2


def test_missing_array(tmp_path, arrays):
    path = write_store(tmp_path / "s.zarr", arrays)
    shutil.rmtree(tmp_path / "s.zarr" / "frames")
    _expect(path, "array 'frames'", "missing")


def test_a_store_without_traffic_light_faces_opens_with_a_warning_and_no_lights(tmp_path, arrays):
    """l5kit 1.5.0 opens such a store (the first dataset release) with a warning and no faces: so do we."""
    path = write_store(tmp_path / "s.zarr", arrays)
    shutil.rmtree(tmp_path / "s.zarr" / "traffic_light_faces")
    store = _open_and_validate(path)
    assert not store.has_tl_faces and store.n_tl_faces == 0
    assert len(store.warnings) == 1 and "'traffic_light_faces' is missing" in store.warnings[0]
    scene = store.read_scene(1)
    assert scene.tl_face_id.size == 0 and np.all(scene.tl_offsets == 0)
    assert scene.n_agents == open_store(write_store(tmp_path / "full.zarr", arrays)).read_scene(1).n_agents


def test_not_a_store(tmp_path):
    with pytest.raises(StoreError, match="no such zarr store"):
        open_store(tmp_path / "nope.zarr")
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises(StoreError, match="not a zarr v2 group"):
        open_store(tmp_path / "empty.zarr")


@pytest.mark.parametrize(
    ("field", "new_type", "fragment"),
    [("yaw", "<f8", "yaw <f8"), ("track_id", "<i4", "track_id <i4")],
)
def test_wrong_dtype(tmp_path, arrays, field, new_type, fragment):
    path = write_store(tmp_path / "s.zarr", arrays)
    zarray = tmp_path / "s.zarr" / "agents" / ".zarray"
    meta = json.loads(zarray.read_text())
    meta["dtype"] = [[f[0], new_type, *f[2:]] if f[0] == field else f for f in meta["dtype"]]
    zarray.write_text(json.dumps(meta))
    msg = _expect(path, "array 'agents'", "wrong dtype")
    assert fragment in msg


def test_renamed_field(tmp_path, arrays):
    path = write_store(tmp_path / "s.zarr", arrays)
    zarray = tmp_path / "s.zarr" / "frames" / ".zarray"
    meta = json.loads(zarray.read_text())
    meta["dtype"][0][0] = "time"
    zarray.write_text(json.dumps(meta))
    _expect(path, "array 'frames'", "wrong dtype", "time <i8")


def test_not_structured(tmp_path, arrays):
    path = write_store(tmp_path / "s.zarr", arrays)
    zarray = tmp_path / "s.zarr" / "scenes" / ".zarray"
    meta = json.loads(zarray.read_text())
    meta["dtype"] = "|V96"
    zarray.write_text(json.dumps(meta))
    _expect(path, "array 'scenes'", "not a structured dtype")


def test_agent_intervals_not_contiguous(tmp_path, arrays):
    arrays.frames["agent_index_interval"][5, 1] -= 1  # frame 5 ends one row early: frame 6 does not follow
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'frames'", "frame 6", "agent_index_interval", "not contiguous")


def test_agent_interval_reversed(tmp_path, arrays):
    arrays.frames["agent_index_interval"][3] = arrays.frames["agent_index_interval"][3][::-1]
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "frame 3", "ends before it starts")


def test_agent_interval_out_of_range(tmp_path, arrays):
    n = arrays.agents.shape[0]
    arrays.frames["agent_index_interval"][-1, 1] = n + 7
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'frames'", f"frame {arrays.frames.shape[0] - 1}", "outside the target array")


def test_scene_intervals_not_contiguous(tmp_path, arrays):
    arrays.scenes["frame_index_interval"][1, 0] += 2
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'scenes'", "scene 1", "not contiguous")


def test_scene_interval_past_frames(tmp_path, arrays):
    arrays.scenes["frame_index_interval"][1, 1] += 5
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'scenes'", "scene 1", "outside")


def test_empty_scene(tmp_path):
    a = make_scene(seed=1)
    arrays = scenes_to_arrays([a])
    sc = np.zeros(2, dtype=arrays.scenes.dtype)
    sc[0] = arrays.scenes[0]
    sc[1]["frame_index_interval"] = (a.n_frames, a.n_frames)
    arrays.scenes = sc
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "scene 1", "empty scene")
    with pytest.raises(StoreError, match=r"scene 1.*empty scene"):
        open_store(path).read_scene(1)


def test_duplicate_track_id_in_frame(tmp_path, arrays):
    f = 7
    a0, _a1 = arrays.frames["agent_index_interval"][f]
    arrays.agents["track_id"][a0 + 1] = arrays.agents["track_id"][a0]
    path = write_store(tmp_path / "s.zarr", arrays)
    msg = _expect(path, "array 'agents'", "scene 0", f"frame {f}", "appears more than once")
    assert f"track_id {int(arrays.agents['track_id'][a0])}" in msg


@pytest.mark.parametrize(("field", "value"), [("centroid", np.nan), ("yaw", np.inf), ("extent", np.nan)])
def test_non_finite_values(tmp_path, arrays, field, value):
    f0 = arrays.scenes["frame_index_interval"][1, 0] + 4  # scene 1, its 5th frame
    row = arrays.frames["agent_index_interval"][f0, 0] + 1
    arrays.agents[field][row] = value
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'agents'", "scene 1", f"frame {f0}", f"row {row}", f"non-finite {field}")


@pytest.mark.parametrize("dim", [0, 1, 2])
@pytest.mark.parametrize("value", [0.0, -1.5])
def test_extent_not_positive(tmp_path, arrays, dim, value):
    f0 = arrays.scenes["frame_index_interval"][1, 0] + 3  # scene 1, its 4th frame
    row = arrays.frames["agent_index_interval"][f0, 0] + 2
    arrays.agents["extent"][row, dim] = value
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'agents'", "scene 1", f"frame {f0}", f"row {row}", "is not positive")


@pytest.mark.parametrize("delta_ns", [0, -50_000_000])
def test_time_not_moving_forward(tmp_path, arrays, delta_ns):
    f = int(arrays.scenes["frame_index_interval"][1, 0]) + 9  # scene 1, its 10th frame
    arrays.frames["timestamp"][f] = arrays.frames["timestamp"][f - 1] + delta_ns
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'frames'", "scene 1", f"frame {f}", "is not after the previous frame's")


def test_the_real_sample_passes_the_value_checks(real_zarr):
    """Every real box has a positive length, width and height, and real time moves forward in every scene."""
    store = open_store(real_zarr)
    validate_store(store, deep=True)
    scene = store.read_scene(0)
    assert (scene.extent_m > 0).all() and (np.diff(scene.timestamp_ns) > 0).all()


def test_non_finite_ego_pose(tmp_path, arrays):
    arrays.frames["ego_translation"][12, 0] = np.nan
    path = write_store(tmp_path / "s.zarr", arrays)
    _expect(path, "array 'frames'", "scene 0", "frame 12", "non-finite ego pose")


def _copy_real(real_zarr, tmp_path):
    dst = tmp_path / "real.zarr"
    shutil.copytree(real_zarr, dst)
    for p in dst.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    return dst


def test_truncated_chunk(real_zarr, tmp_path):
    dst = _copy_real(real_zarr, tmp_path)
    chunk = dst / "agents" / "0"
    chunk.write_bytes(chunk.read_bytes()[:1000])
    store = open_store(dst)
    with pytest.raises(StoreError) as info:
        store.read_scene(0)
    msg = str(info.value)
    assert "array 'agents'" in msg and "could not be decoded" in msg and "chunks 0..1" in msg


def test_undecodable_chunk(real_zarr, tmp_path):
    dst = _copy_real(real_zarr, tmp_path)
    (dst / "frames" / "0").write_bytes(b"not blosc at all" * 10)
    with pytest.raises(StoreError, match=r"array 'frames'.*could not be decoded"):
        open_store(dst).read_scene(0)


def test_missing_chunk_file(real_zarr, tmp_path):
    dst = _copy_real(real_zarr, tmp_path)
    (dst / "agents" / "1").unlink()
    with pytest.raises(StoreError, match=r"array 'agents'.*chunk file 'agents/1' \(rows 20000:20802\) is missing"):
        open_store(dst).read_scene(0)


def test_corrupt_metadata(real_zarr, tmp_path):
    dst = _copy_real(real_zarr, tmp_path)
    (dst / "agents" / ".zarray").write_text("{not json")
    with pytest.raises(StoreError, match=r"array 'agents'"):
        open_store(dst)
