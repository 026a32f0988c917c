"""Verification of a built cache: everything a reader trusts, against its manifest.

What is checked, for each built source: its index, every static shard the index names (fingerprints equal to
the index's), the map raster its readers crop from, its embedded synthetic inputs, and for each noise setting
asked for: the setting's index and every identity and tracks shard it names. The per-folder check is
:func:`lyftprep.pipeline.publish.verify_folder`; this module only walks the cache and sorts what it finds:

* a **fault**: a folder that should be there and is damaged (a file missing, changed, unlisted, an unreadable
  manifest, a fingerprint other than the index's) or missing although an index names it;
* **not built**: a source or noise setting the build never published (or published for other parameters than
  the catalog now declares); not a fault, reported apart with the command that builds it.

``BUILD.json`` and the ledger are read by the builder only (readers trust manifests, never them), so they are
not checked.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

from lyftprep.errors import BadInputError, CacheError
from lyftprep.pipeline.index import index_dir, noise_index_dir
from lyftprep.pipeline.publish import VerifyProblem, read_manifest, verify_folder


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
    checked: int = 0  # folders checked against their manifests
    faults: list[VerifyProblem] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)  # the folders holding the faults (to remove, then rebuild)
    not_built: list[NotBuilt] = field(default_factory=list)

    def check(self, folder: str, deep: bool, fingerprint: str | None = None) -> bool:
        """Check one folder against its manifest (and, when given, the fingerprint its index records)."""
        self.checked += 1
        found = verify_folder(folder, deep)
        m = read_manifest(folder)
        if not found and fingerprint is not None and m is not None and m["fingerprint"] != fingerprint:
            found = [VerifyProblem(str(folder), "fingerprint differs from the index's")]
        self.fault(str(folder), found)
        return not found

    def fault(self, folder: str, problems: list[VerifyProblem]) -> None:
        self.faults += problems
        if problems and os.path.isdir(folder):
            self.damaged.append(folder)


def verify_catalog(cat, noise: Sequence[str] | None = None, deep: bool = True) -> VerifyReport:
    """Check every source the catalog declares, under ``noise`` (default: every declared setting)."""
    names = list(noise) if noise else cat.noise_settings
    for name in names:
        cat.config.setting(name)  # an unknown name is bad input, not "not built"
    report = VerifyReport()
    for source in cat.sources:
        verify_source(cat, source, names, report, deep)
    return report


def verify_source(cat, source: str, noise: Sequence[str], report: VerifyReport, deep: bool = True) -> None:
    folder = index_dir(cat.cache, source)
    if not os.path.isdir(folder):
        report.not_built.append(NotBuilt(f"source {source}", "", f"run {cat.config.command(noise=noise)}"))
        return
    if not report.check(folder, deep):
        return  # its shards.json cannot be trusted to say what else to check
    try:
        idx = cat.source_index(source)
    except CacheError as exc:  # stale: built for other feature parameters
        report.not_built.append(NotBuilt(f"source {source}", exc.problem, f"run {cat.config.command(noise=noise)}"))
        return
    for shard, info in sorted(idx.shards.items()):
        report.check(cat.static_shard(source, shard), deep, info["fingerprint"])
    _verify_inputs(cat, source, report, deep)
    _verify_map_raster(cat, source, report, deep)
    for name in noise:
        verify_setting(cat, source, name, report, deep)


def verify_setting(cat, source: str, noise: str, report: VerifyReport, deep: bool = True) -> None:
    what = f"source {source}, noise {noise}"
    folder = noise_index_dir(cat.cache, source, noise)
    if not os.path.isdir(folder):
        report.not_built.append(NotBuilt(what, "", f"run {cat.config.command(noise=[noise])}"))
        return
    if not report.check(folder, deep):
        return
    try:
        cat.noise_folder(source, noise)
    except CacheError as exc:  # stale: built for other noise parameters
        report.not_built.append(NotBuilt(what, exc.problem, f"run {cat.config.command(noise=[noise])}"))
        return
    with open(os.path.join(folder, "shards.json")) as fh:
        shards = json.load(fh)["shards"]
    for shard, info in sorted(shards.items()):
        report.check(cat.identity_shard(source, noise, shard), deep, info["fingerprint"])
        report.check(cat.tracks_shard(source, noise, shard), deep, info["tracks_fingerprint"])


def _verify_inputs(cat, source: str, report: VerifyReport, deep: bool) -> None:
    """An embedded synthetic dataset lives in the cache (its map and meta locate the raster): check it too."""
    from lyftprep.pipeline.inputs import synthetic_dir

    spec = cat.config.source(source).synthetic
    if spec is not None:
        report.check(synthetic_dir(cat.cache, spec), deep)


def _verify_map_raster(cat, source: str, report: VerifyReport, deep: bool) -> None:
    try:
        path = cat.map_raster_path(source)
    except BadInputError as exc:  # the map or meta file the index names is gone or unreadable
        report.fault(f"source {source}", [VerifyProblem(exc.where, f"cannot locate the map raster: {exc.problem}")])
        return
    if path is None:
        return
    if not path.is_dir():
        report.fault(str(path), [VerifyProblem(str(path), f"map raster of source {source} is missing")])
        return
    report.check(str(path), deep)
