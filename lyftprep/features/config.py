"""Feature parameters: one typed, hashable record of everything that changes a sample's tensors."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

import numpy as np

# l5kit's EGO_EXTENT_LENGTH / EGO_EXTENT_WIDTH (rasterization/rasterizer.py)
EGO_EXTENT_M = (4.87, 1.85)


@dataclass(frozen=True)
class FeatureParams:
    """Raster, history and sampling parameters (defaults: the study's 512², 0.25 m/px, P = 11, H = 50)."""

    raster_size_px: tuple[int, int] = (512, 512)  # (W, H)
    pixel_size_m: float = 0.25
    ego_center: tuple[float, float] = (0.5, 0.5)  # l5kit's ego_center, with set_origin_to_bottom=True
    history_steps: int = 11  # P: present + 10 past frames
    future_steps: int = 50  # H
    output_grid: int = 128  # S: S × S cells
    filter_threshold: float = 0.5
    min_history_frames: int = 1  # a sample needs at least this many past frames in its scene
    min_future_frames: int = 1
    frame_stride: int = 1
    step_time_s: float = 0.1
    speed_window_steps: int = 5  # speed_mps: centre displacement over up to this many past steps
    render_ego_history: bool = True

    def __post_init__(self) -> None:
        w, h = self.raster_size_px
        if w % self.output_grid or h % self.output_grid:
            raise ValueError(
                f"raster size {self.raster_size_px} is not a multiple of the output grid {self.output_grid}"
            )
        if self.history_steps < 1 or self.future_steps < 1:
            raise ValueError("history_steps and future_steps must be >= 1")
        if self.frame_stride < 1:
            raise ValueError("frame_stride must be >= 1")
        if self.pixel_size_m <= 0:
            raise ValueError("pixel_size_m must be > 0")

    @property
    def cell_px(self) -> int:
        """Raster pixels per output-grid cell along one axis (default 4)."""
        return self.raster_size_px[0] // self.output_grid

    def raster_from_bev(self) -> np.ndarray:
        """l5kit's ``raster_from_local`` with ``set_origin_to_bottom=True`` (CONTRACT.md: Raster)."""
        w, h = self.raster_size_px
        ex, ey = self.ego_center
        s = 1.0 / self.pixel_size_m
        return np.array([[s, 0.0, ex * w], [0.0, -s, h - ey * h], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        return asdict(self)

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]
