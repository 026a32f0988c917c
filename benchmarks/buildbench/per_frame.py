"""Parts 1 and 2 of ``bench_build``: the per-frame build cost on the real scene (in-process, each further noise
setting, and the CLI path), side by side with l5kit's sample."""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from pathlib import Path

from benchmarks import SAMPLE_DIR, median, ratio
from benchmarks.buildbench.common import (
    _frame_spec,
    _pool_l5kit,
    _quiet,
    default_catalog_parts,
    run_l5kit,
    write_catalog,
)
from benchmarks.buildbench.scaling import run_sampled

INCREMENTAL_SETTINGS = ("idswitch-p0.01-1", "tracker-nuscenes-verbatim", "tracker-lyft-10hz")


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
