"""The reader against the real sample: counts, and every field equal to an independent chunk decode."""

from __future__ import annotations

import json

import numcodecs
import numpy as np

from lyftprep.io import AGENT_DTYPE, FRAME_DTYPE, SCENE_DTYPE, TL_FACE_DTYPE
from lyftprep.io.format import dtype_from_zarr_descr


def _reference_decode(zarr_dir, name):
    """Decode every chunk file with numcodecs directly (no zarr) into the real structured dtype."""
    meta = json.loads((zarr_dir / name / ".zarray").read_text())
    dtype = dtype_from_zarr_descr(meta["dtype"])
    n, chunk = meta["shape"][0], meta["chunks"][0]
    codec = numcodecs.get_codec(meta["compressor"])
    out = np.zeros(n, dtype=dtype)
    for c in range((n + chunk - 1) // chunk):
        raw = np.frombuffer(codec.decode((zarr_dir / name / str(c)).read_bytes()), dtype=dtype)
        out[c * chunk : c * chunk + min(chunk, n - c * chunk)] = raw[: min(chunk, n - c * chunk)]
    return out


def test_counts(real_store):
    assert (real_store.n_scenes, real_store.n_frames, real_store.n_agents, real_store.n_tl_faces) == (
        1,
        248,
        20802,
        3216,
    )
    assert real_store.attrs["format_version"] == 2
    assert len(real_store.attrs["labels"]) == 17


def test_dtypes_are_l5kits(real_store):
    assert real_store.dtypes == {
        "scenes": SCENE_DTYPE,
        "frames": FRAME_DTYPE,
        "agents": AGENT_DTYPE,
        "traffic_light_faces": TL_FACE_DTYPE,
    }


def test_raw_reads_equal_reference_decode(real_store, real_zarr):
    for name, read in (
        ("scenes", lambda: real_store.scenes),
        ("frames", lambda: real_store.read_frames(0, 248)),
        ("agents", lambda: real_store.read_agents(0, 20802)),
        ("traffic_light_faces", lambda: real_store.read_tl_faces(0, 3216)),
    ):
        ref = _reference_decode(real_zarr, name)
        got = read()
        assert got.dtype == ref.dtype
        assert got.tobytes() == ref.tobytes(), name


def test_slice_across_chunk_boundary(real_store, real_zarr):
    ref = _reference_decode(real_zarr, "agents")
    assert real_store.read_agents(19990, 20010).tobytes() == ref[19990:20010].tobytes()


def test_scene_fields(real_scene, real_zarr):
    agents = _reference_decode(real_zarr, "agents")
    frames = _reference_decode(real_zarr, "frames")
    faces = _reference_decode(real_zarr, "traffic_light_faces")
    s = real_scene
    assert s.n_frames == 248 and s.n_agents == 20802 and s.host == "host-a101"
    np.testing.assert_array_equal(s.centroid_m, agents["centroid"])
    np.testing.assert_array_equal(s.extent_m, agents["extent"])
    np.testing.assert_array_equal(s.yaw_rad, agents["yaw"])
    np.testing.assert_array_equal(s.velocity_mps, agents["velocity"])
    np.testing.assert_array_equal(s.track_id, agents["track_id"].astype(np.int64))
    np.testing.assert_array_equal(s.label_probabilities, agents["label_probabilities"])
    np.testing.assert_array_equal(s.timestamp_ns, frames["timestamp"])
    np.testing.assert_array_equal(s.ego_translation_m, frames["ego_translation"])
    np.testing.assert_array_equal(s.ego_rotation, frames["ego_rotation"])
    np.testing.assert_array_equal(s.agent_offsets[:-1], frames["agent_index_interval"][:, 0])
    np.testing.assert_array_equal(s.agent_offsets[1:], frames["agent_index_interval"][:, 1])
    np.testing.assert_array_equal(s.tl_face_id, faces["face_id"])
    np.testing.assert_array_equal(s.tl_light_id, faces["traffic_light_id"])
    np.testing.assert_array_equal(s.tl_face_status, faces["traffic_light_face_status"])
    assert int(s.tl_offsets[-1]) == 3216
    # derived views
    assert s.agent_frame.shape == (20802,) and s.agent_frame[-1] == 247
    assert int(s.label_pass(0.5).sum()) == 6136  # L5KIT-CONVENTIONS §5
    assert s.track_id.min() == 1 and s.track_id.max() == 1653


def test_ego_yaw_matches_rotation(real_scene):
    # the heading of the rotated x axis projected on the ground plane (the matrix also holds pitch and roll)
    r = real_scene.ego_rotation
    yaw = real_scene.ego_yaw_rad
    norm = np.hypot(r[:, 0, 0], r[:, 1, 0])
    np.testing.assert_allclose(np.cos(yaw), r[:, 0, 0] / norm, atol=1e-12)
    np.testing.assert_allclose(np.sin(yaw), r[:, 1, 0] / norm, atol=1e-12)


def test_scene_digest_ignores_location(real_zarr, tmp_path):
    import shutil

    from lyftprep.io import open_store

    copy = tmp_path / "moved.zarr"
    shutil.copytree(real_zarr, copy)
    assert open_store(copy).scene_digest(0) == open_store(real_zarr).scene_digest(0)


def test_fsspec_url_store(real_store, real_zarr):
    """A store behind an fsspec URL reads the same scene and has the same digest as the local one."""
    import os

    import fsspec

    from lyftprep.io import open_store

    fs = fsspec.filesystem("memory")
    for dirpath, _, names in os.walk(real_zarr):
        for n in names:
            p = os.path.join(dirpath, n)
            fs.pipe(f"/lyftprep-test/real.zarr/{os.path.relpath(p, real_zarr)}", open(p, "rb").read())
    remote = open_store("memory://lyftprep-test/real.zarr")
    assert remote.scene_digest(0) == real_store.scene_digest(0)
    a, b = remote.read_scene(0), real_store.read_scene(0)
    np.testing.assert_array_equal(a.centroid_m, b.centroid_m)
    np.testing.assert_array_equal(a.track_id, b.track_id)
    fs.rm("/lyftprep-test", recursive=True)
