#!/usr/bin/env python
"""Caches on object storage (issue 13): build into a bucket vs onto local disk, and loader samples/s from the bucket
(cold and warm local cache) vs a local cache, side by side, against moto's S3 server on loopback.

    .venv/bin/python benchmarks/bench_object_store.py [--quick] [--out result.json] [--scenes 8] [--repeats 3]
        [--passes 3] [--workers 2] [--batch-size 4]

The catalog: an embedded synthetic source of ``--scenes`` scenes of 248 frames, one shard per scene, the study's
features (512², 0.25 m/px, P = 11, H = 50; ``--quick``: 128², P = 6, H = 10 and 4 scenes), noise settings ``none``
and ``idswitch-p0.02-N``. Build: ``--repeats`` alternating rounds of a full build (synthetic inputs generated,
map raster, every shard, the indices; in-process, one core) into a fresh local folder and into a fresh bucket
prefix; medians. Loader: ``ShardLoader`` with ``--workers`` processes over one seeded epoch (track-free inputs),
workers started before the clock: from the local cache; from the bucket with an empty local cache (``cold``: every
shard fetched whole during the epoch, prefetched in the sampler's order by ``PrefetchSampler``); from the bucket
again with the local cache filled (``warm``). The S3 API is moto's server (one Python process on this machine),
far slower per request than S3 itself: the cold and build rows measure lyftprep's request pattern against a slow
endpoint, not a network. Prints a Markdown table; ``--out`` writes JSON.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.cache.s3 import DUMMY_ENV, moto_server, new_bucket  # noqa: E402

STUDY = {"raster_size_px": [512, 512], "pixel_size_m": 0.25, "history_steps": 11, "future_steps": 50,
         "output_grid": 128}  # fmt: skip
QUICK = {"raster_size_px": [128, 128], "pixel_size_m": 0.5, "history_steps": 6, "future_steps": 10, "output_grid": 32}


def write_catalog(path: Path, scenes: int, features: dict) -> Path:
    import yaml

    doc = {
        "version": 1,
        "cache": "unused",
        "sources": {"syn": {"synthetic": {"scenes": scenes, "seed": 3}}},
        "features": features,
        "noise": {"settings": ["none", "idswitch-p0.02-N"]},
        "shards": {"scenes_per_shard": 1},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def time_build(catalog: Path, cache: str) -> float:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    t = time.perf_counter()
    report = run_build(load_catalog(catalog, cache=cache), workers=0, progress=False, log=lambda *_: None)
    assert report.failures == [], report.failures
    return time.perf_counter() - t


def loader_pass(catalog: Path, cache: str, workers: int, batch: int, local_cache: str | None) -> dict:
    """One epoch through a fresh ShardLoader (workers started before the clock)."""
    from lyftprep.cache.prefetch import PrefetchSampler
    from lyftprep.catalog import Catalog
    from lyftprep.torch import EpochSampler, ShardDataset
    from lyftprep.torch.loader import ShardLoader

    t0 = time.perf_counter()
    cat = Catalog.open(catalog, cache=cache, local_cache=local_cache)
    ds = ShardDataset(cat, source="syn", noise="none", inputs="trackfree")
    opened = time.perf_counter() - t0
    sampler = PrefetchSampler(EpochSampler(len(ds), batch_size=batch, seed=11), ds, cat, ahead=2 * workers)
    with ShardLoader(ds, batch, sampler=sampler, workers=workers) as loader:
        loader._start()  # worker startup is not the storage's cost
        t = time.perf_counter()
        n = sum(len(b["sample_id"]) for b in loader)
        seconds = time.perf_counter() - t
    return {"samples": n, "seconds": seconds, "samples_per_s": n / seconds, "open_s": opened}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small features, 4 scenes, two rounds and passes")
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=None, help="build rounds (default 3; --quick 2)")
    ap.add_argument("--passes", type=int, default=None, help="loader epochs per row (default 3; --quick 2)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    scenes = args.scenes or (4 if args.quick else 8)
    repeats = args.repeats or (2 if args.quick else 3)
    passes = args.passes or (2 if args.quick else 3)
    features = QUICK if args.quick else STUDY

    tmp = Path(tempfile.mkdtemp(prefix="bench-objstore-"))
    catalog = write_catalog(tmp / "catalog.yaml", scenes, features)
    result: dict = {
        "scenes": scenes,
        "features": features,
        "repeats": repeats,
        "passes": passes,
        "workers": args.workers,
        "batch_size": args.batch_size,
    }
    try:
        with moto_server() as endpoint:
            os.environ.update(DUMMY_ENV)
            os.environ["AWS_ENDPOINT_URL"] = endpoint
            os.environ["LYFTPREP_LOCAL_CACHE"] = str(tmp / "local-copies")
            bucket = new_bucket(endpoint)
            build = {"local": [], "bucket": []}
            for r in range(repeats):
                build["local"].append(time_build(catalog, str(tmp / f"local-{r}")))
                build["bucket"].append(time_build(catalog, f"s3://{bucket}/build-{r}"))
                print(f"(build round {r}: local {build['local'][-1]:.1f} s, bucket {build['bucket'][-1]:.1f} s)",
                      file=sys.stderr)  # fmt: skip
            result["build_s"] = build
            rows: dict[str, list[dict]] = {"local": [], "bucket cold": [], "bucket warm": []}
            url = f"s3://{bucket}/build-0"
            for p in range(passes):
                rows["local"].append(loader_pass(catalog, str(tmp / "local-0"), args.workers, args.batch_size, None))
                copies = str(tmp / f"copies-{p}")
                rows["bucket cold"].append(loader_pass(catalog, url, args.workers, args.batch_size, copies))
                rows["bucket warm"].append(loader_pass(catalog, url, args.workers, args.batch_size, copies))
                print(f"(loader pass {p}: " + ", ".join(f"{k} {v[-1]['samples_per_s']:.0f}/s" for k, v in rows.items())
                      + ")", file=sys.stderr)  # fmt: skip
                shutil.rmtree(copies, ignore_errors=True)
            result["loader"] = rows
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(markdown(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))


def _spread(values: list[float]) -> str:
    """Median (min–max) of per-round ratios: each the bucket's round against the local one beside it."""
    vals = sorted(values)
    mid = f"{statistics.median(vals):.2f}×"
    return mid if len(vals) == 1 else f"{mid} ({vals[0]:.2f}–{vals[-1]:.2f})"


def markdown(res: dict) -> str:
    workers, batch = res["workers"], res["batch_size"]
    b_local, b_bucket = (statistics.median(res["build_s"][k]) for k in ("local", "bucket"))
    b_ratios = [b / a for a, b in zip(res["build_s"]["local"], res["build_s"]["bucket"])]
    f = res["features"]
    lines = [
        f"Synthetic source, {res['scenes']} scenes × 248 frames, one shard per scene, {f['raster_size_px'][0]}² "
        f"rasters, P = {f['history_steps']}, H = {f['future_steps']}, settings `none` + `idswitch-p0.02-N`; "
        f"S3 = moto's server on 127.0.0.1 (medians of {res['repeats']} alternating build rounds and "
        f"{res['passes']} alternating loader epochs; each ratio one per round or epoch, its median (min–max); a "
        "shared, noisy 2-core machine).",
        "",
        "| build (in-process, one core) | local disk | bucket | bucket / local |",
        "|---|---:|---:|---:|",
        f"| whole catalog: inputs, map raster, shards, indices | {b_local:.1f} s | {b_bucket:.1f} s | "
        f"{_spread(b_ratios)} |",
        "",
        f"| loader: `ShardLoader`, {workers} workers, batch {batch}, track-free | samples/s | vs local | open |",
        "|---|---:|---:|---:|",
    ]
    local = res["loader"]["local"]
    for name, runs in res["loader"].items():
        rate = statistics.median(r["samples_per_s"] for r in runs)
        opened = statistics.median(r["open_s"] for r in runs)
        vs = _spread([r["samples_per_s"] / a["samples_per_s"] for a, r in zip(local, runs)])
        lines.append(f"| {name} | {rate:.0f} | {vs} | {opened:.2f} s |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
