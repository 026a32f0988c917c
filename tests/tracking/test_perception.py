"""Detection-noise families: level 0 is the input bit for bit, seeds reproduce, each family does what it says,
names parse (and a bad part is named), the catalog refuses them for now, user hooks, and the tracking scores of
a tracker on noisy detections against motmetrics / TrackEval."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from lyftprep.errors import CatalogError
from lyftprep.labels import LABEL_INDEX
from lyftprep.tracking import NoiseSetting, assign_identities
from lyftprep.tracking.composition import Composition, run_composition, score_composition
from lyftprep.tracking.kalman import track_scene
from lyftprep.tracking.perception import ROW_FIELDS, Detections, apply_parts, is_detection_noise
from lyftprep.tracking.scoring import score_scene
from tests.tracking.conftest import mixed_scene, scene_from_rows

LEVEL_ZERO = ["drop-p0", "droprun-p0-4f", "droprange-100000m-100000m", "fp-r0", "jitter-0m", "yawjitter-0deg",
              "sizejitter-0m", "latency-0f"]  # fmt: skip
ALL_FAMILIES = ["drop-p0.2", "droprun-p0.1-3f", "droprange-15m-40m", "fp-r3", "jitter-0.3m", "yawjitter-5deg",
                "sizejitter-0.2m", "confuse", "latency-2f"]  # fmt: skip


def det_of(scene, name, seed=0) -> Detections:
    return run_composition(scene, Composition.parse(name, seed))[0]


def assert_same_rows(a, b):
    np.testing.assert_array_equal(a.agent_offsets, b.agent_offsets)
    for f in ROW_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f


@pytest.fixture(scope="module")
def scene():
    return mixed_scene(7, n_frames=40, n_tracks=25)


@pytest.mark.parametrize("name", LEVEL_ZERO)
def test_level_zero_is_the_input_bit_for_bit(scene, name):
    det = det_of(scene, name)
    assert_same_rows(det.scene, scene)
    np.testing.assert_array_equal(det.source_row, np.arange(scene.n_agents))
    ident = run_composition(scene, Composition.parse(name))[1]
    np.testing.assert_array_equal(ident.track_id, assign_identities(scene, NoiseSetting.parse("none")).track_id)


def test_level_zero_with_a_tracker_is_the_tracker(scene, real_scene_or_none):
    for sc in [scene, *([real_scene_or_none] if real_scene_or_none is not None else [])]:
        det, ident = run_composition(sc, Composition.parse("drop-p0+jitter-0m+tracker-lyft-10hz"))
        ref = track_scene(sc, "lyft-10hz")
        np.testing.assert_array_equal(ident.track_id, ref.track_id)
        np.testing.assert_array_equal(ident.confirmed, ref.confirmed)
        mine, theirs = score_composition(sc, det, ident), score_scene(sc, ref.track_id, ref.confirmed)
        assert {k: mine[k] for k in theirs} == theirs


@pytest.mark.parametrize("name", ALL_FAMILIES)
def test_the_same_seed_gives_the_same_output(scene, name):
    a, b, c = det_of(scene, name, 3), det_of(scene, name, 3), det_of(scene, name, 4)
    assert_same_rows(a.scene, b.scene)
    np.testing.assert_array_equal(a.source_row, b.source_row)
    differs = any(getattr(a.scene, f).tobytes() != getattr(c.scene, f).tobytes() for f in ROW_FIELDS)
    assert differs or a.scene.n_agents != c.scene.n_agents or name.startswith("latency"), name  # latency: no draws
    # the noise of a scene does not depend on other scenes: another scene index, another stream
    other = dataclasses.replace(scene, scene_index=scene.scene_index + 1, _cache={})
    assert det_of(other, name, 3).stats == det_of(other, name, 3).stats


def test_drops_are_nested_across_levels(scene):
    kept = [set(det_of(scene, f"drop-p{p}").source_row.tolist()) for p in (0.05, 0.2, 0.5)]
    assert kept[0] >= kept[1] >= kept[2] and len(kept[0]) > len(kept[2])
    n = scene.n_agents
    assert abs(len(kept[2]) / n - 0.5) < 0.05


def test_miss_runs_hide_whole_runs():
    rows = [(f, 1, float(f), 0.0) for f in range(200)]
    frame, tid, x, y = map(np.array, zip(*rows))
    sc = scene_from_rows(frame, tid, np.stack([x, y], 1))
    det = det_of(sc, "droprun-p0.05-4f", seed=1)
    missed = np.setdiff1d(np.arange(sc.n_agents), det.source_row)
    assert missed.shape[0] > 0 and det.stats["missed_in_runs"] == missed.shape[0]
    gaps = np.split(missed, np.flatnonzero(np.diff(missed) > 1) + 1)
    assert all(g.shape[0] >= 4 for g in gaps[:-1])  # every run but one cut by the scene's end is >= 4 rows
    assert gaps[-1].shape[0] >= 4 or gaps[-1][-1] == sc.n_agents - 1


def test_range_drops_follow_the_distance(scene):
    det = det_of(scene, "droprange-15m-40m")
    d = np.hypot(*(scene.centroid_m - scene.ego_translation_m[scene.agent_frame, :2]).T)
    kept = np.zeros(scene.n_agents, dtype=bool)
    kept[det.source_row] = True
    assert kept[d <= 15].all() and not kept[d >= 40].any()
    mid = (d > 20) & (d < 35)
    assert 0.2 < kept[mid].mean() < 0.8


def test_false_positives_are_plausible_new_rows(scene):
    det = det_of(scene, "fp-r4", seed=2)
    fp = det.source_row < 0
    n_fp = int(fp.sum())
    assert n_fp == det.stats["false_positives"] and abs(n_fp / scene.n_frames - 4) < 1.5
    s = det.scene
    assert_same_rows(det.take(np.flatnonzero(~fp)).scene, scene)  # the real rows untouched, in order
    ids = s.track_id[fp]
    assert np.unique(ids).shape[0] == n_fp and ids.min() > scene.track_id.max()
    # extents and label probabilities are those of real rows
    real = {tuple(r) for r in np.concatenate([scene.extent_m, scene.label_probabilities], 1).tolist()}
    assert all(tuple(r) in real for r in np.concatenate([s.extent_m[fp], s.label_probabilities[fp]], 1).tolist())
    for f in np.unique(s.agent_frame[fp]):
        rows = scene.centroid_m[scene.frame_rows(int(f))]
        pts = s.centroid_m[fp & (s.agent_frame == f)]
        assert (pts >= rows.min(0) - 5.0).all() and (pts <= rows.max(0) + 5.0).all()


def test_localisation_noise_has_its_sigma(scene):
    big = mixed_scene(1, n_frames=100, n_tracks=40)
    for name, field, sigma in (("jitter-0.3m", "centroid_m", 0.3), ("sizejitter-0.1m", "extent_m", 0.1)):
        moved = getattr(det_of(big, name).scene, field).astype(float) - getattr(big, field).astype(float)
        assert moved.std() == pytest.approx(sigma, rel=0.05), name
    dyaw = det_of(big, "yawjitter-5deg").scene.yaw_rad.astype(float) - big.yaw_rad.astype(float)
    dyaw = (dyaw + np.pi) % (2 * np.pi) - np.pi
    assert np.degrees(dyaw).std() == pytest.approx(5.0, rel=0.05)


def test_class_confusion_draws_from_the_row_probabilities():
    n = 4000
    xy = np.stack([np.arange(n) % 20 * 10.0, np.zeros(n)], 1)
    sc = scene_from_rows(np.arange(n) // 20, np.arange(n) % 20 + 1, xy)
    probs = np.zeros((n, 17), dtype=np.float32)
    probs[:, LABEL_INDEX["CAR"]] = 0.7
    probs[:, LABEL_INDEX["UNKNOWN"]] = 0.3
    sc = dataclasses.replace(sc, label_probabilities=probs, _cache={})
    det = det_of(sc, "confuse")
    out = det.scene.label_probabilities
    assert set(np.unique(out.sum(1))) == {1.0} and set(np.unique(out)) == {0.0, 1.0}
    unknown = out[:, LABEL_INDEX["UNKNOWN"]] == 1.0
    assert unknown.mean() == pytest.approx(0.3, abs=0.03)
    assert not det.scene.label_pass()[unknown].any() and det.scene.label_pass()[~unknown].all()


def test_latency_shows_old_frames(scene):
    det = det_of(scene, "latency-3f")
    s = det.scene
    assert s.n_frames == scene.n_frames
    assert (np.diff(s.agent_offsets)[:3] == 0).all()
    for f in (3, 10, scene.n_frames - 1):
        np.testing.assert_array_equal(s.centroid_m[s.frame_rows(f)], scene.centroid_m[scene.frame_rows(f - 3)])


def test_names_parse_and_bad_parts_are_named():
    comp = Composition.parse("drop-p0.1+jitter-0.3m+tracker-lyft-10hz", seed=5)
    assert [p.family for p in comp.parts] == ["drop", "jitter"] and comp.identity.preset == "lyft-10hz"
    assert Composition.parse("fp-r1").identity.kind == "none"
    assert Composition.parse("confuse+idswitch-p0.02-N").identity.mode == "N"
    assert comp.fingerprint() != Composition.parse("drop-p0.1+jitter-0.3m+tracker-lyft-10hz", 6).fingerprint()
    assert comp.fingerprint() != Composition.parse("drop-p0.1+jitter-0.31m+tracker-lyft-10hz", 5).fingerprint()
    bad = {
        "drop-p0.1+jiter-0.3m": "'jiter-0.3m'",
        "drop-p1.5": "probability 1.5",
        "tracker-lyft-10hz+drop-p0.1": "'tracker-lyft-10hz' must be the last",
        "drop-p0.1+tracker-kalman": "unknown tracker preset 'kalman'",
        "drop-p0.1++jitter-0m": "empty part",
        "droprange-50m-10m": "nearer than NEAR",
        "hook(tests.tracking.noise_hooks:undeclared)": "not a noise hook",
        "hook(tests.tracking.no_such_module:f)": "cannot load",
    }
    for name, msg in bad.items():
        with pytest.raises(CatalogError, match=msg):
            Composition.parse(name)
    assert is_detection_noise("drop-p0.1") and is_detection_noise("a+b") and not is_detection_noise("idswitch-p0-1")
    assert not is_detection_noise("tracker-lyft-10hz") and not is_detection_noise("none")


def test_the_catalog_parses_detection_noise_settings_and_names_a_bad_one(tmp_path):
    from lyftprep.pipeline.config import load_catalog

    for name in ("drop-p0.1+tracker-lyft-10hz", "jitter-0.3m"):
        setting = NoiseSetting.parse(name, seed=3)
        assert setting.kind == "detection" and setting.fingerprint() == Composition.parse(name, 3).fingerprint()
    path = tmp_path / "catalog.yaml"
    path.write_text("version: 1\nsources:\n  s: {synthetic: {scenes: 1}}\nnoise:\n  settings: [none, drop-p0.1]\n")
    assert load_catalog(path).setting("drop-p0.1").kind == "detection"
    path.write_text("version: 1\nsources:\n  s: {synthetic: {scenes: 1}}\nnoise:\n  settings: [drop-q0.1]\n")
    with pytest.raises(CatalogError, match=r"'drop-q0\.1' is not a detection-noise family") as exc:
        load_catalog(path)
    assert str(path) in str(exc.value)


def test_user_hooks(scene):
    name = "hook(tests.tracking.noise_hooks:shift_east,metres=2.5)+tracker-nuscenes-verbatim"
    comp = Composition.parse(name)
    assert "hook:tests.tracking.noise_hooks:shift_east/v2/metres=2.5" in comp.fingerprint()
    det, ident = run_composition(scene, comp)
    assert np.allclose(det.scene.centroid_m[:, 0] - scene.centroid_m[:, 0], 2.5, atol=0.01)
    assert_same_rows(det.scene, det_of(scene, name).scene)  # seeded
    assert ident.track_id.shape == (scene.n_agents,)
    det2, ident2 = run_composition(scene, Composition.parse("hook(tests.tracking.noise_hooks:every_other_frame)"))
    assert (det2.scene.agent_frame % 2 == 0).all()
    np.testing.assert_array_equal(ident2.track_id, np.arange(1, det2.scene.n_agents + 1))


def _reference_scores(scene, det, ident):
    """motmetrics and TrackEval on the same ground truth / hypotheses as ``score_composition``."""
    mm = pytest.importorskip("motmetrics")
    te = pytest.importorskip("trackeval")
    gt = scene.label_pass()
    hyp = det.scene.label_pass() & ident.confirmed
    acc = mm.MOTAccumulator(auto_id=True)
    uo, uh = np.unique(scene.track_id[gt]), np.unique(ident.track_id[hyp])
    data = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    for f in range(scene.n_frames):
        g = np.flatnonzero(gt & (scene.agent_frame == f))
        h = np.flatnonzero(hyp & (det.scene.agent_frame == f))
        d = np.sqrt(((scene.centroid_m[g][:, None] - det.scene.centroid_m[h][None]) ** 2).sum(-1))
        d = d.reshape(len(g), len(h))
        data["gt_ids"].append(np.searchsorted(uo, scene.track_id[g]))
        data["tracker_ids"].append(np.searchsorted(uh, ident.track_id[h]))
        data["similarity_scores"].append(np.maximum(0.0, 1.0 - d / 2.0))
        acc.update(scene.track_id[g].tolist(), ident.track_id[h].tolist(), np.where(d > 2.0, np.nan, d))
    data.update(num_gt_dets=int(gt.sum()), num_tracker_dets=int(hyp.sum()), num_gt_ids=uo.shape[0],
                num_tracker_ids=uh.shape[0], num_timesteps=scene.n_frames)  # fmt: skip
    names = ["num_matches", "num_switches", "num_false_positives", "num_misses", "num_fragmentations", "idtp", "motp"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = mm.metrics.create().compute(acc, metrics=names)
    res = te.metrics.HOTA().eval_sequence(data)
    out = {k: float(df[k].iloc[0]) for k in names}
    out.update({k.lower(): float(np.mean(res[k])) for k in ("HOTA", "DetA", "AssA")})
    return out


@pytest.mark.slow
def test_scores_of_a_tracker_on_noisy_detections_match_motmetrics_and_trackeval(real_scene):
    for name in ("drop-p0.1+jitter-0.3m+fp-r2+tracker-lyft-10hz", "latency-1f+confuse+tracker-nuscenes-verbatim"):
        det, ident = run_composition(real_scene, Composition.parse(name))
        mine = score_composition(real_scene, det, ident)
        ref = _reference_scores(real_scene, det, ident)
        assert mine["motp_m"] == pytest.approx(ref.pop("motp"), rel=1e-12)
        for k in ("hota", "deta", "assa"):
            assert mine[k] == pytest.approx(ref.pop(k), rel=1e-12, abs=1e-12), (name, k)
        assert {k: float(mine[k]) for k in ref} == ref, name
        assert mine["num_switches"] > 0 and mine["num_false_positives"] + mine["num_misses"] > 0


def test_apply_parts_checks_a_hook_s_rows(scene, monkeypatch):
    import tests.tracking.noise_hooks as hooks

    def broken(det, rng):
        return dataclasses.replace(det, source_row=det.source_row[:-1])

    broken.noise_version = "1"
    monkeypatch.setattr(hooks, "broken", broken, raising=False)
    parts = Composition.parse("hook(tests.tracking.noise_hooks:broken)").parts
    with pytest.raises(ValueError, match="source_row"):
        apply_parts(scene, parts)
