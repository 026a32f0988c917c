"""Geometry properties of the features (hypothesis): frame invariance, displacement vectors, scene ends."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lyftprep.features.compose import compose_box_vectors, compose_displacement, compose_history
from lyftprep.features.config import FeatureParams
from lyftprep.features.geometry import transform_points
from lyftprep.features.samples import AV_LINK, identity_samples, static_samples
from tests.factories import make_scene

SMALL = FeatureParams(raster_size_px=(256, 256), output_grid=64, future_steps=12, history_steps=6)


def _moved(scene, theta: float, shift: np.ndarray):
    """The same scene in another world frame: every position rotated by theta and shifted, yaws + theta."""
    c, s = np.cos(theta), np.sin(theta)
    r2 = np.array([[c, -s], [s, c]])
    r3 = np.eye(3)
    r3[:2, :2] = r2
    trans = scene.ego_translation_m.copy()
    trans[:, :2] = trans[:, :2] @ r2.T + shift
    return dataclasses.replace(
        scene,
        centroid_m=scene.centroid_m @ r2.T + shift,
        yaw_rad=(scene.yaw_rad.astype(np.float64) + theta).astype(np.float32),
        ego_translation_m=trans,
        ego_rotation=np.einsum("ij,fjk->fik", r3, scene.ego_rotation),
        _cache={},
    )


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    theta=st.floats(-np.pi, np.pi),
    dx=st.floats(-5000, 5000),
    dy=st.floats(-5000, 5000),
    seed=st.integers(0, 50),
)
def test_rigid_motion_of_the_world_leaves_bev_features_unchanged(theta, dx, dy, seed):
    scene = make_scene(n_frames=20, n_tracks=8, seed=seed, drop_prob=0.1, spread_m=25.0)
    moved = _moved(scene, theta, np.array([dx, dy]))
    frames = np.array([3, 10, 17])
    for a, b in zip(static_samples(scene, SMALL, frames), static_samples(moved, SMALL, frames)):
        np.testing.assert_array_equal(a.agent_row, b.agent_row)
        np.testing.assert_allclose(a.xy, b.xy, atol=2e-4)
        np.testing.assert_allclose(np.angle(np.exp(1j * (a.yaw - b.yaw))), 0, atol=2e-5)
        np.testing.assert_allclose(a.targets, b.targets, atol=2e-4)
        np.testing.assert_array_equal(a.targets_avail, b.targets_avail)
        np.testing.assert_allclose(np.angle(np.exp(1j * (a.targets_yaw - b.targets_yaw))), 0, atol=2e-5)
        np.testing.assert_allclose(a.pool_xy, b.pool_xy, atol=2e-4)
        # rasters: identical but for pixels whose centre sits within float error of a box edge
        assert (a.labels != b.labels).mean() < 2e-4
    for (_, ia), (_, ib) in zip(
        identity_samples(scene, scene.track_id, SMALL, frames), identity_samples(moved, moved.track_id, SMALL, frames)
    ):
        np.testing.assert_array_equal(ia.history_index, ib.history_index)
        np.testing.assert_array_equal(ia.box_link, ib.box_link)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 200))
def test_displacement_vector_lands_on_the_present_centre(seed):
    """At the pixel holding a box's centre at t−k, pixel position + vector ≈ the same identity's centre at t."""
    scene = make_scene(n_frames=16, n_tracks=10, seed=seed, drop_prob=0.05, spread_m=20.0)
    params = SMALL
    rfb = params.raster_from_bev()
    bev_from_raster = np.linalg.inv(rfb)
    half_px = params.pixel_size_m / 2 + 1e-4
    checked = 0
    for s, (_, ident) in zip(static_samples(scene, params), identity_samples(scene, scene.track_id, params)):
        vectors = compose_box_vectors(
            params.history_steps, s.n_slots, s.pool_xy, s.ego_xy, s.box_step, s.box_slot, s.box_pool, ident.box_link
        )
        dense = compose_displacement(s.labels, vectors)
        for b in range(s.box_step.size):
            k, slot = int(s.box_step[b]), int(s.box_slot[b])
            if k == 0 or ident.box_link[b] == -1:
                continue
            past = s.ego_xy[k] if s.box_pool[b] == AV_LINK else s.pool_xy[s.box_pool[b]]
            present = s.ego_xy[0] if s.box_pool[b] == AV_LINK else s.pool_xy[ident.box_link[b]]
            col, row = np.floor(transform_points(past[None].astype(np.float64), rfb)[0] + 0.5).astype(int)
            w, h = params.raster_size_px
            if not (0 <= col < w and 0 <= row < h) or s.labels[k, row, col] != slot:
                continue  # centre outside the raster, or covered by a smaller box drawn over it
            pixel_bev = transform_points(np.array([[col, row]], dtype=np.float64), bev_from_raster)[0]
            vec = dense[2 * (k - 1) : 2 * k, row, col]
            landed = pixel_bev + vec
            assert np.all(np.abs(landed - present) <= half_px), (k, slot, landed, present)
            checked += 1
    assert checked > 20


def test_targets_and_history_never_cross_scene_ends():
    """Two scenes with the same track ids: nothing of one scene shows up in the other's samples."""
    a = make_scene(n_frames=30, n_tracks=5, seed=1, scene_index=0)
    b = make_scene(n_frames=30, n_tracks=5, seed=2, scene_index=1)  # same ids 1..5, other positions
    for scene in (a, b):
        for s in static_samples(scene, SMALL):
            t = s.frame_index
            expect = (t + 1 + np.arange(SMALL.future_steps)) < scene.n_frames
            assert (s.targets_avail <= expect[None, :]).all()
            np.testing.assert_array_equal(s.targets_avail.any(axis=0), expect & s.targets_avail.any(axis=0))
            # every target row is in this scene: positions equal the scene's own rows
            assert not s.targets[:, ~expect].any()
        for t, ident in identity_samples(scene, scene.track_id, SMALL):
            ks = np.arange(SMALL.history_steps)
            avail = ident.history_index >= 0
            assert not avail[:, t - ks < 0].any()
    # with every track present in every frame, availability is exactly "frame inside the scene"
    s_last = list(static_samples(a, SMALL))[-1]
    assert s_last.frame_index == a.n_frames - 2
    assert s_last.targets_avail[:, 0].all() and not s_last.targets_avail[:, 1:].any()


def test_history_composition_is_relative_to_the_present():
    scene = make_scene(n_frames=12, n_tracks=4, seed=3)
    for s, (_, ident) in zip(static_samples(scene, SMALL), identity_samples(scene, scene.track_id, SMALL)):
        hist, avail = compose_history(s.xy, s.pool_xy, ident.history_index)
        assert avail[:, 0].all()
        np.testing.assert_allclose(hist[:, 0], 0.0, atol=1e-5)


@pytest.mark.realdata
def test_vectorised_identity_pass_equals_the_per_sample_reference(real_scene):
    """Under the dataset's ids and under switched ids, every sample's indices equal the one-sample-at-a-time pass."""
    from lyftprep.features.samples import identity_block, sample_structures
    from lyftprep.tracking.settings import NoiseSetting, assign_identities
    from tests.features.reference_identity import reference_identity

    structures = sample_structures(real_scene, SMALL)
    switched = assign_identities(real_scene, NoiseSetting.parse("idswitch-p0.2-N", seed=3)).track_id
    for ids in (real_scene.track_id, switched):
        block = identity_block(real_scene, ids, SMALL, structures)
        for i, ref in enumerate(reference_identity(real_scene, ids, SMALL.history_steps, structures)):
            np.testing.assert_array_equal(block.sample(i).history_index, ref.history_index)
            np.testing.assert_array_equal(block.sample(i).box_link, ref.box_link)


def _boxes_step_by_step(scene, t: int, params: FeatureParams) -> tuple[np.ndarray, np.ndarray]:
    """The (step, row) of every box, one history step at a time: the AV's box first (each step with
    ``render_ego_history``, else the present only), then the frame's rows that pass the label filter."""
    steps, rows = [], []
    passes = scene.label_pass(params.filter_threshold)
    for k in range(params.history_steps):
        if t - k < 0:
            break
        r = np.arange(*scene.frame_rows(t - k).indices(scene.n_agents))
        r = r[passes[r]]
        if params.render_ego_history or k == 0:
            steps.append([k])
            rows.append([-1])
        steps.append(np.full(r.size, k))
        rows.append(r)
    return np.concatenate(steps).astype(np.int64), np.concatenate(rows).astype(np.int64)


@pytest.mark.parametrize("ego_history", [True, False])
def test_vectorised_sample_boxes_equal_the_step_by_step_rule(real_scene, ego_history):
    """Every frame of the real scene (the first ones with fewer than P past frames) and a synthetic scene with
    empty frames: the same boxes in the same order."""
    from lyftprep.features.rasters import sample_boxes

    params = dataclasses.replace(FeatureParams(), render_ego_history=ego_history)
    scenes = [real_scene, make_scene(n_frames=30, n_tracks=4, seed=5, drop_prob=0.6)]
    for scene in scenes:
        for t in range(scene.n_frames):
            got = sample_boxes(scene, t, params)
            step, row = _boxes_step_by_step(scene, t, params)
            np.testing.assert_array_equal(got.step, step)
            np.testing.assert_array_equal(got.row, row)
            assert got.n_slots == len(np.unique(scene.track_id[row[row >= 0]])) + 1
