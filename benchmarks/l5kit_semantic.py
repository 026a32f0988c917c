#!/usr/bin/env python
"""l5kit 1.5.0's ``SemanticRasterizer`` on given ego poses: single-threaded timing and, optionally, its images.

Run with the l5kit venv's python (``/root/l5kit-venv/bin/python``), not lyftprep's:

    python benchmarks/l5kit_semantic.py --map MAP.pb --meta meta.json --frames frames.npz \
        [--repeats 3] [--warmup 1] [--save-images out.npz --image-frames 0,5,9] [--out timing.json]

``frames.npz`` holds ``ego_translation`` (N, 3), ``ego_rotation`` (N, 3, 3) and ``active_face_ids`` (N, K) <U16
('' = padding): the frames' ACTIVE faces. The config is the study's (512 × 512, 0.25 m/px, ego centre [0.5, 0.5],
``set_origin_to_bottom``). Timed, each the median of ``--repeats`` passes after ``--warmup`` passes:
``rasterize`` (what ``EgoDataset`` calls, including the float32 conversion) and ``render_semantic_map`` (the
uint8 image alone). Prints one JSON object. The script only imports and calls l5kit.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

np.int = int  # type: ignore[attr-defined]  # noqa: NPY001  l5kit 1.5.0 uses aliases numpy >= 1.24 removed
np.bool = bool  # type: ignore[attr-defined]
np.float = float  # type: ignore[attr-defined]  # noqa: NPY001

import cv2  # noqa: E402
from l5kit.data.zarr_dataset import FRAME_DTYPE, TL_FACE_DTYPE  # noqa: E402
from l5kit.geometry import rotation33_as_yaw, transform_point  # noqa: E402
from l5kit.rasterization.render_context import RenderContext  # noqa: E402
from l5kit.rasterization.semantic_rasterizer import SemanticRasterizer  # noqa: E402

cv2.setNumThreads(1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", required=True)
    ap.add_argument("--meta", required=True)
    ap.add_argument("--frames", required=True)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--save-images")
    ap.add_argument("--image-frames", default="")
    ap.add_argument("--out")
    args = ap.parse_args()

    with open(args.meta) as fh:
        world_to_ecef = np.array(json.load(fh)["world_to_ecef"], dtype=np.float64)
    f = np.load(args.frames)
    n = len(f["ego_translation"])
    frames = np.zeros(n, dtype=FRAME_DTYPE)
    frames["ego_translation"] = f["ego_translation"]
    frames["ego_rotation"] = f["ego_rotation"]
    faces = []
    for row in f["active_face_ids"]:
        ids = [x for x in row.tolist() if x]
        tl = np.zeros(len(ids), dtype=TL_FACE_DTYPE)
        tl["face_id"] = ids
        tl["traffic_light_face_status"][:, 0] = 1.0  # ACTIVE
        faces.append(tl)

    ctx = RenderContext(np.array([512, 512]), np.array([0.25, 0.25]), np.array([0.5, 0.5]), True)
    t0 = time.perf_counter()
    rast = SemanticRasterizer(ctx, args.map, world_to_ecef)
    init_s = time.perf_counter() - t0

    def do_rasterize(i: int) -> np.ndarray:
        return rast.rasterize(frames[i : i + 1], [], [faces[i]])

    def do_render(i: int) -> np.ndarray:
        rfw = ctx.raster_from_world(frames[i]["ego_translation"], rotation33_as_yaw(frames[i]["ego_rotation"]))
        center = transform_point(np.asarray(ctx.raster_size_px) * (0.5, 0.5), np.linalg.inv(rfw))
        return rast.render_semantic_map(center, rfw, faces[i])

    result: dict = {"n_frames": n, "mapapi_init_s": round(init_s, 4), "map": args.map}
    if not args.no_timing:
        for name, fn in (("rasterize", do_rasterize), ("render_semantic_map", do_render)):
            for _ in range(args.warmup):
                for i in range(n):
                    fn(i)
            walls = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                for i in range(n):
                    fn(i)
                walls.append(time.perf_counter() - t0)
            result[name] = {"median_ms_per_frame": round(1e3 * statistics.median(walls) / n, 4), "passes_s": walls}
    if args.save_images:
        idx = [int(x) for x in args.image_frames.split(",") if x] or list(range(n))
        images = np.stack([do_render(i) for i in idx])
        np.savez_compressed(args.save_images, frame=np.array(idx), image=images)
        result["saved_images"] = args.save_images
    text = json.dumps(result)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
