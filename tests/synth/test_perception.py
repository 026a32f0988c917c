"""Perception rows: contiguous tracks with real ids, one-hot labels, plausible noise, lights that match."""

from __future__ import annotations

import numpy as np

from lyftprep.labels import LABEL_INDEX
from lyftprep.synth import generate_scenes
from lyftprep.synth.perception import (
    CLS_CLUTTER,
    CLS_VEHICLE,
    WorldTracks,
    _occluded_by_vehicles,
    _piecewise,
    _segments_hit_boxes,
    _smooth_noise,
    observe,
)
from lyftprep.synth.roads import light_colors
from lyftprep.synth.world import EPOCH_NS, SceneParams


def test_tracks_are_contiguous_runs_numbered_by_first_appearance(short_scenes):
    for s in short_scenes:
        assert s.track_id.min() == 1
        fr = s.agent_frame
        for f in range(s.n_frames):
            ids = s.track_id[s.frame_rows(f)]
            assert np.all(np.diff(ids) > 0)  # sorted, unique within the frame
        ids = np.unique(s.track_id)
        assert np.array_equal(ids, np.arange(1, ids.size + 1))
        first = np.full(ids.size + 1, 10**9)
        last = np.full(ids.size + 1, -1)
        np.minimum.at(first, s.track_id, fr)
        np.maximum.at(last, s.track_id, fr)
        count = np.bincount(s.track_id)
        assert np.array_equal(count[1:], (last - first + 1)[1:])  # no gaps: a dropout ends a track
        assert np.all(np.diff(first[1:]) >= 0)


def test_labels_are_one_hot_or_cyclist_pedestrian_mixtures(short_scenes):
    for s in short_scenes:
        p = s.label_probabilities
        assert p.dtype == np.float32
        assert np.allclose(p.sum(axis=1), 1.0, atol=1e-6)
        arg = p.argmax(axis=1)
        allowed = {LABEL_INDEX[k] for k in ("UNKNOWN", "CAR", "CYCLIST", "PEDESTRIAN")}
        assert set(np.unique(arg).tolist()) <= allowed
        mixed = (p > 0).sum(axis=1) > 1
        assert (p[mixed][:, [LABEL_INDEX["CYCLIST"], LABEL_INDEX["PEDESTRIAN"]]].sum(axis=1) > 0.999).all()
        assert 0.15 < s.label_pass().mean() < 0.6  # UNKNOWN-heavy, like the real sample (0.29)


def test_velocity_is_zero_on_a_tracks_first_row(short_scenes):
    s = short_scenes[0]
    _, first_rows = np.unique(s.track_id, return_index=True)
    assert not np.any(s.velocity_mps[first_rows])
    assert np.any(s.velocity_mps)


def test_ranges_by_class(short_scenes):
    for s in short_scenes:
        d = np.linalg.norm(s.centroid_m - s.ego_translation_m[s.agent_frame, :2], axis=1)
        arg = s.label_probabilities.argmax(axis=1)
        assert d[arg == LABEL_INDEX["CAR"]].max() < 260.0
        assert d[arg == LABEL_INDEX["PEDESTRIAN"]].max() < 120.0


def test_light_faces_match_the_map_and_the_cycle(net, short_scenes):
    slot_of = {fid: (t, k) for t, fids in enumerate(net.face_ids) for k, fid in enumerate(fids)}
    lit = [s for s in short_scenes if s.tl_offsets[-1] > 0]
    for k in range(2, 12):  # short scenes do not all pass a light: draw more until one does
        if lit:
            break
        lit = [s for s in generate_scenes(net, 0, [k], SceneParams(n_frames=80)) if s.tl_offsets[-1] > 0]
    assert lit
    for s in lit:
        t_s = (s.timestamp_ns - EPOCH_NS) * 1e-9
        colors = light_colors(net, t_s)
        frames = np.repeat(np.arange(s.n_frames), np.diff(s.tl_offsets))
        for f, fid, lid, st in zip(frames, s.tl_face_id, s.tl_light_id, s.tl_face_status):
            light, slot = slot_of[str(fid)]
            assert net.light_ids[light] == lid
            assert st.sum() == 1.0 and st[1] == 0.0  # ACTIVE or UNKNOWN, one-hot
            if st[0] == 1.0:
                assert colors[f, light] == slot  # the lit face is the simulated colour (0 red, 1 yellow, 2 green)
        per_frame = np.diff(s.tl_offsets)
        assert np.all(per_frame % 6 == 0)  # 3 faces, each reported twice, as in the sample


def test_smooth_noise_has_unit_variance_and_small_second_differences():
    x = _smooth_noise(np.random.default_rng(0), 300, 400, 2, 8)
    assert abs(x.std() - 1.0) < 0.05
    assert np.abs(np.diff(x, 2, axis=0)).mean() < 0.1


def test_piecewise_holds_values_between_changes():
    change = np.array([[True], [False], [True], [False], [False]])
    samples = np.arange(5.0)[:, None]
    assert _piecewise(change, samples)[:, 0].tolist() == [0.0, 0.0, 2.0, 2.0, 2.0]


def test_segment_box_and_shadow_tests():
    boxes = np.array([[10.0, -5.0, 20.0, 5.0]])
    a = np.zeros((3, 2))
    b = np.array([[30.0, 0.0], [5.0, 0.0], [30.0, 20.0]])
    assert _segments_hit_boxes(a, b, boxes).tolist() == [True, False, False]
    rel = np.array([[10.0, 0.0], [30.0, 0.3], [30.0, 15.0]])
    hidden = _occluded_by_vehicles(rel, np.array([1.5, 1.5, 1.5]), np.array([True, False, False]))
    assert hidden.tolist() == [False, True, False]


def test_detection_falls_off_with_distance():
    n_f = 200
    xy = np.zeros((n_f, 3, 2))
    xy[:, 0] = (15.0, 0.0)  # a car at 15 m
    xy[:, 1] = (400.0, 0.0)  # a car out of range
    xy[:, 2] = (0.0, 20.0)  # a pole at 20 m
    world = WorldTracks(
        xy=xy,
        yaw=np.zeros((n_f, 3)),
        speed=np.zeros((n_f, 3)),
        extent=np.array([[4.5, 1.8, 1.5], [4.5, 1.8, 1.5], [0.3, 0.3, 2.0]]),
        cls=np.array([CLS_VEHICLE, CLS_VEHICLE, CLS_CLUTTER]),
        occluder=np.array([True, True, False]),
    )
    obs = observe(
        world, np.zeros((n_f, 2)), np.zeros(n_f), np.zeros((0, 4)), np.full(n_f, 0.1), np.random.default_rng(0)
    )
    near = np.abs(obs.xy[:, 0] - 15.0) < 3.0
    assert near.sum() > 0.8 * n_f
    assert not np.any(obs.xy[:, 0] > 300.0)
    pole = np.abs(obs.xy[:, 1] - 20.0) < 1.0
    assert 0.2 * n_f < pole.sum() < n_f
    # a static car's jitter: centimetres, not metres
    car = obs.xy[near]
    assert 0.005 < np.std(car[:, 1]) < 0.3
