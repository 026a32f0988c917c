#!/usr/bin/env python
"""Per-frame map cost: lyftprep's global-raster crop vs l5kit's ``SemanticRasterizer``, one core, same frames.

    .venv/bin/python benchmarks/bench_map.py [--out result.json] [--dense-frames 600] [--rounds 3] [--repeats 3]

Two cases:

- **map A + the real scene** (``../shared/data/lyft-sample``): all 248 frames, the scene's ego poses and traffic
  light faces;
- **the dense map** (:func:`lyftprep.maps.dense.generate_dense_map`: 15,242 elements along a ~20 km route) with
  an ego driving its route at 10 m/s (one frame per metre) and lights cycling, the AV seeing those within 100 m.

lyftprep rows: ``MapRaster.crop`` (uint8 RGB, light state applied) in frame order, after one warm-up pass (the
tiles are decoded and cached then; the build and the first decode are reported separately). l5kit rows come from
``benchmarks/l5kit_semantic.py`` run by the l5kit venv's python (``/root/l5kit-venv/bin/python``, or
``$L5KIT_PYTHON``); without it they are skipped with a message. All single-threaded (OpenCV, BLAS at 1 thread).
``--rounds`` alternating rounds per case (l5kit's process: its warm-up and ``--repeats`` passes; then lyftprep's
warm-up and ``--repeats`` passes); every ms and speed-up is reported with its spread over the passes (a speed-up
per pass: pass *i* of l5kit's round over pass *i* of lyftprep's). Prints a Markdown table; ``--out`` writes the
numbers as JSON.
"""

from __future__ import annotations

import os
import sys

if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`) importable
    sys.path.insert(0, str(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import goals  # noqa: E402
from lyftprep.maps.crop import MapRaster  # noqa: E402
from lyftprep.maps.dense import generate_dense_map, light_cycle_faces  # noqa: E402
from lyftprep.maps.raster import RasterParams, build_or_reuse  # noqa: E402
from lyftprep.maps.reader import read_meta  # noqa: E402
from lyftprep.maps.writer import write_semantic_map  # noqa: E402

cv2.setNumThreads(1)
REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO.parent / "shared" / "data" / "lyft-sample"
L5KIT_PY = Path(os.environ.get("L5KIT_PYTHON", "/root/l5kit-venv/bin/python"))
INTERPOLATIONS = ("linear", "nearest")
RASTER_FROM_BEV = np.array([[4.0, 0.0, 256.0], [0.0, -4.0, 256.0], [0.0, 0.0, 1.0]])


def raster_from_world(xy: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return RASTER_FROM_BEV @ np.linalg.inv(np.array([[c, -s, xy[0]], [s, c, xy[1]], [0.0, 0.0, 1.0]]))


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def time_crops(raster: MapRaster, mats: list[np.ndarray], states: list[np.ndarray], repeats: int) -> dict:
    out = np.empty((512, 512, 3), dtype=np.uint8)
    t0 = time.perf_counter()
    for m, s in zip(mats, states):  # warm-up: decodes and caches the tiles
        raster.crop(m, s, out=out)
    first = time.perf_counter() - t0
    passes, per_frame = [], []
    for _ in range(repeats):
        ts = np.empty(len(mats))
        t0 = time.perf_counter()
        for k, (m, s) in enumerate(zip(mats, states)):
            t1 = time.perf_counter()
            raster.crop(m, s, out=out)
            ts[k] = time.perf_counter() - t1
        passes.append(time.perf_counter() - t0)
        per_frame.append(ts)
    best = per_frame[int(np.argmin(passes))]
    n = len(mats)
    return {
        "n_frames": n,
        "first_pass_ms_per_frame": round(1e3 * first / n, 4),
        "median_ms_per_frame": round(1e3 * statistics.median(passes) / n, 4),
        "passes_ms_per_frame": [round(1e3 * p / n, 4) for p in passes],
        "frame_p50_ms": round(1e3 * float(np.median(best)), 4),
        "frame_p95_ms": round(1e3 * float(np.percentile(best, 95)), 4),
        "frame_max_ms": round(1e3 * float(best.max()), 4),
        "tiles_decoded": raster.tile_misses,
    }


def l5kit_timing(pb: Path, meta: Path, trans, rot, active, repeats: int, tmp: Path) -> dict | None:
    if not L5KIT_PY.exists():
        print(f"(l5kit rows skipped: no l5kit venv python at {L5KIT_PY}; set L5KIT_PYTHON)", file=sys.stderr)
        return None
    frames = tmp / f"frames_{pb.stem}.npz"
    np.savez(frames, ego_translation=trans, ego_rotation=rot, active_face_ids=active)
    cmd = [str(L5KIT_PY), str(REPO / "benchmarks" / "l5kit_semantic.py"), "--map", str(pb), "--meta", str(meta)]
    cmd += ["--frames", str(frames), "--repeats", str(repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        print(f"(l5kit rows skipped: l5kit_semantic.py failed: {res.stderr.strip()[-400:]})", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def pad_faces(faces: list[np.ndarray]) -> np.ndarray:
    k = max([len(f) for f in faces] + [1])
    out = np.full((len(faces), k), "", dtype="<U16")
    for i, f in enumerate(faces):
        out[i, : len(f)] = f
    return out


def rotations(yaw: np.ndarray) -> np.ndarray:
    r = np.zeros((len(yaw), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1
    return r


def _pooled(rounds: list[dict]) -> dict:
    """One interpolation's crop timings over every round: the first round's cold pass and per-frame spread, the
    median and spread of every timed pass."""
    passes = [p for r in rounds for p in r["passes_ms_per_frame"]]
    return {
        **rounds[0],
        "median_ms_per_frame": round(statistics.median(passes), 4),
        "passes_ms_per_frame": passes,
        "passes_ms_per_round": [r["passes_ms_per_frame"] for r in rounds],
        "spread_ms_per_frame": goals.spread(passes),
        "tiles_decoded": rounds[-1]["tiles_decoded"],
    }


def _pooled_l5kit(rounds: list[dict | None]) -> dict | None:
    got = [r for r in rounds if r is not None]
    if not got:
        return None
    out = {"n_frames": got[0]["n_frames"], "mapapi_init_s": got[0]["mapapi_init_s"], "map": got[0]["map"]}
    for key in ("rasterize", "render_semantic_map"):
        per_round = [[1e3 * s / r["n_frames"] for s in r[key]["passes_s"]] if r else [] for r in rounds]
        passes = [p for rnd in per_round for p in rnd]
        out[key] = {
            "median_ms_per_frame": round(statistics.median(passes), 4),
            "passes_ms_per_round": per_round,
            "spread_ms_per_frame": goals.spread(passes),
        }
    return out


def case(name, pb, meta, w2e, trans, yaw, faces, rounds, repeats, tmp, cache) -> dict:
    t0 = time.perf_counter()
    path = build_or_reuse(pb, w2e, cache, RasterParams())
    build_s = time.perf_counter() - t0
    raster = MapRaster(path)
    mats = [raster_from_world(trans[i, :2], float(yaw[i])) for i in range(len(yaw))]
    t0 = time.perf_counter()
    states = [raster.encode_faces(f, np.ones(len(f), dtype=bool)) for f in faces]
    encode_ms = 1e3 * (time.perf_counter() - t0) / len(faces)
    rasters = {interp: MapRaster(path, interpolation=interp) for interp in INTERPOLATIONS}
    ours_rounds: dict[str, list[dict]] = {interp: [] for interp in INTERPOLATIONS}
    l5_rounds: list[dict | None] = []
    for _ in range(rounds):  # alternating: l5kit's process, then lyftprep's passes
        l5_rounds.append(l5kit_timing(Path(pb), Path(meta), trans, rotations(yaw), pad_faces(faces), repeats, tmp))
        for interp in INTERPOLATIONS:
            ours_rounds[interp].append(time_crops(rasters[interp], mats, states, repeats))
    ours = {interp: _pooled(ours_rounds[interp]) for interp in INTERPOLATIONS}
    raster._ensure()
    row = {
        "case": name,
        "map_bytes": pb.stat().st_size,
        "raster_build_s": round(build_s, 3),
        "raster_bytes": dir_bytes(path),
        "raster_px": [raster.attrs["build"]["height_px"], raster.attrs["build"]["width_px"]],
        "tiles_stored": raster.attrs["build"]["tiles_rgb"],
        "tiles_total": raster.attrs["build"]["tiles_total"],
        "light_state_encode_ms_per_frame": round(encode_ms, 4),
        "rounds": rounds,
        "repeats": repeats,
        "lyftprep_crop": ours,
        "frames_with_lit_lights": int(sum(len(s) > 0 for s in states)),
    }
    l5 = _pooled_l5kit(l5_rounds)
    if l5 is not None:
        row["l5kit"] = l5
        for interp in INTERPOLATIONS:
            theirs = {k: l5[k]["passes_ms_per_round"] for k in ("rasterize", "render_semantic_map")}
            per_pass = {
                "vs_rasterize": goals.paired_ratios(theirs["rasterize"], ours[interp]["passes_ms_per_round"]),
                "vs_render_semantic_map": goals.paired_ratios(
                    theirs["render_semantic_map"], ours[interp]["passes_ms_per_round"]
                ),
            }
            row[f"speedup_{interp}"] = {k: round(statistics.median(v), 2) for k, v in per_pass.items() if v}
            row[f"speedup_{interp}_passes"] = per_pass
            row[f"speedup_{interp}_spread"] = {k: goals.spread(v) for k, v in per_pass.items()}
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--rounds", type=int, default=3, help="alternating l5kit / lyftprep rounds per case")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per side and round")
    ap.add_argument("--dense-frames", type=int, default=600, help="consecutive route frames timed on both sides")
    ap.add_argument("--dense-start-m", type=float, default=5000.0, help="where along the route they start")
    ap.add_argument("--skip-map-a", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        cache = tmp / "cache"
        if not args.skip_map_a:
            if not (SAMPLE / "maps" / "map_a.pb").is_file():
                print(f"(map A case skipped: {SAMPLE} not found)", file=sys.stderr)
            else:
                from lyftprep.io import open_store

                scene = open_store(SAMPLE / "single_scene.zarr").read_scene(0)
                w2e = read_meta(SAMPLE / "meta.json")
                faces = []
                for f in range(len(scene.timestamp_ns)):
                    lo, hi = scene.tl_offsets[f], scene.tl_offsets[f + 1]
                    faces.append(scene.tl_face_id[lo:hi][scene.tl_face_status[lo:hi, 0] > 0])
                rows.append(
                    case(
                        "map A + real scene", SAMPLE / "maps" / "map_a.pb", SAMPLE / "meta.json", w2e,
                        scene.ego_translation_m, scene.ego_yaw_rad, faces, args.rounds, args.repeats, tmp, cache,
                    )
                )  # fmt: skip
        w2e = read_meta(SAMPLE / "meta.json") if (SAMPLE / "meta.json").is_file() else np.eye(4)
        t0 = time.perf_counter()
        dense = generate_dense_map(w2e)
        gen_s = time.perf_counter() - t0
        pb = write_semantic_map(tmp / "dense_map.pb", dense.vmap)
        meta = tmp / "dense_meta.json"
        meta.write_text(json.dumps({"world_to_ecef": np.asarray(w2e).tolist()}))
        i0 = int(args.dense_start_m)
        idx = np.arange(i0, min(i0 + args.dense_frames, len(dense.route_xy_m)))
        xy, yaw = dense.route_xy_m[idx], dense.route_yaw_rad[idx]
        faces = light_cycle_faces(dense, xy)
        trans = np.concatenate([xy, np.zeros((len(idx), 1))], axis=1)
        row = case(
            "dense map (15,242 elements)", pb, meta, w2e, trans, yaw, faces, args.rounds, args.repeats, tmp, cache
        )
        v = dense.vmap
        row["dense_map"] = {
            "elements": len(v.lanes) + len(v.crosswalks) + len(v.traffic_lights) + len(v.faces),
            "lanes": len(v.lanes),
            "crosswalks": len(v.crosswalks),
            "traffic_lights": len(v.traffic_lights),
            "faces": len(v.faces),
            "route_km": round(dense.route_length_m / 1000, 2),
            "generate_s": round(gen_s, 2),
        }
        # the whole route, every 10th frame (lyftprep only, --repeats passes): the cost does not depend on where the
        # ego is
        full = np.arange(0, len(dense.route_xy_m), 10)
        path = build_or_reuse(pb, w2e, cache)
        fxy = dense.route_xy_m[full]
        ffaces = light_cycle_faces(dense, fxy)
        mats = [raster_from_world(fxy[k], float(dense.route_yaw_rad[full[k]])) for k in range(len(full))]
        states = [MapRaster(path).encode_faces(f, np.ones(len(f), dtype=bool)) for f in ffaces]
        row["lyftprep_crop_whole_route_every_10m"] = {
            interp: time_crops(MapRaster(path, interpolation=interp), mats, states, args.repeats)
            for interp in INTERPOLATIONS
        }
        rows.append(row)
        shutil.rmtree(cache, ignore_errors=True)
    result = {"rows": rows, "cpu_count": os.cpu_count(), "cv2_threads": cv2.getNumThreads(), "opencv": cv2.__version__}
    print(markdown(result))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


def _spread_cell(s: dict | None, fmt: str, unit: str = "") -> str:
    if not s:
        return "–"
    mid = fmt.format(s["median"]) + unit
    return mid if s["n"] == 1 else f"{mid} ({fmt.format(s['min'])}–{fmt.format(s['max'])})"


def _ms_cell(timing: dict) -> str:
    """Median ms per frame (min–max over passes); older results without passes: the median alone."""
    s = timing.get("spread_ms_per_frame") or goals.spread(
        timing.get("passes_ms_per_frame") or [timing["median_ms_per_frame"]]
    )
    return _spread_cell(s, "{:.3f}")


def _speedup_cell(row: dict, interp: str, key: str) -> str:
    s = (row.get(f"speedup_{interp}_spread") or {}).get(key) or goals.spread([row[f"speedup_{interp}"][key]])
    return _spread_cell(s, "{:.1f}", "×")


def markdown(result: dict) -> str:
    rows = result["rows"]
    rounds = {(r.get("rounds", 1), r.get("repeats")) for r in rows}
    lines = []
    if rounds:
        (n_rounds, repeats), *_ = sorted(rounds, key=str)
        lines += [
            f"{n_rounds} alternating round(s) per case of l5kit's process then lyftprep's crops, {repeats} timed "
            "passes each after a warm-up; each cell: the median over every pass (min–max), a speed-up per pass "
            "(pass *i* of l5kit's round over pass *i* of lyftprep's); p50 / p95: frames of lyftprep's fastest pass.",
            "",
        ]
    lines += [
        "| case | frames | crop | lyftprep ms/frame (min–max) | p50 / p95 | l5kit rasterize ms/frame | l5kit "
        "render_semantic_map ms/frame | speed-up vs rasterize | vs render | raster build s | raster MB (tiles "
        "stored/total) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        l5 = r.get("l5kit")
        for interp in INTERPOLATIONS:
            o = r["lyftprep_crop"][interp]
            if l5:
                l5_cells = (
                    f"{_ms_cell(l5['rasterize'])} | {_ms_cell(l5['render_semantic_map'])} | "
                    f"{_speedup_cell(r, interp, 'vs_rasterize')} | "
                    f"{_speedup_cell(r, interp, 'vs_render_semantic_map')} | "
                )
            else:
                l5_cells = "skipped | skipped | – | – | "
            lines.append(
                f"| {r['case']} | {o['n_frames']} | {interp} | {_ms_cell(o)} | "
                f"{o['frame_p50_ms']:.3f} / {o['frame_p95_ms']:.3f} | {l5_cells}"
                f"{r['raster_build_s']:.2f} | {r['raster_bytes'] / 1e6:.2f} ({r['tiles_stored']}/{r['tiles_total']}) |"
            )
        if "lyftprep_crop_whole_route_every_10m" in r:
            for interp, w in r["lyftprep_crop_whole_route_every_10m"].items():
                lines.append(
                    f"| dense map, whole route every 10 m, lyftprep only (first pass, tiles cold: "
                    f"{w['first_pass_ms_per_frame']:.3f}) | {w['n_frames']} | {interp} | {_ms_cell(w)} | "
                    f"{w['frame_p50_ms']:.3f} / {w['frame_p95_ms']:.3f} | | | | | | |"
                )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
