"""Golden checks against l5kit 1.5.0 on the real scene (arrays derived once, see tests/golden/README.md)."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.features.compose import compose_history
from lyftprep.features.selection import in_l5kit_population, l5kit_agents_mask
from tests.conftest import GOLDEN


@pytest.fixture(scope="module")
def golden_agents():
    return np.load(GOLDEN / "l5kit_agent_samples.npz")


def _to_world(rel, xy, wfb):
    return (rel + xy).astype(np.float64) @ wfb[:2, :2].T + wfb[:2, 2]


def test_agents_mask_equals_l5kit(real_scene):
    ref = np.load(GOLDEN / "l5kit_agents_mask.npz")["agents_mask"]
    mask = l5kit_agents_mask(real_scene, 0.5)
    np.testing.assert_array_equal(mask, ref)
    assert int(in_l5kit_population(mask).sum()) == 1127


def test_every_agentdataset_row_matches_l5kit(real_samples, golden_agents):
    g = golden_agents
    n = g["agent_row"].shape[0]
    assert n == 1127
    worst_h = worst_t = 0.0
    for j in range(n):
        s, ident = real_samples[int(g["frame_index"][j])]
        hits = np.flatnonzero(s.agent_row == int(g["agent_row"][j]))
        assert hits.size == 1, f"l5kit's row {g['agent_row'][j]} is not an agent of sample {g['frame_index'][j]}"
        a = int(hits[0])
        assert s.track_id[a] == g["track_id"][j]
        assert s.l5kit_mask[a, 0] >= 10 and s.l5kit_mask[a, 1] >= 1
        hist, avail = compose_history(s.xy, s.pool_xy, ident.history_index)
        h_ok = g["history_availabilities"][j] > 0
        t_ok = g["target_availabilities"][j] > 0
        np.testing.assert_array_equal(avail[a], h_ok)
        np.testing.assert_array_equal(s.targets_avail[a], t_ok)
        hw = _to_world(hist[a], s.xy[a], s.world_from_bev)
        tw = _to_world(s.targets[a], s.xy[a], s.world_from_bev)
        worst_h = max(worst_h, float(np.abs(hw[h_ok] - g["history_world"][j][h_ok]).max()))
        if t_ok.any():
            worst_t = max(worst_t, float(np.abs(tw[t_ok] - g["target_world"][j][t_ok]).max()))
        # unavailable steps are exactly zero, like l5kit's
        assert not hist[a][~avail[a]].any() and not s.targets[a][~t_ok].any()
    assert worst_h < 1e-3 and worst_t < 1e-3, (worst_h, worst_t)


def test_target_headings_match_l5kit(real_samples, golden_agents):
    """BEV target headings minus the agent's present BEV heading are l5kit's agent-frame target yaws."""
    g = golden_agents
    for j in range(0, g["agent_row"].shape[0], 7):
        s, _ = real_samples[int(g["frame_index"][j])]
        a = int(np.flatnonzero(s.agent_row == int(g["agent_row"][j]))[0])
        ok = g["target_availabilities"][j] > 0
        rel = np.mod(s.targets_yaw[a][ok] - s.yaw[a] + np.pi, 2 * np.pi) - np.pi
        np.testing.assert_allclose(rel, g["target_yaws"][j][ok, 0], atol=1e-5)


def test_occupancy_agrees_with_l5kit_box_rasteriser(real_samples, params):
    """Per step: the union of l5kit's other-agents and AV channels (>= 128) against labels > 0."""
    g = np.load(GOLDEN / "l5kit_ego_occupancy.npz")
    ref = np.unpackbits(g["occupancy_bits"], axis=-1).astype(bool)
    ious = []
    for i, t in enumerate(g["frame_index"]):
        if int(t) not in real_samples:
            continue  # frames 0 and 247 are not samples (no past / no future)
        s, _ = real_samples[int(t)]
        np.testing.assert_allclose(
            params.raster_from_bev() @ np.linalg.inv(s.world_from_bev), g["raster_from_world"][i], rtol=1e-10, atol=1e-9
        )
        for k in range(params.history_steps):
            ours, theirs = s.labels[k] > 0, ref[i, k]
            union = (ours | theirs).sum()
            if union == 0:
                continue
            iou = (ours & theirs).sum() / union
            ious.append(iou)
            assert iou >= 0.9, (int(t), k, iou)
    assert len(ious) >= 18 * 11
