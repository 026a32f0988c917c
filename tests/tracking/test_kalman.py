"""The vectorised tracker: equal to the slow filterpy reference, blind to track_id, and its lifecycle rules."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.labels import LABEL_INDEX
from lyftprep.tracking.classes import CLASS_INDEX, NOT_TRACKED, tracker_class
from lyftprep.tracking.kalman import align_yaw, track_scene, wrap_pi, yaw_difference
from lyftprep.tracking.presets import PRESETS
from tests.tracking.conftest import crossing_scene, mixed_scene, scene_from_rows
from tests.tracking.reference_tracker import reference_track

PRESET_NAMES = list(PRESETS)


def assert_same_as_reference(scene, preset_name):
    preset = PRESETS[preset_name]
    ref_ids, ref_conf, ref_state = reference_track(scene, preset)
    res = track_scene(scene, preset, with_state=True)
    np.testing.assert_array_equal(res.track_id, ref_ids)
    np.testing.assert_array_equal(res.confirmed, ref_conf)
    # The filtered states agree too (to rounding; yaw compared modulo 2π).
    ok = ~np.isnan(ref_state).any(axis=1)
    np.testing.assert_array_equal(ok, ~np.isnan(res.state).any(axis=1))
    diff = res.state[ok] - ref_state[ok]
    diff[:, 2] = (diff[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(diff).max(initial=0.0) < 1e-6
    return res


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_equals_reference_on_synthetic_scenes(preset, mixed_scenes):
    for scene in [crossing_scene(), *mixed_scenes]:
        res = assert_same_as_reference(scene, preset)
        assert res.stats["tracker_ids"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_equals_reference_on_the_real_scene(preset, real_scene):
    res = assert_same_as_reference(real_scene, preset)
    assert res.stats["detections"] == int(real_scene.label_pass().sum())


def test_equals_reference_with_nan_detections():
    scene = mixed_scene(5, n_frames=30, n_tracks=12)
    xy = scene.centroid_m.copy()
    xy[[3, 40, 41, 100]] = np.nan
    yaw = scene.yaw_rad.copy()
    yaw[200] = np.nan
    scene = dataclasses.replace(scene, centroid_m=xy, yaw_rad=yaw, _cache={})
    for preset in PRESET_NAMES:
        res = assert_same_as_reference(scene, preset)
        assert res.stats["dropped_nan"] > 0


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_scrambling_track_id_changes_nothing(preset, mixed_scenes, real_scene_or_none):
    scenes = [*mixed_scenes, *([real_scene_or_none] if real_scene_or_none is not None else [])]
    rng = np.random.default_rng(0)
    for scene in scenes:
        base = track_scene(scene, preset)
        scrambled = scene.with_track_ids(rng.integers(0, 2**40, size=scene.n_agents))
        res = track_scene(scrambled, preset)
        np.testing.assert_array_equal(res.track_id, base.track_id)
        np.testing.assert_array_equal(res.confirmed, base.confirmed)


@pytest.mark.parametrize("preset", PRESET_NAMES)
def test_ids_unique_per_frame_and_untracked_rows(preset, mixed_scenes):
    for scene in mixed_scenes:
        res = track_scene(scene, preset)
        key = scene.agent_frame * 10**9 + res.track_id
        assert np.unique(key).shape[0] == key.shape[0]
        untracked = tracker_class(scene.label_probabilities) == NOT_TRACKED
        assert untracked.any()
        assert not res.confirmed[untracked].any()
        # an untracked row's id is its own: used by no other row of the scene
        u_ids = res.track_id[untracked]
        assert np.unique(u_ids).shape[0] == u_ids.shape[0]
        assert not np.isin(u_ids, res.track_id[~untracked]).any()
        assert res.track_id.min() == 1


def test_ids_restart_in_every_scene():
    a = mixed_scene(2)
    b = dataclasses.replace(a, scene_index=17, agent_row0=12345, frame0=999, _cache={})
    np.testing.assert_array_equal(track_scene(a).track_id, track_scene(b).track_id)


def test_crossing_cars_keep_their_ids_and_confirmation_rules():
    scene = crossing_scene()
    for preset in PRESET_NAMES:
        res = track_scene(scene, preset)
        for t in (1, 2, 3, 4, 5):  # the X crossing, the side-by-side pair and the pedestrian next to a car
            ids = np.unique(res.track_id[scene.track_id == t])
            assert ids.shape[0] == 1, (preset, t, ids)
    # Track 6 disappears for 5 frames: nuscenes-verbatim (max_age 2) starts a new track, lyft-10hz bridges it.
    gap = scene.track_id == 6
    assert np.unique(track_scene(scene, "nuscenes-verbatim").track_id[gap]).shape[0] == 2
    assert np.unique(track_scene(scene, "lyft-10hz").track_id[gap]).shape[0] == 1
    # Confirmation: every track is confirmed in its class's first min_hits frames, and after min_hits hits.
    res = track_scene(scene, "nuscenes-verbatim")
    after = (scene.track_id == 6) & (scene.agent_frame >= 20)
    frames_after = scene.agent_frame[after]
    np.testing.assert_array_equal(res.confirmed[after], frames_after >= 22)  # hits 1, 2 at frames 20, 21
    assert res.confirmed[scene.agent_frame < 3].all()


def test_class_quirk_verbatim_keeps_a_lone_class_alive():
    """A cyclist vanishes for 12 frames while cars are present. The published quirk (its class's tracker does not
    run without cyclist detections) keeps its track; lyft-10hz ages it out (max_age 10 frames)."""
    rows = []
    for f in range(40):
        rows.append((f, 1, 10.0 * f * 0.1, 0.0, "CAR"))
        if not 10 <= f < 22:
            rows.append((f, 2, 0.5 * f * 0.1, 20.0, "CYCLIST"))
    frame, tid, x, y, lab = zip(*rows)
    scene = scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], 1), list(lab))
    bike = scene.track_id == 2
    assert np.unique(track_scene(scene, "nuscenes-verbatim").track_id[bike]).shape[0] == 1
    assert np.unique(track_scene(scene, "lyft-10hz").track_id[bike]).shape[0] == 2
    for preset in PRESET_NAMES:
        assert_same_as_reference(scene, preset)


def test_classes_never_mix():
    """A pedestrian walking exactly through a car's positions never takes the car's id."""
    rows = []
    for f in range(30):
        rows.append((f, 1, 1.0 * f, 0.0, "CAR"))
        rows.append((f, 2, 1.0 * f + (0.0 if f == 15 else 0.8), 0.0, "PEDESTRIAN"))
    frame, tid, x, y, lab = zip(*rows)
    scene = scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], 1), list(lab))
    res = track_scene(scene, "lyft-10hz")
    car, ped = res.track_id[scene.track_id == 1], res.track_id[scene.track_id == 2]
    assert not np.isin(car, ped).any()


def test_heading_flips_keep_the_track():
    rows = []
    for f in range(30):
        yaw = 0.3 + (np.pi if f % 4 == 2 else 0.0)  # the detector reports the heading backwards now and then
        rows.append((f, 1, 5.0 * f * 0.1 * np.cos(0.3), 5.0 * f * 0.1 * np.sin(0.3), yaw))
    frame, tid, x, y, yaw = zip(*rows)
    scene = scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], 1), "CAR", np.array(yaw))
    for preset in PRESET_NAMES:
        res = assert_same_as_reference(scene, preset)
        assert np.unique(res.track_id).shape[0] == 1


def test_angle_rules():
    assert yaw_difference(np.array(np.pi - 0.1), np.array(-0.1))[()] == pytest.approx(0.0, abs=1e-12)
    assert yaw_difference(np.array(0.2), np.array(0.1))[()] == pytest.approx(0.1)
    assert yaw_difference(np.array(3.0), np.array(-3.0))[()] == pytest.approx(6.0 - 2 * np.pi)
    np.testing.assert_allclose(
        wrap_pi(np.array([np.pi, -np.pi, 4.0, -4.0])), [-np.pi, -np.pi, 4 - 2 * np.pi, 2 * np.pi - 4]
    )
    # a track heading 0 meeting a detection at 179° flips to 180° (= -180°), then sits within π of it
    assert align_yaw(np.array(0.0), np.array(np.radians(179)))[()] == pytest.approx(np.pi)
    assert align_yaw(np.array(3.1), np.array(-3.1))[()] == pytest.approx(3.1 - 2 * np.pi)


def test_class_mapping():
    probs = np.zeros((6, 17), dtype=np.float32)
    probs[0, LABEL_INDEX["VAN"]] = 1.0
    probs[1, LABEL_INDEX["TRAM"]] = 1.0
    probs[2, LABEL_INDEX["CYCLIST"]] = 1.0
    probs[3, LABEL_INDEX["UNKNOWN"]] = 1.0  # fails the filter
    probs[4, [LABEL_INDEX["UNKNOWN"], LABEL_INDEX["CAR"], LABEL_INDEX["PEDESTRIAN"]]] = [0.45, 0.3, 0.25]
    probs[5, LABEL_INDEX["ANIMAL"]] = 0.5  # not strictly above the threshold
    got = tracker_class(probs).tolist()
    assert got == [CLASS_INDEX["car"], CLASS_INDEX["bus"], CLASS_INDEX["bicycle"], NOT_TRACKED, NOT_TRACKED,
                   NOT_TRACKED]  # fmt: skip
