"""One synthetic scene: simulate the map's traffic and pedestrians, drive the AV, observe, and build a Scene.

Everything a scene draws comes from its own generator, so scene k is the same whatever else is generated.
The simulation runs in the network's local frame; positions and yaws are moved to the world frame at the end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lyftprep.scene import Scene
from lyftprep.synth.perception import (
    CLS_CLUTTER,
    CLS_CYCLIST,
    CLS_PEDESTRIAN,
    CLS_VEHICLE,
    PerceptionParams,
    WorldTracks,
    observe,
    observe_lights,
)
from lyftprep.synth.roads import RoadNetwork, light_colors
from lyftprep.synth.traffic import CAR, TrafficParams, TrafficSim, go_straight, park_cars, parking_lots, spawn_vehicles
from lyftprep.synth.walkers import WalkerParams, WalkerSim, spawn_walkers

EPOCH_NS = 1_571_000_000_000_000_000  # October 2019, when the Lyft Level-5 prediction data was recorded
AV_EXTENT_M = (4.87, 1.85, 1.8)  # l5kit's EGO_EXTENT
HOSTS = ("host-a004", "host-a007", "host-a011", "host-a013", "host-a101", "host-a102")


@dataclass(frozen=True)
class SceneParams:
    """What a scene contains. ``density`` scales moving vehicles, parked cars and pedestrians together."""

    n_frames: int = 248
    density: float = 1.0
    vehicles_per_km: float = 30.0  # moving vehicles per km of lane, at density 1
    parked_per_km: float = 18.0  # per km of parking strip, at density 1
    lot_prob: float = 0.06  # chance of a parking lot beside each side of a road segment, at density 1
    pedestrians_per_km: float = 14.0  # per km of sidewalk, at density 1
    cyclists_per_km: float = 0.4  # per km of lane, at density 1
    clutter_per_ha: float = 850.0  # static unknown objects per hectare near roads (not scaled by density)
    warmup_s: float = 25.0
    ego_min_speed_mps: float = 5.0  # the AV is drawn among cars at least this fast after the warm-up
    frame_dt_ms: tuple[float, float] = (99.4, 100.3)
    traffic: TrafficParams = field(default_factory=TrafficParams)
    walkers: WalkerParams = field(default_factory=WalkerParams)
    perception: PerceptionParams = field(default_factory=PerceptionParams)


def _clutter(net: RoadNetwork, rng: np.random.Generator, path_xy: np.ndarray, per_ha: float) -> tuple:
    """Static roadside objects (poles, bins, bushes, walls) within 70 m of the AV's path: positions, yaws,
    extents. ``per_ha`` per hectare at the road edges, thinning out over ~10 m beyond them."""
    lo, hi = path_xy.min(axis=0) - 70.0, path_xy.max(axis=0) + 70.0
    area_ha = float(np.prod(hi - lo)) / 1e4
    n = int(rng.poisson(per_ha * area_ha))
    xy = rng.uniform(lo, hi, size=(n, 2))
    # distance beyond the nearest road's edge (roads run along the grid lines)
    xs, ys = np.unique(net.node_xy[:, 0]), np.unique(net.node_xy[:, 1])
    hw_y = np.array([net.node_hw[net.node_xy[:, 0] == x, 1][0] for x in xs])
    hw_x = np.array([net.node_hw[net.node_xy[:, 1] == y, 0][0] for y in ys])
    beyond_x = (np.abs(xy[:, 0:1] - xs[None, :]) - hw_y[None, :]).min(axis=1)
    beyond_y = (np.abs(xy[:, 1:2] - ys[None, :]) - hw_x[None, :]).min(axis=1)
    beyond = np.minimum(beyond_x, beyond_y)
    keep_p = np.where(beyond < 0.0, 0.04, np.exp(-beyond / 10.0))
    near_path = np.min(np.linalg.norm(xy[:, None, :] - path_xy[None, ::10, :], axis=2), axis=1) < 70.0
    keep = (rng.random(n) < keep_p) & near_path
    xy = xy[keep]
    m = xy.shape[0]
    kind = rng.choice(3, size=m, p=[0.55, 0.33, 0.12])  # small, medium, large (walls, hedges)
    median = np.array([[0.55, 0.5, 1.1], [1.3, 1.2, 1.3], [2.5, 5.5, 1.6]])[kind]
    ext = median * np.exp(rng.normal(0.0, 0.5, size=(m, 3)))
    yaw = rng.uniform(-np.pi, np.pi, size=m)
    return xy, yaw, ext


def simulate_scene(
    net: RoadNetwork, rng: np.random.Generator, scene_index: int = 0, params: SceneParams | None = None
) -> Scene:
    """Simulate and observe one scene of ``params.n_frames`` frames at 10 Hz."""
    p = params or SceneParams()
    n_f = int(p.n_frames)
    lane_km = float(net.lane_length_m.sum()) / 1000.0
    veh = spawn_vehicles(net, rng, max(int(rng.poisson(p.vehicles_per_km * p.density * lane_km)), 1), p.traffic)
    traffic = TrafficSim(net, veh, p.traffic)
    bikes = spawn_vehicles(net, rng, int(rng.poisson(p.cyclists_per_km * p.density * lane_km)), p.traffic, True)
    cycling = TrafficSim(net, bikes, p.traffic)
    walkers = WalkerSim(net, spawn_walkers(net, rng, p.pedestrians_per_km * p.density, p.walkers), p.walkers)
    park_xy, park_yaw, park_ext, _ = park_cars(net, rng, p.parked_per_km * p.density, p.traffic)
    lot_xy, lot_yaw, lot_ext, _ = parking_lots(net, rng, min(p.lot_prob * p.density, 1.0))
    park_xy, park_yaw = np.concatenate([park_xy, lot_xy]), np.concatenate([park_yaw, lot_yaw])
    park_ext = np.concatenate([park_ext, lot_ext])

    t0_ns = EPOCH_NS + int(rng.integers(0, 30 * 86400)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
    dt_ns = np.round(rng.uniform(*p.frame_dt_ms, size=n_f - 1) * 1e6).astype(np.int64)
    ts = t0_ns + np.concatenate([[0], np.cumsum(dt_ns)])
    dt_s = np.concatenate([dt_ns * 1e-9, [0.1]])
    t_s = (ts - EPOCH_NS) * 1e-9

    # warm-up at 0.2 s steps (IDM is stable there; half the cost) so queues and platoons form before frame 0
    n_warm = round(p.warmup_s / 0.2)
    for k in range(n_warm):
        tk = t_s[0] - (n_warm - k) * 0.2
        traffic.step(tk, 0.2, rng)
        cycling.step(tk, 0.2, rng)
        walkers.step(tk, 0.2, rng)

    # the AV: a car moving when the scene starts, preferably along a main road with its green wave, and going
    # straight on from then (like the sample's AV, and most Lyft scenes: a vehicle cruising an arterial)
    moving = (veh.kind == CAR) & ~net.lane_junction[veh.lane] & (veh.v_mps > p.ego_min_speed_mps)
    edge = net.lane_edge[veh.lane]
    main = moving & (edge >= 0) & net.edge_wave[np.maximum(edge, 0)]
    pool = next((np.flatnonzero(m) for m in (main, moving, veh.kind == CAR) if m.any()), np.zeros(1, dtype=int))
    ego = int(rng.choice(pool))
    veh.extent_m[ego] = AV_EXTENT_M
    go_straight(net, veh, ego)
    n_v, n_b, n_q = veh.lane.size, bikes.lane.size, walkers.w.loop.size
    v_xy, v_yaw, v_speed = np.zeros((n_f, n_v, 2)), np.zeros((n_f, n_v)), np.zeros((n_f, n_v))
    b_xy, b_yaw, b_speed = np.zeros((n_f, n_b, 2)), np.zeros((n_f, n_b)), np.zeros((n_f, n_b))
    q_xy, q_yaw, q_speed = np.zeros((n_f, n_q, 2)), np.zeros((n_f, n_q)), np.zeros((n_f, n_q))
    for f in range(n_f):
        v_xy[f], v_yaw[f] = traffic.poses()
        v_speed[f] = veh.v_mps
        if n_b:
            b_xy[f], b_yaw[f] = cycling.poses()
            b_speed[f] = bikes.v_mps
        q_xy[f], q_yaw[f] = walkers.poses()
        if f + 1 < n_f:
            traffic.step(t_s[f], dt_s[f], rng)
            cycling.step(t_s[f], dt_s[f], rng)
            walkers.step(t_s[f], dt_s[f], rng)
    q_speed[:-1] = np.linalg.norm(np.diff(q_xy, axis=0), axis=2) / dt_s[:-1, None]
    q_speed[-1] = q_speed[-2] if n_f > 1 else 0.0
    ego_xy, ego_yaw = v_xy[:, ego], v_yaw[:, ego]
    others = np.delete(np.arange(n_v), ego)

    c_xy, c_yaw, c_ext = _clutter(net, rng, ego_xy, p.clutter_per_ha)
    n_p, n_c = park_xy.shape[0], c_xy.shape[0]
    world = WorldTracks(
        xy=np.concatenate(
            [
                v_xy[:, others],
                b_xy,
                np.broadcast_to(park_xy, (n_f, n_p, 2)),
                q_xy,
                np.broadcast_to(c_xy, (n_f, n_c, 2)),
            ],
            axis=1,
        ),
        yaw=np.concatenate(
            [v_yaw[:, others], b_yaw, np.broadcast_to(park_yaw, (n_f, n_p)), q_yaw, np.broadcast_to(c_yaw, (n_f, n_c))],
            axis=1,
        ),
        speed=np.concatenate(
            [v_speed[:, others], b_speed, np.zeros((n_f, n_p)), q_speed, np.zeros((n_f, n_c))], axis=1
        ),
        extent=np.concatenate([veh.extent_m[others], bikes.extent_m, park_ext, walkers.w.extent_m, c_ext]),
        cls=np.concatenate(
            [
                np.full(n_v - 1, CLS_VEHICLE),
                np.full(n_b, CLS_CYCLIST),
                np.full(n_p, CLS_VEHICLE),
                np.where(walkers.w.bike, CLS_CYCLIST, CLS_PEDESTRIAN),
                np.full(n_c, CLS_CLUTTER),
            ]
        ).astype(np.int64),
        occluder=np.concatenate(
            [
                np.ones(n_v - 1, dtype=bool),
                np.zeros(n_b, dtype=bool),
                np.ones(n_p, dtype=bool),
                np.zeros(n_q + n_c, dtype=bool),
            ]
        ),
    )
    obs = observe(world, ego_xy, ego_yaw, net.buildings, dt_s, rng, p.perception)
    colors = light_colors(net, t_s)
    tl_frame, tl_light, tl_slot, tl_active = observe_lights(
        net.light_xy, net.light_dir, colors, ego_xy, ego_yaw, rng, p.perception
    )
    return _to_scene(net, rng, scene_index, ts, ego_xy, ego_yaw, obs, (tl_frame, tl_light, tl_slot, tl_active))


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(F, 3, 3) Rz(yaw) @ Ry(pitch) @ Rx(roll); ``atan2(R[1,0], R[0,0])`` gives back the yaw."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    r = np.empty((yaw.size, 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    r[:, 1, 0], r[:, 1, 1], r[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    r[:, 2, 0], r[:, 2, 1], r[:, 2, 2] = -sp, cp * sr, cp * cr
    return r


def _to_scene(net, rng, scene_index, ts, ego_xy, ego_yaw, obs, tl) -> Scene:
    n_f = ts.size
    theta = net.rotation_rad
    ego_w = net.to_world(ego_xy)
    yaw_w = ego_yaw + theta
    grad = net.ground_grad(ego_w)
    fwd = np.stack([np.cos(yaw_w), np.sin(yaw_w)], axis=1)
    left = np.stack([-fwd[:, 1], fwd[:, 0]], axis=1)
    pitch = -np.arctan(np.einsum("fk,fk->f", grad, fwd))
    roll = np.arctan(np.einsum("fk,fk->f", grad, left))
    trans = np.column_stack([ego_w, net.ground_z(ego_w)])

    c, s = np.cos(theta), np.sin(theta)
    vel = obs.velocity
    vel_w = np.stack([c * vel[:, 0] - s * vel[:, 1], s * vel[:, 0] + c * vel[:, 1]], axis=1).astype(np.float32)
    yaw = ((obs.yaw.astype(np.float64) + theta + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)
    offsets = np.searchsorted(obs.frame, np.arange(n_f + 1)).astype(np.int64)

    tl_frame, tl_light, tl_slot, tl_active = tl
    face_table = np.array(net.face_ids, dtype="<U16").reshape(-1, 3)
    light_table = np.array(net.light_ids, dtype="<U16")
    status = np.zeros((tl_frame.size, 3), dtype=np.float32)
    status[tl_active, 0] = 1.0
    status[~tl_active, 2] = 1.0
    return Scene(
        scene_index=scene_index,
        host=str(rng.choice(HOSTS)),
        timestamp_ns=ts.astype(np.int64),
        ego_translation_m=trans,
        ego_rotation=_rotation(yaw_w, pitch, roll),
        agent_offsets=offsets,
        centroid_m=net.to_world(obs.xy),
        extent_m=obs.extent.astype(np.float32),
        yaw_rad=yaw,
        velocity_mps=vel_w,
        track_id=obs.track_id,
        label_probabilities=obs.label_probabilities,
        tl_offsets=np.searchsorted(tl_frame, np.arange(n_f + 1)).astype(np.int64),
        tl_face_id=face_table[tl_light, tl_slot] if tl_frame.size else np.zeros(0, dtype="<U16"),
        tl_light_id=light_table[tl_light] if tl_frame.size else np.zeros(0, dtype="<U16"),
        tl_face_status=status,
    )
