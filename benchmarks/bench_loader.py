#!/usr/bin/env python
"""``ShardDataset`` samples/s per input kind, in-process and with one and two workers (torch's ``DataLoader`` and
lyftprep's ``ShardLoader``), side by side with l5kit 1.5.0's ``EgoDataset.__getitem__`` on the same frames of the
real scene.

    .venv/bin/python benchmarks/bench_loader.py [--out result.json] [--cache DIR] [--workers 0 1 2]
        [--passes 3] [--batch-size 4] [--l5kit-python /root/l5kit-venv/bin/python] [--no-l5kit] [--profile]

Builds a catalog for ``../shared/data/lyft-sample/single_scene.zarr`` (map ``maps/map_a.pb``, ``meta.json``) with
the study's features (512², 0.25 m/px, P = 11, H = 50) and the ``none`` setting into a temporary cache (or
``--cache``), then times a loader pass over every sample (seeded random order, the study's batch of 4, collated;
one warm-up pass first, workers kept between passes; the median pass is reported). The l5kit figures come from
``benchmarks/l5kit_baseline.py`` run with l5kit's venv on the same frames (one thread): ``EgoDataset.__getitem__``
with the box rasterizer (its default input; the conservative reference) and, with the map, the semantic
rasterizer; their sum approximates l5kit's semantic+box input, which is what the study's images hold.
Prints a Markdown table; ``--out`` writes JSON.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO.parent / "shared" / "data" / "lyft-sample"
KINDS = {
    "trackfree": ("trackfree", False),
    "hybrid": ("hybrid", False),
    "trackbased dense": ("trackbased", False),
    "trackbased compact": ("trackbased", True),
}
TARGETS = {"trackfree": 15.0, "hybrid": 15.0, "trackbased dense": 6.0, "trackbased compact": 6.0}

CATALOG = """\
version: 1
cache: {cache}
sources:
  real:
    store: {store}
    map: {map}
    meta: {meta}
features:
  raster_size_px: [512, 512]
  pixel_size_m: 0.25
  history_steps: 11
  future_steps: 50
  output_grid: 128
noise:
  settings: [none]
"""


def build_catalog(folder: Path, cache: Path, store: Path, map_pb: Path, meta: Path) -> str:
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    path = folder / "catalog.yaml"
    path.write_text(CATALOG.format(cache=cache, store=store, map=map_pb, meta=meta))
    t0 = time.perf_counter()
    report = run_build(load_catalog(path), workers=0, progress=False, log=lambda *a: None)
    if report.failures:
        raise SystemExit(f"build failed: {report.failures}")
    print(f"catalog built in {time.perf_counter() - t0:.1f} s ({cache})", file=sys.stderr)
    return str(path)


def time_loader(ds, workers: int, batch_size: int, passes: int, kind: str) -> dict:
    """Median samples/s of full passes (seeded random order), after one warm-up pass; workers persist."""
    import torch
    from torch.utils.data import DataLoader

    from lyftprep.torch import EpochSampler, collate
    from lyftprep.torch.loader import ShardLoader
    from lyftprep.torch.threads import worker_init
    from lyftprep.torch.train import worker_context

    sampler = EpochSampler(len(ds), batch_size=1, shuffle=True, seed=0)
    if kind == "shard":
        loader = ShardLoader(ds, batch_size, sampler, workers=workers)
    else:
        loader = DataLoader(
            ds,
            batch_size=batch_size,
            sampler=sampler,
            collate_fn=collate,
            num_workers=workers,
            persistent_workers=workers > 0,
            worker_init_fn=worker_init if workers else None,
            multiprocessing_context=worker_context() if workers else None,
            prefetch_factor=4 if workers else None,
        )
    rates, n = [], len(ds)
    for p in range(passes + 1):
        sampler.set_epoch(p)
        t0 = time.perf_counter()
        count = 0
        for batch in loader:
            count += int(batch["agents_mask"].shape[0])
        dt = time.perf_counter() - t0
        assert count == n, (count, n)
        if p:  # pass 0 warms up (worker start, page cache, map tiles)
            rates.append(n / dt)
    if kind == "shard":
        loader.close()
    del loader
    torch.set_num_threads(1)
    return {"samples_per_s": statistics.median(rates), "passes": [round(r, 1) for r in rates], "samples": n}


def columns(workers: list[int]) -> list[tuple[str, str, int]]:
    """(column name, loader kind, workers): in-process once, then each worker count with both loaders."""
    cols = []
    for w in workers:
        if w == 0:
            cols.append(("in-process", "torch", 0))
        else:
            cols.append((f"DataLoader {w}w", "torch", w))
            cols.append((f"ShardLoader {w}w", "shard", w))
    return cols


def frames_spec(frames: list[int]) -> str:
    """'1-246' style ranges for l5kit_baseline.py's --frames."""
    parts, start, prev = [], frames[0], frames[0]
    for f in [*frames[1:], None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        parts.append(f"{start}-{prev}" if prev > start else f"{start}")
        if f is not None:
            start = prev = f
    return ",".join(parts)


def run_l5kit(python: str, store: Path, map_pb: Path, meta: Path, frames: list[int], repeats: int) -> dict | None:
    script = REPO / "benchmarks" / "l5kit_baseline.py"
    cmd = [python, str(script), str(store), "--frames", frames_spec(frames), "--repeats", str(repeats)]
    cmd += ["--warmup", "1", "--map", str(map_pb), "--meta", str(meta), "--no-agents"]
    print("running " + " ".join(cmd), file=sys.stderr)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"l5kit baseline failed ({proc.returncode}): {proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout)


def profile_reader(ds, n: int = 40) -> str:
    import cProfile
    import io
    import pstats

    pr = cProfile.Profile()
    pr.enable()
    for i in range(n):
        ds[i % len(ds)]
    pr.disable()
    s = io.StringIO()
    pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(12)
    return s.getvalue()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--zarr", type=Path, default=SAMPLE / "single_scene.zarr")
    ap.add_argument("--map", type=Path, default=SAMPLE / "maps" / "map_a.pb")
    ap.add_argument("--meta", type=Path, default=SAMPLE / "meta.json")
    ap.add_argument("--cache", type=Path, default=None, help="keep the built catalog here (default: a temp dir)")
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="worker counts (0: in-process)")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--l5kit-python", default="/root/l5kit-venv/bin/python")
    ap.add_argument("--l5kit-repeats", type=int, default=2)
    ap.add_argument("--no-l5kit", action="store_true")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of SampleReader per kind")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()
    if not (args.zarr / ".zgroup").exists():
        print(f"error: {args.zarr}: the real Lyft sample is not here", file=sys.stderr)
        return 2

    import cv2
    import torch

    from lyftprep.catalog import Catalog
    from lyftprep.torch import ShardDataset

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    result: dict = {"zarr": str(args.zarr), "batch_size": args.batch_size, "rows": {}, "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="bench-loader-") as tmp:
        cache = args.cache or Path(tmp) / "cache"
        cat_path = build_catalog(Path(tmp), cache, args.zarr.resolve(), args.map.resolve(), args.meta.resolve())
        cat = Catalog.open(cat_path)
        frames = cat.samples("real")["frame_index"].to_list()
        result["frames"] = frames_spec(frames)
        for kind in args.kinds:
            inputs, compact = KINDS[kind]
            ds = ShardDataset(cat, "real", "none", inputs=inputs, compact=compact)
            row = {}
            for col, loader_kind, w in columns(args.workers):
                r = time_loader(ds, w, args.batch_size, args.passes, loader_kind)
                row[col] = r
                print(f"{kind:20s} {col:18s}: {r['samples_per_s']:7.1f} samples/s {r['passes']}", file=sys.stderr)
            result["rows"][kind] = row
            if args.profile:
                print(f"--- SampleReader profile, {kind}\n{profile_reader(ds.reader)}", file=sys.stderr)
    l5 = None
    if args.no_l5kit:
        result["l5kit"] = "skipped (--no-l5kit)"
    elif not Path(args.l5kit_python).exists():
        result["l5kit"] = f"skipped: no l5kit venv at {args.l5kit_python} (benchmarks/l5kit_venv.sh creates it)"
    else:
        l5 = run_l5kit(args.l5kit_python, args.zarr, args.map, args.meta, frames, args.l5kit_repeats)
        result["l5kit"] = l5 if l5 is not None else "failed (see stderr)"
    if l5 is None:
        print(f"l5kit row: {result['l5kit']}", file=sys.stderr)

    ref_box = ref_sem = ref_py = None
    if l5 is not None:
        ref_box = l5["results"]["ego_getitem_box_debug"]["median_items_per_s"]
        sem = l5["results"].get("ego_getitem_semantic_debug")
        if sem:
            ref_sem = 1.0 / (1.0 / ref_box + 1.0 / sem["median_items_per_s"])  # box + semantic per sample
        py = l5["results"].get("ego_getitem_py_semantic")
        if py:  # boxes and map in one l5kit sample: the same content as lyftprep's track-free image
            ref_py = py["median_items_per_s"]
    cols = columns(args.workers)
    heads = ["input (samples/s)", *[c for c, _, _ in cols]]
    ref_cols = [c for c, _, w in cols if w]
    if ref_box:
        heads += [f"{c} ÷ l5kit box" for c in ref_cols]
    if ref_sem:
        heads += [f"{c} ÷ l5kit sem+box" for c in ref_cols]
    if ref_py:
        heads += [f"{c} ÷ l5kit py_semantic" for c in ref_cols]
    heads.append("target")
    lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    ratios: dict = {}
    for kind, row in result["rows"].items():
        cells = [kind] + [f"{row[c]['samples_per_s']:.1f}" for c, _, _ in cols]
        for ref, label in ((ref_box, "box"), (ref_sem, "sem+box"), (ref_py, "py_semantic")):
            if not ref:
                continue
            for c in ref_cols:
                x = row[c]["samples_per_s"] / ref
                ratios[f"{kind}, {c} / l5kit {label}"] = round(x, 2)
                cells.append(f"{x:.1f}×")
        cells.append(f"≥ {TARGETS[kind]:g}×")
        lines.append("| " + " | ".join(cells) + " |")
    if l5 is not None:
        lines += ["", "| l5kit 1.5.0, one thread, same frames | samples/s |", "|---|---|"]
        lines.append(f"| EgoDataset.__getitem__, box_debug | {ref_box:.1f} |")
        if ref_sem:
            sem_rate = l5["results"]["ego_getitem_semantic_debug"]["median_items_per_s"]
            lines.append(f"| EgoDataset.__getitem__, semantic_debug | {sem_rate:.1f} |")
            lines.append(f"| box + semantic, the two timings added (per sample) | {ref_sem:.1f} |")
        if ref_py:
            lines.append(
                f"| EgoDataset.__getitem__, py_semantic (boxes + map in one sample: the study's input) | {ref_py:.1f} |"
            )
    else:
        lines += ["", f"l5kit: {result['l5kit']}"]
    result["ratios"] = ratios
    result["l5kit_reference_samples_per_s"] = {
        "box_debug": ref_box,
        "semantic_plus_box": ref_sem,
        "py_semantic": ref_py,
    }
    table = "\n".join(lines)
    result["table"] = table
    print(table)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
