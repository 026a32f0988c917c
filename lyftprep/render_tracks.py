"""Seeing a noise setting: the ground truth beside what a setting's detections and identities make of it.

Each frame is two panels in the AV's raster frame (heading right, the AV at the centre): on the left the clean
scene's label-filtered boxes coloured by dataset identity; on the right the setting's detections that pass the
label filter, coloured by the identity the setting gives them (filled: confirmed; outline only: unconfirmed), with
the errors marked — a **switch** (a yellow ring: the row's object was last seen under another identity), a
**false** detection (a red cross: no real object behind it) and a **missed** object (a dashed grey outline at the
true box: a filtered object of this frame no detection stands for). A colour is the identity's, so a box that
changes colour between frames changed identity. Pure drawing (numpy/OpenCV); :func:`write_gif` is the only I/O
(Pillow, which the torch extra brings).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lyftprep.features.geometry import box_corners_world
from lyftprep.render import AV_EXTENT_M, RenderStyle, raster_from_world_for
from lyftprep.scene import Scene
from lyftprep.tracking.perception import Detections
from lyftprep.tracking.settings import Identities

SWITCH_RGB = (255, 200, 0)
FALSE_RGB = (230, 20, 20)
MISSED_RGB = (120, 120, 120)
TEXT_RGB = (20, 20, 20)
TRACKING_STYLE = RenderStyle(size_px=(384, 384), pixel_size_m=0.4)  # 154 m across: the tracker's neighbourhood


@dataclass(frozen=True)
class TrackingMarks:
    """Per detection row: a switch, a false positive; per frame: the ground-truth rows no detection stands for."""

    switch: np.ndarray  # (N_det,) bool
    false: np.ndarray  # (N_det,) bool
    missed: np.ndarray  # (N_gt,) bool over the clean scene's rows


def tracking_marks(scene: Scene, det: Detections, ident: Identities, label_threshold: float = 0.5) -> TrackingMarks:
    """Where the setting errs, from the detections' provenance (``source_row``) and identities."""
    s = det.scene
    shown = s.label_pass(label_threshold)
    real = det.source_row >= 0
    obj = np.where(real, scene.track_id[np.maximum(det.source_row, 0)], -1)
    rows = np.flatnonzero(shown & real)
    order = rows[np.lexsort((s.agent_frame[rows], obj[rows]))]
    same_obj = obj[order][1:] == obj[order][:-1]
    changed = same_obj & (ident.track_id[order][1:] != ident.track_id[order][:-1])
    switch = np.zeros(s.n_agents, dtype=bool)
    switch[order[1:][changed]] = True
    gt = scene.label_pass(label_threshold)
    seen = np.zeros(scene.n_agents, dtype=bool)
    # an object counts as seen in frame f when some shown detection of frame f comes from it (any of its rows:
    # with latency that is an older row of the same object)
    key_det = s.agent_frame[rows] * (int(scene.track_id.max(initial=0)) + 1) + obj[rows]
    key_gt = scene.agent_frame * (int(scene.track_id.max(initial=0)) + 1) + scene.track_id
    seen[np.isin(key_gt, key_det)] = True
    return TrackingMarks(switch=switch, false=shown & ~real, missed=gt & ~seen)


def identity_rgb(ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: a stable, well-spread colour per identity (golden-ratio hues)."""
    hue = (np.asarray(ids, dtype=np.int64) * 0.6180339887) % 1.0
    hsv = np.stack([hue * 179, np.full_like(hue, 200), np.full_like(hue, 230)], axis=1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def _px(points_world: np.ndarray, rfw: np.ndarray) -> np.ndarray:
    return ((points_world @ rfw[:2, :2].T + rfw[:2, 2]) * 16).astype(np.int64).astype(np.int32)  # shift=4


def _boxes(img, scene: Scene, rows: np.ndarray, rfw, colours, filled: np.ndarray) -> None:
    if rows.shape[0] == 0:
        return
    corners = box_corners_world(scene.centroid_m[rows], scene.yaw_rad[rows], scene.extent_m[rows, :2])
    polys = _px(corners, rfw)
    for poly, rgb, fill in zip(polys, colours, filled):
        colour = tuple(int(c) for c in rgb)
        if fill:
            cv2.fillPoly(img, [poly], colour, lineType=cv2.LINE_AA, shift=4)
        cv2.polylines(img, [poly], True, colour if not fill else (60, 60, 60), 1, cv2.LINE_AA, shift=4)


def _panel(scene: Scene, frame: int, style: RenderStyle, title: str) -> tuple[np.ndarray, np.ndarray]:
    w, h = style.size_px
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    rfw = raster_from_world_for(scene, frame, style)
    av = box_corners_world(scene.ego_translation_m[frame : frame + 1, :2], scene.ego_yaw_rad[frame : frame + 1],
                           np.array([AV_EXTENT_M]))  # fmt: skip
    cv2.fillPoly(img, list(_px(av, rfw)), style.av_rgb, lineType=cv2.LINE_AA, shift=4)
    cv2.putText(img, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, TEXT_RGB, 1, cv2.LINE_AA)
    return img, rfw


def render_tracking_frame(
    scene: Scene,
    det: Detections,
    ident: Identities,
    marks: TrackingMarks,
    frame: int,
    name: str,
    style: RenderStyle = TRACKING_STYLE,
) -> np.ndarray:
    """(H, 2W, 3) uint8 RGB: ground truth (left) and the setting ``name`` (right) at ``frame``."""
    if not 0 <= frame < scene.n_frames:
        raise IndexError(f"frame {frame} is outside the scene's {scene.n_frames} frames")
    thr = style.label_threshold
    left, rfw = _panel(scene, frame, style, f"ground truth  frame {frame}")
    gt_rows = np.arange(*scene.agent_offsets[frame : frame + 2])
    gt_rows = gt_rows[scene.label_pass(thr)[gt_rows]]
    _boxes(left, scene, gt_rows, rfw, identity_rgb(scene.track_id[gt_rows]), np.ones(gt_rows.shape[0], bool))

    right, _ = _panel(scene, frame, style, name)
    miss = gt_rows[marks.missed[gt_rows]]
    if miss.shape[0]:
        corners = box_corners_world(scene.centroid_m[miss], scene.yaw_rad[miss], scene.extent_m[miss, :2])
        for poly in _px(corners, rfw):
            for a, b in zip(poly, np.roll(poly, -1, axis=0)):  # dashed: every other fifth of each side
                for t0 in (0.0, 0.4, 0.8):
                    p = (a + (b - a) * t0).astype(np.int32)
                    q = (a + (b - a) * min(t0 + 0.2, 1.0)).astype(np.int32)
                    cv2.line(right, tuple(p), tuple(q), MISSED_RGB, 1, cv2.LINE_AA, shift=4)
    s = det.scene
    rows = np.arange(*s.agent_offsets[frame : frame + 2])
    rows = rows[s.label_pass(thr)[rows]]
    _boxes(right, s, rows, rfw, identity_rgb(ident.track_id[rows]), np.asarray(ident.confirmed)[rows])
    centre = _px(s.centroid_m[rows], rfw)
    for c, is_sw, is_fp in zip(centre, marks.switch[rows], marks.false[rows]):
        if is_sw:
            cv2.circle(right, tuple(c), 9 * 16, SWITCH_RGB, 2, cv2.LINE_AA, shift=4)
        if is_fp:
            d = 5 * 16
            cv2.line(right, (c[0] - d, c[1] - d), (c[0] + d, c[1] + d), FALSE_RGB, 2, cv2.LINE_AA, shift=4)
            cv2.line(right, (c[0] - d, c[1] + d), (c[0] + d, c[1] - d), FALSE_RGB, 2, cv2.LINE_AA, shift=4)
    n_sw, n_fp, n_miss = int(marks.switch[rows].sum()), int(marks.false[rows].sum()), int(miss.shape[0])
    legend = f"switch {n_sw}  false {n_fp}  missed {n_miss}"
    cv2.putText(right, legend, (6, style.size_px[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT_RGB, 1, cv2.LINE_AA)
    sep = np.full((style.size_px[1], 2, 3), 90, dtype=np.uint8)
    return np.concatenate([left, sep, right], axis=1)


def write_gif(path: str | Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """An animated GIF of RGB frames (Pillow; ``lyftprep[torch]`` installs it through matplotlib)."""
    try:
        from PIL import Image
    except ImportError as exc:  # pragma: no cover - the torch extra brings it
        raise RuntimeError("writing a GIF needs Pillow (pip install 'lyftprep[torch]' or pillow)") from exc
    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, optimize=True)
    return path
