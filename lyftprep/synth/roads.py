"""A synthetic city road network: a grid of two-way multi-lane roads, signalised intersections, crosswalks.

Built in a local frame where roads run along the axes (so blocks, sidewalks and buildings are rectangles and
lane changes map arc length one to one); :class:`RoadNetwork` carries the rigid transform to the world frame.
Lanes are the simulator's lanes *and* the map's lanes: every segment lane is split into pieces of a few tens of
metres (as in Lyft's maps), junction lanes connect the pieces across intersections (straight, left, right).
Every centreline is sampled every :data:`DS_M` metres so positions along lanes are one vectorised lookup.

Signals: where two multi-lane roads cross, one light per approach with a red, a yellow and a green face; the
two axis groups (arms along x, arms along y) alternate green → yellow → all red, so crossing directions are
never green together, the wider road gets the longer green and its lights are offset for a green wave. Where a
single-lane road meets a junction, the narrower road has stop signs instead (all-way stop if both are narrow).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DS_M = 0.5  # centreline sampling step
ID_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/"

# Light colours, as used by :func:`light_colors`.
RED, YELLOW, GREEN = 0, 1, 2
# Turn kinds of junction lanes.
STRAIGHT, LEFT, RIGHT = 0, 1, 2
TURN_WEIGHT = {STRAIGHT: 0.8, LEFT: 0.1, RIGHT: 0.1}
# The four arm directions of a node in the local frame: +x, +y, -x, -y (counter-clockwise).
ARM_DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


@dataclass(frozen=True)
class RoadParams:
    """Layout parameters of the network (local frame, metres, seconds)."""

    nx: int = 5  # nodes along x
    ny: int = 4  # nodes along y
    block_m: tuple[float, float] = (170.0, 280.0)  # node spacing range
    lane_width_m: tuple[float, float] = (3.3, 3.7)
    lanes_choices: tuple[int, ...] = (1, 1, 2, 2, 3)  # lanes per direction, drawn per road line
    # speed limit choices by lanes per direction (1, 2, 3): 25-30, 35-40, 40-45 mph
    speed_limits_mps: tuple[tuple[float, ...], ...] = ((11.2, 13.4), (15.6, 17.9), (17.9, 20.1))
    median_m: float = 0.5
    shoulder_m: float = 2.4  # parking strip beyond the curb lane
    sidewalk_m: float = 3.0
    crosswalk_m: float = 3.0
    piece_m: tuple[float, float] = (35.0, 60.0)  # target length of the pieces a segment lane is cut into
    green_major_s: tuple[float, float] = (22.0, 32.0)  # green of the wider road at a node
    green_minor_s: tuple[float, float] = (12.0, 18.0)
    wave_mps: float = 15.0  # signals along the wider roads are offset for a green wave at this speed
    yellow_s: float = 4.0
    all_red_s: float = 2.0
    parking_fraction: float = 0.6  # fraction of road lines with parking strips
    turn_lateral_mps2: float = 2.2  # lateral acceleration that sets the speed limit of turn lanes
    rotation_rad: tuple[float, float] = (-np.pi, np.pi)
    world_centre_m: tuple[float, float] = (-750.0, 1150.0)  # where the map's centre lands in the world frame
    z0_m: float = 271.0  # ground height at the world origin (the real sample's ego drives at about 271 m)


@dataclass(frozen=True)
class RoadNetwork:
    """Lanes (centrelines sampled every ``DS_M``), lights, crosswalks, sidewalks and buildings, local frame."""

    params: RoadParams
    node_xy: np.ndarray  # (Nn, 2)
    node_ij: np.ndarray  # (Nn, 2) int
    node_arms: np.ndarray  # (Nn, 4) bool, arms along ARM_DIRS
    node_hw: np.ndarray  # (Nn, 2): half-widths of the road along x and the road along y at the node
    # lanes
    lane_ids: tuple[str, ...]
    lane_pts: np.ndarray  # (P, 2) centreline samples of all lanes
    lane_head: np.ndarray  # (P,) heading at each sample
    lane_pt0: np.ndarray  # (L + 1,) first sample of each lane
    lane_length_m: np.ndarray  # (L,)
    lane_width_m: np.ndarray  # (L,)
    lane_speed_mps: np.ndarray  # (L,)
    lane_junction: np.ndarray  # (L,) bool
    lane_turn: np.ndarray  # (L,) int, STRAIGHT/LEFT/RIGHT (segment lanes: STRAIGHT)
    lane_node: np.ndarray  # (L,) int: the node a junction lane crosses / an approach lane leads to, else -1
    lane_succ: np.ndarray  # (L, 4) int, -1 padded
    lane_succ_cum: np.ndarray  # (L, 4) cumulative choice weights (last valid = 1)
    lane_left: np.ndarray  # (L,) int, same-direction neighbour towards the median, -1
    lane_right: np.ndarray  # (L,) int, -1
    lane_light: np.ndarray  # (L,) int, controlling light, -1
    lane_stop: np.ndarray  # (L,) bool: ends at a stop sign (the narrower road at an unsignalised junction)
    lane_edge: np.ndarray  # (L,) int, directed edge of a segment lane, -1
    lane_k: np.ndarray  # (L,) int, lane index from the median (0) outwards
    # directed edges (segment lanes)
    edge_nodes: np.ndarray  # (E, 2) int (from, to)
    edge_dir: np.ndarray  # (E, 2) unit travel direction
    edge_n_lanes: np.ndarray  # (E,) int
    edge_hw_m: np.ndarray  # (E,) half-width of the road (median to the curb lane's outer edge)
    edge_span_m: np.ndarray  # (E, 2): the segment's start and end points as arc lengths from the from-node
    edge_parking: np.ndarray  # (E,) bool
    edge_wave: np.ndarray  # (E,) bool: along a wider road, in the direction of its green wave
    # lights and faces (3 faces per light: red, yellow, green)
    light_ids: tuple[str, ...]
    face_ids: tuple[tuple[str, str, str], ...]
    light_node: np.ndarray  # (T,) int
    light_group: np.ndarray  # (T,) int: 0 = arms along x, 1 = arms along y
    light_xy: np.ndarray  # (T, 2) stop-line centre
    light_dir: np.ndarray  # (T, 2) travel direction of the approach
    node_cycle: np.ndarray  # (Nn, 4): offset, green x, green y, cycle (s); cycle 0 = unsignalised
    # crosswalks
    crosswalk_ids: tuple[str, ...]
    crosswalk_xy: np.ndarray  # (C, 4, 2) rectangle corners
    crosswalk_ends: np.ndarray  # (C, 2, 2): the two sidewalk corners it joins
    crosswalk_group: np.ndarray  # (C,) int: the light group whose green lets pedestrians walk
    crosswalk_node: np.ndarray  # (C,) int
    # sidewalk loops (blocks and the outer ring), counter-clockwise rectangles
    loop_xy: np.ndarray  # (K, 5, 2) closed
    loop_cum: np.ndarray  # (K, 5) arc length at each vertex
    loop_inward: np.ndarray  # (K,) +1 for blocks (inside = buildings), -1 for the outer ring
    station_loop: np.ndarray  # (S,) int: the loop of each crosswalk end ("station")
    station_arc_m: np.ndarray  # (S,) arc length of the station along its loop
    station_cw: np.ndarray  # (S, 2) int: crosswalks that start at the station, -1
    crosswalk_station: np.ndarray  # (C, 2) int: the stations at the two ends of each crosswalk
    buildings: np.ndarray  # (B, 4): x_min, y_min, x_max, y_max
    # local → world
    rotation_rad: float
    offset_m: np.ndarray  # (2,)
    z_params: np.ndarray  # (7,): z0, ax, kx, px, ay, ky, py
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_lanes(self) -> int:
        return int(self.lane_length_m.shape[0])

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        """Local → world positions (..., 2)."""
        c, s = np.cos(self.rotation_rad), np.sin(self.rotation_rad)
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1) + self.offset_m

    def ground_z(self, world_xy: np.ndarray) -> np.ndarray:
        """Smooth terrain height at world positions (a few metres of relief over the map)."""
        z0, ax, kx, px, ay, ky, py = self.z_params
        xy = np.asarray(world_xy, dtype=np.float64)
        return z0 + ax * np.sin(kx * xy[..., 0] + px) + ay * np.sin(ky * xy[..., 1] + py)

    def ground_grad(self, world_xy: np.ndarray) -> np.ndarray:
        """d z / d (x, y) of :meth:`ground_z`."""
        _, ax, kx, px, ay, ky, py = self.z_params
        xy = np.asarray(world_xy, dtype=np.float64)
        return np.stack([ax * kx * np.cos(kx * xy[..., 0] + px), ay * ky * np.cos(ky * xy[..., 1] + py)], axis=-1)

    def lane_pose(self, lane: np.ndarray, s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline positions (n, 2) and headings (n,) at arc lengths ``s_m`` along ``lane`` (clamped)."""
        length = self.lane_length_m[lane]
        s = np.clip(s_m, 0.0, length)
        n_seg = self.lane_pt0[lane + 1] - self.lane_pt0[lane] - 1
        u = s / length * n_seg
        i = np.minimum(u.astype(np.int64), n_seg - 1)
        w = (u - i)[..., None]
        j = self.lane_pt0[lane] + i
        xy = self.lane_pts[j] * (1.0 - w) + self.lane_pts[j + 1] * w
        h0, h1 = self.lane_head[j], self.lane_head[j + 1]
        dh = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
        return xy, h0 + dh * w[..., 0]


def _signal_phase(net: RoadNetwork, node: np.ndarray, group: np.ndarray, t_s) -> tuple:
    """Where each signal's direction is in its junction's cycle: time since its green began (negative before it),
    its green length and the cycle length (0 at an unsignalised junction)."""
    cyc = net.node_cycle[node]
    offset, gx, gy, cycle = cyc[:, 0], cyc[:, 1], cyc[:, 2], cyc[:, 3]
    y, r = net.params.yellow_s, net.params.all_red_s
    tau = np.mod(t_s + offset, np.where(cycle > 0, cycle, 1.0))
    start = np.where(group == 0, 0.0, gx + y + r)
    green = np.where(group == 0, gx, gy)
    return tau - start, green, cycle


def light_colors(net: RoadNetwork, t_s: np.ndarray | float) -> np.ndarray:
    """Colour (RED/YELLOW/GREEN) of every light at absolute times ``t_s``: shape ``t_s.shape + (T,)``."""
    t = np.asarray(t_s, dtype=np.float64)[..., None]
    rel, green, _ = _signal_phase(net, net.light_node, net.light_group, t)
    out = np.full(rel.shape, RED, dtype=np.int8)
    y = net.params.yellow_s
    out[(rel >= 0) & (rel < green + y)] = YELLOW
    out[(rel >= 0) & (rel < green)] = GREEN
    return out


def walk_allowed(net: RoadNetwork, t_s: float) -> np.ndarray:
    """(C,) bool: pedestrians may start crossing (their parallel traffic is green, with 5 s to spare; always
    at unsignalised junctions)."""
    rel, green, cycle = _signal_phase(net, net.crosswalk_node, net.crosswalk_group, t_s)
    return (cycle <= 0) | ((rel >= 0) & (rel < green - 5.0))


def unique_ids(rng: np.random.Generator, n: int) -> list[str]:
    """``n`` distinct 4-character ids in the style of Lyft's map element ids (e.g. ``bjps``, ``63+P``)."""
    out: list[str] = []
    seen: set[str] = set()
    alphabet = np.array(list(ID_ALPHABET))
    while len(out) < n:
        for row in rng.integers(0, len(alphabet), size=(n - len(out) + 8, 4)):
            s = "".join(alphabet[row])
            if s not in seen:
                seen.add(s)
                out.append(s)
                if len(out) == n:
                    break
    return out


def _left(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


def _sample_polyline(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Resample a polyline at equal steps of about DS_M from its start to its exact end; tangent headings."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    n = max(int(np.ceil(length / DS_M)), 2)
    s = np.linspace(0.0, length, n + 1)
    xy = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)
    d = np.gradient(xy, axis=0)
    return xy, np.arctan2(d[:, 1], d[:, 0]), length


def _bezier(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, h1: np.ndarray, n: int = 64) -> np.ndarray:
    """A cubic Bézier from p0 (heading h0) to p1 (heading h1), handles sized like a circular arc's."""
    chord = float(np.linalg.norm(p1 - p0))
    cross = h0[0] * h1[1] - h0[1] * h1[0]
    t = np.linspace(0.0, 1.0, n)[:, None]
    if abs(cross) < 1e-9:  # straight on, possibly shifted sideways into a lane of another index
        c0, c1 = p0 + h0 * chord / 3, p1 - h1 * chord / 3
        return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1
    # corner point where the two tangent lines meet
    a = np.array([[h0[0], -h1[0]], [h0[1], -h1[1]]])
    ta, tb = np.linalg.solve(a, p1 - p0)
    corner = p0 + ta * h0
    k0 = 0.5523 * float(np.linalg.norm(corner - p0)) if ta > 0 else 0.4 * chord
    k1 = 0.5523 * float(np.linalg.norm(p1 - corner)) if tb > 0 else 0.4 * chord
    c0, c1 = p0 + k0 * h0, p1 - k1 * h1
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _arc_on_loop(loop_xy: np.ndarray, loop_cum: np.ndarray, pt: np.ndarray) -> float:
    """Arc length along a closed polygon of its point nearest to ``pt``."""
    a, b = loop_xy[:-1], loop_xy[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", pt - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    proj = a + t[:, None] * ab
    e = int(np.argmin(np.linalg.norm(proj - pt, axis=1)))
    return float(loop_cum[e] + t[e] * np.linalg.norm(ab[e]))


def _max_curvature(pts: np.ndarray) -> float:
    d = np.diff(pts, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ds = np.linalg.norm(d, axis=1)
    if len(h) < 3:
        return 0.0
    k = np.abs(np.diff(h)) / np.maximum(0.5 * (ds[1:] + ds[:-1]), 1e-6)
    # smooth over ~2 m so sampling noise does not dominate
    w = max(int(2.0 / max(float(ds.mean()), 1e-3)), 1)
    return float(np.convolve(k, np.ones(w) / w, mode="same").max())


def build_network(rng: np.random.Generator, params: RoadParams | None = None) -> RoadNetwork:
    """Draw a road network from ``rng`` (deterministic for the generator's state)."""
    p = params or RoadParams()
    nx, ny = p.nx, p.ny
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_m, size=nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*p.block_m, size=ny - 1))])
    lanes_x = rng.choice(p.lanes_choices, size=ny)  # lanes per direction of the road along x at row j
    lanes_y = rng.choice(p.lanes_choices, size=nx)  # ... of the road along y at column i
    # at least half the road lines of each axis are multi-lane arterials, so every map has signals
    for lanes in (lanes_x, lanes_y):
        need = (lanes.size + 1) // 2 - int((lanes >= 2).sum())
        if need > 0:
            narrow = np.flatnonzero(lanes < 2)
            lanes[rng.choice(narrow, size=need, replace=False)] = 2
    width_x = rng.uniform(*p.lane_width_m, size=ny)
    width_y = rng.uniform(*p.lane_width_m, size=nx)
    speed_x = np.array([rng.choice(p.speed_limits_mps[min(n, 3) - 1]) for n in lanes_x])
    speed_y = np.array([rng.choice(p.speed_limits_mps[min(n, 3) - 1]) for n in lanes_y])
    park_x = rng.random(ny) < p.parking_fraction
    park_y = rng.random(nx) < p.parking_fraction
    hw_x = p.median_m / 2 + lanes_x * width_x  # half-width of road line j (along x)
    hw_y = p.median_m / 2 + lanes_y * width_y

    node_ij = np.array([(i, j) for j in range(ny) for i in range(nx)])
    node_xy = np.stack([xs[node_ij[:, 0]], ys[node_ij[:, 1]]], axis=1)
    n_nodes = len(node_ij)
    node_of = {(int(i), int(j)): k for k, (i, j) in enumerate(node_ij)}
    arms = np.zeros((n_nodes, 4), dtype=bool)
    for k, (i, j) in enumerate(node_ij):
        arms[k] = [i < nx - 1, j < ny - 1, i > 0, j > 0]
    node_hw = np.stack([hw_x[node_ij[:, 1]], hw_y[node_ij[:, 0]]], axis=1)
    cw_offset = p.shoulder_m + p.sidewalk_m / 2  # from the road edge to the sidewalk centre line
    # distance from a node's centre to the stop line on each arm
    stop_r = np.zeros((n_nodes, 4))
    for a in range(4):
        cross_hw = node_hw[:, 1] if a in (0, 2) else node_hw[:, 0]  # arms along x cross the road along y
        stop_r[:, a] = cross_hw + cw_offset + p.crosswalk_m / 2 + 1.0
    junction = arms.sum(axis=1) >= 3
    lanes_at = np.stack([lanes_x[node_ij[:, 1]], lanes_y[node_ij[:, 0]]], axis=1)  # road along x, along y
    # lights where two multi-lane roads meet; elsewhere the narrower road stops (all-way stop if equal)
    signalised = junction & (lanes_at.min(axis=1) >= 2)

    # --- directed edges and their segment lanes (pieces) ---
    lane_geo: list[np.ndarray] = []
    lane_meta: list[dict] = []
    edges = []
    for k, (i, j) in enumerate(node_ij):
        for a, (di, dj) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
            if not arms[k, a]:
                continue
            to = node_of[(int(i + di), int(j + dj))]
            edges.append((k, to, a))
    edge_nodes = np.array([(e[0], e[1]) for e in edges], dtype=np.int64)
    edge_arm = np.array([e[2] for e in edges], dtype=np.int64)
    edge_dir = ARM_DIRS[edge_arm]
    along_x = (edge_arm % 2) == 0
    row = node_ij[edge_nodes[:, 0], 1]
    col = node_ij[edge_nodes[:, 0], 0]

    def per_edge(on_x: np.ndarray, on_y: np.ndarray) -> np.ndarray:
        return np.where(along_x, on_x[row], on_y[col])

    edge_n_lanes = per_edge(lanes_x, lanes_y)
    edge_w = per_edge(width_x, width_y)
    edge_speed = per_edge(speed_x, speed_y)
    edge_park = per_edge(park_x, park_y)
    edge_hw = p.median_m / 2 + edge_n_lanes * edge_w
    edge_span = np.zeros((len(edges), 2))
    edge_lanes: list[list[list[int]]] = []  # [edge][k] -> lane indices of its pieces, in order
    for e, (fr, to, a) in enumerate(edges):
        u = ARM_DIRS[a]
        back = (a + 2) % 4
        r0, r1 = stop_r[fr, a], stop_r[to, back]
        length_nodes = float(np.linalg.norm(node_xy[to] - node_xy[fr]))
        s0, s1 = r0, length_nodes - r1
        edge_span[e] = (s0, s1)
        seg_len = s1 - s0
        n_pieces = max(1, round(float(seg_len) / float(rng.uniform(*p.piece_m))))
        cuts = np.linspace(s0, s1, n_pieces + 1)
        cuts[1:-1] += rng.uniform(-0.15, 0.15, size=n_pieces - 1) * seg_len / n_pieces
        per_k = []
        for kk in range(int(edge_n_lanes[e])):
            lat = -(p.median_m / 2 + edge_w[e] * (kk + 0.5))
            base = node_xy[fr] + lat * _left(u)
            ids = []
            for q in range(n_pieces):
                pts = np.stack([base + cuts[q] * u, base + cuts[q + 1] * u])
                lane_geo.append(pts)
                lane_meta.append(
                    dict(
                        junction=False,
                        turn=STRAIGHT,
                        node=int(to) if q == n_pieces - 1 else -1,
                        speed=float(edge_speed[e]),
                        width=float(edge_w[e]),
                        edge=e,
                        k=kk,
                        piece=q,
                        last=q == n_pieces - 1,
                    )
                )
                ids.append(len(lane_geo) - 1)
            per_k.append(ids)
        edge_lanes.append(per_k)

    # --- junction lanes ---
    succ: dict[int, list[tuple[int, int]]] = {}  # lane -> [(next lane, turn)]
    in_edges = {k: [] for k in range(n_nodes)}
    out_edges = {k: {} for k in range(n_nodes)}
    for e, (fr, to, a) in enumerate(edges):
        in_edges[to].append(e)
        out_edges[fr][a] = e
    for e_list in edge_lanes:  # chain pieces
        for ids in e_list:
            for q in range(len(ids) - 1):
                succ.setdefault(ids[q], []).append((ids[q + 1], STRAIGHT))
    for node in range(n_nodes):
        for e_in in in_edges[node]:
            a_in = int(edge_arm[e_in])  # travel direction of the incoming edge
            n_in = int(edge_n_lanes[e_in])
            moves = {}
            for turn, a_out in ((STRAIGHT, a_in), (LEFT, (a_in + 1) % 4), (RIGHT, (a_in + 3) % 4)):
                if a_out in out_edges[node]:
                    moves[turn] = out_edges[node][a_out]
            for kk in range(n_in):
                options = []
                for turn, e_out in moves.items():
                    n_out = int(edge_n_lanes[e_out])
                    if turn == STRAIGHT:
                        options.append((turn, e_out, min(kk, n_out - 1)))
                    elif turn == LEFT and kk == 0:
                        options.append((turn, e_out, 0))
                    elif turn == RIGHT and kk == n_in - 1:
                        options.append((turn, e_out, n_out - 1))
                if not options:  # e.g. a middle lane at a T junction: turn into the nearest lane
                    for turn, e_out in moves.items():
                        options.append((turn, e_out, min(kk, int(edge_n_lanes[e_out]) - 1)))
                src = edge_lanes[e_in][kk][-1]
                for turn, e_out, k_out in options:
                    dst = edge_lanes[e_out][k_out][0]
                    p0, p1 = lane_geo[src][-1], lane_geo[dst][0]
                    h0, h1 = ARM_DIRS[a_in], ARM_DIRS[int(edge_arm[e_out])]
                    pts = _bezier(p0, h0, p1, h1)
                    kappa = _max_curvature(pts)
                    speed = min(float(edge_speed[e_out]), float(edge_speed[e_in]))
                    if kappa > 1e-3:
                        speed = min(speed, float(np.sqrt(p.turn_lateral_mps2 / kappa)))
                    lane_geo.append(pts)
                    lane_meta.append(
                        dict(
                            junction=True,
                            turn=turn,
                            node=node,
                            speed=speed,
                            width=float(min(edge_w[e_in], edge_w[e_out])),
                            edge=-1,
                            k=kk,
                            piece=-1,
                            last=False,
                        )
                    )
                    jl = len(lane_geo) - 1
                    succ.setdefault(src, []).append((jl, turn))
                    succ[jl] = [(dst, STRAIGHT)]

    n_l = len(lane_geo)
    pts_list, head_list, length = [], [], np.zeros(n_l)
    for li, g in enumerate(lane_geo):
        xy, hd, ln = _sample_polyline(g)
        pts_list.append(xy)
        head_list.append(hd)
        length[li] = ln
    pt0 = np.concatenate([[0], np.cumsum([len(x) for x in pts_list])]).astype(np.int64)
    lane_succ = np.full((n_l, 4), -1, dtype=np.int64)
    lane_succ_cum = np.ones((n_l, 4))
    for li in range(n_l):
        opts = succ.get(li, [])
        if not opts:
            raise RuntimeError(f"lane {li} has no successor")  # a construction bug, never user input
        w = np.array([TURN_WEIGHT[t] for _, t in opts])
        lane_succ[li, : len(opts)] = [o for o, _ in opts]
        lane_succ_cum[li, : len(opts)] = np.cumsum(w) / w.sum()
    lane_left = np.full(n_l, -1, dtype=np.int64)
    lane_right = np.full(n_l, -1, dtype=np.int64)
    for e_list in edge_lanes:
        for kk in range(len(e_list)):
            for q, li in enumerate(e_list[kk]):
                if kk > 0:
                    lane_left[li] = e_list[kk - 1][q]
                if kk < len(e_list) - 1:
                    lane_right[li] = e_list[kk + 1][q]

    # --- lights: one per approach of a signalised node ---
    light_node, light_group, light_xy, light_dir, light_edge = [], [], [], [], []
    for e, (_fr, to, a) in enumerate(edges):
        if signalised[to]:
            light_node.append(to)
            light_group.append(a % 2)
            light_dir.append(ARM_DIRS[a])
            light_xy.append(node_xy[to] - ARM_DIRS[a] * stop_r[to, (a + 2) % 4])
            light_edge.append(e)
    n_t = len(light_node)
    lane_light = np.full(n_l, -1, dtype=np.int64)
    for t, e in enumerate(light_edge):
        for ids in edge_lanes[e]:
            lane_light[ids[-1]] = t
    lane_stop = np.zeros(n_l, dtype=bool)
    for e, (_fr, to, a) in enumerate(edges):
        if junction[to] and not signalised[to] and lanes_at[to, a % 2] <= lanes_at[to, 1 - a % 2]:
            for ids in edge_lanes[e]:
                lane_stop[ids[-1]] = True
    # the wider road at a node gets the longer green; offsets make a green wave along it
    major_x = (lanes_at[:, 0] > lanes_at[:, 1]) | ((lanes_at[:, 0] == lanes_at[:, 1]) & (rng.random(n_nodes) < 0.5))
    g_major = rng.uniform(*p.green_major_s, size=n_nodes)
    g_minor = rng.uniform(*p.green_minor_s, size=n_nodes)
    gx = np.where(major_x, g_major, g_minor)
    gy = np.where(major_x, g_minor, g_major)
    row_shift = rng.uniform(0.0, 200.0, size=(2, max(nx, ny)))
    offset = np.where(
        major_x,
        row_shift[0, node_ij[:, 1]] - node_xy[:, 0] / p.wave_mps,
        row_shift[1, node_ij[:, 0]] - node_xy[:, 1] / p.wave_mps,
    )
    # a major-y node's green starts after the x phase: shift so that it starts at the wave's time
    offset = np.where(major_x, offset, offset + (gx + p.yellow_s + p.all_red_s))
    to = edge_nodes[:, 1]
    edge_wave = np.where(edge_arm == 0, major_x[to], np.where(edge_arm == 1, ~major_x[to], False)) & junction[to]
    edge_wave &= ~lane_stop[[edge_lanes[e][0][-1] for e in range(len(edges))]]
    cycle = gx + gy + 2 * (p.yellow_s + p.all_red_s)
    node_cycle = np.stack([offset, gx, gy, np.where(signalised, cycle, 0.0)], axis=1)

    # --- sidewalk corners, crosswalks, loops, buildings ---
    def corner(node: int, sx: int, sy: int) -> np.ndarray:
        return node_xy[node] + np.array([sx * (node_hw[node, 1] + cw_offset), sy * (node_hw[node, 0] + cw_offset)])

    cw_xy, cw_ends, cw_group, cw_node, cw_corner_keys = [], [], [], [], []
    for node in range(n_nodes):
        if not junction[node]:
            continue
        for a in range(4):
            if not arms[node, a]:
                continue
            u = ARM_DIRS[a]
            if a % 2 == 0:  # arm along x: the crosswalk crosses the road along x, pedestrians walk along y
                sx = int(u[0])
                c = node_xy[node, 0] + sx * (node_hw[node, 1] + cw_offset)
                half = node_hw[node, 0] + p.shoulder_m
                y0 = node_xy[node, 1]
                rect = np.array(
                    [
                        [c - p.crosswalk_m / 2, y0 - half],
                        [c + p.crosswalk_m / 2, y0 - half],
                        [c + p.crosswalk_m / 2, y0 + half],
                        [c - p.crosswalk_m / 2, y0 + half],
                    ]
                )
                keys = ((node, sx, -1), (node, sx, 1))
                group = 1
            else:
                sy = int(u[1])
                c = node_xy[node, 1] + sy * (node_hw[node, 0] + cw_offset)
                half = node_hw[node, 1] + p.shoulder_m
                x0 = node_xy[node, 0]
                rect = np.array(
                    [
                        [x0 - half, c - p.crosswalk_m / 2],
                        [x0 + half, c - p.crosswalk_m / 2],
                        [x0 + half, c + p.crosswalk_m / 2],
                        [x0 - half, c + p.crosswalk_m / 2],
                    ]
                )
                keys = ((node, -1, sy), (node, 1, sy))
                group = 0
            cw_xy.append(rect)
            cw_ends.append(np.stack([corner(*keys[0]), corner(*keys[1])]))
            cw_group.append(group)
            cw_node.append(node)
            cw_corner_keys.append(keys)

    loops = []  # (vertex corner keys in CCW order, inward sign)
    for j in range(ny - 1):
        for i in range(nx - 1):
            loops.append(
                (
                    [
                        (node_of[(i, j)], 1, 1),
                        (node_of[(i + 1, j)], -1, 1),
                        (node_of[(i + 1, j + 1)], -1, -1),
                        (node_of[(i, j + 1)], 1, -1),
                    ],
                    1,
                )
            )
    loops.append(
        (
            [
                (node_of[(0, 0)], -1, -1),
                (node_of[(nx - 1, 0)], 1, -1),
                (node_of[(nx - 1, ny - 1)], 1, 1),
                (node_of[(0, ny - 1)], -1, 1),
            ],
            -1,
        )
    )
    n_k = len(loops)
    loop_xy = np.zeros((n_k, 5, 2))
    for kl, (keys, _inward) in enumerate(loops):
        for v, key in enumerate(keys):
            loop_xy[kl, v] = corner(*key)
        loop_xy[kl, 4] = loop_xy[kl, 0]
    loop_cum = np.concatenate(
        [np.zeros((n_k, 1)), np.cumsum(np.linalg.norm(np.diff(loop_xy, axis=1), axis=2), axis=1)], axis=1
    )
    loop_inward = np.array([s for _, s in loops], dtype=np.int64)

    # stations: the sidewalk corners where crosswalks end, as (loop, arc length) with their crosswalks
    def loop_of(key: tuple[int, int, int]) -> int:
        node, sx, sy = key
        i, j = node_ij[node]
        bi, bj = int(i) + (0 if sx > 0 else -1), int(j) + (0 if sy > 0 else -1)
        if 0 <= bi < nx - 1 and 0 <= bj < ny - 1:
            return bj * (nx - 1) + bi
        return n_k - 1

    station_of: dict[tuple[int, int, int], int] = {}
    st_loop, st_arc, st_cw = [], [], []
    cw_station = np.full((len(cw_xy), 2), -1, dtype=np.int64)
    for c_i, keys in enumerate(cw_corner_keys):
        for end, key in enumerate(keys):
            if key not in station_of:
                kl = loop_of(key)
                station_of[key] = len(st_loop)
                st_loop.append(kl)
                st_arc.append(_arc_on_loop(loop_xy[kl], loop_cum[kl], corner(*key)))
                st_cw.append([])
            st = station_of[key]
            st_cw[st].append(c_i)
            cw_station[c_i, end] = st
    station_cw = np.full((len(st_loop), 2), -1, dtype=np.int64)
    for st, cws in enumerate(st_cw):
        station_cw[st, : len(cws)] = cws[:2]
    set_back = p.sidewalk_m / 2 + rng.uniform(2.0, 25.0, size=n_k - 1)  # open frontage, parking lots
    buildings = np.stack(
        [
            loop_xy[:-1, 0, 0] + set_back,
            loop_xy[:-1, 0, 1] + set_back,
            loop_xy[:-1, 2, 0] - set_back,
            loop_xy[:-1, 2, 1] - set_back,
        ],
        axis=1,
    )

    ids = unique_ids(rng, n_l + n_t * 4 + len(cw_xy))
    lane_ids = tuple(ids[:n_l])
    light_ids = tuple(ids[n_l : n_l + n_t])
    fids = ids[n_l + n_t : n_l + 4 * n_t]
    face_ids = tuple((fids[3 * t], fids[3 * t + 1], fids[3 * t + 2]) for t in range(n_t))
    crosswalk_ids = tuple(ids[n_l + 4 * n_t :])

    theta = float(rng.uniform(*p.rotation_rad))
    centre = np.array([xs[-1] / 2, ys[-1] / 2])
    c, s = np.cos(theta), np.sin(theta)
    offset_m = np.asarray(p.world_centre_m) - np.array([c * centre[0] - s * centre[1], s * centre[0] + c * centre[1]])
    wav = rng.uniform(600.0, 1500.0, size=2)
    amp = rng.uniform(1.0, 4.0, size=2)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    z_params = np.array([p.z0_m, amp[0], 2 * np.pi / wav[0], phase[0], amp[1], 2 * np.pi / wav[1], phase[1]])

    meta = lane_meta
    return RoadNetwork(
        params=p,
        node_xy=node_xy,
        node_ij=node_ij,
        node_arms=arms,
        node_hw=node_hw,
        lane_ids=lane_ids,
        lane_pts=np.concatenate(pts_list),
        lane_head=np.concatenate(head_list),
        lane_pt0=pt0,
        lane_length_m=length,
        lane_width_m=np.array([m["width"] for m in meta]),
        lane_speed_mps=np.array([m["speed"] for m in meta]),
        lane_junction=np.array([m["junction"] for m in meta], dtype=bool),
        lane_turn=np.array([m["turn"] for m in meta], dtype=np.int64),
        lane_node=np.array([m["node"] for m in meta], dtype=np.int64),
        lane_succ=lane_succ,
        lane_succ_cum=lane_succ_cum,
        lane_left=lane_left,
        lane_right=lane_right,
        lane_light=lane_light,
        lane_stop=lane_stop,
        lane_edge=np.array([m["edge"] for m in meta], dtype=np.int64),
        lane_k=np.array([m["k"] for m in meta], dtype=np.int64),
        edge_nodes=edge_nodes,
        edge_dir=edge_dir,
        edge_n_lanes=edge_n_lanes.astype(np.int64),
        edge_hw_m=edge_hw,
        edge_span_m=edge_span,
        edge_parking=edge_park.astype(bool),
        edge_wave=edge_wave,
        light_ids=light_ids,
        face_ids=face_ids,
        light_node=np.array(light_node, dtype=np.int64),
        light_group=np.array(light_group, dtype=np.int64),
        light_xy=np.array(light_xy).reshape(-1, 2),
        light_dir=np.array(light_dir).reshape(-1, 2),
        node_cycle=node_cycle,
        crosswalk_ids=crosswalk_ids,
        crosswalk_xy=np.array(cw_xy).reshape(-1, 4, 2),
        crosswalk_ends=np.array(cw_ends).reshape(-1, 2, 2),
        crosswalk_group=np.array(cw_group, dtype=np.int64),
        crosswalk_node=np.array(cw_node, dtype=np.int64),
        loop_xy=loop_xy,
        loop_cum=loop_cum,
        loop_inward=loop_inward,
        station_loop=np.array(st_loop, dtype=np.int64),
        station_arc_m=np.array(st_arc, dtype=np.float64),
        station_cw=station_cw,
        crosswalk_station=cw_station,
        buildings=buildings,
        rotation_rad=theta,
        offset_m=offset_m,
        z_params=z_params,
    )
