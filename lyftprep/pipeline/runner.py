"""``lyftprep build``: plan the DAG against the cache, run the stale shard tasks on Dask, write the indices.

The driver holds the cache lock, decides what is stale from fingerprints (``BUILD.json`` first, shard
manifests second), submits one task per stale shard, records failures in the ledger, and publishes each
source's index only when every one of its shards is complete, so nothing stale or partial is ever served.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from lyftprep.errors import BuildError, CatalogError
from lyftprep.features.selection import sample_frames
from lyftprep.io import open_store
from lyftprep.pipeline import dag
from lyftprep.pipeline.config import CatalogConfig
from lyftprep.pipeline.fingerprint import digest
from lyftprep.pipeline.index import index_dir, noise_index_dir, source_dir, write_index, write_noise_index
from lyftprep.pipeline.inputs import SourceInputs, resolve_inputs
from lyftprep.pipeline.publish import (
    MANIFEST,
    clean_staging,
    read_manifest,
    sha256_file,
)
from lyftprep.pipeline.stages import ShardJob, ShardResult, identity_dir, run_shard, static_dir, tracks_dir
from lyftprep.tracking.settings import NoiseSetting

BUILD_STATE = "BUILD.json"
LEDGER = "ledger.jsonl"
LOCK = ".lock"

# Per-sample costs and sizes measured on the real sample scene on this machine kind (benchmarks/), used by the
# dry run until a source has built shards of its own to average over.
EST_STATIC_BYTES = 22_000
EST_IDENTITY_BYTES = 700
EST_STATIC_S = 0.0035
EST_IDENTITY_S = 0.0008
EST_TRACKER_S_PER_ROW = 2e-5


def shard_key(scenes: tuple[int, ...]) -> str:
    return f"s{scenes[0]:06d}-{scenes[-1]:06d}"


@dataclass
class ShardPlanEntry:
    key: str
    scenes: tuple[int, ...]
    n_samples: int
    scenes_fp: str
    static_fp: str
    tracks_fp: dict[str, str]
    identity_fp: dict[str, str]


@dataclass
class SourcePlan:
    name: str
    inputs: SourceInputs | None
    split: str
    shards: list[ShardPlanEntry]
    map_fp: str | None
    n_agents: int = 0


@dataclass
class BuildPlan:
    sources: dict[str, SourcePlan]
    settings: tuple[NoiseSetting, ...]
    jobs: list[ShardJob]
    stale: Counter = field(default_factory=Counter)
    total: Counter = field(default_factory=Counter)
    index_stale: list[str] = field(default_factory=list)  # "source" or "source/setting"
    est_bytes: int = 0
    est_seconds: float = 0.0


@dataclass
class BuildReport:
    plan: BuildPlan
    ran: Counter
    failures: list[dict]
    seconds: float
    indices_written: list[str]

    @property
    def nothing_to_do(self) -> bool:
        return not self.plan.jobs and not self.plan.index_stale


@contextlib.contextmanager
def cache_lock(cache: str, log=print, timeout_s: float | None = None):
    """Exclusive lock on the cache: a second build waits (saying so) instead of writing over the first."""
    os.makedirs(cache, exist_ok=True)
    path = os.path.join(cache, LOCK)
    fh = open(path, "a+")  # held for the whole build
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            log(f"waiting for the cache lock held by {holder} ({path})")
            start = time.monotonic()
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if timeout_s is not None and time.monotonic() - start > timeout_s:
                        raise BuildError(f"the cache {cache} is locked by {holder}") from None
                    time.sleep(0.2)
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fh, fcntl.LOCK_UN)
        fh.close()


def _read_json(path: str) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError):
        return {}


def _write_json_atomic(path: str, obj: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, sort_keys=True)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _current(folder: str, fp: str, recorded: str | None) -> bool:
    """Is ``folder`` a complete output with fingerprint ``fp``?

    When BUILD.json recorded ``fp`` for it, one ``stat`` of the manifest suffices (a no-op build of a large
    cache then costs a stat per output); otherwise the manifest is read and compared. ``verify`` checks the
    files themselves.
    """
    if recorded == fp:
        return os.path.isfile(os.path.join(folder, MANIFEST))
    m = read_manifest(folder)
    return m is not None and m.get("fingerprint") == fp


def map_fingerprint(inputs: SourceInputs | None) -> str | None:
    if inputs is None or inputs.map_pb is None or inputs.meta is None:
        return None
    return digest("map", sha256_file(inputs.map_pb), sha256_file(inputs.meta))


def _select_settings(cfg: CatalogConfig, noise: list[str] | None) -> tuple[NoiseSetting, ...]:
    if not noise:
        return cfg.noise
    return tuple(cfg.setting(n) for n in dict.fromkeys(noise))


def plan_build(cfg: CatalogConfig, noise: list[str] | None = None, generate: bool = True, log=print) -> BuildPlan:
    """What is stale, per stage, and the shard jobs that rebuild it."""
    settings = _select_settings(cfg, noise)
    state = _read_json(os.path.join(cfg.cache, BUILD_STATE))
    plan = BuildPlan(sources={}, settings=settings, jobs=[])
    per = cfg.shards.scenes_per_shard
    for name, source in cfg.sources.items():
        inputs = resolve_inputs(cfg.cache, source, generate=generate, log=log)
        sdir = source_dir(cfg.cache, name)
        recorded = state.get("sources", {}).get(name, {}).get("shards", {})
        if inputs is None:  # a synthetic source that a dry run does not generate
            spec = source.synthetic
            assert spec is not None
            n_samples = len(sample_frames(spec.frames, cfg.features)) * spec.scenes
            n_shards = -(-spec.scenes // per)
            plan.sources[name] = SourcePlan(name, None, source.split, [], None)
            for st in ("static",):
                plan.stale[st] += n_shards
                plan.total[st] += n_shards
            for s in settings:
                plan.stale[f"tracks:{s.name}"] += n_shards
                plan.stale[f"identity:{s.name}"] += n_shards
                plan.total[f"tracks:{s.name}"] += n_shards
                plan.total[f"identity:{s.name}"] += n_shards
            plan.est_bytes += n_samples * (EST_STATIC_BYTES + EST_IDENTITY_BYTES * len(settings))
            plan.est_seconds += n_samples * (EST_STATIC_S + EST_IDENTITY_S * len(settings))
            plan.index_stale.append(name)
            continue
        store = open_store(inputs.store)
        map_fp = map_fingerprint(inputs)
        scenes = [s for s in range(store.n_scenes) if s not in set(source.exclude_scenes)]
        if source.max_scenes is not None:
            scenes = scenes[: source.max_scenes]
        if not scenes:
            raise CatalogError(f"source '{name}'", f"no scenes to build in {inputs.store}")
        check_scene_lengths(store, scenes, cfg.features, name)
        entries = []
        for i in range(0, len(scenes), per):
            group = tuple(scenes[i : i + per])
            digests = [store.scene_digest(s) for s in group]
            scenes_fp = dag.scenes_fingerprint(digests)
            n_samples = sum(
                len(sample_frames(int(iv[1] - iv[0]), cfg.features))
                for iv in store.scenes["frame_index_interval"][list(group)]
            )
            tracks_fp = {s.name: dag.tracks_fingerprint(scenes_fp, s) for s in settings}
            entries.append(
                ShardPlanEntry(
                    key=shard_key(group),
                    scenes=group,
                    n_samples=n_samples,
                    scenes_fp=scenes_fp,
                    static_fp=dag.static_fingerprint(scenes_fp, cfg.features, map_fp, source.split),
                    tracks_fp=tracks_fp,
                    identity_fp={
                        s.name: dag.identity_fingerprint(scenes_fp, cfg.features, tracks_fp[s.name]) for s in settings
                    },
                )
            )
        plan.sources[name] = SourcePlan(name, inputs, source.split, entries, map_fp, store.n_agents)
        n_rows_per_sample = store.n_agents / max(store.n_frames, 1)
        for e in entries:
            rec = recorded.get(e.key, {})
            static_stale = not _current(static_dir(sdir, e.key), e.static_fp, rec.get("static"))
            stale_tracks, stale_identity = [], []
            for s in settings:
                t_fp, i_fp = e.tracks_fp[s.name], e.identity_fp[s.name]
                t_stale = not _current(tracks_dir(sdir, s.name, e.key), t_fp, rec.get("tracks", {}).get(s.name))
                i_stale = t_stale or not _current(
                    identity_dir(sdir, s.name, e.key), i_fp, rec.get("identity", {}).get(s.name)
                )
                if t_stale:
                    stale_tracks.append((s, t_fp))
                if i_stale:
                    stale_identity.append((s, t_fp, i_fp))
                for stage, stale in (("tracks", t_stale), ("identity", i_stale)):
                    plan.total[f"{stage}:{s.name}"] += 1
                    plan.stale[f"{stage}:{s.name}"] += int(stale)
            plan.total["static"] += 1
            plan.stale["static"] += int(static_stale)
            if static_stale or stale_tracks or stale_identity:
                plan.jobs.append(
                    ShardJob(
                        source=name,
                        split=source.split,
                        store=inputs.store,
                        scenes=e.scenes,
                        shard=e.key,
                        source_dir=sdir,
                        params=cfg.features,
                        map_pb=inputs.map_pb,
                        meta=inputs.meta,
                        static_fp=e.static_fp if static_stale else None,
                        tracks=tuple(stale_tracks),
                        identity=tuple(stale_identity),
                    )
                )
                plan.est_bytes += e.n_samples * (
                    EST_STATIC_BYTES * static_stale + EST_IDENTITY_BYTES * len(stale_identity)
                )
                n_rows = e.n_samples * n_rows_per_sample
                n_tracker = sum(1 for s, _ in stale_tracks if s.kind == "tracker")
                plan.est_seconds += (
                    e.n_samples * (EST_STATIC_S * static_stale + EST_IDENTITY_S * len(stale_identity))
                    + n_rows * EST_TRACKER_S_PER_ROW * n_tracker
                )
        index_fp = dag.index_fingerprint([e.static_fp for e in entries])
        if (
            read_manifest(index_dir(cfg.cache, name)) is None
            or read_manifest(index_dir(cfg.cache, name))["fingerprint"] != index_fp
        ):
            plan.index_stale.append(name)
        for s in settings:
            nfp = dag.noise_index_fingerprint([e.identity_fp[s.name] for e in entries])
            m = read_manifest(noise_index_dir(cfg.cache, name, s.name))
            if m is None or m["fingerprint"] != nfp:
                plan.index_stale.append(f"{name}/{s.name}")
    return plan


def check_scene_lengths(store, scenes: list[int], params, source: str) -> None:
    """Every scene must hold at least one sample: past + present + future frames (a clear error otherwise)."""
    from lyftprep.errors import StoreError, location

    need = params.min_history_frames + 1 + params.min_future_frames
    iv = store.scenes["frame_index_interval"]
    for s in scenes:
        n = int(iv[s, 1] - iv[s, 0])
        if n <= 0:
            raise StoreError(location(store=store.path, array="scenes", scene=s), "empty scene (no frames)")
        if n < need:
            raise StoreError(
                location(store=store.path, array="scenes", scene=s),
                f"scene has {n} frame(s), shorter than one sample needs ({params.min_history_frames} past + 1 + "
                f"{params.min_future_frames} future); drop it with sources.{source}.exclude_scenes",
            )


def describe_plan(plan: BuildPlan) -> list[str]:
    lines = []
    for stage in ("static", *sorted(k for k in plan.total if k != "static")):
        lines.append(f"  {stage:32s} {plan.stale[stage]:6d} of {plan.total[stage]:6d} shards to build")
    if plan.index_stale:
        lines.append(f"  {'index':32s} {len(plan.index_stale):6d} indices to write")
    n_workers = max(1, os.cpu_count() or 1)
    lines.append(
        f"  estimate: {plan.est_bytes / 1e6:.1f} MB to write, {plan.est_seconds:.0f} CPU-s "
        f"(~{plan.est_seconds / n_workers:.0f} s on {n_workers} workers)"
    )
    return lines


def _ledger(cache: str, failures: list[dict]) -> None:
    if not failures:
        return
    with open(os.path.join(cache, LEDGER), "a") as fh:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
        for f in failures:
            fh.write(json.dumps({"time": stamp, **f}) + "\n")


@contextlib.contextmanager
def dask_client(scheduler: str | None, n_jobs: int, workers: int | None = None):
    """An existing cluster (``--scheduler``) or an embedded LocalCluster sized to the machine."""
    import dask
    from distributed import Client, LocalCluster

    with dask.config.set(
        {"distributed.scheduler.worker-saturation": "inf", "distributed.logging.distributed": "error"}
    ):
        if scheduler:
            client = Client(scheduler, timeout="20s")
            try:
                yield client
            finally:
                client.close()
            return
        n = max(1, min(workers or (os.cpu_count() or 1), max(n_jobs, 1)))
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=40,
            host="127.0.0.1",
        )
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()


def _run_jobs(jobs: list[ShardJob], scheduler: str | None, workers: int | None, progress: bool) -> list[ShardResult]:
    if not jobs:
        return []
    if workers == 0:  # in-process, for debugging and tests
        return [run_shard(j) for j in jobs]
    from distributed import as_completed
    from tqdm import tqdm

    results = []
    with dask_client(scheduler, len(jobs), workers) as client:
        futures = [client.submit(run_shard, job, key=f"shard-{job.source}-{job.shard}", retries=2) for job in jobs]
        bar = tqdm(total=len(futures), desc="shards", unit="shard", disable=not progress, file=sys.stderr)
        for fut in as_completed(futures):
            try:
                results.append(fut.result())
            except Exception as exc:  # a task that failed even after retries (a worker died, say)
                job = jobs[futures.index(fut)]
                results.append(
                    ShardResult(
                        shard=job.shard,
                        source=job.source,
                        failures=[
                            {
                                "source": job.source,
                                "shard": job.shard,
                                "scenes": list(job.scenes),
                                "stage": "task",
                                "error": type(exc).__name__,
                                "bad_input": False,
                                "message": str(exc),
                                "traceback": "",
                            }
                        ],
                    )
                )
            bar.update(1)
        bar.close()
    return results


def _record_state(cfg: CatalogConfig, plan: BuildPlan) -> None:
    """Record in BUILD.json the fingerprint of every output now complete (what was current at planning time,
    plus what this build wrote, checked against its manifest), so the next plan needs a stat per output."""
    path = os.path.join(cfg.cache, BUILD_STATE)
    state = _read_json(path)
    sources = state.setdefault("sources", {})
    stale: dict[tuple[str, str], set[str]] = {}
    for job in plan.jobs:
        ran = stale.setdefault((job.source, job.shard), set())
        if job.static_fp is not None:
            ran.add("static")
        ran.update(f"tracks:{s.name}" for s, _ in job.tracks)
        ran.update(f"identity:{s.name}" for s, _, _ in job.identity)
    for name, sp in plan.sources.items():
        rec = sources.setdefault(name, {}).setdefault("shards", {})
        sdir = source_dir(cfg.cache, name)
        for e in sp.shards:
            r = rec.setdefault(e.key, {"tracks": {}, "identity": {}})
            ran = stale.get((name, e.key), set())
            outputs = [("static", None, static_dir(sdir, e.key), e.static_fp)]
            for s in plan.settings:
                outputs.append(("tracks", s.name, tracks_dir(sdir, s.name, e.key), e.tracks_fp[s.name]))
                outputs.append(("identity", s.name, identity_dir(sdir, s.name, e.key), e.identity_fp[s.name]))
            for stage, setting, folder, fp in outputs:
                key = stage if setting is None else f"{stage}:{setting}"
                complete = _current(folder, fp, None) if key in ran else True
                if setting is None:
                    r["static"] = fp if complete else None
                else:
                    r[stage][setting] = fp if complete else None
    state["catalog"] = cfg.path
    _write_json_atomic(path, state)


def map_rasters(cfg: CatalogConfig, plan: BuildPlan, log=print) -> None:
    """Build each source's global map raster once (the ``map_raster`` stage)."""
    done = set()
    for sp in plan.sources.values():
        if sp.inputs is None or sp.inputs.map_pb is None or sp.map_fp in done:
            continue
        from lyftprep.maps.crop import MapRaster
        from lyftprep.maps.raster import RasterParams
        from lyftprep.maps.reader import read_meta

        t = time.perf_counter()
        MapRaster.build_or_open(
            sp.inputs.map_pb,
            read_meta(sp.inputs.meta),
            os.path.join(cfg.cache, "maps"),
            RasterParams(pixel_size_m=cfg.features.pixel_size_m),
        )
        done.add(sp.map_fp)
        log(f"stage map_raster: {Path(sp.inputs.map_pb).name} ready ({time.perf_counter() - t:.1f} s)")


def run_build(
    cfg: CatalogConfig,
    noise: list[str] | None = None,
    scheduler: str | None = None,
    dry_run: bool = False,
    workers: int | None = None,
    progress: bool = True,
    log=print,
) -> BuildReport:
    t0 = time.perf_counter()
    if dry_run:
        plan = plan_build(cfg, noise, generate=False, log=log)
        return BuildReport(plan, Counter(), [], time.perf_counter() - t0, [])
    with cache_lock(cfg.cache, log):
        removed = clean_staging(cfg.cache)
        if removed:
            log(f"removed {removed} unfinished staging folder(s) left by an interrupted build")
        plan = plan_build(cfg, noise, generate=True, log=log)
        for line in describe_plan(plan):
            log(line)
        map_rasters(cfg, plan, log)
        results = _run_jobs(plan.jobs, scheduler, workers, progress)
        ran: Counter = Counter()
        failures: list[dict] = []
        seconds: Counter = Counter()
        for r in results:
            for stage in r.ran:
                ran[stage.split(":")[0]] += 1
            for k, v in r.seconds.items():
                seconds[k.split(":")[0]] += v
            failures.extend(r.failures)
        for stage in ("tracks", "static", "identity"):
            if ran[stage]:
                log(f"stage {stage}: built {ran[stage]} shard output(s) in {seconds[stage]:.1f} worker-s")
        _ledger(cfg.cache, failures)
        failed_sources = {f["source"] for f in failures}
        written = []
        for name, sp in plan.sources.items():
            if name in failed_sources:
                continue
            if name in plan.index_stale:
                write_index(cfg, sp)
                written.append(name)
            for s in plan.settings:
                if f"{name}/{s.name}" in plan.index_stale:
                    write_noise_index(cfg, sp, s)
                    written.append(f"{name}/{s.name}")
        if written:
            log(f"stage index: wrote {len(written)} index(es)")
        _record_state(cfg, plan)
        clean_staging(cfg.cache)  # every task has ended: what is still staged belongs to one that died
        return BuildReport(plan, ran, failures, time.perf_counter() - t0, written)
