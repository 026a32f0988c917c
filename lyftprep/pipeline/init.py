"""``lyftprep init``: write a catalog for a folder of l5kit-style data (the real dataset's layout)."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from lyftprep.errors import CatalogError
from lyftprep.features.config import FeatureParams
from lyftprep.tracking.settings import study_noise_settings

_SPLIT_PREFIXES = (("train", "train"), ("valid", "validation"), ("val", "validation"), ("test", "test"))


def find_stores(root: Path, max_depth: int = 3) -> list[Path]:
    """zarr v2 groups (folders with ``.zgroup`` holding ``scenes``) under ``root``, sorted."""
    out = []
    for dirpath, dirnames, _ in os.walk(root):
        depth = len(Path(dirpath).relative_to(root).parts)
        p = Path(dirpath)
        if (p / ".zgroup").is_file() and (p / "scenes").is_dir():
            out.append(p)
            dirnames[:] = []
            continue
        if depth >= max_depth:
            dirnames[:] = []
        dirnames.sort()
    return sorted(out)


def _find_file(root: Path, name: str, max_depth: int = 3) -> Path | None:
    for dirpath, dirnames, filenames in os.walk(root):
        if name in filenames:
            return Path(dirpath) / name
        if len(Path(dirpath).relative_to(root).parts) >= max_depth:
            dirnames[:] = []
        dirnames.sort()
    return None


def split_of(stem: str) -> str:
    s = stem.lower()
    for prefix, split in _SPLIT_PREFIXES:
        if s.startswith(prefix):
            return split
    return "train"


def catalog_for(
    dataset_dir: str | os.PathLike[str],
    map_file: str | None = None,
    meta_file: str | None = None,
    name: str | None = None,
    cache: str = ".lyftprep/cache",
) -> dict:
    root = Path(dataset_dir).resolve()
    if not root.is_dir():
        raise CatalogError(f"dataset folder '{dataset_dir}'", "no such folder")
    stores = find_stores(root)
    if not stores:
        raise CatalogError(
            f"dataset folder '{dataset_dir}'", "holds no l5kit zarr store (a folder with .zgroup and scenes/)"
        )
    map_path = Path(map_file).resolve() if map_file else _find_file(root, "semantic_map.pb")
    meta_path = Path(meta_file).resolve() if meta_file else _find_file(root, "meta.json")
    if map_path is not None and not map_path.is_file():
        raise CatalogError(f"--map '{map_file}'", "no such file")
    if meta_path is not None and not meta_path.is_file():
        raise CatalogError(f"--meta '{meta_file}'", "no such file")
    sources = {}
    for store in stores:
        stem = store.name.removesuffix(".zarr")
        key = name if (name and len(stores) == 1) else stem
        src: dict = {"store": str(store), "split": split_of(stem)}
        if map_path is not None and meta_path is not None:
            src["map"] = str(map_path)
            src["meta"] = str(meta_path)
        sources[key] = src
    features = {k: list(v) if isinstance(v, tuple) else v for k, v in FeatureParams().to_dict().items()}
    return {
        "version": 1,
        "cache": cache,
        "sources": sources,
        "features": features,
        "noise": {"seed": 0, "settings": study_noise_settings()},
        "shards": {"scenes_per_shard": 1},
    }


def write_catalog(doc: dict, out: str, force: bool = False) -> str:
    if os.path.exists(out) and not force:
        raise CatalogError(f"--out '{out}'", "exists (pass --force to replace it)")
    header = (
        "# lyftprep catalog written by `lyftprep init`: sources, feature parameters, noise settings, shards.\n"
        "# Relative paths are relative to this file. Build with: lyftprep build --catalog "
        + os.path.basename(out)
        + "\n"
    )
    with open(out, "w") as fh:
        fh.write(header)
        yaml.safe_dump(doc, fh, sort_keys=False)
    return out
