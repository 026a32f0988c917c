"""Stage outputs: data files first, then the manifest that names them (sizes, sha256), then old files go.

``StageOutput`` is how a stage writes one shard's output through a cache's storage (:mod:`lyftprep.cache.fs`);
``verify_manifest`` checks the files a manifest names, so ``lyftprep verify`` and the fault tests use one rule:
an output is complete exactly when its manifest is present, carries the expected fingerprint and every file it
names has the recorded size (and hash).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field

from lyftprep.cache import layout
from lyftprep.cache.fs import LocalCacheFS

MANIFEST_VERSION = 2


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class StageOutput:
    """One shard-level stage output being written: ``staging(part)`` → write there → ``add(part, path)`` for each
    part, then ``publish``."""

    fs: LocalCacheFS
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
        self.files[name] = {"bytes": os.path.getsize(staging), "sha256": sha256_file(staging)}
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
        self.fs.write_json(self.manifest_key, manifest)
        for name in set(previous.get("files", {})) - set(self.files):
            self.fs.delete(f"{self.prefix}/{name}")
        return manifest


def read_manifest(fs: LocalCacheFS, key: str) -> dict | None:
    """A manifest, or None when missing, unreadable or not a manifest (then its output is not complete)."""
    m = fs.read_json(key)
    return m if m is not None and "fingerprint" in m and isinstance(m.get("files"), dict) else None


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a cache: where, and what."""

    where: str
    problem: str


def verify_files(fs: LocalCacheFS, prefix: str, files: dict[str, dict], deep: bool = True) -> list[Problem]:
    """Each listed file (relative to ``prefix``) present with its size, and its sha256 when ``deep``."""
    problems = []
    for name, info in sorted(files.items()):
        key = f"{prefix}/{name}"
        size = fs.size(key)
        if size is None:
            problems.append(Problem(fs.path(key), "listed in its manifest but missing"))
        elif size != info["bytes"]:
            problems.append(Problem(fs.path(key), f"size {size} != manifest {info['bytes']}"))
        elif deep and sha256_file(fs.path(key)) != info["sha256"]:
            problems.append(Problem(fs.path(key), "sha256 differs from its manifest"))
    return problems


def verify_manifest(fs: LocalCacheFS, key: str, fingerprint: str | None = None, deep: bool = True) -> list[Problem]:
    """The files of the manifest at ``key`` (and its fingerprint, when one is expected)."""
    m = read_manifest(fs, key)
    if m is None:
        return [Problem(fs.path(key), "missing or unreadable manifest")]
    if fingerprint is not None and m["fingerprint"] != fingerprint:
        return [Problem(fs.path(key), "fingerprint differs from the index's (a stale or foreign output)")]
    return verify_files(fs, key.rsplit("/", 1)[0], m["files"], deep)
