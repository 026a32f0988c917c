"""Planning a build: the shards of every source, their fingerprints, what is stale, and what it will cost.

O(scenes) with a small constant, reading no scene: one pass over each store's ``frames`` for the scenes' row
ranges, one listing per array for chunk sizes, one listing per stage folder for what the cache holds, and
``BUILD.json`` for the fingerprints of outputs already complete (so an unchanged catalog reads no manifest).
"""

from __future__ import annotations

import functools
import os
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.manifest import has_fingerprint, read_manifest
from lyftprep.cache.options import StorageOptions
from lyftprep.cache.paths import sha256_path
from lyftprep.errors import CatalogError, SceneError
from lyftprep.features.config import FeatureParams
from lyftprep.features.selection import sample_frames
from lyftprep.io import open_store
from lyftprep.pipeline import dag
from lyftprep.pipeline.config import CatalogConfig, ShardConfig, SourceConfig, store_tag
from lyftprep.pipeline.costs import CostModel
from lyftprep.pipeline.fingerprint import digest
from lyftprep.pipeline.inputs import SourceInputs, resolve_inputs
from lyftprep.pipeline.state import BuildState
from lyftprep.tracking.settings import NoiseSetting


@dataclass(frozen=True)
class ShardSpec:
    """One shard: a block of consecutive scenes of one store, and the fingerprint of each of its outputs."""

    key: str
    store_index: int
    store: str
    scenes: tuple[int, ...]
    n_samples: int
    n_agent_rows: int
    scenes_fp: str
    static_fp: str
    tracks_fp: dict[str, str]
    identity_fp: dict[str, str]
    # per scene, its sample frames where a source ``mask:`` chooses them (evaluation.masks); None: the default rule
    frames: tuple[tuple[int, ...], ...] | None = None


@dataclass(frozen=True)
class ShardJob:
    """Everything a worker needs to build one shard's stale stages (picklable, small)."""

    cache: str
    source: str
    split: str
    shard: ShardSpec
    params: FeatureParams
    map_pb: str | None
    meta: str | None
    static: bool  # the static stage is stale
    tracks: tuple[NoiseSetting, ...] = ()  # settings whose tracks are stale
    identity: tuple[NoiseSetting, ...] = ()  # settings whose identity output is stale
    storage_options: StorageOptions = field(default_factory=StorageOptions)  # a URL cache's fsspec options
    strict: bool = False  # a bad scene fails the shard (``--strict``) instead of being quarantined


@dataclass
class SourcePlan:
    name: str
    inputs: SourceInputs | None
    split: str
    shards: list[ShardSpec]
    map_fp: str | None
    # scenes planning left out (too short for a sample), as quarantine records; the shard tasks add the scenes
    # whose values fail validation (recorded in their static manifests)
    quarantined: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # what its stores lack and the build tolerates

    @property
    def index_fp(self) -> str:
        return dag.index_fingerprint([s.static_fp for s in self.shards])

    def noise_index_fp(self, setting: str) -> str:
        return dag.noise_index_fingerprint([s.identity_fp[setting] for s in self.shards], self.index_fp)


@dataclass
class Estimate:
    """Bytes to write and CPU-seconds to spend, split the way the cost model counts them."""

    bytes: float = 0.0
    seconds: Counter = field(default_factory=Counter)

    @property
    def total_s(self) -> float:
        return float(sum(self.seconds.values()))


@dataclass
class BuildPlan:
    sources: dict[str, SourcePlan]
    settings: tuple[NoiseSetting, ...]
    jobs: list[ShardJob]
    stale: Counter = field(default_factory=Counter)
    total: Counter = field(default_factory=Counter)
    index_stale: list[str] = field(default_factory=list)  # "source" or "source/setting"
    estimate: Estimate = field(default_factory=Estimate)
    costs_calibrated: bool = False
    # BUILD.json as planning read it, with every output planning found current recorded (so the next plan reads
    # none of their manifests); the build saves it
    state: BuildState = field(default_factory=BuildState)


def map_fingerprint(inputs: SourceInputs | None) -> str | None:
    if inputs is None or inputs.map_pb is None or inputs.meta is None:
        return None
    return _file_digest(inputs.map_pb, inputs.meta, _stamp(inputs.map_pb), _stamp(inputs.meta))


def _stamp(path: str) -> tuple[int, int] | None:
    """(size, mtime) of a local file: part of the digest cache's key, so an edited map is hashed again."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_size, st.st_mtime_ns


@functools.lru_cache(maxsize=16)
def _file_digest(map_pb: str, meta: str, *_stamps) -> str:
    return digest("map", sha256_path(map_pb), sha256_path(meta))


def select_settings(cfg: CatalogConfig, noise: list[str] | None) -> tuple[NoiseSetting, ...]:
    if not noise:
        return cfg.noise
    return tuple(cfg.setting(n) for n in dict.fromkeys(noise))


@functools.lru_cache(maxsize=4096)
def _samples_for(n_frames: int, params: FeatureParams) -> int:
    return int(sample_frames(n_frames, params).size)


def scenes_per_shard(shards: ShardConfig, samples_per_scene: np.ndarray, rows_per_scene: np.ndarray) -> int:
    """The block size of a store: fixed by the catalog, or its sample target / the store's median scene."""
    if shards.scenes_per_shard is not None:
        return shards.scenes_per_shard
    med_samples = max(float(np.median(samples_per_scene)), 1.0) if samples_per_scene.size else 1.0
    med_rows = max(float(np.median(rows_per_scene)), 1.0) if rows_per_scene.size else 1.0
    by_samples = round(shards.samples_per_shard / med_samples)
    by_rows = shards.max_agent_rows_per_shard // med_rows
    return int(max(1, min(by_samples, by_rows)))


def short_scenes(store_path: str, frames: np.ndarray, scenes: np.ndarray, params: FeatureParams,
                 source: str) -> list[SceneError]:  # fmt: skip
    """The scenes too short for one sample (past + present + future frames), each as a :class:`SceneError`."""
    need = params.min_history_frames + 1 + params.min_future_frames
    n = frames[scenes, 1] - frames[scenes, 0]
    out = []
    for i in np.flatnonzero(n < need):
        s = int(scenes[i])
        if n[i] <= 0:
            out.append(SceneError(store_path, s, "empty scene (no frames)"))
            continue
        out.append(SceneError(store_path, s,
            f"scene has {int(n[i])} frame(s), shorter than one sample needs ({params.min_history_frames} past "
            f"+ 1 + {params.min_future_frames} future); drop it with sources.{source}.exclude_scenes",
        ))  # fmt: skip
    return out


def quarantine_record(error: SceneError, source: str, store_index: int, shard: str, fingerprint: str | None,
                      stage: str) -> dict:  # fmt: skip
    """A quarantined scene as the ledger, BUILD.json and ``index.json`` record it: where, why, and the shard
    (with its static fingerprint) whose build left it out; ``stage`` is ``plan`` or ``scenes`` (a shard task)."""
    return {"source": source, "store_index": store_index, **error.record(), "shard": shard,
            "fingerprint": fingerprint, "stage": stage}  # fmt: skip


def plan_source_shards(
    cfg: CatalogConfig, source: SourceConfig, inputs: SourceInputs, settings: tuple[NoiseSetting, ...],
    map_fp: str | None, quarantined: list[dict] | None = None, warnings: list[str] | None = None,
) -> list[ShardSpec]:  # fmt: skip
    """The shards of one source, store after store, each a block of consecutive scenes of its store.

    A scene too short for a sample is left out of its block (``quarantined`` gets its record) unless the catalog
    is strict (the first one is the error). Its block keeps its key and every other scene its ``scene_index``;
    the block's fingerprint covers the scenes it holds, so only that block's outputs change."""
    shards: list[ShardSpec] = []
    budget = source.max_scenes
    by_name = {s.name: s for s in settings}
    for store_index, path in enumerate(inputs.stores):
        if budget is not None and budget <= 0:
            break
        store = open_store(path)
        ranges = store.scene_row_ranges()
        frames = ranges["frames"]
        excluded = set(source.exclude_scenes[store_index]) if store_index < len(source.exclude_scenes) else set()
        scenes = np.array([s for s in range(store.n_scenes) if s not in excluded], dtype=np.int64)
        if budget is not None:
            scenes = scenes[:budget]
            budget -= scenes.size
        if warnings is not None:
            warnings += store.warnings
        if scenes.size == 0:
            continue
        short = short_scenes(store.path, frames, scenes, cfg.features, source.name)
        if short and cfg.strict:
            raise short[0]
        if short:
            scenes = np.setdiff1d(scenes, [e.scene for e in short])
        if scenes.size == 0:
            _quarantine_all(quarantined, short, source.name, store_index, path)
            continue
        n_frames = frames[:, 1] - frames[:, 0]
        chosen = _mask_frames(source, store, frames) if source.mask is not None else None
        if chosen is None:
            samples = np.array([_samples_for(int(n_frames[s]), cfg.features) for s in scenes], dtype=np.int64)
        else:
            samples = np.array([chosen[s].size for s in scenes], dtype=np.int64)
        rows = (ranges["agents"][:, 1] - ranges["agents"][:, 0])[scenes]
        per = scenes_per_shard(cfg.shards, samples, rows)
        tag = store_tag(path)
        block = scenes // per
        if quarantined is not None:
            for e in short:
                b = e.scene // per
                key = layout.shard_key(tag, b * per, b * per + per - 1)
                quarantined.append(quarantine_record(e, source.name, store_index, key, None, "plan"))
        cuts = np.flatnonzero(np.diff(block)) + 1
        for part in np.split(np.arange(scenes.size), cuts):
            group = scenes[part]
            first, last = int(group[0]), int(group[-1])
            span = {
                name: (int(r[first, 0]), int(r[last, 1])) for name, r in ranges.items()
            }  # the rows the block's scenes read (excluded scenes between them included: conservative)
            scenes_fp = dag.scenes_fingerprint(store.rows_digest(span, group.tolist()))
            tracks_fp = {n: dag.tracks_fingerprint(scenes_fp, s) for n, s in by_name.items()}
            static_fp = dag.static_fingerprint(scenes_fp, cfg.features, map_fp, source.split)
            identity_fp = {n: dag.identity_fingerprint(scenes_fp, cfg.features, fp) for n, fp in tracks_fp.items()}
            group_frames = None
            if chosen is not None:  # the samples are the mask's frames: they are part of both outputs' inputs
                group_frames = tuple(tuple(int(f) for f in chosen[s]) for s in group)
                static_fp = digest("masked-frames", static_fp, group_frames)
                identity_fp = {n: digest("masked-frames", fp, group_frames) for n, fp in identity_fp.items()}
            shards.append(
                ShardSpec(
                    key=layout.shard_key(tag, int(block[part[0]]) * per, int(block[part[0]]) * per + per - 1),
                    store_index=store_index,
                    store=path,
                    scenes=tuple(int(s) for s in group),
                    n_samples=int(samples[part].sum()),
                    n_agent_rows=int(rows[part].sum()),
                    scenes_fp=scenes_fp,
                    static_fp=static_fp,
                    tracks_fp=tracks_fp,
                    identity_fp=identity_fp,
                    frames=group_frames,
                )
            )
    if not shards:
        left_out = f" ({len(quarantined)} quarantined: {quarantined[0]['reason']})" if quarantined else ""
        raise CatalogError(f"source '{source.name}'", f"no scenes to build in {', '.join(inputs.stores)}{left_out}")
    return shards


def _quarantine_all(quarantined: list[dict] | None, short: list[SceneError], source: str, store_index: int,
                    path: str) -> None:  # fmt: skip
    """A store none of whose scenes can give a sample: every one is quarantined (it has no shard)."""
    if quarantined is not None:
        tag = store_tag(path)
        quarantined += [
            quarantine_record(e, source, store_index, layout.shard_key(tag, e.scene, e.scene), None, "plan")
            for e in short
        ]


def _mask_frames(source: SourceConfig, store, scene_frames: np.ndarray) -> list[np.ndarray]:
    """Per scene of the source's store, the frames its ``mask:`` selects (frames holding masked agents)."""
    from lyftprep.evaluation.masks import masked_frames, read_mask

    mask = read_mask(source.mask, store.n_agents, store.path)
    intervals = np.concatenate([b["agent_index_interval"] for _, b in store.iter_frames()]) if store.n_frames else None
    if intervals is None or not mask.any():
        raise CatalogError(f"source '{source.name}', key 'mask'", f"'{source.mask}' selects no agent")
    return masked_frames(mask, intervals, scene_frames)


class CacheContents:
    """What the cache holds, from one listing per stage folder and the fingerprints recorded in BUILD.json."""

    def __init__(self, fs: CacheFS, state: BuildState) -> None:
        self.fs, self.state = fs, state
        self._listings: dict[str, dict[str, int]] = {}

    def _listing(self, prefix: str) -> dict[str, int]:
        if prefix not in self._listings:
            self._listings[prefix] = self.fs.listdir(prefix)
        return self._listings[prefix]

    def current(self, source: str, stage: str, setting: str | None, shard: str, fp: str) -> bool:
        """Is the output complete with fingerprint ``fp``? Its manifest and parts must be listed; the manifest is
        read only when BUILD.json did not record ``fp`` for it."""
        prefix = layout.stage_prefix(source, stage, setting)
        names = self._listing(prefix)
        if layout.manifest_name(shard, stage) not in names:
            return False
        if any(layout.part_name(shard, fp, p) not in names for p in layout.STAGE_PARTS[stage]):
            return False
        if self.state.recorded(source, shard, stage, setting) == fp:
            return True
        m = read_manifest(self.fs, f"{prefix}/{layout.manifest_name(shard, stage)}")
        return m is not None and m["fingerprint"] == fp


def plan_build(
    cfg: CatalogConfig, fs: CacheFS, noise: list[str] | None = None, generate: bool = True, log=print
) -> BuildPlan:
    """What is stale, per stage, the shard jobs that rebuild it, and an estimate of their cost."""
    settings = select_settings(cfg, noise)
    state = BuildState.load(fs)
    costs = CostModel.from_state(state)
    contents = CacheContents(fs, state)
    plan = BuildPlan(sources={}, settings=settings, jobs=[], costs_calibrated=costs.calibrated, state=state)
    for name, source in cfg.sources.items():
        inputs = resolve_inputs(fs, source, generate=generate, log=log)
        if inputs is None:  # a synthetic source a dry run does not generate: count it from its spec
            _plan_ungenerated(cfg, plan, name, source, settings, costs)
            continue
        map_fp = map_fingerprint(inputs)
        quarantined, warnings = [], []
        shards = plan_source_shards(cfg, source, inputs, settings, map_fp, quarantined, warnings)
        sp = SourcePlan(name, inputs, source.split, shards, map_fp, quarantined, list(dict.fromkeys(warnings)))
        plan.sources[name] = sp
        for spec in shards:
            static = not contents.current(name, "static", None, spec.key, spec.static_fp)
            if not static:
                state.record(name, spec.key, "static", None, spec.static_fp)
                if cfg.strict:
                    _refuse_quarantined(state, name, spec)
            tracks, identity = [], []
            for s in settings:
                t_stale = not contents.current(name, "tracks", s.name, spec.key, spec.tracks_fp[s.name])
                i_stale = t_stale or not contents.current(name, "identity", s.name, spec.key, spec.identity_fp[s.name])
                tracks += [s] if t_stale else []
                identity += [s] if i_stale else []
                for stage, stale, fp in (
                    ("tracks", t_stale, spec.tracks_fp[s.name]),
                    ("identity", i_stale, spec.identity_fp[s.name]),
                ):
                    plan.total[f"{stage}:{s.name}"] += 1
                    plan.stale[f"{stage}:{s.name}"] += int(stale)
                    if not stale:
                        state.record(name, spec.key, stage, s.name, fp)
            plan.total["static"] += 1
            plan.stale["static"] += int(static)
            if static or tracks or identity:
                job = ShardJob(
                    cache=cfg.cache,
                    source=name,
                    split=source.split,
                    shard=spec,
                    params=cfg.features,
                    map_pb=inputs.map_pb,
                    meta=inputs.meta,
                    static=static,
                    tracks=tuple(tracks),
                    identity=tuple(identity),
                    storage_options=cfg.storage_options,
                    strict=cfg.strict,
                )
                plan.jobs.append(job)
                costs.add_job(plan.estimate, job)
        if _index_stale(fs, layout.index_prefix(name), sp.index_fp):
            plan.index_stale.append(name)
        for s in settings:
            if _index_stale(fs, layout.noise_index_prefix(name, s.name), sp.noise_index_fp(s.name)):
                plan.index_stale.append(f"{name}/{s.name}")
    return plan


def _refuse_quarantined(state: BuildState, source: str, spec: ShardSpec) -> None:
    """A strict build of a shard built (complete) by a lenient one that left a scene out: that scene is the
    error, as if the shard were built now (its output is current, so no task would meet the scene again)."""
    for rec in state.quarantined(source).get(spec.key, []):
        if rec.get("fingerprint") == spec.static_fp:
            raise SceneError(rec["store"], rec["scene"], rec["reason"], rec["array"], rec["frame"], rec["row"])


def _index_stale(fs: CacheFS, prefix: str, fp: str) -> bool:
    return not has_fingerprint(fs, f"{prefix}/{layout.INDEX_MANIFEST}", fp)


def _plan_ungenerated(cfg, plan: BuildPlan, name: str, source: SourceConfig, settings, costs: CostModel) -> None:
    spec = source.synthetic
    assert spec is not None
    per_scene = _samples_for(spec.frames, cfg.features)
    per = scenes_per_shard(cfg.shards, np.array([per_scene]), np.zeros(0))  # the generated store's block size
    n_shards = -(-spec.scenes // per)
    plan.sources[name] = SourcePlan(name, None, source.split, [], None)
    plan.stale["static"] += n_shards
    plan.total["static"] += n_shards
    for s in settings:
        for stage in ("tracks", "identity"):
            plan.stale[f"{stage}:{s.name}"] += n_shards
            plan.total[f"{stage}:{s.name}"] += n_shards
    costs.add_synthetic(plan.estimate, spec, per_scene, n_shards, settings)
    plan.index_stale.append(name)
