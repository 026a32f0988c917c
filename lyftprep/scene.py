"""A scene as typed per-field numpy arrays (structure of arrays) with frame offsets.

This is the one in-memory form every numeric stage consumes (features, tracking, synthetic noise), whatever
produced the scene. Rows are the scene's agent rows in storage order (frame by frame); ``agent_offsets[f]``
to ``agent_offsets[f + 1]`` are frame ``f``'s rows, so per-frame slicing costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyftprep.labels import DEFAULT_FILTER_THRESHOLD, passes_label_filter


@dataclass(frozen=True)
class Scene:
    """One scene. World frame, metres, radians, nanoseconds; frame indices are scene-relative."""

    scene_index: int
    host: str
    timestamp_ns: np.ndarray  # (F,) int64
    ego_translation_m: np.ndarray  # (F, 3) float64, world
    ego_rotation: np.ndarray  # (F, 3, 3) float64
    agent_offsets: np.ndarray  # (F + 1,) int64, scene-relative agent row of each frame's first agent
    centroid_m: np.ndarray  # (N, 2) float64, world
    extent_m: np.ndarray  # (N, 3) float32, (length, width, height)
    yaw_rad: np.ndarray  # (N,) float32, world
    velocity_mps: np.ndarray  # (N, 2) float32, as stored (l5kit does not use it)
    track_id: np.ndarray  # (N,) int64, the dataset's identities
    label_probabilities: np.ndarray  # (N, 17) float32
    tl_offsets: np.ndarray  # (F + 1,) int64, scene-relative traffic-light-face row of each frame
    tl_face_id: np.ndarray  # (M,) <U16
    tl_light_id: np.ndarray  # (M,) <U16
    tl_face_status: np.ndarray  # (M, 3) float32, (ACTIVE, INACTIVE, UNKNOWN)
    agent_row0: int = 0  # global row (in the store's ``agents``) of the scene's first agent
    frame0: int = 0  # global index (in the store's ``frames``) of the scene's first frame
    start_time_ns: int | None = None  # the ``scenes`` row's times; None: first/last frame timestamp
    end_time_ns: int | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_frames(self) -> int:
        return int(self.timestamp_ns.shape[0])

    @property
    def n_agents(self) -> int:
        return int(self.centroid_m.shape[0])

    @property
    def agent_frame(self) -> np.ndarray:
        """(N,) int64: the scene-relative frame of every agent row."""
        if "agent_frame" not in self._cache:
            counts = np.diff(self.agent_offsets)
            self._cache["agent_frame"] = np.repeat(np.arange(self.n_frames, dtype=np.int64), counts)
        return self._cache["agent_frame"]

    @property
    def ego_yaw_rad(self) -> np.ndarray:
        """(F,) float64: the AV's yaw, ``atan2(R[1,0], R[0,0])`` (equals l5kit's ``rotation33_as_yaw``)."""
        if "ego_yaw" not in self._cache:
            r = self.ego_rotation
            self._cache["ego_yaw"] = np.arctan2(r[:, 1, 0], r[:, 0, 0])
        return self._cache["ego_yaw"]

    def label_pass(self, threshold: float = DEFAULT_FILTER_THRESHOLD) -> np.ndarray:
        """(N,) bool: l5kit's label filter at ``threshold``."""
        key = ("label_pass", float(threshold))
        if key not in self._cache:
            self._cache[key] = passes_label_filter(self.label_probabilities, threshold)
        return self._cache[key]

    def frame_rows(self, frame: int) -> slice:
        """The scene-relative agent rows of ``frame``."""
        return slice(int(self.agent_offsets[frame]), int(self.agent_offsets[frame + 1]))

    def with_track_ids(self, track_id: np.ndarray) -> Scene:
        """The same scene with other identities (a noise setting's), everything else shared."""
        track_id = np.asarray(track_id, dtype=np.int64)
        if track_id.shape != self.track_id.shape:
            raise ValueError(f"track_id shape {track_id.shape} != {self.track_id.shape}")
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__ if name != "_cache"}
        fields["track_id"] = track_id
        return Scene(**fields)
