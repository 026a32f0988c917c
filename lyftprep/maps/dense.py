"""A dense synthetic road network with the real Lyft map's size: a city route of ~20 km, 15,242 elements.

Used to measure map cost where l5kit is slow (many lanes within 90 m of the raster centre) and as a map the
raster code has never been tuned on. The city is a jittered street grid, rotated; the route is a monotone
walk over it (east runs and north/south runs, so no street is visited twice). Per block of the route:
3 lanes per direction split into 8 lane segments, cross-street stubs, junction lanes (through, left, right),
4 crosswalks, and per approach a 3-face light over the through lanes and a left-arrow light over the turn
lane, each lane listing its light and all the light's faces in ``traffic_controls`` (the Lyft convention).
Everything is a :class:`~lyftprep.maps.vector.VectorMap`, written with ``write_semantic_map`` like any map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyftprep.maps.vector import Crosswalk, Lane, TrafficLight, TrafficLightFace, VectorMap

LANE_WIDTH_M = 3.5
FACE_TYPES = {
    "ball": (("signal_red_face", "RED"), ("signal_yellow_face", "YELLOW"), ("signal_green_face", "GREEN")),
    "left": (
        ("signal_left_arrow_red_face", "RED"),
        ("signal_left_arrow_yellow_face", "YELLOW"),
        ("signal_left_arrow_green_face", "GREEN"),
    ),
}


@dataclass
class DenseMap:
    vmap: VectorMap
    route_xy_m: np.ndarray  # (n, 2) the ego lane's centre line along the route, 1 m apart
    route_yaw_rad: np.ndarray  # (n,)
    route_length_m: float
    light_faces: dict[str, tuple[str, ...]]  # light id -> (red, yellow, green) face ids


class _Builder:
    def __init__(self, rng: np.random.Generator, n_lanes_per_dir: int, n_segments: int, z_m: float) -> None:
        self.rng = rng
        self.k = n_lanes_per_dir
        self.n_segments = n_segments
        self.z_m = z_m
        self.lanes: list[Lane] = []
        self.crosswalks: list[Crosswalk] = []
        self.lights: list[TrafficLight] = []
        self.faces: list[TrafficLightFace] = []
        self._next = 0

    def count(self) -> int:
        return len(self.lanes) + len(self.crosswalks) + len(self.lights) + len(self.faces)

    def new_id(self, prefix: str) -> str:
        self._next += 1
        return f"{prefix}{self._next:05x}"

    def _poly(self, a: np.ndarray, b: np.ndarray, spacing_m: float) -> np.ndarray:
        n = max(2, int(np.linalg.norm(b - a) / spacing_m) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        xy = a + (b - a) * t
        if n > 2:  # jitter interior vertices along the line (vertex spacing varies, as in real maps)
            jit = self.rng.uniform(-0.3, 0.3, size=(n - 2, 1)) / (n - 1)
            xy[1:-1] = a + (b - a) * (t[1:-1] + jit)
        return np.hstack([xy, np.full((n, 1), self.z_m)])

    def add_lane(self, left_a, left_b, right_a, right_b, controls=(), spacing_m: float = 8.0) -> str:
        lid = self.new_id("L")
        left = self._poly(np.asarray(left_a), np.asarray(left_b), spacing_m * self.rng.uniform(0.7, 1.3))
        right = self._poly(np.asarray(right_a), np.asarray(right_b), spacing_m * self.rng.uniform(0.7, 1.3))
        self.lanes.append(Lane(lid, left, right, tuple(controls)))
        return lid

    def add_light(self, kind: str) -> tuple[str, tuple[str, ...]]:
        tid = self.new_id("T")
        fids = []
        for face_type, color in FACE_TYPES[kind]:
            fid = self.new_id("F")
            self.faces.append(TrafficLightFace(fid, face_type, color))
            fids.append(fid)
        self.lights.append(TrafficLight(tid, tuple(fids)))
        return tid, tuple(fids)

    def add_crosswalk(self, centre: np.ndarray, along: np.ndarray, length_m: float, width_m: float = 3.0) -> None:
        across = np.array([-along[1], along[0]])
        c = [
            centre + s * along * width_m / 2 + u * across * length_m / 2
            for s, u in ((-1, -1), (1, -1), (1, 1), (-1, 1))
        ]
        self.crosswalks.append(Crosswalk(self.new_id("C"), np.hstack([np.array(c), np.full((4, 1), self.z_m)])))

    def road(self, a: np.ndarray, b: np.ndarray, setback_m: float, n_segments: int, controlled_end: bool) -> list[str]:
        """Lanes both ways from node a to node b (segments), lights at both ends if controlled; ego lane ids."""
        d = (b - a) / np.linalg.norm(b - a)
        a2, b2 = a + d * setback_m, b - d * setback_m
        cuts = np.linspace(0.0, 1.0, n_segments + 1)
        ego_ids = []
        for direction in (1, -1):
            start, end = (a2, b2) if direction == 1 else (b2, a2)
            dd = d * direction
            ln = np.array([-dd[1], dd[0]])  # left of this travel direction
            ctrl_ball = ctrl_left = ()
            if controlled_end:
                tb, fb = self.add_light("ball")
                tl, fl = self.add_light("left")
                ctrl_ball, ctrl_left = (tb, *fb), (tl, *fl)
            for s in range(n_segments):
                p0, p1 = start + (end - start) * cuts[s], start + (end - start) * cuts[s + 1]
                last = s == n_segments - 1
                for lane in range(self.k):
                    # lane 0 is next to the centre line (the left-turn lane on the last segment)
                    off_l = -lane * LANE_WIDTH_M - 0.3
                    off_r = off_l - LANE_WIDTH_M
                    controls = (ctrl_left if lane == 0 else ctrl_ball) if last else ()
                    lid = self.add_lane(p0 + ln * off_l, p1 + ln * off_l, p0 + ln * off_r, p1 + ln * off_r, controls)
                    if direction == 1 and lane == self.k - 1:
                        ego_ids.append(lid)
        return ego_ids

    def junction(self, node: np.ndarray, arms: list[np.ndarray], setback_m: float) -> None:
        """Junction lanes between every pair of arms (outward unit vectors) of a node, a crosswalk per arm."""
        half = self.k * LANE_WIDTH_M + 0.3
        for arm_in in arms:
            d_in = -arm_in  # travelling into the node from this arm
            ln_in = np.array([-d_in[1], d_in[0]])
            entry = node + arm_in * setback_m
            for arm_out in arms:
                if np.dot(arm_in, arm_out) > 0.9:  # a U-turn
                    continue
                ln_out = np.array([-arm_out[1], arm_out[0]])
                exit_ = node + arm_out * setback_m
                turn = float(d_in[0] * arm_out[1] - d_in[1] * arm_out[0])  # z of the 2-D cross product
                lanes = [0] if turn > 0.5 else [self.k - 1] if turn < -0.5 else list(range(1, self.k))
                for lane in lanes:
                    off_l, off_r = -lane * LANE_WIDTH_M - 0.3, -(lane + 1) * LANE_WIDTH_M - 0.3
                    self._curve_lane(entry, d_in, ln_in, exit_, arm_out, ln_out, off_l, off_r)
            self.add_crosswalk(node + arm_in * (setback_m - 1.5), arm_in, 2 * half + 1.0)

    def _curve_lane(self, entry, d_in, ln_in, exit_, d_out, ln_out, off_l, off_r) -> None:
        t = np.linspace(0.0, 1.0, 8)[:, None]

        def bezier(off: float) -> np.ndarray:
            p0, p3 = entry + ln_in * off, exit_ + ln_out * off
            span = np.linalg.norm(p3 - p0) / 3
            p1, p2 = p0 + d_in * span, p3 - d_out * span
            xy = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
            return np.hstack([xy, np.full((len(xy), 1), self.z_m)])

        self.lanes.append(Lane(self.new_id("J"), bezier(off_l), bezier(off_r)))


def _route_nodes(rng: np.random.Generator, n_edges: int) -> list[tuple[int, int]]:
    """A monotone grid walk: east runs and north/south runs, never revisiting a node."""
    nodes = [(0, 0)]
    x, y = 0, 0
    while len(nodes) - 1 < n_edges:
        for _ in range(int(rng.integers(1, 4))):  # east
            x += 1
            nodes.append((x, y))
        step = 1 if rng.random() < 0.5 else -1
        for _ in range(int(rng.integers(1, 5))):  # north or south
            y += step
            nodes.append((x, y))
    return nodes[: n_edges + 1]


def generate_dense_map(
    world_to_ecef: np.ndarray,
    n_elements: int = 15242,
    seed: int = 0,
    block_m: float = 120.0,
    n_lanes_per_dir: int = 3,
    n_segments: int = 8,
    origin_xy_m: tuple[float, float] = (0.0, 0.0),
    rotation_rad: float = 0.35,
) -> DenseMap:
    """Grow the route block by block until the map holds exactly ``n_elements`` elements."""
    rng = np.random.default_rng(seed)
    b = _Builder(rng, n_lanes_per_dir, n_segments, z_m=float(rng.uniform(-10, 30)))
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    rot = np.array([[c, -s], [s, c]])
    grid = _route_nodes(rng, 10_000)
    jitter: dict[tuple[int, int], np.ndarray] = {}

    def pos(node: tuple[int, int]) -> np.ndarray:
        if node not in jitter:
            jitter[node] = rng.uniform(-8, 8, size=2)
        return rot @ (np.array(node, dtype=np.float64) * block_m + jitter[node]) + np.asarray(origin_xy_m)

    setback = n_lanes_per_dir * LANE_WIDTH_M + 4.0
    route_pts = []
    i = 0
    stub = 40.0
    while b.count() < n_elements and i + 1 < len(grid):
        na, nb = grid[i], grid[i + 1]
        pa, pb = pos(na), pos(nb)
        b.road(pa, pb, setback, n_segments, controlled_end=True)
        if b.count() >= n_elements:
            route_pts.append((pa, pb))
            break
        # the end node: stubs of the cross streets not on the route, junction lanes, crosswalks
        d_in = (pb - pa) / np.linalg.norm(pb - pa)
        nxt = pos(grid[i + 2]) if i + 2 < len(grid) else pb + d_in * block_m
        d_out = (nxt - pb) / np.linalg.norm(nxt - pb)
        arms = [-d_in, d_out]
        for cand in (np.array([-d_in[1], d_in[0]]), np.array([d_in[1], -d_in[0]]), d_in):
            if all(np.dot(cand, a) < 0.9 for a in arms):
                b.road(pb + cand * (setback - 0.01), pb + cand * (setback + stub), 0.0, 1, controlled_end=False)
                arms.append(cand)
        b.junction(pb, arms, setback)
        route_pts.append((pa, pb))
        i += 1
    # exact count: trim trailing uncontrolled lanes or pad with short parking lanes along the last road
    while b.count() > n_elements:
        for k in range(len(b.lanes) - 1, -1, -1):
            if not b.lanes[k].traffic_controls:
                del b.lanes[k]
                break
        else:
            raise ValueError("cannot reach the element count without dropping controlled lanes")
    while b.count() < n_elements:
        pa, pb = route_pts[-1] if route_pts else (pos(grid[0]), pos(grid[1]))
        d = (pb - pa) / np.linalg.norm(pb - pa)
        off = -(n_lanes_per_dir * LANE_WIDTH_M + 0.3) - LANE_WIDTH_M * (1 + 0.01 * (b.count() % 50))
        ln = np.array([-d[1], d[0]])
        q0, q1 = pa + d * setback, pa + d * (setback + 20.0)
        b.add_lane(q0 + ln * off, q1 + ln * off, q0 + ln * (off - 2.5), q1 + ln * (off - 2.5))
    # the ego route: the right-most lane's centre, through the junctions, 1 m apart
    off = -(n_lanes_per_dir - 0.5) * LANE_WIDTH_M - 0.3
    pts = []
    for pa, pb in route_pts:
        d = (pb - pa) / np.linalg.norm(pb - pa)
        ln = np.array([-d[1], d[0]])
        pts += [pa + ln * off, pb + ln * off]
    pts_a = np.array(pts)
    seg = np.linalg.norm(np.diff(pts_a, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    si = np.arange(0.0, cum[-1], 1.0)
    route = np.stack([np.interp(si, cum, pts_a[:, 0]), np.interp(si, cum, pts_a[:, 1])], axis=1)
    heading = np.gradient(route, axis=0)
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    vmap = VectorMap(b.lanes, b.crosswalks, b.lights, b.faces, np.asarray(world_to_ecef, dtype=np.float64))
    light_faces = {tl.id: tl.face_ids for tl in b.lights}
    return DenseMap(vmap, route, yaw, float(cum[-1]), light_faces)


def light_cycle_faces(
    dense: DenseMap,
    ego_xy_m: np.ndarray,
    period_frames: int = 300,
    seen_radius_m: float | None = 100.0,
    seed: int = 0,
) -> list[np.ndarray]:
    """Per frame the ACTIVE face ids: each light cycles green → yellow → red with its own phase.

    As in the Lyft data, a frame lists only the faces its AV perceives: lights whose controlled lanes come
    within ``seen_radius_m`` of the AV (``None``: every light of the map, every frame).
    """
    rng = np.random.default_rng(seed)
    lights = list(dense.light_faces.items())
    phase = rng.integers(0, period_frames, size=len(lights))
    # where each light is: the mean of its controlled lanes' vertices
    where: dict[str, list[np.ndarray]] = {}
    for lane in dense.vmap.lanes:
        for tc in lane.traffic_controls:
            if tc in dense.light_faces:
                where.setdefault(tc, []).append(lane.left_xyz_m[-1, :2])
    light_xy = np.array([np.mean(where.get(tid, [np.zeros(2)]), axis=0) for tid, _ in lights])
    out = []
    for f, xy in enumerate(np.asarray(ego_xy_m, dtype=np.float64).reshape(-1, 2)):
        t = (f + phase) % period_frames / period_frames
        idx = np.where(t < 0.45, 2, np.where(t < 0.55, 1, 0))  # green, yellow, red (faces are red, yellow, green)
        seen = (
            np.ones(len(lights), dtype=bool)
            if seen_radius_m is None
            else np.linalg.norm(light_xy - xy, axis=1) <= seen_radius_m
        )
        out.append(np.array([lights[k][1][idx[k]] for k in np.flatnonzero(seen)], dtype="<U16"))
    return out
