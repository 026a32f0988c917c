"""Storage of a cache root: keys (``/``-separated relative paths) to files, with atomic commits.

The protocol every stage output follows, whatever the storage: write each data file under a name that carries
the output's fingerprint, then write the manifest that names those files (their sizes and sha256) last. A
reader trusts a file only through a manifest whose fingerprint it expects, so nothing needs an atomic folder
rename, and a killed build leaves at most files that no manifest names.

Two storages implement one interface (:class:`CacheFS`); :func:`lyftprep.cache.storage.open_cache_fs` picks:

* :class:`LocalCacheFS`, a local or shared filesystem: a file is written to a temporary name beside its final
  one, flushed and renamed into place; readers open the files themselves.
* :class:`lyftprep.cache.remote.RemoteCacheFS`, any fsspec URL (``s3://bucket/prefix``, ``gs://``, …): a file is
  staged on local disk and uploaded (one PUT is atomic: an object is whole or absent); readers get local copies
  from a size-bounded local cache (:mod:`lyftprep.cache.mirror`), each checked against its manifest.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

from lyftprep.cache import layout
from lyftprep.cache.folder import clean_staging, publish, staging_dir
from lyftprep.cache.manifest import folder_is_current, read_folder_manifest
from lyftprep.cache.paths import sha256_path

TMP_PREFIX = ".tmp-"
REMOTE_CONCURRENCY = 16  # requests in flight when a remote cache is read object by object (verify)


class CacheFS:
    """What every reader and writer of a cache uses. Subclasses implement the storage; the JSON helpers, key
    names and the folder-output protocol are shared."""

    root: str
    is_remote = False
    # Called before every publish (a manifest, index.json, BUILD.json: ``write_json``; a folder output; a ledger
    # line): raises (LockLost) when the build lost its lock. Set by the build, on the driver's and each task's
    # storage; None elsewhere.
    publish_guard: Callable[[], None] | None = None

    def before_publish(self) -> None:
        if self.publish_guard is not None:
            self.publish_guard()

    # ---- naming and reading (implemented by each storage) -------------------------------------------------
    def path(self, key: str) -> str:
        """Where ``key`` lives: a local path, or a URL (messages name it; local readers open it)."""
        raise NotImplementedError

    def local(self, key: str) -> str:
        """A local file holding ``key``'s content (polars, numpy, zip readers open it)."""
        raise NotImplementedError

    def reader_path(self, key: str) -> str:
        """The local path a shard reader opens for ``key``; on a remote cache it appears on first open through
        :attr:`reader_fetch` (not fetched here)."""
        raise NotImplementedError

    @property
    def reader_fetch(self) -> Callable[[str], None] | None:
        """Called with a :meth:`reader_path` before it is opened, to bring it onto local disk (None: local)."""
        return None

    @property
    def reader_ranges(self) -> Callable[[str], tuple[int, Callable[[int, int], bytes]]] | None:
        """Called with a :meth:`reader_path` that has no local copy: (its size, a ``read(start, end)`` of its
        bytes where it lies), for readers of a few samples (None: local, every file is there)."""
        return None

    def connect(self) -> None:
        """Open what this process's first request would (a remote storage's client); nothing locally."""

    def know_files(self, records: Mapping[str, dict]) -> None:
        """Records ({key: {"bytes", "sha256"}}, from an index) that a fetch of those keys may check its copy
        against instead of reading their manifests; a local cache fetches nothing."""

    def local_folder(self, prefix: str) -> str:
        """A local folder holding the folder output at ``prefix`` (a map raster)."""
        raise NotImplementedError

    def read_bytes(self, key: str) -> bytes | None:
        raise NotImplementedError

    def exists(self, key: str) -> bool:
        raise NotImplementedError

    def size(self, key: str) -> int | None:
        raise NotImplementedError

    def sha256(self, key: str, size: int | None = None) -> str | None:
        """sha256 of ``key``'s content (None when missing), streamed from the storage (``size``: when known)."""
        raise NotImplementedError

    def listdir(self, prefix: str) -> dict[str, int]:
        """{name: bytes} of the files directly under the folder ``prefix`` (one listing, no per-file request)."""
        raise NotImplementedError

    def subfolders(self, prefix: str) -> list[str]:
        raise NotImplementedError

    def walk(self, prefix: str = "") -> Iterator[tuple[str, int]]:
        """(key, bytes) of every file under ``prefix`` (a listing by prefix)."""
        raise NotImplementedError

    # ---- writing ------------------------------------------------------------------------------------------
    def staging_path(self, key: str) -> str:
        """A fresh local path to write ``key``'s content to before :meth:`commit`."""
        raise NotImplementedError

    def commit(self, staging: str, key: str) -> None:
        """Make the staged file ``key`` (the staging file is consumed)."""
        raise NotImplementedError

    def write_bytes(self, key: str, data: bytes) -> None:
        raise NotImplementedError

    def append_line(self, key: str, line: str) -> None:
        raise NotImplementedError

    def staging_folder(self, prefix: str) -> str:
        """A fresh, empty local folder to build the folder output ``prefix`` in (with its MANIFEST.json last)."""
        raise NotImplementedError

    def publish_folder(self, staged: str, prefix: str) -> None:
        """Put a staged folder (holding its MANIFEST.json) in place of ``prefix``; the staged folder is consumed."""
        raise NotImplementedError

    # ---- removing -----------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        raise NotImplementedError

    def delete_tree(self, prefix: str) -> None:
        raise NotImplementedError

    def prune_empty(self, prefix: str) -> None:
        """Remove empty folders under ``prefix`` (object stores have none)."""

    def remove_staging_leftovers(self) -> int:
        """Remove what killed writers staged and never committed; returns how many entries went."""
        return 0

    # ---- the build's lock ---------------------------------------------------------------------------------
    def lock(self, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True):
        """The cache's exclusive build lock (a context manager yielding a handle with ``check()``)."""
        raise NotImplementedError

    # ---- shared helpers -----------------------------------------------------------------------------------
    def map(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> list[Any]:
        """``[fn(x) for x in items]``, concurrently where each call waits on the network (an object store:
        a verify of thousands of objects is latency-bound), in order."""
        items = list(items)
        if not self.is_remote or len(items) < 2:
            return [fn(x) for x in items]
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(REMOTE_CONCURRENCY, len(items))) as pool:
            return list(pool.map(fn, items))

    def write_json(self, key: str, obj: object) -> None:
        """Write a JSON document (every manifest, index.json and BUILD.json is one: a publish)."""
        self.before_publish()
        self.write_bytes(key, json.dumps(obj, indent=1, sort_keys=True).encode())

    def read_json(self, key: str) -> dict | None:
        """The JSON object at ``key``, or None when it is missing or unreadable."""
        raw = self.read_bytes(key)
        if raw is None:
            return None
        try:
            obj = json.loads(raw)
        except ValueError:
            return None
        return obj if isinstance(obj, dict) else None


class LocalCacheFS(CacheFS):
    """A cache root on a local or shared filesystem."""

    def __init__(self, root: str, fsync: bool = True) -> None:
        self.root = os.path.abspath(root)
        self.fsync = fsync

    def __repr__(self) -> str:
        return f"LocalCacheFS({self.root!r})"

    def path(self, key: str) -> str:
        return os.path.join(self.root, *key.split("/")) if key else self.root

    local = path
    reader_path = path
    local_folder = path

    # ---- writing ------------------------------------------------------------------------------------------
    def staging_path(self, key: str) -> str:
        final = self.path(key)
        folder, name = os.path.split(final)
        os.makedirs(folder, exist_ok=True)
        return os.path.join(folder, f"{TMP_PREFIX}{uuid.uuid4().hex[:10]}-{name}")

    def commit(self, staging: str, key: str) -> None:
        if self.fsync:
            fd = os.open(staging, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(staging, self.path(key))

    def write_bytes(self, key: str, data: bytes) -> None:
        staging = self.staging_path(key)
        with open(staging, "wb") as fh:
            fh.write(data)
        self.commit(staging, key)

    def append_line(self, key: str, line: str) -> None:
        self.before_publish()
        os.makedirs(os.path.dirname(self.path(key)), exist_ok=True)
        with open(self.path(key), "a") as fh:
            fh.write(line.rstrip("\n") + "\n")

    def staging_folder(self, prefix: str) -> str:
        return staging_dir(self.path(prefix))

    def publish_folder(self, staged: str, prefix: str) -> None:
        """Rename into place, replacing an older version; when another process finished the same output first
        (same fingerprint), keep theirs."""
        final = self.path(prefix)
        fingerprint = (read_folder_manifest(staged) or {}).get("fingerprint")
        try:
            self.before_publish()
            if fingerprint is not None and folder_is_current(final, fingerprint):
                shutil.rmtree(staged, ignore_errors=True)
            else:
                publish(staged, final)
        except OSError:
            shutil.rmtree(staged, ignore_errors=True)
            if fingerprint is None or not folder_is_current(final, fingerprint):
                raise

    # ---- reading ------------------------------------------------------------------------------------------
    def read_bytes(self, key: str) -> bytes | None:
        try:
            with open(self.path(key), "rb") as fh:
                return fh.read()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return None

    def exists(self, key: str) -> bool:
        return os.path.exists(self.path(key))

    def size(self, key: str) -> int | None:
        try:
            return os.stat(self.path(key)).st_size
        except OSError:
            return None

    def sha256(self, key: str, size: int | None = None) -> str | None:
        try:
            return sha256_path(self.path(key))
        except (FileNotFoundError, IsADirectoryError):
            return None

    def listdir(self, prefix: str) -> dict[str, int]:
        out = {}
        try:
            with os.scandir(self.path(prefix)) as it:
                for entry in it:
                    if entry.is_file(follow_symlinks=False):
                        out[entry.name] = entry.stat(follow_symlinks=False).st_size
        except (FileNotFoundError, NotADirectoryError):
            pass
        return out

    def subfolders(self, prefix: str) -> list[str]:
        try:
            with os.scandir(self.path(prefix)) as it:
                return sorted(e.name for e in it if e.is_dir(follow_symlinks=False))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def walk(self, prefix: str = "") -> Iterator[tuple[str, int]]:
        base = self.path(prefix)
        for dirpath, _, names in os.walk(base):
            rel = os.path.relpath(dirpath, self.root).replace(os.sep, "/")
            for n in names:
                p = os.path.join(dirpath, n)
                with contextlib.suppress(OSError):
                    yield (n if rel == "." else f"{rel}/{n}"), os.lstat(p).st_size

    # ---- removing -----------------------------------------------------------------------------------------
    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.remove(self.path(key))

    def delete_tree(self, prefix: str) -> None:
        shutil.rmtree(self.path(prefix), ignore_errors=True)

    def prune_empty(self, prefix: str) -> None:
        for dirpath, _, _ in sorted(os.walk(self.path(prefix)), key=lambda t: -len(t[0])):
            with contextlib.suppress(OSError):
                os.rmdir(dirpath)  # only succeeds when empty

    def remove_staging_leftovers(self) -> int:
        """Staged (``.tmp-``) files under the sources, staging folders of maps and inputs."""
        n = 0
        for key, _ in list(self.walk(layout.SOURCES)):
            if key.rsplit("/", 1)[-1].startswith(TMP_PREFIX):
                self.delete(key)
                n += 1
        for prefix in (layout.MAPS, layout.INPUTS):
            n += clean_staging(self.path(prefix))
        return n

    def lock(self, log: Callable[[str], None] = print, timeout_s: float | None = None, wait: bool = True):
        from lyftprep.cache.lock import file_lock

        return file_lock(self.root, log, timeout_s, wait)
