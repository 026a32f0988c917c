"""Small stores and catalogs for pipeline tests (fast features: 128² rasters, P = 6, F = 10)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from lyftprep.io import write_store
from lyftprep.io.writer import scenes_to_arrays
from tests.factories import make_scene

SMALL_FEATURES = {
    "raster_size_px": [128, 128],
    "pixel_size_m": 0.5,
    "output_grid": 32,
    "history_steps": 6,
    "future_steps": 10,
}


def write_small_store(path: Path, n_scenes: int = 3, n_frames: int = 30, seed: int = 0) -> Path:
    scenes = [
        make_scene(n_frames=n_frames, n_tracks=8, seed=seed + i, scene_index=i, drop_prob=0.05, spread_m=20.0)
        for i in range(n_scenes)
    ]
    return Path(write_store(path, scenes_to_arrays(scenes)))


def write_catalog(
    path: Path,
    sources: dict,
    noise: list,
    features: dict | None = None,
    cache: str = "cache",
    scenes_per_shard: int = 1,
) -> Path:
    doc = {
        "version": 1,
        "cache": cache,
        "sources": sources,
        "features": features if features is not None else SMALL_FEATURES,
        "noise": {"seed": 0, "settings": noise},
        "shards": {"scenes_per_shard": scenes_per_shard},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def real_source(real_sample_dir: Path) -> dict:
    """The catalog source of the real Lyft scene (``../shared/data/lyft-sample``) with map A, split train."""
    return {
        "store": str(real_sample_dir / "single_scene.zarr"),
        "map": str(real_sample_dir / "maps" / "map_a.pb"),
        "meta": str(real_sample_dir / "meta.json"),
        "split": "train",
    }


@pytest.fixture
def small_catalog(tmp_path) -> Path:
    store = write_small_store(tmp_path / "data" / "scenes.zarr")
    return write_catalog(
        tmp_path / "catalog.yaml",
        {"toy": {"store": str(store), "split": "train"}},
        ["none", "idswitch-p0.5-N", "idswitch-p0.5-1"],
    )
