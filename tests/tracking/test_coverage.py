"""Which ground-truth agents lose or double their present detection under a detection-noise setting
(pipelines/PROTOCOL.md, "Detection noise: which ground-truth agents are scored"): counted per agent row."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.tracking.composition import Composition, detection_coverage, run_composition, score_compositions
from tests.tracking.conftest import mixed_scene


@pytest.fixture(scope="module")
def scene():
    return mixed_scene(11, n_frames=30, n_tracks=20)


def _coverage(scene, name):
    det, _ = run_composition(scene, Composition.parse(name))
    return det, detection_coverage(scene, det)


def test_clean_and_level_zero_settings_miss_and_double_nothing(scene):
    gt = int(scene.label_pass().sum())
    assert 0 < gt < scene.n_agents  # the mixed scene has rows the label filter drops: they are no one's truth
    for name in ("drop-p0", "jitter-0.5m", "fp-r3", "yawjitter-5deg+tracker-lyft-10hz"):
        assert _coverage(scene, name)[1] == {"gt_agent_rows": gt, "gt_detection_missing": 0,
                                             "gt_detection_duplicated": 0}, name  # fmt: skip


def test_missed_detections_are_counted_per_ground_truth_row(scene):
    det, cov = _coverage(scene, "drop-p0.3")
    kept = np.zeros(scene.n_agents, dtype=bool)
    kept[det.source_row] = True
    gt = scene.label_pass()
    assert cov["gt_detection_missing"] == int(np.count_nonzero(gt & ~kept)) > 0
    assert cov["gt_detection_duplicated"] == 0
    # latency: a stale box is not the present detection of the row it came from, so every row misses its own
    assert _coverage(scene, "latency-1f")[1]["gt_detection_missing"] == int(gt.sum())
    # class confusion: a drawn label that fails the filter hides the row from the model
    det, cov = _coverage(scene, "confuse")
    assert cov["gt_detection_missing"] == int(np.count_nonzero(gt & ~det.scene.label_pass()))


def test_duplicated_detections_are_counted(scene):
    _, cov = _coverage(scene, "hook(tests.tracking.noise_hooks:double_first_frame)")
    first = scene.label_pass() & (scene.agent_frame == 0)
    assert cov["gt_detection_duplicated"] == int(first.sum()) > 0 and cov["gt_detection_missing"] == 0


def test_score_compositions_reports_the_counts_summed_over_scenes(scene):
    other = mixed_scene(12, n_frames=30, n_tracks=15)
    row = score_compositions([scene, other], ["drop-p0.3+tracker-lyft-10hz"])[0]
    each = [_coverage(s, "drop-p0.3+tracker-lyft-10hz")[1] for s in (scene, other)]
    for key in ("gt_agent_rows", "gt_detection_missing", "gt_detection_duplicated"):
        assert row[key] == sum(c[key] for c in each)
    assert row["gt_detection_missing"] > 0 and row["num_objects"] == row["gt_agent_rows"]
