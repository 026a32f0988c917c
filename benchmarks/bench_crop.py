#!/usr/bin/env python
"""Map crop cost before/after the crop-speed work: ms per ``MapRaster.crop``, one core, frames in order and shuffled.

    .venv/bin/python -m benchmarks.bench_crop [--passes 7] [--dense-frames 600] [--skip-map-a] [--out result.json]

"before" is ``tests/maps/reference_crop.py`` (a frozen copy of the crop path as it was on main), "after" is
:class:`lyftprep.maps.crop.MapRaster`. Two cases, as ``bench_map.py``'s:

- **map A + the real scene** (``../shared/data/lyft-sample``): its 248 frames, the ego's poses and the real light
  states (``MapRaster.light_state(scene, frame)``);
- **the dense map** (:func:`lyftprep.maps.dense.generate_dense_map`) with an ego driving ``--dense-frames``
  metres of its route (one frame per metre) and lights cycling.

Each case is timed in **frame order** and in **random order** (one seeded permutation of the same frames: the
shuffled training loader's access pattern), nearest (the loader's default) and linear, 512² at 0.25 m/px. Per
row: a fresh raster object per side, one warm-up pass (tiles decoded and cached; the two sides' images are
compared there, bit for bit), then ``--passes`` passes alternating before / after; the median pass is reported
(ms per crop, and the fastest pass), and the speed-up per pass (each "after" pass over the "before" pass just
before it) as its median and spread. All single-threaded (OpenCV at one thread, BLAS at one thread). Prints a
Markdown table; ``--out`` writes the numbers as JSON. Not a test: nothing here asserts a duration.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"
if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`, `tests`) importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import SAMPLE_DIR, goals  # noqa: E402
from benchmarks.bench_map import raster_from_world  # noqa: E402
from lyftprep.maps import crop as after_module  # noqa: E402
from lyftprep.maps.dense import generate_dense_map, light_cycle_faces  # noqa: E402
from lyftprep.maps.raster import RasterParams, build_or_reuse  # noqa: E402
from lyftprep.maps.reader import read_meta  # noqa: E402
from lyftprep.maps.writer import write_semantic_map  # noqa: E402
from tests.maps import reference_crop as before_module  # noqa: E402

cv2.setNumThreads(1)
INTERPOLATIONS = ("nearest", "linear")
SIDES = {"before": before_module.MapRaster, "after": after_module.MapRaster}


def one_pass(raster, mats, states, order, out) -> float:
    t0 = time.perf_counter()
    for k in order:
        raster.crop(mats[k], states[k], out=out)
    return time.perf_counter() - t0


def time_row(path: Path, interp: str, mats, states, order, passes: int) -> dict:
    """Both sides on one access order: warm-up (with the bit-for-bit check), then alternating timed passes."""
    rasters = {side: cls(path, interpolation=interp) for side, cls in SIDES.items()}
    out = {side: np.empty((512, 512, 3), dtype=np.uint8) for side in SIDES}
    identical = True
    for k in order:
        imgs = [rasters[side].crop(mats[k], states[k], out=out[side]) for side in SIDES]
        identical &= bool(np.array_equal(*imgs))
    times = {side: [] for side in SIDES}
    for _ in range(passes):
        for side in SIDES:
            times[side].append(1e3 * one_pass(rasters[side], mats, states, order, out[side]) / len(order))
    row = {"interpolation": interp, "n_crops": len(order), "identical": identical}
    for side in SIDES:
        row[side] = {"median_ms": round(statistics.median(times[side]), 4), "min_ms": round(min(times[side]), 4),
                     "passes_ms": [round(t, 4) for t in times[side]]}  # fmt: skip
    # one speed-up per pass: each "after" pass against the "before" pass just before it
    per_pass = goals.paired_ratios([times["before"]], [times["after"]])
    row["speedup"] = round(statistics.median(per_pass), 2)
    row["speedup_spread"] = goals.spread(per_pass)
    return row


def case(name: str, path: Path, mats, states, passes: int, seed: int = 0) -> list[dict]:
    orders = {"frame": np.arange(len(mats)), "random": np.random.default_rng(seed).permutation(len(mats))}
    rows = []
    for interp in INTERPOLATIONS:
        for oname, order in orders.items():
            row = {"case": name, "order": oname, **time_row(path, interp, mats, states, order, passes)}
            rows.append(row)
            print(f"  {name} / {interp} / {oname}: {row['before']['median_ms']:.3f} -> "
                  f"{row['after']['median_ms']:.3f} ms", file=sys.stderr)  # fmt: skip
    return rows


def map_a_case(cache: Path, passes: int) -> list[dict]:
    from lyftprep.io import open_store

    scene = open_store(SAMPLE_DIR / "single_scene.zarr").read_scene(0)
    path = build_or_reuse(SAMPLE_DIR / "maps" / "map_a.pb", read_meta(SAMPLE_DIR / "meta.json"), cache, RasterParams())
    raster = after_module.MapRaster(path)
    n = len(scene.timestamp_ns)
    mats = [raster_from_world(scene.ego_translation_m[i, :2], float(scene.ego_yaw_rad[i])) for i in range(n)]
    states = [raster.light_state(scene, i) for i in range(n)]
    return case("map A + real scene", path, mats, states, passes)


def dense_case(cache: Path, tmp: Path, n_frames: int, start_m: float, passes: int) -> list[dict]:
    meta = SAMPLE_DIR / "meta.json"
    w2e = read_meta(meta) if meta.is_file() else np.eye(4)
    dense = generate_dense_map(w2e)
    pb = write_semantic_map(tmp / "dense_map.pb", dense.vmap)
    path = build_or_reuse(pb, w2e, cache, RasterParams())
    idx = np.arange(int(start_m), min(int(start_m) + n_frames, len(dense.route_xy_m)))
    xy, yaw = dense.route_xy_m[idx], dense.route_yaw_rad[idx]
    raster = after_module.MapRaster(path)
    states = [raster.encode_faces(f, np.ones(len(f), dtype=bool)) for f in light_cycle_faces(dense, xy)]
    mats = [raster_from_world(xy[k], float(yaw[k])) for k in range(len(idx))]
    return case(f"dense map ({len(idx)} route frames)", path, mats, states, passes)


def _speedup(row: dict) -> str:
    s = row.get("speedup_spread")
    if not s or s["n"] == 1:
        return f"{row['speedup']:.2f}×"
    return f"{s['median']:.2f}× ({s['min']:.2f}–{s['max']:.2f})"


def markdown(rows: list[dict]) -> str:
    lines = [
        "| case | interpolation | order | before ms/crop (fastest) | after ms/crop (fastest) | speed-up per pass, "
        "median (min–max) | identical |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        b, a = r["before"], r["after"]
        lines.append(
            f"| {r['case']} | {r['interpolation']} | {r['order']} | {b['median_ms']:.3f} ({b['min_ms']:.3f}) | "
            f"{a['median_ms']:.3f} ({a['min_ms']:.3f}) | {_speedup(r)} | {'yes' if r['identical'] else 'NO'} |"
        )
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--passes", type=int, default=7)
    ap.add_argument("--dense-frames", type=int, default=600, help="consecutive route frames of the dense map")
    ap.add_argument("--dense-start-m", type=float, default=5000.0, help="where along the route they start")
    ap.add_argument("--skip-map-a", action="store_true")
    ap.add_argument("--skip-dense", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if not args.skip_map_a:
            if (SAMPLE_DIR / "maps" / "map_a.pb").is_file():
                rows += map_a_case(tmp / "cache", args.passes)
            else:
                print(f"(map A case skipped: {SAMPLE_DIR} not found)", file=sys.stderr)
        if not args.skip_dense:
            rows += dense_case(tmp / "cache", tmp, args.dense_frames, args.dense_start_m, args.passes)
    print(markdown(rows))
    if args.out:
        result = {"rows": rows, "cpu_count": os.cpu_count(), "cv2_threads": cv2.getNumThreads()}
        args.out.write_text(json.dumps(result, indent=1))
    return 0 if all(r["identical"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
