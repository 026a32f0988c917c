"""A picture of one sample in the study's figure-1 style: the map crop, agents with a fading history, the AV.

Everything is drawn in the sample's raster frame (CONTRACT.md: the AV at the centre, heading to the right,
512 × 512 at 0.25 m/px by default). Agents are the rows passing the label filter; each history step t−k
(k = P−1 … 0, oldest first) is drawn as a filled box whose opacity and brightness fall with k, so motion
reads as a fading trail; the present boxes get a light outline and a heading tick. The AV uses its own colour.
Pure drawing (numpy/OpenCV); :func:`write_png` is the only I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lyftprep.features.geometry import box_corners_world, invert_rigid, pose_matrices
from lyftprep.scene import Scene

AV_EXTENT_M = (4.87, 1.85)


@dataclass(frozen=True)
class RenderStyle:
    size_px: tuple[int, int] = (512, 512)  # (W, H)
    pixel_size_m: float = 0.25
    history: int = 11  # P: the present and 10 past steps
    fade: float = 0.8  # opacity factor per step back in time
    agent_rgb: tuple[int, int, int] = (50, 140, 255)
    av_rgb: tuple[int, int, int] = (230, 40, 140)
    outline_rgb: tuple[int, int, int] = (245, 245, 245)
    label_threshold: float = 0.5


def raster_from_world_for(scene: Scene, frame: int, style: RenderStyle = RenderStyle()) -> np.ndarray:
    """The sample's ``raster_from_world`` (3×3): ``raster_from_bev @ bev_from_world`` of the AV at ``frame``."""
    w, h = style.size_px
    ps = style.pixel_size_m
    raster_from_bev = np.array([[1 / ps, 0.0, w * 0.5], [0.0, -1 / ps, h - h * 0.5], [0.0, 0.0, 1.0]])
    world_from_bev = pose_matrices(scene.ego_translation_m[frame, :2], scene.ego_yaw_rad[frame])
    return raster_from_bev @ invert_rigid(world_from_bev)


def _blend_polys(img: np.ndarray, polys_px: np.ndarray, rgb, alpha: float, dim: float) -> None:
    """Fill polygons on a copy and blend it in (one opacity for the whole step)."""
    if len(polys_px) == 0 or alpha <= 0:
        return
    layer = img.copy()
    color = tuple(round(c * dim) for c in rgb)
    cv2.fillPoly(layer, list(polys_px), color, lineType=cv2.LINE_AA, shift=9)
    cv2.addWeighted(layer, alpha, img, 1.0 - alpha, 0.0, dst=img)


def _to_px(corners_world: np.ndarray, raster_from_world: np.ndarray) -> np.ndarray:
    px = corners_world @ raster_from_world[:2, :2].T + raster_from_world[:2, 2]
    return (px * 512).astype(np.int64).astype(np.int32)  # shift=9 subpixel, as the rasters


def render_sample(
    scene: Scene, frame: int, map_image: np.ndarray | None = None, style: RenderStyle = RenderStyle()
) -> np.ndarray:
    """(H, W, 3) uint8 RGB figure of ``scene`` at ``frame`` over ``map_image`` (None: white)."""
    if not 0 <= frame < scene.n_frames:
        raise IndexError(f"frame {frame} is outside the scene's {scene.n_frames} frames")
    w, h = style.size_px
    img = np.full((h, w, 3), 255, dtype=np.uint8) if map_image is None else np.array(map_image, dtype=np.uint8)
    if img.shape != (h, w, 3):
        raise ValueError(f"map image has shape {img.shape}, expected {(h, w, 3)}")
    rfw = raster_from_world_for(scene, frame, style)
    passing = scene.label_pass(style.label_threshold)
    # agents present at t (passing the filter) and their rows at earlier steps, by track id
    now = scene.frame_rows(frame)
    tracks = np.unique(scene.track_id[now][passing[now]])
    av_ext = np.array([AV_EXTENT_M])
    for k in range(min(style.history, frame + 1) - 1, -1, -1):  # oldest first
        f = frame - k
        alpha = style.fade**k
        dim = 0.55 + 0.45 * alpha  # older: darker as well as more transparent
        rows = np.arange(scene.agent_offsets[f], scene.agent_offsets[f + 1])
        rows = rows[np.isin(scene.track_id[rows], tracks)]
        if len(rows):
            corners = box_corners_world(scene.centroid_m[rows], scene.yaw_rad[rows], scene.extent_m[rows, :2])
            _blend_polys(img, _to_px(corners, rfw), style.agent_rgb, alpha, dim)
        av = box_corners_world(scene.ego_translation_m[f : f + 1, :2], scene.ego_yaw_rad[f : f + 1], av_ext)
        _blend_polys(img, _to_px(av, rfw), style.av_rgb, alpha, dim)
    # present: outlines and heading ticks
    rows = np.arange(now.start, now.stop)[passing[now]]
    corners = box_corners_world(scene.centroid_m[rows], scene.yaw_rad[rows], scene.extent_m[rows, :2])
    av = box_corners_world(scene.ego_translation_m[frame : frame + 1, :2], scene.ego_yaw_rad[frame : frame + 1], av_ext)
    all_c = np.concatenate([corners, av]) if len(corners) else av
    polys = _to_px(all_c, rfw)
    cv2.polylines(img, list(polys), True, style.outline_rgb, thickness=1, lineType=cv2.LINE_AA, shift=9)
    front = (all_c[:, 2] + all_c[:, 3]) / 2  # corners 2, 3 are the +l/2 side
    centre = all_c.mean(axis=1)
    for a, b in zip(_to_px(centre, rfw), _to_px(front, rfw)):
        cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), style.outline_rgb, 1, cv2.LINE_AA, 9)
    return img


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG (OpenCV writes BGR, hence the conversion)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write '{path}'")
    return path
