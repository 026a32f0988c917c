"""l5kit's ``semantic_debug`` drawing, as pure functions: prepared geometry and a direct per-frame renderer.

The conventions (``maps/README.md`` of the shared data; l5kit 1.5.0 ``SemanticRasterizer``): white background;
each lane is one polygon (its left boundary, then its right boundary reversed, both interpolated to 20 points
evenly spaced along their length) filled in its own ``fillPoly`` call with ROAD; then both boundaries as open
1-px polylines, one call per colour in the order each colour first appears; then every crosswalk as a closed
polyline. All drawing is anti-aliased (``LINE_AA``) at ``shift=9`` with coordinates ×512 truncated toward zero.

:func:`render_direct` reproduces l5kit bit for bit (checked on map A's 20 reference frames); the global raster
(:mod:`lyftprep.maps.raster`) draws the same primitives once in a world-aligned frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lyftprep.maps.lights import COLOR_NAMES, LightGroups, light_groups
from lyftprep.maps.vector import VectorMap

INTERPOLATION_POINTS = 20
SHIFT_BITS = 9
SHIFT_SCALE = 1 << SHIFT_BITS
WHITE_RGB = (255, 255, 255)
ROAD_RGB = (17, 17, 31)
CROSSWALK_RGB = (255, 117, 69)
LANE_NOTL_RGB = (255, 217, 82)
# colour code (lyftprep.maps.lights.COLOR_NAMES order) -> RGB
CODE_RGB = np.array([LANE_NOTL_RGB, (255, 0, 0), (0, 255, 0), (255, 255, 0)], dtype=np.uint8)
assert len(CODE_RGB) == len(COLOR_NAMES)


def interpolate_polyline(xyz: np.ndarray, n_points: int) -> np.ndarray:
    """``n_points`` evenly spaced along the polyline's length (l5kit ``INTER_ENSURE_LEN``)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=-1))])
    steps = np.linspace(0.0, cum[-1], n_points)
    return np.stack([np.interp(steps, cum, xyz[:, k]) for k in range(xyz.shape[1])], axis=-1)


@dataclass(frozen=True)
class MapGeometry:
    """What drawing needs, as arrays (world xy, metres), in map order."""

    lane_ids: tuple[str, ...]
    left_xy: np.ndarray  # (L, n, 2) interpolated left boundaries
    right_xy: np.ndarray  # (L, n, 2) interpolated right boundaries
    lane_bounds: np.ndarray  # (L, 2, 2) [[x_min, y_min], [x_max, y_max]] over the raw vertices (l5kit's bounds)
    lane_group: np.ndarray  # (L,) int32 light group, 0 = uncontrolled
    crosswalk_xy: tuple[np.ndarray, ...]  # (k, 2) closed outlines
    crosswalk_bounds: np.ndarray  # (C, 2, 2)
    groups: LightGroups

    @classmethod
    def from_vector_map(cls, vmap: VectorMap, n_points: int = INTERPOLATION_POINTS) -> MapGeometry:
        n = len(vmap.lanes)
        left = np.zeros((n, n_points, 2))
        right = np.zeros((n, n_points, 2))
        bounds = np.zeros((n, 2, 2))
        for j, lane in enumerate(vmap.lanes):
            left[j] = interpolate_polyline(lane.left_xyz_m, n_points)[:, :2]
            right[j] = interpolate_polyline(lane.right_xyz_m, n_points)[:, :2]
            both = np.concatenate([lane.left_xyz_m[:, :2], lane.right_xyz_m[:, :2]])
            bounds[j] = [both.min(axis=0), both.max(axis=0)]
        cws = tuple(np.asarray(c.xyz_m, dtype=np.float64)[:, :2] for c in vmap.crosswalks)
        cw_bounds = np.array([[c.min(axis=0), c.max(axis=0)] for c in cws]).reshape(-1, 2, 2)
        groups, lane_group = light_groups(vmap)
        return cls(tuple(lane.id for lane in vmap.lanes), left, right, bounds, lane_group, cws, cw_bounds, groups)

    def group_bounds(self) -> np.ndarray:
        """(G, 2, 2) world bounds of each light group's lane lines (index g-1)."""
        g_max = self.groups.n_groups
        out = np.tile(np.array([[np.inf, np.inf], [-np.inf, -np.inf]]), (g_max, 1, 1))
        for j in np.flatnonzero(self.lane_group):
            g = self.lane_group[j] - 1
            pts = np.concatenate([self.left_xy[j], self.right_xy[j]])
            out[g, 0] = np.minimum(out[g, 0], pts.min(axis=0))
            out[g, 1] = np.maximum(out[g, 1], pts.max(axis=0))
        return out


def to_subpixel(xy_px: np.ndarray) -> np.ndarray:
    """Pixel coordinates → int32 at ``shift=9``, truncated toward zero as l5kit's ``cv2_subpixel``."""
    return (np.asarray(xy_px) * SHIFT_SCALE).astype(np.int64).astype(np.int32)


def transform_xy(xy: np.ndarray, m33: np.ndarray) -> np.ndarray:
    """Row-vector points through a 3×3 affine (l5kit ``transform_points``)."""
    return xy @ m33[:2, :2].T + m33[:2, 2]


def lane_polygons_px(geom: MapGeometry, lanes: np.ndarray, m33: np.ndarray) -> np.ndarray:
    """(k, 2n, 2) int32 subpixel polygons (left, then right reversed) of the selected lanes."""
    poly = np.concatenate([geom.left_xy[lanes], geom.right_xy[lanes, ::-1]], axis=1)
    return to_subpixel(transform_xy(poly.reshape(-1, 2), m33)).reshape(len(lanes), -1, 2)


def fill_lanes(img: np.ndarray, polys: np.ndarray) -> None:
    """One ``fillPoly`` per lane (one call for all would cancel overlaps, even-odd)."""
    for poly in polys:
        cv2.fillPoly(img, [poly], ROAD_RGB, lineType=cv2.LINE_AA, shift=SHIFT_BITS)


def boundary_lines(polys: np.ndarray) -> list[np.ndarray]:
    """Both boundaries of each lane polygon as open polylines (left, right reversed), l5kit's order."""
    n = polys.shape[1] // 2
    out = []
    for poly in polys:
        out += [poly[:n], poly[n:]]
    return out


def crosswalk_lines_px(geom: MapGeometry, idx: np.ndarray, m33: np.ndarray) -> list[np.ndarray]:
    return [to_subpixel(transform_xy(geom.crosswalk_xy[i], m33)) for i in idx]


def indices_in_bounds(center_xy: np.ndarray, bounds: np.ndarray, half_extent_m: float) -> np.ndarray:
    """Elements whose bounds grown by ``half_extent_m`` contain the centre (strict, as l5kit)."""
    x, y = center_xy
    inside = (
        (x > bounds[:, 0, 0] - half_extent_m)
        & (y > bounds[:, 0, 1] - half_extent_m)
        & (x < bounds[:, 1, 0] + half_extent_m)
        & (y < bounds[:, 1, 1] + half_extent_m)
    )
    return np.flatnonzero(inside)


def render_direct(
    geom: MapGeometry, raster_from_world: np.ndarray, codes: np.ndarray, size_px: tuple[int, int] = (512, 512)
) -> np.ndarray:
    """The frame's semantic image drawn directly, as l5kit's ``SemanticRasterizer`` (H, W, 3) uint8 RGB.

    ``codes`` is the per-group colour code vector (:func:`lyftprep.maps.lights.group_codes`); ``size_px`` is
    (W, H). Lanes and crosswalks are selected as l5kit does: bounds grown by half the raster diagonal.
    """
    w, h = size_px
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    world_from_raster = np.linalg.inv(raster_from_world)
    center = transform_xy(np.array([[w * 0.5, h * 0.5]]), world_from_raster)[0]
    pixel_size_m = float(np.sqrt(abs(np.linalg.det(world_from_raster[:2, :2]))))
    half_extent = float(np.linalg.norm(np.array([w, h]) * pixel_size_m)) / 2
    lanes = indices_in_bounds(center, geom.lane_bounds, half_extent)
    if len(lanes):
        polys = lane_polygons_px(geom, lanes, raster_from_world)
        fill_lanes(img, polys)
        lines = boundary_lines(polys)
        lane_codes = codes[geom.lane_group[lanes]]
        for code in dict.fromkeys(lane_codes.tolist()):  # colours in order of first appearance
            sel = [lines[2 * k + s] for k in np.flatnonzero(lane_codes == code) for s in (0, 1)]
            cv2.polylines(
                img, sel, False, tuple(int(v) for v in CODE_RGB[code]), lineType=cv2.LINE_AA, shift=SHIFT_BITS
            )
    cws = indices_in_bounds(center, geom.crosswalk_bounds, half_extent)
    if len(cws):
        cv2.polylines(
            img,
            crosswalk_lines_px(geom, cws, raster_from_world),
            True,
            CROSSWALK_RGB,
            lineType=cv2.LINE_AA,
            shift=SHIFT_BITS,
        )
    return img
