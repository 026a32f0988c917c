"""Part 3 of ``bench_build``: bytes per sample per field and the whole cache against the raw zarr."""

from __future__ import annotations

import json
import time
from pathlib import Path

import benchmarks
from benchmarks import REPO, SAMPLE_DIR
from benchmarks.buildbench.common import _quiet, default_catalog_parts, write_catalog


# ---------------------------------------------------------------------------------------------------- 3: bytes
def _part(name: str) -> str:
    """``<shard>.<fp>.samples.parquet`` → ``samples.parquet``; ``<shard>.static.json`` → ``manifests``."""
    if name.endswith(".json"):
        return "manifests"
    return name.split(".", 3)[-1] if name.count(".") >= 3 else name


def _fields(folder: Path) -> dict[str, int]:
    """Bytes by field of a stage folder: each array of a group file (its zarr shard, from the zip's layout
    comment), the group's metadata and zip overhead, each Parquet part, the manifests."""
    from lyftprep.shards.arrays import parse_layout
    from lyftprep.shards.files import OpenFileCache

    out: dict[str, int] = {}
    if not folder.is_dir():
        return out
    files = OpenFileCache(limit=4)
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.name.startswith("."):
            continue  # staging leftovers never count
        part, size = _part(p.name), p.stat().st_size
        if part.endswith(".zarr.zip"):
            group = part.removesuffix(".zarr.zip")
            with files.open(str(p), parse_layout) as entry:
                arrays = entry.parsed.arrays
            for name, a in arrays.items():
                out[f"{group}/{name}"] = out.get(f"{group}/{name}", 0) + a.size
            key = f"{group}/(metadata, zip)"
            out[key] = out.get(key, 0) + size - sum(a.size for a in arrays.values())
        else:
            out[part] = out.get(part, 0) + size
    files.close_all()
    return out


def account(cache: Path, source: str, raw_bytes: int) -> dict:
    """Bytes per stage, setting and field of a built source, per sample, and the whole cache vs the raw zarr."""
    sdir = cache / "sources" / source
    n = json.loads((sdir / "index" / "index.json").read_text())["rows"]["samples"]
    static = _fields(sdir / "static")
    index = _fields(sdir / "index")
    settings = sorted(p.name for p in (sdir / "noise").iterdir() if p.is_dir())
    per_setting = {}
    for s in settings:
        fields = {f"noise/{k}": v for k, v in _fields(sdir / "noise" / s).items()}
        fields |= {f"noise_index/{k}": v for k, v in _fields(sdir / "noise_index" / s).items()}
        per_setting[s] = {"fields": fields, "bytes": sum(fields.values()), "bytes_per_sample": sum(fields.values()) / n}
    none_bytes = sum(static.values()) + sum(index.values()) + per_setting["none"]["bytes"]
    extra = {s: v["bytes_per_sample"] for s, v in per_setting.items() if s != "none"}
    maps = benchmarks.tree_bytes(cache / "maps")
    cache_total = benchmarks.tree_bytes(cache / "sources") + maps + benchmarks.tree_bytes(cache / "BUILD.json")
    return {
        "n_samples": n,
        "static_fields": static,
        "index_fields": index,
        "settings": per_setting,
        "none_sample_bytes": none_bytes / n,
        "extra_setting_bytes_per_sample": extra,
        "extra_setting_max_bytes_per_sample": max(extra.values()) if extra else None,
        "map_raster_bytes": maps,
        "cache_bytes": cache_total,
        "raw_zarr_bytes": raw_bytes,
        "cache_vs_raw": cache_total / raw_bytes if raw_bytes else None,
        "n_settings": len(settings),
    }


def cache_bytes(tmp: Path, real: bool) -> dict:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    features, noise = default_catalog_parts()
    out = {}
    if real:
        spec = {
            "store": str(SAMPLE_DIR / "single_scene.zarr"),
            "map": str(SAMPLE_DIR / "maps" / "map_a.pb"),
            "meta": str(SAMPLE_DIR / "meta.json"),
        }
        cfg = load_catalog(write_catalog(tmp / "real-bytes.yaml", tmp / "cache-real", "real", spec, features, noise))
        rep = run_build(cfg, workers=0, progress=False, log=_quiet)
        if rep.failures:
            raise SystemExit(f"error: real-scene build failed: {rep.failures[0]['message']}")
        raw = benchmarks.zarr_v2_chunk_bytes(SAMPLE_DIR / "single_scene.zarr")
        out["real"] = account(Path(cfg.cache), "real", raw)
    # the repo's own catalog: its embedded 8-scene synthetic sample with every declared noise setting
    cfg = load_catalog(REPO / "catalog.yaml", cache=str(tmp / "cache-sample"))
    t0 = time.perf_counter()
    rep = run_build(cfg, workers=0, progress=False, log=_quiet)
    if rep.failures:
        raise SystemExit(f"error: default catalog build failed: {rep.failures[0]['message']}")
    (source,) = cfg.sources
    inputs = next((Path(cfg.cache) / "inputs").glob("synthetic-*"))
    raw = benchmarks.zarr_v2_chunk_bytes(inputs / "scenes.zarr")
    out["sample"] = account(Path(cfg.cache), source, raw)
    out["sample"]["build_s_including_generation"] = time.perf_counter() - t0
    return out
