"""Summary statistics of l5kit-format scenes: what ``lyftprep inspect`` prints.

Pure functions over :class:`~lyftprep.scene.Scene` objects, returning plain dicts (JSON-ready), so the same
numbers describe the real sample and the synthetic generator's output and can be compared side by side.
Speeds come from centroid differences of the same ``track_id`` in consecutive frames (the stored
``velocity`` field is not what l5kit uses); nearest-neighbour distances are centre to centre among the agents
that pass the label filter in the same frame, as the study's "dense" subset (< 4 m) defines them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lyftprep.labels import DEFAULT_FILTER_THRESHOLD, LABEL_INDEX, N_LABELS, short_label
from lyftprep.scene import Scene

PERCENTILES: tuple[float, ...] = (5.0, 25.0, 50.0, 75.0, 95.0)
MAIN_CLASSES: tuple[str, ...] = ("CAR", "PEDESTRIAN", "CYCLIST", "UNKNOWN")
DENSE_NN_M = 4.0  # the study's "dense": nearest neighbour closer than 4 m
SPARSE_NN_M = 10.0  # "non dense": farther than 10 m
FAST_MPS = 3.0  # the study's "fast" agents
FLIP_RAD = 2.5  # a frame-to-frame yaw change this large counts as a heading flip


def percentiles(values: np.ndarray, q: Sequence[float] = PERCENTILES) -> dict[str, float] | None:
    """``{"p5": .., "p50": .., ...}`` of finite ``values`` (None when there are none)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    return {f"p{q_:g}": float(x) for q_, x in zip(q, np.percentile(v, q))}


def argmax_label(scene: Scene) -> np.ndarray:
    """(N,) int64: each row's most probable label index."""
    return scene.label_probabilities.argmax(axis=1).astype(np.int64)


def consecutive_pairs(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(prev, cur)`` of the same track id in frames ``f - 1`` and ``f`` (scene-relative rows)."""
    if scene.n_agents == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    frame = scene.agent_frame
    order = np.lexsort((frame, scene.track_id))
    tid, fr = scene.track_id[order], frame[order]
    same = (tid[1:] == tid[:-1]) & (fr[1:] == fr[:-1] + 1)
    return order[:-1][same], order[1:][same]


def speeds_mps(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Speeds from centroid differences over the frames' real time steps, and the row (``cur``) each
    speed belongs to."""
    prev, cur = consecutive_pairs(scene)
    frame = scene.agent_frame
    dt_s = (scene.timestamp_ns[frame[cur]] - scene.timestamp_ns[frame[prev]]).astype(np.float64) * 1e-9
    dist_m = np.linalg.norm(scene.centroid_m[cur] - scene.centroid_m[prev], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(dt_s > 0, dist_m / dt_s, np.nan)
    return speed, cur


def second_difference_mps2(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """|x[f+1] - 2 x[f] + x[f-1]| / dt² of tracks seen in three consecutive frames (nominal 0.1 s), and the
    middle rows: mostly the perception jitter, since real accelerations are a few m/s²."""
    prev, cur = consecutive_pairs(scene)
    nxt_of = np.full(scene.n_agents, -1, dtype=np.int64)
    nxt_of[prev] = cur
    mid = cur[nxt_of[cur] >= 0]
    before = np.full(scene.n_agents, -1, dtype=np.int64)
    before[cur] = prev
    c = scene.centroid_m
    acc = np.linalg.norm(c[nxt_of[mid]] - 2.0 * c[mid] + c[before[mid]], axis=1) / 0.01
    return acc, mid


def yaw_changes_rad(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """|wrapped yaw change| between consecutive frames of a track, and the ``cur`` rows."""
    prev, cur = consecutive_pairs(scene)
    d = scene.yaw_rad[cur].astype(np.float64) - scene.yaw_rad[prev].astype(np.float64)
    return np.abs((d + np.pi) % (2 * np.pi) - np.pi), cur


def nearest_neighbour_m(scene: Scene, mask: np.ndarray) -> np.ndarray:
    """(N,) float64: for rows in ``mask``, the centre-to-centre distance to the nearest other masked row of the
    same frame (inf when alone, NaN outside the mask).

    Frames are padded into one (F, K, K) distance block, so a whole scene is a handful of array operations.
    """
    out = np.full(scene.n_agents, np.nan)
    rows = np.flatnonzero(mask)
    if rows.size == 0:
        return out
    frame = scene.agent_frame[rows]
    counts = np.bincount(frame, minlength=scene.n_frames)
    k_max = int(counts.max())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(rows.size) - starts[frame]  # rows are in frame order already
    xy = np.full((scene.n_frames, k_max, 2), np.nan)
    xy[frame, slot] = scene.centroid_m[rows]
    d = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
    idx = np.arange(k_max)
    d[:, idx, idx] = np.inf
    d = np.where(np.isnan(d), np.inf, d)
    out[rows] = d.min(axis=2)[frame, slot]
    return out


def track_lengths(scene: Scene) -> np.ndarray:
    """Rows per track id (the real data's tracks are contiguous runs, so this is their length in frames)."""
    if scene.n_agents == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(scene.track_id, return_counts=True)[1]


def _label_counts(labels: np.ndarray) -> dict[str, int]:
    counts = np.bincount(labels, minlength=N_LABELS)
    return {short_label(i): int(c) for i, c in enumerate(counts) if c}


def summarize(scenes: Sequence[Scene], threshold: float = DEFAULT_FILTER_THRESHOLD) -> dict:
    """Every statistic ``lyftprep inspect`` reports, over all ``scenes`` together."""
    cat = _Concat(scenes, threshold)
    n_frames = int(sum(s.n_frames for s in scenes))
    main = {name: LABEL_INDEX[name] for name in MAIN_CLASSES}
    lab, ok = cat.label, cat.passes

    per_class_speed = {}
    per_class_extent = {}
    per_class_jitter = {}
    per_class_ego_dist = {}
    for name, idx in main.items():
        sel = lab[cat.speed_row] == idx
        per_class_speed[name] = percentiles(cat.speed[sel])
        m = lab == idx
        per_class_extent[name] = {
            "length_m": percentiles(cat.extent[m, 0]),
            "width_m": percentiles(cat.extent[m, 1]),
        }
        per_class_jitter[name] = percentiles(cat.acc[lab[cat.acc_row] == idx])
        per_class_ego_dist[name] = percentiles(cat.ego_dist[m])

    nn = cat.nn[ok]
    nn_finite = nn[np.isfinite(nn)]
    fast = ok[cat.speed_row] & (cat.speed > FAST_MPS)
    fast_nn = cat.nn[cat.speed_row[fast]]
    yaw_pass = ok[cat.yaw_row]
    status = cat.tl_status
    speeds_pass = cat.speed[ok[cat.speed_row]]
    return {
        "scenes": len(scenes),
        "frames": n_frames,
        "agents": int(lab.size),
        "tl_faces": int(status.shape[0]),
        "frames_per_scene": percentiles([s.n_frames for s in scenes], (0, 50, 100)),
        "agents_per_frame": percentiles(cat.agents_per_frame, (0, *PERCENTILES, 100)),
        "passing_agents_per_frame": percentiles(cat.pass_per_frame, (0, *PERCENTILES, 100)),
        "tl_faces_per_frame": percentiles(cat.tl_per_frame, (0, 50, 100)),
        "tl_face_status": {
            "ACTIVE": int((status.argmax(axis=1) == 0).sum()) if status.size else 0,
            "INACTIVE": int((status.argmax(axis=1) == 1).sum()) if status.size else 0,
            "UNKNOWN": int((status.argmax(axis=1) == 2).sum()) if status.size else 0,
        },
        "filter_threshold": float(threshold),
        "labels_argmax": _label_counts(lab),
        "labels_passing": _label_counts(lab[ok]),
        "rows_passing": int(ok.sum()),
        "label_max_probability": percentiles(cat.max_prob, (1, 5, 50)),
        "rows_with_mixed_labels": int(cat.mixed),
        "speed_mps": {"all": percentiles(cat.speed), "passing": percentiles(speeds_pass), **per_class_speed},
        "fast_fraction_passing": float(np.mean(speeds_pass > FAST_MPS)) if speeds_pass.size else None,
        "extent_m": per_class_extent,
        "nn_dist_m": {
            "percentiles": percentiles(nn_finite),
            "frac_lt_4m": float(np.mean(nn < DENSE_NN_M)) if nn.size else None,
            "frac_gt_10m": float(np.mean(nn > SPARSE_NN_M)) if nn.size else None,
            "fast_frac_lt_4m": float(np.mean(fast_nn < DENSE_NN_M)) if fast_nn.size else None,
            "fast_dense_rows": int(np.sum(fast_nn < DENSE_NN_M)),
        },
        "tracks": int(cat.track_lengths.size),
        "track_length_frames": percentiles(cat.track_lengths, (5, 25, 50, 75, 90, 100)),
        "second_difference_mps2": per_class_jitter,
        "yaw_change_rad": {
            "passing": percentiles(cat.dyaw[yaw_pass], (50, 90, 99)),
            "flip_fraction": float(np.mean(cat.dyaw > FLIP_RAD)) if cat.dyaw.size else None,
        },
        "velocity_field": {
            "zero_fraction": float(np.mean(cat.vel_zero)) if cat.vel_zero.size else None,
        },
        "ego_speed_mps": percentiles(cat.ego_speed),
        "distance_to_ego_m": per_class_ego_dist,
    }


class _Concat:
    """Per-row statistics of all scenes, concatenated (row indices rebased to the concatenation)."""

    def __init__(self, scenes: Sequence[Scene], threshold: float) -> None:
        parts: dict[str, list[np.ndarray]] = {k: [] for k in self._keys()}
        base = 0
        for s in scenes:
            lab = argmax_label(s)
            ok = s.label_pass(threshold)
            speed, srow = speeds_mps(s)
            acc, arow = second_difference_mps2(s)
            dyaw, yrow = yaw_changes_rad(s)
            ego = s.ego_translation_m[s.agent_frame, :2]
            d = np.diff(s.ego_translation_m[:, :2], axis=0)
            dt = np.diff(s.timestamp_ns).astype(np.float64) * 1e-9
            parts["label"].append(lab)
            parts["passes"].append(ok)
            parts["speed"].append(speed)
            parts["speed_row"].append(srow + base)
            parts["acc"].append(acc)
            parts["acc_row"].append(arow + base)
            parts["dyaw"].append(dyaw)
            parts["yaw_row"].append(yrow + base)
            parts["extent"].append(s.extent_m.astype(np.float64))
            parts["nn"].append(nearest_neighbour_m(s, ok))
            parts["ego_dist"].append(np.linalg.norm(s.centroid_m - ego, axis=1))
            parts["agents_per_frame"].append(np.diff(s.agent_offsets))
            parts["pass_per_frame"].append(np.bincount(s.agent_frame[ok], minlength=s.n_frames))
            parts["tl_per_frame"].append(np.diff(s.tl_offsets))
            parts["tl_status"].append(s.tl_face_status.reshape(-1, 3))
            parts["track_lengths"].append(track_lengths(s))
            parts["max_prob"].append(s.label_probabilities.max(axis=1))
            parts["n_nonzero"].append((s.label_probabilities > 0).sum(axis=1))
            parts["vel_zero"].append(~np.any(s.velocity_mps != 0, axis=1))
            with np.errstate(divide="ignore", invalid="ignore"):
                parts["ego_speed"].append(np.linalg.norm(d, axis=1) / dt)
            base += s.n_agents
        for k, v in parts.items():
            if k in ("extent", "tl_status"):
                width = 3
                arr = np.concatenate(v) if v else np.zeros((0, width))
            else:
                arr = np.concatenate(v) if v else np.zeros(0)
            setattr(self, k, arr)
        self.label = self.label.astype(np.int64)
        self.passes = self.passes.astype(bool)
        self.speed_row = self.speed_row.astype(np.int64)
        self.acc_row = self.acc_row.astype(np.int64)
        self.yaw_row = self.yaw_row.astype(np.int64)
        self.vel_zero = self.vel_zero.astype(bool)
        self.mixed = int(np.sum(self.n_nonzero > 1))

    @staticmethod
    def _keys() -> tuple[str, ...]:
        return (
            "label",
            "passes",
            "speed",
            "speed_row",
            "acc",
            "acc_row",
            "dyaw",
            "yaw_row",
            "extent",
            "nn",
            "ego_dist",
            "agents_per_frame",
            "pass_per_frame",
            "tl_per_frame",
            "tl_status",
            "track_lengths",
            "max_prob",
            "n_nonzero",
            "vel_zero",
            "ego_speed",
        )


def _fmt_pct(p: dict[str, float] | None, digits: int = 2) -> str:
    if p is None:
        return "-"
    return "  ".join(f"{k}={v:.{digits}f}" for k, v in p.items())


def format_summary(summary: dict, title: str = "") -> str:
    """The human-readable text ``lyftprep inspect`` prints for a :func:`summarize` dict."""
    s = summary
    lines = []
    if title:
        lines.append(title)
    lines.append(f"scenes {s['scenes']}  frames {s['frames']}  agents {s['agents']}  tl faces {s['tl_faces']}")
    lines.append(f"frames per scene      {_fmt_pct(s['frames_per_scene'], 0)}")
    lines.append(f"agents per frame      {_fmt_pct(s['agents_per_frame'], 1)}")
    lines.append(f"passing per frame     {_fmt_pct(s['passing_agents_per_frame'], 1)}")
    lines.append(f"tl faces per frame    {_fmt_pct(s['tl_faces_per_frame'], 0)}  status {s['tl_face_status']}")
    lines.append(f"labels (arg max)      {s['labels_argmax']}")
    lines.append(f"labels (> {s['filter_threshold']:g} filter) {s['labels_passing']}  rows {s['rows_passing']}")
    mixed = s["rows_with_mixed_labels"]
    lines.append(f"label max probability {_fmt_pct(s['label_max_probability'])}  rows with >1 label: {mixed}")
    lines.append("speed m/s (centroid differences, by arg-max label of the later row)")
    for k, v in s["speed_mps"].items():
        lines.append(f"  {k:<12} {_fmt_pct(v)}")
    lines.append(f"  fast (> {FAST_MPS:g} m/s) fraction of passing rows: {_fmt(s['fast_fraction_passing'])}")
    lines.append("extent m (length / width)")
    for k, v in s["extent_m"].items():
        lines.append(f"  {k:<12} L {_fmt_pct(v['length_m'])}")
        lines.append(f"  {'':<12} W {_fmt_pct(v['width_m'])}")
    nn = s["nn_dist_m"]
    lines.append(f"nearest neighbour m   {_fmt_pct(nn['percentiles'])}")
    lines.append(
        f"  < {DENSE_NN_M:g} m: {_fmt(nn['frac_lt_4m'])}  > {SPARSE_NN_M:g} m: {_fmt(nn['frac_gt_10m'])}  "
        f"fast rows < {DENSE_NN_M:g} m: {_fmt(nn['fast_frac_lt_4m'])} ({nn['fast_dense_rows']} rows)"
    )
    lines.append(f"tracks {s['tracks']}  length (frames) {_fmt_pct(s['track_length_frames'], 0)}")
    lines.append("second difference m/s² (jitter)")
    for k, v in s["second_difference_mps2"].items():
        lines.append(f"  {k:<12} {_fmt_pct(v)}")
    y = s["yaw_change_rad"]
    lines.append(
        f"yaw change rad        {_fmt_pct(y['passing'], 3)}  flips (> {FLIP_RAD:g}): {_fmt(y['flip_fraction'])}"
    )
    lines.append(f"velocity field zero   {_fmt(s['velocity_field']['zero_fraction'])}")
    lines.append(f"ego speed m/s         {_fmt_pct(s['ego_speed_mps'])}")
    lines.append("distance to the AV m")
    for k, v in s["distance_to_ego_m"].items():
        lines.append(f"  {k:<12} {_fmt_pct(v, 1)}")
    return "\n".join(lines)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"
