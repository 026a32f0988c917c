"""Verification of a built cache: everything a reader trusts, against its manifest.

What is checked, for each built source: its index (``index.json`` and the files it names), every static shard
output the index names (its manifest's fingerprint equal to the index's, every file's size and sha256), the map
raster its readers crop from, its embedded synthetic inputs, and for each noise setting asked for: the
setting's index and every identity and tracks output it names. What is found is sorted:

* a **fault**: something that should be there and is damaged (a file missing, changed or unreadable, a
  manifest missing or unreadable, a fingerprint other than the index's); the repair removes the manifest (or
  folder) that vouches for it, so the next build rewrites exactly that output;
* **not built**: a source or noise setting the build never published (or published for other parameters than
  the catalog now declares); not a fault, reported apart with the command that builds it.

``BUILD.json`` and the ledger are read by the builder only (readers trust manifests, never them), so they are
not checked. Everything goes through the cache's storage: on an object store sizes come from the store and
hashes are streamed from it (nothing is copied to the local cache).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from lyftprep.cache import layout
from lyftprep.cache.manifest import (
    Problem,
    read_manifest,
    seal_intact,
    verify_files,
    verify_folder_output,
    verify_manifest,
)
from lyftprep.errors import BadInputError, CacheError


@dataclass(frozen=True)
class NotBuilt:
    """A source or (source, noise setting) the cache does not hold: what, why, and the command that builds it."""

    what: str
    reason: str  # "" when never built; else why what is there does not count (stale)
    fix: str

    def __str__(self) -> str:
        return f"{self.what}: {self.reason + '; ' if self.reason else ''}{self.fix}"


@dataclass
class VerifyReport:
    checked: int = 0  # outputs (manifests or folders) checked
    faults: list[Problem] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)  # what to remove before rebuilding: manifests, folders
    not_built: list[NotBuilt] = field(default_factory=list)
    listings: dict[str, dict[str, int]] = field(default_factory=dict, repr=False)  # folder -> {name: bytes}
    # source -> (scenes its build quarantined, warnings), from its index: not faults, listed
    left_out: dict[str, tuple[list[dict], list[str]]] = field(default_factory=dict)

    def listing(self, fs, prefix: str) -> dict[str, int]:
        """One listing per folder per run (an object store answers a listing for the price of one file)."""
        if prefix not in self.listings:
            self.listings[prefix] = fs.listdir(prefix)
        return self.listings[prefix]

    def add(self, vouching: str | None, problems: list[Problem]) -> bool:
        """Record one checked output; ``vouching`` is the path whose removal makes a build redo it (None: a
        build redoes it as it is)."""
        self.checked += 1
        self.faults += problems
        if problems and vouching is not None:
            self.damaged.append(vouching)
        return not problems


def verify_catalog(cat, noise: Sequence[str] | None = None, deep: bool = True) -> VerifyReport:
    """Check every source the catalog declares, under ``noise`` (default: every declared setting)."""
    names = list(noise) if noise else cat.noise_settings
    for name in names:
        cat.config.setting(name)  # an unknown name is bad input, not "not built"
    report = VerifyReport()
    for source in cat.sources:
        verify_source(cat, source, names, report, deep)
    return report


def _index(cat, prefix: str, report: VerifyReport, deep: bool, load, what: str, fix: str):
    """An index's manifest and files; the loaded index, or None (not built, stale or damaged: recorded)."""
    fs = cat.fs
    key = f"{prefix}/{layout.INDEX_MANIFEST}"
    if not fs.exists(key):
        report.not_built.append(NotBuilt(what, "", f"run {fix}"))
        return None
    m = read_manifest(fs, key)
    if m is None:
        report.add(fs.path(key), [Problem(fs.path(key), "missing or unreadable manifest")])
        return None
    if not seal_intact(m):
        report.add(fs.path(key), [Problem(fs.path(key), "the manifest was altered (its own sha256 differs)")])
        return None
    if not report.add(fs.path(key), verify_files(fs, prefix, m["files"], deep, sizes=report.listing(fs, prefix))):
        return None
    try:
        return load()
    except CacheError as exc:  # stale: built for other parameters
        report.not_built.append(NotBuilt(what, exc.problem, f"run {fix}"))
        return None


def verify_source(cat, source: str, noise: Sequence[str], report: VerifyReport, deep: bool = True) -> None:
    fix = cat.config.command(noise=noise, sources=[source])
    idx = _index(
        cat, layout.index_prefix(source), report, deep, lambda: cat.source_index(source), f"source {source}", fix
    )
    if idx is None:
        return
    if idx.quarantined or idx.warnings:
        report.left_out[source] = (idx.quarantined, idx.warnings)
    _outputs(cat, report, source, [("static", None, s["key"], s["fingerprint"]) for s in idx.shards], deep)
    _verify_inputs(cat, source, report, deep)
    _verify_map_raster(cat, source, report, deep)
    for name in noise:
        verify_setting(cat, source, name, report, deep)


def verify_setting(cat, source: str, noise: str, report: VerifyReport, deep: bool = True) -> None:
    fix = cat.config.command(noise=[noise], sources=[source])
    what = f"source {source}, noise {noise}"
    nidx = _index(
        cat, layout.noise_index_prefix(source, noise), report, deep, lambda: cat.noise_index(source, noise), what, fix
    )
    if nidx is None:
        return
    outputs = []
    for s in nidx["shards"]:
        outputs.append(("identity", noise, s["key"], s["fingerprint"]))
        outputs.append(("tracks", noise, s["key"], s["tracks_fingerprint"]))
    _outputs(cat, report, source, outputs, deep)


def _outputs(cat, report: VerifyReport, source: str, outputs: list[tuple], deep: bool) -> None:
    """Shard outputs ``(stage, setting, shard, fingerprint)`` against their manifests (concurrently on an object
    store), recorded in order."""
    for stage, setting in dict.fromkeys((o[0], o[1]) for o in outputs):
        report.listing(cat.fs, layout.stage_prefix(source, stage, setting))

    def check(output: tuple) -> tuple[str, list[Problem]]:
        stage, setting, shard, fp = output
        key = layout.manifest_key(source, stage, setting, shard)
        sizes = report.listings[layout.stage_prefix(source, stage, setting)]
        return cat.fs.path(key), verify_manifest(cat.fs, key, fp, deep, sizes)

    for where, problems in cat.fs.map(check, outputs):
        report.add(where, problems)


def _folder(cat, report: VerifyReport, prefix: str, deep: bool) -> None:
    report.add(cat.fs.path(prefix), verify_folder_output(cat.fs, prefix, deep))


def _verify_inputs(cat, source: str, report: VerifyReport, deep: bool) -> None:
    """An embedded synthetic dataset lives in the cache (its map and meta locate the raster): check it too."""
    from lyftprep.pipeline.inputs import synthetic_key

    spec = cat.config.source(source).synthetic
    if spec is not None:
        _folder(cat, report, synthetic_key(spec), deep)


def _verify_map_raster(cat, source: str, report: VerifyReport, deep: bool) -> None:
    try:
        key = cat.map_raster_key(source)
    except BadInputError as exc:  # the map or meta file the index names is gone or unreadable
        report.add(None, [Problem(exc.where, f"cannot locate the map raster: {exc.problem}")])
        return
    if key is None:
        return
    if not any(True for _ in cat.fs.walk(key)):
        report.add(None, [Problem(cat.fs.path(key), f"map raster of source {source} is missing")])
        return
    _folder(cat, report, key, deep)
