"""``catalog.yaml``: typed, validated configuration of sources, features, noise settings, shards and cache.

Every error names the catalog file and the key at fault (``sources.sample.store``). Relative paths are relative
to the catalog file, so a catalog and its data can move together.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from lyftprep.cache.options import StorageOptions
from lyftprep.errors import CatalogError
from lyftprep.features.config import FeatureParams
from lyftprep.tracking.settings import NoiseSetting

CATALOG_VERSION = 1
DEFAULT_CACHE = ".lyftprep/cache"
SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class SyntheticSpec:
    """An embedded synthetic Lyft-style dataset, generated on first use into the cache."""

    scenes: int = 8
    seed: int = 0
    frames: int = 248
    density: float | None = None


@dataclass(frozen=True)
class SourceConfig:
    """One or more l5kit-format stores (or an embedded synthetic one) with their map and split.

    A source of several stores (``store: [a.zarr, b.zarr]``) is one sample order, store after store; adding a
    store at the end builds only its shards.
    """

    name: str
    split: str = "train"
    stores: tuple[str, ...] = ()
    map: str | None = None
    meta: str | None = None
    synthetic: SyntheticSpec | None = None
    exclude_scenes: tuple[tuple[int, ...], ...] = ()  # per store
    max_scenes: int | None = None  # build only the first N scenes (quick looks at a big store)
    # l5kit's evaluation files: ``mask`` a ``mask.npz`` (one bool per agent row of the source's single store: the
    # agents to predict, as the test set's ``scenes/mask.npz`` and a chopped set's), ``ground_truth`` its ``gt.csv``
    mask: str | None = None
    ground_truth: str | None = None

    @property
    def store(self) -> str | None:
        """The source's store when it has exactly one (most do)."""
        return self.stores[0] if len(self.stores) == 1 else None


# Shard size, chosen by measurement (BENCHMARKS.md, "Shard size"): ~2,000 full samples is ~50 MB of identity-free
# features (MDS shards are 64 MiB), ≤ 10 files per scene at 14 settings, and per-task fixed costs ≤ 5 %.
DEFAULT_SAMPLES_PER_SHARD = 2048
# Bound on a shard task's memory: its scenes are held in memory together with what the stages derive from them
# (~500 B per agent row measured: ~500 MB for a task of a million rows).
DEFAULT_MAX_AGENT_ROWS_PER_SHARD = 1_000_000


@dataclass(frozen=True)
class ShardConfig:
    """How scenes are grouped into shards: a block of consecutive scenes of one store per shard.

    ``scenes_per_shard`` fixes the block; otherwise it is ``samples_per_shard`` divided by the store's median
    samples per scene, at most ``max_agent_rows_per_shard`` agent rows (whole scenes are read and tracked).
    """

    scenes_per_shard: int | None = None
    samples_per_shard: int = DEFAULT_SAMPLES_PER_SHARD
    max_agent_rows_per_shard: int = DEFAULT_MAX_AGENT_ROWS_PER_SHARD


@dataclass(frozen=True)
class CatalogConfig:
    path: str  # the catalog file
    cache: str  # cache root: a local path or an fsspec URL
    sources: dict[str, SourceConfig]
    features: FeatureParams
    noise: tuple[NoiseSetting, ...]
    shards: ShardConfig = field(default_factory=ShardConfig)
    noise_seed: int = 0
    cache_given: bool = False  # the cache root came from --cache / cache=, not from the file
    storage_options: StorageOptions = field(default_factory=StorageOptions)  # fsspec kwargs of a URL cache
    # a scene that fails validation fails the build (exit 2) instead of being quarantined (``--strict``)
    strict: bool = False
    # what `lyftprep build` builds without --source (None: every source); `lyftprep init` leaves train_full
    # (134,622 scenes) out so that nobody starts a 1 TB build by accident
    default_sources: tuple[str, ...] | None = None
    # user-defined detection-noise families: name → ``module:function`` (``hook(<name>)``; issue 26)
    noise_hooks: dict[str, str] = field(default_factory=dict)

    @property
    def cache_is_url(self) -> bool:
        return "://" in self.cache

    @property
    def noise_names(self) -> list[str]:
        return [s.name for s in self.noise]

    def command(self, name: str = "build", noise: Sequence[str] = (), sources: Sequence[str] = ()) -> str:
        """```lyftprep NAME --catalog X [--cache Y] [--noise ...] [--source ...]``` for this catalog: what messages
        tell users to run (``build`` builds what is missing, only ``noise`` when given; ``sources`` are named only
        where a plain build would leave one of them out, see ``default_sources``)."""
        parts = [f"lyftprep {name}", f"--catalog {_shown(self.path)}"]
        if self.cache_given:
            parts.append(f"--cache {_shown(self.cache)}")
        if noise:
            parts.append("--noise " + " ".join(noise))
        if self.default_sources is not None and any(s not in self.default_sources for s in sources):
            parts.append("--source " + " ".join(sources))
        return "`" + " ".join(parts) + "`"

    def setting(self, name: str) -> NoiseSetting:
        for s in self.noise:
            if s.name == name:
                return s
        raise CatalogError(
            f"catalog '{self.path}'", f"unknown noise setting {name!r}; declared: {', '.join(self.noise_names)}"
        )

    def selected(self, names: Sequence[str] | None = None, default: bool = False) -> CatalogConfig:
        """This catalog restricted to the sources ``names`` (``--source``, checked, in the catalog's order); with
        no names, ``default_sources`` when ``default`` (what ``build`` builds), else every source."""
        if names:
            for n in names:
                self.source(n)
            keep = set(names)
        elif default and self.default_sources is not None:
            keep = set(self.default_sources)
        else:
            return self
        return dataclasses.replace(self, sources={k: v for k, v in self.sources.items() if k in keep})

    def source(self, name: str) -> SourceConfig:
        if name not in self.sources:
            raise CatalogError(
                f"catalog '{self.path}'", f"unknown source {name!r}; declared: {', '.join(self.sources)}"
            )
        return self.sources[name]


def _shown(path: str) -> str:
    """``path`` relative to the working directory when it lies below it (shorter in messages), else as is."""
    rel = os.path.relpath(path) if os.path.isabs(path) else path
    return path if rel.startswith("..") else rel


def _fail(path: str, key: str, problem: str) -> CatalogError:
    return CatalogError(f"catalog '{path}', key '{key}'", problem)


def _check_keys(path: str, prefix: str, obj: dict, allowed: set[str]) -> None:
    unknown = sorted(set(obj) - allowed)
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise _fail(path, key, f"unknown key; allowed here: {', '.join(sorted(allowed))}")


def _mapping(path: str, key: str, obj: Any) -> dict:
    if obj is None:
        return {}
    if not isinstance(obj, dict):
        raise _fail(path, key, f"expected a mapping, got {type(obj).__name__}")
    return obj


def _int(path: str, key: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, key, f"expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise _fail(path, key, f"must be >= {minimum}, got {value}")
    return value


def _resolve(base: Path, value: str) -> str:
    if "://" in value:
        return value
    p = Path(os.path.expanduser(value))
    return str(p if p.is_absolute() else (base / p).resolve())


def _features(path: str, obj: Any) -> FeatureParams:
    obj = _mapping(path, "features", obj)
    fields = {f.name: f for f in dataclasses.fields(FeatureParams)}
    _check_keys(path, "features", obj, set(fields))
    kwargs: dict[str, Any] = {}
    for key, value in obj.items():
        default = getattr(FeatureParams(), key)
        where = f"features.{key}"
        if isinstance(default, tuple):
            if not isinstance(value, list | tuple) or len(value) != len(default):
                raise _fail(path, where, f"expected a list of {len(default)} numbers, got {value!r}")
            kind = type(default[0])
            try:
                kwargs[key] = tuple(kind(v) for v in value)
            except (TypeError, ValueError):
                raise _fail(path, where, f"expected numbers, got {value!r}") from None
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise _fail(path, where, f"expected true or false, got {value!r}")
            kwargs[key] = value
        elif isinstance(default, int):
            kwargs[key] = _int(path, where, value, minimum=0)
        else:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise _fail(path, where, f"expected a number, got {value!r}")
            kwargs[key] = float(value)
    try:
        return FeatureParams(**kwargs)
    except ValueError as exc:
        raise _fail(path, "features", str(exc)) from None


def _synthetic(path: str, key: str, obj: Any) -> SyntheticSpec:
    if obj is True:
        return SyntheticSpec()
    obj = _mapping(path, key, obj)
    _check_keys(path, key, obj, {"scenes", "seed", "frames", "density"})
    spec = SyntheticSpec()
    kwargs: dict[str, Any] = {}
    for name in ("scenes", "seed", "frames"):
        if name in obj:
            kwargs[name] = _int(path, f"{key}.{name}", obj[name], minimum=1 if name != "seed" else 0)
    if "density" in obj:
        if isinstance(obj["density"], bool) or not isinstance(obj["density"], int | float) or obj["density"] <= 0:
            raise _fail(path, f"{key}.density", f"expected a positive number, got {obj['density']!r}")
        kwargs["density"] = float(obj["density"])
    return dataclasses.replace(spec, **kwargs)


def _sources(path: str, base: Path, obj: Any) -> dict[str, SourceConfig]:
    obj = _mapping(path, "sources", obj)
    if not obj:
        raise _fail(path, "sources", "declare at least one source")
    out = {}
    for name, spec in obj.items():
        key = f"sources.{name}"
        if not isinstance(name, str) or not name.replace("-", "").replace("_", "").isalnum():
            raise _fail(path, key, "a source name must be letters, digits, '-' or '_'")
        spec = _mapping(path, key, spec)
        _check_keys(
            path,
            key,
            spec,
            {"store", "map", "meta", "split", "synthetic", "exclude_scenes", "max_scenes", "mask", "ground_truth"},
        )
        has_store, has_synth = "store" in spec, "synthetic" in spec
        if has_store == has_synth:
            raise _fail(path, key, "give exactly one of 'store' (an l5kit zarr) or 'synthetic'")
        split = spec.get("split", "train")
        if split not in SPLITS:
            raise _fail(path, f"{key}.split", f"expected one of {', '.join(SPLITS)}, got {split!r}")
        stores = _stores(path, base, f"{key}.store", spec["store"]) if has_store else ()
        for k in ("map", "meta", "mask", "ground_truth"):
            if k in spec and not isinstance(spec[k], str):
                raise _fail(path, f"{key}.{k}", f"expected a path, got {spec[k]!r}")
        if "map" in spec and "meta" not in spec:
            raise _fail(path, f"{key}.meta", "a map needs its meta.json (world_to_ecef)")
        if ("mask" in spec or "ground_truth" in spec) and len(stores) != 1:
            raise _fail(path, key, "'mask' and 'ground_truth' need a source of exactly one store")
        out[name] = SourceConfig(
            name=name,
            split=split,
            stores=stores,
            map=_resolve(base, spec["map"]) if "map" in spec else None,
            meta=_resolve(base, spec["meta"]) if "meta" in spec else None,
            synthetic=_synthetic(path, f"{key}.synthetic", spec["synthetic"]) if has_synth else None,
            exclude_scenes=_exclude(path, f"{key}.exclude_scenes", spec.get("exclude_scenes", []), stores),
            max_scenes=_int(path, f"{key}.max_scenes", spec["max_scenes"], 1) if "max_scenes" in spec else None,
            mask=_resolve(base, spec["mask"]) if "mask" in spec else None,
            ground_truth=_resolve(base, spec["ground_truth"]) if "ground_truth" in spec else None,
        )
    return out


def store_tag(store: str) -> str:
    """A store's name in shard keys: its file stem (``train_full`` for ``…/train_full.zarr``)."""
    name = store.rstrip("/").rsplit("/", 1)[-1]
    return name.removesuffix(".zarr") or "store"


def _stores(path: str, base: Path, key: str, value: Any) -> tuple[str, ...]:
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, str) and v for v in values):
        raise _fail(path, key, f"expected a path (or a list of paths) of l5kit zarr stores, got {value!r}")
    stores = tuple(_resolve(base, v) for v in values)
    tags = [store_tag(s) for s in stores]
    dup = next((t for t in tags if tags.count(t) > 1), None)
    if dup is not None:
        raise _fail(path, key, f"two stores are named {dup!r}: a source's stores need distinct file names")
    return stores


def _exclude(path: str, key: str, value: Any, stores: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """``[3, 7]`` (one store) or ``{store stem: [3, 7]}`` (any number of stores) → per-store scene tuples."""
    n = max(len(stores), 1)
    if isinstance(value, list):
        if value and n > 1:
            raise _fail(path, key, "this source has several stores: give {store name: [scenes]}")
        return (tuple(_int(path, key, v, 0) for v in value),) + ((),) * (n - 1)
    if isinstance(value, dict):
        tags = [store_tag(s) for s in stores]
        unknown = sorted(set(value) - set(tags))
        if unknown:
            raise _fail(path, f"{key}.{unknown[0]}", f"no such store; stores: {', '.join(tags)}")
        return tuple(tuple(_int(path, f"{key}.{t}", v, 0) for v in (value.get(t) or [])) for t in tags)
    raise _fail(path, key, "expected a list of scene indices (or {store name: [scenes]})")


def _noise_entries(path: str, base: Path, obj: Any, key: str, depth: int = 0) -> list[Any]:
    """Flatten the settings list: names, {name, seed, ...} mappings and {include: file} lists."""
    if not isinstance(obj, list):
        raise _fail(path, key, "expected a list of noise settings")
    out: list[Any] = []
    for i, entry in enumerate(obj):
        where = f"{key}[{i}]"
        if isinstance(entry, dict) and "include" in entry:
            _check_keys(path, where, entry, {"include"})
            inc = Path(_resolve(base, entry["include"]))
            if depth > 3:
                raise _fail(path, where, "includes nest too deeply")
            try:
                doc = yaml.safe_load(inc.read_text())
            except (OSError, yaml.YAMLError) as exc:
                raise _fail(path, f"{where}.include", f"cannot read {inc}: {exc}") from None
            settings = doc.get("settings") if isinstance(doc, dict) else doc
            out.extend(_noise_entries(str(inc), inc.parent, settings, "settings", depth + 1))
        else:
            out.append((where, entry))
    return out


def _noise(
    path: str, base: Path, obj: Any, hooks: dict[str, str] | None = None
) -> tuple[tuple[NoiseSetting, ...], int]:
    obj = _mapping(path, "noise", obj)
    _check_keys(path, "noise", obj, {"seed", "settings"})
    seed = _int(path, "noise.seed", obj.get("seed", 0), minimum=0)
    entries = _noise_entries(path, base, obj.get("settings", ["none"]), "noise.settings")
    settings: dict[str, NoiseSetting] = {}
    for where, entry in entries:
        if isinstance(entry, str):
            name, overrides, s_seed = entry, {}, seed
        elif isinstance(entry, dict) and "name" in entry:
            overrides = {k: v for k, v in entry.items() if k not in ("name", "seed")}
            name, s_seed = entry["name"], entry.get("seed", seed)
        else:
            raise _fail(path, where, f"expected a setting name or a mapping with 'name', got {entry!r}")
        try:
            setting = NoiseSetting.parse(name, seed=s_seed, hooks=hooks, **overrides)
        except CatalogError as exc:
            raise _fail(path, where, f"{name!r}: {exc.problem}") from None
        if name in settings and settings[name] != setting:
            raise _fail(path, where, f"noise setting {name!r} is declared twice with different parameters")
        settings[name] = setting
    if "none" not in settings:
        settings = {"none": NoiseSetting.parse("none", seed=seed), **settings}
    return tuple(settings.values()), seed


_SCALARS = (str, int, float, bool, type(None))


def _storage_options(path: str, obj: Any) -> StorageOptions:
    """``storage_options``: fsspec keyword arguments of a URL cache (endpoint, region, credentials or a
    profile), e.g. ``{client_kwargs: {endpoint_url: http://minio:9000}, anon: false}``. Credentials are better
    left to the environment (``AWS_ACCESS_KEY_ID``, ``AWS_PROFILE``, …) than written into a catalog file."""

    def check(key: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                if not isinstance(k, str) or not k:
                    raise _fail(path, key, f"option names must be non-empty strings, got {k!r}")
                check(f"{key}.{k}", v)
        elif isinstance(value, list):
            for i, v in enumerate(value):
                check(f"{key}[{i}]", v)
        elif not isinstance(value, _SCALARS):
            raise _fail(path, key, f"expected a string, number, true/false, a list or a mapping, got {value!r}")

    obj = _mapping(path, "storage_options", obj)
    check("storage_options", obj)
    return StorageOptions(obj)


def _cache_root(path: str, cache_root: Any) -> str:
    if not isinstance(cache_root, str) or not cache_root:
        raise _fail(path, "cache", f"expected a path or URL, got {cache_root!r}")
    if cache_root.startswith("file://"):
        return cache_root.removeprefix("file://")
    if "://" in cache_root:
        protocol, rest = cache_root.split("://", 1)
        try:
            import fsspec

            fsspec.get_filesystem_class(protocol)
        except (ImportError, ValueError) as exc:
            raise _fail(path, "cache", f"{cache_root!r}: no fsspec filesystem for {protocol!r} ({exc})") from None
        if not rest.strip("/"):
            raise _fail(path, "cache", f"{cache_root!r}: name a bucket (and a prefix), e.g. s3://bucket/lyftprep")
    return cache_root


def load_catalog(
    path: str | os.PathLike[str], cache: str | None = None, storage_options: dict[str, Any] | None = None
) -> CatalogConfig:
    """Read and validate a catalog file; ``cache`` overrides its cache root (``--cache``), ``storage_options``
    extend (and override) the file's fsspec options for a URL cache."""
    path = str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise CatalogError(f"catalog '{path}'", f"cannot read it: {exc.strerror or exc}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CatalogError(f"catalog '{path}'", f"not valid YAML: {exc}") from None
    doc = _mapping(path, "(top level)", doc)
    _check_keys(
        path,
        "",
        doc,
        {
            "version",
            "cache",
            "storage_options",
            "sources",
            "features",
            "noise",
            "shards",
            "strict",
            "default_sources",
            "noise_hooks",
        },
    )
    strict = doc.get("strict", False)
    if not isinstance(strict, bool):
        raise _fail(path, "strict", f"expected true or false, got {strict!r}")
    version = doc.get("version", CATALOG_VERSION)
    if version != CATALOG_VERSION:
        raise _fail(path, "version", f"this lyftprep reads catalog version {CATALOG_VERSION}, got {version!r}")
    base = Path(path).resolve().parent
    cache_root = _cache_root(path, cache if cache is not None else doc.get("cache", DEFAULT_CACHE))
    options = {**_storage_options(path, doc.get("storage_options")), **(storage_options or {})}
    shards = _mapping(path, "shards", doc.get("shards"))
    _check_keys(path, "shards", shards, {"scenes_per_shard", "samples_per_shard", "max_agent_rows_per_shard"})
    noise, seed = _noise(path, base, doc.get("noise"), _noise_hooks(path, doc.get("noise_hooks")))
    sources = _sources(path, base, doc.get("sources"))
    return CatalogConfig(
        path=str(Path(path).resolve()),
        cache=_resolve(Path.cwd() if cache is not None else base, cache_root),
        sources=sources,
        features=_features(path, doc.get("features")),
        noise=noise,
        shards=ShardConfig(
            scenes_per_shard=(
                _int(path, "shards.scenes_per_shard", shards["scenes_per_shard"], 1)
                if shards.get("scenes_per_shard") is not None
                else None
            ),
            samples_per_shard=_int(
                path, "shards.samples_per_shard", shards.get("samples_per_shard", DEFAULT_SAMPLES_PER_SHARD), 1
            ),
            max_agent_rows_per_shard=_int(
                path,
                "shards.max_agent_rows_per_shard",
                shards.get("max_agent_rows_per_shard", DEFAULT_MAX_AGENT_ROWS_PER_SHARD),
                1,
            ),
        ),
        noise_seed=seed,
        cache_given=cache is not None,
        storage_options=StorageOptions(options),
        strict=strict,
        default_sources=_default_sources(path, doc.get("default_sources"), sources),
        noise_hooks=_noise_hooks(path, doc.get("noise_hooks")),
    )


def _default_sources(path: str, value: Any, sources: dict[str, SourceConfig]) -> tuple[str, ...] | None:
    """``default_sources: [sample, validate]``: the sources a plain ``lyftprep build`` builds."""
    if value is None:
        return None
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise _fail(path, "default_sources", f"expected a non-empty list of source names, got {value!r}")
    unknown = [v for v in value if v not in sources]
    if unknown:
        raise _fail(path, "default_sources", f"unknown source {unknown[0]!r}; declared: {', '.join(sources)}")
    return tuple(dict.fromkeys(value))


def _noise_hooks(path: str, obj: Any) -> dict[str, str]:
    """``noise_hooks:``: each name maps to a ``module:function`` that loads and declares a version."""
    from lyftprep.tracking.perception import load_hook

    out = {}
    for name, target in _mapping(path, "noise_hooks", obj).items():
        key = f"noise_hooks.{name}"
        if not (isinstance(name, str) and re.fullmatch(r"[A-Za-z_]\w*", name)):
            raise _fail(path, key, "a hook name is a Python identifier")
        if not (isinstance(target, str) and re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", target)):
            raise _fail(path, key, f"expected module:function, got {target!r}")
        load_hook(target, f"catalog '{path}', key '{key}'")
        out[name] = target
    return out
