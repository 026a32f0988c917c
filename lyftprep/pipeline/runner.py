"""``lyftprep build``: plan against the cache, run the stale shard jobs, write the indices, record the state.

The driver holds the cache lock throughout, so one build writes a cache at a time, and the lock is checked before
every publish — each manifest a task writes (against the lock's token, in the worker's process), each index,
every BUILD.json save, the ledger — so a build whose lock was taken over stops at its next publish with
:class:`~lyftprep.errors.LockLost`. Failures go to the ledger,
and a source's index is published only when every one of its shards is complete: nothing stale or partial is
ever served. The pieces: :mod:`~lyftprep.pipeline.plan` (what is stale, estimates), :mod:`~.execute` (Dask),
:mod:`~.stages` (the shard task), :mod:`~.index` (indices), :mod:`~.state` (BUILD.json, ledger),
:mod:`lyftprep.cache` (storage, manifests, the lock).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.lock import cache_lock
from lyftprep.cache.storage import open_cache_fs
from lyftprep.errors import LockLost
from lyftprep.pipeline.config import CatalogConfig
from lyftprep.pipeline.costs import record_costs
from lyftprep.pipeline.execute import run_jobs
from lyftprep.pipeline.index import write_index, write_noise_index
from lyftprep.pipeline.plan import BuildPlan, ShardJob, plan_build
from lyftprep.pipeline.stages import ShardResult
from lyftprep.pipeline.state import BuildState, append_ledger
from lyftprep.pipeline.tidy import remove_leftovers


@dataclass
class BuildReport:
    plan: BuildPlan
    ran: Counter
    failures: list[dict]
    seconds: float
    indices_written: list[str]
    quarantined: dict[str, list[dict]] = field(default_factory=dict)  # source -> scenes left out (all of them)
    warnings: dict[str, list[str]] = field(default_factory=dict)  # source -> what its stores lack (tolerated)

    @property
    def n_quarantined(self) -> int:
        return sum(len(v) for v in self.quarantined.values())

    @property
    def nothing_to_do(self) -> bool:
        return not self.plan.jobs and not self.plan.index_stale


def describe_plan(plan: BuildPlan, workers: int | None = None) -> list[str]:
    lines = []
    for stage in ("static", *sorted(k for k in plan.total if k != "static")):
        lines.append(f"  {stage:32s} {plan.stale[stage]:7d} of {plan.total[stage]:7d} shards to build")
    if plan.index_stale:
        lines.append(f"  {'index':32s} {len(plan.index_stale):7d} indices to write")
    short = sum(len(sp.quarantined) for sp in plan.sources.values())
    if short:
        lines.append(f"  {'quarantine':32s} {short:7d} scene(s) too short for a sample, left out")
    for sp in plan.sources.values():
        lines += [f"  warning: source {sp.name}: {w}" for w in sp.warnings]
    n = workers or max(1, os.cpu_count() or 1)
    est = plan.estimate
    basis = "this cache's measured costs" if plan.costs_calibrated else "reference costs (no build measured yet)"
    parts = ", ".join(f"{k} {v:.0f}" for k, v in sorted(est.seconds.items(), key=lambda kv: -kv[1]) if v >= 0.5)
    lines.append(
        f"  estimate: {est.bytes / 1e6:.1f} MB to write, {est.total_s:.0f} CPU-s (~{est.total_s / n:.0f} s on {n} "
        f"workers; {parts or 'nothing'}), from {basis}"
    )
    return lines


def map_rasters(cfg: CatalogConfig, fs: CacheFS, plan: BuildPlan, log=print) -> None:
    """Build each source's global map raster once (the ``map_raster`` stage), by the driver, into ``maps/`` of
    the cache's storage (uploaded with its manifest last to an object store)."""
    done = set()
    for sp in plan.sources.values():
        if sp.inputs is None or sp.inputs.map_pb is None or sp.map_fp in done:
            continue
        from lyftprep.maps.raster import RasterParams, build_raster_in
        from lyftprep.maps.reader import read_meta

        t = time.perf_counter()
        params = RasterParams(pixel_size_m=cfg.features.pixel_size_m)
        build_raster_in(fs, layout.MAPS, sp.inputs.map_pb, read_meta(sp.inputs.meta), params)
        done.add(sp.map_fp)
        name = sp.inputs.map_pb.rstrip("/").rsplit("/", 1)[-1]
        log(f"stage map_raster: {name} ready ({time.perf_counter() - t:.1f} s)")


class _Recorder:
    """Folds each finished task into BUILD.json's state as results arrive (saved at the end, and every
    ``save_every`` tasks so a killed build of hours keeps most of what it learned)."""

    def __init__(self, fs: CacheFS, state: BuildState, save_every: int = 200) -> None:
        self.fs, self.state, self.save_every, self.n = fs, state, save_every, 0

    def __call__(self, job: ShardJob, result: ShardResult) -> None:
        if any(f["error"] == LockLost.__name__ for f in result.failures):
            self.fs.before_publish()  # a task found the lock lost: the driver's check raises and the build stops
        spec = job.shard
        ran = set(result.ran)
        if "static" in ran:
            self.state.record(job.source, spec.key, "static", None, spec.static_fp)
        for s in job.tracks:
            ok = f"tracks:{s.name}" in ran
            self.state.record(job.source, spec.key, "tracks", s.name, spec.tracks_fp[s.name] if ok else None)
        for s in job.identity:
            ok = f"identity:{s.name}" in ran
            self.state.record(job.source, spec.key, "identity", s.name, spec.identity_fp[s.name] if ok else None)
        if not result.failures:
            record_costs(self.state, job, result)
        self.n += 1
        if self.n % self.save_every == 0:
            self.state.save(self.fs)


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
    fs = open_cache_fs(cfg.cache, cfg.storage_options)
    if dry_run:
        plan = plan_build(cfg, fs, noise, generate=False, log=log)
        return BuildReport(plan, Counter(), [], time.perf_counter() - t0, [])
    with cache_lock(fs, log) as lock:
        fs.publish_guard = lock.check  # every manifest, index, BUILD.json save and ledger line checks the lock
        if fs.exists(layout.RUNNING):  # the last build did not end: it may have left staged files behind
            removed = remove_leftovers(fs)
            if removed:
                log(f"removed {removed} unfinished file(s) left by an interrupted build")
        fs.write_bytes(layout.RUNNING, str(os.getpid()).encode())
        plan = plan_build(cfg, fs, noise, generate=True, log=log)
        for line in describe_plan(plan, workers):
            log(line)
        map_rasters(cfg, fs, plan, log)
        state = plan.state  # BUILD.json as planned, the current outputs recorded
        state.catalog = cfg.path
        results = run_jobs(plan.jobs, scheduler, workers, progress, on_result=_Recorder(fs, state), lock=lock.token())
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
        lock.check()  # a build whose lock was taken over publishes nothing more
        append_ledger(fs, failures)
        failed_sources = {f["source"] for f in failures}
        written = []
        quarantined: dict[str, list[dict]] = {}
        for name, sp in plan.sources.items():
            if sp.warnings:
                state.warnings[name] = sp.warnings
            else:
                state.warnings.pop(name, None)
            if name in failed_sources:
                continue
            if name in plan.index_stale:
                records = write_index(cfg, fs, sp)
                state.set_quarantined(name, records)
                append_ledger(fs, [{"kind": "quarantine", **r} for r in records])
                written.append(name)
            quarantined[name] = [r for rs in state.quarantined(name).values() for r in rs]
            for s in plan.settings:
                if f"{name}/{s.name}" in plan.index_stale:
                    write_noise_index(cfg, fs, sp, s)
                    written.append(f"{name}/{s.name}")
        if written:
            log(f"stage index: wrote {len(written)} index(es)")
        lock.check()
        state.save(fs)
        if plan.jobs:
            remove_leftovers(fs)  # every task has ended: what is still staged belongs to one that died
        fs.delete(layout.RUNNING)  # a clean end: the next build need not look for leftovers
        warnings = {n: sp.warnings for n, sp in plan.sources.items() if sp.warnings}
        return BuildReport(plan, ran, failures, time.perf_counter() - t0, written, quarantined, warnings)
