"""A small built catalog for the torch tests: 2 synthetic scenes × 40 frames, 128² rasters at 0.5 m/px, a 32²
output grid, 10 future steps, and a noise setting strong enough that some histories switch identity."""

from __future__ import annotations

import os

import pytest

torch = pytest.importorskip("torch", reason="the torch extra is not installed")

NOISY = "idswitch-p0.5-N"
CATALOG = f"""\
version: 1
cache: cache
sources:
  syn:
    synthetic: {{scenes: 2, seed: 0, frames: 40}}
features:
  raster_size_px: [128, 128]
  pixel_size_m: 0.5
  output_grid: 32
  future_steps: 10
noise:
  settings: [none, {NOISY}]
"""


@pytest.fixture(scope="session")
def small_catalog_path(tmp_path_factory) -> str:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    folder = tmp_path_factory.mktemp("torch-catalog")
    path = os.path.join(folder, "catalog.yaml")
    with open(path, "w") as fh:
        fh.write(CATALOG)
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *a: None)
    assert not report.failures, report.failures
    return path


@pytest.fixture(scope="session")
def small_catalog(small_catalog_path):
    from lyftprep.catalog import Catalog

    return Catalog.open(small_catalog_path)


@pytest.fixture(autouse=True)
def _few_threads():
    torch.set_num_threads(1)  # the machine is shared and has 2 cores: one thread avoids oversubscription
    yield
