"""What a perception stack reports about the simulated world: the ``agents`` rows and traffic-light faces.

Measured on the real sample (``single_scene.zarr``) and imitated here:
- detection range by class (cars to ~200 m, pedestrians ~90 m, small unknown objects ~45 m), blocked by
  buildings and, mostly, by nearer vehicles;
- tracks are contiguous runs: an object that drops out and comes back gets a new track id (the real scene's
  1653 tracks have no frame gaps; half last 5 frames or fewer);
- track ids are per scene, 1, 2, ... in order of first appearance, rows of a frame sorted by id;
- labels are one-hot (CAR for every motor vehicle, CYCLIST, PEDESTRIAN, or UNKNOWN), with whole runs of real
  objects reported as UNKNOWN and a few cyclist/pedestrian mixtures; UNKNOWN rows are mostly roadside clutter;
- centroids carry a slowly varying error (~0.1 m, correlated over ~1 s) plus heavy-tailed white jitter of a
  couple of centimetres (the sample's jitter does not grow with distance); partial views shrink the box and
  pull its centre towards the sensor; extents are piecewise constant with occasional jumps;
- yaws jitter by a few milliradians, boxes flip by π now and then, standing pedestrians' headings wander;
- ``velocity`` is a tracker's smoothed estimate: zero on a track's first row and mostly zero for UNKNOWN rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lyftprep.labels import LABEL_INDEX, N_LABELS

# Object classes (slots of the per-class parameter tables).
CLS_VEHICLE, CLS_CYCLIST, CLS_PEDESTRIAN, CLS_CLUTTER = 0, 1, 2, 3
BUILDING_EVERY = 4  # frames between building-occlusion tests
CLASS_LABEL = np.array([LABEL_INDEX["CAR"], LABEL_INDEX["CYCLIST"], LABEL_INDEX["PEDESTRIAN"], LABEL_INDEX["UNKNOWN"]])


@dataclass(frozen=True)
class PerceptionParams:
    """Per-class tables are ordered (vehicle, cyclist, pedestrian, clutter)."""

    range_m: tuple[float, ...] = (85.0, 65.0, 60.0, 42.0)  # distance where detection drops to one half
    range_width_m: tuple[float, ...] = (15.0, 12.0, 12.0, 3.0)
    max_range_m: tuple[float, ...] = (250.0, 120.0, 110.0, 55.0)
    near_detect: tuple[float, ...] = (0.97, 0.9, 0.9, 0.6)  # detection probability close by
    mixing: tuple[float, ...] = (0.08, 0.25, 0.25, 0.2)  # how fast detection state forgets (1 = independent)
    occluded_factor: float = 0.4
    building_factor: float = 0.03
    smooth_sigma_m: tuple[float, ...] = (0.10, 0.08, 0.06, 0.03)  # slowly varying centroid error, per axis
    smooth_frames: int = 8  # its correlation length
    white_m: tuple[float, ...] = (0.018, 0.015, 0.009, 0.012)  # white centroid jitter, per axis ...
    white_per_m: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # ... growing with distance (not in the sample)
    white_spread: float = 0.8  # log-normal spread of the per-frame jitter scale
    # yaw: white jitter, a piecewise-constant offset redrawn now and then, π flips, and random headings
    yaw_white_rad: tuple[float, ...] = (0.003, 0.02, 0.05, 0.0)
    yaw_redraw_rate: tuple[float, ...] = (0.3, 0.3, 0.3, 0.35)
    yaw_redraw_rad: tuple[float, ...] = (0.015, 0.08, 0.15, 0.08)
    yaw_flip_rate: tuple[float, ...] = (0.003, 0.02, 0.02, 0.002)
    yaw_random_rate: tuple[float, ...] = (0.002, 0.03, 0.25, 0.0)  # objects slower than 1 m/s
    partial_prob: tuple[float, ...] = (0.45, 0.35, 0.2, 0.15)  # chance a (re)drawn view is partial
    partial_change_rate: float = 0.05  # per frame
    extent_change_rate: float = 0.3  # per frame: the tracker's box is redrawn
    extent_sigma: float = 0.05  # relative, when redrawn
    unknown_run_prob: tuple[float, ...] = (0.06, 0.2, 0.35, 1.0)  # whole runs reported as UNKNOWN
    unknown_far_prob: float = 0.1  # extra UNKNOWN chance for vehicle runs starting beyond 80 m
    mixed_prob: tuple[float, ...] = (0.0, 0.3, 0.02, 0.0)  # cyclist/pedestrian probability mixtures
    velocity_alpha: float = 0.35  # smoothing of the velocity estimate
    unknown_zero_velocity: float = 0.93
    tl_range_m: float = 125.0
    tl_copies: int = 2  # the real sample reports every face twice per frame


@dataclass
class WorldTracks:
    """Ground truth of one scene, local frame: ``xy (F, N, 2)``, ``yaw (F, N)``, ``speed (F, N)``; per object
    ``extent (N, 3)``, ``cls (N,)`` and ``occluder (N,)`` (vehicles block the view)."""

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    extent: np.ndarray
    cls: np.ndarray
    occluder: np.ndarray


@dataclass
class Observations:
    """Agent rows in frame order (local frame), ready to become a :class:`~lyftprep.scene.Scene`."""

    frame: np.ndarray  # (R,) int
    track_id: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    extent: np.ndarray
    velocity: np.ndarray  # local frame
    label_probabilities: np.ndarray


def _segments_hit_boxes(a: np.ndarray, b: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(n,) bool: the segment a→b (n, 2) crosses any axis-aligned box (B, 4) (slab test, float32: it only
    decides visibility)."""
    if boxes.size == 0 or a.size == 0:
        return np.zeros(a.shape[0], dtype=bool)
    a32 = a.astype(np.float32)
    d = (b - a).astype(np.float32)
    d = np.where(np.abs(d) < 1e-6, np.float32(1e-6), d)
    inv = (1.0 / d)[:, None, :]
    t1 = (boxes[None, :, 0:2].astype(np.float32) - a32[:, None, :]) * inv
    t2 = (boxes[None, :, 2:4].astype(np.float32) - a32[:, None, :]) * inv
    tmin = np.minimum(t1, t2).max(axis=2)
    tmax = np.maximum(t1, t2).min(axis=2)
    return ((tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0)).any(axis=1)


def _occluded_by_vehicles(rel: np.ndarray, radius: np.ndarray, occluder: np.ndarray) -> np.ndarray:
    """(n,) bool: mostly hidden behind a nearer vehicle (angular shadow test, sensor at the origin)."""
    d = np.linalg.norm(rel, axis=1)
    occ = np.flatnonzero(occluder & (d < 60.0) & (d > 1.0))
    if occ.size == 0:
        return np.zeros(d.size, dtype=bool)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    half_occ = np.arctan2(radius[occ], d[occ])
    half_tgt = np.arctan2(radius, np.maximum(d, 1.0))
    db = np.abs((bearing[:, None] - bearing[None, occ] + np.pi) % (2 * np.pi) - np.pi)
    behind = d[:, None] > d[None, occ] + 1.5
    covered = db < (half_occ[None, :] - 0.3 * half_tgt[:, None])
    return (behind & covered).any(axis=1)


def _last_change(change: np.ndarray) -> np.ndarray:
    """(F, N) int: the frame of the latest ``True`` at or before each frame (0 when none)."""
    f = np.arange(change.shape[0])[:, None]
    return np.maximum.accumulate(np.where(change, f, 0), axis=0)


def _piecewise(change: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Hold ``samples[f]`` from each change frame until the next (vectorised over frames)."""
    last = _last_change(change)
    cols = np.arange(change.shape[1])[None, :]
    return samples[last, cols]


def _smooth_noise(rng: np.random.Generator, n_f: int, n: int, dims: int, width: int) -> np.ndarray:
    """(F, N, dims) unit-variance noise correlated over ~``width`` frames (white noise through three box
    filters, i.e. nearly Gaussian smoothing), so its frame-to-frame second differences stay small."""
    w = max(int(width), 1)
    x = rng.standard_normal((n_f + 3 * w, n, dims))
    kernel = np.ones(1)
    for _ in range(3):
        c = np.concatenate([np.zeros((1, n, dims)), np.cumsum(x, axis=0)])
        x = (c[w:] - c[:-w]) / w  # running mean over w frames
        kernel = np.convolve(kernel, np.ones(w) / w)
    return x[:n_f] / np.sqrt(np.sum(kernel**2))


def observe(
    world: WorldTracks,
    ego_xy: np.ndarray,
    ego_yaw: np.ndarray,
    buildings: np.ndarray,
    dt_s: np.ndarray,
    rng: np.random.Generator,
    params: PerceptionParams | None = None,
) -> Observations:
    """Detections of ``world`` from the AV at ``ego_xy`` (F, 2): which rows exist, their ids and noisy values."""
    p = params or PerceptionParams()
    n_f, n_obj = world.speed.shape
    cls = world.cls
    tab = {k: np.asarray(getattr(p, k))[cls] for k in (
        "range_m", "range_width_m", "max_range_m", "near_detect", "mixing", "smooth_sigma_m", "white_m",
        "white_per_m", "yaw_white_rad", "yaw_redraw_rate", "yaw_redraw_rad", "yaw_flip_rate", "yaw_random_rate",
        "partial_prob", "unknown_run_prob", "mixed_prob",
    )}  # fmt: skip
    rel = world.xy - ego_xy[:, None, :]
    dist = np.linalg.norm(rel, axis=2)
    cand = dist < tab["max_range_m"][None, :]

    # detection probability of the candidates: range, buildings, nearer vehicles
    p_det = np.zeros((n_f, n_obj))
    lo, hi = ego_xy.min(axis=0) - 250.0, ego_xy.max(axis=0) + 250.0
    near = (buildings[:, 2] > lo[0]) & (buildings[:, 0] < hi[0]) & (buildings[:, 3] > lo[1]) & (buildings[:, 1] < hi[1])
    buildings = buildings[near]
    radius = 0.3 * np.hypot(world.extent[:, 0], world.extent[:, 1])
    cf, ci = np.nonzero(cand)
    d = dist[cf, ci]
    pr = tab["near_detect"][ci] / (1.0 + np.exp((d - tab["range_m"][ci]) / tab["range_width_m"][ci]))
    # building shadows change slowly: test every BUILDING_EVERY-th frame and hold the answer in between
    sub = cand[::BUILDING_EVERY]
    sf, si = np.nonzero(sub)
    blocked_sub = np.zeros(sub.shape, dtype=bool)
    fs = sf * BUILDING_EVERY
    blocked_sub[sf, si] = _segments_hit_boxes(ego_xy[fs], world.xy[fs, si], buildings)
    blocked = blocked_sub[cf // BUILDING_EVERY, ci]
    p_det[cf, ci] = np.where(blocked, pr * p.building_factor, pr)
    bounds = np.searchsorted(cf, np.arange(n_f + 1))
    for f in range(n_f):
        idx = ci[bounds[f] : bounds[f + 1]]
        if idx.size:
            hidden = _occluded_by_vehicles(rel[f, idx], radius[idx], world.occluder[idx])
            p_det[f, idx[hidden]] *= p.occluded_factor

    # detection state: a two-state Markov chain with stationary probability p_det
    u = rng.random((n_f, n_obj))
    on = np.zeros((n_f, n_obj), dtype=bool)
    on[0] = u[0] < p_det[0]
    k = tab["mixing"]
    for f in range(1, n_f):
        stay = u[f] >= (1.0 - p_det[f]) * k
        start = u[f] < p_det[f] * k
        on[f] = np.where(on[f - 1], stay, start) & (p_det[f] > 0)
    seen = np.flatnonzero(on.any(axis=0))
    on = on[:, seen]
    n = seen.size
    xy_t, yaw_t, speed_t = world.xy[:, seen], world.yaw[:, seen], world.speed[:, seen]
    ext_t, cls_s = world.extent[seen], cls[seen]
    tab = {key: val[seen] for key, val in tab.items()}
    run_start = on & np.vstack([np.ones((1, n), dtype=bool), ~on[:-1]])

    # centroid error: smooth (viewpoint-dependent bias) + white jitter growing with distance
    dist_s = dist[:, seen]
    err = _smooth_noise(rng, n_f, n, 2, p.smooth_frames) * tab["smooth_sigma_m"][None, :, None]
    white = tab["white_m"][None, :] + tab["white_per_m"][None, :] * dist_s
    white = white * np.exp(rng.normal(0.0, p.white_spread, (n_f, n)))  # heavy tails, as in the sample
    err += rng.standard_normal((n_f, n, 2)) * white[..., None]

    # partial views (length, width factors), piecewise constant
    ch_part = run_start | (rng.random((n_f, n)) < p.partial_change_rate)
    partial = rng.random((n_f, n)) < tab["partial_prob"][None, :]
    f_len = np.where(partial, rng.uniform(0.06, 0.8, (n_f, n)), 1.0)
    f_wid = np.where(partial & (rng.random((n_f, n)) < 0.6), rng.uniform(0.3, 0.95, (n_f, n)), 1.0)
    f_len, f_wid = _piecewise(ch_part, f_len), _piecewise(ch_part, f_wid)
    # extent jitter, redrawn now and then (the real boxes keep their size for several frames)
    ch_ext = run_start | (rng.random((n_f, n)) < p.extent_change_rate)
    jit = _piecewise(ch_ext, np.exp(rng.normal(0.0, p.extent_sigma, (n_f, n, 3))))
    ext = ext_t[None, :, :] * jit
    ext[..., 0] *= f_len
    ext[..., 1] *= f_wid
    # a partial box covers the visible end: its centre moves towards the sensor
    head = np.stack([np.cos(yaw_t), np.sin(yaw_t)], axis=2)
    left = np.stack([-head[..., 1], head[..., 0]], axis=2)
    to_ego = ego_xy[:, None, :] - xy_t
    s_lon = np.sign(np.einsum("fnk,fnk->fn", to_ego, head))
    s_lat = np.sign(np.einsum("fnk,fnk->fn", to_ego, left))
    shift = (0.5 * ext_t[None, :, 0] * (1.0 - f_len) * s_lon)[..., None] * head
    shift += (0.5 * ext_t[None, :, 1] * (1.0 - f_wid) * s_lat)[..., None] * left
    xy_obs = xy_t + shift + err

    # yaw: white jitter, a held offset redrawn now and then, π flips, random headings for slow objects
    redraw = run_start | (rng.random((n_f, n)) < tab["yaw_redraw_rate"][None, :])
    held = _piecewise(redraw, rng.standard_normal((n_f, n)) * tab["yaw_redraw_rad"][None, :])
    slow = speed_t < 1.0
    flips = np.cumsum(rng.random((n_f, n)) < tab["yaw_flip_rate"][None, :], axis=0)
    rnd_ev = slow & (rng.random((n_f, n)) < tab["yaw_random_rate"][None, :])
    rnd = _piecewise(rnd_ev | run_start | ~slow, np.where(rnd_ev, rng.uniform(-np.pi, np.pi, (n_f, n)), 0.0))
    white_yaw = rng.standard_normal((n_f, n)) * tab["yaw_white_rad"][None, :] * np.where(speed_t < 0.5, 0.2, 1.0)
    yaw_obs = yaw_t + held + white_yaw + np.pi * (flips % 2) + rnd
    yaw_obs = (yaw_obs + np.pi) % (2 * np.pi) - np.pi

    # rows, runs and track ids: a new id per run, numbered in order of first appearance
    fr, obj = np.nonzero(on)  # frame-major order
    starts = run_start[fr, obj]
    run_of_row = np.cumsum(starts) - 1  # runs numbered in (frame, object) order of their starts
    # rows are in frame order; within a frame ordered by object, so runs started in the same frame are
    # numbered by object index; later rows of a run need the run's number: carry it along the object axis
    run_id = np.full((n_f, n), -1, dtype=np.int64)
    run_id[fr[starts], obj[starts]] = run_of_row[starts]
    run_id = np.maximum.accumulate(np.where(run_start, run_id, -1), axis=0)
    track = run_id[fr, obj] + 1
    order = np.lexsort((track, fr))
    fr, obj, track = fr[order], obj[order], track[order]
    n_runs = int(starts.sum())

    # labels per run
    run_obj = np.zeros(n_runs, dtype=np.int64)
    run_obj[track - 1] = obj
    run_frame = np.zeros(n_runs, dtype=np.int64)
    run_frame[run_id[run_start]] = np.nonzero(run_start)[0]
    run_dist = dist[run_frame, seen[run_obj]]
    run_cls = cls_s[run_obj]
    p_unk = tab["unknown_run_prob"][run_obj] + np.where(
        (run_cls == CLS_VEHICLE) & (run_dist > 80.0), p.unknown_far_prob, 0.0
    )
    run_unknown = rng.random(n_runs) < p_unk
    label = CLASS_LABEL[cls_s[obj]]
    label = np.where(run_unknown[track - 1], LABEL_INDEX["UNKNOWN"], label)
    probs = np.zeros((fr.size, N_LABELS), dtype=np.float32)
    probs[np.arange(fr.size), label] = 1.0
    mixed = (label != LABEL_INDEX["UNKNOWN"]) & (rng.random(fr.size) < tab["mixed_prob"][obj])
    if mixed.any():
        rows = np.flatnonzero(mixed)
        share = rng.uniform(0.15, 0.95, rows.size).astype(np.float32)
        own = label[rows]
        other = np.where(own == LABEL_INDEX["CYCLIST"], LABEL_INDEX["PEDESTRIAN"], LABEL_INDEX["CYCLIST"])
        probs[rows, own] = share
        probs[rows, other] = 1.0 - share

    # velocity: smoothed finite differences along each run; zero on a run's first row
    xy_rows = xy_obs[fr, obj]
    yaw_rows = yaw_obs[fr, obj].astype(np.float32)
    ext_rows = ext[fr, obj].astype(np.float32)
    vel = _velocity_estimate(xy_obs, on, run_start, dt_s, p.velocity_alpha)[fr, obj]
    unk_zero = rng.random(n_runs) < p.unknown_zero_velocity
    vel[(label == LABEL_INDEX["UNKNOWN"]) & unk_zero[track - 1]] = 0.0
    return Observations(
        frame=fr.astype(np.int64),
        track_id=track.astype(np.int64),
        xy=xy_rows,
        yaw=yaw_rows,
        extent=ext_rows,
        velocity=vel,
        label_probabilities=probs,
    )


def _velocity_estimate(
    xy: np.ndarray, on: np.ndarray, run_start: np.ndarray, dt_s: np.ndarray, alpha: float
) -> np.ndarray:
    """(F, N, 2) exponentially smoothed displacement / dt within runs; zero at run starts."""
    n_f = on.shape[0]
    out = np.zeros(xy.shape)
    for f in range(1, n_f):
        cont = on[f] & ~run_start[f]
        raw = (xy[f] - xy[f - 1]) / dt_s[f - 1]
        second = cont & run_start[f - 1]  # the first difference of a run starts the estimate
        est = np.where(second[:, None], raw, (1 - alpha) * out[f - 1] + alpha * raw)
        out[f] = np.where(cont[:, None], est, 0.0)
    return out


def observe_lights(
    light_xy: np.ndarray,
    light_dir: np.ndarray,
    colors: np.ndarray,
    ego_xy: np.ndarray,
    ego_yaw: np.ndarray,
    rng: np.random.Generator,
    params: PerceptionParams | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Traffic-light face rows per frame: lights ahead of the AV within range, every face ``tl_copies`` times;
    a light whose state is recognised reports its lit face ACTIVE (first), the others UNKNOWN.

    Returns ``frame (M,)``, ``light (M,)``, ``face slot (M,)`` (0 red, 1 yellow, 2 green) and ``active (M,)``.
    """
    p = params or PerceptionParams()
    n_f, n_t = colors.shape
    if n_t == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, np.zeros(0, dtype=bool)
    rel = light_xy[None, :, :] - ego_xy[:, None, :]
    dist = np.linalg.norm(rel, axis=2)
    fwd = np.stack([np.cos(ego_yaw), np.sin(ego_yaw)], axis=1)
    lon = np.einsum("ftk,fk->ft", rel, fwd)
    visible = (dist < p.tl_range_m) & (lon > 3.0) & (lon > 0.35 * dist)
    facing = np.einsum("tk,fk->ft", light_dir, fwd) > 0.7
    p_rec = np.where(facing, np.where(dist < 80.0, 0.9, 0.65), 0.55)
    u = rng.random((n_f, n_t))
    rec = np.zeros((n_f, n_t), dtype=bool)
    rec[0] = u[0] < p_rec[0]
    mix = 0.15
    for f in range(1, n_f):
        rec[f] = np.where(rec[f - 1], u[f] >= (1 - p_rec[f]) * mix, u[f] < p_rec[f] * mix)
    frames, lights, slots, active = [], [], [], []
    fr_v, lt_v = np.nonzero(visible)
    for f, t in zip(fr_v.tolist(), lt_v.tolist()):
        if rec[f, t]:
            lit = int(colors[f, t])
            seq = [lit] * p.tl_copies + [s for s in range(3) if s != lit] * p.tl_copies
            act = [True] * p.tl_copies + [False] * (2 * p.tl_copies)
        else:
            seq = [0, 1, 2] * p.tl_copies
            act = [False] * (3 * p.tl_copies)
        frames += [f] * len(seq)
        lights += [t] * len(seq)
        slots += seq
        active += act
    return (
        np.array(frames, dtype=np.int64),
        np.array(lights, dtype=np.int64),
        np.array(slots, dtype=np.int64),
        np.array(active, dtype=bool),
    )
