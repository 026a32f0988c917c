"""The network as a VectorMap: Lyft's lane conventions, controls and ids; it survives the .pb round trip."""

from __future__ import annotations

import numpy as np

from lyftprep.maps.reader import read_semantic_map
from lyftprep.maps.writer import write_semantic_map
from lyftprep.synth.mapping import WORLD_TO_ECEF, to_vector_map


def test_vector_map_follows_the_lyft_conventions(net):
    vmap = to_vector_map(net, np.random.default_rng(0))
    lanes = {lane.id: lane for lane in vmap.lanes}
    ids = [lane.id for lane in vmap.lanes] + [c.id for c in vmap.crosswalks]
    ids += [t.id for t in vmap.traffic_lights] + [f.id for f in vmap.faces]
    assert len(ids) == len(set(ids))
    faces = {f.id: f for f in vmap.faces}
    for light in vmap.traffic_lights:
        assert sorted(faces[f].color for f in light.face_ids) == ["GREEN", "RED", "YELLOW"]
    n_controlled = 0
    for lane in vmap.lanes:
        assert lane.lanes_ahead and all(a in lanes for a in lane.lanes_ahead)
        if lane.traffic_controls:
            n_controlled += 1
            light = next(t for t in vmap.traffic_lights if t.id == lane.traffic_controls[0])
            assert lane.traffic_controls[1:] == light.face_ids
        # left boundary is on the left in travel direction
        d = lane.left_xyz_m[-1, :2] - lane.left_xyz_m[0, :2]
        off = lane.left_xyz_m[0, :2] - lane.right_xyz_m[0, :2]
        assert d[0] * off[1] - d[1] * off[0] > 0
        if lane.adjacent_left:  # neighbours share the boundary polyline
            assert np.allclose(lanes[lane.adjacent_left].right_xyz_m, lane.left_xyz_m, atol=1e-6)
    assert n_controlled > 20


def test_round_trip_through_semantic_map_pb(net, tmp_path):
    vmap = to_vector_map(net, np.random.default_rng(0))
    path = write_semantic_map(tmp_path / "m.pb", vmap)
    back = read_semantic_map(path, WORLD_TO_ECEF)
    assert [lane.id for lane in back.lanes] == [lane.id for lane in vmap.lanes]
    err = max(np.abs(a.left_xyz_m - b.left_xyz_m).max() for a, b in zip(back.lanes, vmap.lanes))
    assert err < 0.02  # centimetre deltas
    assert [c.id for c in back.crosswalks] == [c.id for c in vmap.crosswalks]
    assert {(f.id, f.color) for f in back.faces} == {(f.id, f.color) for f in vmap.faces}
