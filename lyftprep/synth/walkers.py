"""Pedestrians on the sidewalks: walking round blocks, standing, waiting at crosswalks and crossing on "walk".

Each sidewalk is a closed loop (a block's, or the outer ring round the map); a pedestrian is a loop, an arc
length and a direction. Passing a crosswalk end ("station") it may wait there until its parallel traffic is
green and then cross to the station at the other end, joining that loop. All pedestrians step together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyftprep.synth.roads import RoadNetwork, walk_allowed

WALK, STAND, WAIT, CROSS = 0, 1, 2, 3
PED_EXTENT = np.array([[0.45, 0.50, 1.65], [0.10, 0.10, 0.12]])  # mean, spread (length, width, height)
BIKE_EXTENT = np.array([[1.75, 0.65, 1.70], [0.10, 0.08, 0.08]])


@dataclass(frozen=True)
class WalkerParams:
    speed_mps: tuple[float, float] = (0.9, 1.6)
    walk_mean_s: float = 40.0  # mean time walking before a stop
    stand_mean_s: float = 70.0  # mean time standing
    bike_share: float = 0.06  # people pushing or standing with a bicycle (reported as cyclists)
    cross_prob: float = 0.4  # chance of crossing at a crosswalk one passes


@dataclass
class Walkers:
    loop: np.ndarray  # (Q,) int
    arc_m: np.ndarray
    direction: np.ndarray  # +1 counter-clockwise, -1 clockwise
    speed_mps: np.ndarray
    mode: np.ndarray
    lat_m: np.ndarray  # offset across the sidewalk
    cw: np.ndarray  # crosswalk being waited at / crossed, -1
    cw_from: np.ndarray  # station index the crossing starts at
    progress: np.ndarray  # crossing progress in [0, 1]
    heading: np.ndarray  # heading while standing
    extent_m: np.ndarray  # (Q, 3)
    bike: np.ndarray  # (Q,) bool: with a bicycle
    cross_a: np.ndarray  # (Q, 2) where the current crossing starts
    cross_b: np.ndarray  # (Q, 2) ... and ends


def spawn_walkers(
    net: RoadNetwork, rng: np.random.Generator, per_km: float, params: WalkerParams | None = None
) -> Walkers:
    """Pedestrians spread over all sidewalk loops, ``per_km`` per km of sidewalk, half of them standing."""
    p = params or WalkerParams()
    perim = net.loop_cum[:, -1]
    n = int(rng.poisson(per_km * perim.sum() / 1000.0))
    loop = rng.choice(perim.size, size=n, p=perim / perim.sum())
    frac_stand = p.stand_mean_s / (p.stand_mean_s + p.walk_mean_s)
    ext = PED_EXTENT[0] + PED_EXTENT[1] * np.clip(rng.standard_normal((n, 3)), -2.0, 2.0)
    bike = rng.random(n) < p.bike_share
    ext[bike] = BIKE_EXTENT[0] + BIKE_EXTENT[1] * np.clip(rng.standard_normal((int(bike.sum()), 3)), -2.0, 2.0)
    return Walkers(
        loop=loop,
        arc_m=rng.uniform(0.0, 1.0, size=n) * perim[loop],
        direction=np.where(rng.random(n) < 0.5, 1.0, -1.0),
        speed_mps=rng.uniform(*p.speed_mps, size=n),
        mode=np.where(rng.random(n) < frac_stand, STAND, WALK),
        lat_m=rng.uniform(-1.0, 1.0, size=n) * net.params.sidewalk_m / 3,
        cw=np.full(n, -1),
        cw_from=np.full(n, -1),
        progress=np.zeros(n),
        heading=rng.uniform(-np.pi, np.pi, size=n),
        extent_m=ext,
        bike=bike,
        cross_a=np.zeros((n, 2)),
        cross_b=np.zeros((n, 2)),
    )


def loop_pose(
    net: RoadNetwork, loop: np.ndarray, arc_m: np.ndarray, lat_m: np.ndarray | float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) and counter-clockwise tangent headings (n,) at arc lengths along sidewalk loops, ``lat_m``
    across the sidewalk (towards the buildings), on the loop's inset rectangle so corners stay continuous."""
    cum = net.loop_cum[loop]  # (n, 5)
    rows = np.arange(loop.size)
    a = np.mod(arc_m, cum[:, -1])
    e = np.clip((a[:, None] >= cum[:, 1:4]).sum(axis=1), 0, 3)
    lat = np.broadcast_to(np.asarray(lat_m, dtype=np.float64), loop.shape)[:, None] * net.loop_inward[loop, None]
    inset = _inset_dirs(net)[loop]  # (n, 5, 2)
    p0 = net.loop_xy[loop, e] + lat * inset[rows, e]
    p1 = net.loop_xy[loop, e + 1] + lat * inset[rows, e + 1]
    seg = cum[rows, e + 1] - cum[rows, e]
    t = (a - cum[rows, e]) / np.maximum(seg, 1e-9)
    d = net.loop_xy[loop, e + 1] - net.loop_xy[loop, e]
    return p0 + t[:, None] * (p1 - p0), np.arctan2(d[:, 1], d[:, 0])


def _inset_dirs(net: RoadNetwork) -> np.ndarray:
    """(K, 5, 2): how each loop vertex moves per metre of inset (sum of its two edges' inward normals)."""
    if "inset" not in net._cache:
        d = np.diff(net.loop_xy, axis=1)  # (K, 4, 2) edge directions
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        nrm = np.stack([-d[..., 1], d[..., 0]], axis=2)  # left of a CCW edge = inside
        v = nrm + np.roll(nrm, 1, axis=1)  # vertex i joins edge i-1 and edge i
        net._cache["inset"] = np.concatenate([v, v[:, :1]], axis=1)
    return net._cache["inset"]


class WalkerSim:
    """Steps :class:`Walkers`; crossings start only while :func:`~lyftprep.synth.roads.walk_allowed`."""

    def __init__(self, net: RoadNetwork, walkers: Walkers, params: WalkerParams | None = None) -> None:
        self.net = net
        self.w = walkers
        self.p = params or WalkerParams()
        n_loops = net.loop_cum.shape[0]
        counts = np.bincount(net.station_loop, minlength=n_loops)
        self.loop_stations = np.full((n_loops, max(int(counts.max(initial=0)), 1)), -1)
        fill = np.zeros(n_loops, dtype=np.int64)
        for st, kl in enumerate(net.station_loop):
            self.loop_stations[kl, fill[kl]] = st
            fill[kl] += 1

    def step(self, t_s: float, dt_s: float, rng: np.random.Generator) -> None:
        net, w, p = self.net, self.w, self.p
        n = w.loop.size
        if n == 0:
            return
        u = rng.random((n, 3))
        walking, standing = w.mode == WALK, w.mode == STAND
        to_stand = walking & (u[:, 0] < dt_s / p.walk_mean_s)
        to_walk = standing & (u[:, 0] < dt_s / p.stand_mean_s)
        w.mode[to_stand] = STAND
        w.mode[to_walk] = WALK
        w.direction[to_walk & (u[:, 1] < 0.3)] *= -1.0

        waiting = np.flatnonzero(w.mode == WAIT)  # before this step's arrivals at crosswalks
        moving = w.mode == WALK
        perim = net.loop_cum[w.loop, -1]
        old = w.arc_m
        new = old + w.direction * w.speed_mps * dt_s * moving
        # stations passed this step (on the unwrapped arc, so wrapping round the loop is handled)
        st = self.loop_stations[w.loop]  # (n, S)
        st_arc = np.where(st >= 0, net.station_arc_m[np.maximum(st, 0)], np.nan)
        lo, hi = np.minimum(old, new), np.maximum(old, new)
        passed = np.zeros(st.shape, dtype=bool)
        for k in (-1.0, 0.0, 1.0):
            a = st_arc + k * perim[:, None]
            passed |= (a > lo[:, None]) & (a <= hi[:, None]) & moving[:, None]
        hit = passed.any(axis=1) & (u[:, 2] < p.cross_prob)
        w.arc_m = np.mod(new, perim)
        if hit.any():
            idx = np.flatnonzero(hit)
            station = st[idx, passed[idx].argmax(axis=1)]
            cws = net.station_cw[station]
            pick = np.where((cws[:, 1] >= 0) & (rng.random(idx.size) < 0.5), cws[:, 1], cws[:, 0])
            w.mode[idx] = WAIT
            w.cw[idx] = pick
            w.cw_from[idx] = station
            w.arc_m[idx] = net.station_arc_m[station]

        if waiting.size:
            ok = walk_allowed(net, t_s)[w.cw[waiting]]
            go = waiting[ok]
            if go.size:
                e = net.crosswalk_station[w.cw[go]]
                dest = np.where(e[:, 0] == w.cw_from[go], e[:, 1], e[:, 0])
                w.cross_a[go] = loop_pose(net, w.loop[go], w.arc_m[go], w.lat_m[go])[0]
                w.cross_b[go] = loop_pose(net, net.station_loop[dest], net.station_arc_m[dest], w.lat_m[go])[0]
                w.mode[go] = CROSS
                w.progress[go] = 0.0

        crossing = np.flatnonzero(w.mode == CROSS)
        if crossing.size:
            length = np.linalg.norm(np.diff(net.crosswalk_ends[w.cw[crossing]], axis=1)[:, 0], axis=1)
            w.progress[crossing] += w.speed_mps[crossing] * dt_s / np.maximum(length, 1.0)
            done = crossing[w.progress[crossing] >= 1.0]
            if done.size:
                e = net.crosswalk_station[w.cw[done]]
                dest = np.where(e[:, 0] == w.cw_from[done], e[:, 1], e[:, 0])
                w.loop[done] = net.station_loop[dest]
                w.arc_m[done] = net.station_arc_m[dest]
                w.mode[done] = WALK
                w.direction[done] = np.where(rng.random(done.size) < 0.5, 1.0, -1.0)
                w.cw[done] = -1

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (Q, 2) and headings (Q,), local frame."""
        net, w = self.net, self.w
        xy, tangent = loop_pose(net, w.loop, w.arc_m, w.lat_m)
        head = np.where(w.direction > 0, tangent, tangent + np.pi)
        crossing = np.flatnonzero(w.mode == CROSS)
        if crossing.size:
            a, b = w.cross_a[crossing], w.cross_b[crossing]
            t = np.clip(w.progress[crossing], 0.0, 1.0)[:, None]
            xy[crossing] = a + t * (b - a)
            head[crossing] = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
        waiting = np.flatnonzero(w.mode == WAIT)
        if waiting.size:
            ends = net.crosswalk_ends[w.cw[waiting]]
            st = net.crosswalk_station[w.cw[waiting]]
            fwd = st[:, 0] == w.cw_from[waiting]
            d = np.where(fwd[:, None], ends[:, 1] - ends[:, 0], ends[:, 0] - ends[:, 1])
            head[waiting] = np.arctan2(d[:, 1], d[:, 0])
        standing = w.mode == STAND
        w.heading = np.where(standing, w.heading, head)
        return xy, np.where(standing, w.heading, head)
