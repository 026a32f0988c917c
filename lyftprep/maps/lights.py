"""Traffic-light state: which lanes a frame's ACTIVE faces recolour, as a compact per-frame vector.

l5kit colours a lane by any of its ``traffic_controls`` ids that is an ACTIVE face in the frame. Lanes whose
sets of face ids are equal always take the same colour, so they form one **light group** (index 1..G; 0 =
a lane with no face, always ``LANE_NOTL``). The global raster stores, per pixel, the group of the controlled
lane line drawn there; a frame only needs the colour of each group that is lit.

Per-frame state (what a sample stores): a sorted int32 vector of ``group * 4 + colour_code`` for every lit
group, colour codes ``1 RED, 2 GREEN, 3 YELLOW`` (0 = ``LANE_NOTL``, never stored). Typically a handful of
values per frame. A group with several active faces of different colours takes the highest of
RED > YELLOW > GREEN (l5kit's ``get_tl_feature_for_lane`` priority; its semantic rasteriser instead keeps
whichever face a Python set yields last, which depends on ``PYTHONHASHSEED``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyftprep.maps.vector import VectorMap

COLOR_NAMES = ("LANE_NOTL", "RED", "GREEN", "YELLOW")
COLOR_CODE = {name: code for code, name in enumerate(COLOR_NAMES)}
_PRIORITY = np.array([0, 3, 1, 2], dtype=np.int8)  # by code: NOTL < GREEN < YELLOW < RED


@dataclass(frozen=True)
class LightGroups:
    """Light groups of a map: ``group_faces[g - 1]`` are the face ids of group ``g``."""

    group_faces: tuple[tuple[str, ...], ...]
    face_code: dict[str, int]  # face id -> colour code (1..3), for every face of the map

    @property
    def n_groups(self) -> int:
        return len(self.group_faces)

    def face_to_groups(self) -> dict[str, tuple[int, ...]]:
        out: dict[str, list[int]] = {}
        for g, faces in enumerate(self.group_faces, start=1):
            for f in faces:
                out.setdefault(f, []).append(g)
        return {f: tuple(gs) for f, gs in out.items()}

    def to_json(self) -> dict:
        return {"group_faces": [list(f) for f in self.group_faces], "face_code": dict(sorted(self.face_code.items()))}

    @classmethod
    def from_json(cls, obj: dict) -> LightGroups:
        return cls(tuple(tuple(f) for f in obj["group_faces"]), {k: int(v) for k, v in obj["face_code"].items()})


def light_groups(vmap: VectorMap) -> tuple[LightGroups, np.ndarray]:
    """The map's light groups and each lane's group (``(L,) int32``, 0 = uncontrolled), in first-seen order."""
    face_code = {f.id: COLOR_CODE[f.color] for f in vmap.faces}
    index: dict[tuple[str, ...], int] = {}
    lane_group = np.zeros(len(vmap.lanes), dtype=np.int32)
    for j, lane in enumerate(vmap.lanes):
        key = tuple(sorted({t for t in lane.traffic_controls if t in face_code}))
        if key:
            lane_group[j] = index.setdefault(key, len(index) + 1)
    return LightGroups(tuple(index), face_code), lane_group


class LightStateEncoder:
    """Turns a frame's faces into the packed state; precomputes the face → group table once per map."""

    def __init__(self, groups: LightGroups) -> None:
        self.n_groups = groups.n_groups
        self._face_groups = groups.face_to_groups()
        self._face_code = groups.face_code

    def encode(self, face_ids: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Packed state from face ids and a boolean ACTIVE mask (``tl_face_status[:, 0] > 0``)."""
        best: dict[int, int] = {}
        for fid in np.asarray(face_ids)[np.asarray(active, dtype=bool)].tolist():
            code = self._face_code.get(fid)
            if code is None:
                continue  # a face the map does not know: l5kit could not colour it either
            for g in self._face_groups.get(fid, ()):
                old = best.get(g, 0)
                if _PRIORITY[code] > _PRIORITY[old]:
                    best[g] = code
        return np.array(sorted(g * 4 + c for g, c in best.items()), dtype=np.int32)


def light_state_from_faces(groups: LightGroups, face_ids: np.ndarray, face_status: np.ndarray) -> np.ndarray:
    """Packed per-frame state from a frame's ``tl_face_id`` (M,) and ``tl_face_status`` (M, 3)."""
    status = np.asarray(face_status).reshape(-1, 3) if len(face_ids) else np.zeros((0, 3))
    return LightStateEncoder(groups).encode(face_ids, status[:, 0] > 0)


def light_state_for_frame(encoder: LightStateEncoder, scene, frame: int) -> np.ndarray:
    """Packed state of ``scene``'s frame ``frame`` (scene-relative index)."""
    lo, hi = int(scene.tl_offsets[frame]), int(scene.tl_offsets[frame + 1])
    return encoder.encode(scene.tl_face_id[lo:hi], scene.tl_face_status[lo:hi, 0] > 0)


def group_codes(state: np.ndarray, n_groups: int) -> np.ndarray:
    """``(n_groups + 1,) uint8`` colour code per group (index 0 = uncontrolled, always 0) from a packed state."""
    codes = np.zeros(n_groups + 1, dtype=np.uint8)
    state = np.asarray(state, dtype=np.int64)
    if state.size:
        g, c = state // 4, state % 4
        if g.max() > n_groups or g.min() < 1:
            raise ValueError(f"light state names group {int(g.max())} but the map has {n_groups} groups")
        codes[g] = c
    return codes
