"""Manifests, the one module that writes and reads them: one format for every output, versioned.

Every output of a cache (a shard's stage, an index, a folder output: the map raster, the embedded synthetic
inputs) is complete exactly when its manifest is present, carries the expected fingerprint and every file it
names has the recorded size (and hash). The format (``manifest_version`` 2)::

    {"manifest_version": 2, "stage": ..., "fingerprint": ..., "rows": {...},
     "files": {name: {"bytes": n, "sha256": hex}}, "bytes": total, ...extra, "manifest_sha256": seal}

Names are relative to the manifest's folder. Manifests without ``manifest_version`` (the folder outputs'
before it was recorded there: the same fields) are read as version 1; a newer version than this code knows is
refused with a :class:`~lyftprep.errors.CacheError` naming the file, so an older lyftprep never misreads (or
overwrites) a newer cache. A shard output is written through :class:`StageOutput` (data files first, the
manifest last, then what only the previous manifest named goes); a folder output gets its manifest from
:func:`write_folder_manifest` before it is published (:mod:`lyftprep.cache.folder`, the storages'
``publish_folder``). ``verify_*`` apply the completeness rule for ``lyftprep verify`` and the fault tests.

The storages use this module, so it names the storage it needs as a protocol (:class:`Storage`, which
:class:`~lyftprep.cache.fs.CacheFS` satisfies) instead of importing them.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from lyftprep.cache import layout
from lyftprep.cache.paths import sha256_path
from lyftprep.errors import CacheError

MANIFEST_VERSION = 2
SEAL = "manifest_sha256"


class Storage(Protocol):
    """What manifests need of a cache's storage (:class:`~lyftprep.cache.fs.CacheFS` has it)."""

    def path(self, key: str) -> str: ...
    def read_json(self, key: str) -> dict | None: ...
    def write_json(self, key: str, obj: object) -> None: ...
    def delete(self, key: str) -> None: ...
    def staging_path(self, key: str) -> str: ...
    def commit(self, staging: str, key: str) -> None: ...
    def size(self, key: str) -> int | None: ...
    def sha256(self, key: str, size: int | None = None) -> str | None: ...
    def walk(self, prefix: str = "") -> Iterator[tuple[str, int]]: ...
    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]: ...


def seal(manifest: dict) -> dict:
    """The manifest with the sha256 of its own canonical JSON (without this field), so a changed byte in a
    manifest is found like one in the files it names."""
    body = {k: v for k, v in manifest.items() if k != SEAL}
    return {**body, SEAL: hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()}


def seal_intact(manifest: dict) -> bool:
    """True unless the manifest carries a seal that its content no longer matches (older ones carry none)."""
    return SEAL not in manifest or seal(manifest)[SEAL] == manifest[SEAL]


def make_manifest(
    stage: str, fingerprint: str, rows: Mapping[str, int], files: Mapping[str, dict], extra: Mapping | None = None
) -> dict:
    """A sealed manifest of the current version naming ``files`` ({name: {"bytes", "sha256"}})."""
    return seal(
        {
            "manifest_version": MANIFEST_VERSION,
            "stage": stage,
            "fingerprint": fingerprint,
            "rows": dict(rows),
            "files": dict(files),
            "bytes": sum(f["bytes"] for f in files.values()),
            **(extra or {}),
        }
    )


def parse_manifest(doc: object, where: str) -> dict | None:
    """``doc`` as a manifest, or None when it is not one (then its output is not complete). A version newer
    than this code's is refused (``where`` names the file in the message)."""
    if not isinstance(doc, dict) or "fingerprint" not in doc or not isinstance(doc.get("files"), dict):
        return None
    version = doc.get("manifest_version", 1)
    if not isinstance(version, int) or version < 1:
        return None
    if version > MANIFEST_VERSION:
        raise CacheError(
            f"manifest '{where}'",
            f"manifest_version {version} was written by a newer lyftprep (this one reads up to {MANIFEST_VERSION}):"
            " upgrade lyftprep, or build into another cache",
        )
    return doc


def read_manifest(fs: Storage, key: str) -> dict | None:
    """The manifest at ``key`` of a cache, or None when missing, unreadable or not a manifest."""
    return parse_manifest(fs.read_json(key), fs.path(key))


def has_fingerprint(fs: Storage, key: str, fingerprint: str) -> bool:
    """Whether the manifest (or index.json) at ``key`` exists and records ``fingerprint``: an output is current."""
    m = read_manifest(fs, key)
    return m is not None and m.get("fingerprint") == fingerprint


# ---- a folder output's manifest on local disk (a staged folder, a local copy) --------------------------------
def _folder_files(root: Path) -> list[str]:
    out = []
    for dirpath, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(dirpath, n), root).replace(os.sep, "/")
            if rel != layout.FOLDER_MANIFEST:
                out.append(rel)
    return sorted(out)


def write_local(path: str | os.PathLike[str], manifest: dict) -> None:
    """Write a manifest to a local file, flushed to disk (the last file of a folder output)."""
    with open(path, "w") as fh:
        json.dump(manifest, fh, indent=1, sort_keys=True)
        fh.flush()
        os.fsync(fh.fileno())


def write_folder_manifest(
    folder: str | os.PathLike[str], stage: str, fingerprint: str, rows: Mapping[str, int], extra: Mapping | None = None
) -> dict:
    """Name every file of a staged local folder (size, sha256) in its ``MANIFEST.json``, written last."""
    root = Path(folder)
    files = {
        rel: {"bytes": (root / rel).stat().st_size, "sha256": sha256_path(root / rel)} for rel in _folder_files(root)
    }
    manifest = make_manifest(stage, fingerprint, rows, files, extra)
    write_local(root / layout.FOLDER_MANIFEST, manifest)
    return manifest


def read_folder_manifest(folder: str | os.PathLike[str]) -> dict | None:
    """A local folder's manifest, or None when it is missing or unreadable (then the folder is not complete)."""
    path = Path(folder) / layout.FOLDER_MANIFEST
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except (OSError, json.JSONDecodeError):
        return None
    return parse_manifest(doc, str(path))


def folder_is_current(folder: str | os.PathLike[str], fingerprint: str) -> bool:
    m = read_folder_manifest(folder)
    return m is not None and m.get("fingerprint") == fingerprint


@dataclass
class StageOutput:
    """One shard-level stage output being written: ``staging(part)`` → write there → ``add(part, path)`` for each
    part, then ``publish``."""

    fs: Storage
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
        previous = read_manifest(self.fs, self.manifest_key) or {}
        manifest = make_manifest(self.stage, self.fingerprint, rows, self.files, {"shard": self.shard, **(extra or {})})
        self.fs.write_json(self.manifest_key, manifest)
        for name in set(previous.get("files", {})) - set(self.files):
            self.fs.delete(f"{self.prefix}/{name}")
        return manifest


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a cache: where, and what."""

    where: str
    problem: str


def verify_files(
    fs: Storage, prefix: str, files: dict[str, dict], deep: bool = True, its: str = "its",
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
    fs: Storage, key: str, fingerprint: str | None = None, deep: bool = True, sizes: Mapping[str, int] | None = None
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


def verify_folder_output(fs: Storage, prefix: str, deep: bool = True) -> list[Problem]:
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
