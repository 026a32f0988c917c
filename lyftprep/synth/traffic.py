"""Vehicles (and cyclists) on the lane graph: IDM car following, red lights, turns, lane changes; parked cars.

All vehicles of the map advance together, one vectorised step per 0.1 s. Each vehicle is a lane, an arc length
``s`` (its centre), a speed and a lateral offset (non-zero only during a lane change), plus the next two lanes
of its route, so the leader and the next stop line are found up to two lanes ahead. The leader search sorts
vehicles by (lane, s) once per step; lane-change gaps come from a ``searchsorted`` on that order.

Why IDM (Treiber et al. 2000): it is the standard accident-free car-following model with plausible
accelerations (≤ 2.5 m/s², comfortable braking ~2 m/s²) and queues at lights from a single formula.

Cyclists are a second, independent instance on the curb lanes (cars and bikes ignore each other, as with a
bike lane). Stop signs: a vehicle brakes for the line and rolls on once (nearly) stopped there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyftprep.synth.roads import GREEN, YELLOW, RoadNetwork, light_colors

CAR, VAN, TRUCK, BUS, CYCLIST = 0, 1, 2, 3, 4
KIND_NAMES = ("car", "van", "truck", "bus", "cyclist")
# Mean and spread of (length, width, height), metres, per kind.
KIND_EXTENT = np.array(
    [
        [[4.55, 1.86, 1.55], [0.35, 0.08, 0.12]],
        [[5.30, 2.05, 2.20], [0.35, 0.08, 0.15]],
        [[10.0, 2.55, 3.30], [2.50, 0.10, 0.30]],
        [[12.0, 2.60, 3.20], [0.60, 0.05, 0.10]],
        [[1.75, 0.65, 1.70], [0.10, 0.08, 0.08]],
    ]
)
BIG_GAP = 1e9
LANE_CHANGE_EVERY = 5  # steps between lane-change decisions


@dataclass(frozen=True)
class TrafficParams:
    """Driver and vehicle parameter ranges (drawn uniformly per vehicle)."""

    kind_probs: tuple[float, ...] = (0.76, 0.09, 0.08, 0.07)  # car, van, truck, bus
    accel_mps2: tuple[float, float] = (1.5, 3.0)
    decel_mps2: tuple[float, float] = (2.0, 3.0)
    headway_s: tuple[float, float] = (1.0, 1.8)
    min_gap_m: tuple[float, float] = (1.5, 3.0)
    speed_factor: tuple[float, float] = (0.95, 1.2)
    cyclist_speed_mps: tuple[float, float] = (3.5, 7.0)
    max_brake_mps2: float = 7.0
    lane_change_rate_hz: float = 0.25  # how often a vehicle weighs a lane change
    lane_change_s: tuple[float, float] = (3.0, 5.0)
    parked_gap_m: tuple[float, float] = (1.0, 4.0)


@dataclass
class Vehicles:
    """Simulation state and fixed attributes of all vehicles (index 0 is the AV)."""

    kind: np.ndarray  # (V,) int
    extent_m: np.ndarray  # (V, 3)
    a_max: np.ndarray
    b_comf: np.ndarray
    headway_s: np.ndarray
    min_gap_m: np.ndarray
    speed_factor: np.ndarray  # multiplies the lane's speed limit
    v_own_mps: np.ndarray  # cyclists' own desired speed (inf for motor vehicles)
    lane: np.ndarray  # (V,) int
    s_m: np.ndarray
    v_mps: np.ndarray
    next1: np.ndarray
    next2: np.ndarray
    lat0_m: np.ndarray  # lateral offset at the start of the current lane change
    lc_t_s: np.ndarray  # time into the lane change (>= lc_dur: none)
    lc_dur_s: np.ndarray
    straight: np.ndarray  # (V,) bool: always goes straight on where it can (the AV follows its road)

    def choice_u(self, idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Uniforms for route choices of vehicles ``idx`` (0 for those that go straight)."""
        return np.where(self.straight[idx], 0.0, rng.random(np.size(idx)))


def _choose_next(net: RoadNetwork, lane: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A successor of each lane, drawn with the turn weights (``u`` uniform in [0, 1); 0 picks the first
    successor, which is the straight one where there is one)."""
    cum = net.lane_succ_cum[lane]
    j = (u[:, None] >= cum).sum(axis=1)
    j = np.minimum(j, (net.lane_succ[lane] >= 0).sum(axis=1) - 1)
    return net.lane_succ[lane, j]


def spawn_vehicles(
    net: RoadNetwork, rng: np.random.Generator, n: int, params: TrafficParams | None = None, cyclists: bool = False
) -> Vehicles:
    """``n`` motor vehicles (or, with ``cyclists``, bicycles on the curb lanes) spread over the lanes uniformly
    per metre, none overlapping the one ahead."""
    p = params or TrafficParams()
    n = max(int(n), 0)
    lengths = net.lane_length_m
    pool = np.flatnonzero(net.lane_right < 0) if cyclists else np.arange(net.n_lanes)
    lane = rng.choice(pool, size=n, p=lengths[pool] / lengths[pool].sum())
    s = rng.uniform(0.0, 1.0, size=n) * lengths[lane]
    if cyclists:
        kind = np.full(n, CYCLIST)
    else:
        kind = rng.choice(len(p.kind_probs), size=n, p=np.asarray(p.kind_probs) / np.sum(p.kind_probs))
    ext = KIND_EXTENT[kind, 0] + KIND_EXTENT[kind, 1] * np.clip(rng.standard_normal((n, 3)), -2.5, 2.5)
    order = np.lexsort((s, lane))
    lo, so, lengths_o = lane[order], s[order], ext[order, 0]
    gap = so[1:] - so[:-1] - 0.5 * (lengths_o[1:] + lengths_o[:-1])
    keep = np.ones(n, dtype=bool)
    keep[order[np.r_[False, (lo[1:] == lo[:-1]) & (gap < 2.0)]]] = False
    idx = np.flatnonzero(keep)
    lane, s, kind, ext = lane[idx], s[idx], kind[idx], ext[idx]
    m = idx.size
    factor = rng.uniform(*p.speed_factor, size=m)
    factor[kind >= TRUCK] *= 0.9
    v_own = np.where(kind == CYCLIST, rng.uniform(*p.cyclist_speed_mps, size=m), np.inf)
    v0 = np.minimum(net.lane_speed_mps[lane] * factor, v_own)
    next1 = _choose_next(net, lane, rng.random(m))
    next2 = _choose_next(net, next1, rng.random(m))
    return Vehicles(
        kind=kind,
        extent_m=ext,
        a_max=rng.uniform(*p.accel_mps2, size=m),
        b_comf=rng.uniform(*p.decel_mps2, size=m),
        headway_s=rng.uniform(*p.headway_s, size=m),
        min_gap_m=rng.uniform(*p.min_gap_m, size=m),
        speed_factor=factor,
        v_own_mps=v_own,
        lane=lane,
        s_m=s,
        v_mps=v0 * rng.uniform(0.3, 0.9, size=m),
        next1=next1,
        next2=next2,
        lat0_m=np.zeros(m),
        lc_t_s=np.full(m, np.inf),
        lc_dur_s=rng.uniform(*p.lane_change_s, size=m),
        straight=np.zeros(m, dtype=bool),
    )


def _idm(veh: Vehicles, idx, v: np.ndarray, gap_m: np.ndarray, dv: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """IDM acceleration of vehicles ``idx`` (a slice or indices) for a leader ``gap_m`` ahead (bumper to
    bumper) approached at ``dv``."""
    a, b = veh.a_max[idx], veh.b_comf[idx]
    s_star = veh.min_gap_m[idx] + np.maximum(0.0, v * veh.headway_s[idx] + v * dv / (2.0 * np.sqrt(a * b)))
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
    return a * (free - (s_star / np.maximum(gap_m, 0.1)) ** 2)


def go_straight(net: RoadNetwork, veh: Vehicles, i: int) -> None:
    """From now on vehicle ``i`` goes straight on wherever it can (its route ahead is redrawn)."""
    veh.straight[i] = True
    idx = np.array([i])
    veh.next1[idx] = _choose_next(net, veh.lane[idx], np.zeros(1))
    veh.next2[idx] = _choose_next(net, veh.next1[idx], np.zeros(1))


class TrafficSim:
    """Steps :class:`Vehicles` on a :class:`RoadNetwork`; signals follow the absolute time ``t_s``."""

    def __init__(self, net: RoadNetwork, veh: Vehicles, params: TrafficParams | None = None) -> None:
        self.net = net
        self.veh = veh
        self.p = params or TrafficParams()
        # distance from each lane's end to the end of its road edge (0 for junction lanes and last pieces)
        to_end = np.zeros(net.n_lanes)
        for _ in range(8):
            nxt = net.lane_succ[:, 0]
            cont = (~net.lane_junction) & (net.lane_node < 0)
            to_end = np.where(cont, net.lane_length_m[nxt] + to_end[nxt], 0.0)
        self.lane_to_edge_end = to_end
        self._steps = 0

    def desired_speed(self, lane: np.ndarray) -> np.ndarray:
        veh = self.veh
        return np.minimum(self.net.lane_speed_mps[lane] * veh.speed_factor, veh.v_own_mps)

    def step(self, t_s: float, dt_s: float, rng: np.random.Generator) -> None:
        net, veh, p = self.net, self.veh, self.p
        n = veh.lane.size
        if n == 0:
            return
        self._steps += 1
        length = net.lane_length_m
        lane, s, v = veh.lane, veh.s_m, veh.v_mps
        half = 0.5 * veh.extent_m[:, 0]

        key = lane * 1e5 + s
        order = np.argsort(key, kind="stable")
        lane_o = lane[order]
        same = lane_o[1:] == lane_o[:-1]
        leader = np.full(n, -1)
        leader[order[:-1][same]] = order[1:][same]
        first = np.full(net.n_lanes, -1)
        starts = np.r_[True, ~same]
        first[lane_o[starts]] = order[starts]

        # the leader: the next vehicle in the lane, else the last one on the next lane, else the one after
        d0 = length[lane] - s  # to the end of the current lane
        d1 = d0 + length[veh.next1]
        f1, f2 = first[veh.next1], first[veh.next2]
        has0, has1, has2 = leader >= 0, f1 >= 0, (f2 >= 0) & (veh.next2 != lane)
        lead = np.where(has0, leader, np.where(has1, f1, np.where(has2, f2, -1)))
        offset = np.where(has0, -s, np.where(has1, d0, d1))
        li = np.maximum(lead, 0)
        gap = np.where(lead >= 0, offset + s[li] - half - half[li], BIG_GAP)
        lead_v = np.where(lead >= 0, v[li], 0.0)
        # merges: on junction lanes that feed the same lane, the vehicle nearer the merge point leads
        on_j = np.flatnonzero(net.lane_junction[lane])
        if on_j.size > 1:
            exit_lane = net.lane_succ[lane[on_j], 0]
            to_merge = d0[on_j]
            mo = np.lexsort((to_merge, exit_lane))
            same_exit = exit_lane[mo][1:] == exit_lane[mo][:-1]
            other_lane = lane[on_j][mo][1:] != lane[on_j][mo][:-1]
            pair = np.flatnonzero(same_exit & other_lane)
            if pair.size:
                fol, ldr = on_j[mo[pair + 1]], on_j[mo[pair]]
                g = d0[fol] - d0[ldr] - half[fol] - half[ldr]
                closer = g < gap[fol]
                gap[fol[closer]] = g[closer]
                lead_v[fol[closer]] = v[ldr[closer]]

        # the first controlled stop line within the next three lanes: a light that is not green (if the vehicle
        # can still stop for it), or a stop sign (IDM halts about ``min_gap`` short of an obstacle, so the sign
        # lets go from there)
        lanes3 = np.stack([lane, veh.next1, veh.next2], axis=1)
        dist3 = np.stack([d0, d1, d1 + length[veh.next2]], axis=1) - (half + 1.0)[:, None]
        light3 = net.lane_light[lanes3]
        sign3 = net.lane_stop[lanes3]
        ctl3 = (light3 >= 0) | sign3
        j = ctl3.argmax(axis=1)
        rows = np.arange(n)
        ctl = ctl3[rows, j]
        d_stop = dist3[rows, j]
        light = light3[rows, j]
        sign = sign3[rows, j]
        colors = light_colors(net, t_s) if net.light_node.size else np.full(1, GREEN)
        col = np.where(light >= 0, colors[np.maximum(light, 0)], GREEN)
        need = v * v
        can_stop = np.where(col == YELLOW, d_stop > need / (2.0 * veh.b_comf), d_stop > need / (2.0 * p.max_brake_mps2))
        red = ctl & (light >= 0) & (col != GREEN) & can_stop & (d_stop > -0.5)
        at_sign = ctl & sign & (d_stop > veh.min_gap_m + 1.0) & (d_stop > need / (2.0 * p.max_brake_mps2))
        stop = np.where(red | at_sign, np.maximum(d_stop, 0.0), BIG_GAP)

        v0 = self.desired_speed(lane)
        everyone = slice(None)
        acc = np.minimum(_idm(veh, everyone, v, gap, v - lead_v, v0), _idm(veh, everyone, v, stop, v, v0))
        # slow down ahead of a slower next lane (turns)
        v_next = self.desired_speed(veh.next1)
        slow = v > v_next
        a_turn = (v_next**2 - v**2) / (2.0 * np.maximum(d0 - 1.0, 1.0))
        acc = np.where(slow & (d0 < 80.0), np.minimum(acc, a_turn), acc)
        acc = np.clip(acc, -p.max_brake_mps2 - 1.0, veh.a_max)
        v_new = np.maximum(v + acc * dt_s, 0.0)
        s_new = s + 0.5 * (v + v_new) * dt_s

        # lane transitions (a step covers < 2 m, every lane is longer)
        over = s_new >= length[lane]
        if over.any():
            idx = np.flatnonzero(over)
            s_new[idx] -= length[lane[idx]]
            lane = lane.copy()
            lane[idx] = veh.next1[idx]
            veh.next1[idx] = veh.next2[idx]
            veh.next2[idx] = _choose_next(net, veh.next1[idx], veh.choice_u(idx, rng))
        veh.lane, veh.s_m, veh.v_mps = lane, s_new, v_new
        veh.lc_t_s = veh.lc_t_s + dt_s
        if self._steps % LANE_CHANGE_EVERY == 0:  # weighed every few steps: cheaper, same behaviour
            self._lane_changes(acc, rng)

    def _lane_changes(self, acc: np.ndarray, rng: np.random.Generator) -> None:
        """Discretionary changes to an adjacent same-direction lane when it is safe and pays (or by whim)."""
        net, veh, p = self.net, self.veh, self.p
        n = veh.lane.size
        lane, s, v = veh.lane, veh.s_m, veh.v_mps
        length = net.lane_length_m
        room = length[lane] - s + self.lane_to_edge_end[lane]
        consider = (
            (rng.random(n) < p.lane_change_rate_hz * 0.1 * LANE_CHANGE_EVERY)
            & (veh.lc_t_s >= veh.lc_dur_s)
            & ~net.lane_junction[lane]
            & (s > 12.0)
            & (length[lane] - s > 12.0)  # neighbours on the pieces before and after are not checked
            & (room > v * veh.lc_dur_s + 15.0)
            & (veh.kind != CYCLIST)
        )
        left, right = net.lane_left[lane], net.lane_right[lane]
        go_left = (left >= 0) & ((right < 0) | (rng.random(n) < 0.5))
        target = np.where(go_left, left, right)
        consider &= target >= 0
        idx = np.flatnonzero(consider)
        if idx.size == 0:
            return
        key = lane * 1e5 + s
        order = np.argsort(key, kind="stable")
        key_o = key[order]
        tgt = target[idx]
        pos = np.searchsorted(key_o, tgt * 1e5 + s[idx])
        lead = np.where(pos < n, order[np.minimum(pos, n - 1)], -1)
        lead = np.where((lead >= 0) & (lane[np.maximum(lead, 0)] == tgt), lead, -1)
        foll = np.where(pos > 0, order[np.maximum(pos - 1, 0)], -1)
        foll = np.where((foll >= 0) & (lane[np.maximum(foll, 0)] == tgt), foll, -1)
        half = 0.5 * veh.extent_m[:, 0]
        gap_f = np.where(lead >= 0, s[np.maximum(lead, 0)] - s[idx] - half[idx] - half[np.maximum(lead, 0)], BIG_GAP)
        gap_b = np.where(foll >= 0, s[idx] - s[np.maximum(foll, 0)] - half[idx] - half[np.maximum(foll, 0)], BIG_GAP)
        v_lead = np.where(lead >= 0, v[np.maximum(lead, 0)], v[idx])
        v_foll = np.where(foll >= 0, v[np.maximum(foll, 0)], 0.0)
        safe = (gap_f > 2.0 + 0.3 * v[idx]) & (gap_b > 2.0 + 0.6 * v_foll)
        a_new = _idm(veh, idx, v[idx], gap_f, v[idx] - v_lead, self.desired_speed(lane)[idx])
        gain = a_new - acc[idx]
        whim = rng.random(idx.size) < 0.15
        do = safe & ((gain > 0.4) | (whim & (gain > -0.2)))
        idx, tgt = idx[do], tgt[do]
        if idx.size == 0:
            return
        # moving left: the vehicle starts on the right of the new lane's centre (negative lateral offset)
        w = net.lane_width_m[tgt]
        moved_left = net.lane_left[lane[idx]] == tgt
        veh.lat0_m[idx] = np.where(moved_left, -w, w) + self.lateral_m()[idx]
        veh.lc_t_s[idx] = 0.0
        veh.lane[idx] = tgt
        veh.next1[idx] = _choose_next(net, tgt, veh.choice_u(idx, rng))
        veh.next2[idx] = _choose_next(net, veh.next1[idx], veh.choice_u(idx, rng))

    def lateral_m(self) -> np.ndarray:
        """Current lateral offset from the lane centre (left positive) of every vehicle."""
        veh = self.veh
        x = np.clip(veh.lc_t_s / veh.lc_dur_s, 0.0, 1.0)
        # cyclists ride along the right edge of their lane (cars pass them with ~0.3 m to spare; the two
        # simulations do not interact)
        bias = np.where(veh.kind == CYCLIST, 0.15 - 0.5 * self.net.lane_width_m[veh.lane], 0.0)
        return veh.lat0_m * (1.0 - (3 * x**2 - 2 * x**3)) + bias

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre positions (V, 2) and headings (V,) in the network's local frame."""
        veh = self.veh
        xy, head = self.net.lane_pose(veh.lane, veh.s_m)
        lat = self.lateral_m()
        x = np.clip(veh.lc_t_s / veh.lc_dur_s, 0.0, 1.0)
        dlat = -veh.lat0_m * 6 * x * (1 - x) / veh.lc_dur_s  # lateral speed during a change
        nrm = np.stack([-np.sin(head), np.cos(head)], axis=1)
        yaw = head + np.arctan2(dlat, np.maximum(veh.v_mps, 1.0))
        return xy + lat[:, None] * nrm, yaw


def park_cars(
    net: RoadNetwork, rng: np.random.Generator, per_km: float, params: TrafficParams | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Static cars along the curbs of roads with parking strips: positions (n, 2), yaws, extents (n, 3), kinds.

    ``per_km`` is cars per km of parking strip; they come in rows with a metre or few between bumpers, so the
    nearest neighbour of a parked car is often under 7 m, as in the real data.
    """
    p = params or TrafficParams()
    xy, yaw, ext, kinds = [], [], [], []
    slot_m = 4.6 + np.mean(p.parked_gap_m)
    occupancy = float(np.clip(per_km * slot_m / 1000.0, 0.0, 0.95))
    for e in np.flatnonzero(net.edge_parking):
        u = net.edge_dir[e]
        left = np.array([-u[1], u[0]])
        start = net.node_xy[net.edge_nodes[e, 0]]
        lat = -(net.edge_hw_m[e] + net.params.shoulder_m / 2)
        s = net.edge_span_m[e, 0] + 10.0
        end = net.edge_span_m[e, 1] - 10.0
        run = rng.random() < occupancy
        while s < end:
            if rng.random() < 0.15:  # occupancy comes in runs (driveways, hydrants, busy blocks)
                run = rng.random() < occupancy
            kind = CAR if rng.random() < 0.9 else rng.choice([VAN, TRUCK], p=[0.8, 0.2])
            e3 = KIND_EXTENT[kind, 0] + KIND_EXTENT[kind, 1] * np.clip(rng.standard_normal(3), -2.0, 2.0)
            if s + e3[0] > end:
                break
            if run:
                c = start + (s + e3[0] / 2) * u + (lat + rng.normal(0.0, 0.15)) * left
                xy.append(c)
                yaw.append(np.arctan2(u[1], u[0]) + rng.normal(0.0, 0.03) + (np.pi if rng.random() < 0.03 else 0.0))
                ext.append(e3)
                kinds.append(kind)
                s += e3[0] + rng.uniform(*p.parked_gap_m)
            else:
                s += slot_m
    if not xy:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.array(xy), np.array(yaw), np.array(ext), np.array(kinds, dtype=np.int64)


def parking_lots(
    net: RoadNetwork, rng: np.random.Generator, lot_prob: float, fill: tuple[float, float] = (0.3, 0.9)
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cars in roadside parking lots (in front of the set-back buildings): positions, yaws, extents, kinds.

    Each side of a road segment gets a lot with probability ``lot_prob``: one or two rows of stalls 2.7 m wide,
    cars perpendicular to the road, a random share of the stalls taken. Stalls inside a building are dropped.
    """
    p = net.params
    xy, yaw, ext, kinds = [], [], [], []
    for e in range(net.edge_dir.shape[0]):
        if rng.random() >= lot_prob:
            continue
        u = net.edge_dir[e]
        left = np.array([-u[1], u[0]])
        start = net.node_xy[net.edge_nodes[e, 0]]
        s0, s1 = net.edge_span_m[e] + np.array([12.0, -12.0])
        length = rng.uniform(25.0, 70.0)
        if s1 - s0 < length:
            continue
        a = rng.uniform(s0, s1 - length)
        n_stalls = int(length / 2.7)
        rows = 1 + int(rng.random() < 0.5)
        s = a + 2.7 * (np.arange(n_stalls) + 0.5)
        lat0 = -(net.edge_hw_m[e] + p.shoulder_m + p.sidewalk_m + 4.0)
        lat = lat0 - 7.0 * np.arange(rows)
        ss, ll = np.meshgrid(s, lat)
        taken = rng.random(ss.shape) < rng.uniform(*fill)
        ss, ll = ss[taken], ll[taken]
        m = ss.size
        kind = np.where(rng.random(m) < 0.9, CAR, VAN)
        e3 = KIND_EXTENT[kind, 0] + KIND_EXTENT[kind, 1] * np.clip(rng.standard_normal((m, 3)), -2.0, 2.0)
        xy.append(start + ss[:, None] * u + (ll + rng.normal(0.0, 0.2, m))[:, None] * left)
        base = np.arctan2(u[1], u[0]) + np.where(rng.random(m) < 0.5, np.pi / 2, -np.pi / 2)
        yaw.append(base + rng.normal(0.0, 0.05, m))
        ext.append(e3)
        kinds.append(kind)
    if not xy:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    xy_a, yaw_a, ext_a, kind_a = np.concatenate(xy), np.concatenate(yaw), np.concatenate(ext), np.concatenate(kinds)
    b = net.buildings
    inside = (
        (xy_a[:, None, 0] > b[None, :, 0] - 1.0)
        & (xy_a[:, None, 0] < b[None, :, 2] + 1.0)
        & (xy_a[:, None, 1] > b[None, :, 1] - 1.0)
        & (xy_a[:, None, 1] < b[None, :, 3] + 1.0)
    ).any(axis=1)
    keep = ~inside
    return xy_a[keep], yaw_a[keep], ext_a[keep], kind_a[keep]
