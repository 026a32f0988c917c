"""Scoring against dataset identities: a hand-worked example and a cross-check against motmetrics."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from lyftprep.tracking import NoiseSetting, assign_identities
from lyftprep.tracking.scoring import HOTA_ALPHAS, combine, score_scene, score_settings, score_tracks
from tests.factories import make_scene
from tests.tracking.conftest import mixed_scene, scene_from_rows


def hand_worked():
    """Objects 1, 2, 3 at x = 0, 10, 20 m; hypothesis ids a=11, b=12, c=13 per row; None = unconfirmed.

    frame 0: 1→a 2→b 3→c      3 matches
    frame 1: 1→b 2→a 3→c      2 ID switches, 1 match
    frame 2: 1→b 2→None 3→c   2 matches, 1 miss
    frame 3: 1→None 2→a       1 match, 1 miss
    frame 4: 1→b 2→a          2 matches
    Objects 13, hypotheses 11: MOTA = 1 - (2 misses + 0 FP + 2 IDSW) / 13 = 9/13.
    IDF1: best pairs 1-b (3 frames), 2-a (3), 3-c (3) → IDTP 9 → 2·9 / (13 + 11) = 0.75.
    Fragmentations: object 1 (missed at 3, back at 4) and object 2 (missed at 2, back at 3) → 2.
    Mostly tracked: 1 and 2 tracked 4/5 = 0.8, 3 tracked 3/3 → 3.
    """
    a, b, c = 11, 12, 13
    table = [
        (0, 1, a), (0, 2, b), (0, 3, c),
        (1, 1, b), (1, 2, a), (1, 3, c),
        (2, 1, b), (2, 2, None), (2, 3, c),
        (3, 1, None), (3, 2, a),
        (4, 1, b), (4, 2, a),
    ]  # fmt: skip
    frame = np.array([r[0] for r in table])
    obj = np.array([r[1] for r in table])
    xy = np.stack([10.0 * (obj - 1), np.zeros(len(obj))], axis=1)
    scene = scene_from_rows(frame, obj, xy)
    hyp = np.array([r[2] if r[2] is not None else -1 for r in table])
    conf = np.array([r[2] is not None for r in table])
    return scene, hyp, conf


def test_hand_worked_example():
    scene, hyp, conf = hand_worked()
    r = score_scene(scene, hyp, conf)
    assert r["num_objects"] == 13 and r["num_predictions"] == 11 and r["num_unique_objects"] == 3
    assert r["num_matches"] == 9 and r["num_switches"] == 2 and r["num_misses"] == 2
    assert r["num_false_positives"] == 0
    assert r["mota"] == pytest.approx(9 / 13)
    assert r["idtp"] == 9 and r["idf1"] == pytest.approx(0.75)
    assert r["num_fragmentations"] == 2
    assert (r["mostly_tracked"], r["partially_tracked"], r["mostly_lost"]) == (3, 0, 0)


def test_perfect_identities_score_perfectly(mixed_scenes):
    for scene in mixed_scenes:
        r = score_scene(scene, scene.track_id)
        assert r["num_switches"] == 0 and r["mota"] == 1.0 and r["idf1"] == 1.0 and r["num_fragmentations"] == 0


def test_a_permanent_swap_costs_two_switches_and_a_one_frame_swap_four():
    rows = [(f, t, 0.0 if t == 1 else 3.0) for f in range(10) for t in (1, 2)]
    frame, tid, x = map(np.array, zip(*rows))
    scene = scene_from_rows(frame, tid, np.stack([x, np.zeros_like(x)], 1))
    one = tid.copy()
    one[frame == 5] = 3 - tid[frame == 5]
    perm = np.where(frame >= 5, 3 - tid, tid)
    assert score_scene(scene, one)["num_switches"] == 4
    assert score_scene(scene, perm)["num_switches"] == 2


def motmetrics_counts(scene, hyp, conf, gate_m=2.0):
    mm = pytest.importorskip("motmetrics")
    acc = mm.MOTAccumulator(auto_id=True)
    gt_mask = scene.label_pass()
    hyp_mask = gt_mask & conf
    for f in range(scene.n_frames):
        rows = np.arange(scene.frame_rows(f).start, scene.frame_rows(f).stop)
        g, h = rows[gt_mask[rows]], rows[hyp_mask[rows]]
        d = np.sqrt(((scene.centroid_m[g][:, None] - scene.centroid_m[h][None]) ** 2).sum(-1))
        d[d > gate_m] = np.nan
        acc.update(scene.track_id[g].tolist(), hyp[h].tolist(), d.reshape(len(g), len(h)))
    names = [
        *("num_matches", "num_switches", "num_false_positives", "num_misses", "num_fragmentations"),
        *("mostly_tracked", "partially_tracked", "mostly_lost", "idtp", "num_objects", "num_predictions"),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = mm.metrics.create().compute(acc, metrics=[*names, "motp"])
    return {**{k: int(df[k].iloc[0]) for k in names}, "motp_m": float(df["motp"].iloc[0])}


def trackeval_data(scene, hyp, conf, gate_m=2.0):
    """TrackEval's per-sequence input (contiguous ids per timestep, similarity 1 - d / gate clipped at 0)."""
    gt_mask = scene.label_pass()
    hyp_mask = gt_mask & conf
    uo = np.unique(scene.track_id[gt_mask])
    uh = np.unique(hyp[hyp_mask])
    data = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    for f in range(scene.n_frames):
        rows = np.arange(scene.frame_rows(f).start, scene.frame_rows(f).stop)
        g, h = rows[gt_mask[rows]], rows[hyp_mask[rows]]
        d = np.sqrt(((scene.centroid_m[g][:, None] - scene.centroid_m[h][None]) ** 2).sum(-1)).reshape(len(g), len(h))
        data["gt_ids"].append(np.searchsorted(uo, scene.track_id[g]))
        data["tracker_ids"].append(np.searchsorted(uh, hyp[h]))
        data["similarity_scores"].append(np.maximum(0.0, 1.0 - d / gate_m))
    data.update(
        num_gt_dets=int(gt_mask.sum()), num_tracker_dets=int(hyp_mask.sum()),
        num_gt_ids=uo.shape[0], num_tracker_ids=uh.shape[0], num_timesteps=scene.n_frames,
    )  # fmt: skip
    return data


HOTA_FIELDS = {"hota": "HOTA", "deta": "DetA", "assa": "AssA", "loca": "LocA"}


def trackeval_hota(datas: list[dict]) -> dict:
    """TrackEval 1.3.0's HOTA of one sequence, or of several combined, as the means over α it reports."""
    te = pytest.importorskip("trackeval")
    metric = te.metrics.HOTA()
    per_seq = {str(i): metric.eval_sequence(d) for i, d in enumerate(datas)}
    res = per_seq["0"] if len(datas) == 1 else metric.combine_sequences(per_seq)
    assert len(res["HOTA"]) == HOTA_ALPHAS.shape[0]
    return {mine: float(np.mean(res[theirs])) for mine, theirs in HOTA_FIELDS.items()}


def assert_matches_trackeval(mine: dict, ref: dict) -> None:
    for k, v in ref.items():
        assert mine[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k


def crowded(seed):
    """Agents 1-3 m apart with jitter, so gates overlap and earlier correspondences compete."""
    s = make_scene(n_frames=30, n_tracks=25, seed=seed, drop_prob=0.15, spread_m=6.0)
    rng = np.random.default_rng(seed)
    return dataclasses.replace(s, centroid_m=s.centroid_m + rng.normal(0, 0.3, s.centroid_m.shape), _cache={})


@pytest.mark.parametrize("seed", range(3))
def test_matches_motmetrics(seed):
    cases = [(crowded(seed), name) for name in ("idswitch-p0.5-1", "idswitch-p0.5-N", "tracker-lyft-10hz")]
    cases += [(mixed_scene(seed), name) for name in ("idswitch-p0.3-2", "tracker-nuscenes-verbatim")]
    rng = np.random.default_rng(seed)
    for scene, name in cases:
        ident = assign_identities(scene, NoiseSetting.parse(name, seed=seed))
        conf = ident.confirmed & (rng.random(scene.n_agents) > 0.1)  # some misses everywhere
        hyp = ident.track_id
        mine = score_scene(scene, hyp, conf)
        ref = motmetrics_counts(scene, hyp, conf)
        assert mine["motp_m"] == pytest.approx(ref.pop("motp_m"), rel=1e-12)
        assert {k: mine[k] for k in ref} == ref, (seed, name)
        assert_matches_trackeval(mine, trackeval_hota([trackeval_data(scene, hyp, conf)]))


@pytest.mark.slow
def test_matches_motmetrics_and_trackeval_on_the_real_scene(real_scene):
    for name in ("none", "idswitch-p0.2-N", "tracker-nuscenes-verbatim", "tracker-lyft-10hz"):
        ident = assign_identities(real_scene, NoiseSetting.parse(name))
        mine = score_scene(real_scene, ident.track_id, ident.confirmed)
        ref = motmetrics_counts(real_scene, ident.track_id, ident.confirmed)
        assert mine["motp_m"] == pytest.approx(ref.pop("motp_m"), rel=1e-12, abs=1e-12), name
        assert {k: mine[k] for k in ref} == ref, name
        assert_matches_trackeval(mine, trackeval_hota([trackeval_data(real_scene, ident.track_id, ident.confirmed)]))
        if name == "none":
            assert mine["hota"] == mine["deta"] == mine["assa"] == 1.0


def test_hota_combines_over_scenes_as_trackeval():
    scenes = [crowded(s) for s in range(3)]
    rows, datas = [], []
    for scene in scenes:
        ident = assign_identities(scene, NoiseSetting.parse("tracker-lyft-10hz"))
        rows.append(score_scene(scene, ident.track_id, ident.confirmed))
        datas.append(trackeval_data(scene, ident.track_id, ident.confirmed))
    assert_matches_trackeval(combine(rows), trackeval_hota(datas))


def test_hota_hand_worked():
    """One object over two frames; one hypothesis 0.5 m off in frame 0 (similarity 1 - 0.5 / 2 = 0.75), none in
    frame 1. For α ≤ 0.75 (15 of the 19 thresholds): TP 1, FN 1, FP 0, so DetA 1/2, and the pair's TPA 1 over
    TPA + FNA + FPA = 1 + 1 + 0 gives AssA 1/2, HOTA 1/2; above 0.75 nothing matches (HOTA 0)."""
    truth = (np.array([0, 1]), np.array([1, 1]), np.zeros((2, 2)))
    hyp = (np.array([0]), np.array([7]), np.array([[0.5, 0.0]]))
    r = score_tracks(2, truth, hyp)
    n_ok = int(np.count_nonzero(HOTA_ALPHAS <= 0.75 + 1e-12))
    assert n_ok == 15
    assert r["hota"] == pytest.approx(0.5 * n_ok / 19)
    assert r["deta"] == pytest.approx(0.5 * n_ok / 19) and r["assa"] == pytest.approx(0.5 * n_ok / 19)
    assert r["loca"] == pytest.approx((0.75 * n_ok + 4) / 19)  # LocA is 1 where there is no TP (TrackEval)
    assert r["motp_m"] == pytest.approx(0.5) and r["num_misses"] == 1 and r["mota"] == pytest.approx(0.5)
    assert_matches_trackeval(r, trackeval_hota([{
        "gt_ids": [np.array([0]), np.array([0])], "tracker_ids": [np.array([0]), np.array([], dtype=int)],
        "similarity_scores": [np.array([[0.75]]), np.zeros((1, 0))],
        "num_gt_dets": 2, "num_tracker_dets": 1, "num_gt_ids": 1, "num_tracker_ids": 1, "num_timesteps": 2,
    }]))  # fmt: skip


def test_score_settings_table_has_per_scene_and_overall_rows():
    scenes = [make_scene(n_tracks=8, seed=s, scene_index=s, spread_m=8.0) for s in range(2)]
    settings = [NoiseSetting.parse(n) for n in ("none", "idswitch-p0.5-N", "tracker-lyft-10hz")]
    df = score_settings(scenes, settings)
    assert df.height == 3 * 3
    assert {"noise", "scene_index", "num_switches", "mota", "idf1", "num_fragmentations", "mostly_tracked"} <= set(
        df.columns
    )
    overall = df.filter(df["scene_index"].is_null())
    assert overall["noise"].to_list() == ["none", "idswitch-p0.5-N", "tracker-lyft-10hz"]
    none = overall.row(0, named=True)
    assert none["mota"] == 1.0 and none["idf1"] == 1.0
    per_scene = df.filter((df["noise"] == "idswitch-p0.5-N") & df["scene_index"].is_not_null()).to_dicts()
    again = combine(per_scene)
    row = overall.row(1, named=True)
    assert again["num_switches"] == row["num_switches"] and again["idf1"] == pytest.approx(row["idf1"])
