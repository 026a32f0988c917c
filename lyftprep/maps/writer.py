"""Write a :class:`~lyftprep.maps.vector.VectorMap` as a Lyft road-network ``semantic_map.pb``.

The layout follows the sample maps (``maps/README.md`` of the shared data): every lane and crosswalk has its
own geo frame whose origin is the lat/lng ×1e7 (rounded) of its first vertex, altitude unset and bearing 0;
vertices are ENU centimetre deltas (the first from the origin, then vertex to vertex). Traffic lights list
their faces in ``traffic_light.face_states``; each face is a traffic-control element whose oneof type is its
face type. l5kit's ``MapAPI`` and :func:`lyftprep.maps.reader.read_semantic_map` read the result alike.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from lyftprep.errors import MapError
from lyftprep.maps import proto
from lyftprep.maps.geo import origin_e7, world_to_deltas_cm
from lyftprep.maps.vector import VectorMap


def _set_frame(frame, lat_e7: int, lng_e7: int) -> None:
    frame.origin.lat_e7 = lat_e7
    frame.origin.lng_e7 = lng_e7


def _id(msg, text: str) -> None:
    msg.id = text.encode("utf-8")


def map_fragment_from_vector_map(vmap: VectorMap, name: str = ""):
    """Build our schema's ``MapFragment`` (pure: no I/O). Element order: lanes, crosswalks, lights, faces."""
    w2e = np.asarray(vmap.world_to_ecef, dtype=np.float64)
    fragment = proto.MapFragment(name=name)
    for lane in vmap.lanes:
        el = fragment.elements.add()
        _id(el.id, lane.id)
        pb = el.element.lane
        left = np.asarray(lane.left_xyz_m, dtype=np.float64).reshape(-1, 3)
        right = np.asarray(lane.right_xyz_m, dtype=np.float64).reshape(-1, 3)
        if len(left) == 0 or len(right) == 0:
            raise MapError(f"lane '{lane.id}'", "a lane boundary has no vertices")
        lat_e7, lng_e7 = origin_e7(left[0], w2e)
        _set_frame(pb.geo_frame, lat_e7, lng_e7)
        for boundary, xyz in ((pb.left_boundary, left), (pb.right_boundary, right)):
            d = world_to_deltas_cm(xyz, w2e, lat_e7, lng_e7)
            boundary.vertex_deltas_x_cm.extend(d[0].tolist())
            boundary.vertex_deltas_y_cm.extend(d[1].tolist())
            boundary.vertex_deltas_z_cm.extend(d[2].tolist())
        for tc in lane.traffic_controls:
            _id(pb.traffic_controls.add(), tc)
        for ahead in lane.lanes_ahead:
            _id(pb.lanes_ahead.add(), ahead)
        if lane.adjacent_left:
            _id(pb.adjacent_lane_change_left, lane.adjacent_left)
        if lane.adjacent_right:
            _id(pb.adjacent_lane_change_right, lane.adjacent_right)
    for cw in vmap.crosswalks:
        el = fragment.elements.add()
        _id(el.id, cw.id)
        tce = el.element.traffic_control_element
        xyz = np.asarray(cw.xyz_m, dtype=np.float64).reshape(-1, 3)
        if len(xyz) == 0:
            raise MapError(f"crosswalk '{cw.id}'", "no vertices")
        lat_e7, lng_e7 = origin_e7(xyz[0], w2e)
        d = world_to_deltas_cm(xyz, w2e, lat_e7, lng_e7)
        _set_frame(tce.geo_frame, lat_e7, lng_e7)
        tce.points_x_deltas_cm.extend(d[0].tolist())
        tce.points_y_deltas_cm.extend(d[1].tolist())
        tce.points_z_deltas_cm.extend(d[2].tolist())
        tce.pedestrian_crosswalk.SetInParent()
    for light in vmap.traffic_lights:
        el = fragment.elements.add()
        _id(el.id, light.id)
        tl = el.element.traffic_control_element.traffic_light
        tl.SetInParent()
        for fid in light.face_ids:
            _id(tl.face_states.add(), fid)
    for face in vmap.faces:
        if face.face_type not in proto.FACE_FIELDS:
            raise MapError(f"face '{face.id}'", f"unknown face type '{face.face_type}'")
        if proto.face_color(face.face_type) != face.color:
            raise MapError(f"face '{face.id}'", f"colour '{face.color}' contradicts its type '{face.face_type}'")
        el = fragment.elements.add()
        _id(el.id, face.id)
        getattr(el.element.traffic_control_element, face.face_type).SetInParent()
    return fragment


def write_semantic_map(path: str | Path, vmap: VectorMap, name: str = "") -> Path:
    """Serialize ``vmap`` to ``path`` (atomically: a temporary file in the same folder, then a rename)."""
    path = Path(path)
    data = map_fragment_from_vector_map(vmap, name=name).SerializeToString()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
