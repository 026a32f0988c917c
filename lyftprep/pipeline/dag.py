"""The build DAG in one place: stages, what each consumes and produces, how its fingerprint is formed.

    store ─► scenes ─┬─► tracks[setting] ──► identity[setting] ──► noise_index[setting]
                     └─► static ────────────────────────────────► index
    map   ─► light groups ─► static            map ─► map_raster (read by loaders and `render`)

* ``scenes`` — a shard's scenes read from the store and validated (in memory only: re-reading the raw zarr is
  cheaper than a second copy of it in the cache); keyed by each scene's digest (store metadata, the scene's
  row ranges, its chunk sizes).
* ``tracks[setting]`` — identities of every agent row under a noise setting (``tracks.parquet``: the rows where
  they differ from the dataset's, which the static stage's ``track_rows.parquet`` holds once).
* ``static`` — identity-free features of the shard's samples (``static.zarr``, ``samples.parquet``,
  ``agents.parquet``, ``track_rows.parquet``): rasters, targets, agents, the history pool, traffic-light state,
  the dataset identities of every agent row.
* ``identity[setting]`` — a setting's indices into the static pool (``identity.zarr``, ``agents_noise.parquet``).
* ``index`` / ``noise_index[setting]`` — the source's Parquet sample and agent indices, merged from the shards,
  with each shard's fingerprint, so readers find everything from the catalog without listing directories.
* ``map_raster`` — the global semantic-map raster, once per (map file, raster parameters).

Each fingerprint covers the stage's inputs' fingerprints, its parameters, its version (the schema versions of
what it writes) and :func:`~lyftprep.codestamp.code_stamp` (the code and library versions its bytes depend on:
schemas/README.md, "Fingerprints"), so a changed
noise setting touches only ``tracks``/``identity``/``noise_index`` of that setting, a changed raster parameter
never reuses a stale shard, and an unchanged catalog rebuilds nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

from lyftprep.codestamp import code_stamp
from lyftprep.features.config import FeatureParams
from lyftprep.pipeline.fingerprint import digest
from lyftprep.schemas.shards import (
    AGENT_INDEX,
    AGENT_NOISE_INDEX,
    DETECTION,
    GROUP_VERSIONS,
    IDENTITY,
    SAMPLE_INDEX,
    STATIC,
    TRACK_ROWS,
    TRACKS,
)
from lyftprep.tracking.settings import NoiseSetting


@dataclass(frozen=True)
class Stage:
    name: str
    version: int
    per: str  # "shard", "shard × setting", "source", "source × setting", "map"
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]


# A stage's version: bumped with the schema versions of what it writes (code edits are seen by code_stamp).
STAGES: tuple[Stage, ...] = (
    Stage("scenes", 1, "shard", ("store",), ()),
    Stage("tracks", 1 + TRACKS.version * 100, "shard × setting", ("scenes",), ("tracks.parquet",)),
    Stage(
        "static",
        1
        + STATIC.version * 100
        + SAMPLE_INDEX.version * 10_000
        + AGENT_INDEX.version * 1_000_000
        + TRACK_ROWS.version * 100_000_000,
        "shard",
        ("scenes", "map"),
        ("static.zarr", "samples.parquet", "agents.parquet", "track_rows.parquet"),
    ),
    Stage(
        "identity",
        1 + IDENTITY.version * 100 + AGENT_NOISE_INDEX.version * 10_000 + DETECTION.version * 1_000_000,
        "shard × setting",
        ("scenes", "tracks"),
        ("identity.zarr", "agents_noise.parquet"),
    ),
    Stage("index", 2, "source", ("static",), ("samples.parquet", "agents.parquet", "readers.npy", "index.json")),
    Stage("noise_index", 2, "source × setting", ("identity", "index"), ("agents_noise.parquet", "index.json")),
    Stage("map_raster", 1, "map", ("map",), ("raster zarr",)),
)
STAGE = {s.name: s for s in STAGES}


def _fingerprint(stage: str, *parts: object) -> str:
    """A stage's fingerprint: its name, version and code stamp, then its inputs and parameters."""
    return digest(stage, STAGE[stage].version, code_stamp(stage), *parts)


def scenes_fingerprint(rows_digest: str) -> str:
    """A shard's input: the digest of its block of scenes (``L5KitStore.rows_digest``)."""
    return digest("scenes", STAGE["scenes"].version, rows_digest)


def tracks_fingerprint(scenes_fp: str, setting: NoiseSetting) -> str:
    return _fingerprint("tracks", scenes_fp, setting.fingerprint())


def static_fingerprint(scenes_fp: str, params: FeatureParams, map_fp: str | None, split: str) -> str:
    return _fingerprint("static", scenes_fp, params.fingerprint(), map_fp, split)


def identity_fingerprint(scenes_fp: str, params: FeatureParams, tracks_fp: str) -> str:
    return _fingerprint("identity", scenes_fp, params.fingerprint(), tracks_fp)


def index_fingerprint(static_fps: list[str]) -> str:
    """Covers the layout versions its ``index.json`` records (readers refuse another), so a bump of a table no
    static output holds (the tracks diffs) still rewrites the index and its noise indices."""
    return _fingerprint("index", static_fps, GROUP_VERSIONS)


def noise_index_fingerprint(identity_fps: list[str], index_fp: str) -> str:
    """A setting's index is tied to the source index it extends (row for row): a rebuilt source index (another
    map, say) rewrites it too, so a reader never pairs a setting's rows with another version of the samples."""
    return _fingerprint("noise_index", identity_fps, index_fp)
