"""Geodesy of the road-network format: local ENU centimetre deltas ↔ ECEF ↔ the dataset's world frame.

Each map element stores its vertices as east/north/up centimetre deltas in a local tangent frame whose origin
is a lat/lng (×1e7) on the WGS84 ellipsoid at height 0 (l5kit ignores the origin's altitude and bearing).
``meta.json``'s ``world_to_ecef`` (4×4) ties the dataset's world frame to ECEF. The formulas are the standard
WGS84 ones (the same that pymap3d's ``enu2ecef``/``geodetic2ecef`` evaluate for l5kit); pure numpy, no I/O.
"""

from __future__ import annotations

import numpy as np

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)


def geodetic_to_ecef(lat_deg: np.ndarray | float, lng_deg: np.ndarray | float, alt_m: np.ndarray | float = 0.0):
    """ECEF (x, y, z) metres of WGS84 latitude/longitude (degrees) and ellipsoidal height."""
    lat, lng = np.radians(lat_deg), np.radians(lng_deg)
    sin_lat = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    x = (n + alt_m) * np.cos(lat) * np.cos(lng)
    y = (n + alt_m) * np.cos(lat) * np.sin(lng)
    z = (n * (WGS84_B_M / WGS84_A_M) ** 2 + alt_m) * sin_lat
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1)


def ecef_to_lat_lng_deg(xyz_m: np.ndarray) -> tuple[float, float]:
    """Latitude and longitude (degrees) of one ECEF point, by Bowring's iteration (converges to < 1e-12 rad)."""
    x, y, z = (float(v) for v in np.asarray(xyz_m, dtype=np.float64)[:3])
    lng = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(10):
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n if abs(np.cos(lat)) > 1e-12 else abs(z) - WGS84_B_M
        new = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + alt)))
        if abs(new - lat) < 1e-14:
            lat = new
            break
        lat = new
    return float(np.degrees(lat)), float(np.degrees(lng))


def _ecef_from_enu_rotation(lat_deg: float, lng_deg: float) -> np.ndarray:
    """3×3 rotation whose columns are the local east, north, up unit vectors in ECEF."""
    lat, lng = np.radians(lat_deg), np.radians(lng_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lng), np.cos(lng)
    return np.array([[-so, -sl * co, cl * co], [co, -sl * so, cl * so], [0.0, cl, sl]])


def enu_to_ecef(enu_m: np.ndarray, lat0_deg: float, lng0_deg: float) -> np.ndarray:
    """(n, 3) ENU metres around (lat0, lng0, height 0) → (n, 3) ECEF metres."""
    origin = geodetic_to_ecef(lat0_deg, lng0_deg, 0.0)
    return np.asarray(enu_m, dtype=np.float64) @ _ecef_from_enu_rotation(lat0_deg, lng0_deg).T + origin


def ecef_to_enu(ecef_m: np.ndarray, lat0_deg: float, lng0_deg: float) -> np.ndarray:
    """Inverse of :func:`enu_to_ecef`."""
    origin = geodetic_to_ecef(lat0_deg, lng0_deg, 0.0)
    return (np.asarray(ecef_m, dtype=np.float64) - origin) @ _ecef_from_enu_rotation(lat0_deg, lng0_deg)


def apply_affine_3d(xyz: np.ndarray, m44: np.ndarray) -> np.ndarray:
    """Row-vector points ``xyz @ M[:3,:3].T + M[:3,3]`` (l5kit's ``transform_points`` for 3-D)."""
    return np.asarray(xyz, dtype=np.float64) @ m44[:3, :3].T + m44[:3, 3]


def deltas_cm_to_world(
    dx_cm: np.ndarray, dy_cm: np.ndarray, dz_cm: np.ndarray, lat_e7: int, lng_e7: int, ecef_to_world: np.ndarray
) -> np.ndarray:
    """Stored centimetre deltas (first = offset from the origin, then steps) → (n, 3) world metres."""
    enu = np.stack(
        [np.cumsum(np.asarray(d, dtype=np.float64) / 100.0) for d in (dx_cm, dy_cm, dz_cm)], axis=-1
    ).reshape(-1, 3)
    return apply_affine_3d(enu_to_ecef(enu, lat_e7 / 1e7, lng_e7 / 1e7), ecef_to_world)


def origin_e7(xyz0_m: np.ndarray, world_to_ecef: np.ndarray) -> tuple[int, int]:
    """(lat_e7, lng_e7) of one world point, rounded to the format's 1e-7 degree."""
    lat, lng = ecef_to_lat_lng_deg(
        apply_affine_3d(np.asarray(xyz0_m, dtype=np.float64).reshape(1, 3), world_to_ecef)[0]
    )
    return round(lat * 1e7), round(lng * 1e7)


def world_to_deltas_cm(xyz_m: np.ndarray, world_to_ecef: np.ndarray, lat_e7: int, lng_e7: int) -> np.ndarray:
    """(n, 3) world metres → (3, n) int64 centimetre deltas in the ENU frame at (lat_e7, lng_e7).

    The absolute ENU positions are rounded to centimetres before differencing, so the error stays ≤ 0.5 cm per
    axis for every vertex instead of accumulating along the polyline.
    """
    ecef = apply_affine_3d(np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3), world_to_ecef)
    enu_cm = np.rint(ecef_to_enu(ecef, lat_e7 / 1e7, lng_e7 / 1e7) * 100.0).astype(np.int64)
    return np.diff(enu_cm, axis=0, prepend=np.zeros((1, 3), dtype=np.int64)).T


def inv_affine(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3×3 affine (closed form: ~20× cheaper than ``np.linalg.inv`` for one small matrix)."""
    a, b, c = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    d, e, f = float(m[1, 0]), float(m[1, 1]), float(m[1, 2])
    det = a * e - b * d
    return np.array(
        [[e / det, -b / det, (b * f - c * e) / det], [-d / det, a / det, (c * d - a * f) / det], [0, 0, 1.0]]
    )
