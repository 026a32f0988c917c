"""Trajectory blocks (issue 24): a window of blocks answers pool and future-row queries exactly as the build's
whole-scene gathers do (TrackLookup, transform_points, gather_relative, gather_headings), bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.features.geometry import invert_rigid, pose_matrices, transform_points
from lyftprep.features.trajectories import TrackLookup, gather_headings, gather_relative
from lyftprep.features.trajectory_table import (
    BLOCK_FRAMES,
    BlockHeader,
    TrajectoryWindow,
    agent_tracks,
    centroid_bytes,
    decode_agents,
    decode_pool,
    encode_block,
    sample_blocks,
    scene_blocks,
    track_ranks,
)
from tests.factories import make_scene

P, F = 4, 20


def _decoded(scene, blocks, agent=None):
    """Headers, pool parts and agent parts of ``blocks`` as the reader decodes them (every track an agent track
    unless ``agent`` says which)."""
    ranks, n_tracks = track_ranks(scene)
    agent = np.ones(n_tracks, dtype=bool) if agent is None else agent
    heads, pools, agents = [], [], []
    for j in blocks:
        a = encode_block(scene, j, ranks, n_tracks, agent)
        heads.append(BlockHeader.of(a["traj_frames"]))
        pools.append(decode_pool(heads[-1], a["traj_xy"]))
        agents.append(decode_agents(heads[-1], a["traj_agent_xy"], a["traj_agents"]))
    return heads, pools, agents


def _window(scene, t, agent=None, present_only=False):
    """Sample ``t``'s window, every part of every block decoded (``present_only``: as the reader reads it, the
    pool part up to the block holding ``t``, the agent part from it on)."""
    blocks = scene_blocks(scene.n_frames, np.array([t]), P, F)
    first, n = sample_blocks(t, scene.n_frames, P, F, blocks)
    heads, pools, agents = _decoded(scene, blocks[first : first + n], agent)
    if present_only:
        k = t // BLOCK_FRAMES - heads[0].first_frame // BLOCK_FRAMES
        pools, agents = pools[: k + 1], agents[k:]
    return TrajectoryWindow(heads, pools, agents)


def _scene_rows(w, got):
    return np.where(got >= 0, w.agent_row[np.maximum(got, 0)], -1)


def _with_duplicates(scene, seed):
    """The scene with some rows' track ids replaced by another row's of the same frame (a track twice in a
    frame: the lookup must pick the first row in storage order, as TrackLookup does)."""
    rng = np.random.default_rng(seed)
    tid = scene.track_id.copy()
    for f in rng.choice(scene.n_frames, size=scene.n_frames // 3, replace=False):
        lo, hi = int(scene.agent_offsets[f]), int(scene.agent_offsets[f + 1])
        if hi - lo >= 2:
            tid[hi - 1] = tid[lo]
    return dataclasses.replace(scene, track_id=tid, _cache={})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_future_rows_equal_the_whole_scene_lookup(seed):
    scene = _with_duplicates(make_scene(n_frames=70, n_tracks=9, seed=seed, drop_prob=0.3), seed)
    lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    for t in range(scene.n_frames):
        rows = np.arange(int(scene.agent_offsets[t]), int(scene.agent_offsets[t + 1]))
        expect = lookup.rows(scene.track_id[rows][:, None], t + 1 + np.arange(F)[None, :])
        for present_only in (False, True):
            w = _window(scene, t, present_only=present_only)
            got = _scene_rows(w, w.future_rows(w.window_row(rows), t, F))
            np.testing.assert_array_equal(got, expect, err_msg=f"frame {t}")


def test_queries_with_their_own_present_frames():
    """Any list of (row, present frame) inside the window: each query looks ahead from its own frame."""
    scene = make_scene(n_frames=70, n_tracks=7, seed=3, drop_prob=0.2)
    lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    t = 30
    w = _window(scene, t)
    frames = np.array([t - 2, t - 1, t, t - 3])
    rows = np.array([int(scene.agent_offsets[f]) for f in frames])
    got = w.future_rows(w.window_row(rows), frames, 5)
    expect = lookup.rows(scene.track_id[rows][:, None], frames[:, None] + 1 + np.arange(5)[None, :])
    np.testing.assert_array_equal(_scene_rows(w, got), expect)


def test_pool_and_targets_are_the_builds_bits():
    scene = make_scene(n_frames=80, n_tracks=11, seed=4, drop_prob=0.25)
    lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    wfb_all = pose_matrices(scene.ego_translation_m[:, :2], scene.ego_yaw_rad)
    bfw_all = invert_rigid(wfb_all)
    for t in (0, 3, 17, 40, 79):
        bfw = bfw_all[t]
        w = _window(scene, t, present_only=True)
        # the pool: every row of frames t, t-1, … t-P+1, step-major
        rows = np.concatenate([np.arange(scene.agent_offsets[f], scene.agent_offsets[f + 1]) for f in
                               range(t, t - P, -1) if f >= 0]).astype(np.int64)  # fmt: skip
        got, offsets = w.pool_xy(t, P, invert_rigid(pose_matrices(scene.ego_translation_m[t : t + 1, :2],
                                                                  scene.ego_yaw_rad[t : t + 1]))[0])  # fmt: skip
        assert offsets[-1] == rows.size
        expect = transform_points(scene.centroid_m[rows], bfw).astype(np.float32)
        assert got.tobytes() == expect.tobytes()
        agents = np.arange(int(scene.agent_offsets[t]), int(scene.agent_offsets[t + 1]))
        future = lookup.rows(scene.track_id[agents][:, None], t + 1 + np.arange(F)[None, :])
        rel, avail = gather_relative(future, scene.centroid_m, scene.centroid_m[agents], bfw[:2, :2])
        yaw = gather_headings(future, scene.yaw_rad, float(scene.ego_yaw_rad[t]))
        g_rel, g_avail, g_yaw = w.targets(w.window_row(agents), t, F, bfw, float(scene.ego_yaw_rad[t]))
        assert g_rel.tobytes() == rel.tobytes() and g_yaw.tobytes() == yaw.tobytes()
        np.testing.assert_array_equal(g_avail, avail)


def test_blocks_cover_every_window_and_refuse_gaps():
    scene = make_scene(n_frames=100, n_tracks=3, seed=5)
    frames = np.array([12, 80])  # a chopped source's few frames: blocks between the windows are not stored
    blocks = scene_blocks(scene.n_frames, frames, P, F)
    assert blocks == sorted({f // BLOCK_FRAMES for t in frames for f in range(max(0, t - P + 1), min(99, t + F) + 1)})
    with pytest.raises(ValueError, match="not consecutive"):
        TrajectoryWindow(*_decoded(scene, [blocks[0], blocks[-1]]))
    with pytest.raises(ValueError, match="outside the trajectory window"):
        _window(scene, 12).frame_rows(99)


def test_pool_xy_is_the_gather_of_pool_rows():
    scene = make_scene(n_frames=60, n_tracks=8, seed=6, drop_prob=0.4)
    bfw = invert_rigid(pose_matrices(scene.ego_translation_m[:, :2], scene.ego_yaw_rad))
    for t in (0, 2, 3, 30, 59):
        w = _window(scene, t)
        rows, offsets = w.pool_rows(t, P)
        got, got_offsets = w.pool_xy(t, P, bfw[t])
        np.testing.assert_array_equal(got_offsets, offsets)
        assert got.tobytes() == transform_points(w.xy[rows], bfw[t]).astype(np.float32).tobytes()


def test_only_agent_tracks_are_kept_for_targets_and_the_pool_keeps_every_row():
    """The agent part holds the agent tracks' rows only (the targets' rows, bit for bit); a row of another track
    is refused by name, and the pool still holds every row; the reader's window (pool up to the present block,
    agents from it on) refuses a pool frame it did not read."""
    scene = make_scene(n_frames=80, n_tracks=12, seed=7, drop_prob=0.2)
    ranks, n_tracks = track_ranks(scene)
    lookup = TrackLookup(scene.track_id, scene.agent_frame, scene.n_frames)
    t = 37
    rows_t = np.arange(int(scene.agent_offsets[t]), int(scene.agent_offsets[t + 1]))
    agent = agent_tracks(ranks, n_tracks, [rows_t[::2]])
    assert 0 < agent.sum() < n_tracks
    w = _window(scene, t, agent, present_only=True)
    assert set(ranks[w.agent_row].tolist()) == set(np.flatnonzero(agent).tolist())
    agents = rows_t[agent[ranks[rows_t]]]
    bfw = invert_rigid(pose_matrices(scene.ego_translation_m[t : t + 1, :2], scene.ego_yaw_rad[t : t + 1]))[0]
    future = lookup.rows(scene.track_id[agents][:, None], t + 1 + np.arange(F)[None, :])
    rel, avail = gather_relative(future, scene.centroid_m, scene.centroid_m[agents], bfw[:2, :2])
    g_rel, g_avail, _ = w.targets(w.window_row(agents), t, F, bfw, float(scene.ego_yaw_rad[t]))
    assert g_rel.tobytes() == rel.tobytes()
    np.testing.assert_array_equal(g_avail, avail)
    other = rows_t[~agent[ranks[rows_t]]]
    with pytest.raises(ValueError, match=f"agent row {other[0]} .* not an agent track's row"):
        w.window_row(other[:1])
    assert w.pool_xy(t, P, bfw)[1][-1] == sum(int(np.diff(scene.agent_offsets[f : f + 2])[0]) for f in
                                              range(t - P + 1, t + 1))  # fmt: skip
    with pytest.raises(ValueError, match="its pool blocks"):
        w.pool_xy(w.first_frame + w.pool_frames, P, bfw)


def test_centroids_stored_as_float32_only_where_every_one_is_exactly_one():
    """``XYB`` 4 (float32 centroids) only when casting back gives every float64 value; a scene with one other
    value keeps float64; the window of float32-stored blocks equals the float64 one bit for bit."""
    scene = make_scene(n_frames=40, n_tracks=6, seed=8)
    exact = dataclasses.replace(scene, centroid_m=scene.centroid_m.astype(np.float32).astype(np.float64), _cache={})
    assert centroid_bytes([scene]) == 8 and centroid_bytes([exact]) == 4 and centroid_bytes([exact, scene]) == 8
    t = 20
    blocks = scene_blocks(exact.n_frames, np.array([t]), P, F)
    first, n = sample_blocks(t, exact.n_frames, P, F, blocks)
    heads, pools, agents = _decoded(exact, blocks[first : first + n])
    ranks, n_tracks = track_ranks(exact)
    stored = [encode_block(exact, j, ranks, n_tracks, np.ones(n_tracks, bool)) for j in blocks[first : first + n]]
    pools32 = [decode_pool(h, a["traj_xy"].astype(np.float32)) for h, a in zip(heads, stored)]
    agents32 = [
        decode_agents(h, a["traj_agent_xy"].astype(np.float32), a["traj_agents"]) for h, a in zip(heads, stored)
    ]
    w64, w32 = TrajectoryWindow(heads, pools, agents), TrajectoryWindow(heads, pools32, agents32)
    bfw = invert_rigid(pose_matrices(exact.ego_translation_m[t : t + 1, :2], exact.ego_yaw_rad[t : t + 1]))[0]
    assert w32.pool_xy(t, P, bfw)[0].tobytes() == w64.pool_xy(t, P, bfw)[0].tobytes()
    rows = w64.window_row(np.arange(int(exact.agent_offsets[t]), int(exact.agent_offsets[t + 1])))
    for a, b in zip(w32.targets(rows, t, F, bfw, 0.3), w64.targets(rows, t, F, bfw, 0.3)):
        assert a.tobytes() == b.tobytes()
