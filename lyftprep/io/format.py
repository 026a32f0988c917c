"""The l5kit zarr v2 schema (l5kit 1.5.0 ``zarr_dataset.py``): dtypes, chunking, compressor, root attrs."""

from __future__ import annotations

import numpy as np

from lyftprep.labels import N_LABELS, PERCEPTION_LABELS

SCENE_DTYPE = np.dtype(
    [
        ("frame_index_interval", "<i8", (2,)),
        ("host", "<U16"),
        ("start_time", "<i8"),
        ("end_time", "<i8"),
    ]
)
FRAME_DTYPE = np.dtype(
    [
        ("timestamp", "<i8"),
        ("agent_index_interval", "<i8", (2,)),
        ("traffic_light_faces_index_interval", "<i8", (2,)),
        ("ego_translation", "<f8", (3,)),
        ("ego_rotation", "<f8", (3, 3)),
    ]
)
AGENT_DTYPE = np.dtype(
    [
        ("centroid", "<f8", (2,)),
        ("extent", "<f4", (3,)),
        ("yaw", "<f4"),
        ("velocity", "<f4", (2,)),
        ("track_id", "<u8"),
        ("label_probabilities", "<f4", (N_LABELS,)),
    ]
)
TL_FACE_DTYPE = np.dtype(
    [
        ("face_id", "<U16"),
        ("traffic_light_id", "<U16"),
        ("traffic_light_face_status", "<f4", (3,)),
    ]
)

ARRAY_DTYPES: dict[str, np.dtype] = {
    "scenes": SCENE_DTYPE,
    "frames": FRAME_DTYPE,
    "agents": AGENT_DTYPE,
    "traffic_light_faces": TL_FACE_DTYPE,
}
ARRAY_CHUNKS: dict[str, int] = {
    "scenes": 10_000,
    "frames": 10_000,
    "agents": 20_000,
    "traffic_light_faces": 10_000,
}
FORMAT_VERSION = 2
ROOT_ATTRS = {"format_version": FORMAT_VERSION, "labels": list(PERCEPTION_LABELS)}

# Blosc lz4, clevel 5, byte shuffle: what l5kit writes.
COMPRESSOR_CONFIG = {"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0}

# traffic_light_face_status columns
TL_ACTIVE, TL_INACTIVE, TL_UNKNOWN = 0, 1, 2


def dtype_from_zarr_descr(descr: object) -> np.dtype:
    """numpy dtype from a zarr v2 ``.zarray`` ``dtype`` entry (JSON lists → the tuples numpy wants)."""
    if isinstance(descr, str):
        return np.dtype(descr)
    fields = []
    for field in descr:  # type: ignore[union-attr]
        name, base = field[0], field[1]
        if isinstance(base, list):  # nested structured field
            base = dtype_from_zarr_descr(base)
        if len(field) > 2:
            fields.append((name, base, tuple(field[2])))
        else:
            fields.append((name, base))
    return np.dtype(fields)


def zarr_descr(dtype: np.dtype) -> list:
    """The ``.zarray`` ``dtype`` entry l5kit (zarr 2) writes for a structured dtype."""
    out = []
    for name in dtype.names or ():
        sub = dtype.fields[name][0]
        if sub.subdtype is not None:
            base, shape = sub.subdtype
            out.append([name, base.str, list(shape)])
        else:
            out.append([name, sub.str])
    return out
