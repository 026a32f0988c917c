"""The catalog: what is built, and queries over the sample and agent indices (polars).

Everything is found from ``catalog.yaml``: the cache root, then each source's ``index/index.json`` (the index's
manifest and shard table) and each noise setting's, never by listing directories. An index built with other
feature parameters than the catalog now declares is refused as stale rather than served.

The cache root may be an object store (``cache="s3://bucket/prefix"``): manifests and ``index.json`` are read
from it, and every file a reader opens (indices, shards, the map raster) is a local copy in a size-bounded
local cache (``local_cache=DIR``, default ``~/.cache/lyftprep``), fetched whole and checked against its
manifest (:mod:`lyftprep.cache.remote`).

    cat = Catalog.open("catalog.yaml")
    cat.query("speed_mps > 3 and nn_dist_m < 4", source="sample", noise="idswitch-p0.01-N")
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import polars as pl

from lyftprep.cache import layout
from lyftprep.cache.storage import open_cache_fs
from lyftprep.errors import CacheError, CatalogError
from lyftprep.pipeline.config import CatalogConfig, load_catalog
from lyftprep.schemas.shards import DETECTIONS, GROUP_VERSIONS
from lyftprep.tracking.table import TRACKS_SCHEMA, apply_tracks_diff

DEFAULT_CATALOG = "catalog.yaml"
AGENT_KEY = ["sample_id", "agent_index"]  # one agent row; also the order of every agent table
# The columns of :meth:`Catalog.status` (``lyftprep catalog ls --format csv``), in order.
STATUS_SCHEMA = {
    "source": pl.String,
    "split": pl.String,
    "noise": pl.String,
    "built": pl.Boolean,
    "samples": pl.Int64,
    "agents": pl.Int64,
    "shards": pl.Int64,
    "source_bytes": pl.Int64,
    "problem": pl.String,
    "quarantined": pl.Int64,  # scenes the build left out (catalog describe lists them)
}


@dataclass(frozen=True)
class SourceIndex:
    """A built source: its index folder (a cache key) and its ``index.json`` (shard table, files, parameters)."""

    name: str
    prefix: str
    info: dict

    @property
    def shards(self) -> list[dict]:
        """The shard table, in sample order (``shard_index`` is the position here)."""
        return self.info["shards"]

    @property
    def quarantined(self) -> list[dict]:
        """The scenes of the source's stores its build left out (none is in any index or sample): store, scene,
        frame/row and reason of each (lyftprep.pipeline.plan.quarantine_record)."""
        return self.info.get("quarantined", [])

    @property
    def warnings(self) -> list[str]:
        """What the source's stores lack and the build tolerated (a missing ``traffic_light_faces`` array)."""
        return self.info.get("warnings", [])

    def part(self, name: str) -> str:
        """The key of one of the index's own files (``samples.parquet``, ``agents.parquet``, ``readers.npy``)."""
        return f"{self.prefix}/{layout.part_name('index', self.info['fingerprint'], name)}"


class Catalog:
    """A catalog file and the cache it points to."""

    def __init__(self, config: CatalogConfig, local_cache: str | None = None, local_cache_bytes: int | None = None):
        self.config = config
        self.fs = open_cache_fs(config.cache, config.storage_options, local_cache, local_cache_bytes)

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str] = DEFAULT_CATALOG,
        cache: str | None = None,
        local_cache: str | None = None,
        storage_options: dict | None = None,
        local_cache_bytes: int | None = None,
    ) -> Catalog:
        """Open ``path``; ``cache`` overrides the catalog's cache root (a path or a URL such as
        ``s3://bucket/prefix``), ``storage_options`` extend the catalog's fsspec options; ``local_cache`` is where
        copies of a remote cache's files are kept (default ``$LYFTPREP_LOCAL_CACHE`` or ``~/.cache/lyftprep``),
        at most ``local_cache_bytes`` (default ``$LYFTPREP_LOCAL_CACHE_BYTES`` or 32 GiB)."""
        return cls(load_catalog(path, cache=cache, storage_options=storage_options), local_cache, local_cache_bytes)

    @property
    def path(self) -> str:
        return self.config.path

    @property
    def cache(self) -> str:
        return self.config.cache

    @property
    def sources(self) -> list[str]:
        return list(self.config.sources)

    @property
    def noise_settings(self) -> list[str]:
        return self.config.noise_names

    # ---- locating ---------------------------------------------------------------------------------------
    def source_name(self, source: str | None) -> str:
        """``source``, or the catalog's only source when None (an error naming the choices otherwise)."""
        if source is None:
            if len(self.config.sources) != 1:
                raise CatalogError(
                    f"catalog '{self.path}'",
                    f"several sources ({', '.join(self.sources)}): choose one with --source NAME (source= in Python)",
                )
            return self.sources[0]
        self.config.source(source)
        return source

    def _noise_name(self, noise: str) -> str:
        self.config.setting(noise)
        return noise

    @cached_property
    def _indices(self) -> dict[str, SourceIndex]:
        return {}

    def source_index(self, source: str | None = None) -> SourceIndex:
        name = self.source_name(source)
        if name in self._indices:
            return self._indices[name]
        prefix = layout.index_prefix(name)
        info = self._index_json(prefix, f"source '{name}' (cache '{self.cache}')", self.config.command(sources=[name]))
        if info.get("params_fingerprint") != self.config.features.fingerprint():
            raise CacheError(
                f"source '{name}' (cache '{self.cache}')",
                f"stale: built with other feature parameters than the catalog declares; run {self.config.command()}",
            )
        idx = SourceIndex(name, prefix, info)
        self._indices[name] = idx
        return idx

    def noise_index(self, source: str, noise: str) -> dict:
        """The built noise index (``index.json``) of (source, setting); a CacheError when missing or stale."""
        what = f"source '{source}', noise setting '{noise}'"
        fix = self.config.command(noise=[noise], sources=[source])
        info = self._index_json(layout.noise_index_prefix(source, noise), what, fix)
        if info.get("setting_fingerprint") != self.config.setting(noise).fingerprint():
            raise CacheError(what, f"stale: built with other parameters than the catalog declares; run {fix}")
        if info.get("index_fingerprint") != self.source_index(source).info["fingerprint"]:
            raise CacheError(what, f"stale: built for another version of the source's samples; run {fix}")
        return info

    def _index_json(self, prefix: str, what: str, fix: str) -> dict:
        key = f"{prefix}/{layout.INDEX_MANIFEST}"
        raw = self.fs.read_bytes(key)  # one read: absent is "not built", unparsable is damaged
        if raw is None:
            raise CacheError(what, f"not built yet: run {fix}")
        try:
            info = json.loads(raw)
        except ValueError:
            info = None
        if not isinstance(info, dict) or "fingerprint" not in info or not isinstance(info.get("shards"), list):
            raise CacheError(f"index file '{self.fs.path(key)}'", f"unreadable; {self.repair_hint(key)}")
        if info.get("index_version") != layout.INDEX_VERSION:
            raise CacheError(what, f"built by another lyftprep version (index layout); run {fix}")
        if info.get("group_versions") != GROUP_VERSIONS:
            built = info.get("group_versions") or "before versions were recorded"
            raise CacheError(
                what,
                f"built with another shard layout ({built}; now {GROUP_VERSIONS}); run {fix} (`lyftprep gc` "
                "then removes the old files)",
            )
        return info

    def repair_hint(self, key: str) -> str:
        """What to run about a damaged cache file: remove the manifest that vouches for it, then rebuild."""
        return f"remove '{self.fs.path(key)}' and run {self.config.command()}"

    def _map_raster(self, source: str | None):
        """(key of the map raster a built source's readers crop from, its map file, meta, parameters), or None."""
        from lyftprep.maps.raster import RasterParams, raster_name
        from lyftprep.maps.reader import read_meta

        info = self.source_index(source).info
        if not info.get("map"):
            return None
        params = RasterParams(pixel_size_m=info["params"]["pixel_size_m"])
        w2e = read_meta(info["meta"])
        return f"{layout.MAPS}/{raster_name(info['map'], w2e, params)}", info["map"], w2e, params

    def map_raster_key(self, source: str | None = None) -> str | None:
        """The cache key of the map raster a built source's readers crop from (None: the source has no map)."""
        found = self._map_raster(source)
        return None if found is None else found[0]

    def map_raster_path(self, source: str | None = None) -> Path | None:
        """Where that map raster lives on a local cache (None: no map); see :meth:`map_raster_dir` to read it."""
        key = self.map_raster_key(source)
        return None if key is None else Path(self.fs.path(key))

    def map_raster_dir(self, source: str | None = None) -> str | None:
        """A local folder holding the source's map raster, for readers (None: no map). On a local cache it is
        built first when missing (from the map file the index names); from an object store it is fetched
        into the local cache and checked against its manifest (a CacheError when the build never made it)."""
        found = self._map_raster(source)
        if found is None:
            return None
        key, pb, w2e, params = found
        if self.fs.is_remote:
            return self.fs.local_folder(key)
        from lyftprep.maps.raster import build_raster_in

        name = key.rsplit("/", 1)[-1]  # raster_name's, as _map_raster made it: the map file is not hashed again
        return self.fs.path(build_raster_in(self.fs, layout.MAPS, pb, w2e, params, name=name))

    def shard_paths(self, source: str, noise: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """Local paths of every shard's feature files, by ``shard_index``: (identity-free, the setting's). From an
        object store they are paths in the local cache, present once :attr:`shard_fetch` has fetched them; the
        indices' records of those files (size, sha256) are handed to the storage, so a fetch needs no manifest."""
        idx = self.source_index(source)
        nidx = self.noise_index(idx.name, noise)
        by_key = {s["key"]: s for s in nidx["shards"]}
        paths: dict[str, list[str]] = {"static": [], "identity": []}
        records: dict[str, dict] = {}
        for shard in idx.shards:
            n = by_key.get(shard["key"])
            if n is None:
                raise CacheError(
                    f"source '{idx.name}', noise setting '{noise}'",
                    f"its index lacks shard {shard['key']} (built for other scenes); run "
                    f"{self.config.command(noise=[noise], sources=[idx.name])}",
                )
            for stage, setting, entry in (("static", None, shard), ("identity", noise, n)):
                part = layout.READER_PARTS[stage]
                key = layout.part_key(idx.name, stage, setting, shard["key"], entry["fingerprint"], part)
                paths[stage].append(self.fs.reader_path(key))
                record = (entry.get("files") or {}).get(part)  # absent in an index built before it was recorded
                if record is not None:
                    records[key] = record
        self.fs.know_files(records)
        return tuple(paths["static"]), tuple(paths["identity"])

    def detection_paths(self, source: str, noise: str) -> tuple[str, ...]:
        """Local paths of a detection-noise setting's per-shard noisy rows (its tracks stage's ``tracks.parquet``,
        DETECTIONS columns), by ``shard_index`` (fetched through :attr:`shard_fetch` from an object store)."""
        idx = self.source_index(source)
        by_key = {s["key"]: s for s in self.noise_index(idx.name, noise)["shards"]}
        return tuple(
            self._part("tracks", noise, s["key"], by_key[s["key"]]["tracks_fingerprint"], "tracks.parquet", idx)
            for s in idx.shards
        )

    def _part(self, stage: str, setting: str | None, shard: str, fp: str, part: str, idx: SourceIndex) -> str:
        return self.fs.reader_path(layout.part_key(idx.name, stage, setting, shard, fp, part))

    @property
    def shard_fetch(self):
        """What shard readers call with a path of :meth:`shard_paths` before opening it (None on a local cache:
        the files are there; from an object store: fetch it whole into the local cache)."""
        return self.fs.reader_fetch

    @property
    def shard_ranges(self):
        """What a reader of a few samples calls with a path of :meth:`shard_paths` that has no local copy: (its
        size, a reader of its byte ranges in the object store); None on a local cache."""
        return self.fs.reader_ranges

    def reader_records_path(self, source: str | None = None) -> str:
        """The memory-mappable per-sample records of a source (``readers.npy``), a local file."""
        return self.fs.local(self.source_index(source).part("readers.npy"))

    # ---- tables -----------------------------------------------------------------------------------------
    def _scan(self, key: str, manifest: str) -> pl.LazyFrame:
        """A lazy Parquet scan whose file is checked readable first (its footer), naming it when it is not;
        ``manifest`` is the key of the manifest that vouches for it (what a repair removes)."""
        path = self.fs.local(key)
        try:
            pl.read_parquet_schema(path)
        except Exception as exc:
            raise CacheError(
                f"cache file '{path}'", f"unreadable ({str(exc).splitlines()[0]}); {self.repair_hint(manifest)}"
            ) from None
        return pl.scan_parquet(path)

    def collect(self, lf: pl.LazyFrame, what: str) -> pl.DataFrame:
        """Collect, turning a damaged file found only now into a CacheError naming ``what``."""
        try:
            return lf.collect()
        except (pl.exceptions.ComputeError, OSError) as exc:
            raise CacheError(
                what,
                f"unreadable cache file ({str(exc).splitlines()[0]}); run {self.config.command('verify')} "
                "to find the damaged folder",
            ) from None

    def scan_samples(self, source: str | None = None) -> pl.LazyFrame:
        idx = self.source_index(source)
        return self._scan(idx.part("samples.parquet"), f"{idx.prefix}/{layout.INDEX_MANIFEST}")

    def scan_agents(self, source: str | None = None, noise: str = "none") -> pl.LazyFrame:
        """Lazy agent index with the setting's per-agent columns beside it, in (sample_id, agent_index) order.

        Both tables are written shard by shard in that order with one row per (sample, agent), and the setting's
        index records the source index it extends (:meth:`noise_index` refuses another), so they are put side by
        side row for row: no join (whose order polars does not keep) and no sort of millions of rows per query.
        """
        idx = self.source_index(source)
        noise = self._noise_name(noise)
        nidx = self.noise_index(idx.name, noise)
        if nidx["rows"]["agents"] != idx.info["rows"]["agents"]:
            raise CacheError(
                f"source '{idx.name}', noise setting '{noise}'",
                f"its index holds {nidx['rows']['agents']} agent rows, the source's {idx.info['rows']['agents']}; "
                f"run {self.config.command(noise=[noise], sources=[idx.name])}",
            )
        nprefix = layout.noise_index_prefix(idx.name, noise)
        agents = self._scan(idx.part("agents.parquet"), f"{idx.prefix}/{layout.INDEX_MANIFEST}")
        extra = self._scan(
            f"{nprefix}/{layout.part_name('index', nidx['fingerprint'], 'agents_noise.parquet')}",
            f"{nprefix}/{layout.INDEX_MANIFEST}",
        ).drop(AGENT_KEY)
        return pl.concat([agents, extra], how="horizontal").with_columns(pl.lit(noise).alias("noise"))

    def samples(self, source: str | None = None, noise: str = "none") -> pl.DataFrame:
        """One row per sample (frame) of ``source``; ``noise`` must be a built setting."""
        self.noise_index(self.source_name(source), self._noise_name(noise))
        return self.collect(self.scan_samples(source), f"sample index of source '{self.source_name(source)}'")

    def agents(self, source: str | None = None, noise: str = "none") -> pl.DataFrame:
        """One row per (sample, agent), ordered by (sample_id, agent_index)."""
        return self.collect(self.scan_agents(source, noise), f"agent index of source '{self.source_name(source)}'")

    def query(self, expr: str, source: str | None = None, noise: str = "none") -> pl.DataFrame:
        """Agent rows matching a SQL ``WHERE`` expression, e.g. ``"speed_mps > 3 and nn_dist_m < 4"``, in
        (sample_id, agent_index) order."""
        return self.collect(self.query_lazy(expr, source, noise), f"agent index of source '{self.source_name(source)}'")

    def query_lazy(self, expr: str, source: str | None = None, noise: str = "none") -> pl.LazyFrame:
        lf = self.scan_agents(source, noise)
        columns = lf.collect_schema().names()
        try:
            out = pl.SQLContext(agents=lf).execute(f"SELECT * FROM agents WHERE {expr}")
            out.collect_schema()
        except Exception as exc:
            msg = str(exc).splitlines()[0]
            for word in _identifiers(expr):
                if word not in columns and word.lower() not in _SQL_WORDS:
                    raise CatalogError(
                        f"query {expr!r}", f"unknown column {word!r}; columns: {', '.join(columns)}"
                    ) from None
            raise CatalogError(f"query {expr!r}", f"not a valid filter: {msg}") from None
        return out

    def tracks(self, source: str | None = None, noise: str = "none") -> pl.DataFrame:
        """One row per agent row of the source's scenes: dataset and setting identities, confirmed flag; each
        shard's setting diff applied to its dataset rows (schemas/TRACKS.md). A detection-noise setting's are its
        noisy rows as stored (DETECTIONS: the tracks columns, a false positive's ``agent_row`` -1, then the
        boxes), one per detection instead of one per agent row."""
        idx = self.source_index(source)
        noise = self._noise_name(noise)
        detection = self.config.setting(noise).kind == "detection"
        static_fp = {s["key"]: s["fingerprint"] for s in idx.shards}
        frames = []
        for s in self.noise_index(idx.name, noise)["shards"]:
            rows_key = layout.part_key(idx.name, "static", None, s["key"], static_fp[s["key"]], "track_rows.parquet")
            diff_key = layout.part_key(idx.name, "tracks", noise, s["key"], s["tracks_fingerprint"], "tracks.parquet")
            what = f"tracks of '{idx.name}' under '{noise}'"
            if detection:
                manifest = layout.manifest_key(idx.name, "tracks", noise, s["key"])
                frames.append(self.collect(self._scan(diff_key, manifest), what))
                continue
            rows = self.collect(self._scan(rows_key, layout.manifest_key(idx.name, "static", None, s["key"])), what)
            diff = self.collect(self._scan(diff_key, layout.manifest_key(idx.name, "tracks", noise, s["key"])), what)
            frames.append(apply_tracks_diff(rows, diff, f"cache files '{self.fs.path(diff_key)}' and its shard's rows"))
        if not frames:
            return pl.DataFrame(schema=DETECTIONS.polars_schema() if detection else TRACKS_SCHEMA)
        if detection:
            return pl.concat(frames)  # storage order: scene, frame, row
        return pl.concat(frames).sort("store_index", "agent_row")

    def status(self) -> list[dict]:
        """One row per (source, noise setting), every key of :data:`STATUS_SCHEMA` in every row (``lyftprep catalog
        ls``): built or not (``problem`` says why not and what to run), the source's counts and its size on disk
        (static shards and index, shared by every setting)."""
        rows = []
        for name in self.sources:
            base = {"source": name, "split": self.config.sources[name].split}
            try:
                idx = self.source_index(name)
            except CacheError as exc:
                blank = dict.fromkeys(("samples", "agents", "shards", "source_bytes", "quarantined"))
                rows += [
                    {**base, "noise": n, "built": False, **blank, "problem": exc.problem} for n in self.noise_settings
                ]
                continue
            m = idx.info
            base.update(
                samples=m.get("rows", {}).get("samples"),
                agents=m.get("rows", {}).get("agents"),
                shards=len(idx.shards),
                source_bytes=m.get("bytes", 0) + sum(s.get("bytes") or 0 for s in idx.shards),
                quarantined=len(idx.quarantined),
            )
            for noise in self.noise_settings:
                try:
                    self.noise_index(name, noise)
                    rows.append({**base, "noise": noise, "built": True, "problem": None})
                except CacheError as exc:
                    rows.append({**base, "noise": noise, "built": False, "problem": exc.problem})
        return [{k: row[k] for k in STATUS_SCHEMA} for row in rows]


_SQL_WORDS = {"and", "or", "not", "in", "is", "null", "true", "false", "like", "between", "abs", "sqrt"}


def _identifiers(expr: str) -> list[str]:
    import re

    no_strings = re.sub(r"'[^']*'", "", expr)
    return re.findall(r"\b[A-Za-z_][A-Za-z0-9_]*\b", no_strings)
