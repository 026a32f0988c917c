#!/usr/bin/env python
"""Scale (issue 11): planning, building, reading and querying a cache of N scenes, N up to train.zarr's 16,265.

    .venv/bin/python -m benchmarks.bench_scale [--quick] [--scales 250,1000,4000,16265] [--out result.json]
        [--png docs/img/scale.png] [--query-rows 10000000] [--keep DIR]

Datasets: the real sample scene (248 frames, 20,802 agent rows) repeated N times through lyftprep's own writer
(``lyftprep.synth.repeat``: shifted timestamps), built with the study's features at ``frame_stride`` 50 (five
samples a scene: a build of 16,265 scenes fits this machine) and the settings ``none`` + ``idswitch-p0.02-N``;
beside them, short synthetic scenes (``lyftprep synth``, 50 frames) at a few N. Every step runs the CLI in a
fresh process, as users do: ``build --dry-run`` (time, estimate), ``build`` (wall, CPU of the whole process
tree, peak RSS of the driver and each Dask worker sampled from ``/proc``), the no-op rebuild, the dry run again
(now calibrated by the build's measured costs). Then the cache: files + folders, bytes written vs disk used
(``st_blocks``); per-task fixed costs (BUILD.json); and a reader process under ``RLIMIT_NOFILE`` 256:
``ShardDataset`` construction time and resident memory per sample, random access across all shards vs within
one shard (samples/s, CPU time), peak open descriptors, the study's subset queries. A last part times the
catalog queries over an agent index of ``--query-rows`` rows (a built index's rows repeated with shifted
sample ids: the query path reads only the index). Prints Markdown; ``--out`` writes JSON; ``--png`` the curves.
Nothing here asserts a timing.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import json
import os
import re
import shutil
import subprocess
import tempfile
import time

import yaml

import benchmarks  # first: pins the numeric libraries to one thread
from benchmarks import REPO, SAMPLE_DIR, goals, median, ratio
from benchmarks.bench_build import default_catalog_parts, run_sampled

SCALES = (250, 1000, 4000, 16265)
QUICK_SCALES = (100, 400)
SYNTH_SCALES = (64, 256)
QUICK_SYNTH_SCALES = (32,)
SETTINGS = ("none", "idswitch-p0.02-N")
STRIDE = 50
QUERY_ROWS = 10_000_000
TRAIN_FULL = {"scenes": 134_622, "frames": 33_437_057, "settings": 14}
TRAIN = {"scenes": 16_265}
GOALS = goals.SCALE  # benchmarks/goals.py holds every goal
LYFTPREP = [sys.executable, "-m", "lyftprep"]
ESTIMATE = re.compile(r"estimate: ([\d.]+) MB to write, (\d+) CPU-s")


# ---------------------------------------------------------------------------------------------------- datasets
def repeated_store(tmp: Path, n: int) -> Path:
    """The real scene repeated ``n`` times, alone in its folder (``lyftprep init`` takes the folder)."""
    from lyftprep.synth.repeat import repeat_store

    path = tmp / f"real-x{n}" / f"real-x{n}.zarr"
    if not path.exists():
        repeat_store(SAMPLE_DIR / "single_scene.zarr", path, n)
    return path


def synthetic_store(tmp: Path, n: int) -> dict:
    from lyftprep.synth import generate_dataset

    return {k: str(v) for k, v in generate_dataset(tmp / f"synth-{n}", n_scenes=n, seed=0, n_frames=50).items()}


def write_catalog(path: Path, cache: Path, spec: dict, stride: int) -> Path:
    """The catalog a user gets: ``lyftprep init`` on the store's folder (its sources and shard defaults), then the
    measurement's features (the repo catalog's, at ``stride``) and its two settings."""
    init = [*LYFTPREP, "init", str(Path(spec["store"]).parent), "--map", spec["map"], "--meta", spec["meta"]]
    init += ["--name", "scale", "--out", str(path), "--cache", str(cache), "--force"]
    done = subprocess.run(init, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"error: {' '.join(init)} failed (rc {done.returncode}):\n{done.stdout}{done.stderr}")
    doc = yaml.safe_load(path.read_text())
    assert list(doc["sources"]) == ["scale"], doc["sources"]
    features, _ = default_catalog_parts()
    features["frame_stride"] = stride
    doc["features"] = features
    doc["noise"]["settings"] = list(SETTINGS)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------------- measuring
def cli(args: list[str]) -> dict:
    """One ``lyftprep`` command in a fresh process: wall, CPU of its process tree, peak RSS, output."""
    out = tempfile.NamedTemporaryFile("w+", suffix=".log", delete=False)
    t0 = time.perf_counter()
    rc, peaks, cpu = run_sampled([*LYFTPREP, *args, "--no-progress"] if args[0] == "build" else [*LYFTPREP, *args],
                                 log=out.name)  # fmt: skip
    wall = time.perf_counter() - t0
    text = Path(out.name).read_text()
    os.unlink(out.name)
    if rc != 0:
        raise SystemExit(f"error: lyftprep {' '.join(args)} failed (rc {rc}):\n{text[-2000:]}")
    workers = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "worker"]
    driver = [p["peak_rss_bytes"] for p in peaks.values() if p["kind"] == "driver"]
    return {"wall_s": wall, "cpu_s": cpu, "output": text, "driver_peak_rss": max(driver, default=None),
            "worker_peak_rss": max(workers, default=None)}  # fmt: skip


def estimate_of(text: str) -> tuple[float | None, float | None]:
    m = ESTIMATE.search(text)
    return (float(m.group(1)), float(m.group(2))) if m else (None, None)


def tree(root: Path) -> dict:
    """Files, folders, bytes written and disk blocks used under ``root``."""
    files = dirs = size = used = 0
    for dirpath, dirnames, names in os.walk(root):
        dirs += len(dirnames)
        for n in names:
            st = os.lstat(os.path.join(dirpath, n))
            files += 1
            size += st.st_size
            used += st.st_blocks * 512
    return {"files": files, "dirs": dirs, "bytes": size, "disk_used": used}


def probe(catalog: str, reads: int, out: str) -> None:
    """Run in a fresh process: a reader's memory, random access, open descriptors, queries (under 256 fds)."""
    import resource

    import numpy as np
    import psutil

    resource.setrlimit(resource.RLIMIT_NOFILE, (256, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    from lyftprep.catalog import Catalog
    from lyftprep.torch import ShardDataset

    proc = psutil.Process()
    cat = Catalog.open(catalog)
    cat.samples()  # imports and the index open, outside the measurement
    rss0 = proc.memory_info().rss
    t0 = time.perf_counter()
    ds = ShardDataset(cat, inputs="trackfree")
    build_s = time.perf_counter() - t0
    rss1 = proc.memory_info().rss
    n = len(ds)
    shard0 = np.flatnonzero(np.asarray(ds.reader._records["shard_index"]) == 0)
    rng = np.random.default_rng(0)
    fds = []

    def epoch(indices) -> float:
        c0 = time.process_time()
        for i in indices:
            ds[int(i)]
            fds.append(len(os.listdir("/proc/self/fd")))
        return (time.process_time() - c0) / len(indices)

    epoch(rng.choice(shard0, 20))  # warm-up: the map raster, the code paths
    within, across = [], []
    for _ in range(3):  # alternate, so a noisy spell hits both alike
        within.append(epoch(rng.choice(shard0, reads)))
        across.append(epoch(rng.choice(n, reads, replace=reads > n)))
    rss2 = proc.memory_info().rss
    queries = {}
    for name, expr in (("fast", "speed_mps > 3"), ("dense", "speed_mps > 3 and nn_dist_m < 4"),
                       ("non-dense", "speed_mps > 3 and nn_dist_m > 10")):  # fmt: skip
        t = time.perf_counter()
        rows = cat.query(expr).height
        queries[name] = {"s": time.perf_counter() - t, "rows": rows}
    Path(out).write_text(
        json.dumps(
            {
                "samples": n,
                "shards": int(np.asarray(ds.reader._records["shard_index"]).max()) + 1,
                "agent_rows": cat.agents().height,
                "dataset_init_s": build_s,
                "rss_per_sample_init": (rss1 - rss0) / n,
                "rss_per_sample_after_reads": (rss2 - rss0) / n,
                "within_ms": 1e3 * median(within),
                "across_ms": 1e3 * median(across),
                "fds_peak": max(fds),
                "fd_limit": 256,
                "queries": queries,
            }
        )
    )


def run_probe(catalog: Path, reads: int, tmp: Path) -> dict:
    out = tmp / "probe.json"
    code = f"from benchmarks.bench_scale import probe; probe({str(catalog)!r}, {reads}, {str(out)!r})"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"error: reader probe failed:\n{res.stderr[-2000:]}")
    return json.loads(out.read_text())


def build_costs(cache: Path) -> dict:
    return json.loads((cache / "BUILD.json").read_text()).get("costs", {})


def calibrated_dry_run(tmp: Path, catalog: Path, costs: dict) -> dict:
    """The dry run of ``catalog`` on an empty cache whose BUILD.json holds ``costs`` (an earlier build's)."""
    empty = tmp / "cache-calibration"
    shutil.rmtree(empty, ignore_errors=True)
    empty.mkdir()
    (empty / "BUILD.json").write_text(json.dumps({"version": 2, "sources": {}, "costs": costs}))
    out = cli(["build", "--catalog", str(catalog), "--cache", str(empty), "--dry-run"])
    shutil.rmtree(empty, ignore_errors=True)
    return out


def one_scale(tmp: Path, label: str, n: int, spec: dict, stride: int, reads: int, costs: dict | None) -> dict:
    """Everything measured at one N; ``costs``: the previous N's measured costs (the calibrated estimate's)."""
    cache = tmp / f"cache-{label}-{n}"
    shutil.rmtree(cache, ignore_errors=True)
    catalog = write_catalog(tmp / f"{label}-{n}.yaml", cache, spec, stride)
    dry = cli(["build", "--catalog", str(catalog), "--dry-run"])
    calibrated = calibrated_dry_run(tmp, catalog, costs) if costs else None
    build = cli(["build", "--catalog", str(catalog)])
    noop = cli(["build", "--catalog", str(catalog)])
    assert "nothing to do" in noop["output"], noop["output"]
    dry2 = cli(["build", "--catalog", str(catalog), "--dry-run"])
    files = tree(cache)
    est_mb, est_cpu = estimate_of(dry["output"])
    est_cpu2 = estimate_of(calibrated["output"])[1] if calibrated else None
    reader = run_probe(catalog, reads, tmp)
    row = {
        "label": label,
        "scenes": n,
        "stride": stride,
        "dry_run_s": dry["wall_s"],
        "estimate_cpu_s": est_cpu,
        "estimate_mb": est_mb,
        "build_wall_s": build["wall_s"],
        "build_cpu_s": build["cpu_s"],
        "driver_peak_rss": build["driver_peak_rss"],
        "worker_peak_rss": build["worker_peak_rss"],
        "noop_s": noop["wall_s"],
        "dry_run_calibrated_s": dry2["wall_s"],
        "estimate_calibrated_cpu_s": est_cpu2,
        "cache": files,
        "costs": build_costs(cache),
        "reader": reader,
    }
    row["estimate_vs_build"] = ratio(est_cpu, build["cpu_s"])
    row["estimate_calibrated_vs_build"] = ratio(est_cpu2, build["cpu_s"])
    row["cpu_s_per_scene"] = build["cpu_s"] / n
    row["cpu_ms_per_sample"] = 1e3 * build["cpu_s"] / reader["samples"]
    row["files_per_scene"] = (files["files"] + files["dirs"]) / n
    row["du_vs_bytes"] = files["disk_used"] / files["bytes"]
    row["random_vs_within"] = ratio(reader["within_ms"], reader["across_ms"])
    shutil.rmtree(cache, ignore_errors=True)
    return row


# ---------------------------------------------------------------------------------------------------- fixed costs
def fixed_costs(tmp: Path, repeats: int = 3) -> dict:
    """A shard task's fixed cost: in-process task CPU for shards of 1, 4 and 16 scenes (stride 50), fitted as
    ``fixed + per_scene × scenes``, and that fixed part as a fraction of a task at the default shard size."""
    import dataclasses

    import numpy as np

    from lyftprep.cache.storage import open_cache_fs
    from lyftprep.features.selection import sample_frames
    from lyftprep.pipeline.config import ShardConfig, load_catalog
    from lyftprep.pipeline.plan import plan_build, scenes_per_shard
    from lyftprep.pipeline.stages import run_shard

    store = repeated_store(tmp, 16)
    sizes, cpu = [], []
    for per in (1, 4, 16):
        cat = write_catalog(tmp / f"fixed-{per}.yaml", tmp / f"cache-fixed-{per}", _real_spec(store), STRIDE)
        doc = yaml.safe_load(cat.read_text())
        doc["shards"] = {"scenes_per_shard": per}
        cat.write_text(yaml.safe_dump(doc))
        cfg = load_catalog(cat)
        job = plan_build(cfg, open_cache_fs(cfg.cache), log=lambda *_: None).jobs[0]
        runs = []
        for r in range(repeats + 1):
            c0 = time.process_time()
            res = run_shard(dataclasses.replace(job, cache=str(tmp / f"cache-fixed-{per}-{r}")))
            runs.append(time.process_time() - c0)
            assert not res.failures, res.failures
            shutil.rmtree(tmp / f"cache-fixed-{per}-{r}", ignore_errors=True)
        sizes.append(per)
        cpu.append(median(runs[1:]))  # the first run warms the caches of the process
    per_scene, fixed = np.polyfit(sizes, cpu, 1)
    samples = len(sample_frames(248, cfg.features))  # the real scene's, at this stride
    scenes = scenes_per_shard(ShardConfig(), np.array([samples]), np.array([20_802]))
    return {
        "shard_scenes": sizes,
        "task_cpu_s": cpu,
        "fixed_s": float(fixed),
        "per_scene_s": float(per_scene),
        "default_shard_scenes": scenes,
        "fraction_at_default": float(fixed / (fixed + per_scene * scenes)),
    }


# ---------------------------------------------------------------------------------------------------- queries
def query_scale(tmp: Path, rows_wanted: int) -> dict:
    """Catalog queries over an agent index of ``rows_wanted`` rows: a small build's index repeated."""
    import polars as pl
    import pyarrow.parquet as pq

    from lyftprep.cache import layout
    from lyftprep.catalog import Catalog

    cache = tmp / "cache-query"
    shutil.rmtree(cache, ignore_errors=True)
    store = repeated_store(tmp, 16)
    catalog = write_catalog(tmp / "query.yaml", cache, _real_spec(store), 1)
    cli(["build", "--catalog", str(catalog)])
    cat = Catalog.open(catalog)
    idx = cat.source_index()
    agents_key, samples_n = idx.part("agents.parquet"), idx.info["rows"]["samples"]
    nidx = cat.noise_index(idx.name, "none")
    noise_key = f"{layout.noise_index_prefix(idx.name, 'none')}/" + layout.part_name(
        "index", nidx["fingerprint"], "agents_noise.parquet"
    )
    base_a = pl.read_parquet(cat.fs.path(agents_key))
    base_n = pl.read_parquet(cat.fs.path(noise_key))
    copies = max(1, -(-rows_wanted // base_a.height))
    for key, base in ((agents_key, base_a), (noise_key, base_n)):
        path = cat.fs.path(key)
        writer = None
        for c in range(copies):
            part = base.with_columns(pl.col("sample_id") + c * samples_n).to_arrow()
            if writer is None:
                writer = pq.ParquetWriter(path + ".tmp", part.schema, compression="zstd", write_statistics=True)
            writer.write_table(part, row_group_size=part.num_rows)
        writer.close()
        os.replace(path + ".tmp", path)
    cat = Catalog.open(catalog)  # the index now names files of the big size (manifest sizes are not re-checked)
    out = {"agent_rows": base_a.height * copies, "queries": {}}
    for name, expr in (("fast", "speed_mps > 3"), ("dense", "speed_mps > 3 and nn_dist_m < 4"),
                       ("non-dense", "speed_mps > 3 and nn_dist_m > 10"), ("l5kit agents", "l5kit_agent")):  # fmt: skip
        times = []
        for _ in range(3):
            t = time.perf_counter()
            n = cat.query(expr).height
            times.append(time.perf_counter() - t)
        out["queries"][name] = {"s": median(times), "rows": n}
    shutil.rmtree(cache, ignore_errors=True)
    return out


def _real_spec(store: Path) -> dict:
    return {"store": str(store), "map": str(SAMPLE_DIR / "maps" / "map_a.pb"), "meta": str(SAMPLE_DIR / "meta.json")}


# ---------------------------------------------------------------------------------------------------- projection
def projection(rows: list[dict], full: dict) -> dict:
    """train_full at the study's config (stride 1, 14 settings) from this run's largest N and the cost model."""
    import numpy as np

    from lyftprep.pipeline.config import ShardConfig
    from lyftprep.pipeline.costs import DEFAULTS
    from lyftprep.pipeline.plan import scenes_per_shard

    real = [r for r in rows if r["label"] == "real"]
    samples = full["frames"] - 2 * full["scenes"]  # ≥ 1 past and ≥ 1 future frame
    per_scene_rows = 20_802 / 248 * (full["frames"] / full["scenes"])
    c = DEFAULTS
    n_idswitch, n_tracker = full["settings"] - 3, 2
    cpu = (
        full["scenes"] * per_scene_rows * (c["read"] + c["tracks:none"] + n_idswitch * c["tracks:idswitch"]
                                           + n_tracker * c["tracks:tracker"])
        + samples * (c["static"] + full["settings"] * c["identity"])
    )  # fmt: skip
    per_scene_samples = samples / full["scenes"]
    block = scenes_per_shard(ShardConfig(), np.array([per_scene_samples]), np.array([per_scene_rows]))
    shards = -(-full["scenes"] // block)  # blocks of consecutive scenes, as the planner cuts them
    cpu += shards * c["task"]
    files_per_shard = 5 + 5 * full["settings"]  # static: features, samples, agents, track_rows, manifest
    bytes_ = samples * (c["bytes:static"] + full["settings"] * c["bytes:identity"]) + full[
        "scenes"
    ] * per_scene_rows * (full["settings"] * c["bytes:tracks"])
    out = {
        "samples": samples,
        "scenes_per_shard": int(block),
        "shards": shards,
        "cpu_hours": cpu / 3600,
        "hours_on_64_cores": cpu / 3600 / 64,
        "bytes": bytes_,
        "inodes": shards * files_per_shard + 3 * full["settings"] + 20,
        "files_per_scene": shards * files_per_shard / full["scenes"],
    }
    if len(real) >= 2:  # planning: the slope between the two largest N, and its intercept (process start-up)
        a, b = sorted(real, key=lambda r: r["scenes"])[-2:]
        for key, name in (("noop_s", "noop_s"), ("dry_run_calibrated_s", "dry_run_s")):
            slope = (b[key] - a[key]) / (b["scenes"] - a["scenes"])
            out[name] = b[key] + slope * (full["scenes"] - b["scenes"])
            out[f"{name}_per_1000_scenes"] = 1000 * slope
    return out


def plan_time(rows: list[dict], key: str, n: int) -> float | None:
    """``key`` at ``n`` scenes: measured when the run reached it, else the line through the two largest N."""
    real = sorted((r for r in rows if r["label"] == "real"), key=lambda r: r["scenes"])
    if not real:
        return None
    if real[-1]["scenes"] >= n or len(real) < 2:
        return real[-1][key]
    a, b = real[-2:]
    return b[key] + (b[key] - a[key]) / (b["scenes"] - a["scenes"]) * (n - b["scenes"])


# ---------------------------------------------------------------------------------------------------- report
def _f(v, fmt=".2f") -> str:
    return "–" if v is None else format(v, fmt)


def _mb(v) -> str:
    return "–" if v is None else f"{v / 1e6:.0f} MB"


def _met(ok) -> str:
    return "**met**" if ok else "**not met**"


def targets(res: dict) -> list[dict]:
    rows = res["runs"]
    real = [r for r in rows if r["label"] == "real"]
    big = max(real, key=lambda r: r["scenes"]) if real else None
    pj = res["projection"]
    t: list[dict] = []
    if big:
        noop, dry = (plan_time(rows, k, TRAIN["scenes"]) for k in ("noop_s", "dry_run_calibrated_s"))
        measured = big["scenes"] >= TRAIN["scenes"]
        ests = [v for v in (big["estimate_vs_build"], big["estimate_calibrated_vs_build"]) if v is not None]
        fx = res["fixed"]
        t += [
            {"target": f"no-op rebuild and dry run ≤ {GOALS['plan_s_train']:.0f} s for 16,265 scenes",
             "value": f"{noop:.1f} s no-op, {dry:.1f} s dry run at 16,265 scenes "
                      f"({'measured' if measured else 'extrapolated from N = ' + str(big['scenes'])}; a fresh "
                      "process, imports included)", "met": max(noop, dry) <= GOALS["plan_s_train"]},
            {"target": "dry-run estimate within 2× of the build CPU (reference costs / calibrated by the previous N)",
             "value": " / ".join(f"{v:.2f}×" for v in ests) + f" at N = {big['scenes']}",
             "met": bool(ests) and all(1 / GOALS["estimate_within"] <= v <= GOALS["estimate_within"] for v in ests)},
            {"target": f"per-task fixed costs ≤ {100 * GOALS['task_overhead_fraction']:.0f} % of a build at the "
                       "default shard size",
             "value": f"{100 * fx['fraction_at_default']:.1f} % ({fx['fixed_s']:.2f} CPU-s a task; a default shard "
                      f"here is {fx['default_shard_scenes']} scenes at {fx['per_scene_s']:.3f} s a scene)",
             "met": fx["fraction_at_default"] <= GOALS["task_overhead_fraction"]},
            {"target": f"disk used ≤ {GOALS['du_vs_bytes']}× bytes written", "value": f"{big['du_vs_bytes']:.3f}×",
             "met": big["du_vs_bytes"] <= GOALS["du_vs_bytes"]},
            {"target": f"≤ {GOALS['rss_per_sample']} B resident per sample (ShardDataset, parent)",
             "value": f"{big['reader']['rss_per_sample_init']:.1f} B after construction "
                      f"({big['reader']['samples']:,} samples)",
             "met": big["reader"]["rss_per_sample_init"] <= GOALS["rss_per_sample"]},
            {"target": "random access across all shards ≥ 0.9× within one shard",
             "value": f"{big['random_vs_within']:.2f}× ({big['reader']['shards']} shards)",
             "met": big["random_vs_within"] >= GOALS["random_vs_within"]},
            {"target": f"≤ {GOALS['fds']} open descriptors per process, whatever the shard count",
             "value": f"peak {big['reader']['fds_peak']} under RLIMIT_NOFILE 256 ({big['reader']['shards']} shards)",
             "met": big["reader"]["fds_peak"] <= GOALS["fds"]},
        ]  # fmt: skip
    t += [
        {"target": f"≤ {GOALS['files_per_scene']} files + folders per scene at 14 settings, full-length scenes",
         "value": f"{pj['files_per_scene']:.2f} (train_full projection: 5 + 5 × 14 files per shard of "
                  f"{pj['scenes_per_shard']} scenes)", "met": pj["files_per_scene"] <= GOALS["files_per_scene"]},
        {"target": "train_full cache ≤ 1.5 M inodes", "value": f"{pj['inodes'] / 1e6:.2f} M",
         "met": pj["inodes"] <= GOALS["train_full_inodes"]},
    ]  # fmt: skip
    q = res.get("query")
    if q:
        worst = max(v["s"] for v in q["queries"].values())
        t.append({"target": f"catalog queries ≤ {GOALS['query_s']:.0f} s over ≥ 10 M agent rows",
                  "value": f"{worst:.2f} s worst over {q['agent_rows'] / 1e6:.1f} M rows",
                  "met": worst <= GOALS["query_s"] and q["agent_rows"] >= 10_000_000})  # fmt: skip
    return [{"issue": 11, **x} for x in t]


def markdown(res: dict) -> str:
    out = [
        f"Datasets: the real scene repeated N times (248 frames, `frame_stride` {STRIDE}: 5 samples a scene) and "
        "short synthetic scenes (50 frames); settings `none` + `idswitch-p0.02-N`; default shard size; every "
        "command a fresh `lyftprep` process (2 embedded Dask workers); the reader under `RLIMIT_NOFILE` 256.",
        "",
        "| dataset | N scenes | samples | shards | dry run s | est ÷ build CPU (ref / calibrated) | build wall s | "
        "build CPU s/scene | ms/sample | no-op s | driver / worker peak RSS | files + folders / scene | "
        "du ÷ bytes | dataset init s | B/sample resident | within / across ms | ratio | fds | query s (dense) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["runs"]:
        rd = r["reader"]
        out.append(
            f"| {r['label']} | {r['scenes']} | {rd['samples']} | {rd['shards']} | {r['dry_run_s']:.1f} | "
            f"{_f(r['estimate_vs_build'])} / {_f(r['estimate_calibrated_vs_build'])} | {r['build_wall_s']:.0f} | "
            f"{r['cpu_s_per_scene']:.3f} | {r['cpu_ms_per_sample']:.1f} | {r['noop_s']:.1f} | "
            f"{_mb(r['driver_peak_rss'])} / {_mb(r['worker_peak_rss'])} | {r['files_per_scene']:.2f} | "
            f"{r['du_vs_bytes']:.3f} | {rd['dataset_init_s']:.2f} | {rd['rss_per_sample_init']:.1f} | "
            f"{rd['within_ms']:.2f} / "
            f"{rd['across_ms']:.2f} | {r['random_vs_within']:.2f} | {rd['fds_peak']} | "
            f"{rd['queries']['dense']['s']:.2f} |"
        )
    q = res.get("query")
    if q:
        out += ["", f"Catalog queries over {q['agent_rows'] / 1e6:.1f} M agent rows (median of 3):", "",
                "| subset | s | rows |", "|---|---:|---:|"]  # fmt: skip
        out += [f"| {k} | {v['s']:.2f} | {v['rows']} |" for k, v in q["queries"].items()]
    pj = res["projection"]
    out += [
        "",
        f"**train_full projection** ({TRAIN_FULL['scenes']:,} scenes, {pj['samples'] / 1e6:.1f} M samples at "
        f"`frame_stride` 1, 14 settings; the real sample's 84 agent rows a frame; the cost model's measured "
        f"per-unit costs): {pj['cpu_hours']:.0f} CPU-hours = **{pj['hours_on_64_cores']:.1f} h on 64 cores**, "
        f"{pj['bytes'] / 1e12:.2f} TB, {pj['shards']:,} shards, **{pj['inodes'] / 1e6:.2f} M inodes** "
        f"({pj['files_per_scene']:.1f} per scene)"
        + (f"; no-op rebuild ~{pj['noop_s']:.0f} s, dry run ~{pj['dry_run_s']:.0f} s (the line through the two "
           "largest N)." if "noop_s" in pj else "."),
        "",
        "| target (issue 11) | measured | |",
        "|---|---|---|",
    ]  # fmt: skip
    out += [f"| {t['target']} | {t['value']} | {_met(t['met'])} |" for t in res["targets"]]
    if res.get("png"):
        out += ["", f"![scale curves]({res['png']})"]
    return "\n".join(out)


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    real = sorted((r for r in res["runs"] if r["label"] == "real"), key=lambda r: r["scenes"])
    if not real:
        return
    n = [r["scenes"] for r in real]
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.6))
    ax[0].plot(n, [r["noop_s"] for r in real], "o-", label="no-op rebuild")
    ax[0].plot(n, [r["dry_run_calibrated_s"] for r in real], "s-", label="dry run")
    ax[0].axhline(GOALS["plan_s_train"], color="grey", ls=":", label="goal at 16,265")
    ax[0].set(xscale="log", xlabel="scenes", ylabel="s", title="planning (fresh process)")
    ax[1].plot(n, [r["cpu_s_per_scene"] for r in real], "o-", label="build CPU s / scene")
    ax[1].plot(n, [r["files_per_scene"] for r in real], "s-", label="files + folders / scene")
    ax[1].set(xscale="log", xlabel="scenes", title="build, per scene")
    ax[2].plot(n, [r["reader"]["rss_per_sample_init"] for r in real], "o-", label="B resident / sample")
    ax[2].axhline(GOALS["rss_per_sample"], color="grey", ls=":")
    ax[2].set(xscale="log", xlabel="scenes", title="ShardDataset memory")
    ax[3].plot(n, [r["random_vs_within"] for r in real], "o-", label="across ÷ within one shard (speed)")
    ax[3].axhline(GOALS["random_vs_within"], color="grey", ls=":")
    ax[3].set(xscale="log", xlabel="scenes", ylim=(0, 1.3), title="random access")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scales", default=None, help="comma-separated N of the repeated real scene")
    ap.add_argument("--synthetic-scales", default=None)
    ap.add_argument("--reads", type=int, default=None, help="random reads per pass (default 300, quick 100)")
    ap.add_argument(
        "--query-rows", type=int, default=None, help=f"agent rows for the query part (default {QUERY_ROWS})"
    )
    ap.add_argument("--out", default=None)
    ap.add_argument("--png", default=None, help="write the curves here (e.g. docs/img/scale.png)")
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    scales = [int(x) for x in args.scales.split(",")] if args.scales else (QUICK_SCALES if args.quick else SCALES)
    synth = (
        [int(x) for x in args.synthetic_scales.split(",") if x]
        if args.synthetic_scales is not None
        else (QUICK_SYNTH_SCALES if args.quick else SYNTH_SCALES)
    )
    reads = args.reads or (100 if args.quick else 300)
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lyftprep-scale-"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        runs, costs = [], None
        for n in scales:
            runs.append(one_scale(tmp, "real", n, _real_spec(repeated_store(tmp, n)), STRIDE, reads, costs))
            costs = runs[-1]["costs"]
            print(f"real x{n}: done", file=sys.stderr)
        for n in synth:
            spec = synthetic_store(tmp, n)
            runs.append(one_scale(tmp, "synthetic", n, {"store": spec["scenes"], "map": spec["map"],
                                                        "meta": spec["meta"]}, 5, reads, None))  # fmt: skip
        res = {"runs": runs, "settings": list(SETTINGS), "stride": STRIDE, "fixed": fixed_costs(tmp)}
        rows = args.query_rows if args.query_rows is not None else (2_000_000 if args.quick else QUERY_ROWS)
        if rows:
            res["query"] = query_scale(tmp, rows)
        res["projection"] = projection(runs, TRAIN_FULL)
        res["targets"] = targets(res)
        if args.png:
            plot(res, Path(args.png))
            res["png"] = os.path.relpath(args.png, REPO) if Path(args.png).is_absolute() else args.png
        res["machine"] = benchmarks.machine_info()
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    print(markdown(res))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
