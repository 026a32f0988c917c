"""``tracker-nuscenes-verbatim`` against the published StanfordIPRL-TRI tracker's own output.

``tests/golden/published_tracks.npz`` holds what the published ``main.py`` (run.sh configuration) produced on the
real sample scene and on ``published_cases.height_case`` (generator and how it was run:
``tests/golden/make_published_tracks.py``). The published code is not run here: its licence keeps it out of
lyftprep, and CI has neither it nor numba/nuScenes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.tracking.classes import TRACKER_CLASSES
from lyftprep.tracking.kalman import track_scene
from lyftprep.tracking.presets import PRESETS
from tests.conftest import GOLDEN
from tests.tracking.published_cases import height_case

GOLDEN_FILE = GOLDEN / "published_tracks.npz"
BEV_OF_PUBLISHED = [0, 1, 3, 4, 5, 6, 7, 8, 10]  # [x y yaw l w h vx vy yaw_rate] from the published 11-D state


@pytest.fixture(scope="module")
def published() -> dict[str, np.ndarray]:
    with np.load(GOLDEN_FILE) as z:
        return {k: z[k] for k in z.files}


def same_up_to_relabelling(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the two labellings of the same rows induce the same partition (a bijection between their ids)."""
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return pairs.shape[0] == np.unique(a).shape[0] == np.unique(b).shape[0]


def assert_agrees_with_published(scene, published: dict, case: str) -> None:
    res = track_scene(scene, "nuscenes-verbatim", with_state=True)
    pub_id = published[f"{case}.track_id"]
    tracked = pub_id > 0
    # the published tracker saw exactly the rows lyftprep tracks (same class map and label filter)
    assert tracked.sum() == res.stats["detections"]
    assert same_up_to_relabelling(pub_id[tracked], res.track_id[tracked])
    np.testing.assert_array_equal(res.confirmed, published[f"{case}.confirmed"])
    pub_state = published[f"{case}.state"][tracked]
    np.testing.assert_array_equal(pub_state[:, [2, 9]], 0.0)  # z and vz: Lyft boxes have no z
    diff = res.state[tracked] - pub_state[:, BEV_OF_PUBLISHED]
    diff[:, 2] = (diff[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(diff).max() < 1e-9  # bit-equal where generated; a margin for another machine's BLAS


def test_golden_class_order_is_lyftprep_s():
    from tests.golden.make_published_tracks import CLASS_NAMES

    assert CLASS_NAMES == TRACKER_CLASSES


@pytest.mark.slow
def test_verbatim_equals_the_published_tracker_on_the_real_scene(real_scene, published):
    """Same tracks (up to relabelling), confirmed rows and filtered states, with the boxes' own heights."""
    assert_agrees_with_published(real_scene, published, "real")
    assert np.unique(published["real.track_id"][published["real.track_id"] > 0]).shape[0] == 326


def test_verbatim_equals_the_published_tracker_where_h_decides(published):
    assert_agrees_with_published(height_case(), published, "height_case")


def test_the_height_residual_flips_a_gate_and_a_greedy_choice(published):
    """The published output on ``height_case``, pinned: car 1's 2.1 m height jump fails the gate (a new track);
    car 2's own detection beats the nearer but 1.1 m taller box of car 3. Without h both go the other way."""
    scene = height_case()
    pub = published["height_case.track_id"]
    late = scene.agent_frame >= 8
    car1, car2, car3 = (scene.track_id == t for t in (1, 2, 3))
    assert np.unique(pub[car1 & ~late]).shape[0] == 1 and np.unique(pub[car1 & late]).shape[0] == 1
    assert not np.isin(pub[car1 & late], pub[car1 & ~late]).any()  # gate: a new track after the jump
    assert np.unique(pub[car2]).shape[0] == 1  # greedy: car 2 keeps its track
    assert not np.isin(pub[car3], pub[car2]).any()

    without_h = track_scene(scene, dataclasses.replace(PRESETS["nuscenes-verbatim"], height_in_distance=False))
    ids = without_h.track_id
    assert np.unique(ids[car1]).shape[0] == 1  # the 5-D distance keeps car 1's track through the jump
    assert np.isin(ids[car3], ids[car2 & ~late]).all()  # and hands car 2's track to car 3
