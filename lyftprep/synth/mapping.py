"""The synthetic road network as a :class:`~lyftprep.maps.vector.VectorMap` (world frame), as Lyft's maps hold it.

Lanes carry their left and right boundaries in travel direction (adjacent lanes of a road share the same
boundary vertices, as in the real maps), ``lanes_ahead``, same-direction ``adjacent_left/right`` and, for the
approach lanes of a signalised node, ``traffic_controls`` = the light's id followed by all its face ids.
Straight boundaries get sparse, jittered vertices (about every 10 m, like the sample maps); curves one every
1.5 m. Heights follow the network's terrain.
"""

from __future__ import annotations

import numpy as np

from lyftprep.maps.vector import Crosswalk, Lane, TrafficLight, TrafficLightFace, VectorMap
from lyftprep.synth.roads import RoadNetwork

# The real sample's ``meta.json`` ``world_to_ecef`` (Palo Alto): synthetic worlds are placed there too, so lat/lng
# and ENU deltas in ``semantic_map.pb`` are those of a plausible place.
WORLD_TO_ECEF = np.array(
    [
        [0.846617444, 0.323463078, -0.422623402, -2698767.44],
        [-0.532201938, 0.514559352, -0.672301845, -4293151.58],
        [-3.05311332e-16, 0.794103464, 0.6077826, 3855164.76],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
FACE_TYPES = (("signal_red_face", "RED"), ("signal_yellow_face", "YELLOW"), ("signal_green_face", "GREEN"))


def _vertex_samples(net: RoadNetwork, lane: int, rng: np.random.Generator, cache: dict) -> np.ndarray:
    """Indices into the lane's centreline samples that become boundary vertices."""
    n = int(net.lane_pt0[lane + 1] - net.lane_pt0[lane])
    if net.lane_junction[lane]:
        if net.lane_turn[lane] == 0:
            return np.unique(np.linspace(0, n - 1, 4).round().astype(np.int64))
        return np.unique(np.r_[np.arange(0, n - 1, 3), n - 1])
    # segment lanes of one edge and piece share their vertices so shared boundaries coincide
    key = (int(net.lane_edge[lane]), round(float(net.lane_length_m[lane]), 6), n)
    if key not in cache:
        steps = rng.uniform(5.0, 17.0, size=n)
        s = np.cumsum(steps)
        length = float(net.lane_length_m[lane])
        s = s[s < length - 3.0]
        idx = np.r_[0, np.round(s / length * (n - 1)).astype(np.int64), n - 1]
        cache[key] = np.unique(idx)
    return cache[key]


def to_vector_map(net: RoadNetwork, rng: np.random.Generator) -> VectorMap:
    """Lanes, crosswalks, lights and faces of ``net`` in the world frame (``rng`` jitters the vertex spacing)."""
    lanes: list[Lane] = []
    cache: dict = {}
    for li in range(net.n_lanes):
        sl = slice(int(net.lane_pt0[li]), int(net.lane_pt0[li + 1]))
        idx = _vertex_samples(net, li, rng, cache)
        xy = net.lane_pts[sl][idx]
        head = net.lane_head[sl][idx]
        half = net.lane_width_m[li] / 2
        nrm = np.stack([-np.sin(head), np.cos(head)], axis=1)
        left = net.to_world(xy + half * nrm)
        right = net.to_world(xy - half * nrm)
        light = int(net.lane_light[li])
        controls: tuple[str, ...] = ()
        if light >= 0:
            controls = (net.light_ids[light], *net.face_ids[light])
        succ = net.lane_succ[li]
        lanes.append(
            Lane(
                id=net.lane_ids[li],
                left_xyz_m=np.column_stack([left, net.ground_z(left)]),
                right_xyz_m=np.column_stack([right, net.ground_z(right)]),
                traffic_controls=controls,
                lanes_ahead=tuple(net.lane_ids[j] for j in succ[succ >= 0]),
                adjacent_left=net.lane_ids[net.lane_left[li]] if net.lane_left[li] >= 0 else None,
                adjacent_right=net.lane_ids[net.lane_right[li]] if net.lane_right[li] >= 0 else None,
            )
        )
    crosswalks = []
    for c, cid in enumerate(net.crosswalk_ids):
        w = net.to_world(net.crosswalk_xy[c])
        crosswalks.append(Crosswalk(id=cid, xyz_m=np.column_stack([w, net.ground_z(w)])))
    lights = [TrafficLight(id=lid, face_ids=tuple(net.face_ids[t])) for t, lid in enumerate(net.light_ids)]
    faces = [
        TrafficLightFace(id=fid, face_type=ftype, color=color)
        for fids in net.face_ids
        for fid, (ftype, color) in zip(fids, FACE_TYPES)
    ]
    return VectorMap(
        lanes=lanes, crosswalks=crosswalks, traffic_lights=lights, faces=faces, world_to_ecef=WORLD_TO_ECEF.copy()
    )
