"""The ``index`` and ``noise_index`` stages: a source's shard tables merged into its Parquet indices.

Shards are appended one at a time to a streaming Parquet writer (one row group per shard), so the driver's
memory stays at one shard's table whatever the number of scenes. Shards come in scene order and each is
written in (scene, frame) order, so ``sample_id`` is simply the shard's first sample id plus the sample's
offset in it: no global sort or join.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from typing import TYPE_CHECKING

import polars as pl
import pyarrow.parquet as pq

from lyftprep.errors import BuildError
from lyftprep.pipeline import dag
from lyftprep.pipeline.faults import fault_point
from lyftprep.pipeline.publish import publish, read_manifest, staging_dir, write_manifest
from lyftprep.pipeline.stages import identity_dir, static_dir
from lyftprep.schemas.shards import AGENT_INDEX, AGENT_NOISE_INDEX, SAMPLE_INDEX
from lyftprep.tracking.settings import NoiseSetting

if TYPE_CHECKING:
    from lyftprep.pipeline.config import CatalogConfig
    from lyftprep.pipeline.runner import SourcePlan


def source_dir(cache: str, source: str) -> str:
    return os.path.join(cache, "sources", source)


def index_dir(cache: str, source: str) -> str:
    return os.path.join(source_dir(cache, source), "index")


def noise_index_dir(cache: str, source: str, setting: str) -> str:
    return os.path.join(source_dir(cache, source), "noise_index", setting)


def _stream(path: str, tables: Iterable[pl.DataFrame]) -> int:
    """Write tables one after another into one Parquet file (zstd, statistics); returns the row count."""
    writer = None
    rows = 0
    try:
        for df in tables:
            table = df.to_arrow()
            if writer is None:
                writer = pq.ParquetWriter(path, table.schema, compression="zstd", write_statistics=True)
            writer.write_table(table, row_group_size=max(table.num_rows, 1))
            rows += table.num_rows
    finally:
        if writer is not None:
            writer.close()
    return rows


def _complete(folder: str, fingerprint: str, what: str) -> dict:
    m = read_manifest(folder)
    if m is None or m["fingerprint"] != fingerprint:
        raise BuildError(f"{what}: shard folder {folder} is not complete")
    return m


def _bases(sp: SourcePlan, cache: str) -> dict[str, int]:
    """First sample id of every shard (cumulative sample counts in shard order)."""
    bases, total = {}, 0
    for e in sp.shards:
        m = _complete(static_dir(source_dir(cache, sp.name), e.key), e.static_fp, f"index of source {sp.name!r}")
        bases[e.key] = total
        total += int(m["rows"]["samples"])
    return bases


def write_index(cfg: CatalogConfig, sp: SourcePlan) -> None:
    """The source's sample and agent indices, and ``shards.json`` (what readers find shards by)."""
    sdir = source_dir(cfg.cache, sp.name)
    bases = _bases(sp, cfg.cache)

    def samples():
        for e in sp.shards:
            df = pl.read_parquet(os.path.join(static_dir(sdir, e.key), "samples.parquet"))
            yield df.with_columns((pl.col("offset").cast(pl.Int64) + bases[e.key]).alias("sample_id")).select(
                SAMPLE_INDEX.names
            )

    def agents():
        for e in sp.shards:
            df = pl.read_parquet(os.path.join(static_dir(sdir, e.key), "agents.parquet"))
            df = df.with_columns(
                pl.lit(e.key).alias("shard"), (pl.col("offset").cast(pl.Int64) + bases[e.key]).alias("sample_id")
            )
            yield df.select(["shard", "offset", *AGENT_INDEX.names])

    shards = {}
    for e in sp.shards:
        m = read_manifest(static_dir(sdir, e.key)) or {}
        shards[e.key] = {
            "fingerprint": e.static_fp,
            "scenes": list(e.scenes),
            "dims": m.get("dims"),
            "bytes": m.get("bytes"),
        }
    final = index_dir(cfg.cache, sp.name)
    tmp = staging_dir(final)
    n_samples = _stream(os.path.join(tmp, "samples.parquet"), samples())
    fault_point("index.mid-write")
    n_agents = _stream(os.path.join(tmp, "agents.parquet"), agents())
    info = {
        "source": sp.name,
        "split": sp.split,
        "store": sp.inputs.store if sp.inputs else None,
        "map": sp.inputs.map_pb if sp.inputs else None,
        "meta": sp.inputs.meta if sp.inputs else None,
        "params": cfg.features.to_dict(),
        "params_fingerprint": cfg.features.fingerprint(),
        "shards": shards,
    }
    with open(os.path.join(tmp, "shards.json"), "w") as fh:
        json.dump(info, fh, indent=1, sort_keys=True)
    write_manifest(
        tmp,
        "index",
        dag.index_fingerprint([e.static_fp for e in sp.shards]),
        {"samples": n_samples, "agents": n_agents},
    )
    publish(tmp, final)


def write_noise_index(cfg: CatalogConfig, sp: SourcePlan, setting: NoiseSetting) -> None:
    """One setting's per-agent columns (history steps, switched) for the whole source."""
    sdir = source_dir(cfg.cache, sp.name)
    bases = _bases(sp, cfg.cache)
    what = f"noise index {sp.name}/{setting.name}"
    for e in sp.shards:
        _complete(identity_dir(sdir, setting.name, e.key), e.identity_fp[setting.name], what)

    def rows():
        for e in sp.shards:
            df = pl.read_parquet(os.path.join(identity_dir(sdir, setting.name, e.key), "agents_noise.parquet"))
            df = df.with_columns((pl.col("offset").cast(pl.Int64) + bases[e.key]).alias("sample_id"))
            yield df.select(AGENT_NOISE_INDEX.names)

    shards = {
        e.key: {"fingerprint": e.identity_fp[setting.name], "tracks_fingerprint": e.tracks_fp[setting.name]}
        for e in sp.shards
    }
    final = noise_index_dir(cfg.cache, sp.name, setting.name)
    tmp = staging_dir(final)
    n = _stream(os.path.join(tmp, "agents_noise.parquet"), rows())
    with open(os.path.join(tmp, "shards.json"), "w") as fh:
        json.dump(
            {"setting": setting.name, "fingerprint": setting.fingerprint(), "shards": shards},
            fh,
            indent=1,
            sort_keys=True,
        )
    write_manifest(
        tmp, "noise_index", dag.noise_index_fingerprint([e.identity_fp[setting.name] for e in sp.shards]), {"agents": n}
    )
    publish(tmp, final)
