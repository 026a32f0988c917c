"""Synthetic identity-switch noise: exact frames per mode, partners, fallbacks, locks, seeding."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lyftprep.tracking import NoiseSetting, assign_identities
from lyftprep.tracking.idswitch import apply_idswitch, noise_generator
from tests.factories import make_scene
from tests.tracking.conftest import scene_from_rows

F = 12


def two_track_scene(gap_m: float = 3.0, labels=("CAR", "CAR"), frames2=None, scene_index: int = 0):
    """Track 1 at the origin and track 2 ``gap_m`` to its right, both present in every frame (unless
    ``frames2`` names track 2's frames)."""
    frames2 = range(F) if frames2 is None else frames2
    rows = [(f, 1, 0.0, 0.0, labels[0]) for f in range(F)] + [(f, 2, gap_m, 0.0, labels[1]) for f in frames2]
    frame, tid, x, y, lab = zip(*rows)
    return scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], 1), list(lab), n_frames=F,
                           scene_index=scene_index)  # fmt: skip


def switch_frames(scene, seed: int = 0) -> dict[int, int]:
    """t* each track would get (sorted-ID order, the documented draws: u_hit then u_frame)."""
    uniq = np.unique(scene.track_id)
    rng = noise_generator(seed, scene.scene_index)
    rng.random(uniq.shape[0])
    u_frame = rng.random(uniq.shape[0])
    out = {}
    for k, t in enumerate(uniq):
        frames = np.sort(scene.agent_frame[scene.track_id == t])
        out[int(t)] = int(frames[1 + min(int(u_frame[k] * (len(frames) - 1)), len(frames) - 2)])
    return out


def ids_at(scene, ids, track: int) -> np.ndarray:
    """(F,) the output id of dataset track ``track`` per frame (-1 where absent)."""
    out = np.full(scene.n_frames, -1)
    m = scene.track_id == track
    out[scene.agent_frame[m]] = ids[m]
    return out


def assert_unique_per_frame(scene, ids):
    key = scene.agent_frame * (10**12) + ids
    assert np.unique(key).shape[0] == key.shape[0]


@pytest.mark.parametrize("mode", ["1", "2", "N"])
def test_p0_reproduces_dataset_identities(mode, mixed_scenes, real_scene_or_none):
    scenes = [*mixed_scenes, *([real_scene_or_none] if real_scene_or_none is not None else [])]
    for scene in scenes:
        ids, stats = apply_idswitch(scene, p=0.0, mode=mode, seed=7)
        np.testing.assert_array_equal(ids, scene.track_id)
        assert stats["hit"] == 0 and stats["rows_changed"] == 0


@pytest.mark.parametrize("seed", range(6))
def test_mode1_swaps_exactly_the_switch_frame(seed):
    scene = two_track_scene()
    ids, stats = apply_idswitch(scene, p=1.0, mode="1", seed=seed)
    t = switch_frames(scene, seed)
    exp1, exp2 = np.full(F, 1), np.full(F, 2)
    exp1[t[1]], exp2[t[1]] = 2, 1  # track 1 first (sorted ID order), partner track 2
    if t[2] != t[1]:
        exp1[t[2]], exp2[t[2]] = 2, 1
        assert stats["swapped"] == 2 and stats["skipped_locked"] == 0
    else:
        assert stats["swapped"] == 1 and stats["skipped_locked"] == 1
    np.testing.assert_array_equal(ids_at(scene, ids, 1), exp1)
    np.testing.assert_array_equal(ids_at(scene, ids, 2), exp2)
    assert stats["fresh"] == 0 and stats["hit"] == 2


# Seeds chosen so that every branch below is taken (swap / overlap skipped / no next frame / partner locked).
@pytest.mark.parametrize("seed", [0, 1, 4, 5, 20, 57, 152])
def test_mode2_swaps_two_consecutive_frames_when_both_present_in_both(seed):
    scene = two_track_scene()
    ids, stats = apply_idswitch(scene, p=1.0, mode="2", seed=seed)
    t1, t2 = switch_frames(scene, seed)[1], switch_frames(scene, seed)[2]
    exp1, exp2 = np.full(F, 1), np.full(F, 2)
    next_fresh = 3
    skipped = 0
    if t1 + 1 < F:  # track 1 (first in ID order) swaps with track 2 at {t1, t1+1}
        exp1[[t1, t1 + 1]], exp2[[t1, t1 + 1]] = 2, 1
        if t1 - 1 <= t2 <= t1 + 1:  # track 2's frames {t2, t2+1} overlap the locked ones
            skipped = 1
        elif t2 + 1 < F:
            exp1[[t2, t2 + 1]], exp2[[t2, t2 + 1]] = 2, 1
        else:  # track 2 is not present at t2 + 1
            exp2[t2] = next_fresh
    else:  # t1 is the last frame: track 1 is not present at t1 + 1, so it gets a fresh id there
        exp1[t1] = next_fresh
        next_fresh += 1
        if t2 <= F - 3:
            exp1[[t2, t2 + 1]], exp2[[t2, t2 + 1]] = 2, 1
        elif t2 == F - 2:  # its partner is locked at F - 1
            exp2[[t2, t2 + 1]] = next_fresh
        else:
            exp2[t2] = next_fresh
    np.testing.assert_array_equal(ids_at(scene, ids, 1), exp1)
    np.testing.assert_array_equal(ids_at(scene, ids, 2), exp2)
    assert stats["skipped_locked"] == skipped


@pytest.mark.parametrize("seed", range(6))
def test_modeN_swaps_from_the_switch_frame_to_the_end(seed):
    scene = two_track_scene()
    ids, stats = apply_idswitch(scene, p=1.0, mode="N", seed=seed)
    t = switch_frames(scene, seed)[1]
    exp1, exp2 = np.full(F, 1), np.full(F, 2)
    exp1[t:], exp2[t:] = 2, 1
    np.testing.assert_array_equal(ids_at(scene, ids, 1), exp1)
    np.testing.assert_array_equal(ids_at(scene, ids, 2), exp2)
    # Track 2's own switch always overlaps the locked t*..end.
    assert stats["swapped"] == 1 and stats["skipped_locked"] == 1 and stats["fresh"] == 0


@pytest.mark.parametrize("mode", ["1", "2", "N"])
@pytest.mark.parametrize("scene_kind", ["alone", "far", "other_class"])
def test_no_partner_gives_a_fresh_id_in_the_affected_frames(mode, scene_kind):
    if scene_kind == "alone":
        scene = two_track_scene(frames2=[])
    elif scene_kind == "far":
        scene = two_track_scene(gap_m=5.5)
    else:
        scene = two_track_scene(gap_m=1.0, labels=("CAR", "PEDESTRIAN"))
    ids, stats = apply_idswitch(scene, p=1.0, mode=mode, seed=0)
    t = switch_frames(scene, 0)
    fresh = int(scene.track_id.max()) + 1
    for track in sorted(t):
        got = ids_at(scene, ids, track)
        span = {"1": [t[track]], "2": [t[track], t[track] + 1], "N": list(range(t[track], F))}[mode]
        span = [f for f in span if f < F]
        exp = np.full(F, track)
        exp[span] = fresh
        fresh += 1
        np.testing.assert_array_equal(got, exp)
    assert stats["fresh"] == len(t) and stats["swapped"] == 0


def test_partner_within_radius_is_used_and_radius_is_respected():
    scene = two_track_scene(gap_m=4.9)
    _, stats = apply_idswitch(scene, p=1.0, mode="N", seed=0)
    assert stats["swapped"] == 1
    _, stats = apply_idswitch(scene, p=1.0, mode="N", seed=0, radius_m=4.0)
    assert stats["swapped"] == 0 and stats["fresh"] == 2


def test_partner_is_the_nearest_agent():
    rows = []
    for f in range(F):
        rows += [(f, 1, 0.0, 0.0), (f, 2, 4.0, 0.0), (f, 3, 0.0, -3.0), (f, 4, 1.0, 1.0)]
    frame, tid, x, y = zip(*rows)
    scene = scene_from_rows(np.array(frame), np.array(tid), np.stack([x, y], 1))
    ids, _ = apply_idswitch(scene, p=1.0, mode="1", seed=0)
    t1 = switch_frames(scene, 0)[1]
    assert ids_at(scene, ids, 1)[t1] == 4  # track 4 is 1.41 m away, the nearest
    assert_unique_per_frame(scene, ids)


def test_mode2_needs_the_partner_at_the_next_frame_too():
    scene = two_track_scene(gap_m=2.0, frames2=range(0, F, 2))  # track 2 only in even frames
    ids, stats = apply_idswitch(scene, p=1.0, mode="2", seed=0)
    t = switch_frames(scene, 0)
    # Track 1 never finds a partner present at both t* and t*+1; track 2 is never present at t*+1.
    assert stats["swapped"] == 0
    exp1 = np.full(F, 1)
    exp1[[f for f in (t[1], t[1] + 1) if f < F]] = 3
    np.testing.assert_array_equal(ids_at(scene, ids, 1), exp1)
    got2 = ids_at(scene, ids, 2)
    exp2 = np.where(np.arange(F) % 2 == 0, 2, -1)
    if stats["fresh"] == 2:
        exp2[t[2]] = 4
    np.testing.assert_array_equal(got2, exp2)


def test_single_frame_tracks_are_skipped():
    scene = scene_from_rows(np.array([0, 1]), np.array([1, 2]), np.zeros((2, 2)), n_frames=2)
    ids, stats = apply_idswitch(scene, p=1.0, mode="N", seed=0)
    np.testing.assert_array_equal(ids, scene.track_id)
    assert stats["skipped_single_frame"] == 2


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    p=st.sampled_from([0.05, 0.3, 1.0]),
    mode=st.sampled_from(["1", "2", "N"]),
    drop=st.sampled_from([0.0, 0.3]),
)
def test_ids_unique_per_frame_and_only_affected_rows_change(seed, p, mode, drop):
    scene = make_scene(n_frames=25, n_tracks=25, seed=seed % 1000, drop_prob=drop, spread_m=8.0)
    ids, stats = apply_idswitch(scene, p=p, mode=mode, seed=seed)
    assert_unique_per_frame(scene, ids)
    changed = ids != scene.track_id
    assert stats["rows_changed"] == int(changed.sum())
    # Every changed row got another dataset identity (a partner's, which in mode N may be absent from that
    # frame) or a fresh id above all dataset ids.
    dataset_ids = set(scene.track_id.tolist())
    for v in ids[changed].tolist():
        assert v in dataset_ids or v > scene.track_id.max()
    if mode == "1":
        # one frame per hit: a swapped pair changes 2 rows, a fresh id 1 row
        assert stats["rows_changed"] == 2 * stats["swapped"] + stats["fresh"]
    assert stats["swapped"] + stats["fresh"] + stats["skipped_single_frame"] + stats["skipped_locked"] == stats["hit"]


def test_same_seed_same_output_other_seed_other_output(mixed_scenes):
    scene = mixed_scenes[0]
    a, _ = apply_idswitch(scene, 0.3, "N", seed=11)
    b, _ = apply_idswitch(scene, 0.3, "N", seed=11)
    c, _ = apply_idswitch(scene, 0.3, "N", seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_each_scene_gets_the_same_noise_whatever_else_is_built():
    scenes = [make_scene(n_tracks=20, seed=s, scene_index=s, spread_m=10.0, drop_prob=0.1) for s in range(4)]
    setting = NoiseSetting.parse("idswitch-p0.2-N", seed=3)
    forward = {s.scene_index: assign_identities(s, setting).track_id for s in scenes}
    backward = {s.scene_index: assign_identities(s, setting).track_id for s in reversed(scenes)}
    subset = {s.scene_index: assign_identities(s, setting).track_id for s in scenes[2:3]}
    for i in forward:
        np.testing.assert_array_equal(forward[i], backward[i])
    np.testing.assert_array_equal(forward[2], subset[2])
    # The scene index is part of the seed: identical content at another index gets other noise.
    twin = make_scene(n_tracks=20, seed=2, scene_index=9, spread_m=10.0, drop_prob=0.1)
    assert not np.array_equal(assign_identities(twin, setting).track_id, forward[2])


def test_common_random_numbers_across_p_and_modes(mixed_scenes):
    scene = mixed_scenes[1]
    hits = [apply_idswitch(scene, p, "1", seed=0)[1]["hit"] for p in (0.0, 0.01, 0.05, 0.2, 0.5, 1.0)]
    assert hits == sorted(hits) and hits[-1] == len(np.unique(scene.track_id))
    assert len({apply_idswitch(scene, 0.3, m, seed=0)[1]["hit"] for m in "12N"}) == 1


def test_a_switched_identity_moves_the_history_linkage():
    """With a mode-N swap at t*, the agent of track 1 at t* (by its noisy identity) has track 2's past."""
    scene = two_track_scene(gap_m=3.0)
    ids, _ = apply_idswitch(scene, p=1.0, mode="N", seed=0)
    t = switch_frames(scene, 0)[1]
    noisy = scene.with_track_ids(ids)
    row = int(np.flatnonzero((scene.track_id == 1) & (scene.agent_frame == t))[0])
    prev = np.flatnonzero((noisy.track_id == noisy.track_id[row]) & (noisy.agent_frame == t - 1))
    assert prev.shape[0] == 1
    assert scene.track_id[prev[0]] == 2
    np.testing.assert_allclose(noisy.centroid_m[prev[0]], [3.0, 0.0])
    # With the dataset identities, the same agent's past is its own.
    own = np.flatnonzero((scene.track_id == 1) & (scene.agent_frame == t - 1))
    np.testing.assert_allclose(scene.centroid_m[own[0]], [0.0, 0.0])


def test_a_few_thousand_tracks():
    """Scale without a clock (timings live in benchmarks/bench_tracker.py): every mode keeps one row per identity
    per frame, hits about p of the tracks and is reproducible for a seed."""
    scene = make_scene(n_frames=100, n_tracks=3000, seed=0, spread_m=300.0, drop_prob=0.0)
    for mode in "12N":
        ids, stats = apply_idswitch(scene, 0.2, mode, seed=0)
        assert ids.shape == scene.track_id.shape
        key = scene.agent_frame.astype(np.int64) * (int(ids.max()) + 1) + ids
        assert np.unique(key).shape[0] == key.shape[0], mode  # no identity twice in a frame
        assert 0.15 * 3000 < stats["hit"] < 0.25 * 3000 and stats["rows_changed"] > 0
        np.testing.assert_array_equal(apply_idswitch(scene, 0.2, mode, seed=0)[0], ids)
