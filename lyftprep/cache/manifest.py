"""Stage outputs: data files first, then the manifest that names them (sizes, sha256), then old files go.

``StageOutput`` is how a stage writes one shard's output through a cache's storage (:mod:`lyftprep.cache.fs`);
``verify_manifest`` checks the files a manifest names, so ``lyftprep verify`` and the fault tests use one rule:
an output is complete exactly when its manifest is present, carries the expected fingerprint and every file it
names has the recorded size (and hash).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from lyftprep.cache import layout
from lyftprep.cache.paths import sha256_path

if TYPE_CHECKING:  # the storages use the manifests: only their type is needed here
    from lyftprep.cache.fs import CacheFS

MANIFEST_VERSION = 2
SEAL = "manifest_sha256"


def seal(manifest: dict) -> dict:
    """The manifest with the sha256 of its own canonical JSON (without this field), so a changed byte in a
    manifest is found like one in the files it names."""
    body = {k: v for k, v in manifest.items() if k != SEAL}
    return {**body, SEAL: hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()}


def seal_intact(manifest: dict) -> bool:
    """True unless the manifest carries a seal that its content no longer matches (older ones carry none)."""
    return SEAL not in manifest or seal(manifest)[SEAL] == manifest[SEAL]


@dataclass
class StageOutput:
    """One shard-level stage output being written: ``staging(part)`` → write there → ``add(part, path)`` for each
    part, then ``publish``."""

    fs: CacheFS
    prefix: str  # the stage folder
    shard: str
    stage: str
    fingerprint: str
    manifest: str | None = None  # the manifest's file name (default ``<shard>.<stage>.json``)
    files: dict[str, dict] = field(default_factory=dict)

    @property
    def manifest_key(self) -> str:
        return f"{self.prefix}/{self.manifest or layout.manifest_name(self.shard, self.stage)}"

    def key(self, part: str) -> str:
        return f"{self.prefix}/{layout.part_name(self.shard, self.fingerprint, part)}"

    def staging(self, part: str) -> str:
        return self.fs.staging_path(self.key(part))

    def add(self, part: str, staging: str) -> None:
        """Commit a written part (its size and hash go into the manifest)."""
        name = layout.part_name(self.shard, self.fingerprint, part)
        self.files[name] = {"bytes": os.path.getsize(staging), "sha256": sha256_path(staging)}
        self.fs.commit(staging, self.key(part))

    def publish(self, rows: dict[str, int], extra: dict | None = None) -> dict:
        """Write the manifest (the output is now complete), then remove what the previous manifest named only."""
        previous = self.fs.read_json(self.manifest_key) or {}
        manifest = {
            "manifest_version": MANIFEST_VERSION,
            "stage": self.stage,
            "shard": self.shard,
            "fingerprint": self.fingerprint,
            "rows": rows,
            "files": self.files,
            "bytes": sum(f["bytes"] for f in self.files.values()),
            **(extra or {}),
        }
        self.fs.write_json(self.manifest_key, seal(manifest))
        for name in set(previous.get("files", {})) - set(self.files):
            self.fs.delete(f"{self.prefix}/{name}")
        return manifest


def has_fingerprint(fs: CacheFS, key: str, fingerprint: str) -> bool:
    """Whether the manifest (or index.json) at ``key`` exists and records ``fingerprint``: an output is current."""
    m = fs.read_json(key)
    return m is not None and m.get("fingerprint") == fingerprint


def read_manifest(fs: CacheFS, key: str) -> dict | None:
    """A manifest, or None when missing, unreadable or not a manifest (then its output is not complete)."""
    m = fs.read_json(key)
    return m if m is not None and "fingerprint" in m and isinstance(m.get("files"), dict) else None


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a cache: where, and what."""

    where: str
    problem: str


def verify_files(
    fs: CacheFS, prefix: str, files: dict[str, dict], deep: bool = True, its: str = "its",
    sizes: Mapping[str, int] | None = None,
) -> list[Problem]:  # fmt: skip
    """Each listed file (relative to ``prefix``) present with its size, and its sha256 when ``deep``
    (``its``: how messages refer to the manifest, "its" or "the" for a folder's; ``sizes``: a listing of
    ``prefix`` already made, {name: bytes}, so an object store is not asked once per file)."""

    def check(item: tuple[str, dict]) -> Problem | None:
        name, info = item
        key = f"{prefix}/{name}"
        size = fs.size(key) if sizes is None else sizes.get(name)
        if size is None:
            return Problem(fs.path(key), f"listed in {its} manifest but missing")
        if size != info["bytes"]:
            return Problem(fs.path(key), f"size {size} != manifest {info['bytes']}")
        if deep and fs.sha256(key, size) != info["sha256"]:
            return Problem(fs.path(key), f"sha256 differs from {its} manifest")
        return None

    problems = [p for p in fs.map(check, sorted(files.items())) if p is not None]
    return problems


def verify_manifest(
    fs: CacheFS, key: str, fingerprint: str | None = None, deep: bool = True, sizes: Mapping[str, int] | None = None
) -> list[Problem]:
    """The files of the manifest at ``key`` (and its fingerprint, when one is expected; ``sizes``: a listing of
    its folder)."""
    m = read_manifest(fs, key)
    if m is None:
        return [Problem(fs.path(key), "missing or unreadable manifest")]
    if not seal_intact(m):
        return [Problem(fs.path(key), "the manifest was altered (its own sha256 differs)")]
    if fingerprint is not None and m["fingerprint"] != fingerprint:
        return [Problem(fs.path(key), "fingerprint differs from the index's (a stale or foreign output)")]
    return verify_files(fs, key.rsplit("/", 1)[0], m["files"], deep, sizes=sizes)


def verify_folder_output(fs: CacheFS, prefix: str, deep: bool = True) -> list[Problem]:
    """A folder output (a map raster, the synthetic inputs) against its MANIFEST.json: every listed file present
    with its size (and hash when ``deep``), none unlisted."""
    key = f"{prefix}/{layout.FOLDER_MANIFEST}"
    present = {k[len(prefix) + 1 :]: size for k, size in fs.walk(prefix)}
    if not present:
        return [Problem(fs.path(prefix), "missing folder")]
    m = read_manifest(fs, key)
    if m is None:
        return [Problem(fs.path(prefix), f"missing or unreadable {layout.FOLDER_MANIFEST}")]
    if not seal_intact(m):
        return [Problem(fs.path(key), "the manifest was altered (its own sha256 differs)")]
    problems = verify_files(fs, prefix, m["files"], deep, its="the", sizes=present)
    for name in sorted(set(present) - set(m["files"]) - {layout.FOLDER_MANIFEST}):
        problems.append(Problem(fs.path(f"{prefix}/{name}"), "not listed in the manifest"))
    return problems
