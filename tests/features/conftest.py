"""Fixtures for the feature tests: the real scene's samples, computed once."""

from __future__ import annotations

import pytest

from lyftprep.features.config import FeatureParams
from lyftprep.features.samples import identity_samples, static_samples


@pytest.fixture(scope="session")
def params() -> FeatureParams:
    return FeatureParams()


@pytest.fixture(scope="session")
def real_samples(real_scene, params):
    """{frame: (StaticSample, IdentitySample)} of every sample of the real scene, dataset identities."""
    statics = list(static_samples(real_scene, params))
    idents = dict(identity_samples(real_scene, real_scene.track_id, params))
    return {s.frame_index: (s, idents[s.frame_index]) for s in statics}
