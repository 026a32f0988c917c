"""Parts 1 and 2 of ``bench_build``: the per-frame build cost on the real scene (in-process, each further noise
setting, and the CLI path), side by side with l5kit's sample."""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from pathlib import Path

from benchmarks import SAMPLE_DIR, goals, median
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

    # per round: l5kit's passes (None when its round failed), then lyftprep's; each list is per round, per pass
    l5_by_round: list[dict | None] = []
    none_by_round: list[list] = []
    all_by_round: list[list] = []
    alone_by_round: list[dict[str, list]] = []
    crop_by_round: list[list[float]] = []
    for r in range(rounds):
        l5_by_round.append(
            run_l5kit(l5py, _frame_spec(frames), repeats, agents and r == 0, tmp) if l5py is not None else None
        )
        _run_timed(dataclasses.replace(job_none, cache=str(tmp / "warmup")))  # warm-up after l5kit ran
        none_by_round.append([])
        all_by_round.append([])
        alone_by_round.append({name: [] for name in INCREMENTAL_SETTINGS})
        for i in range(repeats):
            none_by_round[r].append(_run_timed(dataclasses.replace(job_none, cache=str(tmp / f"none-{r}-{i}"))))
            all_by_round[r].append(_run_timed(dataclasses.replace(job_all, cache=str(tmp / f"all-{r}-{i}"))))
            for name in INCREMENTAL_SETTINGS:
                job = dataclasses.replace(
                    job_all,
                    cache=str(tmp / f"alone-{name}-{r}-{i}"),
                    static=False,
                    tracks=(settings[name],),
                    identity=(settings[name],),
                )
                alone_by_round[r][name].append(_run_timed(job)[2])
        for m, tl in crops:  # warm-up: tiles decoded and cached
            raster.crop(m, tl, size_px=(w, h))
        crop_by_round.append([])
        for _ in range(repeats):
            t0 = time.perf_counter()
            for m, tl in crops:
                raster.crop(m, tl, size_px=(w, h))
            crop_by_round[r].append(time.perf_counter() - t0)
    none_runs = [x for rnd in none_by_round for x in rnd]
    all_runs = [x for rnd in all_by_round for x in rnd]
    crop_passes = [x for rnd in crop_by_round for x in rnd]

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
        "none_wall_s_per_round": [[w for w, _, _ in rnd] for rnd in none_by_round],
    }
    ours["none_plus_map_ms_per_frame"] = ours["none_ms_per_frame"] + ours["map_crop_ms_per_frame"]
    l5_rounds = [x for x in l5_by_round if x is not None]
    l5 = _pool_l5kit(l5_rounds) if l5_rounds else {}
    out: dict = {"lyftprep": ours, "l5kit": l5, "l5kit_rounds": len(l5_rounds), "rounds": rounds, "repeats": repeats}
    if l5_rounds:
        out["l5kit_versions"] = l5_rounds[0].get("versions")
    if l5:
        passes = _ratio_passes(l5_by_round, none_by_round, crop_by_round, n)
        out["ratio_passes"] = passes
        out["ratio_spreads"] = {k: goals.spread(v) for k, v in passes.items()}
        out["ratios"] = {k: s["median"] for k, s in out["ratio_spreads"].items() if s}
    # part 2: each further setting, as a fraction of `none`: one value per pass (the same task's `none` for the
    # in-task fraction; the `none` task of the same round and pass for *alone*)
    rows = []
    for s in job_all.tracks[1:]:
        tr = median(x[f"tracks:{s.name}"] for _, _, x in all_runs)
        idn = median(x[f"identity:{s.name}"] for _, _, x in all_runs)
        fractions = [(x[f"tracks:{s.name}"] + x[f"identity:{s.name}"]) / _none_seconds(x) for _, _, x in all_runs]
        row = {
            "setting": s.name,
            "kind": s.kind,
            "tracks_ms_per_frame": 1e3 * tr / n,
            "identity_ms_per_frame": 1e3 * idn / n,
            "fraction_of_none": median(fractions),
            "fraction_of_none_spread": goals.spread(fractions),
        }
        if s.name in INCREMENTAL_SETTINGS:
            alone = [[x["scenes"] + x[f"tracks:{s.name}"] + x[f"identity:{s.name}"] for x in rnd[s.name]]
                     for rnd in alone_by_round]  # fmt: skip
            nones = [[_none_seconds(x) for _, _, x in rnd] for rnd in none_by_round]
            alone_fr = goals.paired_ratios(alone, nones)
            row["alone_ms_per_frame"] = 1e3 * median(x for rnd in alone for x in rnd) / n
            row["alone_fraction_of_none"] = median(alone_fr)
            row["alone_fraction_of_none_spread"] = goals.spread(alone_fr)
        rows.append(row)
    all_vs_none = goals.paired_ratios([[c for _, c, _ in rnd] for rnd in all_by_round],
                                      [[c for _, c, _ in rnd] for rnd in none_by_round])  # fmt: skip
    out["noise"] = {
        "none_ms_per_frame_in_all_task": 1e3 * median(_none_seconds(s) for _, _, s in all_runs) / n,
        "settings": rows,
        "all_vs_none_cpu": median(all_vs_none),
        "all_vs_none_cpu_passes": all_vs_none,
        "all_vs_none_cpu_spread": goals.spread(all_vs_none),
    }
    return out


def _ratio_passes(l5_by_round: list, none_by_round: list, crop_by_round: list, n: int) -> dict[str, list[float]]:
    """l5kit ÷ lyftprep per frame, one ratio per pass: pass *i* of each side in one round (``goals.paired_ratios``)."""

    def l5(key: str, field: str = "wall_s_per_repeat") -> list[list[float] | None]:
        out = []
        for rnd in l5_by_round:
            m = (rnd or {}).get("results", {}).get(key)
            out.append([1e3 * x / m["n_items"] for x in m[field]] if m else [])
        return out

    def ours(fn) -> list[list[float]]:
        return [[1e3 * fn(run) / n for run in rnd] for rnd in none_by_round]

    box, box_cpu, sem = (
        l5("ego_getitem_box_debug"),
        l5("ego_getitem_box_debug", "cpu_s_per_repeat"),
        l5("semantic_rasterize"),
    )
    wall, cpu = ours(lambda x: x[0]), ours(lambda x: x[1])
    crop = [[1e3 * c / n for c in rnd] for rnd in crop_by_round]
    passes = {
        "build_vs_ego_box": goals.paired_ratios(box, wall),
        "build_vs_ego_box_cpu": goals.paired_ratios(box_cpu, cpu),
        "static_stage_vs_box_rasterize": goals.paired_ratios(l5("box_rasterize"), ours(lambda x: x[2]["static"])),
    }
    if any(sem):
        passes["build_plus_map_vs_ego_box_plus_semantic"] = goals.paired_ratios(
            [[a + b for a, b in zip(x, y)] for x, y in zip(box, sem)],
            [[a + b for a, b in zip(x, y)] for x, y in zip(wall, crop)],
        )
    return {k: v for k, v in passes.items() if v}


# ---------------------------------------------------------------------------------------------------- 1b: CLI path
# Both sizes span at least two shards (8 scenes each), so both runs start every embedded worker and the start-up
# cancels out of the marginal (at 4 scenes a single shard would start one worker of two).
CLI_SCALES = (16, 48)
QUICK_CLI_SCALES = (16, 32)


def cli_path(
    tmp: Path, rounds: int, worker_counts: tuple[int, ...] = (2, 1), scales: tuple[int, int] = CLI_SCALES
) -> dict:
    """``lyftprep build --noise none`` as users run it: fresh processes, the real scene repeated ``scales`` times
    (shards of the default size), marginal CPU (user + system of the whole process tree) per frame between the
    two sizes, so start-up (interpreter, imports, cluster, map raster) cancels out; one marginal per round (the
    two sizes of one round run back to back)."""
    from lyftprep.synth.repeat import repeat_store

    features, _ = default_catalog_parts()
    frames = {}
    catalogs = {}
    for n in scales:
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
            for n in scales:  # interleaved, so a noisy spell hits every size alike
                shutil.rmtree(tmp / f"cache-cli-{n}", ignore_errors=True)
                usage: dict = {}
                cmd = [sys.executable, "-m", "lyftprep", "build", "--catalog", str(catalogs[n]), "--workers", str(w),
                       "--no-progress"]  # fmt: skip
                t0 = time.perf_counter()
                rc, _, cpu = run_sampled(cmd, usage=usage, log=str(tmp / "cli.log"))
                if rc != 0:
                    raise SystemExit(f"error: {' '.join(cmd)} failed:\n{(tmp / 'cli.log').read_text()[-2000:]}")
                runs.setdefault(f"{n}:{w}", []).append({"cpu_s": cpu, "wall_s": time.perf_counter() - t0, **usage})
    a, b = scales
    out: dict = {"scales": list(scales), "rounds": rounds, "runs": runs, "workers": {}}
    for w in worker_counts:
        lo, hi = runs[f"{a}:{w}"], runs[f"{b}:{w}"]
        d = frames[b] - frames[a]
        per_round = [1e3 * (y["cpu_s"] - x["cpu_s"]) / d for x, y in zip(lo, hi)]
        out["workers"][str(w)] = {
            "marginal_cpu_ms_per_frame": median(per_round),
            "marginal_cpu_ms_per_frame_rounds": per_round,
            "marginal_sys_ms_per_frame": 1e3 * median(y["sys_s"] - x["sys_s"] for x, y in zip(lo, hi)) / d,
            "wall_s": {str(a): median(r["wall_s"] for r in lo), str(b): median(r["wall_s"] for r in hi)},
        }
    return out
