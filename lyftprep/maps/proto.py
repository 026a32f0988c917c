"""A minimal schema of the Lyft road-network protobuf (``MapFragment``), built at import time.

Only the messages and fields lyftprep reads or writes are declared, with the field numbers and wire types of
the public l5kit schema (``l5kit/data/proto/road_network.proto``), so files written by l5kit and by us are
interchangeable on the wire. Everything not declared (road segments, junctions, signs, yield rules, ...) is
kept by protobuf as *unknown fields* and skipped: an element whose kind we do not know is not an error.

Why a descriptor built in Python rather than a generated ``_pb2`` module or a ``.proto`` compiled at build
time: generated modules are tied to the protobuf version that produced them (a ``_pb2`` from protoc 3.x fails
to import on protobuf 5+, and the reverse), and compiling at build time adds ``protoc`` as a build dependency.
A ``FileDescriptorProto`` assembled here works on any protobuf >= 4 runtime, keeps the schema next to the code
that uses it, and lives in its own :class:`~google.protobuf.descriptor_pool.DescriptorPool`, so it never
collides with l5kit's compiled schema in the same process.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "lyftprep.roadnet"

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_BYTES, _STRING, _MSG, _FLOAT = _F.TYPE_BYTES, _F.TYPE_STRING, _F.TYPE_MESSAGE, _F.TYPE_FLOAT
_SFIXED32, _SINT32 = _F.TYPE_SFIXED32, _F.TYPE_SINT32

# Traffic-light face kinds of the public schema: oneof field name -> field number. These 15 are what l5kit
# treats as faces (``MapAPI.is_traffic_face``: signal_{,left_arrow_,right_arrow_,upper_left_arrow_,
# upper_right_arrow_}{red,green,yellow}_face); flashing and u-turn signals are declared so they decode, but they
# are not faces (l5kit gives them no colour).
FACE_FIELDS: dict[str, int] = {
    "signal_red_face": 11,
    "signal_yellow_face": 12,
    "signal_green_face": 13,
    "signal_left_arrow_red_face": 30,
    "signal_left_arrow_green_face": 31,
    "signal_right_arrow_red_face": 32,
    "signal_right_arrow_green_face": 33,
    "signal_left_arrow_yellow_face": 36,
    "signal_right_arrow_yellow_face": 37,
    "signal_upper_left_arrow_red_face": 38,
    "signal_upper_left_arrow_yellow_face": 39,
    "signal_upper_left_arrow_green_face": 40,
    "signal_upper_right_arrow_red_face": 41,
    "signal_upper_right_arrow_yellow_face": 42,
    "signal_upper_right_arrow_green_face": 43,
}
OTHER_SIGNAL_FIELDS: dict[str, int] = {
    "signal_flashing_yellow": 9,
    "signal_flashing_red": 10,
    "signal_red_u_turn": 44,
    "signal_yellow_u_turn": 45,
    "signal_green_u_turn": 46,
}


def face_color(face_type: str) -> str | None:
    """``RED``/``GREEN``/``YELLOW`` for a face oneof name, ``None`` for a signal l5kit does not colour."""
    if face_type not in FACE_FIELDS:
        return None
    for color in ("red", "green", "yellow"):
        if face_type.endswith(f"_{color}_face"):
            return color.upper()
    return None  # unreachable for the names above


def _field(name: str, number: int, ftype: int, label: int = _OPT, type_name: str = "", oneof: int | None = None):
    f = _F(name=name, number=number, type=ftype, label=label)
    if type_name:
        f.type_name = f".{PACKAGE}.{type_name}"
    if oneof is not None:
        f.oneof_index = oneof
    return f


def _message(
    name: str, fields: list, oneofs: tuple[str, ...] = (), nested: tuple = ()
) -> descriptor_pb2.DescriptorProto:
    m = descriptor_pb2.DescriptorProto(name=name)
    m.field.extend(fields)
    for o in oneofs:
        m.oneof_decl.add(name=o)
    m.nested_type.extend(nested)
    return m


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="lyftprep/roadnet.proto", package=PACKAGE, syntax="proto3")
    fd.message_type.extend(
        [
            _message("GlobalId", [_field("id", 1, _BYTES)]),
            _message(
                "GeoLocation",
                [
                    _field("lat_e7", 1, _SFIXED32),
                    _field("lng_e7", 2, _SFIXED32),
                    _field("altitude_cm", 3, _SINT32, oneof=0),
                ],
                oneofs=("Altitude",),
            ),
            _message(
                "GeoFrame",
                [_field("origin", 1, _MSG, type_name="GeoLocation"), _field("bearing_degrees", 2, _FLOAT)],
            ),
            _message(
                "Lane",
                [
                    _field("geo_frame", 2, _MSG, type_name="GeoFrame"),
                    _field("left_boundary", 3, _MSG, type_name="Lane.Boundary"),
                    _field("right_boundary", 4, _MSG, type_name="Lane.Boundary"),
                    _field("lanes_ahead", 5, _MSG, _REP, "GlobalId"),
                    _field("adjacent_lane_change_left", 6, _MSG, type_name="GlobalId"),
                    _field("adjacent_lane_change_right", 7, _MSG, type_name="GlobalId"),
                    _field("traffic_controls", 8, _MSG, _REP, "GlobalId"),
                ],
                nested=(
                    _message(
                        "Boundary",
                        [
                            _field("vertex_deltas_x_cm", 1, _SINT32, _REP),
                            _field("vertex_deltas_y_cm", 2, _SINT32, _REP),
                            _field("vertex_deltas_z_cm", 3, _SINT32, _REP),
                        ],
                    ),
                ),
            ),
            _message(
                "TrafficControlElement",
                [
                    _field("geo_frame", 2, _MSG, type_name="GeoFrame"),
                    _field("points_x_deltas_cm", 3, _SINT32, _REP),
                    _field("points_y_deltas_cm", 4, _SINT32, _REP),
                    _field("points_z_deltas_cm", 5, _SINT32, _REP),
                    _field("pedestrian_crosswalk", 16, _MSG, type_name="TrafficControlElement.Empty", oneof=0),
                    _field("traffic_light", 29, _MSG, type_name="TrafficControlElement.TrafficLight", oneof=0),
                    *[
                        _field(n, k, _MSG, type_name="TrafficControlElement.Empty", oneof=0)
                        for n, k in {**FACE_FIELDS, **OTHER_SIGNAL_FIELDS}.items()
                    ],
                ],
                oneofs=("Type",),
                nested=(
                    # Face states and crosswalks carry yield rules we do not use: an empty message keeps them as
                    # unknown fields (and writes a present-but-empty submessage, which sets the oneof).
                    _message("Empty", []),
                    _message("TrafficLight", [_field("face_states", 3, _MSG, _REP, "GlobalId")]),
                ),
            ),
            _message(
                "MapElement",
                [
                    _field("id", 1, _MSG, type_name="GlobalId"),
                    _field("element", 2, _MSG, type_name="MapElement.Element"),
                ],
                nested=(
                    _message(
                        "Element",
                        [
                            _field("lane", 3, _MSG, type_name="Lane", oneof=0),
                            _field("traffic_control_element", 4, _MSG, type_name="TrafficControlElement", oneof=0),
                        ],
                        oneofs=("element",),
                    ),
                ),
            ),
            _message(
                "MapFragment",
                [_field("name", 1, _STRING), _field("elements", 2, _MSG, _REP, "MapElement")],
            ),
        ]
    )
    return fd


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor())


def _cls(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))


MapFragment = _cls("MapFragment")
MapElement = _cls("MapElement")
GlobalId = _cls("GlobalId")
GeoFrame = _cls("GeoFrame")
GeoLocation = _cls("GeoLocation")
Lane = _cls("Lane")
TrafficControlElement = _cls("TrafficControlElement")
