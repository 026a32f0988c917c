"""The work of each shard-level stage, as run inside one Dask task per shard (see :mod:`lyftprep.pipeline.dag`).

A task reads its scenes once, runs whichever of its stages are stale, publishes each output atomically, and
returns only a small summary (the outputs stay on disk where the worker wrote them).
"""

from __future__ import annotations

import functools
import os
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
import polars as pl

from lyftprep.errors import BadInputError
from lyftprep.features.config import FeatureParams
from lyftprep.io import open_store
from lyftprep.pipeline.faults import fault_point
from lyftprep.pipeline.publish import publish, staging_dir, write_manifest
from lyftprep.scene import Scene
from lyftprep.schemas.shards import TRACKS
from lyftprep.shards.features import (
    plan_shard,
    true_history_index,
    write_identity_shard,
    write_static_shard,
)
from lyftprep.tracking.settings import NoiseSetting, assign_identities
from lyftprep.tracking.table import tracks_frame


@dataclass(frozen=True)
class ShardJob:
    """Everything a worker needs to build one shard's stale stages (picklable, small)."""

    source: str
    split: str
    store: str
    scenes: tuple[int, ...]
    shard: str
    source_dir: str
    params: FeatureParams
    map_pb: str | None
    meta: str | None
    static_fp: str | None  # None: the static stage is current
    tracks: tuple[tuple[NoiseSetting, str], ...] = ()  # stale (setting, fingerprint)
    identity: tuple[tuple[NoiseSetting, str, str], ...] = ()  # stale (setting, tracks fp, fingerprint)


@dataclass
class ShardResult:
    shard: str
    source: str
    ran: list[str] = field(default_factory=list)  # "static", "tracks:none", "identity:none", ...
    failures: list[dict] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    samples: int = 0


def static_dir(source_dir: str, shard: str) -> str:
    return os.path.join(source_dir, "static", shard)


def tracks_dir(source_dir: str, setting: str, shard: str) -> str:
    return os.path.join(source_dir, "tracks", setting, shard)


def identity_dir(source_dir: str, setting: str, shard: str) -> str:
    return os.path.join(source_dir, "identity", setting, shard)


@functools.lru_cache(maxsize=8)
def _store(path: str):
    return open_store(path)


@functools.lru_cache(maxsize=4)
def _light_encoder(map_pb: str, meta: str):
    from lyftprep.maps.lights import LightStateEncoder, light_groups
    from lyftprep.maps.reader import read_meta, read_semantic_map

    groups, _ = light_groups(read_semantic_map(map_pb, read_meta(meta)))
    return LightStateEncoder(groups)


def _limit_threads() -> None:
    """One Dask worker thread per core: keep zarr's and OpenCV's own pools from oversubscribing it."""
    import cv2
    import zarr

    cv2.setNumThreads(1)
    zarr.config.set({"async.concurrency": 2, "threading.max_workers": 1})


def read_scenes(store_path: str, scenes: tuple[int, ...]) -> list[Scene]:
    store = _store(store_path)
    return [store.read_scene(s, validate=True) for s in scenes]


def _write_parquet(df: pl.DataFrame, path: str) -> None:
    df.write_parquet(path, compression="zstd", compression_level=3, statistics=True)


def build_tracks(job: ShardJob, scenes: list[Scene], setting: NoiseSetting, fingerprint: str) -> None:
    final = tracks_dir(job.source_dir, setting.name, job.shard)
    tmp = staging_dir(final)
    tables, stats = [], []
    for scene in scenes:
        ident = assign_identities(scene, setting)
        tables.append(tracks_frame(scene, ident))
        stats.append({"scene_index": scene.scene_index, **{k: _jsonable(v) for k, v in ident.stats.items()}})
    df = pl.concat(tables) if tables else pl.DataFrame(schema=TRACKS.polars_schema())
    _write_parquet(df, os.path.join(tmp, "tracks.parquet"))
    fault_point("tracks.before-manifest")
    write_manifest(tmp, "tracks", fingerprint, {"tracks": df.height}, {"setting": setting.name, "stats": stats})
    publish(tmp, final)


def read_tracks(source_dir: str, setting: str, shard: str) -> pl.DataFrame:
    return pl.read_parquet(os.path.join(tracks_dir(source_dir, setting, shard), "tracks.parquet"))


def _shard_structure(job: ShardJob, scenes: list[Scene], shared: dict) -> tuple:
    """The shard's plan and true history, computed once per task and shared by the static and identity stages."""
    if "plan" not in shared:
        shared["plan"] = plan_shard(scenes, job.params)
        shared["truth"] = true_history_index(scenes, job.params, shared["plan"])
    return shared["plan"], shared["truth"]


def build_static(job: ShardJob, scenes: list[Scene], shared: dict) -> int:
    final = static_dir(job.source_dir, job.shard)
    tmp = staging_dir(final)
    light_state = None
    if job.map_pb is not None and job.meta is not None:
        from lyftprep.maps.lights import light_state_for_frame

        encoder = _light_encoder(job.map_pb, job.meta)

        def light_state(scene: Scene, frame: int) -> np.ndarray:
            return light_state_for_frame(encoder, scene, frame)

    plan, truth = _shard_structure(job, scenes, shared)
    samples, agents, plan = write_static_shard(
        tmp, scenes, job.params, job.split, job.shard, light_state, plan=plan, truth=truth
    )
    fault_point("static.mid-write")
    _write_parquet(samples, os.path.join(tmp, "samples.parquet"))
    _write_parquet(agents, os.path.join(tmp, "agents.parquet"))
    write_manifest(
        tmp,
        "static",
        job.static_fp or "",
        {"samples": samples.height, "agents": agents.height},
        {"dims": plan.dims, "scenes": list(job.scenes)},
    )
    fault_point("static.before-publish")
    publish(tmp, final)
    return samples.height


def build_identity(job: ShardJob, scenes: list[Scene], setting: NoiseSetting, fingerprint: str, shared: dict) -> None:
    """One setting's identity group; ``shared`` carries the shard's plan and true history across settings."""
    final = identity_dir(job.source_dir, setting.name, job.shard)
    tracks = read_tracks(job.source_dir, setting.name, job.shard)
    ids = []
    for scene in scenes:
        sub = tracks.filter(pl.col("scene_index") == scene.scene_index).sort("agent_row")
        track_id = sub["track_id"].to_numpy()
        if track_id.shape[0] != scene.n_agents:
            raise RuntimeError(
                f"tracks of scene {scene.scene_index} have {track_id.shape[0]} rows, not {scene.n_agents}"
            )
        ids.append(track_id)
    tmp = staging_dir(final)
    plan, truth = _shard_structure(job, scenes, shared)
    rows = write_identity_shard(tmp, scenes, ids, job.params, plan, truth)
    _write_parquet(rows, os.path.join(tmp, "agents_noise.parquet"))
    write_manifest(tmp, "identity", fingerprint, {"agents": rows.height}, {"setting": setting.name, "dims": plan.dims})
    publish(tmp, final)


def run_shard(job: ShardJob) -> ShardResult:
    """Build the job's stale stages in DAG order; failures are recorded per stage, never raised."""
    _limit_threads()
    result = ShardResult(shard=job.shard, source=job.source)

    def fail(stage: str, exc: BaseException) -> None:
        result.failures.append(
            {
                "source": job.source,
                "shard": job.shard,
                "scenes": list(job.scenes),
                "stage": stage,
                "error": type(exc).__name__,
                "bad_input": isinstance(exc, BadInputError),
                "message": str(exc),
                "traceback": "" if isinstance(exc, BadInputError) else traceback.format_exc(limit=6),
            }
        )

    t0 = time.perf_counter()
    try:
        scenes = read_scenes(job.store, job.scenes)
    except Exception as exc:
        fail("scenes", exc)
        return result
    result.seconds["scenes"] = time.perf_counter() - t0
    tracks_failed: set[str] = set()
    shared: dict = {}  # the shard's sample structure, computed once for every stage of the task
    for setting, fp in job.tracks:
        t = time.perf_counter()
        try:
            build_tracks(job, scenes, setting, fp)
            result.ran.append(f"tracks:{setting.name}")
        except Exception as exc:
            fail(f"tracks:{setting.name}", exc)
            tracks_failed.add(setting.name)
        result.seconds[f"tracks:{setting.name}"] = time.perf_counter() - t
        fault_point("between-stages")
    if job.static_fp is not None:
        t = time.perf_counter()
        try:
            result.samples = build_static(job, scenes, shared)
            result.ran.append("static")
        except Exception as exc:
            fail("static", exc)
        result.seconds["static"] = time.perf_counter() - t
        fault_point("between-stages")
    for setting, _, fp in job.identity:
        if setting.name in tracks_failed:
            continue
        t = time.perf_counter()
        try:
            build_identity(job, scenes, setting, fp, shared)
            result.ran.append(f"identity:{setting.name}")
        except Exception as exc:
            fail(f"identity:{setting.name}", exc)
        result.seconds[f"identity:{setting.name}"] = time.perf_counter() - t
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
