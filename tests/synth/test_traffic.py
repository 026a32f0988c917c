"""Vehicles: IDM following without overlaps, red lights respected, plausible speeds, lane changes; parking."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.synth.roads import RED, RoadParams, build_network, light_colors
from lyftprep.synth.traffic import CYCLIST, TrafficSim, park_cars, parking_lots, spawn_vehicles


@pytest.fixture(scope="module")
def run(net):
    """600 steps (60 s) of dense traffic on the seed-0 network, with per-step records."""
    rng = np.random.default_rng(1)
    veh = spawn_vehicles(net, rng, int(net.lane_length_m.sum() / 1000 * 24))
    sim = TrafficSim(net, veh)
    rec = {"overlap": 0, "pairs": 0, "red_runs": 0, "lane_changes": 0, "acc": [], "v": [], "lat": []}
    for k in range(600):
        t = 500.0 + k * 0.1
        lane0, next0 = veh.lane.copy(), veh.next1.copy()
        v0 = veh.v_mps.copy()
        sim.step(t, 0.1, rng)
        rec["acc"].append((veh.v_mps - v0) / 0.1)
        rec["v"].append(veh.v_mps.copy())
        rec["lat"].append(np.abs(sim.lateral_m()))
        rec["lane_changes"] += int((veh.lc_t_s == 0).sum())
        crossed = (veh.lane == next0) & (veh.lane != lane0)
        light = net.lane_light[lane0]
        red_long = (light >= 0) & (light_colors(net, t)[np.maximum(light, 0)] == RED)
        red_long &= light_colors(net, t - 2.0)[np.maximum(light, 0)] == RED  # not a dilemma-zone case
        if k > 200:  # after the random start has settled
            rec["red_runs"] += int((crossed & red_long).sum())
            order = np.lexsort((veh.s_m, veh.lane))
            lo, so, ln = veh.lane[order], veh.s_m[order], veh.extent_m[order, 0]
            same = lo[1:] == lo[:-1]
            gap = so[1:] - so[:-1] - 0.5 * (ln[1:] + ln[:-1])
            rec["overlap"] += int((same & (gap < -0.5)).sum())
            rec["pairs"] += int(same.sum())
    rec["veh"], rec["sim"] = veh, sim
    return rec


def test_followers_do_not_run_into_their_leaders(run):
    assert run["pairs"] > 10000
    assert run["overlap"] / run["pairs"] < 2e-4


def test_red_lights_are_respected(run):
    assert run["red_runs"] == 0


def test_speeds_and_accelerations_are_plausible(run, net):
    v, acc = np.concatenate(run["v"]), np.concatenate(run["acc"])
    veh = run["veh"]
    assert v.min() >= 0.0
    assert v.max() < 25.0
    assert acc.max() <= 3.0 + 1e-9 and acc.min() >= -8.0 - 1e-9
    assert np.median(np.abs(acc)) < 1.0  # mostly cruising or gently changing speed
    moving = v[v > 0.5]
    assert np.percentile(moving, 90) > 10.0  # traffic does flow
    assert veh.kind.max() < CYCLIST  # motor vehicles only in this simulation


def test_lane_changes_happen_and_stay_within_a_lane_width(run, net):
    assert run["lane_changes"] > 50
    assert np.concatenate(run["lat"]).max() <= net.lane_width_m.max() + 1e-6


def test_a_lone_car_reaches_its_desired_speed():
    net = build_network(np.random.default_rng(2), RoadParams(nx=2, ny=2, block_m=(400.0, 400.0)))
    rng = np.random.default_rng(0)
    veh = spawn_vehicles(net, rng, 1)
    sim = TrafficSim(net, veh)
    best = 0.0
    for k in range(400):
        sim.step(k * 0.1, 0.1, rng)
        if not net.lane_junction[veh.lane[0]]:
            best = max(best, veh.v_mps[0] / sim.desired_speed(veh.lane)[0])
    assert best > 0.9


def test_cyclists_ride_at_the_right_edge_of_curb_lanes(net, rng):
    bikes = spawn_vehicles(net, rng, 30, cyclists=True)
    assert (bikes.kind == CYCLIST).all()
    assert (net.lane_right[bikes.lane] < 0).all()
    sim = TrafficSim(net, bikes)
    lat = sim.lateral_m()
    assert np.allclose(lat, 0.15 - 0.5 * net.lane_width_m[bikes.lane])
    assert bikes.v_own_mps.max() <= 7.0


def _distance_to_lanes(net, xy):
    from scipy.spatial import cKDTree

    return cKDTree(net.lane_pts).query(xy)[0]


def test_parked_cars_are_off_the_lanes(net, rng):
    xy = park_cars(net, rng, 60.0)[0]
    assert len(xy) > 50
    assert (_distance_to_lanes(net, xy) > 0.5 * net.lane_width_m.min() + 0.5).all()
    lots = parking_lots(net, rng, 1.0)[0]
    assert len(lots) > 20
    assert (_distance_to_lanes(net, lots) > 5.0).all()
