"""The vector map: what lyftprep uses of a Lyft road-network ``MapFragment``, in the dataset's world frame.

Readers (``semantic_map.pb`` → :class:`VectorMap`) and writers (the synthetic generator's road network →
``semantic_map.pb``) meet here, so synthetic and real maps take the same path downstream.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FACE_COLORS = ("RED", "GREEN", "YELLOW")


@dataclass(frozen=True)
class Lane:
    """A lane: left and right boundary polylines (world xyz, metres) in its travel direction."""

    id: str
    left_xyz_m: np.ndarray  # (n, 3) float64
    right_xyz_m: np.ndarray  # (m, 3) float64
    traffic_controls: tuple[str, ...] = ()  # ids of traffic lights and faces that control it
    lanes_ahead: tuple[str, ...] = ()
    adjacent_left: str | None = None
    adjacent_right: str | None = None


@dataclass(frozen=True)
class Crosswalk:
    id: str
    xyz_m: np.ndarray  # (n, 3) float64, the closed outline's vertices


@dataclass(frozen=True)
class TrafficLight:
    id: str
    face_ids: tuple[str, ...]


@dataclass(frozen=True)
class TrafficLightFace:
    id: str
    face_type: str  # the road-network schema's oneof field name, e.g. "signal_red_face"
    color: str  # "RED" | "GREEN" | "YELLOW"


@dataclass
class VectorMap:
    lanes: list[Lane] = field(default_factory=list)
    crosswalks: list[Crosswalk] = field(default_factory=list)
    traffic_lights: list[TrafficLight] = field(default_factory=list)
    faces: list[TrafficLightFace] = field(default_factory=list)
    world_to_ecef: np.ndarray = field(default_factory=lambda: np.eye(4))

    def bounds_m(self) -> np.ndarray:
        """[[x_min, y_min], [x_max, y_max]] over every lane boundary and crosswalk vertex (world)."""
        pts = [lane.left_xyz_m[:, :2] for lane in self.lanes] + [lane.right_xyz_m[:, :2] for lane in self.lanes]
        pts += [cw.xyz_m[:, :2] for cw in self.crosswalks]
        if not pts:
            return np.zeros((2, 2))
        allp = np.concatenate(pts)
        return np.stack([allp.min(axis=0), allp.max(axis=0)])
