"""The ``index`` and ``noise_index`` stages: a source's shard tables merged into its Parquet indices.

Shards are appended one at a time to a streaming Parquet writer (one row group per shard, statistics on every
column, encoded as :mod:`lyftprep.pipeline.parquet` says), so the driver's memory stays at one shard's table
whatever the number of scenes. Shards come in plan order (store, scene) and each is in (scene, frame) order, so
``sample_id`` is the shard's first sample id plus the sample's offset in it: no global sort or join. Beside the
Parquet sample index, ``readers.npy`` holds the flat per-sample record readers memory-map
(``schemas.shards.READER_RECORD``). ``index.json``, written last, is the index's manifest and its shard table:
what readers find every shard file by, with the size and sha256 of the file a reader fetches whole.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np
import polars as pl

from lyftprep.cache import layout
from lyftprep.cache.fs import CacheFS
from lyftprep.cache.manifest import StageOutput, read_manifest
from lyftprep.errors import BuildError
from lyftprep.pipeline.faults import fault_point
from lyftprep.pipeline.parquet import stream_tables
from lyftprep.schemas.shards import (
    AGENT_DETECTION_INDEX,
    AGENT_INDEX,
    AGENT_NOISE_INDEX,
    GROUP_VERSIONS,
    READER_RECORD,
    READER_VERSION,
    SAMPLE_INDEX,
)
from lyftprep.tracking.settings import NoiseSetting

if TYPE_CHECKING:
    from lyftprep.pipeline.config import CatalogConfig
    from lyftprep.pipeline.plan import ShardSpec, SourcePlan

READER_DTYPE = np.dtype(list(READER_RECORD))


def _manifests(fs: CacheFS, sp: SourcePlan, stage: str, setting: str | None, what: str) -> list[dict]:
    """The manifest of every shard's output, each checked complete with the planned fingerprint."""
    out = []
    for spec in sp.shards:
        fp = spec.static_fp if setting is None else spec.identity_fp[setting]
        key = layout.manifest_key(sp.name, stage, setting, spec.key)
        m = read_manifest(fs, key)
        if m is None or m["fingerprint"] != fp:
            raise BuildError(f"{what}: shard output {fs.path(key)} is not complete")
        out.append(m)
    return out


def _read_part(fs: CacheFS, sp: SourcePlan, stage: str, setting: str | None, spec: ShardSpec, fp: str,
               part: str) -> pl.DataFrame:  # fmt: skip
    return pl.read_parquet(fs.local(layout.part_key(sp.name, stage, setting, spec.key, fp, part)))


def reader_records(samples: pl.DataFrame) -> np.ndarray:
    """The readers' flat per-sample records of a shard's sample rows (``readers.npy``)."""
    rec = np.zeros(samples.height, dtype=READER_DTYPE)
    for name in READER_DTYPE.names:
        if name != "_pad":
            rec[name] = samples[name].to_numpy()
    return rec


def write_index(cfg: CatalogConfig, fs: CacheFS, sp: SourcePlan) -> list[dict]:
    """The source's sample and agent indices, its reader records and ``index.json``; returns the source's
    quarantined scenes (as ``index.json`` lists them)."""
    manifests = _manifests(fs, sp, "static", None, f"index of source {sp.name!r}")
    for spec, m in zip(sp.shards, manifests):
        held = m.get("scenes", list(spec.scenes))
        if not set(held) <= set(spec.scenes) or (held == list(spec.scenes) and m["rows"]["samples"] != spec.n_samples):
            raise BuildError(f"index of source {sp.name!r}: shard {spec.key} holds {m['rows']['samples']} samples of "
                             f"scenes {held}, the plan {spec.n_samples} of {list(spec.scenes)}")  # fmt: skip
    bases = sample_bases(manifests)
    fp = sp.index_fp
    out = StageOutput(fs, layout.index_prefix(sp.name), "index", "index", fp, manifest=layout.INDEX_MANIFEST)
    records = np.zeros(int(bases[-1]), dtype=READER_DTYPE)

    def samples() -> Iterable[pl.DataFrame]:
        for i, spec in enumerate(sp.shards):
            df = _read_part(fs, sp, "static", None, spec, spec.static_fp, "samples.parquet")
            df = df.with_columns(
                (pl.col("offset").cast(pl.Int64) + int(bases[i])).alias("sample_id"),
                pl.lit(i, dtype=pl.Int32).alias("shard_index"),
            ).select(SAMPLE_INDEX.names)
            records[bases[i] : bases[i + 1]] = reader_records(df)
            yield df

    def agents() -> Iterable[pl.DataFrame]:
        for i, spec in enumerate(sp.shards):
            df = _read_part(fs, sp, "static", None, spec, spec.static_fp, "agents.parquet")
            df = df.with_columns((pl.col("offset").cast(pl.Int64) + int(bases[i])).alias("sample_id"))
            yield df.select(AGENT_INDEX.names)

    quarantined = source_quarantine(sp, manifests)
    staging = out.staging("samples.parquet")
    n_samples = stream_tables(staging, samples(), SAMPLE_INDEX)
    out.add("samples.parquet", staging)
    fault_point("index.mid-write")
    staging = out.staging("agents.parquet")
    n_agents = stream_tables(staging, agents(), AGENT_INDEX)
    out.add("agents.parquet", staging)
    staging = out.staging("readers.npy")
    with open(staging, "wb") as fh:
        np.save(fh, records)
    out.add("readers.npy", staging)
    shards = [
        {
            "key": spec.key,
            "fingerprint": spec.static_fp,
            "store_index": spec.store_index,
            "scenes": [spec.scenes[0], spec.scenes[-1]],
            "held": m.get("scenes", list(spec.scenes)),  # the scenes it holds (none quarantined)
            "n_scenes": len(m.get("scenes", spec.scenes)),
            "sample_base": int(bases[i]),
            "n_samples": int(m["rows"]["samples"]),
            "dims": m.get("dims"),
            "bytes": m.get("bytes"),
            "files": reader_files(m, spec.key, spec.static_fp, "static"),
        }
        for i, (spec, m) in enumerate(zip(sp.shards, manifests))
    ]
    out.publish(
        {"samples": n_samples, "agents": n_agents},
        {
            "index_version": layout.INDEX_VERSION,
            "group_versions": GROUP_VERSIONS,  # the shards' layout (schemas/shards.py)
            "reader_version": READER_VERSION,
            "source": sp.name,
            "split": sp.split,
            "stores": list(sp.inputs.stores) if sp.inputs else [],
            "map": sp.inputs.map_pb if sp.inputs else None,
            "meta": sp.inputs.meta if sp.inputs else None,
            "map_fingerprint": sp.map_fp,
            "quarantined": quarantined,
            "warnings": sp.warnings,
            "params": cfg.features.to_dict(),
            "params_fingerprint": cfg.features.fingerprint(),
            "shards": shards,
        },
    )
    return quarantined


def write_noise_index(cfg: CatalogConfig, fs: CacheFS, sp: SourcePlan, setting: NoiseSetting) -> None:
    """One setting's per-agent columns (history steps, switched) for the whole source, and its shard table."""
    name = setting.name
    table = AGENT_DETECTION_INDEX if setting.kind == "detection" else AGENT_NOISE_INDEX
    manifests = _manifests(fs, sp, "identity", name, f"noise index {sp.name}/{name}")
    bases = sample_bases(_manifests(fs, sp, "static", None, f"noise index {sp.name}/{name}"))
    out = StageOutput(
        fs, layout.noise_index_prefix(sp.name, name), "index", "noise_index", sp.noise_index_fp(name),
        manifest=layout.INDEX_MANIFEST,
    )  # fmt: skip

    def rows() -> Iterable[pl.DataFrame]:
        for i, spec in enumerate(sp.shards):
            df = _read_part(fs, sp, "identity", name, spec, spec.identity_fp[name], "agents_noise.parquet")
            df = df.with_columns((pl.col("offset").cast(pl.Int64) + int(bases[i])).alias("sample_id"))
            yield df.select(table.names)

    staging = out.staging("agents_noise.parquet")
    n = stream_tables(staging, rows(), AGENT_NOISE_INDEX)
    out.add("agents_noise.parquet", staging)
    shards = [
        {
            "key": spec.key,
            "fingerprint": spec.identity_fp[name],
            "tracks_fingerprint": spec.tracks_fp[name],
            "dims": m.get("dims"),
            "files": reader_files(m, spec.key, spec.identity_fp[name], "identity"),
        }
        for spec, m in zip(sp.shards, manifests)
    ]
    out.publish(
        {"agents": n},
        {
            "index_version": layout.INDEX_VERSION,
            "group_versions": GROUP_VERSIONS,  # the shards' layout (schemas/shards.py)
            "setting": name,
            "setting_fingerprint": setting.fingerprint(),
            "index_fingerprint": sp.index_fp,  # the source index these rows extend, row for row
            "shards": shards,
        },
    )


def reader_files(manifest: dict, shard: str, fingerprint: str, stage: str) -> dict[str, dict]:
    """{part: {"bytes", "sha256"}} of the shard file a sample reader fetches whole (``layout.READER_PARTS``), as
    its manifest records it: a fetch from an object store checks its copy against this record instead of reading
    the manifest first (one request a shard file instead of three on a cold epoch). An index without it (an older
    one) still reads: the fetch then reads the manifest, as it does when a copy does not match the record."""
    part = layout.READER_PARTS[stage]
    info = manifest["files"].get(layout.part_name(shard, fingerprint, part))
    return {} if info is None else {part: {"bytes": int(info["bytes"]), "sha256": str(info["sha256"])}}


def sample_bases(static_manifests: list[dict]) -> np.ndarray:
    """The first sample id of every shard, and the total at the end (cumulative sample counts of the shards'
    static outputs: what they hold, quarantined scenes left out)."""
    counts = [int(m["rows"]["samples"]) for m in static_manifests]
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def source_quarantine(sp: SourcePlan, static_manifests: list[dict]) -> list[dict]:
    """Every scene of the source left out, in (store, scene) order: those planning found too short and those
    the shard tasks found bad (each static manifest records its own)."""
    records = [*sp.quarantined, *(r for m in static_manifests for r in m.get("quarantined", []))]
    return sorted(records, key=lambda r: (r["store_index"], r["scene"]))
