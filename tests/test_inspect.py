"""lyftprep.inspect statistics on hand-made scenes and on the real sample; the inspect and synth commands."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from lyftprep.cli import main
from lyftprep.inspect import (
    consecutive_pairs,
    format_summary,
    nearest_neighbour_m,
    second_difference_mps2,
    speeds_mps,
    summarize,
    track_lengths,
    yaw_changes_rad,
)
from lyftprep.io import write_store
from lyftprep.io.writer import scenes_to_arrays
from tests.factories import make_scene


def test_speeds_are_centroid_differences_over_real_time_steps():
    s = make_scene(n_frames=30, n_tracks=4, seed=3)
    speed, rows = speeds_mps(s)
    assert speed.size == 29 * 4
    assert np.allclose(speed, np.linalg.norm(s.velocity_mps[rows], axis=1), rtol=1e-5)
    # a longer time step halves the speed of the same displacement
    ts = s.timestamp_ns.copy()
    ts[15:] += 100_000_000
    slow, rows2 = speeds_mps(replace(s, timestamp_ns=ts, _cache={}))
    at15 = s.agent_frame[rows2] == 15
    assert np.allclose(slow[at15], 0.5 * speed[at15], rtol=1e-5)


def test_second_differences_and_yaw_changes_vanish_for_straight_constant_motion():
    s = make_scene(n_frames=20, n_tracks=3)
    acc, _ = second_difference_mps2(s)
    assert acc.size == 18 * 3 and acc.max() < 1e-6
    dyaw, _ = yaw_changes_rad(s)
    assert dyaw.max() == 0.0


def test_gaps_break_pairs():
    s = make_scene(n_frames=40, n_tracks=5, drop_prob=0.3, seed=1)
    prev, cur = consecutive_pairs(s)
    assert 0 < cur.size < 39 * 5
    assert np.array_equal(s.track_id[prev], s.track_id[cur])
    assert np.array_equal(s.agent_frame[cur] - s.agent_frame[prev], np.ones(cur.size, dtype=np.int64))
    assert track_lengths(s).sum() == s.n_agents


def test_nearest_neighbour_within_frames_only():
    s = make_scene(n_frames=2, n_tracks=3)
    xy = np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0], [100.0, 0.0], [200.0, 0.0], [500.0, 0.0]])
    s = replace(s, centroid_m=xy, _cache={})
    nn = nearest_neighbour_m(s, np.ones(6, dtype=bool))
    assert np.allclose(nn[:3], [3.0, 3.0, 7.0])
    assert np.allclose(nn[3:], [100.0, 100.0, 300.0])
    mask = np.array([True, False, True, True, False, False])
    nn = nearest_neighbour_m(s, mask)
    assert nn[0] == 10.0 and np.isnan(nn[1]) and nn[3] == np.inf


def test_summary_counts_and_is_json_ready():
    scenes = [make_scene(seed=1, label="CAR"), make_scene(seed=2, scene_index=1, label="PEDESTRIAN")]
    d = summarize(scenes)
    assert d["scenes"] == 2 and d["frames"] == 80 and d["agents"] == 480
    assert d["labels_argmax"] == {"CAR": 240, "PEDESTRIAN": 240} == d["labels_passing"]
    assert d["rows_passing"] == 480 and d["tracks"] == 12
    assert d["track_length_frames"]["p50"] == 40
    assert 0.0 <= d["nn_dist_m"]["frac_lt_4m"] <= 1.0
    json.dumps(d)
    text = format_summary(d)
    assert "scenes 2  frames 80  agents 480" in text and "nearest neighbour" in text


def test_real_sample_summary(real_scene):
    d = summarize([real_scene])
    assert (d["scenes"], d["frames"], d["agents"], d["tl_faces"]) == (1, 248, 20802, 3216)
    assert d["rows_passing"] == 6136
    assert d["labels_argmax"] == {"UNKNOWN": 14666, "CAR": 5749, "CYCLIST": 78, "PEDESTRIAN": 309}
    assert d["tracks"] == 1653
    assert 0.05 < d["nn_dist_m"]["frac_lt_4m"] < 0.2


def test_inspect_command_on_the_real_sample(real_zarr, capsys):
    assert main(["inspect", str(real_zarr), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["agents"] == 20802 and d["store_scenes"] == 1
    assert main(["inspect", str(real_zarr)]) == 0
    assert "valid l5kit store" in capsys.readouterr().out


def test_inspect_command_rejects_bad_stores(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "missing.zarr")]) == 2
    assert "missing.zarr" in capsys.readouterr().err
    path = write_store(tmp_path / "s.zarr", scenes_to_arrays([make_scene(seed=1)]))
    shutil.rmtree(tmp_path / "s.zarr" / "agents")
    assert main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert "array 'agents'" in err and err.count("\n") == 1


def test_synth_then_inspect(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "20", "--seed", "2"]) == 0
    assert {p.name for p in out.iterdir()} == {"scenes.zarr", "semantic_map.pb", "meta.json"}
    capsys.readouterr()
    assert main(["inspect", str(out / "scenes.zarr"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["scenes"] == 1 and d["frames"] == 20 and d["agents"] > 100


@pytest.mark.parametrize("bad", [["--scenes", "0"], ["--frames", "1"], ["--density", "0"], ["--seed", "-1"]])
def test_synth_rejects_bad_options(tmp_path, capsys, bad):
    assert main(["synth", "--out", str(tmp_path / "x"), *bad]) == 2
    assert "option --" in capsys.readouterr().err
