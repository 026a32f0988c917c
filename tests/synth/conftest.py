"""Fixtures for the synthetic generator: one network, a couple of short scenes, a small dataset folder."""

from __future__ import annotations

import numpy as np
import pytest

from lyftprep.synth import generate_dataset, generate_scenes, network_for_seed
from lyftprep.synth.world import SceneParams


@pytest.fixture(scope="session")
def net():
    return network_for_seed(0)


@pytest.fixture(scope="session")
def short_scenes(net):
    """Two 80-frame scenes of seed 0."""
    return generate_scenes(net, 0, range(2), SceneParams(n_frames=80))


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    return generate_dataset(out, n_scenes=2, seed=3, n_frames=40)


@pytest.fixture()
def rng():
    return np.random.default_rng(12345)
