#!/usr/bin/env python
"""Single-threaded l5kit 1.5.0 timing baseline (the reference lyftprep is compared against).

Run with the l5kit venv's python (``benchmarks/l5kit_venv.sh`` creates it), not lyftprep's:

    PY=$(benchmarks/l5kit_venv.sh | tail -1)
    $PY benchmarks/l5kit_baseline.py ../shared/data/lyft-sample/single_scene.zarr \
        [--frames 0-247 | --frames 0,13,26] [--repeats 3] [--warmup 1] \
        [--map ../shared/data/lyft-sample/maps/map_a.pb --meta ../shared/data/lyft-sample/meta.json] \
        [--max-agent-items N] [--no-agents] [--out result.json]

It prints one JSON object on stdout (l5kit's own prints go to stderr). Timed, each as the median of
``--repeats`` passes after ``--warmup`` untimed passes over the same items:

- ``ego_getitem_box_debug``: ``EgoDataset.__getitem__`` (zarr-backed, l5kit's default LRU cache), box_debug;
- ``box_rasterize``: ``BoxRasterizer.rasterize`` alone, on contexts pre-sliced with l5kit's ``get_agent_context``;
- ``agent_getitem_box_debug``: ``AgentDataset.__getitem__`` over all (or ``--max-agent-items``, evenly spaced) samples;
- with ``--map``: ``semantic_rasterize`` (``SemanticRasterizer.rasterize``, semantic_debug),
  ``ego_getitem_semantic_debug`` and ``ego_getitem_py_semantic`` (boxes + semantic map: the study's input).

The store is only read. ``AgentDataset`` needs ``agents_mask/<threshold>`` inside the store and l5kit writes it
there when missing, so in that case the store is first copied to a temporary folder (the mask computation, which
l5kit runs with a ``multiprocessing.Pool`` of ``cpu_count()`` processes, is reported separately, not as a
single-threaded figure). For the semantic rasterizer a temporary data folder holds the map as
``semantic_map.pb`` and ``meta.json`` (l5kit finds them through its data manager and config keys).
Works for any l5kit-format zarr (real or synthetic). The script only imports and calls l5kit.
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
           "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[_v] = "1"  # before numpy / torch / cv2 are imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

# l5kit 1.5.0 still uses the aliases numpy >= 1.24 removed; restore them before importing l5kit.
np.int = int  # type: ignore[attr-defined]
np.bool = bool  # type: ignore[attr-defined]
np.float = float  # type: ignore[attr-defined]

import cv2  # noqa: E402
import torch  # noqa: E402
import zarr  # noqa: E402
import l5kit  # noqa: E402
from l5kit.data import ChunkedDataset, LocalDataManager, get_frames_slice_from_scenes  # noqa: E402
from l5kit.dataset import AgentDataset, EgoDataset  # noqa: E402
from l5kit.rasterization import build_rasterizer  # noqa: E402
from l5kit.sampling.agent_sampling import get_agent_context  # noqa: E402

cv2.setNumThreads(1)
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ZARR = REPO.parent / "shared" / "data" / "lyft-sample" / "single_scene.zarr"


def make_cfg(map_type: str, threshold: float, history: int, future: int, raster: int, pixel: float) -> dict:
    return {
        "format_version": 4,
        "model_params": {"history_num_frames": history, "future_num_frames": future, "step_time": 0.1,
                         "render_ego_history": True},
        "raster_params": {
            "raster_size": [raster, raster], "pixel_size": [pixel, pixel], "ego_center": [0.5, 0.5],
            "map_type": map_type, "satellite_map_key": "aerial_map.png", "semantic_map_key": "semantic_map.pb",
            "dataset_meta_key": "meta.json", "filter_agents_threshold": threshold,
            "disable_traffic_light_faces": False, "set_origin_to_bottom": True,
        },
    }


def parse_items(spec: str | None, n: int) -> list[int]:
    if spec is None:
        return list(range(n))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise SystemExit(f"error: frame indices out of range [0, {n}): {bad[:5]}")
    return out


def bench(what: str, fn, items, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        for it in items:
            fn(it)
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for it in items:
            fn(it)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    med = statistics.median(wall)
    n = len(items)
    return {
        "what": what, "n_items": n, "warmup_passes": warmup, "repeats": repeats,
        "wall_s_per_repeat": [round(w, 4) for w in wall], "cpu_s_per_repeat": [round(c, 4) for c in cpu],
        "median_wall_s": round(med, 4),
        "median_ms_per_item": round(1e3 * med / n, 3) if n else None,
        "median_items_per_s": round(n / med, 2) if med > 0 else None,
    }


def copy_store(src: Path, dst_root: Path) -> Path:
    dst = dst_root / src.name
    shutil.copytree(src, dst, copy_function=shutil.copyfile)
    for dirpath, _dirs, files in os.walk(dst):
        os.chmod(dirpath, 0o755)
        for f in files:
            os.chmod(os.path.join(dirpath, f), 0o644)
    return dst


def machine_info() -> dict:
    cpu_model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model,
        "platform": platform.platform(),
        "loadavg_at_end": [round(x, 2) for x in os.getloadavg()],
        "cv2_threads": cv2.getNumThreads(),
        "torch_threads": torch.get_num_threads(),
        **{v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
    }


def versions() -> dict:
    import importlib.metadata as md

    out = {"l5kit": getattr(l5kit, "__version__", None), "numpy": np.__version__, "zarr": zarr.__version__,
           "opencv": cv2.__version__, "torch": torch.__version__, "python": platform.python_version()}
    for name in ("protobuf", "pymap3d"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    out["numpy_shims"] = "np.int = int, np.bool = bool, np.float = float"
    return out


def presliced_contexts(ds: ChunkedDataset, items: list[int], history: int, future: int) -> dict:
    """(history_frames, history_agents, history_tl_faces) per EgoDataset index, sliced as l5kit does."""
    scenes = ds.scenes[:]
    frames_all = ds.frames[:]
    agents_all = ds.agents[:]
    tl_all = ds.tl_faces[:]
    ends = scenes["frame_index_interval"][:, 1]
    out = {}
    for idx in items:
        scene = int(np.searchsorted(ends, idx, side="right"))
        start = int(scenes[scene]["frame_index_interval"][0])
        frames = frames_all[get_frames_slice_from_scenes(scenes[scene])]
        hf, _ff, ha, _fa, htl, _ftl = get_agent_context(idx - start, frames, agents_all, tl_all, history, future)
        out[idx] = (hf, ha, htl)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("zarr", type=Path, nargs="?", default=DEFAULT_ZARR, help="l5kit-format .zarr store")
    ap.add_argument("--frames", help="EgoDataset indices, e.g. '0-247' or '0,13,26' (default: all frames)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1, help="untimed passes before the timed ones")
    ap.add_argument("--map", type=Path, help="semantic map .pb (enables the semantic_debug timings)")
    ap.add_argument("--meta", type=Path, help="meta.json with world_to_ecef (default: next to the zarr)")
    ap.add_argument("--threshold", type=float, default=0.5, help="filter_agents_threshold")
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--future", type=int, default=50)
    ap.add_argument("--raster", type=int, default=512, help="raster size in pixels (square)")
    ap.add_argument("--pixel", type=float, default=0.25, help="pixel size in metres")
    ap.add_argument("--no-agents", action="store_true", help="skip the AgentDataset timing")
    ap.add_argument("--max-agent-items", type=int, help="time at most N evenly spaced AgentDataset indices")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    args = ap.parse_args()

    src = args.zarr.resolve()
    if not (src / ".zgroup").exists():
        print(f"error: {src}: not a zarr group", file=sys.stderr)
        return 2
    result: dict = {"zarr": str(src), "config": make_cfg("box_debug", args.threshold, args.history, args.future,
                                                          args.raster, args.pixel), "results": {}}
    res = result["results"]

    with tempfile.TemporaryDirectory(prefix="l5kit-baseline-") as tmp, contextlib.redirect_stdout(sys.stderr):
        tmp = Path(tmp)
        dm = LocalDataManager(str(tmp))
        t0 = time.perf_counter()
        ds = ChunkedDataset(str(src)).open()  # mode "r"; l5kit's default LRU store cache
        res["open_s"] = round(time.perf_counter() - t0, 4)
        result["store"] = {"scenes": len(ds.scenes), "frames": len(ds.frames), "agents": len(ds.agents),
                           "tl_faces": len(ds.tl_faces)}

        cfg_box = make_cfg("box_debug", args.threshold, args.history, args.future, args.raster, args.pixel)
        box = build_rasterizer(cfg_box, dm)
        ego = EgoDataset(cfg_box, ds, box)
        frames = parse_items(args.frames, len(ego))
        result["frames"] = {"n": len(frames), "first": frames[:1], "last": frames[-1:]}

        res["ego_getitem_box_debug"] = bench(
            f"EgoDataset.__getitem__, box_debug, history {args.history}, zarr-backed",
            ego.__getitem__, frames, args.repeats, args.warmup)

        ctx = presliced_contexts(ds, frames, args.history, args.future)
        res["box_rasterize"] = bench(
            "BoxRasterizer.rasterize only (float32 H x W x 2P out), pre-sliced context, AV as selected agent",
            lambda i: box.rasterize(*ctx[i], None), frames, args.repeats, args.warmup)

        if args.map is not None:
            meta = args.meta or (src.parent / "meta.json")
            if not meta.exists():
                print(f"error: {meta}: meta.json not found (pass --meta)", file=sys.stderr)
                return 2
            shutil.copyfile(args.map, tmp / "semantic_map.pb")
            shutil.copyfile(meta, tmp / "meta.json")
            cfg_sem = make_cfg("semantic_debug", args.threshold, args.history, args.future, args.raster,
                               args.pixel)
            t0 = time.perf_counter()
            sem = build_rasterizer(cfg_sem, dm)
            res["semantic_rasterizer_init_s"] = round(time.perf_counter() - t0, 4)
            res["semantic_rasterize_cold_first_pass"] = bench(
                "SemanticRasterizer.rasterize, first pass on a fresh MapAPI (empty lru caches)",
                lambda i: sem.rasterize(*ctx[i], None), frames, 1, 0)
            res["semantic_rasterize"] = bench(
                "SemanticRasterizer.rasterize only (3-ch, float32 out), pre-sliced context, warm caches",
                lambda i: sem.rasterize(*ctx[i], None), frames, args.repeats, args.warmup)
            ego_sem = EgoDataset(cfg_sem, ds, sem)
            res["ego_getitem_semantic_debug"] = bench(
                f"EgoDataset.__getitem__, semantic_debug, zarr-backed, warm caches",
                ego_sem.__getitem__, frames, args.repeats, args.warmup)
            # py_semantic: the box channels and the semantic map in one sample, the study's input (what
            # lyftprep's track-free image holds)
            cfg_py = make_cfg("py_semantic", args.threshold, args.history, args.future, args.raster, args.pixel)
            ego_py = EgoDataset(cfg_py, ds, build_rasterizer(cfg_py, dm))
            res["ego_getitem_py_semantic"] = bench(
                "EgoDataset.__getitem__, py_semantic (boxes + semantic map), zarr-backed, warm caches",
                ego_py.__getitem__, frames, args.repeats, args.warmup)
            result["map"] = {"file": str(args.map.resolve()), "bytes": args.map.stat().st_size,
                             "meta": str(meta.resolve())}

        if not args.no_agents:
            mask_path = src / "agents_mask" / str(args.threshold)
            if mask_path.exists():
                ads_src, copied = ds, False
            else:  # l5kit would write the mask into the store: use a temporary copy
                ads_src = ChunkedDataset(str(copy_store(src, tmp / "store"))).open()
                copied = True
            old_tempdir, tempfile.tempdir = tempfile.tempdir, str(tmp)  # l5kit's mask-sync folder goes here
            try:
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    ads = AgentDataset(cfg_box, ads_src, box)
                build_s = time.perf_counter() - t0
            finally:
                tempfile.tempdir = old_tempdir
            res["agent_dataset_init"] = {
                "what": "AgentDataset(...) construction" + (
                    f", including l5kit's agents-mask computation (multiprocessing.Pool of {os.cpu_count()})"
                    if copied else ", mask read from the store"),
                "mask_computed": copied, "wall_s": round(build_s, 4), "len": len(ads),
            }
            n = len(ads)
            items = list(range(n))
            if args.max_agent_items is not None and n > args.max_agent_items:
                items = sorted(set(np.linspace(0, n - 1, args.max_agent_items).round().astype(int).tolist()))
            if items:
                res["agent_getitem_box_debug"] = bench(
                    f"AgentDataset.__getitem__, box_debug, history {args.history}, zarr-backed",
                    ads.__getitem__, items, args.repeats, args.warmup)

    result["versions"] = versions()
    result["machine"] = machine_info()
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
