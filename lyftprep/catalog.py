"""The catalog: what is built, and queries over the sample and agent indices (polars).

Everything is found from ``catalog.yaml``: the cache root, then each source's index folder and its
``shards.json``, never by listing directories. An index built with other feature parameters than the
catalog now declares is refused as stale rather than served.

    cat = Catalog.open("catalog.yaml")
    cat.query("speed_mps > 3 and nn_dist_m < 4", source="sample", noise="idswitch-p0.02-N")
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import polars as pl

from lyftprep.errors import CacheError, CatalogError
from lyftprep.pipeline.config import CatalogConfig, load_catalog
from lyftprep.pipeline.index import index_dir, noise_index_dir, source_dir
from lyftprep.pipeline.publish import read_manifest
from lyftprep.pipeline.stages import identity_dir, static_dir, tracks_dir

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
}


@dataclass(frozen=True)
class SourceIndex:
    """A built source: its index folder and the shard table recorded with it."""

    name: str
    folder: str
    shards: dict[str, dict]
    info: dict

    def shard_static(self, cache: str, shard: str) -> str:
        return static_dir(source_dir(cache, self.name), shard)


class Catalog:
    """A catalog file and the cache it points to."""

    def __init__(self, config: CatalogConfig) -> None:
        self.config = config

    @classmethod
    def open(cls, path: str | os.PathLike[str] = DEFAULT_CATALOG, cache: str | None = None) -> Catalog:
        """Open ``path``; ``cache`` overrides the catalog's cache root."""
        return cls(load_catalog(path, cache=cache))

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
        folder = index_dir(self.cache, name)
        m = read_manifest(folder)
        if m is None:
            raise CacheError(f"source '{name}' (cache '{self.cache}')", f"not built yet: run {self.config.command()}")
        info = self._shards_json(folder)
        if info.get("params_fingerprint") != self.config.features.fingerprint():
            raise CacheError(
                f"source '{name}' (cache '{self.cache}')",
                f"stale: built with other feature parameters than the catalog declares; run {self.config.command()}",
            )
        idx = SourceIndex(name, folder, info["shards"], info)
        self._indices[name] = idx
        return idx

    def noise_folder(self, source: str, noise: str) -> str:
        """The built noise index folder of (source, setting); a CacheError when missing or stale."""
        folder = noise_index_dir(self.cache, source, noise)
        m = read_manifest(folder)
        if m is None:
            raise CacheError(
                f"source '{source}', noise setting '{noise}'",
                f"not built yet: run {self.config.command(noise=[noise])}",
            )
        info = self._shards_json(folder)
        if info.get("fingerprint") != self.config.setting(noise).fingerprint():
            raise CacheError(
                f"source '{source}', noise setting '{noise}'",
                "stale: built with other parameters than the catalog declares; "
                f"run {self.config.command(noise=[noise])}",
            )
        return folder

    def repair_hint(self, folder: str) -> str:
        """What to run about a damaged cache folder: the build trusts a folder with a manifest, so it goes first."""
        return f"remove '{folder}' and run {self.config.command()}"

    def _shards_json(self, folder: str) -> dict:
        try:
            with open(os.path.join(folder, "shards.json")) as fh:
                return json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise CacheError(
                f"index file '{os.path.join(folder, 'shards.json')}'", f"unreadable ({exc}); {self.repair_hint(folder)}"
            ) from None

    def map_raster_path(self, source: str | None = None) -> Path | None:
        """The map raster a built source's readers crop from (None: the source has no map)."""
        from lyftprep.maps.raster import RasterParams, cached_raster_path
        from lyftprep.maps.reader import read_meta

        info = self.source_index(source).info
        if not info.get("map"):
            return None
        params = RasterParams(pixel_size_m=info["params"]["pixel_size_m"])
        return cached_raster_path(info["map"], read_meta(info["meta"]), os.path.join(self.cache, "maps"), params)

    def static_shard(self, source: str, shard: str) -> str:
        return static_dir(source_dir(self.cache, source), shard)

    def identity_shard(self, source: str, noise: str, shard: str) -> str:
        return identity_dir(source_dir(self.cache, source), noise, shard)

    def tracks_shard(self, source: str, noise: str, shard: str) -> str:
        return tracks_dir(source_dir(self.cache, source), noise, shard)

    # ---- tables -----------------------------------------------------------------------------------------
    def _scan(self, path: str) -> pl.LazyFrame:
        """A lazy Parquet scan whose file is checked readable first (its footer), naming it when it is not."""
        try:
            pl.read_parquet_schema(path)
        except Exception as exc:
            raise CacheError(
                f"cache file '{path}'",
                f"unreadable ({str(exc).splitlines()[0]}); {self.repair_hint(os.path.dirname(path))}",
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
        return self._scan(os.path.join(idx.folder, "samples.parquet"))

    def scan_agents(self, source: str | None = None, noise: str = "none") -> pl.LazyFrame:
        """Lazy agent index joined with the setting's per-agent columns, ordered by (sample_id, agent_index).

        polars' join does not keep either side's order (its strategy, and so the order, varies between calls);
        the explicit sort makes every call, CSV export and cache comparison deterministic. Filters applied to
        the result are still pushed below the sort and the join into the Parquet scans.
        """
        idx = self.source_index(source)
        noise = self._noise_name(noise)
        agents = self._scan(os.path.join(idx.folder, "agents.parquet"))
        extra = self._scan(os.path.join(self.noise_folder(idx.name, noise), "agents_noise.parquet"))
        return agents.join(extra, on=AGENT_KEY, how="left").sort(AGENT_KEY).with_columns(pl.lit(noise).alias("noise"))

    def samples(self, source: str | None = None, noise: str = "none") -> pl.DataFrame:
        """One row per sample (frame) of ``source``; ``noise`` must be a built setting."""
        self.noise_folder(self.source_name(source), self._noise_name(noise))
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
        """One row per agent row of the source's scenes: dataset and setting identities, confirmed flag."""
        idx = self.source_index(source)
        noise = self._noise_name(noise)
        folder = self.noise_folder(idx.name, noise)
        with open(os.path.join(folder, "shards.json")) as fh:
            shards = json.load(fh)["shards"]
        files = [os.path.join(self.tracks_shard(idx.name, noise, s), "tracks.parquet") for s in sorted(shards)]
        frames = [self._scan(f) for f in files]
        return self.collect(pl.concat(frames).sort("agent_row"), f"tracks of '{idx.name}' under '{noise}'")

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
                blank = dict.fromkeys(("samples", "agents", "shards", "source_bytes"))
                rows += [
                    {**base, "noise": n, "built": False, **blank, "problem": exc.problem} for n in self.noise_settings
                ]
                continue
            m = read_manifest(idx.folder) or {}
            base.update(
                samples=m.get("rows", {}).get("samples"),
                agents=m.get("rows", {}).get("agents"),
                shards=len(idx.shards),
                source_bytes=m.get("bytes", 0) + sum(s.get("bytes") or 0 for s in idx.shards.values()),
            )
            for noise in self.noise_settings:
                try:
                    self.noise_folder(name, noise)
                    rows.append({**base, "noise": noise, "built": True, "problem": None})
                except CacheError as exc:
                    rows.append({**base, "noise": noise, "built": False, "problem": exc.problem})
        return [{k: row[k] for k in STATUS_SCHEMA} for row in rows]


_SQL_WORDS = {"and", "or", "not", "in", "is", "null", "true", "false", "like", "between", "abs", "sqrt"}


def _identifiers(expr: str) -> list[str]:
    import re

    no_strings = re.sub(r"'[^']*'", "", expr)
    return re.findall(r"\b[A-Za-z_][A-Za-z0-9_]*\b", no_strings)
