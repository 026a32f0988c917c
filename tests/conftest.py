"""Shared fixtures: the real Lyft sample (skipped with a reason where it is absent) and small scenes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("LYFTPREP_SHARED", REPO.parent / "shared"))
REAL_SAMPLE = SHARED / "data" / "lyft-sample"
REAL_ZARR = REAL_SAMPLE / "single_scene.zarr"
GOLDEN = REPO / "tests" / "golden"


@pytest.fixture(scope="session")
def real_sample_dir() -> Path:
    if not REAL_ZARR.is_dir():
        pytest.skip(f"the real Lyft sample is not here ({REAL_ZARR}); it lives in the workplace's ../shared")
    return REAL_SAMPLE


@pytest.fixture(scope="session")
def real_zarr(real_sample_dir: Path) -> Path:
    return real_sample_dir / "single_scene.zarr"


@pytest.fixture(scope="session")
def real_store(real_zarr: Path):
    from lyftprep.io import open_store

    return open_store(real_zarr)


@pytest.fixture(scope="session")
def real_scene(real_store):
    return real_store.read_scene(0)
