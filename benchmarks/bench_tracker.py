#!/usr/bin/env python
"""Tracker and identity-noise speed (one core) and tracking scores against the dataset identities.

    .venv/bin/python benchmarks/bench_tracker.py [--store ../shared/data/lyft-sample/single_scene.zarr]
        [--repeats 5] [--out result.json]

Timed (median of ``--repeats`` after one warm-up): ``track_scene`` for both presets and ``apply_idswitch`` for a
few settings, on the real scene (when the store exists) and on a larger synthetic scene
(``tests.factories.make_scene``: 248 frames, 400 tracks, 5 % rows dropped). Speed is agent rows per second
(all rows of the scene; the tracker only filters the rows that are detections, and those are given too).
Scored on the real scene (IDSW, MOTA, IDF1, fragmentations, mostly tracked; 2 m gate): both presets and the
synthetic settings p = 0.01 / 0.02 / 0.2 in each mode. Prints Markdown tables; ``--out`` writes JSON.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"  # one core, before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from lyftprep.tracking import PRESETS, NoiseSetting, assign_identities  # noqa: E402
from lyftprep.tracking.idswitch import apply_idswitch  # noqa: E402
from lyftprep.tracking.kalman import track_scene  # noqa: E402
from lyftprep.tracking.scoring import score_scene  # noqa: E402
from tests.factories import make_scene  # noqa: E402

SCORED = [f"tracker-{p}" for p in PRESETS] + [
    f"idswitch-p{p}-{m}" for p in ("0.01", "0.02", "0.2") for m in ("1", "2", "N")
]


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default=str(REPO.parent / "shared" / "data" / "lyft-sample" / "single_scene.zarr"))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    scenes = {}
    if Path(args.store).is_dir():
        from lyftprep.io import open_store

        scenes["real"] = open_store(args.store).read_scene(0)
    else:
        print(f"(no real store at {args.store}: synthetic only)", file=sys.stderr)
    scenes["synthetic-400"] = make_scene(n_frames=248, n_tracks=400, seed=1, drop_prob=0.05, spread_m=150.0)

    speed = []
    for label, scene in scenes.items():
        n_det = int(scene.label_pass().sum())
        for preset in PRESETS:
            t = median_time(lambda s=scene, p=preset: track_scene(s, p), args.repeats)
            speed.append(
                {"scene": label, "what": f"tracker-{preset}", "rows": scene.n_agents, "detections": n_det,
                 "seconds": t, "rows_per_s": scene.n_agents / t, "detections_per_s": n_det / t}
            )  # fmt: skip
        for p, mode in ((0.02, "N"), (0.2, "1"), (0.2, "N")):
            t = median_time(lambda s=scene, p=p, m=mode: apply_idswitch(s, p, m, seed=0), args.repeats)
            speed.append(
                {"scene": label, "what": f"idswitch-p{p}-{mode}", "rows": scene.n_agents, "detections": n_det,
                 "seconds": t, "rows_per_s": scene.n_agents / t, "detections_per_s": n_det / t}
            )  # fmt: skip

    scores = []
    if "real" in scenes:
        scene = scenes["real"]
        for name in ["none", *SCORED]:
            ident = assign_identities(scene, NoiseSetting.parse(name))
            r = score_scene(scene, ident.track_id, ident.confirmed)
            scores.append({"noise": name, **r, **{f"stat_{k}": v for k, v in ident.stats.items()}})

    meta = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
            "processor": platform.processor(), "cpus": os.cpu_count(), "repeats": args.repeats}  # fmt: skip
    result = {"meta": meta, "speed": speed, "scores": scores}
    print(markdown(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return 0


def markdown(result: dict) -> str:
    """The speed table and, with the real scene, its tracking scores (also re-rendered from a saved JSON)."""
    speed, scores = result["speed"], result["scores"]
    lines = [
        f"## Speed (one core, median of {result['meta']['repeats']})",
        "",
        "| scene | what | agent rows | detections | ms | agent rows/s | detections/s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for r in speed:
        lines.append(f"| {r['scene']} | {r['what']} | {r['rows']} | {r['detections']} | {r['seconds'] * 1e3:.1f} | "
                     f"{r['rows_per_s']:,.0f} | {r['detections_per_s']:,.0f} |")  # fmt: skip
    if scores:
        lines += ["", "## Scores on the real scene against dataset identities (2 m gate)", "",
                  "| noise | IDSW | MOTA | IDF1 | frag | mostly tracked | misses | objects |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for r in scores:
            lines.append(f"| {r['noise']} | {r['num_switches']} | {r['mota']:.4f} | {r['idf1']:.4f} | "
                         f"{r['num_fragmentations']} | {r['mostly_tracked']}/{r['num_unique_objects']} | "
                         f"{r['num_misses']} | {r['num_objects']} |")  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
