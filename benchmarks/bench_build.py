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

Timings are medians of repeated passes after a warm-up; the machine is shared and noisy (20–50 %), so l5kit and
lyftprep run back to back in alternating rounds and both wall-clock and CPU time are reported. Nothing here
asserts a timing. Prints Markdown; ``--out`` writes everything as JSON.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repo (and so `benchmarks`) importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import dataclasses
import json
import re
import shutil
import subprocess
import tempfile
import time

import yaml

import benchmarks
from benchmarks import REPO, SAMPLE_DIR, goals, median, ratio
from benchmarks.goals import judge

SCALING_SETTINGS = ("none", "idswitch-p0.01-1", "tracker-lyft-10hz")
INCREMENTAL_SETTINGS = ("idswitch-p0.01-1", "tracker-nuscenes-verbatim", "tracker-lyft-10hz")
SCALES = (1, 2, 4, 8, 16, 32, 64)
QUICK_SCALES = (1, 2, 4, 8)
# "Flat per-scene cost": the cost of one more scene does not grow with the number of scenes. Measured as the
# marginal CPU seconds per scene (all processes of the run, from getrusage, which the machine's other load
# disturbs less than wall time) over the last doubling of N (e.g. 32 -> 64), against the median marginal over the
# earlier doublings that start at N >= 4 (below that the start-up of the cluster and its workers dominates; the
# median, because a small-N marginal is a difference of two runs whose ~2-4 CPU-s of start-up varies by itself):
# flat when the ratio is at most FLAT_MARGINAL_GROWTH. The same ratio for wall time is reported beside it.
FLAT_MARGINAL_GROWTH = 1.3
FLAT_CRITERION = (
    f"the marginal CPU-s of one more scene over the last doubling of N is at most {FLAT_MARGINAL_GROWTH}× the median "
    "marginal over the earlier doublings from N ≥ 4"
)
STAGE_LINE = re.compile(r"stage (\w+): built (\d+) shard output\(s\) in ([\d.]+) worker-s")
MAP_LINE = re.compile(r"stage map_raster: .* \(([\d.]+) s\)")


# ---------------------------------------------------------------------------------------------------- helpers
def _quiet(*_args, **_kwargs) -> None:
    pass


def default_catalog_parts() -> tuple[dict, list[str]]:
    """The repo catalog's feature parameters (as YAML values) and its noise settings, expanded."""
    from lyftprep.pipeline.config import load_catalog

    cfg = load_catalog(REPO / "catalog.yaml", cache=tempfile.gettempdir())
    features = {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.features.to_dict().items()}
    return features, cfg.noise_names


def write_catalog(path: Path, cache: Path, source: str, spec: dict, features: dict, noise: list[str]) -> Path:
    doc = {
        "version": 1,
        "cache": str(cache),
        "sources": {source: spec},
        "features": features,
        "noise": {"seed": 0, "settings": list(noise)},
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _frame_spec(frames) -> str:
    frames = [int(f) for f in frames]
    if frames == list(range(frames[0], frames[-1] + 1)):
        return f"{frames[0]}-{frames[-1]}"
    return ",".join(str(f) for f in frames)


def run_l5kit(py: Path, frames: str, repeats: int, agents: bool, tmp: Path) -> dict | None:
    """One l5kit_baseline.py run (its own warm-up pass, then ``repeats`` timed passes); None on failure."""
    out = tmp / "l5kit.json"
    cmd = [str(py), str(REPO / "benchmarks" / "l5kit_baseline.py"), str(SAMPLE_DIR / "single_scene.zarr")]
    cmd += ["--frames", frames, "--repeats", str(repeats), "--warmup", "1", "--out", str(out)]
    cmd += ["--map", str(SAMPLE_DIR / "maps" / "map_a.pb"), "--meta", str(SAMPLE_DIR / "meta.json")]
    cmd += ["--max-agent-items", "100"] if agents else ["--no-agents"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0 or not out.exists():
        print(f"(l5kit round failed, rc {res.returncode}: {res.stderr.strip()[-500:]})", file=sys.stderr)
        return None
    return json.loads(out.read_text())


def _pool_l5kit(rounds: list[dict]) -> dict:
    """Median ms per item over every timed pass of every round, per l5kit measurement."""
    out: dict = {}
    for key in ("ego_getitem_box_debug", "box_rasterize", "semantic_rasterize", "ego_getitem_semantic_debug",
                "agent_getitem_box_debug"):  # fmt: skip
        walls, cpus, n = [], [], None
        for r in rounds:
            m = r["results"].get(key)
            if m:
                walls += m["wall_s_per_repeat"]
                cpus += m["cpu_s_per_repeat"]
                n = m["n_items"]
        if n:
            out[key] = {
                "what": next(r["results"][key]["what"] for r in rounds if key in r["results"]),
                "n_items": n,
                "passes": len(walls),
                "ms_per_item": 1e3 * median(walls) / n,
                "cpu_ms_per_item": 1e3 * median(cpus) / n,
                "wall_s_per_pass": walls,
            }
    init = [r["results"]["agent_dataset_init"] for r in rounds if "agent_dataset_init" in r["results"]]
    if init:
        out["agent_dataset_init"] = init[0]
    return out


# ---------------------------------------------------------------------------------------------------- 1 + 2
def _run_timed(job) -> tuple[float, float, dict]:
    from lyftprep.pipeline.stages import run_shard

    c0, t0 = time.process_time(), time.perf_counter()
    res = run_shard(job)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if res.failures:
        f = res.failures[0]
        raise SystemExit(f"error: the timed build failed at stage {f['stage']}: {f['message']}\n{f['traceback']}")
    shutil.rmtree(job.cache, ignore_errors=True)
    return wall, cpu, res.seconds


def _none_seconds(sec: dict) -> float:
    return sec["scenes"] + sec["tracks:none"] + sec["static"] + sec["identity:none"]


def _light_crops(job, cfg) -> list[tuple]:
    """(raster_from_world, light state) of every sample of a built shard: the crop a loader does per sample."""
    import numpy as np
    import polars as pl

    from lyftprep.cache import layout
    from lyftprep.cache.storage import open_cache_fs
    from lyftprep.features.geometry import invert_rigid
    from lyftprep.shards.arrays import ArrayGroupReader

    fs = open_cache_fs(job.cache)
    spec = job.shard

    def part(name: str) -> str:
        return fs.path(layout.part_key(job.source, "static", None, spec.key, spec.static_fp, name))

    rows = pl.read_parquet(part("samples.parquet"))
    features = ArrayGroupReader(part("features.zarr.zip"))
    rfb = cfg.features.raster_from_bev()
    return [
        (rfb @ invert_rigid(np.asarray(m, dtype=np.float64).reshape(3, 3)), features.read("tl_state", o)[:n].copy())
        for m, o, n in zip(rows["world_from_bev"].to_list(), rows["offset"].to_list(), rows["n_lights"].to_list())
    ]


def real_scene(tmp: Path, rounds: int, repeats: int, l5py: Path | None, agents: bool) -> dict:
    """Parts 1 and 2: per-frame cost of ``none`` vs l5kit, and each further setting's cost.

    lyftprep builds one shard of the default size: the real scene repeated 8 times (1,968 samples), so per-task
    fixed costs count as they do in a real build; l5kit's samples are the real scene's same frames.
    """
    from lyftprep.cache.storage import open_cache_fs
    from lyftprep.features.selection import sample_frames
    from lyftprep.io import open_store
    from lyftprep.maps.crop import MapRaster
    from lyftprep.maps.raster import RasterParams
    from lyftprep.maps.reader import read_meta
    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.plan import plan_build
    from lyftprep.pipeline.stages import run_shard
    from lyftprep.synth.repeat import repeat_store

    features, noise = default_catalog_parts()
    spec = {
        "store": repeat_store(SAMPLE_DIR / "single_scene.zarr", tmp / "real-x8.zarr", 8),
        "map": str(SAMPLE_DIR / "maps" / "map_a.pb"),
        "meta": str(SAMPLE_DIR / "meta.json"),
    }
    cfg = load_catalog(write_catalog(tmp / "real.yaml", tmp / "cache-timing", "real", spec, features, noise))
    plan = plan_build(cfg, open_cache_fs(cfg.cache), log=_quiet)
    (job_all,) = plan.jobs
    n = job_all.shard.n_samples
    settings = {s.name: s for s in job_all.tracks}
    # `none` first: in a task building several settings, the first identity stage computes the shared structure.
    order = (settings["none"], *(v for k, v in settings.items() if k != "none"))
    job_all = dataclasses.replace(job_all, tracks=order, identity=order)
    job_none = dataclasses.replace(job_all, tracks=(settings["none"],), identity=(settings["none"],))
    store = open_store(SAMPLE_DIR / "single_scene.zarr")
    f0, f1 = store.scene_frame_range(0)
    frames = sample_frames(f1 - f0, cfg.features) + f0

    # the map crop a loader does per sample (nearest, as SampleReader's default), from a built shard's index rows
    warm = dataclasses.replace(job_all, cache=str(tmp / "warm"))
    run_shard(warm)
    crops = _light_crops(warm, cfg)
    raster = MapRaster.build_or_open(
        spec["map"], read_meta(spec["meta"]), tmp / "maps", RasterParams(pixel_size_m=cfg.features.pixel_size_m),
        interpolation="nearest",
    )  # fmt: skip
    w, h = cfg.features.raster_size_px
    shutil.rmtree(warm.cache, ignore_errors=True)

    l5_rounds: list[dict] = []
    none_runs, all_runs, alone_runs, crop_passes = [], [], [], []
    for r in range(rounds):
        if l5py is not None:
            got = run_l5kit(l5py, _frame_spec(frames), repeats, agents and r == 0, tmp)
            if got is not None:
                l5_rounds.append(got)
        _run_timed(dataclasses.replace(job_none, cache=str(tmp / "warmup")))  # warm-up after l5kit ran
        for i in range(repeats):
            none_runs.append(_run_timed(dataclasses.replace(job_none, cache=str(tmp / f"none-{r}-{i}"))))
            all_runs.append(_run_timed(dataclasses.replace(job_all, cache=str(tmp / f"all-{r}-{i}"))))
            for name in INCREMENTAL_SETTINGS:
                job = dataclasses.replace(
                    job_all,
                    cache=str(tmp / f"alone-{name}-{r}-{i}"),
                    static=False,
                    tracks=(settings[name],),
                    identity=(settings[name],),
                )
                alone_runs.append((name, *_run_timed(job)))
        for m, tl in crops:  # warm-up: tiles decoded and cached
            raster.crop(m, tl, size_px=(w, h))
        for _ in range(repeats):
            t0 = time.perf_counter()
            for m, tl in crops:
                raster.crop(m, tl, size_px=(w, h))
            crop_passes.append(time.perf_counter() - t0)

    stage_ms = {
        k: 1e3 * median(s[k] for _, _, s in none_runs) / n for k in ("scenes", "tracks:none", "static", "identity:none")
    }
    ours = {
        "n_samples": n,
        "shard": "the real scene repeated 8 times: one shard of the default size",
        "frames": [int(frames[0]), int(frames[-1])],
        "passes": len(none_runs),
        "none_ms_per_frame": 1e3 * median(w for w, _, _ in none_runs) / n,
        "none_cpu_ms_per_frame": 1e3 * median(c for _, c, _ in none_runs) / n,
        "none_stage_ms_per_frame": stage_ms,
        "map_crop_ms_per_frame": 1e3 * median(crop_passes) / n,
        "all_settings_ms_per_frame": 1e3 * median(w for w, _, _ in all_runs) / n,
        "all_settings_count": len(job_all.tracks),
        "none_wall_s_per_pass": [w for w, _, _ in none_runs],
    }
    ours["none_plus_map_ms_per_frame"] = ours["none_ms_per_frame"] + ours["map_crop_ms_per_frame"]
    l5 = _pool_l5kit(l5_rounds) if l5_rounds else {}
    out: dict = {"lyftprep": ours, "l5kit": l5, "l5kit_rounds": len(l5_rounds), "rounds": rounds, "repeats": repeats}
    if l5_rounds:
        out["l5kit_versions"] = l5_rounds[0].get("versions")
    if l5:
        box = l5["ego_getitem_box_debug"]
        out["ratios"] = {
            "build_vs_ego_box": ratio(box["ms_per_item"], ours["none_ms_per_frame"]),
            "build_vs_ego_box_cpu": ratio(box["cpu_ms_per_item"], ours["none_cpu_ms_per_frame"]),
            "static_stage_vs_box_rasterize": ratio(l5["box_rasterize"]["ms_per_item"], stage_ms["static"]),
        }
        if "semantic_rasterize" in l5:
            out["ratios"]["build_plus_map_vs_ego_box_plus_semantic"] = ratio(
                box["ms_per_item"] + l5["semantic_rasterize"]["ms_per_item"], ours["none_plus_map_ms_per_frame"]
            )
    # part 2: each further setting
    none_in_all = median(_none_seconds(s) for _, _, s in all_runs)
    none_alone = median(_none_seconds(s) for _, _, s in none_runs)
    rows = []
    for s in job_all.tracks[1:]:
        tr = median(x[f"tracks:{s.name}"] for _, _, x in all_runs)
        idn = median(x[f"identity:{s.name}"] for _, _, x in all_runs)
        row = {
            "setting": s.name,
            "kind": s.kind,
            "tracks_ms_per_frame": 1e3 * tr / n,
            "identity_ms_per_frame": 1e3 * idn / n,
            "fraction_of_none": (tr + idn) / none_in_all,
        }
        alone = [x for name, _, _, x in alone_runs if name == s.name]
        if alone:
            a = median(x["scenes"] + x[f"tracks:{s.name}"] + x[f"identity:{s.name}"] for x in alone)
            row["alone_ms_per_frame"] = 1e3 * a / n
            row["alone_fraction_of_none"] = a / none_alone
        rows.append(row)
    out["noise"] = {
        "none_ms_per_frame_in_all_task": 1e3 * none_in_all / n,
        "settings": rows,
        "all_vs_none_cpu": median(c for _, c, _ in all_runs) / median(c for _, c, _ in none_runs),
    }
    return out


# ---------------------------------------------------------------------------------------------------- 1b: CLI path
# Both sizes span at least two shards (8 scenes each), so both runs start every embedded worker and the start-up
# cancels out of the marginal (at 4 scenes a single shard would start one worker of two).
CLI_SCALES = (16, 48)


def cli_path(tmp: Path, rounds: int, worker_counts: tuple[int, ...] = (2, 1)) -> dict:
    """``lyftprep build --noise none`` as users run it: fresh processes, the real scene repeated 16× and 48×
    (shards of the default size), marginal CPU (user + system of the whole process tree) per frame between the
    two sizes, so start-up (interpreter, imports, cluster, map raster) cancels out."""
    from lyftprep.synth.repeat import repeat_store

    features, _ = default_catalog_parts()
    frames = {}
    catalogs = {}
    for n in CLI_SCALES:
        spec = {
            "store": repeat_store(SAMPLE_DIR / "single_scene.zarr", tmp / f"real-x{n}.zarr", n),
            "map": str(SAMPLE_DIR / "maps" / "map_a.pb"),
            "meta": str(SAMPLE_DIR / "meta.json"),
        }
        catalogs[n] = write_catalog(tmp / f"cli-{n}.yaml", tmp / f"cache-cli-{n}", "real", spec, features, ["none"])
        frames[n] = 246 * n
    runs: dict[str, list[dict]] = {}
    for _ in range(rounds):
        for w in worker_counts:
            for n in CLI_SCALES:  # interleaved, so a noisy spell hits every size alike
                shutil.rmtree(tmp / f"cache-cli-{n}", ignore_errors=True)
                usage: dict = {}
                cmd = [sys.executable, "-m", "lyftprep", "build", "--catalog", str(catalogs[n]), "--workers", str(w),
                       "--no-progress"]  # fmt: skip
                t0 = time.perf_counter()
                rc, _, cpu = run_sampled(cmd, usage=usage, log=str(tmp / "cli.log"))
                if rc != 0:
                    raise SystemExit(f"error: {' '.join(cmd)} failed:\n{(tmp / 'cli.log').read_text()[-2000:]}")
                runs.setdefault(f"{n}:{w}", []).append({"cpu_s": cpu, "wall_s": time.perf_counter() - t0, **usage})
    a, b = CLI_SCALES
    out: dict = {"scales": list(CLI_SCALES), "rounds": rounds, "runs": runs, "workers": {}}
    for w in worker_counts:
        lo, hi = runs[f"{a}:{w}"], runs[f"{b}:{w}"]
        d = frames[b] - frames[a]
        out["workers"][str(w)] = {
            "marginal_cpu_ms_per_frame": 1e3 * (median(r["cpu_s"] for r in hi) - median(r["cpu_s"] for r in lo)) / d,
            "marginal_sys_ms_per_frame": 1e3 * (median(r["sys_s"] for r in hi) - median(r["sys_s"] for r in lo)) / d,
            "wall_s": {str(a): median(r["wall_s"] for r in lo), str(b): median(r["wall_s"] for r in hi)},
        }
    return out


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


# ---------------------------------------------------------------------------------------------------- 4: scaling
def _driver(catalog: str, workers: int, out: str) -> None:
    """One scaling run in a fresh process (``python -c``, so Dask's spawned workers re-import nothing of ours)."""
    import resource

    from lyftprep.pipeline.config import load_catalog
    from lyftprep.pipeline.runner import run_build

    lines: list[str] = []
    cfg = load_catalog(catalog)
    t0 = time.perf_counter()
    rep = run_build(cfg, workers=workers, progress=False, log=lines.append)
    wall = time.perf_counter() - t0
    stages = {m.group(1): float(m.group(3)) for m in map(STAGE_LINE.search, lines) if m}
    maps = [float(m.group(1)) for m in map(MAP_LINE.search, lines) if m]
    result = {
        "wall_s": wall,
        "ran": dict(rep.ran),
        "failures": len(rep.failures),
        "stage_worker_s": stages,
        "map_raster_s": sum(maps),
        "maxrss_self_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "maxrss_children_bytes": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,
    }
    Path(out).write_text(json.dumps(result))


def _vm_hwm(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def run_sampled(
    cmd: list[str], interval_s: float = 0.05, log: str | None = None, usage: dict | None = None
) -> tuple[int, dict[int, dict], float]:
    """Run ``cmd``, sampling the peak RSS (VmHWM) of it and every descendant; returns (rc, pid -> peak info, CPU
    seconds of the whole process tree). ``log``: a file that receives its stdout and stderr; ``usage``: filled
    with the tree's user and system seconds."""
    import resource

    import psutil

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    sink = open(log, "w") if log else None  # closed below, after the process ends
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        stdout=sink or subprocess.DEVNULL,
        stderr=sink or subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    peaks: dict[int, dict] = {}
    root = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            procs = [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            procs = []
        for p in procs:
            hwm = _vm_hwm(p.pid)
            if hwm is None:
                continue
            info = peaks.get(p.pid)
            if info is None:
                try:
                    cmdline = " ".join(p.cmdline())
                except psutil.Error:
                    continue
                kind = "driver" if p.pid == proc.pid else "worker" if "spawn_main" in cmdline else "other"
                info = peaks[p.pid] = {"kind": kind, "peak_rss_bytes": 0}
            info["peak_rss_bytes"] = max(info["peak_rss_bytes"], hwm)
        time.sleep(interval_s)
    err = proc.stderr.read() if proc.stderr else ""
    if sink is not None:
        sink.close()
        err = Path(log).read_text()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(f"(scaling run failed, rc {proc.returncode}: {err.strip()[-800:]})", file=sys.stderr)
    # the driver and every descendant it waited for (its Dask workers), user + system
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if usage is not None:
        usage.update(user_s=after.ru_utime - before.ru_utime, sys_s=after.ru_stime - before.ru_stime)
    return proc.returncode, peaks, cpu_s


def scaling(tmp: Path, scales: tuple[int, ...], worker_counts: tuple[int, ...]) -> dict:
    from lyftprep.io import open_store
    from lyftprep.synth import generate_dataset

    features, _ = default_catalog_parts()
    n_max = max(scales)
    t0 = time.perf_counter()
    paths = generate_dataset(tmp / "synthetic", n_scenes=n_max, seed=0, n_frames=248, workers=os.cpu_count() or 1)
    gen_s = time.perf_counter() - t0
    store = open_store(paths["scenes"])
    agent_rows = {}
    for n in scales:
        f1 = int(store.scenes["frame_index_interval"][n - 1][1])
        agent_rows[n] = int(store.read_frames(f1 - 1, f1)["agent_index_interval"][0][1])
    spec = {"store": str(paths["scenes"]), "map": str(paths["map"]), "meta": str(paths["meta"])}
    runs = []
    for n in scales:
        for w in worker_counts:  # interleaved, so a noisy spell hits both worker counts alike
            cache = tmp / f"cache-scale-{n}-{w}"
            cat = write_catalog(
                tmp / f"scale-{n}-{w}.yaml", cache, "synthetic", {**spec, "max_scenes": n}, features,
                list(SCALING_SETTINGS),
            )  # fmt: skip
            out = tmp / f"scale-{n}-{w}.json"
            code = f"from benchmarks.bench_build import _driver; _driver({str(cat)!r}, {w}, {str(out)!r})"
            load = os.getloadavg()[0]
            rc, peaks, cpu_s = run_sampled([sys.executable, "-c", code])
            shutil.rmtree(cache, ignore_errors=True)
            if rc != 0 or not out.exists():
                runs.append({"scenes": n, "workers": w, "failed": True})
                continue
            r = json.loads(out.read_text())
            worker_peaks = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "worker"]
            driver_peak = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "driver"]
            stage_s = sum(r["stage_worker_s"].values())
            runs.append(
                {
                    "scenes": n,
                    "workers": w,
                    "samples": n * 246,
                    "agent_rows": agent_rows[n],
                    "wall_s": r["wall_s"],
                    "cpu_s": cpu_s,
                    "wall_s_per_scene": r["wall_s"] / n,
                    "cpu_s_per_scene": cpu_s / n,
                    "worker_s_per_scene": stage_s / n,
                    "map_raster_s": r["map_raster_s"],
                    "stage_worker_s": r["stage_worker_s"],
                    "ran": r["ran"],
                    "failures": r["failures"],
                    "worker_peak_rss_bytes": worker_peaks,
                    "driver_peak_rss_bytes": driver_peak[0] if driver_peak else None,
                    "rusage_children_maxrss_bytes": r["maxrss_children_bytes"],
                    "rusage_driver_maxrss_bytes": r["maxrss_self_bytes"],
                    "loadavg_1min_before": load,
                }
            )
    flat = flatness(runs, worker_counts)
    speedup = {}
    for n in scales:
        by_w = {r["workers"]: r for r in runs if r["scenes"] == n and not r.get("failed")}
        if 1 in by_w and 2 in by_w:
            speedup[str(n)] = by_w[1]["wall_s"] / by_w[2]["wall_s"]
    return {
        "settings": list(SCALING_SETTINGS),
        "frames_per_scene": 248,
        "generate_s": gen_s,
        "runs": runs,
        "flat": flat,
        "speedup_2_vs_1": speedup,
        "criterion": FLAT_CRITERION,
    }


def flatness(runs: list[dict], worker_counts) -> dict:
    """Per worker count: the marginal cost of one more scene over each doubling of N, and the flatness verdict."""
    flat = {}
    for w in worker_counts:
        ok = {r["scenes"]: r for r in runs if r["workers"] == int(w) and not r.get("failed")}
        steps = list(zip(sorted(ok), sorted(ok)[1:]))
        if len(steps) < 2:
            continue  # one doubling: nothing to compare it with

        def marginal(d, key, ok=ok):
            return (ok[d[1]][key] - ok[d[0]][key]) / (d[1] - d[0])

        earlier = [d for d in steps[:-1] if d[0] >= 4] or steps[:-1]
        cpu_ref = median(marginal(d, "cpu_s") for d in earlier)
        wall_ref = median(marginal(d, "wall_s") for d in earlier)
        cpu_last, wall_last = marginal(steps[-1], "cpu_s"), marginal(steps[-1], "wall_s")
        flat[str(w)] = {
            "doublings": [list(d) for d in steps],
            "cpu_marginal_s_per_scene": [marginal(d, "cpu_s") for d in steps],
            "wall_marginal_s_per_scene": [marginal(d, "wall_s") for d in steps],
            "reference": [list(d) for d in earlier],
            "cpu_growth": ratio(cpu_last, cpu_ref),
            "wall_growth": ratio(wall_last, wall_ref),
            "flat": cpu_ref > 0 and cpu_last <= FLAT_MARGINAL_GROWTH * cpu_ref,
        }
    return flat


def refresh(res: dict) -> dict:
    """Re-derive the verdicts of saved results with this code (``benchmarks.run --render``), measuring nothing."""
    sc = res.get("scaling")
    if sc and sc.get("runs"):
        workers = sorted({r["workers"] for r in sc["runs"]})
        sc["flat"], sc["criterion"] = flatness(sc["runs"], workers), FLAT_CRITERION
    res["targets"] = targets(res)
    return res


# ---------------------------------------------------------------------------------------------------- report
def _f(v, fmt: str = ".2f", unit: str = "") -> str:
    return "–" if v is None else f"{format(v, fmt)}{unit}"


def _x(v) -> str:
    return "–" if v is None else f"{v:.1f}×"


def _met(ok: bool | None) -> str:
    return "not measured" if ok is None else ("**met**" if ok else "**not met**")


def markdown(res: dict) -> str:
    out: list[str] = []
    real = res.get("real")
    if real:
        o, l5, ra = real["lyftprep"], real.get("l5kit", {}), real.get("ratios", {})
        out += [
            "### Build cost per frame, real scene (one core)",
            "",
            f"{o['n_samples']} samples (frames {o['frames'][0]}–{o['frames'][1]}), 512² at 0.25 m/px, P = 11, "
            f"H = 50; {real['rounds']} alternating rounds of l5kit then lyftprep, {real['repeats']} timed passes "
            "each after a warm-up; medians of all passes.",
            "",
            "| what | lyftprep ms/frame | l5kit ms/frame | l5kit ÷ lyftprep |",
            "|---|---:|---:|---:|",
        ]
        box = l5.get("ego_getitem_box_debug")
        out.append(
            "| **all three models' inputs + targets, `none`, computed and written** vs `EgoDataset.__getitem__` "
            f"(box_debug) | {o['none_ms_per_frame']:.2f} | {_f(box and box['ms_per_item'])} | "
            f"**{_x(ra.get('build_vs_ego_box'))}** |"
        )
        out.append(
            f"| same, CPU time | {o['none_cpu_ms_per_frame']:.2f} | {_f(box and box['cpu_ms_per_item'])} | "
            f"{_x(ra.get('build_vs_ego_box_cpu'))} |"
        )
        st = o["none_stage_ms_per_frame"]
        br = l5.get("box_rasterize")
        out.append(
            f"| static stage only (label rasters, targets, agents; written) vs `BoxRasterizer.rasterize` | "
            f"{st['static']:.2f} | {_f(br and br['ms_per_item'])} | {_x(ra.get('static_stage_vs_box_rasterize'))} |"
        )
        sem = l5.get("semantic_rasterize")
        out.append(
            f"| with the map: build + load-time map crop (nearest, {o['map_crop_ms_per_frame']:.2f}) vs box sample "
            f"+ `SemanticRasterizer.rasterize` ({_f(sem and sem['ms_per_item'])}) | "
            f"{o['none_plus_map_ms_per_frame']:.2f} | "
            f"{_f(box and sem and box['ms_per_item'] + sem['ms_per_item'])} | "
            f"{_x(ra.get('build_plus_map_vs_ego_box_plus_semantic'))} |"
        )
        es = l5.get("ego_getitem_semantic_debug")
        if es:
            out.append(f"| (l5kit `EgoDataset.__getitem__`, semantic_debug, map only) | | {es['ms_per_item']:.2f} | |")
        ag = l5.get("agent_getitem_box_debug")
        if ag:
            out.append(
                f"| (l5kit `AgentDataset.__getitem__`, box_debug, one agent per item, {ag['n_items']} items) | | "
                f"{ag['ms_per_item']:.2f} | |"
            )
        out.append(
            f"| all {o['all_settings_count']} settings of `catalog.yaml` in one task | "
            f"{o['all_settings_ms_per_frame']:.2f} | | |"
        )
        out += [
            "",
            f"lyftprep's `none` build per frame by stage: scene read {st['scenes']:.3f}, "
            f"tracks {st['tracks:none']:.3f},"
            f" static {st['static']:.2f}, identity {st['identity:none']:.2f} ms.",
        ]
        if not l5:
            out += ["", f"({res.get('l5kit_note', 'l5kit rows skipped')})"]
        nz = real["noise"]
        out += [
            "",
            "### Each further noise setting, as a fraction of the first (`none`), real scene",
            "",
            f"In a task building all settings (`none` = {nz['none_ms_per_frame_in_all_task']:.2f} ms/frame there; the "
            "sample structure is computed once and shared); *alone* = a task building only that setting (scene read "
            "and structure included), as when one setting is added later.",
            "",
            "| setting | tracks ms/frame | identity ms/frame | fraction of `none` | alone ms/frame | alone fraction |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for s in nz["settings"]:
            out.append(
                f"| {s['setting']} | {s['tracks_ms_per_frame']:.3f} | {s['identity_ms_per_frame']:.3f} | "
                f"{100 * s['fraction_of_none']:.1f} % | {_f(s.get('alone_ms_per_frame'), '.3f')} | "
                f"{_f(s.get('alone_fraction_of_none') and 100 * s['alone_fraction_of_none'], '.1f', ' %')} |"
            )
    cl = res.get("cli")
    if cl and real:
        o, l5 = real["lyftprep"], real.get("l5kit", {})
        box = l5.get("ego_getitem_box_debug")
        a, b = cl["scales"]
        out += [
            "",
            "### The CLI path, as users run it",
            "",
            f"`lyftprep build --noise none` in a fresh process per run (embedded Dask cluster), the real scene "
            f"repeated {a}× and {b}× (shards of the default size); marginal CPU per frame = (CPU of the {b}× run "
            f"− CPU of the {a}× run) ÷ the {246 * (b - a)} frames between them, user + system of the whole process "
            f"tree (driver and workers), so start-up cancels out; medians of {cl['rounds']} interleaved rounds.",
            "",
            "| path | CPU ms/frame | of which system | ÷ in-process | l5kit box-only ÷ this (CPU) |",
            "|---|---:|---:|---:|---:|",
            f"| in-process (`run_shard`, one shard of the default size) | {o['none_cpu_ms_per_frame']:.2f} | | 1.00× | "
            f"{_x(ratio(box and box['cpu_ms_per_item'], o['none_cpu_ms_per_frame']))} |",
        ]
        for w, c in cl["workers"].items():
            out.append(
                f"| **`lyftprep build`, {w} worker(s)** | **{c['marginal_cpu_ms_per_frame']:.2f}** | "
                f"{c['marginal_sys_ms_per_frame']:.2f} | "
                f"{_x(ratio(c['marginal_cpu_ms_per_frame'], o['none_cpu_ms_per_frame']))} | "
                f"**{_x(ratio(box and box['cpu_ms_per_item'], c['marginal_cpu_ms_per_frame']))}** |"
            )
        if box:
            out.append(
                f"| l5kit `EgoDataset.__getitem__` (box_debug), one thread | {box['cpu_ms_per_item']:.2f} | | | |"
            )
        nz = real["noise"]
        out += ["", f"All {o['all_settings_count']} settings of `catalog.yaml` in one task: "
                f"**{nz['all_vs_none_cpu']:.2f}×** the CPU of `none` alone (in-process, the same shard)."]  # fmt: skip
    by = res.get("bytes")
    if by:
        out += ["", "### Bytes", ""]
        names = [k for k in ("real", "sample") if k in by]
        label = {"real": "real scene", "sample": "default 8-scene synthetic sample"}
        out += [
            "| | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
            "| samples | " + " | ".join(str(by[k]["n_samples"]) for k in names) + " |",
            "| noise settings built | " + " | ".join(str(by[k]["n_settings"]) for k in names) + " |",
            f"| **one sample, `none`: all inputs + targets (static + tracks + identity + indices; target ≤ "
            f"{goals.NONE_SAMPLE_BYTES / 1e3:.0f} kB)** | "
            + " | ".join(f"**{by[k]['none_sample_bytes'] / 1e3:.1f} kB**" for k in names)
            + " |",
            "| **each further setting, per sample (max over settings; target ≤ "
            f"{goals.EXTRA_SETTING_BYTES / 1e3:.0f} kB)** | "
            + " | ".join(f"**{by[k]['extra_setting_max_bytes_per_sample'] / 1e3:.2f} kB**" for k in names)
            + " |",
            "| global map raster (once per map) | "
            + " | ".join(f"{by[k]['map_raster_bytes'] / 1e6:.2f} MB" for k in names)
            + " |",
            "| whole cache (all settings, indices, map raster) | "
            + " | ".join(f"{by[k]['cache_bytes'] / 1e6:.2f} MB" for k in names)
            + " |",
            "| raw zarr (chunk files) | " + " | ".join(f"{by[k]['raw_zarr_bytes'] / 1e6:.3f} MB" for k in names) + " |",
            "| raw zarr per sample (for comparison) | "
            + " | ".join(f"{by[k]['raw_zarr_bytes'] / by[k]['n_samples'] / 1e3:.2f} kB" for k in names)
            + " |",
            "| **cache ÷ raw** | " + " | ".join(f"**{by[k]['cache_vs_raw']:.1f}×**" for k in names) + " |",
            "",
            "Per sample per field, `none` (bytes; each array's zarr shard inside its group's zip, Parquet tables "
            "whole):",
            "",
            "| field | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        rows: dict[str, dict[str, float]] = {}
        for k in names:
            b, n = by[k], by[k]["n_samples"]
            for f, v in b["static_fields"].items():
                rows.setdefault(f"static/{f}", {})[k] = v / n
            for f, v in b["settings"]["none"]["fields"].items():
                rows.setdefault(f"{f} (none)", {})[k] = v / n
            for f, v in b["index_fields"].items():
                rows.setdefault(f"index/{f}", {})[k] = v / n
        for f, vals in rows.items():
            out.append(f"| {f} | " + " | ".join(_f(vals.get(k), ",.0f") for k in names) + " |")
        out += [
            "",
            "Each further setting, bytes per sample (tracks table + identity arrays + its agents index):",
            "",
            "| setting | " + " | ".join(label[k] for k in names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        settings = sorted({s for k in names for s in by[k]["extra_setting_bytes_per_sample"]})
        for s in settings:
            out.append(
                f"| {s} | "
                + " | ".join(_f(by[k]["extra_setting_bytes_per_sample"].get(s), ",.0f") for k in names)
                + " |"
            )
    sc = res.get("scaling")
    if sc:
        out += [
            "",
            "### Scaling with scenes and workers (synthetic, 248 frames per scene)",
            "",
            f"`run_build` of the first N scenes of one 64-scene synthetic dataset, noise settings "
            f"{', '.join(f'`{s}`' for s in sc['settings'])}, fresh process and cache per run (wall includes the "
            "embedded cluster's start, planning, the map raster and the indices). Worker-s = the stages' own "
            "seconds summed over tasks; map s = the one-off global map raster inside the wall. Peak RSS: the "
            "kernel's high-water mark (VmHWM) of each worker process and of the driver, sampled every 50 ms.",
            "",
            "| scenes | workers | agent rows | wall s | of which map s | wall s/scene | CPU s/scene | worker-s/scene |"
            " peak RSS per worker MB | driver peak RSS MB |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in sc["runs"]:
            if r.get("failed"):
                out.append(f"| {r['scenes']} | {r['workers']} | failed | | | | | | | |")
                continue
            peaks = "/".join(f"{p / 2**20:.0f}" for p in sorted(r["worker_peak_rss_bytes"]))
            out.append(
                f"| {r['scenes']} | {r['workers']} | {r['agent_rows']:,} | {r['wall_s']:.1f} | "
                f"{r['map_raster_s']:.1f} | "
                f"{r['wall_s_per_scene']:.2f} | {r['cpu_s_per_scene']:.2f} | {r['worker_s_per_scene']:.2f} | "
                f"{peaks} | "
                f"{_f(r['driver_peak_rss_bytes'] and r['driver_peak_rss_bytes'] / 2**20, '.0f')} |"
            )
        loads = [r["loadavg_1min_before"] for r in sc["runs"] if "loadavg_1min_before" in r]
        if loads:
            out += [
                "",
                f"Machine load (1-min load average before each run, {os.cpu_count()} cores): {min(loads):.1f}–"
                f"{max(loads):.1f}. Other sessions' work shares these cores, so a second worker only helps as far "
                "as a core is free.",
            ]
        out += ["", f"Flat per-scene cost ({sc['criterion']}):", ""]
        for w, f in sc["flat"].items():
            cells = ", ".join(
                f"{a}→{b}: {c:.2f} ({wl:.2f})"
                for (a, b), c, wl in zip(f["doublings"], f["cpu_marginal_s_per_scene"], f["wall_marginal_s_per_scene"])
            )
            out.append(
                f"- {w} worker(s), one more scene costs CPU-s (wall s): {cells}; last ÷ median of the earlier: "
                f"{_f(f['cpu_growth'])}× CPU ({_f(f['wall_growth'])}× wall) → {_met(f['flat'])}"
            )
        if sc["speedup_2_vs_1"]:
            sp = ", ".join(f"N = {n}: {v:.2f}×" for n, v in sc["speedup_2_vs_1"].items())
            out.append(f"- 2 workers vs 1 (wall): {sp}")
    return "\n".join(out)


def targets(res: dict) -> list[dict]:
    """This script's targets, each with its measured value and whether it is met (None: not measured)."""
    out = []
    ra = (res.get("real") or {}).get("ratios", {})
    v = ra.get("build_vs_ego_box")
    out.append(
        {"issue": 4, "target": "build (compute + write, all three models' inputs + targets) ≥ 4× faster than "
         "l5kit's box-only `EgoDataset.__getitem__`, one core", "value": _x(v),
         "met": judge(v, goals.BUILD_VS_L5KIT)}
    )  # fmt: skip
    real, cl = res.get("real") or {}, res.get("cli")
    box = real.get("l5kit", {}).get("ego_getitem_box_debug")
    if real and cl:
        inproc = real["lyftprep"]["none_cpu_ms_per_frame"]
        two = cl["workers"].get("2") or next(iter(cl["workers"].values()))
        r = ratio(two["marginal_cpu_ms_per_frame"], inproc)
        out.append({"issue": 12, "target": "CLI marginal CPU per frame ≤ 1.15× the in-process figure",
                    "value": f"{two['marginal_cpu_ms_per_frame']:.2f} vs {inproc:.2f} ms: {_x(r)}",
                    "met": judge(r, goals.CLI_VS_IN_PROCESS, at_least=False)})  # fmt: skip
        v = ratio(box and box["cpu_ms_per_item"], two["marginal_cpu_ms_per_frame"])
        out.append({"issue": 12, "target": "`none` via the CLI ≥ 6× l5kit's box-only sample per frame (CPU)",
                    "value": _x(v), "met": judge(v, goals.CLI_VS_L5KIT)})  # fmt: skip
    if real:
        v = real["noise"]["all_vs_none_cpu"]
        out.append({"issue": 12, "target": "the default catalog's 14 settings ≤ 2× the cost of `none` alone",
                    "value": f"{v:.2f}×", "met": judge(v, goals.ALL_SETTINGS_VS_NONE, at_least=False)})  # fmt: skip
    for k, label in (("real", "real scene"), ("sample", "8-scene synthetic sample")):
        b = (res.get("bytes") or {}).get(k)
        if not b:
            continue
        out.append(
            {"issue": 4, "target": f"one `none` sample ≤ {goals.NONE_SAMPLE_BYTES / 1e3:.0f} kB on disk ({label})",
             "value": f"{b['none_sample_bytes'] / 1e3:.1f} kB",
             "met": judge(b["none_sample_bytes"], goals.NONE_SAMPLE_BYTES, at_least=False)}
        )  # fmt: skip
        m = b["extra_setting_max_bytes_per_sample"]
        out.append(
            {"issue": 4, "target": f"each further noise setting ≤ {goals.EXTRA_SETTING_BYTES / 1e3:.0f} kB per sample "
             f"({label}, max of {b['n_settings'] - 1})", "value": f"{m / 1e3:.2f} kB",
             "met": judge(m, goals.EXTRA_SETTING_BYTES, at_least=False)}
        )  # fmt: skip
    for k, label in (("real", "real scene"), ("sample", "8-scene synthetic sample")):
        b = (res.get("bytes") or {}).get(k)
        if b:
            out.append(
                {"issue": 6, "target": f"cache smaller than the raw data (PEERS.md pain point 2; {label}, all "
                 f"{b['n_settings']} settings, map raster included)", "value": f"{b['cache_vs_raw']:.1f}× the raw "
                 f"zarr", "met": judge(b["cache_vs_raw"], goals.CACHE_VS_RAW, at_least=False)}
            )  # fmt: skip
    sc = res.get("scaling")
    if sc and sc["flat"]:
        vals = "; ".join(
            f"{w} worker(s): one more scene {f['cpu_marginal_s_per_scene'][-1]:.2f} CPU-s at N = "
            f"{f['doublings'][-1][0]}→{f['doublings'][-1][1]}, {_f(f['cpu_growth'])}× the earlier doublings' median "
            f"(wall {_f(f['wall_growth'])}×)"
            for w, f in sc["flat"].items()
        )
        out.append(
            {"issue": 6, "target": f"flat per-scene build cost, 1 → {max(r['scenes'] for r in sc['runs'])} scenes, "
             "1 and 2 workers", "value": vals,
             "met": goals.MET if all(f["flat"] for f in sc["flat"].values()) else goals.MISSED}
        )  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--quick", action="store_true", help="1 round, 2 passes, scales 1–8: a few minutes")
    ap.add_argument("--rounds", type=int, help="alternating l5kit/lyftprep rounds (default 3; quick 1)")
    ap.add_argument("--repeats", type=int, help="timed passes per round (default 3; quick 2)")
    ap.add_argument("--scales", help="scene counts of the scaling runs (default 1,2,4,8,16,32,64; quick 1,2,4,8)")
    ap.add_argument("--workers", default="1,2", help="embedded worker counts of the scaling runs")
    ap.add_argument("--skip-l5kit", action="store_true")
    ap.add_argument("--skip-scaling", action="store_true")
    ap.add_argument("--skip-bytes", action="store_true")
    args = ap.parse_args(argv)
    rounds = args.rounds or (1 if args.quick else 3)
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
            res["cli"] = cli_path(tmp / "cli", rounds)
            print(f"(CLI path: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        if not args.skip_bytes:
            t0 = time.perf_counter()
            (tmp / "bytes").mkdir()
            res["bytes"] = cache_bytes(tmp / "bytes", real=have_real)
            print(f"(bytes: {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        if not args.skip_scaling:
            t0 = time.perf_counter()
            (tmp / "scaling").mkdir()
            res["scaling"] = scaling(tmp / "scaling", scales, worker_counts)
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
