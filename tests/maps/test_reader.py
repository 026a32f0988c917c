"""Reading and writing ``semantic_map.pb``: l5kit's golden geometry, round trips, and named errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lyftprep.errors import MapError
from lyftprep.maps import proto
from lyftprep.maps.reader import read_meta, read_semantic_map
from lyftprep.maps.vector import Crosswalk, Lane, TrafficLight, TrafficLightFace, VectorMap
from lyftprep.maps.writer import write_semantic_map

# The sample dataset's world_to_ecef (Palo Alto), so these tests do not need the shared data.
W2E = np.array(
    [
        [0.846617444, 0.323463078, -0.422623402, -2698767.44],
        [-0.532201938, 0.514559352, -0.672301845, -4293151.58],
        [-3.05311332e-16, 0.794103464, 0.6077826, 3855164.76],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _random_map(seed: int = 0, n_lanes: int = 12) -> VectorMap:
    rng = np.random.default_rng(seed)
    lanes = []
    for k in range(n_lanes):
        start = rng.uniform(-3000, 3000, size=2)
        heading = rng.uniform(-np.pi, np.pi)
        n = int(rng.integers(2, 9))
        s = np.cumsum(rng.uniform(3, 20, size=n)) - 3
        centre = start + s[:, None] * [np.cos(heading), np.sin(heading)]
        normal = np.array([-np.sin(heading), np.cos(heading)])
        z = rng.uniform(-5, 40, size=(n, 1))
        left = np.hstack([centre + 1.75 * normal, z])
        right = np.hstack([centre[: max(2, n - 1)] - 1.75 * normal, z[: max(2, n - 1)]])
        tc = ("L1", "F1", "F2") if k % 3 == 0 else ()
        lanes.append(Lane(f"lane{k}", left, right, tc, lanes_ahead=(f"lane{k + 1}",), adjacent_left="x" if k else None))
    cws = [Crosswalk("cw0", np.array([[0.0, 0, 1], [4, 0, 1], [4, 10, 1], [0, 10, 1]]) + np.array([100, -200, 0]))]
    lights = [TrafficLight("L1", ("F1", "F2"))]
    faces = [
        TrafficLightFace("F1", "signal_red_face", "RED"),
        TrafficLightFace("F2", "signal_left_arrow_green_face", "GREEN"),
    ]
    return VectorMap(lanes, cws, lights, faces, W2E)


def test_map_a_geometry_equals_l5kit(map_a, map_a_ref):
    ref = map_a_ref
    assert [lane.id for lane in map_a.lanes] == ref["lane_ids"].tolist()
    assert [cw.id for cw in map_a.crosswalks] == ref["crosswalk_ids"].tolist()
    errors = []
    for side in ("left", "right"):
        off = ref[f"lane_{side}_offsets"]
        for j, lane in enumerate(map_a.lanes):
            got = getattr(lane, f"{side}_xyz_m")
            want = ref[f"lane_{side}_xyz"][off[j] : off[j + 1]]
            assert got.shape == want.shape
            errors.append(np.abs(got - want).max())
    off = ref["crosswalk_offsets"]
    for j, cw in enumerate(map_a.crosswalks):
        errors.append(np.abs(cw.xyz_m - ref["crosswalk_xyz"][off[j] : off[j + 1]]).max())
    assert max(errors) < 0.01  # 1 cm (measured: ~3e-9 m)
    assert [f.id for f in map_a.faces] == ref["face_ids"].tolist()
    assert [f.color for f in map_a.faces] == ref["face_color"].tolist()
    assert [f.face_type for f in map_a.faces] == ref["face_type"].tolist()
    assert [tl.id for tl in map_a.traffic_lights] == ref["traffic_light_ids"].tolist()
    for tl, want in zip(map_a.traffic_lights, ref["traffic_light_face_ids"]):
        assert sorted(tl.face_ids) == sorted(x for x in want if x)
    for lane, want in zip(map_a.lanes, ref["lane_traffic_control_ids"]):
        assert sorted(lane.traffic_controls) == [x for x in want if x]


def test_map_a_rewritten_reads_back_within_1cm(map_a, world_to_ecef, tmp_path):
    out = write_semantic_map(tmp_path / "a.pb", map_a)
    back = read_semantic_map(out, world_to_ecef)
    for a, b in zip(map_a.lanes, back.lanes):
        assert np.abs(a.left_xyz_m - b.left_xyz_m).max() < 0.01
        assert np.abs(a.right_xyz_m - b.right_xyz_m).max() < 0.01
        assert a.traffic_controls == b.traffic_controls


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_write_read_round_trip_within_1cm(tmp_path, seed):
    vmap = _random_map(seed)
    back = read_semantic_map(write_semantic_map(tmp_path / "m.pb", vmap), W2E)
    assert len(back.lanes) == len(vmap.lanes)
    for a, b in zip(vmap.lanes, back.lanes):
        assert a.id == b.id and a.traffic_controls == b.traffic_controls and a.lanes_ahead == b.lanes_ahead
        assert a.adjacent_left == b.adjacent_left and a.adjacent_right == b.adjacent_right
        for got, want in ((b.left_xyz_m, a.left_xyz_m), (b.right_xyz_m, a.right_xyz_m)):
            assert got.shape == want.shape
            assert np.abs(got - want).max() <= 0.0051  # cm rounding per axis
    assert np.abs(back.crosswalks[0].xyz_m - vmap.crosswalks[0].xyz_m).max() <= 0.0051
    assert back.traffic_lights == vmap.traffic_lights
    assert back.faces == vmap.faces


def test_geo_frame_origin_is_first_vertex(tmp_path):
    vmap = _random_map(3, n_lanes=2)
    path = write_semantic_map(tmp_path / "m.pb", vmap)
    frag = proto.MapFragment()
    frag.ParseFromString(path.read_bytes())
    lane = frag.elements[0].element.lane
    # the first delta is the first vertex's offset from the origin: at most the lat/lng e7 rounding (~1 cm) in
    # east/north; "up" is the vertex's height above the ellipsoid at the origin.
    assert abs(lane.left_boundary.vertex_deltas_x_cm[0]) <= 2
    assert abs(lane.left_boundary.vertex_deltas_y_cm[0]) <= 2
    assert lane.geo_frame.bearing_degrees == 0.0 and not lane.geo_frame.origin.HasField("altitude_cm")


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _ld(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def test_unknown_elements_are_skipped(tmp_path):
    vmap = _random_map(4, n_lanes=3)
    path = write_semantic_map(tmp_path / "m.pb", vmap)
    # a road segment element (Element field 1), a junction (5), a stop sign (TrafficControlElement field 7)
    # and a flashing signal (field 9): l5kit's schema has them, ours skips them.
    extra = (
        _ld(2, _ld(1, _ld(1, b"seg0")) + _ld(2, _ld(1, b"\x08\x01")))
        + _ld(2, _ld(1, _ld(1, b"jun0")) + _ld(2, _ld(5, b"")))
        + _ld(2, _ld(1, _ld(1, b"stop")) + _ld(2, _ld(4, _ld(7, b""))))
        + _ld(2, _ld(1, _ld(1, b"flash")) + _ld(2, _ld(4, _ld(9, b""))))
    )
    path.write_bytes(path.read_bytes() + extra)
    back = read_semantic_map(path, W2E)
    assert [lane.id for lane in back.lanes] == [lane.id for lane in vmap.lanes]
    assert len(back.faces) == 2 and len(back.crosswalks) == 1 and len(back.traffic_lights) == 1


def test_map_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.pb"
    with pytest.raises(MapError, match=r"missing.pb.*not found"):
        read_semantic_map(missing, W2E)
    empty = tmp_path / "empty.pb"
    empty.write_bytes(b"")
    with pytest.raises(MapError, match=r"empty.pb.*empty"):
        read_semantic_map(empty, W2E)
    garbage = tmp_path / "garbage.pb"
    garbage.write_bytes(b"\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01" * 10)
    with pytest.raises(MapError, match=r"garbage.pb"):
        read_semantic_map(garbage, W2E)
    text = tmp_path / "text.pb"
    text.write_text('{"not": "a map"}')
    with pytest.raises(MapError, match=r"text.pb"):
        read_semantic_map(text, W2E)
    truncated = tmp_path / "trunc.pb"
    truncated.write_bytes(write_semantic_map(tmp_path / "ok.pb", _random_map(5)).read_bytes()[:-7])
    with pytest.raises(MapError, match=r"trunc.pb"):
        read_semantic_map(truncated, W2E)


def test_map_without_lanes_is_refused_unless_allowed(tmp_path):
    vm = _random_map(6)
    no_lanes = VectorMap([], vm.crosswalks, vm.traffic_lights, vm.faces, W2E)
    path = write_semantic_map(tmp_path / "nolanes.pb", no_lanes)
    with pytest.raises(MapError, match=r"nolanes.pb.*no lanes"):
        read_semantic_map(path, W2E)
    assert read_semantic_map(path, W2E, allow_no_lanes=True).crosswalks


def test_read_meta_errors_name_file_and_key(tmp_path):
    good = tmp_path / "meta.json"
    good.write_text(json.dumps({"world_to_ecef": W2E.tolist()}))
    np.testing.assert_array_equal(read_meta(good), W2E)
    with pytest.raises(MapError, match=r"nope.json.*not found"):
        read_meta(tmp_path / "nope.json")
    cases = {
        "bad.json": ("{not json", "not valid JSON"),
        "nokey.json": (json.dumps({"ecef_to_aerial": []}), "'world_to_ecef' is missing"),
        "shape.json": (json.dumps({"world_to_ecef": [[1, 0], [0, 1]]}), r"'world_to_ecef' has shape \(2, 2\)"),
        "words.json": (json.dumps({"world_to_ecef": "identity"}), "'world_to_ecef'"),
        "sing.json": (json.dumps({"world_to_ecef": np.zeros((4, 4)).tolist()}), "'world_to_ecef' is singular"),
    }
    for name, (text, msg) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(MapError, match=rf"{name}.*{msg}"):
            read_meta(tmp_path / name)


def test_sample_mock_map_decodes(real_sample_dir, world_to_ecef):
    vmap = read_semantic_map(real_sample_dir / "semantic_map.pb", world_to_ecef)
    assert len(vmap.lanes) == 1 and len(vmap.lanes[0].left_xyz_m) == 3
