"""Fixtures of the map tests: the shared sample's map A, its meta and l5kit's reference arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lyftprep.maps.reader import read_meta, read_semantic_map


@pytest.fixture(scope="session")
def map_a_dir(real_sample_dir: Path) -> Path:
    d = real_sample_dir / "maps"
    if not (d / "map_a.pb").is_file():
        pytest.skip(f"map A is not here ({d})")
    return d


@pytest.fixture(scope="session")
def world_to_ecef(real_sample_dir: Path) -> np.ndarray:
    return read_meta(real_sample_dir / "meta.json")


@pytest.fixture(scope="session")
def map_a(map_a_dir: Path, world_to_ecef: np.ndarray):
    return read_semantic_map(map_a_dir / "map_a.pb", world_to_ecef)


@pytest.fixture(scope="session")
def map_a_ref(map_a_dir: Path):
    with np.load(map_a_dir / "map_a_l5kit_reference.npz") as z:
        return {k: z[k] for k in z.files}
