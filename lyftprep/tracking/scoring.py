"""Score any identities against the dataset's (TRACKING.md §3): IDSW, MOTA, MOTP, IDF1, fragmentations, mostly
tracked, and HOTA with its detection and association parts (DetA, AssA, LocA).

Ground truth: the rows passing the label filter, identified by dataset ``track_id``. Hypotheses: the same rows
where the setting's ``confirmed`` flag holds, identified by the setting's ids. Both sit at the row's centroid;
a pair can match when the centres are within 2 m (nuScenes' gate), cost = centre distance.

The events follow the CLEAR-MOT procedure exactly as ``motmetrics`` implements it (the tests cross-check them):
per frame, first keep every earlier correspondence that is still within the gate, then solve a min-cost
assignment for the rest (most matches first, then least distance); a match of an object to another hypothesis
than its last one is an ID switch. IDF1 comes from the global one-to-one object↔hypothesis assignment maximising
the frames where the pair is within the gate. Computed directly (numpy + scipy) because it is ~100 times faster
than building motmetrics' event tables, which matters when the report scores every setting on every scene.
MOTP is motmetrics' (the mean centre distance of the matched pairs, in metres).

HOTA (Luiten et al. 2021) follows TrackEval's ``HOTA`` metric exactly, with the similarity of a pair
``max(0, 1 - distance / gate)`` (1 at the same centre, 0 at the 2 m gate and beyond), averaged over the 19 thresholds
α = 0.05 ... 0.95: per frame a Hungarian assignment maximising global-alignment × similarity, then per α the pairs
with similarity ≥ α are true positives; DetA = TP / (TP + FN + FP), AssA = the TP-weighted mean of each matched
pair's TPA / (TPA + FNA + FPA), HOTA = sqrt(DetA · AssA). The sums it needs per α are summable over scenes, so
``combine`` gives TrackEval's combined-sequence values. The tests check every number against TrackEval 1.3.0.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

import numpy as np
import polars as pl
from scipy.optimize import linear_sum_assignment

from lyftprep.labels import DEFAULT_FILTER_THRESHOLD
from lyftprep.scene import Scene

GATE_M = 2.0
HOTA_ALPHAS = np.arange(0.05, 0.99, 0.05)  # TrackEval's 19 localisation thresholds
_EPS = np.finfo(float).eps
COUNT_KEYS = (
    "num_frames",
    "num_objects",
    "num_predictions",
    "num_unique_objects",
    "num_matches",
    "num_switches",
    "num_false_positives",
    "num_misses",
    "num_fragmentations",
    "mostly_tracked",
    "partially_tracked",
    "mostly_lost",
    "idtp",
)
# Float sums that combine over scenes by addition: MOTP's distance sum and HOTA's per-α parts.
SUM_KEYS = ("match_distance_sum", "hota_tp", "hota_assoc_sum", "hota_loc_sum")


def _assign(cost: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min-cost assignment over valid entries that first maximises the number of valid pairs (as motmetrics)."""
    if not valid.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = np.abs(cost[valid]).max() + 1.0
    big = 2.0 * min(cost.shape) * c + 1.0
    r, k = linear_sum_assignment(np.where(valid, cost, big))
    keep = valid[r, k]
    return r[keep], k[keep]


def score_scene(
    scene: Scene,
    track_id: np.ndarray,
    confirmed: np.ndarray | None = None,
    gate_m: float = GATE_M,
    label_threshold: float = DEFAULT_FILTER_THRESHOLD,
) -> dict:
    """Counts and metrics of hypothesis ids ``track_id`` (per agent row) against the scene's dataset ids."""
    track_id = np.asarray(track_id, dtype=np.int64)
    if track_id.shape != scene.track_id.shape:
        raise ValueError(f"track_id shape {track_id.shape} != {scene.track_id.shape}")
    gt_mask = scene.label_pass(label_threshold)
    hyp_mask = gt_mask if confirmed is None else gt_mask & np.asarray(confirmed, dtype=bool)
    xy = np.asarray(scene.centroid_m, dtype=np.float64)
    frame = scene.agent_frame
    return score_tracks(
        scene.n_frames,
        (frame[gt_mask], np.asarray(scene.track_id, dtype=np.int64)[gt_mask], xy[gt_mask]),
        (frame[hyp_mask], track_id[hyp_mask], xy[hyp_mask]),
        gate_m=gate_m,
    )


def score_tracks(
    n_frames: int,
    truth: tuple[np.ndarray, np.ndarray, np.ndarray],
    hypotheses: tuple[np.ndarray, np.ndarray, np.ndarray],
    gate_m: float = GATE_M,
) -> dict:
    """The metrics of hypotheses ``(frame, id, xy)`` per row against ground truth ``(frame, id, xy)`` per row.

    Both sides are their own rows with their own positions, so detections that were dropped, added or moved
    (``lyftprep.tracking.perception``) score against the clean scene. Rows must be sorted by frame.
    """
    g_frame, gt_id_all, g_xy = (np.asarray(a) for a in truth)
    h_frame, h_id, h_xy = (np.asarray(a) for a in hypotheses)
    g_xy, h_xy = g_xy.astype(np.float64, copy=False), h_xy.astype(np.float64, copy=False)
    gt_id_all, h_id = gt_id_all.astype(np.int64, copy=False), h_id.astype(np.int64, copy=False)
    for name, fr in (("ground truth", g_frame), ("hypotheses", h_frame)):
        if fr.shape[0] and (np.any(np.diff(fr) < 0) or fr[0] < 0 or fr[-1] >= n_frames):
            raise ValueError(f"{name} rows must be sorted by frame within [0, {n_frames})")
    frames = np.arange(n_frames + 1)
    g_off, h_off = np.searchsorted(g_frame, frames), np.searchsorted(h_frame, frames)
    gate2 = gate_m * gate_m

    last_match: dict[int, int] = {}  # object → hypothesis of its latest match (kept across gaps)
    n_match = n_switch = n_fp = n_miss = 0
    dist_sum = 0.0
    hota_frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per frame: gt ids, hyp ids, similarity
    pair_o: list[np.ndarray] = []
    pair_h: list[np.ndarray] = []
    # Per object row of the ground truth: was it matched (MATCH or SWITCH) in its frame? For FRAG / MT.
    gt_tracked = np.zeros(g_frame.shape[0], dtype=bool)

    for f in range(n_frames):
        g_rows = np.arange(g_off[f], g_off[f + 1])
        h_rows = np.arange(h_off[f], h_off[f + 1])
        n_g, n_h = g_rows.shape[0], h_rows.shape[0]
        if n_g == 0 or n_h == 0:
            n_miss += n_g
            n_fp += n_h
            continue
        oids, hids = gt_id_all[g_rows], h_id[h_rows]
        d2 = np.sum((g_xy[g_rows][:, None, :] - h_xy[h_rows][None, :, :]) ** 2, axis=2)
        dist = np.sqrt(d2)
        hota_frames.append((oids, hids, np.maximum(0.0, 1.0 - dist / gate_m)))
        valid = d2 <= gate2
        vi, vj = np.nonzero(valid)
        pair_o.append(oids[vi])
        pair_h.append(hids[vj])

        g_done = np.zeros(n_g, dtype=bool)
        h_done = np.zeros(n_h, dtype=bool)
        h_index = {int(h): j for j, h in enumerate(hids.tolist())}
        # 1. Keep correspondences that are still within the gate.
        for i, o in enumerate(oids.tolist()):
            h = last_match.get(o)
            if h is None:
                continue
            j = h_index.get(h)
            if j is not None and not h_done[j] and valid[i, j]:
                g_done[i] = h_done[j] = True
                n_match += 1
                dist_sum += float(dist[i, j])
        # 2. Assign the rest.
        gi, hj = np.flatnonzero(~g_done), np.flatnonzero(~h_done)
        if gi.shape[0] and hj.shape[0]:
            sub_valid = valid[np.ix_(gi, hj)]
            r, k = _assign(dist[np.ix_(gi, hj)], sub_valid)
            for i, j in zip(gi[r].tolist(), hj[k].tolist()):
                dist_sum += float(dist[i, j])
                o, h = int(oids[i]), int(hids[j])
                prev = last_match.get(o)
                if prev is not None and prev != h:
                    n_switch += 1
                else:
                    n_match += 1
                last_match[o] = h
                g_done[i] = h_done[j] = True
        n_miss += int(n_g - g_done.sum())
        n_fp += int(n_h - h_done.sum())
        gt_tracked[g_rows[g_done]] = True

    n_obj = int(g_frame.shape[0])
    n_hyp = int(h_frame.shape[0])
    frag, mt, pt, ml, n_unique = _track_quality(gt_id_all, g_frame, gt_tracked)
    idtp = _idtp(
        np.concatenate(pair_o) if pair_o else np.zeros(0, np.int64),
        np.concatenate(pair_h) if pair_h else np.zeros(0, np.int64),
    )
    counts = {
        "num_frames": n_frames,
        "num_objects": n_obj,
        "num_predictions": n_hyp,
        "num_unique_objects": n_unique,
        "num_matches": n_match,
        "num_switches": n_switch,
        "num_false_positives": n_fp,
        "num_misses": n_miss,
        "num_fragmentations": frag,
        "mostly_tracked": mt,
        "partially_tracked": pt,
        "mostly_lost": ml,
        "idtp": idtp,
        "match_distance_sum": dist_sum,
        **_hota_parts(hota_frames, gt_id_all, h_id),
    }
    return with_metrics(counts)


def _hota_parts(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]], gt_ids: np.ndarray, hyp_ids: np.ndarray):
    """HOTA's summable parts per α: true positives, Σ over TPs of their pair's association score, Σ of their
    similarity. ``frames`` holds, per frame with both sides present, the object ids, hypothesis ids and their
    (n_obj, n_hyp) similarity; ``gt_ids``/``hyp_ids`` every object / hypothesis row of the scene."""
    n_a = HOTA_ALPHAS.shape[0]
    zeros = {"hota_tp": np.zeros(n_a), "hota_assoc_sum": np.zeros(n_a), "hota_loc_sum": np.zeros(n_a)}
    if not frames:
        return {k: v.tolist() for k, v in zeros.items()}
    uo, gt_count = np.unique(gt_ids, return_counts=True)
    uh, hyp_count = np.unique(hyp_ids, return_counts=True)
    n_uh = uh.shape[0]
    # 1. Global alignment: per frame, each pair's similarity as a Jaccard share of its row's and column's sums.
    keys, shares, per_frame = [], [], []
    for oids, hids, sim in frames:
        gi, hi = np.searchsorted(uo, oids), np.searchsorted(uh, hids)
        denom = sim.sum(0)[None, :] + sim.sum(1)[:, None] - sim
        ok = denom > _EPS
        share = np.zeros_like(sim)
        share[ok] = sim[ok] / denom[ok]
        r, c = np.nonzero(share)
        keys.append(gi[r] * n_uh + hi[c])
        shares.append(share[r, c])
        per_frame.append((gi, hi))
    potential = np.bincount(np.concatenate(keys), np.concatenate(shares), minlength=uo.shape[0] * n_uh)
    potential = potential.reshape(uo.shape[0], n_uh)
    alignment = potential / (gt_count[:, None] + hyp_count[None, :] - potential)
    # 2. Per frame, the assignment maximising alignment × similarity; keep its pairs with a positive similarity.
    m_key, m_sim = [], []
    for (_, _, sim), (gi, hi) in zip(frames, per_frame):
        score = alignment[np.ix_(gi, hi)] * sim
        r, c = linear_sum_assignment(-score)
        pos = sim[r, c] > 0.0
        m_key.append(gi[r[pos]] * n_uh + hi[c[pos]])
        m_sim.append(sim[r[pos], c[pos]])
    key, msim = np.concatenate(m_key), np.concatenate(m_sim)
    # 3. Per α: TPs, and each matched (object, hypothesis) pair's TPA / (TPA + FNA + FPA).
    out = {k: v.copy() for k, v in zeros.items()}
    for a, alpha in enumerate(HOTA_ALPHAS):
        take = msim >= alpha - _EPS
        pair, tpa = np.unique(key[take], return_counts=True)
        union = gt_count[pair // n_uh] + hyp_count[pair % n_uh] - tpa
        out["hota_tp"][a] = take.sum()
        out["hota_assoc_sum"][a] = np.sum(tpa * (tpa / np.maximum(1, union)))
        out["hota_loc_sum"][a] = msim[take].sum()
    return {k: v.tolist() for k, v in out.items()}  # plain lists: JSON- and table-friendly


def _track_quality(oid: np.ndarray, frame: np.ndarray, tracked: np.ndarray) -> tuple[int, int, int, int, int]:
    """Fragmentations (tracked→missed transitions between an object's first and last tracked frame) and the
    mostly-tracked (≥ 80 % of its frames), partially-tracked and mostly-lost (< 20 %) object counts."""
    if oid.shape[0] == 0:
        return 0, 0, 0, 0, 0
    order = np.lexsort((frame, oid))
    o, t = oid[order], tracked[order]
    uniq, start, count = np.unique(o, return_index=True, return_counts=True)
    ratio = np.add.reduceat(t.astype(np.int64), start) / count
    mt = int(np.count_nonzero(ratio >= 0.8))
    ml = int(np.count_nonzero(ratio < 0.2))
    # A fragmentation starts where an object's row is missed right after a tracked row of the same object and
    # some later row of it is tracked again.
    same = o[1:] == o[:-1]
    starts_miss = same & t[:-1] & ~t[1:]
    # Has a tracked row at or after each position, within its object: reverse cumulative "any tracked".
    seg = np.repeat(np.arange(uniq.shape[0]), count)
    tracked_idx = np.where(t, np.arange(t.shape[0]), -1)
    last_tracked = np.maximum.reduceat(tracked_idx, start)[seg]
    frag = int(np.count_nonzero(starts_miss & (np.arange(1, t.shape[0]) < last_tracked[1:])))
    return frag, mt, int(uniq.shape[0]) - mt - ml, ml, int(uniq.shape[0])


def _idtp(pair_o: np.ndarray, pair_h: np.ndarray) -> int:
    """Frames matched under the best one-to-one object↔hypothesis assignment (IDF1's true positives)."""
    if pair_o.shape[0] == 0:
        return 0
    uo, io = np.unique(pair_o, return_inverse=True)
    uh, ih = np.unique(pair_h, return_inverse=True)
    weight = np.zeros((uo.shape[0], uh.shape[0]))
    np.add.at(weight, (io, ih), 1.0)
    r, c = linear_sum_assignment(weight, maximize=True)
    return int(weight[r, c].sum())


def with_metrics(counts: dict) -> dict:
    """``counts`` plus MOTA, IDF1 (and its precision/recall and false counts) computed from them."""
    out = dict(counts)
    n_obj, n_hyp, idtp = counts["num_objects"], counts["num_predictions"], counts["idtp"]
    out["idfn"] = n_obj - idtp
    out["idfp"] = n_hyp - idtp
    errors = counts["num_misses"] + counts["num_false_positives"] + counts["num_switches"]
    out["mota"] = 1.0 - errors / n_obj if n_obj else float("nan")
    out["idf1"] = 2.0 * idtp / (n_obj + n_hyp) if n_obj + n_hyp else float("nan")
    out["idp"] = idtp / n_hyp if n_hyp else float("nan")
    out["idr"] = idtp / n_obj if n_obj else float("nan")
    n_matched = counts["num_matches"] + counts["num_switches"]
    out["motp_m"] = counts["match_distance_sum"] / n_matched if n_matched else float("nan")
    tp = np.asarray(counts["hota_tp"], dtype=float)
    det_a = tp / np.maximum(1.0, n_obj + n_hyp - tp)  # TP / (TP + FN + FP)
    ass_a = np.asarray(counts["hota_assoc_sum"], dtype=float) / np.maximum(1.0, tp)
    loc_a = np.maximum(1e-10, np.asarray(counts["hota_loc_sum"], dtype=float)) / np.maximum(1e-10, tp)
    out["hota"] = float(np.mean(np.sqrt(det_a * ass_a)))
    out["deta"] = float(np.mean(det_a))
    out["assa"] = float(np.mean(ass_a))
    out["loca"] = float(np.mean(loc_a))
    return out


def combine(rows: Iterable[dict]) -> dict:
    """Overall metrics of several scenes: counts and sums added, then the ratios recomputed (as motmetrics'
    overall and TrackEval's combined sequence)."""
    rows = list(rows)
    counts: dict = {k: sum(int(r[k]) for r in rows) for k in COUNT_KEYS}
    counts["match_distance_sum"] = float(sum(r["match_distance_sum"] for r in rows))
    n_a = HOTA_ALPHAS.shape[0]
    for k in SUM_KEYS[1:]:
        counts[k] = (np.sum([np.asarray(r[k], dtype=float) for r in rows], axis=0) if rows else np.zeros(n_a)).tolist()
    return with_metrics(counts)


def score_settings(
    scenes: Sequence[Scene],
    settings: Sequence,
    identities: Callable | None = None,
    per_scene: bool = True,
    gate_m: float = GATE_M,
) -> pl.DataFrame:
    """One row per (setting, scene) and one overall row per setting (``scene_index`` null), for the report.

    ``settings`` are ``NoiseSetting`` objects; ``identities(scene, setting)`` defaults to ``assign_identities``
    (pass another to score cached tracks tables instead of recomputing them).
    """
    if identities is None:
        from lyftprep.tracking.settings import assign_identities as identities
    rows = []
    for setting in settings:
        scene_rows = []
        for scene in scenes:
            ident = identities(scene, setting)
            r = score_scene(
                scene, ident.track_id, ident.confirmed, gate_m=gate_m, label_threshold=setting.label_threshold
            )
            scene_rows.append(r)
            if per_scene:
                rows.append({"noise": setting.name, "scene_index": scene.scene_index, **r})
        rows.append({"noise": setting.name, "scene_index": None, **combine(scene_rows)})
    return pl.DataFrame(rows, schema_overrides={"scene_index": pl.Int64})
