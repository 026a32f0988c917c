"""Preset constants: the BEV selection of the published matrices and the lyft-10hz re-estimate of Q."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lyftprep.tracking.classes import TRACKER_CLASSES
from lyftprep.tracking.estimate_q import estimate_q, fold_half_turn
from lyftprep.tracking.presets import (
    DEFAULT_PRESET,
    LYFT_10HZ_Q,
    LYFT_10HZ_Q_MEASURED,
    PRESETS,
    PUBLISHED_P0,
    PUBLISHED_Q_POS,
)
from tests.tracking.conftest import scene_from_rows


def test_bev_matrices_drop_z_vz_exactly():
    car = PRESETS["nuscenes-verbatim"].classes["car"]
    np.testing.assert_allclose(car.r, [0.08900372, 0.09412005, 1.00535696, 0.10912802, 0.02359175, 0.02455134])
    np.testing.assert_allclose(
        car.p0,
        [0.08900372, 0.09412005, 1.00535696, 0.10912802, 0.02359175, 0.02455134, 0.08120681, 0.08224643, 0.99492726],
    )
    q = PUBLISHED_Q_POS["car"]
    np.testing.assert_allclose(car.q, [q[0], q[1], q[3], 0, 0, 0, q[0], q[1], q[3]])
    for name in TRACKER_CLASSES:
        m = PRESETS["nuscenes-verbatim"].classes[name]
        assert m.p0.shape == (9,) and m.q.shape == (9,) and m.r.shape == (6,)
        np.testing.assert_array_equal(m.p0[:6], m.r)  # R equals the first entries of P0
        np.testing.assert_array_equal(m.r, np.asarray(PUBLISHED_P0[name])[[0, 1, 3, 4, 5, 6]])
    # the published distance is 7-D (h included); lyft-10hz leaves h out of its distance (measured, presets.py)
    assert PRESETS["nuscenes-verbatim"].distance_dim == 6 and PRESETS["lyft-10hz"].distance_dim == 5


def test_lyft_preset_scales_times_and_keeps_r_and_p0():
    v, ly = PRESETS["nuscenes-verbatim"], PRESETS["lyft-10hz"]
    assert (v.max_age_frames, v.min_hits_frames, v.gate, v.advance_all_classes) == (2, 3, 11.0, False)
    assert (ly.max_age_frames, ly.min_hits_frames, ly.gate, ly.advance_all_classes) == (10, 15, 11.0, True)
    for name in TRACKER_CLASSES:
        np.testing.assert_array_equal(ly.classes[name].r, v.classes[name].r)
        np.testing.assert_array_equal(ly.classes[name].p0, v.classes[name].p0)
        qx, qy, qyaw = LYFT_10HZ_Q[name]
        np.testing.assert_array_equal(ly.classes[name].q, [qx, qy, qyaw, 0, 0, 0, qx, qy, qyaw])
    # classes the sample lacks borrow the Lyft/published ratio of their proxy
    ratio = LYFT_10HZ_Q["car"][0] / PUBLISHED_Q_POS["car"][0]
    assert LYFT_10HZ_Q["bus"][0] == pytest.approx(PUBLISHED_Q_POS["bus"][0] * ratio)
    assert DEFAULT_PRESET in PRESETS


def test_fingerprints_are_stable_and_sensitive():
    v = PRESETS["nuscenes-verbatim"]
    assert v.fingerprint() == PRESETS["nuscenes-verbatim"].fingerprint()
    assert v.fingerprint() != PRESETS["lyft-10hz"].fingerprint()
    car = v.classes["car"]
    tweaked = dataclasses.replace(v, classes={**v.classes, "car": dataclasses.replace(car, q=car.q * 1.001)})
    assert tweaked.fingerprint() != v.fingerprint()
    r_h = car.r.copy()
    r_h[5] *= 2.0
    tweaked_h = dataclasses.replace(v, classes={**v.classes, "car": dataclasses.replace(car, r=r_h)})
    assert tweaked_h.fingerprint() != v.fingerprint()  # h's variances reach the output through the distance
    assert dataclasses.replace(v, height_in_distance=False).fingerprint() != v.fingerprint()


def test_fingerprints_of_the_shipped_presets():
    """nuscenes-verbatim changed when h entered its distance (its caches rebuild); lyft-10hz, whose output did
    not change, keeps the fingerprint it had before h was tracked (fd04a554d956349e / e3ff61a916288e53 then)."""
    assert PRESETS["nuscenes-verbatim"].fingerprint() == "6f209873ff5726e7"
    assert PRESETS["lyft-10hz"].fingerprint() == "e3ff61a916288e53"


def test_committed_lyft_q_re_derives_from_the_real_scene(real_scene):
    got = estimate_q([real_scene])
    assert set(got) == set(LYFT_10HZ_Q_MEASURED)
    for name, (qx, qy, qyaw, n) in LYFT_10HZ_Q_MEASURED.items():
        assert got[name][3] == n
        np.testing.assert_allclose(got[name][:3], (qx, qy, qyaw), rtol=1e-9)


def test_estimator_recovers_a_known_jitter_and_ignores_heading_flips():
    """Straight constant-velocity tracks with N(0, σ²) position jitter: Var(x[f+1] - 2x[f] + x[f-1]) = 6σ²."""
    rng = np.random.default_rng(0)
    sigma = 0.1
    rows = []
    for track in range(40):
        v = rng.uniform(-2, 2, size=2)
        for f in range(100):
            x, y = v * f * 0.1 + rng.normal(0, sigma, size=2)
            yaw = 0.5 + rng.normal(0, 0.01) + (np.pi if rng.random() < 0.1 else 0.0)
            rows.append((f, track + 1, x + 100 * track, y, yaw))
    frame, tid, x, y, yaw = map(np.array, zip(*rows))
    scene = scene_from_rows(frame, tid, np.stack([x, y], 1), "CAR", yaw)
    q = estimate_q([scene])["car"]
    assert q[0] == pytest.approx(6 * sigma**2, rel=0.05)
    assert q[1] == pytest.approx(6 * sigma**2, rel=0.05)
    assert q[2] == pytest.approx(6 * 0.01**2, rel=0.1)  # the π flips are folded away
    np.testing.assert_allclose(fold_half_turn(np.array([np.pi, -np.pi / 2, 3.0, 0.1])), [0, -np.pi / 2, 3 - np.pi, 0.1])
