"""``lyftprep gc``: remove what no fingerprint of the current catalog references.

Every parameter change writes new outputs beside the old ones (names carry fingerprints); nothing else ever
removes the old ones, which at full size is ~100 GB per change. What the current catalog references: each
source's planned shards (static, and tracks / identity of every declared setting) at their current
fingerprints with their manifests, the indices, the map rasters of the declared maps and raster parameters, the
synthetic inputs of the declared specs, and the cache's own files. Everything else under ``sources/``, ``maps/``
and ``inputs/`` is garbage. Runs under the cache lock, and refuses while a build holds it. On an object store
the same rule holds: one listing by prefix finds every object, and no folder is left to prune.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.lock import cache_lock
from lyftprep.cache.manifest import read_manifest
from lyftprep.cache.storage import open_cache_fs
from lyftprep.pipeline.config import CatalogConfig
from lyftprep.pipeline.inputs import resolve_inputs, synthetic_key
from lyftprep.pipeline.plan import map_fingerprint, plan_source_shards
from lyftprep.pipeline.state import BuildState


@dataclass
class Garbage:
    """What gc found (or removed): keys by kind, and their bytes."""

    keys: dict[str, list[str]] = field(default_factory=dict)
    bytes: Counter = field(default_factory=Counter)

    def add(self, kind: str, key: str, size: int) -> None:
        self.keys.setdefault(kind, []).append(key)
        self.bytes[kind] += size

    @property
    def total_files(self) -> int:
        return sum(len(v) for v in self.keys.values())

    @property
    def total_bytes(self) -> int:
        return int(sum(self.bytes.values()))


def referenced(cfg: CatalogConfig, fs: CacheFS, log=print) -> tuple[set[str], set[str]]:
    """(files, folders) the current catalog references; a folder keeps everything under it."""
    from lyftprep.maps.raster import RasterParams, raster_name
    from lyftprep.maps.reader import read_meta

    files = {layout.BUILD_STATE, layout.LEDGER, layout.LOCK, layout.RUNNING}
    folders: set[str] = {layout.LOCKS}
    for name, source in cfg.sources.items():
        if source.synthetic is not None:
            folders.add(synthetic_key(source.synthetic))
        inputs = resolve_inputs(fs, source, generate=False, log=log)
        if inputs is None:
            continue
        if inputs.map_pb is not None and inputs.meta is not None:
            params = RasterParams(cfg.features.pixel_size_m)
            folders.add(f"{layout.MAPS}/{raster_name(inputs.map_pb, read_meta(inputs.meta), params)}")
        shards = plan_source_shards(cfg, source, inputs, cfg.noise, map_fingerprint(inputs))
        for spec in shards:
            outputs = [("static", None, spec.static_fp)]
            for s in cfg.noise:
                outputs += [("tracks", s.name, spec.tracks_fp[s.name]), ("identity", s.name, spec.identity_fp[s.name])]
            for stage, setting, fp in outputs:
                prefix = layout.stage_prefix(name, stage, setting)
                files.add(f"{prefix}/{layout.manifest_name(spec.key, stage)}")
                files.update(f"{prefix}/{layout.part_name(spec.key, fp, p)}" for p in layout.STAGE_PARTS[stage])
        for prefix in [layout.index_prefix(name)] + [layout.noise_index_prefix(name, s.name) for s in cfg.noise]:
            files.add(f"{prefix}/{layout.INDEX_MANIFEST}")
            m = read_manifest(fs, f"{prefix}/{layout.INDEX_MANIFEST}") or {}
            files.update(f"{prefix}/{n}" for n in m.get("files", {}))
    return files, folders


def _kind(key: str) -> str:
    parts = key.split("/")
    if parts[0] == layout.SOURCES and len(parts) > 2:
        return f"{parts[2]} outputs" if parts[2] in ("static", "noise", "index", "noise_index") else "sources"
    return parts[0]


def find_garbage(cfg: CatalogConfig, fs: CacheFS, log=print, sources: Sequence[str] | None = None) -> Garbage:
    """Everything unreferenced; with ``sources`` (``--source``), only what lies under those sources' folders
    (the maps and synthetic inputs are shared, so they are left alone then)."""
    if sources:
        for name in sources:
            cfg.source(name)
    files, folders = referenced(cfg.selected(sources), fs, log)
    within = tuple(f"{layout.SOURCES}/{name}/" for name in sources or ())
    garbage = Garbage()
    for key, size in fs.walk():
        if "/" not in key or key in files or any(key.startswith(f"{f}/") for f in folders):
            continue  # the cache root's own files, and what the catalog references
        if within and not key.startswith(within):
            continue
        garbage.add(_kind(key), key, size)
    return garbage


def collect_garbage(
    cfg: CatalogConfig, dry_run: bool = False, log=print, sources: Sequence[str] | None = None
) -> Garbage:
    """Find (and unless ``dry_run`` remove) the garbage of ``cfg``'s cache (of only ``sources`` when given);
    refused while a build runs."""
    fs = open_cache_fs(cfg.cache, cfg.storage_options)
    with cache_lock(fs, log, wait=False):
        garbage = find_garbage(cfg, fs, log, sources)
        if not dry_run:
            for keys in garbage.keys.values():
                for key in keys:
                    fs.delete(key)
            for top in (layout.SOURCES, layout.MAPS, layout.INPUTS):
                fs.prune_empty(top)
            _prune_state(cfg, fs, sources)
    return garbage


def _prune_state(cfg: CatalogConfig, fs: CacheFS, sources: Sequence[str] | None = None) -> None:
    """BUILD.json keeps only the catalog's sources and settings (with ``sources``, only those are pruned)."""
    state = BuildState.load(fs)
    names = {s.name for s in cfg.noise}
    if not sources:
        state.sources = {k: v for k, v in state.sources.items() if k in cfg.sources}
    for source, shards in state.sources.items():
        if sources and source not in sources:
            continue
        for rec in shards.values():
            for stage in ("tracks", "identity"):
                rec[stage] = {k: v for k, v in rec.get(stage, {}).items() if k in names}
    state.save(fs)
