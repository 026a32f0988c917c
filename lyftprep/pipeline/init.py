"""``lyftprep init``: write a catalog for a folder of l5kit-style data, the Lyft prediction download first.

The download's layout (l5kit's docs): ``scenes/{sample,train,train_full,validate,test}.zarr``, the test set's
``scenes/mask.npz`` (its agents to predict), ``semantic_map/semantic_map.pb``, ``aerial_map/`` and ``meta.json``;
l5kit's ``create_chopped_dataset`` adds ``scenes/<stem>_chopped_<N>/`` holding ``<stem>.zarr``, ``mask.npz`` and
``gt.csv``. Each store becomes one source named after its stem, a chopped one after its folder (so it never
takes the full store's name); on that layout a store of any other name is listed, not guessed at. A folder not
laid out like the download gets one source per store, named after it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from lyftprep.errors import CatalogError
from lyftprep.features.config import FeatureParams
from lyftprep.pipeline.config import DEFAULT_SAMPLES_PER_SHARD
from lyftprep.tracking.settings import study_noise_settings

_SPLIT_PREFIXES = (("train", "train"), ("valid", "validation"), ("val", "validation"), ("test", "test"))
DOWNLOAD_STORES = ("sample", "train", "train_full", "validate", "test")  # scenes/<name>.zarr of the download
OPT_IN_SOURCES = ("train_full",)  # ~8x the rest together: built only when named (`lyftprep build --source`)
_CHOPPED = re.compile(r"^(?P<stem>.+)_chopped_(?P<frames>\d+)$")


def find_stores(root: Path, max_depth: int = 4) -> list[Path]:
    """zarr v2 groups (folders with ``.zgroup`` holding ``scenes``) under ``root``, sorted; deep enough for a
    chopped set of a download unpacked one folder down (``x/scenes/validate_chopped_100/validate.zarr``)."""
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


@dataclass
class FoundStore:
    """One store ``init`` made a source of, with l5kit's evaluation files beside it."""

    name: str
    store: Path
    split: str
    mask: Path | None = None
    ground_truth: Path | None = None
    chopped_frames: int | None = None  # a chopped set: frames kept per scene


@dataclass
class DatasetLayout:
    """What ``init`` found in a dataset folder."""

    root: Path
    download: bool  # laid out like the Lyft download (a scenes/ folder holds a store of a documented name)
    stores: list[FoundStore] = field(default_factory=list)
    unrecognised: list[Path] = field(default_factory=list)  # listed, never made a source
    notes: list[str] = field(default_factory=list)
    map: Path | None = None
    meta: Path | None = None
    aerial_map: Path | None = None


def _chopped(store: Path) -> FoundStore | None:
    """``<stem>_chopped_<N>/<stem>.zarr`` (l5kit's create_chopped_dataset), its mask.npz and gt.csv."""
    m = _CHOPPED.match(store.parent.name)
    if m is None or store.name != f"{m['stem']}.zarr":
        return None
    folder = store.parent
    mask, gt = folder / "mask.npz", folder / "gt.csv"
    return FoundStore(
        name=folder.name,
        store=store,
        split=split_of(m["stem"]),
        mask=mask if mask.is_file() else None,
        ground_truth=gt if gt.is_file() else None,
        chopped_frames=int(m["frames"]),
    )


def scan_dataset(root: Path) -> DatasetLayout:
    """Find the stores of ``root`` and name their sources (see the module's docstring); nothing is read."""
    stores = find_stores(root)
    # the download's scenes/ folder: root/scenes, or one level down (a folder holding the unpacked download)
    scenes_dirs = {
        s.parent for s in stores if s.parent.name == "scenes" and s.name.removesuffix(".zarr") in DOWNLOAD_STORES
    }
    out = DatasetLayout(root=root, download=bool(scenes_dirs))
    for store in stores:
        stem = store.name.removesuffix(".zarr")
        found = _chopped(store)
        if found is None and out.download:
            if store.parent in scenes_dirs and stem in DOWNLOAD_STORES:
                found = FoundStore(name=stem, store=store, split=split_of(stem))
                if stem == "test" and (store.parent / "mask.npz").is_file():
                    found.mask = store.parent / "mask.npz"
            else:
                out.unrecognised.append(store)
                continue
        elif found is None:
            found = FoundStore(name=stem, store=store, split=split_of(stem))
        twin = next((f for f in out.stores if f.name == found.name), None)
        if twin is not None:  # never let one store replace another under the same name
            raise CatalogError(
                f"dataset folder '{root}'",
                f"two stores would be source {found.name!r}: {twin.store} and {found.store}; "
                "move one away or write the catalog by hand",
            )
        out.stores.append(found)
    for f in out.stores:
        if f.chopped_frames is not None and (f.mask is None or f.ground_truth is None):
            missing = [n for n, p in (("mask.npz", f.mask), ("gt.csv", f.ground_truth)) if p is None]
            out.notes.append(f"{f.store.parent}: no {' or '.join(missing)} (l5kit's chop writes both)")
    test = next((f for f in out.stores if f.name == "test"), None)
    for scenes in sorted(scenes_dirs):
        if (scenes / "mask.npz").is_file() and (test is None or test.store.parent != scenes):
            out.notes.append(f"{scenes / 'mask.npz'}: the test set's mask, but there is no test.zarr beside it")
    if test is not None and test.mask is None and out.download:
        out.notes.append(f"{test.store} has no mask.npz beside it (the download ships scenes/mask.npz)")
    near = [d.parent / "aerial_map" for d in sorted(scenes_dirs)] + [root / "aerial_map"]
    out.aerial_map = next((a for a in near if a.exists()), None)
    return out


@dataclass
class SourceCost:
    """What a first build of one source would cost (``lyftprep init``'s table), from the cost model."""

    name: str
    scenes: int
    samples: int
    bytes: float
    cpu_s: float
    files: int


def files_per_source(n_shards: int, n_settings: int) -> int:
    """Files a built source holds: per shard the static parts and each setting's tracks and identity parts, each
    with its manifest; the source's index (4 files) and each setting's noise index (2)."""
    from lyftprep.cache import layout

    static = len(layout.STATIC_PARTS) + 1
    per_setting = len(layout.TRACKS_PARTS) + 1 + len(layout.IDENTITY_PARTS) + 1
    return n_shards * (static + per_setting * n_settings) + 4 + 2 * n_settings


def estimate_source(name: str, store: str, features: FeatureParams, shards, settings) -> SourceCost:
    """Size a first build of ``store`` from its ``scenes`` array and array lengths alone (one small read: fast
    on train_full's 134,622 scenes): agent rows per scene as the store's mean density."""
    from lyftprep.features.selection import sample_frames
    from lyftprep.io import open_store
    from lyftprep.pipeline.costs import CostModel
    from lyftprep.pipeline.plan import Estimate, scenes_per_shard

    st = open_store(store)
    frames = np.asarray(st.scenes["frame_index_interval"], dtype=np.int64).reshape(-1, 2)
    n_frames = np.maximum(frames[:, 1] - frames[:, 0], 0)
    lengths, inverse = np.unique(n_frames, return_inverse=True)  # scenes share a few lengths (~248 frames)
    samples = np.array([sample_frames(int(n), features).size for n in lengths], dtype=np.int64)[inverse]
    rows = n_frames * (st.n_agents / max(st.n_frames, 1))
    per = scenes_per_shard(shards, samples, rows)
    n_shards = -(-len(n_frames) // per)
    est = Estimate()
    CostModel().add_counts(est, int(st.n_agents), int(samples.sum()), n_shards, settings)
    return SourceCost(name, len(n_frames), int(samples.sum()), est.bytes, est.total_s,
                      files_per_source(n_shards, len(settings)))  # fmt: skip


def catalog_for(
    dataset_dir: str | os.PathLike[str],
    map_file: str | None = None,
    meta_file: str | None = None,
    name: str | None = None,
    cache: str = ".lyftprep/cache",
    features: dict | None = None,
) -> tuple[dict, DatasetLayout]:
    """The catalog document for ``dataset_dir`` and what was found there; ``features`` replaces default feature
    parameters (``--l5kit-config``)."""
    root = Path(dataset_dir).resolve()
    if not root.is_dir():
        raise CatalogError(f"dataset folder '{dataset_dir}'", "no such folder")
    found = scan_dataset(root)
    if not found.stores:
        listed = f" (not recognised: {', '.join(str(p) for p in found.unrecognised)})" if found.unrecognised else ""
        raise CatalogError(
            f"dataset folder '{dataset_dir}'",
            f"holds no l5kit zarr store (a folder with .zgroup and scenes/) that init recognises{listed}",
        )
    map_path = Path(map_file).resolve() if map_file else _find_file(root, "semantic_map.pb")
    meta_path = Path(meta_file).resolve() if meta_file else _find_file(root, "meta.json")
    if map_path is not None and not map_path.is_file():
        raise CatalogError(f"--map '{map_file}'", "no such file")
    if meta_path is not None and not meta_path.is_file():
        raise CatalogError(f"--meta '{meta_file}'", "no such file")
    found.map, found.meta = map_path, meta_path
    sources = {}
    for f in found.stores:
        key = name if (name and len(found.stores) == 1) else f.name
        src: dict = {"store": str(f.store), "split": f.split}
        if map_path is not None and meta_path is not None:
            src["map"] = str(map_path)
            src["meta"] = str(meta_path)
        if f.mask is not None:
            src["mask"] = str(f.mask)
        if f.ground_truth is not None:
            src["ground_truth"] = str(f.ground_truth)
        sources[key] = src
    base = {k: list(v) if isinstance(v, tuple) else v for k, v in FeatureParams().to_dict().items()}
    doc: dict = {"version": 1, "cache": cache}
    opt_in = [k for k in sources if k in OPT_IN_SOURCES]
    if opt_in:
        doc["default_sources"] = [k for k in sources if k not in opt_in]
    doc.update(
        {
            "sources": sources,
            "features": {**base, **(features or {})},
            "noise": {"seed": 0, "settings": study_noise_settings()},
            # packed shards (~2,048 samples each, whole scenes): a few files per scene, not one shard per scene
            "shards": {"samples_per_shard": DEFAULT_SAMPLES_PER_SHARD},
        }
    )
    return doc, found


def write_catalog(doc: dict, out: str, force: bool = False) -> str:
    if os.path.exists(out) and not force:
        raise CatalogError(f"--out '{out}'", "exists (pass --force to replace it)")
    header = (
        "# lyftprep catalog written by `lyftprep init`: sources, feature parameters, noise settings, shards.\n"
        "# Relative paths are relative to this file. Build with: lyftprep build --catalog "
        + os.path.basename(out)
        + "\n"
    )
    if "default_sources" in doc:
        left = [k for k in doc["sources"] if k not in doc["default_sources"]]
        header += f"# `lyftprep build` builds default_sources; {', '.join(left)}: name with --source to build.\n"
    with open(out, "w") as fh:
        fh.write(header)
        yaml.safe_dump(doc, fh, sort_keys=False)
    return out
