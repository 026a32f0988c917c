"""Pedestrians keep to the sidewalks, cross only at crosswalks on 'walk', at walking speeds."""

from __future__ import annotations

import numpy as np

from lyftprep.synth.roads import walk_allowed
from lyftprep.synth.walkers import CROSS, STAND, WAIT, WALK, WalkerSim, loop_pose, spawn_walkers


def _distance_to_loops(net, xy):
    """Distance of points to the nearest sidewalk loop (rectangles)."""
    a, b = net.loop_xy[:, :-1].reshape(-1, 2), net.loop_xy[:, 1:].reshape(-1, 2)
    ab = b - a
    t = np.clip(np.einsum("nsk,sk->ns", xy[:, None, :] - a[None], ab) / np.einsum("sk,sk->s", ab, ab), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(xy[:, None, :] - proj, axis=2).min(axis=1)


def test_walkers_stay_on_sidewalks_and_cross_on_walk(net):
    rng = np.random.default_rng(5)
    w = spawn_walkers(net, rng, 20.0)
    sim = WalkerSim(net, w)
    modes, prev = [], sim.poses()[0]
    speeds = []
    started_on_dont_walk = 0
    for k in range(700):
        t = 100.0 + k * 0.1
        before = w.mode.copy()
        sim.step(t, 0.1, rng)
        xy, _ = sim.poses()
        started = (w.mode == CROSS) & (before == WAIT)
        if started.any():
            started_on_dont_walk += int((~walk_allowed(net, t)[w.cw[started]]).sum())
        off = _distance_to_loops(net, xy)
        on_walk = w.mode != CROSS
        # within the sidewalk (outside a convex corner of the outer ring the offset reaches sqrt(2) x)
        assert off[on_walk].max(initial=0.0) <= np.sqrt(2) * net.params.sidewalk_m / 3 + 1e-6
        speeds.append(np.linalg.norm(xy - prev, axis=1) / 0.1)
        prev = xy
        modes.append(w.mode.copy())
    modes = np.array(modes)
    assert started_on_dont_walk == 0
    assert {WALK, STAND, WAIT, CROSS} <= set(np.unique(modes).tolist())
    sp = np.concatenate(speeds)
    assert sp.max() < 2.5 and np.percentile(sp, 75) > 0.9
    assert 0.3 < np.mean(modes == STAND) < 0.7


def test_loop_pose_is_continuous_round_corners(net):
    loop = np.zeros(2000, dtype=int)
    arc = np.linspace(0.0, net.loop_cum[0, -1], 2000)
    xy, _ = loop_pose(net, loop, arc, 0.8)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.max() < 2.0 * (arc[1] - arc[0]) + 1e-9
