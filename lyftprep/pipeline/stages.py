"""The work of each shard-level stage, as run inside one Dask task per shard (see :mod:`lyftprep.pipeline.dag`).

A task reads its scenes once, runs whichever of its stages are stale (tracks per setting, then the
identity-free features, then each setting's identities), writes each output's files and then its manifest
(:mod:`lyftprep.cache.manifest`), and returns only a small summary: the outputs stay where the worker wrote them.
"""

from __future__ import annotations

import functools
import os
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
import polars as pl

from lyftprep.cache import layout
from lyftprep.cache.manifest import StageOutput
from lyftprep.cache.storage import open_cache_fs
from lyftprep.errors import BadInputError, CacheError, LockLost, SceneError
from lyftprep.features.label_bits import LABEL_ARRAYS, decode_block_list
from lyftprep.features.samples import IdentityBlock
from lyftprep.io import open_store
from lyftprep.pipeline.faults import fault_point
from lyftprep.pipeline.parquet import write_table
from lyftprep.pipeline.plan import ShardJob, quarantine_record
from lyftprep.scene import Scene
from lyftprep.schemas.shards import (
    AGENT_DETECTION_INDEX,
    AGENT_INDEX,
    AGENT_NOISE_INDEX,
    DETECTIONS,
    SAMPLE_INDEX,
    TRACK_ROWS,
    TRACKS_DIFF,
)
from lyftprep.shards.detections import detections_frame, noisy_rows, scene_rows, write_detection_shard
from lyftprep.shards.features import ShardPlan, plan_shard, true_identities, write_identity_shard, write_static_shard
from lyftprep.tracking.composition import run_setting
from lyftprep.tracking.perception import apply_parts
from lyftprep.tracking.settings import NoiseSetting, assign_identities
from lyftprep.tracking.table import TRACKS_SCHEMA, apply_tracks_diff, track_rows_frame, tracks_diff, tracks_frame


@dataclass
class ShardResult:
    shard: str
    source: str
    ran: list[str] = field(default_factory=list)  # "static", "tracks:none", "identity:none", ...
    failures: list[dict] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)  # per stage, "scenes" (reading), "task" (wall)
    bytes: dict[str, int] = field(default_factory=dict)  # per stage output written
    quarantined: list[dict] = field(default_factory=list)  # scenes left out (their values fail validation)


@functools.lru_cache(maxsize=8)
def _store(path: str):
    return open_store(path)


@functools.lru_cache(maxsize=4)
def _light_encoder(map_pb: str, meta: str):
    from lyftprep.maps.lights import LightStateEncoder, light_groups
    from lyftprep.maps.reader import read_meta, read_semantic_map

    groups, _ = light_groups(read_semantic_map(map_pb, read_meta(meta)))
    return LightStateEncoder(groups)


@functools.cache
def prepare_worker() -> None:
    """Once per worker process: threads and memory set for one task at a time on one core.

    * zarr's, OpenCV's and BLAS's own thread pools at one thread, so they do not oversubscribe the core;
    * glibc's malloc keeps freed blocks below 64 MiB for reuse. Dask's nanny starts workers with
      ``MALLOC_TRIM_THRESHOLD_=65536``, which also turns off glibc's adaptive mmap threshold: every raster
      buffer (a 512² × 11 label stack is 2.9 MB) was then mapped, faulted in page by page and unmapped once per
      sample — a fifth of the build's CPU time in system calls (BENCHMARKS.md, "CLI path").
    """
    import cv2
    import zarr

    _keep_freed_memory()

    cv2.setNumThreads(1)
    zarr.config.set({"async.concurrency": 2, "threading.max_workers": 1})
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # numpy's BLAS is barely used here; OMP_NUM_THREADS covers the common builds
        os.environ.setdefault("OMP_NUM_THREADS", "1")


def _keep_freed_memory(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20) -> None:
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, mmap_threshold)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, trim_threshold)  # M_TRIM_THRESHOLD
    except (OSError, AttributeError):  # not glibc: its allocator has its own policy
        pass


def read_scenes(store_path: str, scenes: tuple[int, ...], strict: bool = True) -> tuple[list[Scene], list[SceneError]]:
    """The shard's scenes, validated; unless ``strict`` a scene whose values fail validation is left out and
    returned as its error (a problem of the store's structure is raised either way)."""
    store = _store(store_path)
    good, bad = [], []
    for s in scenes:
        try:
            good.append(store.read_scene(s, validate=True))
        except SceneError as exc:
            if strict:
                raise
            bad.append(exc)
    return good, bad


class ShardTask:
    """One shard job being run: its scenes, and what the stages computed that later stages reuse."""

    def __init__(self, job: ShardJob, lock=None) -> None:
        self.job = job
        self.fs = open_cache_fs(job.cache, job.storage_options)
        if lock is not None:  # the build's lock token: every manifest this task publishes is checked against it
            self.fs.publish_guard = functools.partial(lock.verify, self.fs)
        self.scenes: list[Scene] = []
        self.tracks: dict[str, pl.DataFrame] = {}  # tracks built by this task, by setting
        self.quarantined: list[dict] = []  # quarantine records of the scenes left out
        self._plan: ShardPlan | None = None
        self._truth: IdentityBlock | None = None

    def output(self, stage: str, setting: str | None, fingerprint: str) -> StageOutput:
        j = self.job
        return StageOutput(self.fs, layout.stage_prefix(j.source, stage, setting), j.shard.key, stage, fingerprint)

    def structure(self) -> tuple[ShardPlan, IdentityBlock]:
        """The shard's sample plan and its dataset identities' indices, computed once and shared by the static and
        identity stages."""
        if self._plan is None:
            light_state = None
            if self.job.map_pb is not None and self.job.meta is not None:
                from lyftprep.maps.lights import light_state_for_frame

                encoder = _light_encoder(self.job.map_pb, self.job.meta)

                def light_state(scene: Scene, frame: int) -> np.ndarray:
                    return light_state_for_frame(encoder, scene, frame)

            frames = self.job.shard.frames
            chosen = None if frames is None else [np.asarray(f, dtype=np.int64) for f in frames]
            self._plan = plan_shard(self.scenes, self.job.params, light_state, chosen)
            self._truth = true_identities(self.scenes, self.job.params, self._plan)
        assert self._truth is not None
        return self._plan, self._truth

    # ---- stages ---------------------------------------------------------------------------------------------
    def build_tracks(self, setting: NoiseSetting) -> int:
        out = self.output("tracks", setting.name, self.job.shard.tracks_fp[setting.name])
        tables, stats = [], []
        detection = setting.kind == "detection"
        for scene in self.scenes:
            if detection:  # the noisy rows and their identities (DETECTIONS: the tracks columns, then the boxes)
                det, ident = run_setting(scene, setting)
                thr = setting.identity.label_threshold
                store = self.job.shard.store_index
                tables.append(detections_frame(scene, det, ident.track_id, ident.confirmed, store, thr))
                ident_stats = {**det.stats, **ident.stats}
            else:
                ident = assign_identities(scene, setting)
                tables.append(tracks_frame(scene, ident, self.job.shard.store_index))
                ident_stats = ident.stats
            stats.append({"scene_index": scene.scene_index, **{k: _jsonable(v) for k, v in ident_stats.items()}})
        empty = DETECTIONS.polars_schema() if detection else TRACKS_SCHEMA
        df = pl.concat(tables) if tables else pl.DataFrame(schema=empty)
        staging = out.staging("tracks.parquet")
        # a detection setting's noisy rows are new rows, stored whole; identities are stored as their differences
        if detection:
            write_table(df, staging, DETECTIONS)
        else:
            write_table(tracks_diff(df), staging, TRACKS_DIFF)
        out.add("tracks.parquet", staging)
        fault_point("tracks.before-manifest")
        m = out.publish({"tracks": df.height}, {"setting": setting.name, "stats": stats})
        self.tracks[setting.name] = df
        return int(m["bytes"])

    def build_static(self) -> int:
        j = self.job
        out = self.output("static", None, j.shard.static_fp)
        plan, truth = self.structure()
        features = out.staging("features.zarr.zip")
        samples, agents = write_static_shard(
            features, self.scenes, j.params, j.split, j.shard.key, plan, truth, j.shard.store_index
        )
        fault_point("static.mid-write")
        out.add("features.zarr.zip", features)
        for part, df, table in (("samples.parquet", samples, SAMPLE_INDEX), ("agents.parquet", agents, AGENT_INDEX)):
            staging = out.staging(part)
            write_table(df, staging, table)
            out.add(part, staging)
        staging = out.staging("track_rows.parquet")
        write_table(self.track_rows(), staging, TRACK_ROWS)
        out.add("track_rows.parquet", staging)
        fault_point("static.before-publish")
        m = out.publish(
            {"samples": samples.height, "agents": agents.height},
            {
                "dims": plan.dims,
                "scenes": [s.scene_index for s in self.scenes],  # the scenes it holds
                "store_index": j.shard.store_index,
                "quarantined": self.quarantined,  # the scenes of its block it left out, and why
            },
        )
        return int(m["bytes"])

    def track_rows(self) -> pl.DataFrame:
        """The dataset's rows of the task's scenes (``TRACK_ROWS``), in agent-row order."""
        rows = [track_rows_frame(scene, self.job.shard.store_index) for scene in self.scenes]
        return pl.concat(rows) if rows else pl.DataFrame(schema=TRACK_ROWS.polars_schema())

    def tracks_of(self, setting: NoiseSetting) -> pl.DataFrame:
        """The full tracks table of ``setting``: built by this task, or read back: an identity setting's stored
        diff applied to the scenes' own rows (the scenes are in memory: the static stage's copy of them is not
        needed here), a detection setting's noisy rows (DETECTIONS) as stored."""
        if setting.name in self.tracks:
            return self.tracks[setting.name]
        j = self.job
        fp = j.shard.tracks_fp[setting.name]
        key = layout.part_key(j.source, "tracks", setting.name, j.shard.key, fp, "tracks.parquet")
        what = f"tracks file '{self.fs.path(key)}'"
        try:
            stored = pl.read_parquet(self.fs.local(key))
        except (OSError, pl.exceptions.ComputeError) as exc:
            raise CacheError(what, f"unreadable ({exc}); rerun `lyftprep build`") from exc
        if setting.kind == "detection":
            return stored
        return apply_tracks_diff(self.track_rows(), stored, what)

    def build_identity(self, setting: NoiseSetting) -> int:
        j = self.job
        out = self.output("identity", setting.name, j.shard.identity_fp[setting.name])
        tracks = self.tracks_of(setting)
        if setting.kind == "detection":
            return self._build_detection(setting, out, tracks)
        ids = []
        by_scene = tracks.partition_by("scene_index", as_dict=True, maintain_order=True)
        for scene in self.scenes:
            sub = by_scene.get((scene.scene_index,))
            track_id = np.zeros(0, dtype=np.int64) if sub is None else sub.sort("agent_row")["track_id"].to_numpy()
            if track_id.shape[0] != scene.n_agents:
                raise CacheError(
                    f"tracks of scene {scene.scene_index} (setting {setting.name})",
                    f"{track_id.shape[0]} rows, not the scene's {scene.n_agents}; rerun `lyftprep build`",
                )
            ids.append(track_id)
        plan, truth = self.structure()
        features = out.staging("identity.zarr.zip")
        rows = write_identity_shard(features, self.scenes, ids, j.params, plan, truth)
        return _publish_identity(out, features, rows, setting, plan)

    def _static_blocks(self):
        """offset → the shard's static label blocks (numbers, blocks), read back from its static output when that
        is in the cache (label blocks depend on the scenes and the features only, both in the identity stage's
        fingerprint); None when it is not readable here (the stage then draws them)."""
        from lyftprep.shards.arrays import ArrayGroupReader

        j = self.job
        key = layout.part_key(j.source, "static", None, j.shard.key, j.shard.static_fp, "features.zarr.zip")
        try:
            if not self.fs.exists(key):
                return None
            reader = ArrayGroupReader(self.fs.local(key))
            reader.read(LABEL_ARRAYS[0], 0)
        except Exception:  # an unreadable static file is the static stage's to report; draw instead
            return None

        def blocks(offset: int):
            got = reader.read_many(LABEL_ARRAYS, offset)
            return decode_block_list(*(got[k] for k in LABEL_ARRAYS))

        return blocks

    def _build_detection(self, setting: NoiseSetting, out: StageOutput, table: pl.DataFrame) -> int:
        """A detection-noise setting's per-sample group from its noisy rows: the noise is re-applied (pure and
        seeded: cheap), the identities (a tracker's, say: not cheap) are the table's."""
        j = self.job
        by_scene = table.partition_by("scene_index", as_dict=True, maintain_order=True)
        noisy = []
        for scene in self.scenes:
            det = apply_parts(scene, list(setting.parts), setting.seed)
            sub = by_scene.get((scene.scene_index,))
            n = 0 if sub is None else sub.height
            src = np.zeros(0, np.int64) if sub is None else sub["agent_row"].to_numpy()
            expected = np.where(det.source_row >= 0, det.source_row + scene.agent_row0, -1)
            if n != det.scene.n_agents or not np.array_equal(src, expected):
                raise CacheError(
                    f"detections of scene {scene.scene_index} (setting {setting.name})",
                    f"{n} rows that do not match the setting's {det.scene.n_agents} noisy rows; rerun `lyftprep build`",
                )
            track_id = np.zeros(0, np.int64) if sub is None else sub["track_id"].to_numpy()
            thr = setting.identity.label_threshold
            noisy.append((noisy_rows(scene, det), scene_rows(scene, det, track_id, thr)))
        plan, truth = self.structure()
        features = out.staging("identity.zarr.zip")
        rows = write_detection_shard(features, self.scenes, noisy, j.params, list(plan.structures), plan.dims, truth,
                                     self._static_blocks())  # fmt: skip
        return _publish_identity(out, features, rows, setting, plan)


def _publish_identity(out: StageOutput, features: str, rows: pl.DataFrame, setting: NoiseSetting, plan) -> int:
    """An identity stage's outputs (its group and its per-agent rows) added and published; the bytes written."""
    out.add("identity.zarr.zip", features)
    staging = out.staging("agents_noise.parquet")
    write_table(rows, staging, AGENT_DETECTION_INDEX if setting.kind == "detection" else AGENT_NOISE_INDEX)
    out.add("agents_noise.parquet", staging)
    m = out.publish({"agents": rows.height}, {"setting": setting.name, "dims": plan.dims})
    return int(m["bytes"])


def failure_record(job: ShardJob, stage: str, exc: BaseException, trace: str = "") -> dict:
    """One failed stage of a shard job, as the ledger and the build report record it."""
    return {
        "source": job.source,
        "shard": job.shard.key,
        "store": job.shard.store,
        "scenes": [job.shard.scenes[0], job.shard.scenes[-1]],
        "stage": stage,
        "error": type(exc).__name__,
        "bad_input": isinstance(exc, BadInputError),
        "message": str(exc),
        "traceback": trace,
    }


def run_shard(job: ShardJob, lock=None) -> ShardResult:
    """Build the job's stale stages in DAG order; failures are recorded per stage, never raised. ``lock``: the
    build's lock token; once it is lost (:class:`~lyftprep.errors.LockLost` at a publish, recorded as the stage's
    failure) the task builds nothing more, and the driver stops the build."""
    prepare_worker()
    t_task = time.perf_counter()
    task = ShardTask(job, lock)
    result = ShardResult(shard=job.shard.key, source=job.source)

    def fail(stage: str, exc: BaseException) -> None:
        trace = "" if isinstance(exc, BadInputError) else traceback.format_exc(limit=6)
        result.failures.append(failure_record(job, stage, exc, trace))

    def timed(stage: str, fn, *args):
        t = time.perf_counter()
        try:
            value = fn(*args)
            result.ran.append(stage)
            return value
        except Exception as exc:
            fail(stage, exc)
            return None
        finally:
            result.seconds[stage] = time.perf_counter() - t

    t = time.perf_counter()
    try:
        task.scenes, bad = read_scenes(job.shard.store, job.shard.scenes, strict=job.strict)
    except Exception as exc:
        fail("scenes", exc)
        return result
    spec = job.shard
    task.quarantined = [
        quarantine_record(e, job.source, spec.store_index, spec.key, spec.static_fp, "scenes") for e in bad
    ]
    result.quarantined = task.quarantined
    result.seconds["scenes"] = time.perf_counter() - t

    def lost() -> bool:
        return any(f["error"] == LockLost.__name__ for f in result.failures)

    for setting in job.tracks:
        if lost():
            return result
        written = timed(f"tracks:{setting.name}", task.build_tracks, setting)
        if written is not None:
            result.bytes[f"tracks:{setting.name}"] = written
        fault_point("between-stages")
    if job.static and not lost():
        written = timed("static", task.build_static)
        if written is not None:
            result.bytes["static"] = written
        fault_point("between-stages")
    failed = {f["stage"] for f in result.failures}
    for setting in job.identity:
        if lost():
            return result
        if f"tracks:{setting.name}" in failed:
            continue
        written = timed(f"identity:{setting.name}", task.build_identity, setting)
        if written is not None:
            result.bytes[f"identity:{setting.name}"] = written
    result.seconds["task"] = time.perf_counter() - t_task
    return result


def _jsonable(v):
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v
