"""The road network: a connected lane graph with continuous geometry, consistent signals, sidewalks."""

from __future__ import annotations

import numpy as np

from lyftprep.synth.roads import GREEN, RED, YELLOW, build_network, light_colors, unique_ids, walk_allowed


def _lane_ends(net, lane):
    a, b = net.lane_pt0[lane], net.lane_pt0[lane + 1] - 1
    return net.lane_pts[a], net.lane_pts[b]


def test_every_lane_continues_and_successors_start_where_it_ends(net):
    for li in range(net.n_lanes):
        succ = net.lane_succ[li][net.lane_succ[li] >= 0]
        assert succ.size >= 1
        _, end = _lane_ends(net, li)
        for nxt in succ:
            start, _ = _lane_ends(net, nxt)
            assert np.linalg.norm(start - end) < 1e-6
    # choice weights are cumulative and end at 1
    valid = net.lane_succ >= 0
    last = valid.sum(axis=1) - 1
    assert np.allclose(net.lane_succ_cum[np.arange(net.n_lanes), last], 1.0)


def test_lane_graph_is_strongly_connected(net):
    """With lane changes, a vehicle can get from any lane to any other (closed network, no traps)."""
    n = net.n_lanes
    succ = [set(net.lane_succ[i][net.lane_succ[i] >= 0].tolist()) for i in range(n)]
    for i in range(n):
        succ[i] |= {int(j) for j in (net.lane_left[i], net.lane_right[i]) if j >= 0}
    pred = [set() for _ in range(n)]
    for i, ss in enumerate(succ):
        for j in ss:
            pred[j].add(i)
    for graph in (succ, pred):
        seen, todo = {0}, [0]
        while todo:
            for j in graph[todo.pop()]:
                if j not in seen:
                    seen.add(j)
                    todo.append(j)
        assert len(seen) == n


def test_lane_pose_is_continuous_and_exact_at_the_ends(net):
    lane = np.arange(net.n_lanes)
    xy0, _ = net.lane_pose(lane, np.zeros(net.n_lanes))
    xy1, _ = net.lane_pose(lane, net.lane_length_m)
    starts = net.lane_pts[net.lane_pt0[:-1]]
    ends = net.lane_pts[net.lane_pt0[1:] - 1]
    assert np.allclose(xy0, starts) and np.allclose(xy1, ends)
    # 0.1 m steps move 0.1 m along the centreline
    s = np.linspace(0.0, net.lane_length_m[0], 200)
    xy, _ = net.lane_pose(np.zeros(200, dtype=int), s)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.allclose(step, s[1] - s[0], rtol=0.02)


def test_adjacent_lanes_are_parallel_one_lane_width_apart(net):
    left = np.flatnonzero(net.lane_left >= 0)
    assert left.size > 0
    for li in left:
        lj = net.lane_left[li]
        assert net.lane_right[lj] == li
        assert abs(net.lane_length_m[li] - net.lane_length_m[lj]) < 1e-9
        xi, _ = _lane_ends(net, li)
        xj, _ = _lane_ends(net, lj)
        assert abs(np.linalg.norm(xi - xj) - net.lane_width_m[li]) < 1e-6


def test_turn_lanes_are_slower_than_straight_roads(net):
    turns = net.lane_junction & (net.lane_turn != 0)
    assert turns.any()
    assert net.lane_speed_mps[turns].max() < net.lane_speed_mps[~net.lane_junction].min()


def test_crossing_directions_are_never_green_together(net):
    t = np.arange(0.0, 600.0, 0.5)
    col = light_colors(net, t)  # (T_times, lights)
    assert set(np.unique(col).tolist()) == {RED, YELLOW, GREEN}
    for node in np.unique(net.light_node):
        mine = net.light_node == node
        g0 = (col[:, mine & (net.light_group == 0)] != RED).any(axis=1)
        g1 = (col[:, mine & (net.light_group == 1)] != RED).any(axis=1)
        assert not (g0 & g1).any(), f"node {node}: both directions not red at once"
        assert g0.any() and g1.any()  # each direction gets its turn


def test_pedestrians_walk_only_when_their_parallel_traffic_is_green(net):
    for t in np.arange(0.0, 300.0, 1.0):
        ok = walk_allowed(net, t)
        col = light_colors(net, t)
        for c in np.flatnonzero(ok & (net.node_cycle[net.crosswalk_node, 3] > 0)):
            node, group = net.crosswalk_node[c], net.crosswalk_group[c]
            crossing = (net.light_node == node) & (net.light_group != group)
            assert (col[crossing] == RED).all()


def test_stations_lie_on_their_sidewalk_loops(net):
    from lyftprep.synth.walkers import loop_pose

    xy, _ = loop_pose(net, net.station_loop, net.station_arc_m)
    ends = net.crosswalk_ends.reshape(-1, 2)
    st = net.crosswalk_station.reshape(-1)
    assert np.allclose(xy[st], ends, atol=1e-6)


def test_ids_are_unique_and_lyft_like(rng):
    ids = unique_ids(rng, 5000)
    assert len(set(ids)) == 5000 and all(len(i) == 4 for i in ids)


def test_network_is_deterministic():
    a = build_network(np.random.default_rng(7))
    b = build_network(np.random.default_rng(7))
    assert a.lane_ids == b.lane_ids and np.array_equal(a.lane_pts, b.lane_pts)
    assert np.array_equal(a.node_cycle, b.node_cycle)
