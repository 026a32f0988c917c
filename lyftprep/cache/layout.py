"""Every key of a cache, named in one place (schemas/README.md shows the tree).

Stage outputs are flat files per stage folder, named ``<shard>.<fp12>.<part>``: the shard key, the first 12 hex
digits of the output's fingerprint, the part. A shard's manifest, ``<shard>.<stage>.json``, is written last and
names its parts. Because a fingerprint is in every data name, a rebuild with other inputs never overwrites
files that a current manifest names, and one with the same inputs rewrites the same names (nothing is
orphaned by a rerun after a kill). Folders: one per stage per source (and per noise setting), so a cache of
134,622 scenes holds a few files per scene, not a folder tree per shard.
"""

from __future__ import annotations

FP_CHARS = 12

# parts of each shard-level stage
STATIC_PARTS = ("features.zarr.zip", "samples.parquet", "agents.parquet", "track_rows.parquet")
TRACKS_PARTS = ("tracks.parquet",)
IDENTITY_PARTS = ("identity.zarr.zip", "agents_noise.parquet")
STAGE_PARTS = {"static": STATIC_PARTS, "tracks": TRACKS_PARTS, "identity": IDENTITY_PARTS}
# the part of each stage a sample reader fetches whole from an object store: the index records its size and sha256
# (index.json's shard tables), so a fetch checks its copy without reading the shard's manifest first
READER_PARTS = {"static": "features.zarr.zip", "identity": "identity.zarr.zip"}

INDEX_MANIFEST = "index.json"  # a source-level index's manifest
INDEX_VERSION = 2  # the index.json layout (lyftprep.pipeline.index writes it, lyftprep.catalog reads it)

BUILD_STATE = "BUILD.json"
LEDGER = "ledger.jsonl"
LOCK = ".lock"  # a local or shared filesystem's lock file (fcntl)
LOCKS = ".locks"  # an object store's lock objects, one per generation (lyftprep.cache.objlock)
RUNNING = ".running"  # present from a build's start to its clean end: after a kill, the next build tidies up
MAPS = "maps"
INPUTS = "inputs"
SOURCES = "sources"
FOLDER_MANIFEST = "MANIFEST.json"  # the manifest of a folder output (the map raster, the synthetic inputs)

_PART_STAGE = {part: stage for stage, parts in STAGE_PARTS.items() for part in parts}


def stage_prefix(source: str, stage: str, setting: str | None = None) -> str:
    """The folder of a shard-level stage's files: ``static`` per source, ``tracks``/``identity`` per setting."""
    if stage == "static":
        return f"{SOURCES}/{source}/static"
    if setting is None:
        raise ValueError(f"stage {stage!r} is per noise setting")
    return f"{SOURCES}/{source}/noise/{setting}"


def part_name(shard: str, fingerprint: str, part: str) -> str:
    return f"{shard}.{fingerprint[:FP_CHARS]}.{part}"


def manifest_name(shard: str, stage: str) -> str:
    return f"{shard}.{stage}.json"


def part_key(source: str, stage: str, setting: str | None, shard: str, fingerprint: str, part: str) -> str:
    return f"{stage_prefix(source, stage, setting)}/{part_name(shard, fingerprint, part)}"


def manifest_key(source: str, stage: str, setting: str | None, shard: str) -> str:
    return f"{stage_prefix(source, stage, setting)}/{manifest_name(shard, stage)}"


def index_prefix(source: str) -> str:
    return f"{SOURCES}/{source}/index"


def noise_index_prefix(source: str, setting: str) -> str:
    return f"{SOURCES}/{source}/noise_index/{setting}"


def shard_key(store_tag: str, first_scene: int, last_scene: int) -> str:
    """``<store>.s<first>-<last>``: a shard's scenes are a block of consecutive scenes of one store."""
    return f"{store_tag}.s{first_scene:06d}-{last_scene:06d}"


def synthetic_prefix(fingerprint: str) -> str:
    return f"{INPUTS}/synthetic-{fingerprint}"


def is_shard_part(key: str) -> bool:
    """A shard stage's data file (what a reader's local copy may evict), not an index, map or input."""
    parts = key.split("/")
    return len(parts) >= 4 and parts[0] == SOURCES and parts[2] in ("static", "noise")


def manifest_of(key: str) -> tuple[str, str]:
    """(the key of the manifest that names ``key``, the name it is listed under there).

    A shard part ``<folder>/<shard>.<fp>.<part>`` is named by ``<folder>/<shard>.<stage>.json``; an index file by
    its folder's ``index.json``; a file of a folder output (``maps/<raster>/…``, ``inputs/<dataset>/…``) by that
    folder's ``MANIFEST.json``, relative to it.
    """
    parts = key.split("/")
    if parts[0] in (MAPS, INPUTS) and len(parts) >= 3:
        return f"{parts[0]}/{parts[1]}/{FOLDER_MANIFEST}", "/".join(parts[2:])
    folder, name = key.rsplit("/", 1)
    if len(parts) >= 4 and parts[0] == SOURCES and parts[2] in ("index", "noise_index"):
        return f"{folder}/{INDEX_MANIFEST}", name
    for part, stage in _PART_STAGE.items():
        stem = name.removesuffix(f".{part}")
        if stem != name and len(stem) > FP_CHARS + 1 and stem[-FP_CHARS - 1] == ".":
            return f"{folder}/{manifest_name(stem[: -FP_CHARS - 1], stage)}", name
    raise ValueError(f"no manifest names cache key {key!r}")
