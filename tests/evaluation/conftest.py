"""Stores the evaluation tests chop: the real scene ×3 and ``lyftprep synth --scenes 4 --seed 0`` (the inputs of
tests/golden/l5kit_chop), and lyftprep's own chopped sets of them."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import GOLDEN

CHOP_GOLDEN = GOLDEN / "l5kit_chop"
GOLDEN_SETS = {"real3": ("validate.zarr", "validate_chopped_100"), "synth4": ("scenes.zarr", "scenes_chopped_100")}


@pytest.fixture(scope="session")
def real3_store(real_zarr: Path, tmp_path_factory) -> Path:
    from lyftprep.synth.repeat import repeat_store

    return Path(repeat_store(real_zarr, tmp_path_factory.mktemp("real3") / "validate.zarr", 3))


@pytest.fixture(scope="session")
def synth4_store(tmp_path_factory) -> Path:
    from lyftprep.synth import generate_dataset

    return Path(generate_dataset(tmp_path_factory.mktemp("synth4"), n_scenes=4, seed=0)["scenes"])


@pytest.fixture(scope="session")
def real3_chopped(real3_store: Path):
    from lyftprep.evaluation.chop import chop_store

    return chop_store(real3_store)
