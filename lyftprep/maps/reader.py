"""Read ``meta.json`` and ``semantic_map.pb`` into a :class:`~lyftprep.maps.vector.VectorMap` (world frame, metres).

Decoding follows l5kit's ``MapAPI``: a lane is an element whose ``element`` oneof is ``lane``; a crosswalk is a
traffic-control element of type ``pedestrian_crosswalk`` with at least one point; a traffic light has type
``traffic_light`` (its ``face_states`` are its faces); a face is one of the 15 coloured face types. Vertices are
ENU centimetre deltas in the element's geo frame → ECEF → world via ``inv(world_to_ecef)``. Any other element
(segments, junctions, signs, stop lines, ...) is skipped.

A map without lanes is refused (:class:`~lyftprep.errors.MapError`) unless ``allow_no_lanes=True``: every map
channel would be blank, which for a dataset is almost always a wrong file (e.g. the 40-byte mock of the sample
data decodes to one lane; an unrelated protobuf or a truncated download decodes to none).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from google.protobuf.message import DecodeError

from lyftprep.cache.paths import read_path_bytes
from lyftprep.errors import MapError
from lyftprep.maps import proto
from lyftprep.maps.geo import deltas_cm_to_world
from lyftprep.maps.vector import Crosswalk, Lane, TrafficLight, TrafficLightFace, VectorMap


def read_meta(path: str | Path) -> np.ndarray:
    """``world_to_ecef`` (4, 4) float64 from a dataset's ``meta.json`` (a path or an fsspec URL); errors name the
    file and the key."""
    where = f"meta file '{path}'"
    try:
        text = read_path_bytes(path).decode("utf-8")
    except FileNotFoundError:
        raise MapError(where, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(where, f"cannot read: {exc}") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(where, f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(meta, dict) or "world_to_ecef" not in meta:
        raise MapError(where, "key 'world_to_ecef' is missing")
    try:
        m = np.asarray(meta["world_to_ecef"], dtype=np.float64)
    except (TypeError, ValueError):
        raise MapError(where, "key 'world_to_ecef' is not a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise MapError(where, f"key 'world_to_ecef' has shape {m.shape}, expected (4, 4)")
    if not np.all(np.isfinite(m)):
        raise MapError(where, "key 'world_to_ecef' holds non-finite values")
    if abs(np.linalg.det(m[:3, :3])) < 1e-9:
        raise MapError(where, "key 'world_to_ecef' is singular")
    return m


def parse_map_fragment(data: bytes, where: str):
    """Parse serialized bytes into our schema's ``MapFragment``; a non-protobuf or empty input is a MapError."""
    if not data:
        raise MapError(where, "file is empty")
    fragment = proto.MapFragment()
    try:
        fragment.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise MapError(where, f"not a road-network MapFragment protobuf ({exc})") from None
    if len(fragment.elements) == 0:
        raise MapError(where, "no map elements (not a road-network MapFragment, or an empty map)")
    return fragment


def _boundary_xyz(boundary, frame, ecef_to_world: np.ndarray) -> np.ndarray:
    dx, dy, dz = boundary.vertex_deltas_x_cm, boundary.vertex_deltas_y_cm, boundary.vertex_deltas_z_cm
    n = len(dx)
    if len(dy) != n or (len(dz) not in (0, n)):
        raise ValueError(f"vertex delta lists have different lengths ({len(dx)}, {len(dy)}, {len(dz)})")
    if n == 0:
        raise ValueError("boundary has no vertices")
    z = dz if len(dz) else np.zeros(n)
    return deltas_cm_to_world(dx, dy, z, frame.origin.lat_e7, frame.origin.lng_e7, ecef_to_world)


def vector_map_from_fragment(fragment, world_to_ecef: np.ndarray, where: str) -> VectorMap:
    """Decode the elements lyftprep uses (pure: no I/O)."""
    ecef_to_world = np.linalg.inv(world_to_ecef)
    lanes: list[Lane] = []
    crosswalks: list[Crosswalk] = []
    lights: list[TrafficLight] = []
    faces: list[TrafficLightFace] = []
    for index, element in enumerate(fragment.elements):
        try:
            eid = element.id.id.decode("utf-8")
        except UnicodeDecodeError:
            raise MapError(where, f"element {index}: id is not UTF-8") from None
        kind = element.element.WhichOneof("element")
        try:
            if kind == "lane":
                lane = element.element.lane
                lanes.append(
                    Lane(
                        id=eid,
                        left_xyz_m=_boundary_xyz(lane.left_boundary, lane.geo_frame, ecef_to_world),
                        right_xyz_m=_boundary_xyz(lane.right_boundary, lane.geo_frame, ecef_to_world),
                        traffic_controls=tuple(t.id.decode("utf-8") for t in lane.traffic_controls),
                        lanes_ahead=tuple(t.id.decode("utf-8") for t in lane.lanes_ahead),
                        adjacent_left=(
                            lane.adjacent_lane_change_left.id.decode("utf-8") or None
                            if lane.HasField("adjacent_lane_change_left")
                            else None
                        ),
                        adjacent_right=(
                            lane.adjacent_lane_change_right.id.decode("utf-8") or None
                            if lane.HasField("adjacent_lane_change_right")
                            else None
                        ),
                    )
                )
            elif kind == "traffic_control_element":
                tce = element.element.traffic_control_element
                ttype = tce.WhichOneof("Type")
                if ttype == "pedestrian_crosswalk" and len(tce.points_x_deltas_cm):
                    dz = (
                        tce.points_z_deltas_cm if len(tce.points_z_deltas_cm) else np.zeros(len(tce.points_x_deltas_cm))
                    )
                    if len(tce.points_y_deltas_cm) != len(tce.points_x_deltas_cm) or len(dz) != len(
                        tce.points_x_deltas_cm
                    ):
                        raise ValueError("crosswalk point delta lists have different lengths")
                    xyz = deltas_cm_to_world(
                        tce.points_x_deltas_cm,
                        tce.points_y_deltas_cm,
                        dz,
                        tce.geo_frame.origin.lat_e7,
                        tce.geo_frame.origin.lng_e7,
                        ecef_to_world,
                    )
                    crosswalks.append(Crosswalk(id=eid, xyz_m=xyz))
                elif ttype == "traffic_light":
                    lights.append(
                        TrafficLight(
                            id=eid, face_ids=tuple(f.id.decode("utf-8") for f in tce.traffic_light.face_states)
                        )
                    )
                elif ttype is not None:
                    color = proto.face_color(ttype)
                    if color is not None:
                        faces.append(TrafficLightFace(id=eid, face_type=ttype, color=color))
        except UnicodeDecodeError:
            raise MapError(where, f"element '{eid}' (index {index}): a referenced id is not UTF-8") from None
        except ValueError as exc:
            raise MapError(where, f"element '{eid}' (index {index}): {exc}") from None
    return VectorMap(
        lanes=lanes, crosswalks=crosswalks, traffic_lights=lights, faces=faces, world_to_ecef=world_to_ecef
    )


def read_semantic_map(pb_path: str | Path, world_to_ecef: np.ndarray, allow_no_lanes: bool = False) -> VectorMap:
    """Decode ``semantic_map.pb`` (a path or an fsspec URL) into world-frame geometry, as l5kit's ``MapAPI`` does."""
    where = f"map file '{pb_path}'"
    try:
        data = read_path_bytes(pb_path)
    except FileNotFoundError:
        raise MapError(where, "file not found") from None
    except OSError as exc:
        raise MapError(where, f"cannot read: {exc}") from None
    world_to_ecef = np.asarray(world_to_ecef, dtype=np.float64)
    if world_to_ecef.shape != (4, 4):
        raise MapError(where, f"world_to_ecef has shape {world_to_ecef.shape}, expected (4, 4)")
    vmap = vector_map_from_fragment(parse_map_fragment(data, where), world_to_ecef, where)
    if not vmap.lanes and not allow_no_lanes:
        raise MapError(where, "the map has no lanes (pass allow_no_lanes=True to accept a lane-free map)")
    return vmap
