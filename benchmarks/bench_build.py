#!/usr/bin/env python
"""Build cost, cache bytes and scaling of ``lyftprep build``, side by side with l5kit where l5kit has an equivalent.

    .venv/bin/python -m benchmarks.bench_build [--quick] [--out result.json] [--rounds 3] [--repeats 3]
        [--scales 1,2,4,8,16,32,64] [--workers 1,2] [--skip-l5kit] [--skip-scaling]

1. **Per-frame build cost, real scene** (``../shared/data/lyft-sample``, the study's config: 512², 0.25 m/px,
   P = 11, H = 50), one core: lyftprep computes *and writes* every input and target of the three models for the
   ``none`` setting (``run_shard`` of one shard with the tracks, static and identity stages, in-process, into a
   fresh temporary folder each repeat: scene read, features, zarr/Parquet encoding, manifests with sha256),
   divided by the samples built. Side by side, in the same run and alternating with it, l5kit 1.5.0's
   ``EgoDataset.__getitem__`` (box_debug; also ``BoxRasterizer.rasterize`` alone and the semantic_debug
   rasteriser) on the same frames, from ``benchmarks/l5kit_baseline.py`` in the l5kit venv. The map channels are
   not built per sample (the map is rasterised once per map; a sample's crop is one warp at load time), so a
   second comparison adds lyftprep's load-time map crop to its build cost and l5kit's semantic rasteriser to its
   box sample.
2. **Each extra noise setting** (every setting of the repo's ``catalog.yaml``) as a fraction of ``none``: its
   tracks and identity stages inside one shard task that builds all settings (the sample structure is computed
   once per task and shared), and alone (a task that builds only that setting, as an incremental rebuild does).
3. **Bytes** per sample per field (each array of ``static.zarr`` / ``identity.zarr``, each Parquet table, the
   indices), the ``none`` sample and each further setting against the targets (≤ 45 kB, ≤ 2 kB), and the whole
   cache against the raw zarr's chunk bytes: the real scene and the repo's default 8-scene synthetic sample, both
   with all the default catalog's noise settings.
4. **Scaling**: ``run_build`` of the first N scenes of a 64-scene synthetic dataset (248 frames each) for N = 1 …
   64, with 1 and 2 embedded Dask workers, noise settings ``none``, ``idswitch-p0.01-1``, ``tracker-lyft-10hz``
   (one of each kind, to keep the suite short). Each run is a fresh process on a fresh cache; its peak RSS per
   process is read from ``/proc/<pid>/status`` ``VmHWM`` (the kernel's high-water mark of resident memory,
   sampled every 50 ms while the process lives, so the last sample is the peak up to 50 ms before it exits).
   ``getrusage(RUSAGE_CHILDREN)`` is recorded in the JSON but not used: Dask's workers are spawned by fork + exec,
   and the kernel keeps the forked copy's resident size (the driver's) in the child's ``ru_maxrss``.

Each part is its own module in ``benchmarks/buildbench/`` (``per_frame`` 1 and 2, ``sizes`` 3, ``scaling`` 4,
``report`` the Markdown and targets, ``common`` the catalogs and l5kit runs they share); this script runs them.
Timings are medians of repeated passes after a warm-up; the machine is shared and noisy (20–50 %), so l5kit and
lyftprep run back to back in alternating rounds and both wall-clock and CPU time are reported. Every ratio is
reported with its spread (min / median / max): one ratio per pass, pass *i* of l5kit's round against pass *i* of
lyftprep's in the same round (``goals.paired_ratios``); each further setting's fraction of ``none`` per pass; the
CLI path's marginal per round (against the in-process median); the scaling's growth per round. A goal is met only
when the whole spread clears it (``benchmarks/goals.py``). Nothing here asserts a timing. Prints Markdown;
``--out`` writes everything as JSON.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`) importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import json
import tempfile
import time

import benchmarks
from benchmarks import SAMPLE_DIR
from benchmarks.buildbench.common import default_catalog_parts  # noqa: F401  (bench_scale uses it)
from benchmarks.buildbench.per_frame import QUICK_CLI_SCALES, cli_path, real_scene
from benchmarks.buildbench.report import markdown, refresh, targets  # noqa: F401  (run.py renders with them)
from benchmarks.buildbench.scaling import QUICK_SCALES, SCALES, run_sampled, scaling  # noqa: F401  (bench_scale)
from benchmarks.buildbench.sizes import cache_bytes


# ---------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="2 rounds, 2 passes, scales 1–8, the CLI path at 16× and 32× with 2 workers only",
    )
    ap.add_argument(
        "--rounds", type=int, help="alternating l5kit/lyftprep rounds, also of the CLI path (default 3; quick 2)"
    )
    ap.add_argument("--scaling-rounds", type=int, default=2, help="rounds of the scaling runs (default 2)")
    ap.add_argument("--repeats", type=int, help="timed passes per round (default 3; quick 2)")
    ap.add_argument("--scales", help="scene counts of the scaling runs (default 1,2,4,8,16,32,64; quick 1,2,4,8)")
    ap.add_argument("--workers", default="1,2", help="embedded worker counts of the scaling runs")
    ap.add_argument("--skip-l5kit", action="store_true")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-bytes", action="store_true")
    args = ap.parse_args(argv)
    rounds = args.rounds or (2 if args.quick else 3)
    repeats = args.repeats or (2 if args.quick else 3)
    scales = tuple(int(s) for s in args.scales.split(",")) if args.scales else (QUICK_SCALES if args.quick else SCALES)
    worker_counts = tuple(int(w) for w in args.workers.split(","))

    import cv2

    cv2.setNumThreads(1)
    res: dict = {"machine": benchmarks.machine_info(), "cv2_threads": cv2.getNumThreads()}
    l5py = None if args.skip_l5kit else benchmarks.find_l5kit_python()
    if l5py is None:
        res["l5kit_note"] = (
            "l5kit rows skipped (--skip-l5kit)" if args.skip_l5kit else benchmarks.l5kit_missing_message()
        )
        print(f"({res['l5kit_note']})", file=sys.stderr)
    else:
        res["l5kit_python"] = str(l5py)
    have_real = (SAMPLE_DIR / "single_scene.zarr").is_dir() and (SAMPLE_DIR / "maps" / "map_a.pb").is_file()
    if not have_real:
        print(f"(real-scene rows skipped: {SAMPLE_DIR} not found)", file=sys.stderr)
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lyftprep-bench-build-") as tmp_s:
        tmp = Path(tmp_s)
        if have_real:
            t0 = time.perf_counter()
            (tmp / "real").mkdir()
            res["real"] = real_scene(tmp / "real", rounds, repeats, l5py, agents=not args.quick)
            print(f"(real scene: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
            t0 = time.perf_counter()
            (tmp / "cli").mkdir()
            res["cli"] = (
                cli_path(tmp / "cli", rounds, (2,), QUICK_CLI_SCALES) if args.quick else cli_path(tmp / "cli", rounds)
            )
            print(f"(CLI path: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        if not args.skip_bytes:
            t0 = time.perf_counter()
            (tmp / "bytes").mkdir()
            res["bytes"] = cache_bytes(tmp / "bytes", real=have_real)
            print(f"(bytes: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        if not args.skip_scaling:
            t0 = time.perf_counter()
            (tmp / "scaling").mkdir()
            res["scaling"] = scaling(tmp / "scaling", scales, worker_counts, args.scaling_rounds)
            print(f"(scaling: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    res["suite_s"] = time.perf_counter() - t_start
    res["targets"] = targets(res)
    res["machine"]["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    print(markdown(res))
    if args.out:
        args.out.write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
